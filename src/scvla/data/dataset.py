"""The training dataset: one or more demo folders -> per-frame samples for the SPI policy.

Each sample at frame t of an episode with T actions holds the observation, the
proprioceptive state, the next `action_horizon` actions (repeating the last one past the
episode end, with a mask), the progress target t / T and the delta-state target at
t' = t + H + delta (see `targets.py`). Values are normalised with statistics computed
once per folder and saved there (`norm_stats.json`). With several folders (multi-task)
action and delta-state statistics are pooled; each task keeps its own state statistics
and its state vector is zero-padded to the widest task.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from scvla.data import keys
from scvla.data.format import Episode, load_dataset_episodes
from scvla.data.normalize import Normalizer, Stats, compute_folder_stats, load_stats, save_stats
from scvla.data.state_features import STATE_FEATURES, StateFeatures, transform
from scvla.data.targets import delta_state, future_index, progress
from scvla.errors import ScvlaError

STATS_FILE = "norm_stats.json"


@dataclass(frozen=True)
class DatasetConfig:
    action_horizon: int = 16
    """Actions per chunk (the DiT's q_a tokens)."""
    ds_horizon: int = 5
    """H: the delta-state target looks H steps ahead (reference code: 5)."""
    ds_jitter: int = 1
    """D: t' = t + H + delta with delta ~ U{-D..D} during training (reference code: 1)."""
    use_rgb: bool = False
    state_features: StateFeatures = "raw"
    """What of the state vector the policy sees: 'raw' (ManiSkill's, the paper's recipe) or 'relative' (object
    offsets from the TCP and from each other, no joint angles or velocities; `scvla.data.state_features`)."""
    obs_history: int = 1
    """Beyond the paper: state frames the policy sees, oldest first (1: the current one, the paper's; 2: also the
    one `history_stride` steps back, as ManiSkill's and LeRobot's diffusion policies see two). Before an episode's
    first frame the first frame repeats, at training and at inference alike."""
    history_stride: int = 8
    """Env steps between the frames of `obs_history`. An SPI policy sees the observations it is queried with, one
    per chunk, so it re-plans every `history_stride` steps and must be evaluated with that `--execute` (8: the
    default period, `scvla.policies.base.SPI_EXECUTE`)."""

    def __post_init__(self):
        if self.action_horizon < 1:
            raise ScvlaError(f"--data.action-horizon {self.action_horizon}: must be >= 1")
        if self.state_features not in STATE_FEATURES:
            raise ScvlaError(f"--data.state-features {self.state_features!r}: use one of {', '.join(STATE_FEATURES)}")
        if self.obs_history < 1 or self.history_stride < 1:
            raise ScvlaError(f"--data.obs-history {self.obs_history}, --data.history-stride {self.history_stride}: "
                             "both must be >= 1 (1 frame: the paper's)")
        if self.ds_horizon < 1 or not (0 <= self.ds_jitter <= self.ds_horizon):
            raise ScvlaError(f"--data.ds-horizon {self.ds_horizon}, --data.ds-jitter {self.ds_jitter}: "
                             "need H >= 1 and 0 <= D <= H")


def _folder_stats(folder: Path, episodes: list[Episode], cfg: DatasetConfig) -> dict[str, Stats]:
    key = dict(ds_horizon=cfg.ds_horizon, seeds=[e.seed for e in episodes])
    stats = load_stats(folder / STATS_FILE, key)
    if stats is None:
        # Delta-state stats over every frame with the jitter-free future index.
        ds = [
            delta_state(e.tcp_pose[:-1], e.gripper[:-1], e.tcp_pose[f], e.gripper[f])
            for e in episodes
            for f in [future_index(np.arange(e.length), e.length, cfg.ds_horizon, 0, None)]
        ]
        stats = compute_folder_stats(episodes, ds)
        try:
            save_stats(folder / STATS_FILE, stats, key)
        except OSError:
            pass  # a read-only dataset still trains; the stats are recomputed next time
    return stats


class DemoDataset(Dataset):
    """Samples (episode, frame) pairs from one or more task folders."""

    def __init__(self, folders: list[str | Path], cfg: DatasetConfig = DatasetConfig(), seed: int = 0):
        if not folders:
            raise ScvlaError("no dataset folders given: pass at least one folder made by `scvla demos`")
        self.cfg = cfg
        self.rng = np.random.default_rng(seed)
        self.episodes: list[Episode] = []
        self.episode_task: list[int] = []
        self.manifests: list[dict] = []
        folder_stats = []
        for ti, folder in enumerate(folders):
            manifest, eps = load_dataset_episodes(folder, load_rgb=cfg.use_rgb)
            if cfg.use_rgb and eps[0].rgb is None:
                raise ScvlaError(f"{folder} has no camera frames: re-make it with `scvla demos --obs rgb`")
            self.manifests.append(manifest)
            stats = _folder_stats(Path(folder), eps, cfg)
            if cfg.state_features != "raw":  # the saved stats are of raw states; these features' are cheap to make
                stats["state"] = Stats.of(np.concatenate([transform(manifest["task"], cfg.state_features, e.state)
                                                          for e in eps]))
            folder_stats.append(stats)
            self.episodes += eps
            self.episode_task += [ti] * len(eps)
        self.tasks = [m["task"] for m in self.manifests]
        if len(set(self.tasks)) != len(self.tasks):
            raise ScvlaError(f"the same task appears twice among the folders: {self.tasks}")
        self.instructions = [m["instruction"] for m in self.manifests]
        self.normalizer = Normalizer(
            tasks=self.tasks,
            state={t: s["state"] for t, s in zip(self.tasks, folder_stats)},
            state_dim=max(len(s["state"].mean) for s in folder_stats),
            action=Stats.pool([s["action"] for s in folder_stats]),
            proprio=Stats.pool([s["proprio"] for s in folder_stats]),
            delta_state=Stats.pool([s["delta_state"] for s in folder_stats]),
            state_features=cfg.state_features,
            obs_history=cfg.obs_history,
            history_stride=cfg.history_stride if cfg.obs_history > 1 else 1,
        )
        # Pre-normalise once: __getitem__ only slices.
        n = self.normalizer
        self._state = [n.state_in(self.tasks[ti], e.state) for e, ti in zip(self.episodes, self.episode_task)]
        self._proprio = [n.proprio.normalize(np.concatenate([e.tcp_pose, e.gripper[:, None]], 1)) for e in self.episodes]
        self._actions = [n.action.normalize(e.actions) for e in self.episodes]
        self.index = np.array([(ei, t) for ei, e in enumerate(self.episodes) for t in range(e.length)], dtype=np.int64)
        # The same arrays end to end, for `batch`: frame f of episode e is row frame_start[e] + f (T+1 frames each),
        # action a is row action_start[e] + a (T each); the per-episode arrays above become views into them.
        self._lengths = np.array([e.length for e in self.episodes], dtype=np.int64)
        self._action_start = np.concatenate([[0], np.cumsum(self._lengths)[:-1]])
        self._frame_start = np.concatenate([[0], np.cumsum(self._lengths + 1)[:-1]])
        self._all_state = np.concatenate(self._state)
        self._all_proprio = np.concatenate(self._proprio)
        self._all_actions = np.concatenate(self._actions)
        self._state = np.split(self._all_state, self._frame_start[1:])
        self._proprio = np.split(self._all_proprio, self._frame_start[1:])
        self._actions = np.split(self._all_actions, self._action_start[1:])
        self._all_tcp = np.concatenate([e.tcp_pose for e in self.episodes])
        self._all_grip = np.concatenate([e.gripper for e in self.episodes])
        self._all_task = np.array(self.episode_task, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.index)

    def action_chunk(self, ei: int, t: int) -> tuple[np.ndarray, np.ndarray]:
        acts = self._actions[ei]
        idx = np.arange(t, t + self.cfg.action_horizon)
        mask = (idx < len(acts)).astype(np.float32)
        return acts[np.minimum(idx, len(acts) - 1)], mask

    def state_frames(self, ei: int, t: int) -> np.ndarray:
        """The policy's state input at frame t: `obs_history` normalised frames, oldest first, concatenated."""
        n = self.normalizer
        if n.obs_history == 1:
            return self._state[ei][t]
        idx = np.maximum(t - n.history_stride * np.arange(n.obs_history - 1, -1, -1), 0)
        return self._state[ei][idx].reshape(-1)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        ei, t = (int(v) for v in self.index[i])
        ep = self.episodes[ei]
        chunk, mask = self.action_chunk(ei, t)
        tf = int(future_index(t, ep.length, self.cfg.ds_horizon, self.cfg.ds_jitter, self.rng))
        ds = delta_state(ep.tcp_pose[t], ep.gripper[t], ep.tcp_pose[tf], ep.gripper[tf])
        out = {
            keys.STATE: torch.from_numpy(self.state_frames(ei, t)),
            keys.PROPRIO: torch.from_numpy(self._proprio[ei][t]),
            keys.ACTION: torch.from_numpy(chunk),
            keys.ACTION_MASK: torch.from_numpy(mask),
            keys.PROGRESS: torch.from_numpy(progress(t, ep.length).reshape(1)),
            keys.DELTA_STATE: torch.from_numpy(self.normalizer.delta_state.normalize(ds)),
            keys.TASK_INDEX: torch.tensor(self.episode_task[ei]),
            keys.EPISODE_INDEX: torch.tensor(ei),
            keys.FRAME_INDEX: torch.tensor(t),
        }
        if self.cfg.use_rgb:
            out[keys.RGB] = torch.from_numpy(ep.rgb[t])
        return out

    def batch(self, indices: np.ndarray) -> dict[str, torch.Tensor]:
        """`__getitem__` of each index, stacked, as array gathers instead of a Python loop (which took a tenth of a
        CPU training step). The same values and the same draws from `self.rng`, except that the batched float32
        rotation maths of the delta-state target rounds differently (~1e-6; `tests/test_dataset.py`)."""
        ei, t = self.index[np.asarray(indices, dtype=np.int64)].T
        n, h = self.normalizer, self.cfg.action_horizon
        length = self._lengths[ei]
        frames = self._frame_start[ei]
        if n.obs_history == 1:
            state = self._all_state[frames + t]
        else:
            back = n.history_stride * np.arange(n.obs_history - 1, -1, -1)
            state = self._all_state[frames[:, None] + np.maximum(t[:, None] - back, 0)].reshape(len(t), -1)
        a_idx = t[:, None] + np.arange(h)
        mask = (a_idx < length[:, None]).astype(np.float32)
        chunk = self._all_actions[self._action_start[ei][:, None] + np.minimum(a_idx, length[:, None] - 1)]
        tf = future_index(t, length, self.cfg.ds_horizon, self.cfg.ds_jitter, self.rng)
        now, fut = frames + t, frames + tf
        ds = delta_state(self._all_tcp[now], self._all_grip[now], self._all_tcp[fut], self._all_grip[fut])
        out = {
            keys.STATE: torch.from_numpy(state),
            keys.PROPRIO: torch.from_numpy(self._all_proprio[now]),
            keys.ACTION: torch.from_numpy(chunk),
            keys.ACTION_MASK: torch.from_numpy(mask),
            keys.PROGRESS: torch.from_numpy((t.astype(np.float32) / length.astype(np.float32))[:, None]),
            keys.DELTA_STATE: torch.from_numpy(self.normalizer.delta_state.normalize(ds)),
            keys.TASK_INDEX: torch.from_numpy(self._all_task[ei]),
            keys.EPISODE_INDEX: torch.from_numpy(ei.copy()),
            keys.FRAME_INDEX: torch.from_numpy(t.copy()),
        }
        if self.cfg.use_rgb:
            out[keys.RGB] = torch.from_numpy(np.stack([self.episodes[e].rgb[f] for e, f in zip(ei, t)]))
        return out
