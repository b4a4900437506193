"""Base + residual (paper Sec. "Online Action Refinement"), batched over envs: one action per env step.

    a_t = clip(a_base_t + lambda * a_res_t),   a_res_t ~ pi_res(o_w_t)  (deterministic: tanh of its mean)

The frozen SPI base policy runs under the usual re-planning rule (a `ChunkExecutor`: the first `execute`
actions of each 16-step chunk, then a new chunk); a_base_t is the current element of the chunk, p_hat and
ds_hat come from the chunk in force, and o_w_t = (tcp_pose, gripper, ds_hat, p_hat) (`scvla.rl.imagination_obs`).
As a `Policy` it returns a new 1-action chunk every step, marked `planned` where the base re-planned.
Two modes: deterministic (evaluation, serving) and stochastic (Stage II collection, sampled with the SAC
agent's generator). With lambda = 0 the actions are the base policy's, bit for bit. `hold` (a chunk-level
residual, `SACAlgorithm.residual_hold`): a_res is drawn where the base re-plans and held for the chunk.
`direction` (controls for evaluation, `scvla eval --residual-direction`): "reversed" executes
a_base - lambda * a_res, the same residual of the same size and timing pointing the other way; "random" flips each
of its 7 dimensions with probability 1/2, drawn once per episode from the episode's seed (a random reflection).

Stage II also needs what the critic bootstraps from at the end of an episode: `end_episode` +
`plan` + `next_inputs` give (o_w', a_base') at the true last observation, the base query for it
batched with the step's other base queries.

A base policy without the progress or delta-state head (an SPI ablation) gives zeros there.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from scvla import checks
from scvla.checkpoint import load_weights
from scvla.errors import ScvlaError
from scvla.policies.base import RESIDUAL_DIRECTIONS as DIRECTIONS
from scvla.policies.base import SPI_EXECUTE, BatchedPolicy, ChunkExecutor, Chunks, Obs, Plan, Policy, PolicyInfo
from scvla.policies.loading import load_policy
from scvla.rl.sac import ObsNorm, ResidualActor, combine_action, imagination_obs
from scvla.runfolder.checkpoint_info import RESIDUAL, describe

KIND = RESIDUAL  # checkpoint meta "kind" of a residual run (written by scvla.train.residual)
RANDOM_DIRECTION_STREAM = 0x5167  # "random": its own stream beside the episode seed, apart from the flow's noise


def plan_imagination(plan: Plan) -> tuple[np.ndarray, np.ndarray]:
    """(p_hat (1,), ds_hat (7,)) of a base chunk; zeros for a head the policy lacks."""
    p_hat = np.asarray(np.zeros(1) if plan.progress is None else plan.progress, dtype=np.float32).reshape(1)
    ds_hat = np.asarray(np.zeros(7) if plan.delta_state is None else plan.delta_state, dtype=np.float32).reshape(7)
    return p_hat, ds_hat


@dataclass
class ResidualChunks(Chunks):
    """`Chunks` (1 action per row) plus what Stage II stores: o_w (B, 16), a_base (B, 7), a_res (B, 7)."""

    o_w: np.ndarray | None = None
    a_base: np.ndarray | None = None
    a_res: np.ndarray | None = None


class ResidualPolicy(BatchedPolicy):
    """A frozen base policy plus a residual SAC actor scaled by `lam`, for `num_envs` envs at once.

    deterministic: a_res = tanh(mean) (evaluation); otherwise sampled with `generator` (training collection).
    """

    def __init__(self, base: Policy, actor: ResidualActor, lam: float, execute: int = SPI_EXECUTE,
                 action_low: float = -1.0, action_high: float = 1.0, num_envs: int = 1,
                 deterministic: bool = True, generator: torch.Generator | None = None, hold: bool = False,
                 direction: str = "learned"):
        checks.residual_scale("ResidualPolicy.lam", lam)
        self.base = ChunkExecutor(base, execute, num_envs)
        self.actor, self.lam, self.execute, self.num_envs = actor, float(lam), execute, num_envs
        self.low, self.high = action_low, action_high
        self.deterministic, self.generator, self.hold = deterministic, generator, hold
        if direction not in DIRECTIONS:
            raise ValueError(f"ResidualPolicy.direction must be one of {DIRECTIONS}, got {direction!r}")
        self.direction = direction
        self.sign = np.full((num_envs, 7), -1.0 if direction == "reversed" else 1.0, dtype=np.float32)
        self._held = np.zeros((num_envs, 7), dtype=np.float32)  # hold: each env's residual of its chunk in force
        self.info = PolicyInfo(chunk_length=1, execute=execute)
        self.device = next(actor.parameters()).device
        self._final_obs: dict[int, Obs] = {}  # ended episodes whose chunk was spent: base query due at `plan`
        self._final_inputs: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # env -> (o_w', a_base') there

    def reset(self, envs: Sequence[int] | None = None) -> None:
        self.base.reset(envs)
        for i in range(self.num_envs) if envs is None else envs:
            self._final_obs.pop(i, None)
            self._final_inputs.pop(i, None)

    def reseed(self, seed: int) -> None:
        self.base.reseed(seed)
        if self.direction == "random":  # one reflection per episode, a pure function of its seed
            rng = np.random.default_rng([seed, RANDOM_DIRECTION_STREAM])
            self.sign[:] = rng.choice(np.array([-1.0, 1.0], dtype=np.float32), size=self.sign.shape)

    def imagination(self) -> tuple[np.ndarray, np.ndarray]:
        """(p_hat (N, 1), ds_hat (N, 7)) of the base chunks in force."""
        p_hat, ds_hat = zip(*(plan_imagination(p) for p in self.base.plans))
        return np.stack(p_hat), np.stack(ds_hat)

    @staticmethod
    def _inputs(obs: Obs, plan: Plan) -> tuple[np.ndarray, np.ndarray]:
        """(o_w (16,), a_base (7,)) at `obs` under `plan`, without executing anything."""
        p_hat, ds_hat = plan_imagination(plan)
        o_w = imagination_obs(obs["tcp_pose"][None], obs["gripper"][None], ds_hat[None], p_hat[None])[0]
        return o_w, plan.actions[0]

    def end_episode(self, env: int, final_obs: Obs) -> None:
        """The env's episode ended at `final_obs`: keep (o_w', a_base') there (from the chunk in force if it has an
        action left, else from a base chunk that the next `plan` draws at final_obs) and start the env afresh."""
        if self.base.remaining(env):
            self._final_inputs[env] = self._inputs(final_obs, self.base.plans[env])
        else:
            self._final_obs[env] = final_obs
        self.base.drop(env)

    def plan(self, obs: Sequence[Obs]) -> list[int]:
        """ONE base query: at the final observations `end_episode` left, then for every env whose chunk ran out.
        -> the envs with a new chunk. (`infer_batch` does this itself; Stage II calls it first, to store and
        checkpoint between the base query and the residual's sample.)"""
        finals = list(self._final_obs.items())
        self._final_obs = {}
        planned, final_plans = self.base.plan(obs, extra=finals)
        for (env, o), plan in zip(finals, final_plans):
            self._final_inputs[env] = self._inputs(o, plan)
        return planned

    def next_inputs(self, obs: Sequence[Obs]) -> tuple[np.ndarray, np.ndarray]:
        """(o_w (N, 16), a_base (N, 7)) that each env's next step starts from, without executing it: at the true last
        observation where an episode just ended, else at `obs` (call after `plan`)."""
        rows = [self._final_inputs.pop(i) if i in self._final_inputs else self._inputs(obs[i], self.base.plans[i])
                for i in range(self.num_envs)]
        return np.stack([o for o, _ in rows]), np.stack([a for _, a in rows])

    @torch.no_grad()
    def infer_batch(self, obs: Sequence[Obs], envs: Sequence[int] | None = None) -> ResidualChunks:
        """The actions to execute now for all envs (obs in env order), as 1-action chunks."""
        if len(obs) != self.num_envs or (envs is not None and list(envs) != list(range(self.num_envs))):
            raise ValueError(f"ResidualPolicy acts on all its {self.num_envs} envs every step, in env order")
        step = self.base.act(obs)  # a_base (N, 7) of the chunks in force
        p_hat, ds_hat = self.imagination()
        o_w = imagination_obs(np.stack([o["tcp_pose"] for o in obs]), np.stack([o["gripper"] for o in obs]),
                              ds_hat, p_hat)  # (N, 16)
        a_res, _, _ = self.actor(torch.as_tensor(o_w, device=self.device), deterministic=self.deterministic,
                                 generator=self.generator)
        a_res = a_res.cpu().numpy()  # (N, 7)
        if self.hold:  # drawn every step (one generator stream either way), kept only where a chunk starts
            a_res = np.where(step.planned[:, None], a_res, self._held).astype(np.float32)
            self._held = a_res
        action = combine_action(step.actions, self.sign * a_res, self.lam, self.low, self.high)  # sign: the controls
        return ResidualChunks(actions=action[:, None], progress=step.progress, delta_state=step.delta_state,
                              planned=step.planned, o_w=o_w, a_base=step.actions, a_res=a_res)


def build_actor(sac: dict) -> ResidualActor:
    """The actor network described by a checkpoint's SAC config (`SACConfig.to_record()`); the observation
    statistics of a normalised actor are placeholders here, filled from the checkpoint's weights."""
    norm = ObsNorm(np.zeros(16), np.ones(16)) if sac.get("obs_norm", "none") == "base_stats" else None
    return ResidualActor(hidden=tuple(sac["hidden_dims"]), log_std_min=sac["log_std_min"],
                         log_std_max=sac["log_std_max"], obs_norm=norm)


def from_record(base: Policy, actor: ResidualActor, sac: dict, lam: float, execute: int,
                direction: str = "learned") -> ResidualPolicy:
    """The deterministic base + residual a checkpoint's SAC record describes (evaluation and the server)."""
    return ResidualPolicy(base, actor, lam, execute=execute, action_low=sac["action_low"],
                          action_high=sac["action_high"], hold=bool(sac.get("residual_hold", False)),
                          direction=direction)


def load_residual_policy(folder: str | Path, task: str, obs_mode: str | None = None, seed: int = 0,
                         residual_scale: float | None = None, flow_noise: float = 1.0,
                         direction: str = "learned", device: str | torch.device = "cpu") -> ResidualPolicy:
    """Base (from the path recorded in the checkpoint) + the trained actor, both on `device`; residual_scale (lambda)
    defaults to the checkpoint's evaluation scale (`ResidualInfo.scale`),
    flow_noise is the base's sampling temperature (`SPIPolicy.noise_scale`), direction a control (`ResidualPolicy`)."""
    info = describe(folder, (RESIDUAL,))
    res = info.residual
    if task != res.task:
        raise ScvlaError(f"{folder} was trained on {res.task!r}, not {task!r}")
    if not res.base_checkpoint.exists():
        raise ScvlaError(f"{folder} refers to the base checkpoint {res.base_checkpoint}, which no longer exists")
    base = load_policy(res.base_checkpoint, task, obs_mode=obs_mode, seed=seed, noise_scale=flow_noise, device=device)
    try:
        actor = build_actor(res.sac)
    except (KeyError, TypeError, ValueError) as e:
        raise ScvlaError(f"{Path(folder) / 'config.json'}: 'sac' is incomplete or malformed ({type(e).__name__}: {e}); "
                         "use another checkpoint or re-train") from None
    load_weights(folder, actor)
    return from_record(base, actor.to(device).eval(), res.sac, res.scale(residual_scale), info.execute,
                       direction=direction)
