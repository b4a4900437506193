"""Replay buffer for residual SAC: numpy, preallocated, batched adds from N parallel envs.

One transition (Algorithm 1, line "Add ... in D", plus the scale and the termination flag):

    obs         (16,)  o_w at t
    a_base      (7,)   base action executed at t (before the residual)
    a_res       (7,)   residual sampled at t, in [-1, 1]
    lam         ()     residual scale in force at t, so the critic scores the action that ran
    reward      ()     final reward r_t (scvla.rl.rewards.final_reward(...).total)
    next_obs    (16,)  o_w at t+1: the true last observation when the episode ended there
    a_base_next (7,)   base action the frozen policy gives at next_obs
    terminated  ()     1.0 if the episode terminated (success/failure) at t+1; truncation is 0

The buffer owns its sampling generator (seeded), and `state_dict()` carries its state,
so a resumed run samples the same batches.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

FIELDS = ("obs", "a_base", "a_res", "lam", "reward", "next_obs", "a_base_next", "terminated")


@dataclass(frozen=True)
class Batch:
    """A sampled minibatch as float32 torch tensors; scalars are (B,)."""

    obs: torch.Tensor  # (B, obs_dim)
    a_base: torch.Tensor  # (B, act_dim)
    a_res: torch.Tensor  # (B, act_dim)
    lam: torch.Tensor  # (B,)
    reward: torch.Tensor  # (B,)
    next_obs: torch.Tensor  # (B, obs_dim)
    a_base_next: torch.Tensor  # (B, act_dim)
    terminated: torch.Tensor  # (B,)


class ReplayBuffer:
    def __init__(self, capacity: int, obs_dim: int = 16, act_dim: int = 7, seed: int = 0):
        if capacity <= 0:
            raise ValueError(f"ReplayBuffer.capacity must be > 0, got {capacity!r}")
        self.capacity, self.obs_dim, self.act_dim = int(capacity), int(obs_dim), int(act_dim)
        shapes = self._shapes()
        self._data = {k: np.zeros((self.capacity, *shapes[k]), dtype=np.float32) for k in FIELDS}
        self.ptr = 0  # next row to write
        self.size = 0  # rows filled
        self.rng = np.random.default_rng(seed)

    def _shapes(self) -> dict[str, tuple[int, ...]]:
        o, a = (self.obs_dim,), (self.act_dim,)
        return {"obs": o, "a_base": a, "a_res": a, "lam": (), "reward": (), "next_obs": o,
                "a_base_next": a, "terminated": ()}

    def __len__(self) -> int:
        return self.size

    def add(self, obs, a_base, a_res, reward, next_obs, a_base_next, terminated, *, lam) -> None:
        """Append N transitions (one per env); N is obs.shape[0]. Scalars may be (N,) or float."""
        obs = np.asarray(obs, dtype=np.float32)
        n = obs.shape[0]
        if n > self.capacity:
            raise ValueError(f"ReplayBuffer.add: {n} transitions exceed the capacity {self.capacity}")
        values = dict(obs=obs, a_base=a_base, a_res=a_res, lam=lam, reward=reward, next_obs=next_obs,
                      a_base_next=a_base_next, terminated=terminated)
        shapes = self._shapes()
        idx = (self.ptr + np.arange(n)) % self.capacity  # wraps around: oldest rows are overwritten
        for k in FIELDS:
            v = np.broadcast_to(np.asarray(values[k], dtype=np.float32), (n, *shapes[k]))
            self._data[k][idx] = v
        self.ptr = int((self.ptr + n) % self.capacity)
        self.size = int(min(self.size + n, self.capacity))

    def sample(self, batch_size: int, device: str | torch.device = "cpu") -> Batch:
        """Uniform with replacement over the filled rows."""
        if self.size == 0:
            raise ValueError("ReplayBuffer.sample: the buffer is empty")
        idx = self.rng.integers(0, self.size, size=batch_size)
        return Batch(**{k: torch.as_tensor(self._data[k][idx], device=device) for k in FIELDS})

    def state_dict(self) -> dict:
        """Filled rows, write pointer and sampler state: enough for an exact resume."""
        return {
            "capacity": self.capacity, "obs_dim": self.obs_dim, "act_dim": self.act_dim,
            "ptr": self.ptr, "size": self.size, "rng": self.rng.bit_generator.state,
            **{k: self._data[k][: self.size].copy() for k in FIELDS},
        }

    def load_state_dict(self, state: dict) -> None:
        for k in ("capacity", "obs_dim", "act_dim"):
            if state[k] != getattr(self, k):
                raise ValueError(f"ReplayBuffer.load_state_dict: {k} is {state[k]} in the state, "
                                 f"{getattr(self, k)} here")
        self.ptr, self.size = int(state["ptr"]), int(state["size"])
        for k in FIELDS:
            self._data[k][:] = 0.0
            self._data[k][: self.size] = state[k]
        self.rng.bit_generator.state = state["rng"]
