"""Normalisation statistics: computed once per dataset folder, saved beside it, and carried
inside checkpoints so training and inference use the same transforms.

    Stats       one quantity's per-dimension mean / std (poolable across folders)
    Normalizer  every transform a policy checkpoint carries (meta "normalizer"): state per task, action,
                proprio, delta-state
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scvla.data.state_features import raw_width, transform
from scvla.io import write_json_atomic

STD_FLOOR = 1e-2  # dims that barely move (e.g. rotation deltas of a top-down grasp) stay O(1)


@dataclass
class Stats:
    """Per-dimension mean / std and the count they came from (so stats can be pooled)."""

    mean: np.ndarray
    std: np.ndarray
    count: int

    @classmethod
    def of(cls, x: np.ndarray) -> "Stats":
        x = np.asarray(x, dtype=np.float64).reshape(len(x), -1)
        return cls(x.mean(0), x.std(0), len(x))

    def normalize(self, x: np.ndarray) -> np.ndarray:
        return ((x - self.mean) / np.maximum(self.std, STD_FLOOR)).astype(np.float32)

    def unnormalize(self, x: np.ndarray) -> np.ndarray:
        return (x * np.maximum(self.std, STD_FLOOR) + self.mean).astype(np.float32)

    def to_dict(self) -> dict:
        return dict(mean=self.mean.tolist(), std=self.std.tolist(), count=int(self.count))

    @classmethod
    def from_dict(cls, d: dict) -> "Stats":
        return cls(np.asarray(d["mean"], dtype=np.float64), np.asarray(d["std"], dtype=np.float64), int(d["count"]))

    @staticmethod
    def pool(parts: list["Stats"]) -> "Stats":
        """Exact mean / std of the union of the samples behind each part."""
        n = sum(p.count for p in parts)
        mean = sum(p.mean * p.count for p in parts) / n
        second = sum((p.std**2 + p.mean**2) * p.count for p in parts) / n
        return Stats(mean, np.sqrt(np.maximum(second - mean**2, 0.0)), n)


@dataclass
class Normalizer:
    """Everything needed to map raw values to the model's units and back."""

    tasks: list[str]
    state: dict[str, Stats]  # per task
    state_dim: int  # padded width
    action: Stats
    proprio: Stats
    delta_state: Stats
    state_features: str = "raw"  # `scvla.data.state_features`: what of the env's state vector the policy sees
    obs_history: int = 1  # state frames in the policy's input (`DatasetConfig.obs_history`)
    history_stride: int = 1  # env steps between them (1 when there is one frame)

    @property
    def input_dim(self) -> int:
        """Width of the policy's state input: `obs_history` padded frames."""
        return self.state_dim * self.obs_history

    def state_in(self, task: str, s: np.ndarray) -> np.ndarray:
        """The env's raw state vector -> the policy's normalised, padded state input."""
        x = self.state[task].normalize(transform(task, self.state_features, s))
        pad = self.state_dim - x.shape[-1]
        return np.concatenate([x, np.zeros((*x.shape[:-1], pad), np.float32)], -1) if pad else x

    def raw_state_width(self, task: str) -> int:
        """How many values the env's state vector of `task` must have for this normaliser."""
        return len(self.state[task].mean) if self.state_features == "raw" else raw_width(task)

    def to_dict(self) -> dict:
        return dict(
            tasks=self.tasks,
            state={k: v.to_dict() for k, v in self.state.items()},
            state_dim=self.state_dim,
            action=self.action.to_dict(),
            proprio=self.proprio.to_dict(),
            delta_state=self.delta_state.to_dict(),
            state_features=self.state_features,
            obs_history=self.obs_history,
            history_stride=self.history_stride,
        )

    @classmethod
    def from_dict(cls, d: dict) -> "Normalizer":
        return cls(
            tasks=list(d["tasks"]),
            state={k: Stats.from_dict(v) for k, v in d["state"].items()},
            state_dim=int(d["state_dim"]),
            action=Stats.from_dict(d["action"]),
            proprio=Stats.from_dict(d["proprio"]),
            delta_state=Stats.from_dict(d["delta_state"]),
            state_features=d.get("state_features", "raw"),  # checkpoints from before the option saw raw states
            obs_history=int(d.get("obs_history", 1)),  # ... and one frame
            history_stride=int(d.get("history_stride", 1)),
        )


def compute_folder_stats(episodes, ds_targets: list[np.ndarray]) -> dict[str, Stats]:
    """Stats of state, action, tcp pose + gripper (proprio) and delta-state over a dataset."""
    return dict(
        state=Stats.of(np.concatenate([e.state for e in episodes])),
        action=Stats.of(np.concatenate([e.actions for e in episodes])),
        proprio=Stats.of(np.concatenate([np.concatenate([e.tcp_pose, e.gripper[:, None]], 1) for e in episodes])),
        delta_state=Stats.of(np.concatenate(ds_targets)),
    )


def save_stats(path: Path, stats: dict[str, Stats], key: dict) -> None:
    write_json_atomic(path, dict(key=key, stats={k: v.to_dict() for k, v in stats.items()}))


def load_stats(path: Path, key: dict) -> dict[str, Stats] | None:
    """Saved stats if they exist, parse and were made with the same settings; else None."""
    try:
        d = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if d.get("key") != key:
        return None
    return {k: Stats.from_dict(v) for k, v in d["stats"].items()}
