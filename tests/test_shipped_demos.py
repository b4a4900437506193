"""The demonstration sets the repository ships (`datasets/`): verified, installed instead of planned, and real."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

import scvla.data.demos as demos_mod
import scvla.data.shipped as shipped_mod
from scvla.cli import main
from scvla.data.demos import DemoConfig, make_demos
from scvla.data.format import demo_hash, load_dataset_episodes, load_manifest
from scvla.data.shipped import SHIPPED_ROOT, install_shipped, planned_note, shipped_folder, verified_hash
from scvla.envs import EnvConfig, make_env
from scvla.errors import ScvlaError
from scvla.profiles import get_profile

pytestmark = pytest.mark.sim  # one test replays a shipped demo in ManiSkill

SHIPPED = sorted(p.name for p in SHIPPED_ROOT.iterdir() if (p / "manifest.json").exists())


class _Planned(Exception):
    pass


@pytest.fixture
def no_planning(monkeypatch):
    """Planning would start a worker pool: make that raise, so a test knows whether it planned."""
    class NoPool:
        @staticmethod
        def get_context(*_a, **_k):
            raise _Planned("planned")
    monkeypatch.setattr(demos_mod, "mp", NoPool)  # the demos module's name only, not multiprocessing itself


def test_the_paper_tasks_ship_what_reproduce_asks_for():
    assert {"StackCube-v1", "PlaceSphere-v1", "LiftPegUpright-v1"} <= set(SHIPPED)
    n = get_profile("cpu").reproduce.demos
    for task in SHIPPED:
        m = load_manifest(SHIPPED_ROOT / task)
        assert (m["task"], m["num_episodes"], m["obs_mode"], m["config"]["seed_start"]) == (task, n, "state", 0)
        assert shipped_folder(task, n, "state", 0) == SHIPPED_ROOT / task
        # the dataset is the first N successful seeds: sorted, distinct
        seeds = [e["seed"] for e in m["episodes"]]
        assert seeds == sorted(set(seeds))


@pytest.mark.parametrize("task", SHIPPED)
def test_each_shipped_set_hashes_to_its_manifest(task, tmp_path):
    install_shipped(SHIPPED_ROOT / task, tmp_path / task)  # unpacks, and refuses a set that does not verify
    assert verified_hash(tmp_path / task) == load_manifest(SHIPPED_ROOT / task)["demo_hash"]


def test_other_requests_are_planned():
    assert shipped_folder("StackCube-v1", 101, "state", 0) is None  # more demos than are shipped
    assert shipped_folder("StackCube-v1", 100, "rgb", 0) is None  # camera frames are not shipped
    assert shipped_folder("StackCube-v1", 100, "state", 7) is None  # other seeds
    assert shipped_folder("PickCube-v1", 100, "state", 0) is None  # a task not shipped


def test_demos_install_the_shipped_set_without_planning(tmp_path, no_planning, capsys):
    out = tmp_path / "StackCube-v1"
    main(["demos", "--task", "StackCube-v1", "--num", "100", "--out", str(out)])
    said = capsys.readouterr()
    assert "installed the shipped set" in said.err and "100 demos" in said.out
    manifest, eps = load_dataset_episodes(out)
    shipped = load_manifest(SHIPPED_ROOT / "StackCube-v1")
    assert manifest["demo_hash"] == shipped["demo_hash"] and manifest["shipped_from"] == "datasets/StackCube-v1"
    assert len(eps) == 100 and not (out / "attempts.jsonl").exists()
    before = (out / "trajectories.h5").stat().st_mtime_ns
    make_demos(DemoConfig(task="StackCube-v1", num=100, out=out), progress=False)  # again: nothing to do
    assert (out / "trajectories.h5").stat().st_mtime_ns == before
    # the shipped demos are real on this machine: the first one's actions replay to its recorded end and succeed
    ep = eps[0]
    env = make_env(EnvConfig(task="StackCube-v1"))
    try:
        env.reset(seed=ep.seed)
        obs = env.set_state_dict(ep.env_state_init)
        np.testing.assert_allclose(obs["tcp_pose"], ep.tcp_pose[0], atol=1e-5)
        for a in ep.actions:
            obs, _, _, _, info = env.step(a)
        np.testing.assert_allclose(obs["tcp_pose"][:3], ep.tcp_pose[-1][:3], atol=1e-2)
        assert info["success"]
    finally:
        env.close()


def test_fewer_demos_are_the_shipped_sets_first_ones(tmp_path, no_planning, capsys):
    """`--num 3` installs the shipped set's first three: what planning three gave where the set was planned."""
    out = tmp_path / "StackCube-v1"
    main(["demos", "--task", "StackCube-v1", "--num", "3", "--out", str(out)])
    said = capsys.readouterr()
    assert "installed the first 3 demos of the shipped set" in said.err and "3 demos in" in said.out
    shipped = load_manifest(SHIPPED_ROOT / "StackCube-v1")
    install_shipped(SHIPPED_ROOT / "StackCube-v1", tmp_path / "whole")
    _, whole = load_dataset_episodes(tmp_path / "whole")
    manifest, eps = load_dataset_episodes(out)
    assert [e.seed for e in eps] == [e.seed for e in whole[:3]]
    assert manifest["demo_hash"] == demo_hash(whole[:3]) == verified_hash(out) != shipped["demo_hash"]
    assert manifest["subset_of"] == {"num_episodes": 100, "demo_hash": shipped["demo_hash"]}
    assert manifest["episodes"] == shipped["episodes"][:3] and manifest["config"]["num"] == 3
    assert manifest["stats"]["attempts"] == eps[-1].seed + 1 and manifest["stats"]["planner_success_rate"] is None
    for a, b in zip(eps, whole):
        np.testing.assert_array_equal(a.actions, b.actions)
    before = (out / "trajectories.h5").stat().st_mtime_ns
    make_demos(DemoConfig(task="StackCube-v1", num=3, out=out), progress=False)  # again: nothing to do
    assert (out / "trajectories.h5").stat().st_mtime_ns == before
    make_demos(DemoConfig(task="StackCube-v1", num=5, out=out), progress=False)  # more: the first five
    assert load_manifest(out)["demo_hash"] == demo_hash(whole[:5])
    make_demos(DemoConfig(task="StackCube-v1", num=100, out=out), progress=False)  # all: the shipped set itself
    assert load_manifest(out)["demo_hash"] == shipped["demo_hash"] and "subset_of" not in load_manifest(out)


def test_plan_plans_even_where_a_set_is_shipped(tmp_path, no_planning):
    with pytest.raises(_Planned):
        make_demos(DemoConfig(task="StackCube-v1", num=100, out=tmp_path / "d", plan=True), progress=False)


def test_a_tampered_shipped_set_is_refused_in_one_line(tmp_path, monkeypatch, no_planning):
    root = tmp_path / "datasets"
    shutil.copytree(SHIPPED_ROOT / "StackCube-v1", root / "StackCube-v1")
    mpath = root / "StackCube-v1" / "manifest.json"
    m = json.loads(mpath.read_text())
    mpath.write_text(json.dumps({**m, "demo_hash": "sha256:0000000000000000"}))
    monkeypatch.setattr(shipped_mod, "SHIPPED_ROOT", root)
    out = tmp_path / "out"
    with pytest.raises(ScvlaError, match="git checkout datasets/") as e:
        make_demos(DemoConfig(task="StackCube-v1", num=100, out=out), progress=False)
    assert "\n" not in str(e.value)
    assert not (out / "manifest.json").exists() and not (out / "trajectories.h5").exists()  # nothing half-installed
    mpath.write_text("{torn")
    with pytest.raises(ScvlaError, match="unreadable"):
        make_demos(DemoConfig(task="StackCube-v1", num=100, out=out), progress=False)


def test_a_set_planned_here_is_kept_and_named(tmp_path):
    folder = tmp_path / "StackCube-v1"
    folder.mkdir()
    (folder / "manifest.json").write_text(json.dumps({"demo_hash": "sha256:1111111111111111"}))
    note = planned_note(folder, SHIPPED_ROOT / "StackCube-v1")
    assert "planned on this machine" in note and "sha256:1111111111111111" in note and "delete" in note
    (folder / "manifest.json").write_text(json.dumps(load_manifest(SHIPPED_ROOT / "StackCube-v1")))
    assert planned_note(folder, SHIPPED_ROOT / "StackCube-v1") is None


def test_each_tasks_demos_close_the_gripper_to_the_command_the_task_registry_snaps_to(demo_root):
    """`--gripper binary | latch` execute `TaskSpec.gripper_closed`: it must be what the planner's demos command."""
    from scvla.envs.tasks import PAPER_TASK_SPECS

    for task, spec in PAPER_TASK_SPECS.items():
        _, episodes = load_dataset_episodes(demo_root / task, load_rgb=False)
        commands = np.unique(np.concatenate([ep.actions[:, -1] for ep in episodes]).round(4))
        assert commands.tolist() == pytest.approx([spec.gripper_closed, 1.0]), task
