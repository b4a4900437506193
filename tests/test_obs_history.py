"""`--data.obs-history`: training and inference see the same stacked state frames, and a base with a history
is driven only on the period its frames were trained at."""

import json

import numpy as np
import pytest

from scvla.data.dataset import DatasetConfig, DemoDataset
from scvla.errors import ScvlaError
from scvla.data.keys import STATE
from scvla.policies.base import SPI_EXECUTE

pytestmark = pytest.mark.sim  # real demos and a real env; two checks need neither


def test_default_stride_is_the_replanning_period():
    assert DatasetConfig().obs_history == 1  # the paper's: the current frame only
    assert DatasetConfig().history_stride == SPI_EXECUTE


@pytest.mark.parametrize("kw", [dict(obs_history=0), dict(obs_history=2, history_stride=0)])
def test_bad_history_is_one_clear_line(kw):
    with pytest.raises(ScvlaError, match="--data.obs-history"):
        DatasetConfig(**kw)


def test_dataset_stacks_frames_oldest_first(place_sphere_demos):
    one = DemoDataset([place_sphere_demos])
    two = DemoDataset([place_sphere_demos], DatasetConfig(obs_history=2, history_stride=8))
    n, task = two.normalizer, two.tasks[0]
    assert (n.obs_history, n.history_stride, n.input_dim) == (2, 8, 2 * n.state_dim)
    assert (one.normalizer.obs_history, one.normalizer.history_stride) == (1, 1)
    ep = two.episodes[0]
    frame = lambda t: n.state_in(task, ep.state[t])  # noqa: E731
    for t, back in ((0, 0), (5, 0), (8, 0), (13, 5), (30, 22)):
        np.testing.assert_allclose(two.state_frames(0, t), np.concatenate([frame(back), frame(t)]), atol=1e-6)
    np.testing.assert_allclose(one.state_frames(0, 13), frame(13), atol=1e-6)
    i = next(k for k, (ei, t) in enumerate(two.index) if ei == 0 and t == 13)
    np.testing.assert_allclose(two[i][STATE].numpy(), two.state_frames(0, 13))


@pytest.fixture(scope="module")
def history_base(place_sphere_demos, tmp_path_factory):
    from scvla.models.policy_config import PolicyConfig
    from scvla.train.base import TrainBaseConfig, train_base

    return train_base(TrainBaseConfig(task="PlaceSphere-v1", data_root=place_sphere_demos.parent,
                                      out=tmp_path_factory.mktemp("hist") / "base", budget="tiny", progress=False,
                                      policy=PolicyConfig(dit_preset="tiny", state_tokens=2),
                                      data=DatasetConfig(obs_history=2)))


def test_policy_sees_what_training_saw(history_base, place_sphere_demos):
    """Queried every 8 steps along a demo, the policy's input equals the dataset's at those frames; a reset
    starts the history afresh, and two envs keep their own."""
    from scvla.policies.loading import load_policy

    meta = json.loads((history_base / "config.json").read_text())
    assert (meta["normalizer"]["obs_history"], meta["normalizer"]["history_stride"]) == (2, 8)
    policy = load_policy(history_base, task="PlaceSphere-v1")
    assert policy.info.execute == 8
    ds = DemoDataset([place_sphere_demos], DatasetConfig(obs_history=2))
    ep = ds.episodes[0]
    obs = lambda t: dict(state=ep.state[t], tcp_pose=ep.tcp_pose[t], gripper=ep.gripper[t:t + 1])  # noqa: E731
    for t in (0, 8, 16):
        got = policy.batch_from_obs([obs(t)], envs=[0])[STATE][0].numpy()
        np.testing.assert_allclose(got, ds.state_frames(0, t), atol=1e-5)
    policy.reset([0])
    got = policy.batch_from_obs([obs(24)], envs=[0])[STATE][0].numpy()
    np.testing.assert_allclose(got[: got.size // 2], got[got.size // 2:])  # a first query repeats its frame
    policy.reset()
    policy.batch_from_obs([obs(0), obs(40)], envs=[0, 1])
    got = policy.batch_from_obs([obs(8), obs(48)], envs=[0, 1])[STATE].numpy()
    np.testing.assert_allclose(got[0], ds.state_frames(0, 8), atol=1e-5)
    np.testing.assert_allclose(got[1], ds.state_frames(0, 48), atol=1e-5)


def test_history_base_runs_on_its_period_only(history_base, tmp_path):
    from scvla.eval.rollout import EvalConfig, run_eval
    from scvla.train.base import base_run_dir
    from scvla.train.residual import train_residual

    from tests.conftest import residual_cfg

    assert base_run_dir("PlaceSphere-v1", "full", 42, 0.0, obs_history=2, history_stride=8).name == \
        "PlaceSphere-v1__full__s42__hist2x8"
    res = run_eval(EvalConfig(checkpoint=history_base, task="PlaceSphere-v1", episodes=1, workers=1,
                              max_episode_steps=20, out=tmp_path / "e.json", progress=False))
    assert res["config"]["execute"] == 8
    assert (res["policy"]["obs_history"], res["policy"]["history_stride"]) == (2, 8)
    with pytest.raises(ScvlaError, match="--execute 8"):
        run_eval(EvalConfig(checkpoint=history_base, task="PlaceSphere-v1", episodes=1, workers=1, execute=5,
                            max_episode_steps=20, out=tmp_path / "f.json", progress=False))
    with pytest.raises(ScvlaError, match="Stage II drives bases of one frame only"):
        train_residual(residual_cfg(history_base, tmp_path / "r"))
