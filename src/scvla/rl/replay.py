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
    ended       ()     1.0 if the episode ended at t+1 for any reason (terminated or truncated)
    decision    ()     1.0 if a_res was drawn at t; 0.0 where it was held from an earlier step (`residual_hold`)

The buffer owns its sampling generator (seeded), and `state_dict()` carries its state,
so a resumed run samples the same batches.

n-step returns (`sample(..., n_step=n)`, beyond the paper): rows are added N envs at a time, so an env's next
transition is N rows on. Row t's target sums r_t .. r_{t+m-1} discounted, m = n or fewer where its episode
ends or the newest row is reached, and bootstraps from row t+m-1's next_obs with gamma^m (`Batch.discount`).

Decision targets (`sample_decisions`, a residual held per chunk): only decision rows are sampled, and
each one's window runs to the row before its env's next decision (or its episode's end): the chunk's discounted
reward sum, bootstrapped at the next decision's o_w with gamma^m. A window the newest row cuts short bootstraps
from inside its chunk (rare: one chunk per env in flight).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

FIELDS = ("obs", "a_base", "a_res", "lam", "reward", "next_obs", "a_base_next", "terminated", "ended", "decision")
MAX_HOLD = 64  # longest decision window walked (a chunk holds at most 16 actions)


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
    discount: torch.Tensor | None = None  # (B,) gamma^m of an n-step target; None: one step, the learner's gamma


class ReplayBuffer:
    def __init__(self, capacity: int, obs_dim: int = 16, act_dim: int = 7, seed: int = 0):
        if capacity <= 0:
            raise ValueError(f"ReplayBuffer.capacity must be > 0, got {capacity!r}")
        self.capacity, self.obs_dim, self.act_dim = int(capacity), int(obs_dim), int(act_dim)
        shapes = self._shapes()
        self._data = {k: np.zeros((self.capacity, *shapes[k]), dtype=np.float32) for k in FIELDS}
        self.ptr = 0  # next row to write
        self.size = 0  # rows filled
        self.stride = 0  # transitions per add (one per env): an env's next transition is this many rows on
        self.rng = np.random.default_rng(seed)

    def _shapes(self) -> dict[str, tuple[int, ...]]:
        o, a = (self.obs_dim,), (self.act_dim,)
        return {"obs": o, "a_base": a, "a_res": a, "lam": (), "reward": (), "next_obs": o,
                "a_base_next": a, "terminated": (), "ended": (), "decision": ()}

    def __len__(self) -> int:
        return self.size

    def add(self, obs, a_base, a_res, reward, next_obs, a_base_next, terminated, *, lam, ended=None,
            decision=1.0) -> None:
        """Append N transitions (one per env; n-step targets need the same N every call); N is obs.shape[0].
        Scalars may be (N,) or float. `ended`: the episode ended at t+1 (terminated or truncated); default: `terminated`.
        `decision`: a_res was drawn at t (default), not held."""
        obs = np.asarray(obs, dtype=np.float32)
        n = obs.shape[0]
        if n > self.capacity:
            raise ValueError(f"ReplayBuffer.add: {n} transitions exceed the capacity {self.capacity}")
        self.stride = n if self.stride in (0, n) else -1  # -1: adds of different sizes, no n-step windows
        values = dict(obs=obs, a_base=a_base, a_res=a_res, lam=lam, reward=reward, next_obs=next_obs,
                      a_base_next=a_base_next, terminated=terminated,
                      ended=terminated if ended is None else ended, decision=decision)
        shapes = self._shapes()
        idx = (self.ptr + np.arange(n)) % self.capacity  # wraps around: oldest rows are overwritten
        for k in FIELDS:
            v = np.broadcast_to(np.asarray(values[k], dtype=np.float32), (n, *shapes[k]))
            self._data[k][idx] = v
        self.ptr = int((self.ptr + n) % self.capacity)
        self.size = int(min(self.size + n, self.capacity))

    def sample(self, batch_size: int, device: str | torch.device = "cpu", n_step: int = 1,
               gamma: float = 1.0) -> Batch:
        """Uniform with replacement over the filled rows; n_step > 1: n-step targets (module docstring)."""
        if self.size == 0:
            raise ValueError("ReplayBuffer.sample: the buffer is empty")
        idx = self.rng.integers(0, self.size, size=batch_size)
        if n_step == 1:
            return Batch(**{k: torch.as_tensor(self._data[k][idx], device=device) for k in FIELDS
                            if k not in ("ended", "decision")})
        return self.n_step_batch(idx, n_step, gamma, device)

    def sample_decisions(self, batch_size: int, gamma: float, device: str | torch.device = "cpu") -> Batch:
        """Uniform with replacement over the decision rows, each with its chunk's target (module docstring)."""
        rows = np.flatnonzero(self._data["decision"][: self.size])
        if len(rows) == 0:
            raise ValueError("ReplayBuffer.sample_decisions: no decision rows in the buffer")
        return self.n_step_batch(rows[self.rng.integers(0, len(rows), size=batch_size)], MAX_HOLD, gamma, device,
                                 until_decision=True)

    def n_step_batch(self, idx: np.ndarray, n_step: int, gamma: float, device: str | torch.device = "cpu",
                     until_decision: bool = False) -> Batch:
        """Rows `idx` with n-step rewards, bootstrap inputs from the window's last row and discounts gamma^m;
        `until_decision`: each window also closes before its env's next decision row."""
        d, stride = self._data, self.stride
        if stride <= 0:
            raise ValueError("ReplayBuffer.n_step_batch: needs rows added the same number (one per env) at a time"
                             + (" (none added since the buffer was made or loaded)" if stride == 0 else ""))
        newest = (self.ptr - 1 - idx) % self.capacity  # rows from each sampled row to the newest one
        ret = np.zeros(len(idx), dtype=np.float64)
        disc = np.ones(len(idx), dtype=np.float64)
        last, alive = idx.copy(), np.ones(len(idx), dtype=bool)
        for k in range(n_step):
            j = (idx + k * stride) % self.capacity
            ok = alive & (k * stride <= newest)
            if until_decision and k > 0:
                ok &= d["decision"][j] == 0
            ret += np.where(ok, disc * d["reward"][j], 0.0)
            disc = np.where(ok, disc * gamma, disc)
            last = np.where(ok, j, last)
            alive = ok & (d["ended"][j] == 0)
        t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32), device=device)  # noqa: E731
        return Batch(obs=t(d["obs"][idx]), a_base=t(d["a_base"][idx]), a_res=t(d["a_res"][idx]), lam=t(d["lam"][idx]),
                     reward=t(ret), next_obs=t(d["next_obs"][last]), a_base_next=t(d["a_base_next"][last]),
                     terminated=t(d["terminated"][last]), discount=t(disc))

    def end_episodes_in_flight(self) -> None:
        """Mark the newest row of every env as an episode end (a resumed run restarts its envs, so the next rows
        belong to new episodes and no n-step window may run across)."""
        for k in range(min(self.stride, self.size)):
            self._data["ended"][(self.ptr - 1 - k) % self.capacity] = 1.0

    def state_dict(self) -> dict:
        """Filled rows, write pointer and sampler state: enough for an exact resume."""
        return {
            "capacity": self.capacity, "obs_dim": self.obs_dim, "act_dim": self.act_dim,
            "ptr": self.ptr, "size": self.size, "stride": self.stride, "rng": self.rng.bit_generator.state,
            **{k: self._data[k][: self.size].copy() for k in FIELDS},
        }

    def load_state_dict(self, state: dict) -> None:
        for k in ("capacity", "obs_dim", "act_dim"):
            if state[k] != getattr(self, k):
                raise ValueError(f"ReplayBuffer.load_state_dict: {k} is {state[k]} in the state, "
                                 f"{getattr(self, k)} here")
        self.ptr, self.size = int(state["ptr"]), int(state["size"])
        self.stride = int(state.get("stride", 0))  # older states: set again by the next add
        for k in FIELDS:
            self._data[k][:] = 0.0
            # older states have no `ended`: truncations unknown there, their terminations stand in,
            # and no `decision`: every row was one (a residual drawn each step)
            self._data[k][: self.size] = state[k] if k in state else (
                1.0 if k == "decision" else state["terminated"])
        self.rng.bit_generator.state = state["rng"]
