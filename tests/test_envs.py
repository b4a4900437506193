"""The env factory on real ManiSkill: limits, observations, what the method reads."""

from pathlib import Path

import numpy as np
import pytest

from scvla.envs import EnvConfig, get_task, make_env, supported_tasks
from scvla.errors import ScvlaError

pytestmark = pytest.mark.sim


def test_unknown_task_lists_supported():
    with pytest.raises(ScvlaError) as e:
        EnvConfig(task="PlaceSpheres-v1")
    msg = str(e.value)
    assert "Did you mean 'PlaceSphere-v1'?" in msg
    for t in ("StackCube-v1", "PlaceSphere-v1", "LiftPegUpright-v1", "PegInsertionSide-v1"):
        assert t in msg


def test_paper_limits_and_generic_task():
    assert [get_task(t).max_episode_steps for t in
            ("StackCube-v1", "PlaceSphere-v1", "LiftPegUpright-v1", "PegInsertionSide-v1")] == [800, 500, 800, 800]
    assert "PickCube-v1" in supported_tasks()
    env = make_env(task="PickCube-v1")  # a task outside the paper works without code changes
    obs, _ = env.reset(seed=0)
    assert obs["state"].ndim == 1
    env.close()


def test_state_env_exposes_tcp_gripper_success():
    env = make_env(task="PlaceSphere-v1")
    obs, _ = env.reset(seed=0)
    assert env.env._max_episode_steps == 500 == env.cfg.episode_limit  # ManiSkill defaults to 50
    assert set(obs) == {"state", "tcp_pose", "qpos", "gripper"}
    p0 = obs["tcp_pose"][:3].copy()
    for _ in range(5):
        obs, r, term, trunc, info = env.step(np.array([0.5, 0, 0, 0, 0, 0, 1], np.float32))
    assert obs["tcp_pose"][0] > p0[0] + 0.01, "a +x action moves the TCP along world +x"
    assert 0.0 <= obs["gripper"][0] <= 0.041
    assert isinstance(info["success"], bool) and not info["success"]
    assert isinstance(r, float)
    env.close()


def test_episode_limit_truncates():
    env = make_env(task="StackCube-v1", max_episode_steps=10)
    env.reset(seed=0)
    flags = [env.step(np.zeros(7, np.float32))[3] for _ in range(10)]
    assert flags == [False] * 9 + [True]
    env.close()


def test_rgb_env_two_views():
    env = make_env(task="StackCube-v1", obs_mode="rgb", camera_size=48)
    obs, _ = env.reset(seed=0)
    assert obs["rgb"].shape == (2, 48, 48, 3) and obs["rgb"].dtype == np.uint8
    env.close()


def test_the_render_cameras_matrices_project_like_the_renderer():
    """A point on the render camera's optical axis lands on its principal point; the gripper lands in the image."""
    from scvla.envs import EnvConfig
    from scvla.envs.factory import ScvlaEnv
    from scvla.eval.overlay import camera_matrices, project

    env = ScvlaEnv(EnvConfig(task="PlaceSphere-v1", render_mode="rgb_array"))
    obs, _ = env.reset(seed=0)
    frame = env.render_frame()
    K, E = camera_matrices(env)
    R, t = E[:, :3], E[:, 3]
    centre = -R.T @ t  # the camera's position in the world
    ahead = centre + 0.7 * R.T @ np.array([0, 0, 1.0])
    (uv,), (z,) = project(ahead, K, E)
    np.testing.assert_allclose(uv, K[:2, 2], atol=1e-6)
    assert z == pytest.approx(0.7)
    (tcp_uv,), (tcp_z,) = project(obs["tcp_pose"][:3], K, E)
    h, w = frame.shape[:2]
    assert 0 < tcp_uv[0] < w and 0 < tcp_uv[1] < h and tcp_z > 0
    env.close()


def _probe(env, seed: int, fresh: bool) -> np.ndarray:
    obs, _ = env.reset_fresh(seed) if fresh else env.reset(seed=seed)
    out = [obs["state"]]
    for _ in range(30):  # the gripper held open, the arm still: only the simulator's own state moves it
        out.append(env.step(np.array([0, 0, 0, 0, 0, 0, 1], np.float32))[0]["state"])
    return np.stack(out)


def test_a_fresh_reset_makes_an_episode_a_pure_function_of_its_seed_whatever_the_env_ran_before():
    """`ScvlaEnv.reset_fresh`, what every evaluated episode starts from: after an episode in the same env, a seed
    runs bit for bit as in a newly built env. The episode before is a trained policy's (its 101 actions, StackCube
    seed 3,000,015: grasp, stack, release; scripted reaches and grasps leave nothing behind): after it a plain reset
    restores every pose and velocity, yet the next episode drifts, because PhysX keeps its solver and contact state.
    If the second assertion ever fails, a ManiSkill release clears that state and the rebuild could go."""
    actions = np.load(Path(__file__).parent / "golden" / "stackcube_policy_actions_3000015.npy")
    reference = _probe(make_env(task="StackCube-v1"), 3_000_016, fresh=True)
    used = make_env(task="StackCube-v1")
    for fresh in (True, False):
        used.reset(seed=3_000_015)
        for a in actions:
            used.step(a)
        assert np.array_equal(_probe(used, 3_000_016, fresh), reference) == fresh
    used.close()
