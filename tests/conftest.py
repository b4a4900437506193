"""Shared fixtures: real ManiSkill demonstrations made once per test session."""

from __future__ import annotations

import csv
import fcntl
import json
import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import pytest
import torch

from scvla.data.demos import DemoConfig, make_demos
from scvla.envs.tasks import PAPER_TASK_SPECS

os.environ.setdefault("HF_HUB_OFFLINE", "1")
torch.set_num_threads(1)


def _have_lerobot() -> bool:
    from scvla.baselines.lerobot_env import lerobot_python
    from scvla.errors import ScvlaError

    try:
        lerobot_python()
        return True
    except ScvlaError:
        return False


# tests that need the isolated LeRobot venv (`make test-baselines` sets it up; `make test` skips them without it)
needs_lerobot = pytest.mark.skipif(not _have_lerobot(), reason="no LeRobot venv: run `make test-baselines`")


# `make test`'s two workers steal work from each other. Started first, the longest tests (whole commands, minutes or
# tens of seconds each) run beside the rest and the many short ones fill in at the end; collected in file order, the
# pipeline test started last and ran alone on one core for minutes. Lower runs earlier; the order is otherwise kept.
LONG_FIRST = {"tests/test_pipeline.py": 0, "tests/test_demos.py": 1, "tests/test_bench_contention.py": 1,
              "tests/test_crash_resume.py": 2}


def pytest_collection_modifyitems(config, items):
    items.sort(key=lambda item: LONG_FIRST.get(item.nodeid.split("::")[0], 3))


@contextmanager
def shared_root(tmp_path_factory, name: str, at: Path | None = None) -> Iterator[Path]:
    """A folder for a session fixture, held under a lock. Under `make test` both xdist workers get the same folder:
    the first builds what the fixture makes, the second waits and then finds it finished, so it is made once."""
    if at is not None:
        root = at
    elif os.environ.get("PYTEST_XDIST_WORKER"):
        root = tmp_path_factory.getbasetemp().parent / f"shared_{name}"
    else:
        root = tmp_path_factory.mktemp(name)
    root.mkdir(parents=True, exist_ok=True)
    with open(root / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield root


@pytest.fixture(scope="session")
def demo_root(tmp_path_factory) -> Path:
    """Two real motion-planned, pd_ee_delta_pose-converted demos of each paper task: the shipped sets' first two
    (`scvla.data.shipped`), installed in a second; the tests of planning itself plan with `plan=True`."""
    # SCVLA_TEST_DEMO_CACHE=/some/dir reuses demos across local runs (CI always makes them afresh).
    cache = os.environ.get("SCVLA_TEST_DEMO_CACHE")
    with shared_root(tmp_path_factory, "demos", at=Path(cache) if cache else None) as root:
        for task in PAPER_TASK_SPECS:  # the other worker waits, then finds every set finished (make_demos resumes)
            make_demos(DemoConfig(task=task, num=2, out=root / task, workers=2), progress=False)
    return root


@pytest.fixture(scope="session")
def place_sphere_demos(demo_root) -> Path:
    return demo_root / "PlaceSphere-v1"


@pytest.fixture(scope="session")
def tiny_base(place_sphere_demos, tmp_path_factory) -> Path:
    """A real tiny SPI base checkpoint on the PlaceSphere demos (Stage II and the server build on it; read only)."""
    from scvla.models.policy_config import PolicyConfig
    from scvla.train.base import TrainBaseConfig, train_base

    with shared_root(tmp_path_factory, "tiny_base") as root:  # trained once: a second call finds it finished
        return train_base(TrainBaseConfig(task="PlaceSphere-v1", data_root=place_sphere_demos.parent, out=root / "base",
                                          budget="tiny", progress=False,
                                          policy=PolicyConfig(dit_preset="tiny", state_tokens=2)))


def residual_cfg(base: Path, out: Path, **kw):
    """The tests' Stage II run: the `tiny` SAC budget (320 steps, updates after 64 warm-up transitions), 50-step
    episodes. `scvla train-residual --budget tiny --max-episode-steps 50` is the same run."""
    from scvla.train.residual import TrainResidualConfig

    return TrainResidualConfig(base=base, task="PlaceSphere-v1", budget="tiny", out=out, max_episode_steps=50,
                               progress=False, **kw)


@pytest.fixture(scope="session")
def residual_run(tiny_base, tmp_path_factory) -> dict:
    """A real residual run, made once per session and read only: a clean stop at 160 (its first checkpoint), then a
    resume of the same run to 320. `first` is what the checkpoint and logs held at 160 (kept in `first/`)."""
    from safetensors.torch import load_file

    from scvla.checkpoint import WEIGHTS, load_train_state
    from scvla.train.residual import train_residual

    with shared_root(tmp_path_factory, "residual_run") as root:
        out, snap = root / "run", root / "first"
        if not (root / "done").exists():
            shutil.rmtree(out, ignore_errors=True)
            shutil.rmtree(snap, ignore_errors=True)
            ckpt = train_residual(residual_cfg(tiny_base, out, total_steps=160))
            shutil.copytree(ckpt, snap / "checkpoint")
            for name in ("episodes.csv", "eval.csv"):
                shutil.copy2(out / name, snap / name)
            assert train_residual(residual_cfg(tiny_base, out, total_steps=320)) == ckpt
            (root / "done").touch()
    ckpt = out / "checkpoint"
    first = dict(meta=json.loads((snap / "checkpoint" / "config.json").read_text()),
                 state=load_train_state(snap / "checkpoint"), weights=load_file(str(snap / "checkpoint" / WEIGHTS)),
                 episodes=read_csv(snap / "episodes.csv"), eval=read_csv(snap / "eval.csv"))
    return dict(out=out, ckpt=ckpt, base=tiny_base, first=first)


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))
