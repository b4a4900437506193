"""Shared fixtures: real ManiSkill demonstrations made once per test session."""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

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


@pytest.fixture(scope="session")
def demo_root(tmp_path_factory) -> Path:
    """Two real motion-planned, pd_ee_delta_pose-converted demos of each paper task: the shipped sets' first two
    (`scvla.data.shipped`), installed in a second; the tests of planning itself plan with `plan=True`."""
    # SCVLA_TEST_DEMO_CACHE=/some/dir reuses demos across local runs (CI always makes them afresh).
    cache = os.environ.get("SCVLA_TEST_DEMO_CACHE")
    if cache:
        root = Path(cache)
    elif os.environ.get("PYTEST_XDIST_WORKER"):  # `make test`'s workers share one set, installed by the first
        root = tmp_path_factory.getbasetemp().parent / "shared_demos"
    else:
        root = tmp_path_factory.mktemp("demos")
    root.mkdir(parents=True, exist_ok=True)
    with open(root / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # the other worker waits, then finds every set finished (make_demos resumes)
        for task in PAPER_TASK_SPECS:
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

    if os.environ.get("PYTEST_XDIST_WORKER"):  # trained once for both workers: the second finds it finished
        root = tmp_path_factory.getbasetemp().parent / "shared_tiny_base"
        root.mkdir(parents=True, exist_ok=True)
    else:
        root = tmp_path_factory.mktemp("tiny_base")
    with open(root / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        return train_base(TrainBaseConfig(task="PlaceSphere-v1", data_root=place_sphere_demos.parent, out=root / "base",
                                          budget="tiny", progress=False,
                                          policy=PolicyConfig(dit_preset="tiny", state_tokens=2)))
