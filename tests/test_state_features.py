"""`--data.state-features`: the layouts match live ManiSkill, the offsets are ManiSkill's own, training uses them."""

import json

import numpy as np
import pytest

from scvla.data.state_features import LAYOUTS, raw_width, transform
from scvla.envs import make_env
from scvla.errors import ScvlaError

pytestmark = pytest.mark.sim  # the layouts are checked against live ManiSkill; two checks need no simulator


@pytest.mark.parametrize("task", sorted(LAYOUTS))
def test_layout_is_maniskills_flat_state(task):
    env = make_env(task=task)
    obs, _ = env.reset(seed=3)
    assert obs["state"].shape == (raw_width(task),)
    feats = transform(task, "relative", obs["state"])
    s = obs["state"]
    # the TCP pose sits where the layout says: its position is the env's own tcp_pose
    i = sum(w for k, w in LAYOUTS[task][:[k for k, _ in LAYOUTS[task]].index("extra/tcp_pose")])
    np.testing.assert_allclose(s[i:i + 7], obs["tcp_pose"], atol=1e-5)
    np.testing.assert_allclose(s[7:9], obs["qpos"][7:9], atol=1e-5)  # the finger openings
    assert np.isfinite(feats).all()
    env.close()


def test_stackcube_offsets_equal_maniskills():
    """ManiSkill gives tcp_to_cubeA_pos and cubeA_to_cubeB_pos itself: our offsets must equal them."""
    env = make_env(task="StackCube-v1")
    obs, _ = env.reset(seed=5)
    for _ in range(3):
        obs, *_ = env.step(np.array([0.3, -0.2, 0.1, 0, 0, 0, 1], np.float32))
    s, f = obs["state"], transform("StackCube-v1", "relative", obs["state"])
    # relative layout: fingers 2, tcp quat 4, cubeA offset 3 + quat 4, cubeB offset 3 + quat 4, ManiSkill's 3 x 3,
    # then cubeB - cubeA
    tcp_to_a = s[39:42]  # ManiSkill: cubeA.p - tcp.p
    np.testing.assert_allclose(f[6:9], tcp_to_a, atol=1e-5)
    np.testing.assert_allclose(f[-3:], s[45:48], atol=1e-5)  # cubeB - cubeA == ManiSkill's cubeA_to_cubeB_pos
    assert f.shape == (2 + 4 + 7 + 7 + 9 + 3,)
    env.close()


def test_relative_drops_what_identifies_an_episode():
    rng = np.random.default_rng(0)
    s = rng.normal(size=(5, raw_width("LiftPegUpright-v1"))).astype(np.float32)
    f = transform("LiftPegUpright-v1", "relative", s)
    moved = s.copy()
    moved[:, :7] += 1.0  # arm joints
    moved[:, 9:18] += 1.0  # joint velocities
    moved[:, 18:21] += 0.5  # the TCP ...
    moved[:, 25:28] += 0.5  # ... and the peg, moved together
    np.testing.assert_allclose(transform("LiftPegUpright-v1", "relative", moved), f, atol=1e-6)
    assert transform("LiftPegUpright-v1", "raw", s) is s
    kept = transform("LiftPegUpright-v1", "relative_joints", s)  # the arm's angles stay, velocities still go
    np.testing.assert_allclose(kept[:, :9], s[:, :9])
    np.testing.assert_allclose(kept[:, 9:], f[:, 2:], atol=1e-6)


def test_bad_input_is_one_clear_line():
    with pytest.raises(ScvlaError, match="no state layout for 'PickCube-v1'"):
        transform("PickCube-v1", "relative", np.zeros((3, 10), np.float32))
    with pytest.raises(ScvlaError, match="another ManiSkill version"):
        transform("StackCube-v1", "relative", np.zeros((3, 10), np.float32))
    from scvla.data.dataset import DatasetConfig

    with pytest.raises(ScvlaError, match="--data.state-features 'rel'"):
        DatasetConfig(state_features="rel")


def test_training_and_eval_see_the_features(demo_root, tmp_path):
    """A tiny base trained on relative features carries them in its checkpoint and drives the env with them."""
    from scvla.data.dataset import DatasetConfig
    from scvla.policies.loading import load_policy
    from scvla.models.policy_config import PolicyConfig
    from scvla.train.base import TrainBaseConfig, train_base

    ckpt = train_base(TrainBaseConfig(task="StackCube-v1", data_root=demo_root, out=tmp_path / "b", budget="tiny",
                                      progress=False, policy=PolicyConfig(dit_preset="tiny", state_tokens=2),
                                      data=DatasetConfig(state_features="relative")))
    meta = json.loads((ckpt / "config.json").read_text())
    assert meta["normalizer"]["state_features"] == "relative"
    assert len(meta["normalizer"]["state"]["StackCube-v1"]["mean"]) == 32
    policy = load_policy(ckpt, task="StackCube-v1")
    env = make_env(task="StackCube-v1")
    obs, _ = env.reset(seed=3_000_000)
    chunk = policy.infer_batch([obs])
    assert chunk.actions.shape == (1, 16, 7) and np.isfinite(chunk.actions).all()
    env.close()


def test_eval_on_demo_states_uses_the_demos_own_seeds(tiny_base, place_sphere_demos, demo_root, tmp_path):
    """`scvla eval --states demos`: the episodes start from the checkpoint's own demos' initial states."""
    from scvla.eval.rollout import EvalConfig, run_eval

    manifest = json.loads((place_sphere_demos / "manifest.json").read_text())
    res = run_eval(EvalConfig(checkpoint=tiny_base, task="PlaceSphere-v1", episodes=2, workers=1, states="demos",
                              demos=place_sphere_demos, max_episode_steps=20, out=tmp_path / "d.json",
                              progress=False))
    assert [e["seed"] for e in res["episodes"]] == [e["seed"] for e in manifest["episodes"]][:2]
    assert res["config"]["seed_range"] == "demo"
    with pytest.raises(ScvlaError, match="holds 2 demos"):
        run_eval(EvalConfig(checkpoint=tiny_base, task="PlaceSphere-v1", episodes=3, states="demos",
                            demos=place_sphere_demos, out=tmp_path / "e.json", progress=False))
    with pytest.raises(ScvlaError, match="was trained on"):
        run_eval(EvalConfig(checkpoint=tiny_base, task="PlaceSphere-v1", episodes=1, states="demos",
                            demos=demo_root / "StackCube-v1", out=tmp_path / "f.json", progress=False))
