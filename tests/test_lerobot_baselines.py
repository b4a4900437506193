"""LeRobot's Diffusion Policy and ACT, trained by `lerobot-train` on our demos and run by our harness.

Needs the isolated LeRobot venv (`make test-baselines` sets it up); plain `make test` skips these when it is
absent. Real runs: a 200-step training of each policy on two PlaceSphere demos, then closed-loop ManiSkill
episodes through the policy server (one LeRobot `select_action` per env step)."""

import json

import numpy as np
import pytest

from scvla.baselines.lerobot_policy import LeRobotPolicy
from scvla.baselines.train_lerobot import TrainLeRobotConfig, train_lerobot
from scvla.checkpoint import read_meta
from scvla.cli import main
from tests.conftest import needs_lerobot
from scvla.envs.factory import EnvConfig, ScvlaEnv
from scvla.errors import ScvlaError
from scvla.eval.rollout import EvalConfig, run_eval

pytestmark = pytest.mark.e2e



@needs_lerobot
@pytest.mark.parametrize("policy,execute", [("diffusion", 8), ("act", 20)])
def test_short_lerobot_training_runs_in_the_harness(policy, execute, demo_root, tmp_path):
    cfg = TrainLeRobotConfig(task="PlaceSphere-v1", policy=policy, budget="tiny", data_root=demo_root,
                             export_root=tmp_path / "exports", out=tmp_path / "run", progress=False)
    ckpt = train_lerobot(cfg)
    meta = read_meta(ckpt)
    assert meta["kind"] == "lerobot" and meta["policy_type"] == policy and meta["step"] == 200
    assert meta["n_action_steps"] == execute and meta["tasks"] == ["PlaceSphere-v1"]
    assert meta["demo_hash"] == json.loads((demo_root / "PlaceSphere-v1" / "manifest.json").read_text())["demo_hash"]
    assert (tmp_path / "exports" / "PlaceSphere-v1" / "scvla_source.json").exists()

    # LeRobot's own action queue is what runs: a new chunk exactly every n_action_steps env steps
    env = ScvlaEnv(EnvConfig(task="PlaceSphere-v1"))
    pol = LeRobotPolicy(ckpt, "PlaceSphere-v1")
    pol.reset()
    obs, _ = env.reset(seed=1_000_000)
    planned, actions = [], []
    for _ in range(2 * execute):
        out = pol.infer(obs)
        a, p = out["actions"][0], bool(out["planned"])
        planned.append(p)
        actions.append(a)
        obs, *_ = env.step(a)
    assert [i for i, p in enumerate(planned) if p] == [0, execute]
    assert np.isfinite(actions).all() and np.array(actions).shape == (2 * execute, 7)

    def episode(seed: int) -> np.ndarray:  # what the harness does per episode, then two chunks' actions
        pol.reset()
        pol.reseed(seed)
        obs, _ = env.reset_fresh(seed)
        acts = []
        for _ in range(2 * execute):
            acts.append(pol.infer(obs)["actions"][0])
            obs, *_ = env.step(acts[-1])
        return np.array(acts)

    # an episode is a pure function of its seed (DP's sampling noise too), whatever ran before it
    first, _, again = episode(3_000_000), episode(3_000_001), episode(3_000_000)
    np.testing.assert_array_equal(first, again)
    pol.close()
    env.close()

    out = tmp_path / "eval.json"
    res = run_eval(EvalConfig(checkpoint=ckpt, task="PlaceSphere-v1", episodes=2, workers=1, max_episode_steps=60,
                              progress=False, out=out))
    stored = json.loads(out.read_text())
    assert stored["policy"]["kind"] == "lerobot" and stored["config"]["execute"] == execute
    assert stored["policy"]["demo_hash"] == meta["demo_hash"]  # the row is compared on the demo set it was trained on
    assert stored["policy"]["train_seconds"] == meta["seconds_last_session"]  # the compute the row states
    assert [e["seed"] for e in stored["episodes"]] == [1_000_000, 1_000_001]
    assert stored["summary"]["episodes"] == 2 and stored["summary"] == res["summary"]
    assert all(e["success"] or e["length"] == 60 for e in stored["episodes"])

    # finished: a re-run is a no-op; a lost checkpoint folder is rebuilt from LeRobot's last checkpoint (resume)
    log = (tmp_path / "run" / "lerobot_train.log").stat().st_size
    train_lerobot(cfg)
    assert (tmp_path / "run" / "lerobot_train.log").stat().st_size == log
    import shutil

    (ckpt / "config.json").write_text("{torn")  # a half-written checkpoint is rebuilt from LeRobot's last one
    assert read_meta(train_lerobot(cfg))["step"] == 200
    assert "--resume=true" in (tmp_path / "run" / "lerobot_train.log").read_text()
    with pytest.raises(ScvlaError, match="holds a .* run of 200 steps"):  # a changed budget is not silently ignored
        shutil.rmtree(ckpt)
        train_lerobot(TrainLeRobotConfig(**{**cfg.__dict__, "steps": 300}))


def test_lerobot_bad_input_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("SCVLA_LEROBOT_VENV", str(tmp_path / "no-venv"))
    assert main(["train-lerobot", "--task", "PlaceSphere-v1", "--data-root", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err  # no demos: says how to make them
    (tmp_path / "ckpt").mkdir()
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps({"kind": "lerobot", "checkpoint_format": 1}))
    with pytest.raises(ScvlaError, match="no LeRobot policy"):
        LeRobotPolicy(tmp_path / "ckpt", "PlaceSphere-v1")


@needs_lerobot
def test_multitask_lerobot_policy_pads_each_tasks_state(demo_root, tmp_path):
    cfg = TrainLeRobotConfig(task="all", policy="act", budget="tiny", steps=20, data_root=demo_root,
                             export_root=tmp_path / "exports", out=tmp_path / "run", progress=False)
    meta = read_meta(train_lerobot(cfg))
    assert meta["tasks"] == ["StackCube-v1", "PlaceSphere-v1", "LiftPegUpright-v1", "PegInsertionSide-v1"]
    info = json.loads((tmp_path / "exports" / "all" / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 8  # two demos of each task in one dataset
    widths = {t: ScvlaEnv(EnvConfig(task=t)).reset(seed=0)[0]["state"].shape[0] for t in meta["tasks"]}
    assert info["features"]["observation.state"]["shape"] == [max(widths.values())]
    narrow = min(widths, key=widths.get)  # the task whose state needs the most padding
    res = run_eval(EvalConfig(checkpoint=tmp_path / "run" / "checkpoint", task=narrow, episodes=1, workers=1,
                              max_episode_steps=30, progress=False, out=tmp_path / "eval.json"))
    assert res["policy"]["tasks"] == meta["tasks"] and res["summary"]["episodes"] == 1


@needs_lerobot
def test_lerobot_learning_curve_from_its_checkpoints(demo_root, tmp_path):
    """Each LeRobot checkpoint (every --save-every steps) becomes a snapshot `scvla curve` evaluates, with the
    samples it trained on; a re-run evaluates nothing again, and --every picks the snapshots."""
    from scvla.eval.curve import CurveConfig, run_curve

    cfg = TrainLeRobotConfig(task="PlaceSphere-v1", policy="act", budget="tiny", steps=40, save_every=20,
                             data_root=demo_root, export_root=tmp_path / "exports", out=tmp_path / "run",
                             progress=False)
    final = read_meta(train_lerobot(cfg))
    snaps = sorted((tmp_path / "run" / "snapshots").iterdir())
    assert [s.name for s in snaps] == ["step_0000020", "step_0000040"]
    metas = [read_meta(s) for s in snaps]
    assert [m["step"] for m in metas] == [20, 40] and {m["batch_size"] for m in metas} == {16}
    assert all(m["code"] == final["code"] and m["demo_hash"] == final["demo_hash"] for m in metas)
    assert "seconds_last_session" not in metas[0]  # what a snapshot cannot know is not made up

    out = run_curve(CurveConfig(run=tmp_path / "run", episodes=1, max_episode_steps=15, out=tmp_path / "curve",
                                progress=False))
    points = json.loads((out / "curve.json").read_text())["points"]
    assert [(p["step"], p["samples"]) for p in points] == [(20, 320), (40, 640)]
    assert "LeRobot's saved policy" in (out / "curve.md").read_text() and (out / "curve.png").exists()
    evals = sorted(p.name for p in out.glob("step_*.json"))
    stamps = [(out / e).stat().st_mtime_ns for e in evals]
    run_curve(CurveConfig(run=tmp_path / "run", episodes=1, max_episode_steps=15, out=tmp_path / "curve",
                          every=40, progress=False))
    assert [(out / e).stat().st_mtime_ns for e in evals] == stamps  # nothing evaluated twice
    assert [p["step"] for p in json.loads((out / "curve.json").read_text())["points"]] == [40]
