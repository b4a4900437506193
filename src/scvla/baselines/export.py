"""`scvla export-lerobot`: our demonstrations as a LeRobotDataset, written by LeRobot's own writer.

    scvla export-lerobot --data data/demos/StackCube-v1          # -> exports/lerobot/StackCube-v1
    # any LeRobot user:  LeRobotDataset("scvla/StackCube-v1", root="exports/lerobot/StackCube-v1")
    scvla export-lerobot --data data/demos/StackCube-v1 data/demos/PlaceSphere-v1 --out exports/lerobot/two
    # several tasks in one dataset (multi-task): state vectors zero-padded to the widest task's, as in our
    # multi-task training; each episode keeps its task instruction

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

from scvla import checks
from scvla.baselines.lerobot_env import run_side
from scvla.data.format import load_dataset_episodes, load_manifest
from scvla.errors import ScvlaError
from scvla.io import on_fault

CONTROL_FPS = 20  # ManiSkill pd_ee_delta_pose: sim 100 Hz, control 20 Hz


@dataclass(frozen=True)
class ExportLeRobotConfig:
    """`scvla export-lerobot`: convert a `scvla demos` folder to a LeRobotDataset (LeRobot's own writer)."""

    data: tuple[Path, ...]
    """Demo folders made by `scvla demos` (e.g. data/demos/StackCube-v1); several: one multi-task dataset."""
    out: Path | None = None
    """Output root of the LeRobotDataset (default: exports/lerobot/<task>, or exports/lerobot/all for several)."""
    repo_id: str | None = None
    """Dataset id recorded in its metadata (default: scvla/<task> or scvla/all); nothing is uploaded."""
    overwrite: bool = False
    """Replace an existing export."""

    def __post_init__(self):
        if not self.data:
            raise ScvlaError("--data: pass at least one demo folder (data/demos/<task>)")
        for f in self.data:
            checks.input_dir("--data", f, "demo folder")
        if len(set(map(Path, self.data))) != len(self.data):
            raise ScvlaError(f"--data {' '.join(map(str, self.data))}: a folder is given twice; pass each once")
        checks.output_path("--out", self.out, "dir")

    def out_dir(self) -> Path:
        """--out, or exports/lerobot/<task> (exports/lerobot/all for several tasks), named from the manifests."""
        if self.out is not None:
            return Path(self.out)
        tasks = [load_manifest(f)["task"] for f in self.data]
        return Path("exports/lerobot") / (tasks[0] if len(tasks) == 1 else "all")


def episodes_npz(folders: list[Path], path: Path) -> tuple[list[str], int]:
    """Write the episodes of `folders` to one .npz for the LeRobot side; returns (tasks, episode count)."""
    loaded = [load_dataset_episodes(f, load_rgb=False) for f in folders]
    tasks = [m["task"] for m, _ in loaded]
    if len(set(tasks)) != len(tasks):
        raise ScvlaError(f"the demo folders {[str(f) for f in folders]} repeat a task: pass each task once")
    width = max(ep.state.shape[1] for _, eps in loaded for ep in eps)
    arrays, instructions, i = {}, [], 0
    for _, episodes in loaded:
        for ep in episodes:
            t = ep.length
            state = ep.state[:t].astype(np.float32)  # the observation each action was taken from
            arrays[f"state_{i}"] = np.pad(state, ((0, 0), (0, width - state.shape[1])))
            arrays[f"action_{i}"] = ep.actions.astype(np.float32)
            arrays[f"tcp_pose_{i}"] = ep.tcp_pose[:t].astype(np.float32)
            arrays[f"gripper_{i}"] = ep.gripper[:t].astype(np.float32).reshape(t)
            instructions.append(ep.instruction)
            i += 1
    np.savez(path, tasks=np.array(instructions), **arrays)
    return tasks, i


def export_lerobot(cfg: ExportLeRobotConfig) -> Path:
    folders = [Path(f) for f in cfg.data]
    if not folders:
        raise ScvlaError("no demo folder given: pass --data data/demos/<task> (one or more)")
    with tempfile.TemporaryDirectory(prefix="scvla-export-") as tmp:
        npz = Path(tmp) / "episodes.npz"
        with on_fault(npz):
            tasks, n = episodes_npz(folders, npz)
        name = tasks[0] if len(tasks) == 1 else "all"
        out = cfg.out_dir()
        if out.exists() and not cfg.overwrite:
            raise ScvlaError(f"{out} already exists: pass --overwrite to replace it, or choose another --out")
        repo_id = cfg.repo_id or f"scvla/{name}"
        out.parent.mkdir(parents=True, exist_ok=True)
        staging = out.parent / f".{out.name}.partial"
        shutil.rmtree(staging, ignore_errors=True)
        try:
            with on_fault(staging):  # LeRobot's writer runs in its own venv: its fault comes back as its last line
                res = run_side("dataset_io.py", "write", npz, staging, repo_id, CONTROL_FPS)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)  # half an export is never left for a reader
            raise
        if res["episodes"] != n:
            raise ScvlaError(f"LeRobot wrote {res['episodes']} episodes, expected {n}")
        with on_fault(out):
            if out.exists():
                shutil.rmtree(out)
            staging.rename(out)
    print(f"[export-lerobot] {', '.join(tasks)}: {res['episodes']} episodes, {res['frames']} frames -> {out} "
          f"(LeRobotDataset({repo_id!r}, root={str(out)!r}))")
    return out


__all__ = ["CONTROL_FPS", "ExportLeRobotConfig", "episodes_npz", "export_lerobot"]
