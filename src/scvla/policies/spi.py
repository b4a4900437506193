"""The SC-VLA base policy: observation encoders + the SPI DiT, in and out of env units.

Observation tokens (what the DiT cross-attends to): the robot/object state vector
(`state`), optionally camera views (`rgb`) and the language instruction (`language`,
for one multi-task policy). The query's state token s_t is the proprioceptive state:
TCP pose (7) + gripper (1). Normalisation statistics travel inside the checkpoint.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np
import torch
from torch import nn

from scvla.data import keys
from scvla.data.normalize import Normalizer
from scvla.models import dit as D
from scvla.models.dit import DiT, DiTConfig
from scvla.models.encoders import LanguageEncoder, ObservationEncoder, RGBEncoder, StateEncoder
from scvla.policies.base import BatchedPolicy, Chunks, PolicyInfo

Ablation = Literal["full", "no_ds", "no_progress", "no_both"]
ABLATIONS: dict[str, tuple[bool, bool]] = {  # (use_progress, use_delta_state)
    "full": (True, True),
    "no_ds": (True, False),
    "no_progress": (False, True),
    "no_both": (False, False),  # the plain flow-matching DiT: our "GR00T N1.5" row
}


@dataclass(frozen=True)
class PolicyConfig:
    """The base policy's architecture (the DiT part is a named preset plus overrides)."""

    dit_preset: str | None = None
    """DiT size: 'tiny' (tests), 'cpu', 'paper' (1536 x 16, for GPUs); default: the one named like train-base's
    --budget (so `--budget paper` trains the paper's DiT), 'cpu' outside training."""
    ablation: Ablation = "full"
    """SPI queries: 'full' (progress + delta-state), 'no_ds', 'no_progress', 'no_both'."""
    spi_mode: Literal["regression", "flow"] = "regression"
    """'regression' (paper: MSE heads) or 'flow' (reference code: flow-matched with the actions)."""
    depth: int | None = None
    """Override the preset's number of blocks."""
    width: int | None = None
    """Override the preset's width (obs token size follows)."""
    obs_encoders: tuple[str, ...] = ("state",)
    """Observation token sources: any of 'state', 'rgb', 'language'."""
    state_tokens: int = 4
    """Tokens made from the state vector."""
    num_views: int = 2
    lambda_prog: float = 0.1
    lambda_ds: float = 0.1

    def __post_init__(self):
        from scvla import checks
        from scvla.errors import ScvlaError
        from scvla.models.dit import DIT_PRESETS

        if self.dit_preset is not None and self.dit_preset not in DIT_PRESETS:
            raise ScvlaError(f"--policy.dit-preset {self.dit_preset!r} is unknown: use one of {sorted(DIT_PRESETS)}")
        checks.one_of("--policy.ablation", self.ablation, list(ABLATIONS))
        checks.one_of("--policy.spi-mode", self.spi_mode, ["regression", "flow"])
        bad = [e for e in self.obs_encoders if e not in ("state", "rgb", "language")]
        if bad or not self.obs_encoders:
            raise ScvlaError(f"--policy.obs-encoders {' '.join(self.obs_encoders)!r}: use a non-empty subset of "
                             "state, rgb, language")
        checks.at_least("--policy.depth", self.depth, 1)
        checks.at_least("--policy.width", self.width, 1)
        checks.at_least("--policy.state-tokens", self.state_tokens, 1)
        checks.at_least("--policy.num-views", self.num_views, 1)
        checks.at_least("--policy.lambda-prog", self.lambda_prog, 0.0)
        checks.at_least("--policy.lambda-ds", self.lambda_ds, 0.0)
        try:
            self.dit_config()
        except ValueError as e:  # name the options as typed where they are ours
            msg = str(e).replace("DiTConfig.width=", "--policy.width ").replace("DiTConfig.depth=", "--policy.depth ")
            raise ScvlaError(msg) from None

    def dit_config(self, state_dim: int = 8) -> DiTConfig:
        over = {k: v for k, v in dict(depth=self.depth, width=self.width).items() if v is not None}
        if "width" in over:
            over["obs_token_dim"] = over["width"]
        use_p, use_ds = ABLATIONS[self.ablation]
        return DiTConfig.preset(self.dit_preset or "cpu", use_progress=use_p, use_delta_state=use_ds, spi_mode=self.spi_mode,
                                state_dim=state_dim, lambda_prog=self.lambda_prog, lambda_ds=self.lambda_ds, **over)


class SPIPolicyModel(nn.Module):
    """Encoders + DiT. Works on normalised tensors; `SPIPolicy` handles env units."""

    def __init__(self, cfg: PolicyConfig, normalizer: Normalizer, instructions: list[str]):
        super().__init__()
        self.cfg, self.normalizer, self.instructions = cfg, normalizer, instructions
        self.dit_cfg = cfg.dit_config(state_dim=8)
        tok = self.dit_cfg.obs_token_dim
        encs: dict[str, nn.Module] = {}
        if "state" in cfg.obs_encoders:
            encs["state"] = StateEncoder(normalizer.state_dim, tok, num_tokens=cfg.state_tokens)
        if "rgb" in cfg.obs_encoders:
            encs["rgb"] = RGBEncoder(cfg.num_views, tok)
        if "language" in cfg.obs_encoders:
            encs["instruction"] = LanguageEncoder(tok)
        self.obs_encoder = ObservationEncoder(encs, tok)
        self.dit = DiT(self.dit_cfg)

    def obs_tokens(self, batch: dict) -> torch.Tensor:
        encs = self.obs_encoder.encoders
        obs = {name: batch[key] for name, key in (("state", keys.STATE), ("rgb", keys.RGB)) if name in encs}
        if "instruction" in encs:
            obs["instruction"] = [self.instructions[int(i)] for i in batch[keys.TASK_INDEX]]
        return self.obs_encoder(obs)

    def loss(self, batch: dict) -> dict[str, torch.Tensor]:
        return self.dit.loss({
            D.OBS_TOKENS: self.obs_tokens(batch),
            D.STATE: batch[keys.PROPRIO],
            D.ACTION: batch[keys.ACTION],
            D.ACTION_MASK: batch[keys.ACTION_MASK],
            D.PROGRESS: batch[keys.PROGRESS],
            D.DELTA_STATE: batch[keys.DELTA_STATE],
        })

    forward = loss  # DDP wraps forward()

    @torch.no_grad()
    def sample(self, batch: dict, noise: torch.Tensor | None = None, generator: torch.Generator | None = None,
               noise_scale: float = 1.0) -> dict:
        return self.dit.sample(self.obs_tokens(batch), batch[keys.PROPRIO], noise=noise, generator=generator,
                               noise_scale=noise_scale)


class SPIPolicy(BatchedPolicy):
    """A `Policy`: env observations -> action chunks, progress and delta-state in env units."""

    def __init__(self, model: SPIPolicyModel, task: str, seed: int = 0, noise_scale: float = 1.0):
        if task not in model.normalizer.tasks:
            from scvla.errors import ScvlaError

            raise ScvlaError(f"this checkpoint was trained on {model.normalizer.tasks}, not {task!r}: "
                             "evaluate it on one of those tasks or train a policy for this one")
        self.model = model.eval()
        self.task, self.task_index = task, model.normalizer.tasks.index(task)
        self.generator = torch.Generator().manual_seed(seed)
        self.seed = seed
        self.noise_scale = noise_scale  # the flow's starting-noise temperature (`scvla eval --flow-noise`)
        self.info = PolicyInfo(chunk_length=model.dit_cfg.action_horizon)  # stateless between chunks: no reset

    def reseed(self, seed: int) -> None:
        """Fix the flow noise stream (the harness does this per episode seed)."""
        self.generator.manual_seed(seed)

    def batch_from_obs(self, obs_list: Sequence[dict]) -> dict[str, torch.Tensor]:
        n = self.model.normalizer
        width = n.raw_state_width(self.task)
        if any(o["state"].shape[-1] != width for o in obs_list):
            from scvla.errors import ScvlaError

            raise ScvlaError(f"the {self.task} env gives a state vector of {obs_list[0]['state'].shape[-1]} values but "
                             f"this checkpoint was trained on {width}: its demos were of another task or ManiSkill "
                             "version; re-train it on this task's demos")
        state = np.stack([n.state_in(self.task, o["state"]) for o in obs_list])
        proprio = np.stack([n.proprio.normalize(np.concatenate([o["tcp_pose"], o["gripper"]])) for o in obs_list])
        batch = {keys.STATE: torch.from_numpy(state), keys.PROPRIO: torch.from_numpy(proprio),
                 keys.TASK_INDEX: torch.full((len(obs_list),), self.task_index)}
        if "rgb" in self.model.cfg.obs_encoders:
            batch[keys.RGB] = torch.from_numpy(np.stack([o["rgb"] for o in obs_list]))
        return batch

    def infer_batch(self, obs: Sequence[dict], envs: Sequence[int] | None = None) -> Chunks:
        """One chunk for each observation, one forward pass (and one draw of flow noise) for all."""
        n = self.model.normalizer
        out = self.model.sample(self.batch_from_obs(obs), generator=self.generator, noise_scale=self.noise_scale)
        return Chunks(actions=np.clip(n.action.unnormalize(out["actions"].numpy()), -1.0, 1.0),  # (B, H, 7)
                      progress=None if out["progress"] is None else np.clip(out["progress"].numpy(), 0.0, 1.0),
                      delta_state=None if out["delta_state"] is None else n.delta_state.unnormalize(
                          out["delta_state"].numpy()))
