"""Base + residual (paper Sec. "Online Action Refinement"), for evaluation: one action per env step.

    a_t = clip(a_base_t + lambda * a_res_t),   a_res_t = tanh(mean of pi_res(o_w_t))

The frozen SPI base policy is queried with the usual re-planning rule (`ChunkedPolicy`:
the first `execute` actions of each 16-step chunk, then a new chunk); a_base_t is the
current element of the chunk, p_hat and ds_hat come from the latest chunk, and
o_w_t = (tcp_pose, gripper, ds_hat, p_hat) (`scvla.rl.imagination_obs`). The residual acts
at every step, so this policy has the per-step interface `act(obs) -> (action, planned)`
(the same as `ChunkedPolicy.act`), which the evaluation harness uses when a policy has it.
With lambda = 0 the actions are the base policy's, bit for bit.

A base policy without the progress or delta-state head (an SPI ablation) gives zeros there.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from scvla.checkpoint import load_weights
from scvla.checkpoint_info import RESIDUAL, describe
from scvla.errors import ScvlaError
from scvla.policies.base import ChunkedPolicy
from scvla.rl.sac import ObsNorm, ResidualActor, combine_action, imagination_obs

KIND = RESIDUAL  # checkpoint meta "kind" of a residual run (written by scvla.train.residual)


def plan_imagination(plan: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(p_hat (1,), ds_hat (7,)) of a base-policy output; zeros for a head the policy lacks."""
    p_hat = np.asarray(plan.get("progress", np.zeros(1)), dtype=np.float32).reshape(1)
    ds_hat = np.asarray(plan.get("delta_state", np.zeros(7)), dtype=np.float32).reshape(7)
    return p_hat, ds_hat


class ResidualPolicy:
    """A frozen SPI base policy plus a residual SAC actor (deterministic), scaled by `lam`."""

    def __init__(self, base, actor: ResidualActor, lam: float, execute: int = 5,
                 action_low: float = -1.0, action_high: float = 1.0):
        if not lam >= 0:
            raise ValueError(f"ResidualPolicy.lam must be >= 0, got {lam!r}")
        self.base, self.actor, self.lam, self.execute = base, actor, float(lam), execute
        self.low, self.high = action_low, action_high
        self.chunked = ChunkedPolicy(base, execute=execute)
        self.last_residual = np.zeros(7, dtype=np.float32)  # a_res of the last step (for inspection)

    @property
    def last(self) -> dict[str, np.ndarray]:
        """The latest base chunk (actions, progress, delta_state), as `ChunkedPolicy.last`."""
        return self.chunked.last

    def reset(self) -> None:
        self.chunked.reset()

    def reseed(self, seed: int) -> None:
        if hasattr(self.base, "reseed"):
            self.base.reseed(seed)

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, bool]:
        """The action to execute now, and whether a new base chunk was planned for it."""
        a_base, planned = self.chunked.act(obs)  # (7,)
        p_hat, ds_hat = plan_imagination(self.chunked.last)
        o_w = imagination_obs(obs["tcp_pose"][None], obs["gripper"][None], ds_hat[None], p_hat[None])  # (1, 16)
        a_res, _, _ = self.actor(torch.from_numpy(o_w), deterministic=True)  # (1, 7)
        self.last_residual = a_res[0].numpy()
        return combine_action(a_base, self.last_residual, self.lam, self.low, self.high), planned

    def infer(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """`Policy` protocol: one step as a 1-action chunk, plus the latest imagination (stateful)."""
        action, _ = self.act(obs)
        return dict(self.chunked.last, actions=action[None])


def build_actor(sac: dict) -> ResidualActor:
    """The actor network described by a checkpoint's SAC config (a `SACConfig` as a dict); the observation
    statistics of a normalised actor are placeholders here, filled from the checkpoint's weights."""
    norm = ObsNorm(np.zeros(16), np.ones(16)) if sac.get("obs_norm", "none") == "base_stats" else None
    return ResidualActor(hidden=tuple(sac["hidden_dims"]), log_std_min=sac["log_std_min"],
                         log_std_max=sac["log_std_max"], obs_norm=norm)


def load_residual_policy(folder: str | Path, task: str, obs_mode: str | None = None, seed: int = 0,
                         lam: float | None = None) -> ResidualPolicy:
    """Base (from the path recorded in the checkpoint) + the trained actor; lam defaults to the eval scale."""
    from scvla.policies.loading import load_policy

    info = describe(folder, (RESIDUAL,))
    res = info.residual
    if task != res.task:
        raise ScvlaError(f"{folder} was trained on {res.task!r}, not {task!r}")
    if not res.base_checkpoint.exists():
        raise ScvlaError(f"{folder} refers to the base checkpoint {res.base_checkpoint}, which no longer exists")
    base = load_policy(res.base_checkpoint, task, obs_mode=obs_mode, seed=seed)
    try:
        actor = build_actor(res.sac)
    except (KeyError, TypeError, ValueError) as e:
        raise ScvlaError(f"{Path(folder) / 'config.json'}: 'sac' is incomplete or malformed ({type(e).__name__}: {e}); "
                         "use another checkpoint or re-train") from None
    sac = res.sac
    lam = sac["residual_scale_eval"] if lam is None else lam
    low, high = sac["action_low"], sac["action_high"]
    load_weights(folder, actor)
    return ResidualPolicy(base, actor.eval(), lam, execute=info.execute, action_low=low, action_high=high)
