"""`scvla export-lerobot`: our demonstrations as a LeRobotDataset, written by LeRobot's own writer.

    scvla export-lerobot --data data/demos/StackCube-v1          # -> exports/lerobot/StackCube-v1
    # any LeRobot user:  LeRobotDataset("scvla/StackCube-v1", root="exports/lerobot/StackCube-v1")

One LeRobot frame per action: observation.state (the ManiSkill state vector our policies use, also as
observation.environment_state, which ACT needs), observation.tcp_pose, observation.gripper, action
(pd_ee_delta_pose, 7-d) and the task instruction; 20 fps (the controller's rate). The folder is written
next to its final place and renamed when complete, so an interrupted export leaves nothing half-made.
"""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scvla.baselines.lerobot_env import run_side
from scvla.data.format import load_dataset_episodes
from scvla.errors import ScvlaError

CONTROL_FPS = 20  # ManiSkill pd_ee_delta_pose: sim 100 Hz, control 20 Hz


@dataclass(frozen=True)
class ExportLeRobotConfig:
    """`scvla export-lerobot`: convert a `scvla demos` folder to a LeRobotDataset (LeRobot's own writer)."""

    data: Path
    """A demo folder made by `scvla demos` (e.g. data/demos/StackCube-v1)."""
    out: Path | None = None
    """Output root of the LeRobotDataset (default: exports/lerobot/<task>)."""
    repo_id: str | None = None
    """Dataset id recorded in its metadata (default: scvla/<task>); nothing is uploaded."""
    overwrite: bool = False
    """Replace an existing export."""


def episodes_npz(folder: Path, path: Path) -> tuple[dict, int]:
    manifest, episodes = load_dataset_episodes(folder, load_rgb=False)
    arrays = {"tasks": np.array([ep.instruction for ep in episodes])}
    for i, ep in enumerate(episodes):
        t = ep.length
        arrays[f"state_{i}"] = ep.state[:t].astype(np.float32)  # the observation each action was taken from
        arrays[f"action_{i}"] = ep.actions.astype(np.float32)
        arrays[f"tcp_pose_{i}"] = ep.tcp_pose[:t].astype(np.float32)
        arrays[f"gripper_{i}"] = ep.gripper[:t].astype(np.float32).reshape(t)
    np.savez(path, **arrays)
    return manifest, len(episodes)


def export_lerobot(cfg: ExportLeRobotConfig) -> Path:
    manifest, n = None, 0
    with tempfile.TemporaryDirectory(prefix="scvla-export-") as tmp:
        npz = Path(tmp) / "episodes.npz"
        manifest, n = episodes_npz(Path(cfg.data), npz)
        task = manifest["task"]
        out = Path(cfg.out or Path("exports/lerobot") / task)
        if out.exists() and not cfg.overwrite:
            raise ScvlaError(f"{out} already exists: pass --overwrite to replace it, or choose another --out")
        repo_id = cfg.repo_id or f"scvla/{task}"
        out.parent.mkdir(parents=True, exist_ok=True)
        staging = out.parent / f".{out.name}.partial"
        shutil.rmtree(staging, ignore_errors=True)
        res = run_side("dataset_io.py", "write", npz, staging, repo_id, CONTROL_FPS)
        if res["episodes"] != n:
            raise ScvlaError(f"LeRobot wrote {res['episodes']} episodes, expected {n}")
        if out.exists():
            shutil.rmtree(out)
        staging.rename(out)
    print(f"[export-lerobot] {task}: {res['episodes']} episodes, {res['frames']} frames -> {out} "
          f"(LeRobotDataset({repo_id!r}, root={str(out)!r}))")
    return out


__all__ = ["CONTROL_FPS", "ExportLeRobotConfig", "episodes_npz", "export_lerobot"]
