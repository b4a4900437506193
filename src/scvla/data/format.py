"""The on-disk demonstration format: ManiSkill-style HDF5 trajectories plus a JSON manifest.

    DIR/trajectories.h5    groups traj_0 .. traj_{N-1}, each with
                             actions (T, 7)            pd_ee_delta_pose actions
                             obs/state (T+1, D)        robot + object state
                             obs/rgb (T+1, V, H, W, 3) camera frames (rgb datasets only)
                             tcp_pose (T+1, 7)         TCP position + quaternion wxyz, world frame
                             gripper (T+1,)            gripper opening
                             qpos (T+1, 9)
                             success, terminated, truncated (T,)
                             env_state_init/...        simulator state at t = 0 (for replays)
                           attrs: seed, length, instruction
    DIR/manifest.json      episodes (id, seed, length), control mode, obs mode, versions, stats
    DIR/episodes/          per-episode files written while collecting (resume points)
    DIR/attempts.jsonl     one line per attempted seed (resume log)
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from scvla.errors import ScvlaError, is_environment_fault
from scvla.io import atomic_path

FORMAT_VERSION = 1
CONTROL_MODE = "pd_ee_delta_pose"
TRAJ_FILE = "trajectories.h5"
MANIFEST_FILE = "manifest.json"


@dataclass
class Episode:
    """One demonstration in memory (numpy arrays; T actions, T+1 frames)."""

    seed: int
    actions: np.ndarray
    state: np.ndarray
    tcp_pose: np.ndarray
    gripper: np.ndarray
    qpos: np.ndarray
    success: np.ndarray
    env_state_init: dict
    instruction: str
    rgb: np.ndarray | None = None

    @property
    def length(self) -> int:
        return len(self.actions)


def _write_nested(group: h5py.Group, d: dict) -> None:
    for k, v in d.items():
        if isinstance(v, dict):
            _write_nested(group.create_group(k), v)
        else:
            group.create_dataset(k, data=np.asarray(v.detach().cpu().numpy() if hasattr(v, "detach") else v))


def _read_nested(group: h5py.Group) -> dict:
    return {k: (_read_nested(v) if isinstance(v, h5py.Group) else v[()]) for k, v in group.items()}


def write_episode(group: h5py.Group, ep: Episode) -> None:
    group.attrs["seed"] = ep.seed
    group.attrs["length"] = ep.length
    group.attrs["instruction"] = ep.instruction
    group.create_dataset("actions", data=ep.actions.astype(np.float32))
    obs = group.create_group("obs")
    obs.create_dataset("state", data=ep.state.astype(np.float32))
    if ep.rgb is not None:
        obs.create_dataset("rgb", data=ep.rgb, compression="lzf", chunks=(1, *ep.rgb.shape[1:]))
    group.create_dataset("tcp_pose", data=ep.tcp_pose.astype(np.float32))
    group.create_dataset("gripper", data=ep.gripper.astype(np.float32))
    group.create_dataset("qpos", data=ep.qpos.astype(np.float32))
    group.create_dataset("success", data=ep.success.astype(bool))
    group.create_dataset("terminated", data=ep.success.astype(bool))
    group.create_dataset("truncated", data=np.zeros(ep.length, dtype=bool))
    _write_nested(group.create_group("env_state_init"), ep.env_state_init)


def read_episode(group: h5py.Group, load_rgb: bool = True) -> Episode:
    obs = group["obs"]
    return Episode(
        seed=int(group.attrs["seed"]),
        actions=group["actions"][()],
        state=obs["state"][()],
        tcp_pose=group["tcp_pose"][()],
        gripper=group["gripper"][()],
        qpos=group["qpos"][()],
        success=group["success"][()],
        env_state_init=_read_nested(group["env_state_init"]),
        instruction=str(group.attrs["instruction"]),
        rgb=obs["rgb"][()] if (load_rgb and "rgb" in obs) else None,
    )


def save_episode_file(path: Path, ep: Episode) -> None:
    """One episode in its own file, written atomically (the resume unit while collecting)."""
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            write_episode(f.create_group("traj_0"), ep)


def load_episode_file(path: Path) -> Episode | None:
    """The episode in `path`, or None if the file is unreadable (it is then re-made); a failing disk is raised,
    not taken for a bad file."""
    try:
        with h5py.File(path, "r") as f:
            return read_episode(f["traj_0"])
    except Exception as e:
        if is_environment_fault(e) and Path(path).exists():
            raise
        return None


class DemoHasher:
    """Content hash of a demonstration set: seeds, actions and every recorded frame, in order.

    Two folders with the same hash hold the same demonstrations whatever their file bytes
    (HDF5 layout, timestamps); results trained on different hashes are not comparable.
    Fed one episode at a time, so an rgb dataset never has to sit in memory whole.
    """

    def __init__(self):
        self._h = hashlib.sha256()

    def update(self, ep: Episode) -> None:
        self._h.update(np.int64(ep.seed).tobytes())
        for arr in (ep.actions, ep.state, ep.tcp_pose, ep.gripper, ep.qpos, ep.success, ep.rgb):
            if arr is not None:
                a = np.ascontiguousarray(arr)
                self._h.update(str((a.dtype.str, a.shape)).encode())
                self._h.update(a.tobytes())

    def hexdigest(self) -> str:
        return "sha256:" + self._h.hexdigest()[:16]


def demo_hash(episodes) -> str:
    hasher = DemoHasher()
    for ep in episodes:
        hasher.update(ep)
    return hasher.hexdigest()


# -- reading a finished dataset ---------------------------------------------------------
def load_manifest(folder: str | Path) -> dict:
    """Read and check a dataset's manifest; every problem is one clear ScvlaError."""
    folder = Path(folder)
    mpath = folder / MANIFEST_FILE
    if not folder.is_dir():
        raise ScvlaError(f"dataset folder {folder} does not exist: make it with `scvla demos --task T --out {folder}`")
    if not mpath.exists():
        raise ScvlaError(
            f"{mpath} is missing: the dataset is incomplete; re-run `scvla demos` with the same --out to finish it"
        )
    try:
        manifest = json.loads(mpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ScvlaError(f"{mpath} is corrupt ({e.msg if hasattr(e, 'msg') else e}): delete it and re-run `scvla demos`") from None
    for key in ("task", "control_mode", "episodes", "format_version"):
        if key not in manifest:
            raise ScvlaError(f"{mpath} has no {key!r} field: it was not written by `scvla demos`; re-make the dataset")
    if manifest["control_mode"] != CONTROL_MODE:
        raise ScvlaError(
            f"{mpath}: dataset control mode is {manifest['control_mode']!r} but scvla needs {CONTROL_MODE!r}; "
            "re-make it with `scvla demos`"
        )
    if manifest["format_version"] != FORMAT_VERSION:
        raise ScvlaError(f"{mpath}: format version {manifest['format_version']} (expected {FORMAT_VERSION}); re-make the dataset")
    if not manifest["episodes"]:
        raise ScvlaError(f"{mpath}: the dataset has no episodes; re-make it with `scvla demos --num N`")
    return manifest


def check_manifest(folder: str | Path, task: str | None = None, obs_mode: str | None = None) -> dict:
    """The folder's manifest, checked against what the command asks for (task, observation mode)."""
    manifest = load_manifest(folder)
    mpath = Path(folder) / MANIFEST_FILE
    if task is not None and manifest["task"] != task:
        raise ScvlaError(f"{mpath} holds {manifest['task']} demonstrations, not {task}: point --data-root at a folder "
                         f"whose {task}/ holds that task's demos (made by `scvla demos --task {task}`)")
    if obs_mode is not None and manifest.get("obs_mode") != obs_mode:
        raise ScvlaError(f"{mpath} was recorded with obs mode {manifest.get('obs_mode')!r}, but this needs "
                         f"{obs_mode!r}: re-make it with `scvla demos --task {manifest['task']} --obs {obs_mode}`")
    return manifest


def load_dataset_episodes(folder: str | Path, load_rgb: bool = True) -> tuple[dict, list[Episode]]:
    """All episodes of a finished dataset folder, checked against its manifest."""
    folder = Path(folder)
    manifest = load_manifest(folder)
    tpath = folder / TRAJ_FILE
    if not tpath.exists():
        raise ScvlaError(f"{tpath} is missing: re-run `scvla demos` with --out {folder} to rebuild it")
    try:
        with h5py.File(tpath, "r") as f:
            episodes = []
            for rec in manifest["episodes"]:
                key = f"traj_{rec['episode_id']}"
                if key not in f:
                    raise ScvlaError(f"{tpath} has no {key} listed in the manifest: the dataset is inconsistent; re-make it")
                ep = read_episode(f[key], load_rgb=load_rgb)
                if ep.length != rec["length"] or ep.state.shape[0] != ep.length + 1:
                    raise ScvlaError(f"{tpath}:{key} has {ep.length} steps but the manifest says {rec['length']}; re-make the dataset")
                episodes.append(ep)
    except ScvlaError:
        raise
    except (OSError, KeyError, ValueError) as e:
        raise ScvlaError(f"{tpath} is corrupt or unreadable ({type(e).__name__}: {e}); delete it and re-run `scvla demos`") from None
    return manifest, episodes
