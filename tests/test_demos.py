"""Real ManiSkill demonstrations end to end: planning, conversion, storage, resume, bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from scvla.cli import main
from scvla.data.demos import DemoConfig, make_demos
from scvla.data.format import load_dataset_episodes, load_manifest
from scvla.io import read_jsonl
from scvla.envs import EnvConfig, make_env
from scvla.envs.tasks import PAPER_TASK_SPECS
from scvla.errors import ScvlaError

pytestmark = pytest.mark.sim


@pytest.mark.parametrize("task", list(PAPER_TASK_SPECS))
def test_two_demos_per_task(demo_root, task):
    manifest, eps = load_dataset_episodes(demo_root / task)
    assert manifest["task"] == task and manifest["control_mode"] == "pd_ee_delta_pose"
    assert manifest["num_episodes"] == 2 and len(eps) == 2
    assert len({e.seed for e in eps}) == 2
    assert manifest["versions"]["mani-skill"] == "3.0.1"
    # the shipped set's first two (`scvla.data.shipped`): every seed up to the last kept one was tried
    assert manifest["shipped_from"] == f"datasets/{task}" and manifest["subset_of"]["num_episodes"] == 100
    assert manifest["stats"]["attempts"] == max(e.seed for e in eps) + 1
    for ep in eps:
        assert ep.success[-1], "every kept demo succeeds at its last step"
        assert ep.actions.shape == (ep.length, 7) and np.abs(ep.actions).max() <= 1.0 + 1e-6
        assert ep.state.shape[0] == ep.tcp_pose.shape[0] == ep.gripper.shape[0] == ep.length + 1
        assert ep.length < PAPER_TASK_SPECS[task].max_episode_steps
        np.testing.assert_allclose(np.linalg.norm(ep.tcp_pose[:, 3:], axis=1), 1.0, atol=1e-4)


def test_stored_actions_replay_to_the_same_states(place_sphere_demos):
    """The dataset is a faithful pd_ee_delta_pose trajectory: replaying it reproduces it."""
    _, eps = load_dataset_episodes(place_sphere_demos)
    ep = eps[0]
    env = make_env(EnvConfig(task="PlaceSphere-v1"))
    env.reset(seed=ep.seed)
    obs = env.set_state_dict(ep.env_state_init)
    np.testing.assert_allclose(obs["tcp_pose"], ep.tcp_pose[0], atol=1e-5)
    for t, a in enumerate(ep.actions):
        obs, _, _, _, info = env.step(a)
    np.testing.assert_allclose(obs["tcp_pose"][:3], ep.tcp_pose[-1][:3], atol=1e-3)
    assert info["success"]
    env.close()


def _demos_killed_after_first_episode(out: Path, num: int) -> None:
    """`scvla demos` in a subprocess, SIGKILLed as soon as its first episode file exists."""
    cmd = [sys.executable, "-m", "scvla.cli", "demos", "--task", "StackCube-v1", "--num", str(num),
           "--out", str(out), "--workers", "1", "--plan"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 180
    while time.time() < deadline and not list((out / "episodes").glob("*.h5")):
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


def _episodes_equal(a, b) -> None:
    assert a.seed == b.seed
    for name in ("actions", "state", "tcp_pose", "gripper", "qpos", "success"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=f"seed {a.seed}: {name}")


def test_killed_demos_resume_to_an_uninterrupted_run(tmp_path):
    """SIGKILL mid-run (and a torn attempt log), then the same command with another worker count: no episode lost,
    duplicated or re-made, and the episodes byte-identical to one uninterrupted run."""
    out = tmp_path / "StackCube-v1"
    _demos_killed_after_first_episode(out, num=2)
    first = sorted((out / "episodes").glob("*.h5"))
    assert first, "the run was killed before any episode was written"
    assert not (out / "manifest.json").exists(), "the run finished before it could be killed"
    with pytest.raises(ScvlaError, match="manifest.json is missing"):
        load_manifest(out)
    mtimes = {p.name: p.stat().st_mtime_ns for p in first}
    # The kill may land between an episode file's rename and its attempt record: make sure the test sees that
    # window every time by dropping the record of the last episode written (its file must still be kept).
    log = out / "attempts.jsonl"
    records = read_jsonl(log)
    last = int(first[-1].stem.split("_")[1])
    log.write_text("".join(json.dumps(r) + "\n" for r in records if r["seed"] != last))
    with open(log, "a") as f:
        f.write('{"seed": 99, "plann')  # a torn last line, as a crash can leave
    make_demos(DemoConfig(task="StackCube-v1", num=2, out=out, workers=2, plan=True), progress=False)
    manifest, eps = load_dataset_episodes(out)
    seeds = [e.seed for e in eps]
    assert len(seeds) == 2 and len(set(seeds)) == 2
    assert seeds == sorted(seeds)
    for p in first:  # the episode made before the kill was kept, not re-made
        assert p.stat().st_mtime_ns == mtimes[p.name]
    assert {int(p.stem.split("_")[1]) for p in first} <= set(seeds)
    # Asking again for the same number does nothing new.
    make_demos(DemoConfig(task="StackCube-v1", num=2, out=out, workers=1, plan=True), progress=False)
    assert [e.seed for e in load_dataset_episodes(out)[1]] == seeds
    # planned here in one go (the shipped set was planned on another CPU: other last bits, `scvla.data.shipped`)
    once = make_demos(DemoConfig(task="StackCube-v1", num=2, out=tmp_path / "once", workers=2, plan=True),
                      progress=False)
    fresh = load_dataset_episodes(once)
    assert [e.seed for e in fresh[1]] == seeds
    for x, y in zip(eps, fresh[1]):
        _episodes_equal(x, y)
    assert manifest["demo_hash"] == fresh[0]["demo_hash"]


def test_demos_do_not_depend_on_what_ran_before(tmp_path):
    """`--num 2` then `--num 4` into one folder equals one `--num 4` run split over two workers.

    PlaceSphere: its planner fails on some seeds (seed 3 is one), and a worker that ran other seeds first used to
    plan differently in the last float bits (so the episodes after differed by up to 0.01).
    """
    steps = tmp_path / "steps"
    make_demos(DemoConfig(task="PlaceSphere-v1", num=2, out=steps, workers=1, plan=True), progress=False)
    make_demos(DemoConfig(task="PlaceSphere-v1", num=4, out=steps, workers=1, plan=True), progress=False)
    once = make_demos(DemoConfig(task="PlaceSphere-v1", num=4, out=tmp_path / "once", workers=2, plan=True),
                      progress=False)
    (m_steps, a), (m_once, b) = load_dataset_episodes(steps), load_dataset_episodes(once)
    assert [e.seed for e in a] == [e.seed for e in b]
    for x, y in zip(a, b):
        _episodes_equal(x, y)
    assert m_steps["demo_hash"] == m_once["demo_hash"] and m_steps["demo_hash"].startswith("sha256:")


def _copy_dataset(src: Path, dst: Path) -> Path:
    dst.mkdir(parents=True)
    for name in ("manifest.json", "trajectories.h5"):
        (dst / name).write_bytes((src / name).read_bytes())
    return dst


def test_corrupt_and_wrong_datasets_fail_clearly(place_sphere_demos, tmp_path, capsys):
    bad = _copy_dataset(place_sphere_demos, tmp_path / "bad_manifest")
    (bad / "manifest.json").write_text("{not json")
    with pytest.raises(ScvlaError, match="manifest.json is corrupt"):
        load_dataset_episodes(bad)

    trunc = _copy_dataset(place_sphere_demos, tmp_path / "truncated_h5")
    data = (trunc / "trajectories.h5").read_bytes()
    (trunc / "trajectories.h5").write_bytes(data[: len(data) // 3])
    with pytest.raises(ScvlaError, match="trajectories.h5 is corrupt"):
        load_dataset_episodes(trunc)

    other = _copy_dataset(place_sphere_demos, tmp_path / "joint_pos")
    m = json.loads((other / "manifest.json").read_text())
    m["control_mode"] = "pd_joint_pos"
    (other / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ScvlaError, match="control mode is 'pd_joint_pos'"):
        load_dataset_episodes(other)

    empty = _copy_dataset(place_sphere_demos, tmp_path / "empty")
    m = json.loads((empty / "manifest.json").read_text())
    m["episodes"] = []
    (empty / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ScvlaError, match="no episodes"):
        load_dataset_episodes(empty)

    with pytest.raises(ScvlaError, match="does not exist"):
        load_dataset_episodes(tmp_path / "nowhere")

    with h5py.File(trunc / "trajectories.h5", "w") as f:
        f.create_group("traj_0")  # readable file, wrong content
    with pytest.raises(ScvlaError, match="trajectories.h5"):
        load_dataset_episodes(trunc)


def test_mixing_settings_in_one_folder_is_refused(place_sphere_demos, tmp_path):
    out = tmp_path / "mixed"
    (out / "episodes").mkdir(parents=True)
    (out / "settings.json").write_text((place_sphere_demos / "settings.json").read_text())
    with pytest.raises(ScvlaError, match="other settings"):
        make_demos(DemoConfig(task="PlaceSphere-v1", num=1, out=out, obs="rgb"), progress=False)


def test_cli_errors_are_one_line(capsys):
    assert main(["demos", "--task", "StackCub-v1", "--num", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "unknown task 'StackCub-v1'" in err and "Did you mean 'StackCube-v1'?" in err
    assert "PegInsertionSide-v1" in err


def test_rgb_demo_records_two_views(tmp_path):
    out = tmp_path / "rgb"
    # StackCube: its demos are the shortest of the four (~100 steps; every step renders two views)
    make_demos(DemoConfig(task="StackCube-v1", num=1, out=out, obs="rgb", camera_size=32, workers=1), progress=False)
    manifest, eps = load_dataset_episodes(out)
    assert manifest["obs_mode"] == "rgb"
    rgb = eps[0].rgb
    assert rgb.shape == (eps[0].length + 1, 2, 32, 32, 3) and rgb.dtype == np.uint8
    assert rgb.std() > 1.0, "camera frames are not blank"


def test_dart_demos_record_clean_corrections_of_perturbed_steps(demo_root, tmp_path):
    """`--action-noise`: the same seeds, states off the planned path, the noise drawn from the seed (pure)."""
    cfg = DemoConfig(task="StackCube-v1", num=1, out=tmp_path / "a", workers=1, action_noise=0.1)
    (m1, (noisy,)) = load_dataset_episodes(make_demos(cfg, progress=False))
    (m2, (again,)) = load_dataset_episodes(make_demos(DemoConfig(**{**cfg.__dict__, "out": tmp_path / "b"}),
                                                      progress=False))
    _, clean = load_dataset_episodes(demo_root / "StackCube-v1")
    assert noisy.seed == clean[0].seed and m1["demo_hash"] == m2["demo_hash"]
    _episodes_equal(noisy, again)
    n = min(noisy.length, clean[0].length)
    dev = np.abs(noisy.tcp_pose[:n, :3] - clean[0].tcp_pose[:n, :3]).max()
    assert 0.003 < dev < 0.05, dev  # pushed off the path by millimetres to centimetres, and brought back
    assert noisy.success[-1]
    assert json.loads((tmp_path / "a" / "settings.json").read_text())["action_noise"] == 0.1
    assert DemoConfig(task="StackCube-v1", action_noise=0.1).folder() == Path("data/demos_dart0.1/StackCube-v1")
    with pytest.raises(ScvlaError, match="--action-noise"):
        DemoConfig(task="StackCube-v1", action_noise=-0.1)
