"""The SC-VLA base policy: observation encoders + the SPI DiT, in and out of env units.

Observation tokens (what the DiT cross-attends to): the robot/object state vector
(`state`), optionally camera views (`rgb`) and the language instruction (`language`,
for one multi-task policy). The query's state token s_t is the proprioceptive state:
TCP pose (7) + gripper (1). Normalisation statistics travel inside the checkpoint. The architecture it is built
from, `PolicyConfig`, lives beside the model (`scvla.models.policy_config`).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch import nn

from scvla.data import keys
from scvla.data.normalize import Normalizer
from scvla.errors import ScvlaError
from scvla.models.dit import (DIT_ACTION, DIT_ACTION_MASK, DIT_DELTA_STATE, DIT_OBS_TOKENS, DIT_PROGRESS, DIT_STATE,
                              DiT)
from scvla.models.encoders import LanguageEncoder, ObservationEncoder, RGBEncoder, StateEncoder
from scvla.models.policy_config import PolicyConfig
from scvla.policies.base import BatchedPolicy, Chunks, PolicyInfo


class SPIPolicyModel(nn.Module):
    """Encoders + DiT. Works on normalised tensors; `SPIPolicy` handles env units."""

    def __init__(self, cfg: PolicyConfig, normalizer: Normalizer, instructions: list[str]):
        super().__init__()
        self.cfg, self.normalizer, self.instructions = cfg, normalizer, instructions
        self.dit_cfg = cfg.dit_config(state_dim=8)
        tok = self.dit_cfg.obs_token_dim
        encs: dict[str, nn.Module] = {}
        if "state" in cfg.obs_encoders:
            encs["state"] = StateEncoder(normalizer.input_dim, tok, num_tokens=cfg.state_tokens)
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
            DIT_OBS_TOKENS: self.obs_tokens(batch),
            DIT_STATE: batch[keys.PROPRIO],  # the query's state token is the proprioception, not keys.STATE
            DIT_ACTION: batch[keys.ACTION],
            DIT_ACTION_MASK: batch[keys.ACTION_MASK],
            DIT_PROGRESS: batch[keys.PROGRESS],
            DIT_DELTA_STATE: batch[keys.DELTA_STATE],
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
            raise ScvlaError(f"this checkpoint was trained on {model.normalizer.tasks}, not {task!r}: "
                             "evaluate it on one of those tasks or train a policy for this one")
        self.model = model.eval()
        self.task, self.task_index = task, model.normalizer.tasks.index(task)
        # the model's device (`load_policy(device=...)`): the flow noise is drawn where the model runs
        self.device = next(model.parameters()).device
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self.seed = seed
        self.noise_scale = noise_scale  # the flow's starting-noise temperature (`scvla eval --flow-noise`)
        # With one state frame the policy is stateless between chunks. With a history it keeps, per env, the
        # frames it was last queried with, so it re-plans on the period those frames were trained at.
        n = model.normalizer
        self.frames: dict[int, list[np.ndarray]] = {}  # env -> its last obs_history - 1 normalised frames
        self.info = PolicyInfo(chunk_length=model.dit_cfg.action_horizon,
                               execute=n.history_stride if n.obs_history > 1 else None)

    def reset(self, envs: Sequence[int] | None = None) -> None:
        """A new episode starts in `envs` (all if None): their state history goes."""
        for env in list(self.frames) if envs is None else envs:
            self.frames.pop(env, None)

    def reseed(self, seed: int) -> None:
        """Fix the flow noise stream (the harness does this per episode seed)."""
        self.generator.manual_seed(seed)

    def _with_history(self, state: np.ndarray, envs: Sequence[int]) -> np.ndarray:
        """(B, D) this query's normalised frames -> (B, obs_history * D), oldest first; an env's first query
        repeats its first frame, as the training data does before an episode's first frame."""
        h = self.model.normalizer.obs_history
        if h == 1:
            return state
        rows = []
        for x, env in zip(state, envs):
            frames = self.frames.get(env, [x] * (h - 1)) + [x]
            self.frames[env] = frames[1:]
            rows.append(np.concatenate(frames))
        return np.stack(rows)

    def batch_from_obs(self, obs_list: Sequence[dict], envs: Sequence[int] | None = None) -> dict[str, torch.Tensor]:
        n = self.model.normalizer
        width = n.raw_state_width(self.task)
        if any(o["state"].shape[-1] != width for o in obs_list):
            raise ScvlaError(f"the {self.task} env gives a state vector of {obs_list[0]['state'].shape[-1]} values but "
                             f"this checkpoint was trained on {width}: its demos were of another task or ManiSkill "
                             "version; re-train it on this task's demos")
        state = self._with_history(np.stack([n.state_in(self.task, o["state"]) for o in obs_list]),
                                   range(len(obs_list)) if envs is None else envs)
        proprio = np.stack([n.proprio.normalize(np.concatenate([o["tcp_pose"], o["gripper"]])) for o in obs_list])
        batch = {keys.STATE: torch.from_numpy(state), keys.PROPRIO: torch.from_numpy(proprio),
                 keys.TASK_INDEX: torch.full((len(obs_list),), self.task_index)}
        if "rgb" in self.model.cfg.obs_encoders:
            batch[keys.RGB] = torch.from_numpy(np.stack([o["rgb"] for o in obs_list]))
        return batch

    def infer_batch(self, obs: Sequence[dict], envs: Sequence[int] | None = None) -> Chunks:
        """One chunk for each observation, one forward pass (and one draw of flow noise) for all."""
        n = self.model.normalizer
        batch = {k: v.to(self.device) for k, v in self.batch_from_obs(obs, envs).items()}  # on the CPU: the same tensors
        out = {k: None if v is None else v.cpu() for k, v in
               self.model.sample(batch, generator=self.generator, noise_scale=self.noise_scale).items()}
        return Chunks(actions=np.clip(n.action.unnormalize(out["actions"].numpy()), -1.0, 1.0),  # (B, H, 7)
                      progress=None if out["progress"] is None else np.clip(out["progress"].numpy(), 0.0, 1.0),
                      delta_state=None if out["delta_state"] is None else n.delta_state.unnormalize(
                          out["delta_state"].numpy()))
