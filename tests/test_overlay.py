"""The imagination overlay: projection against known cameras, the marks' geometry, and a real rendered frame."""

import numpy as np
import pytest

from scvla.eval.overlay import PlanMark, draw_frame, plan_marks, project, quat_wxyz_to_matrix


@pytest.mark.unit
def test_projection_of_a_known_pinhole_camera():
    K = np.array([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]])
    E = np.hstack([np.eye(3), [[0.0], [0.0], [2.0]]])  # camera 2 m behind the world origin, looking along +z
    uv, z = project(np.array([[0, 0, 0], [0.2, -0.1, 0], [0, 0, 2]]), K, E)
    np.testing.assert_allclose(uv, [[64, 48], [74, 43], [64, 48]])
    np.testing.assert_allclose(z, [2, 2, 4])


@pytest.mark.unit
def test_marks_rotate_the_local_prediction_into_the_world():
    yaw90 = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])  # wxyz, +90 deg about z
    np.testing.assert_allclose(quat_wxyz_to_matrix(yaw90) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    tcp = [np.r_[0.1 * t, 0, 0, yaw90] for t in range(8)]
    marks = plan_marks(tcp, [(0, 0.25, np.array([0.05, 0, 0, 0, 0, 0, 0])), (4, 0.5, None)], ds_horizon=2, length=7)
    assert len(marks) == 7  # one per executed step
    np.testing.assert_allclose(marks[0].imagined, [0, 0.05, 0], atol=1e-12)  # local +x is world +y here
    np.testing.assert_allclose(marks[0].real, tcp[2][:3])
    assert marks[0].p_hat == 0.25 and marks[0].p_real == pytest.approx(1 / 7)
    assert marks[4].p_hat == 0.5 and marks[4].imagined is None  # the second plan took over after step 4
    np.testing.assert_allclose(marks[4].real, tcp[6][:3])


@pytest.mark.unit
def test_drawing_marks_the_pixels_where_the_geometry_says():
    K = np.array([[100.0, 0, 64], [0, 100.0, 64], [0, 0, 1]])
    E = np.hstack([np.eye(3), [[0.0], [0.0], [1.0]]])
    frame = np.zeros((128, 128, 3), np.uint8)
    mark = PlanMark(tcp=np.zeros(3), imagined=np.array([0.3, 0, 0]), real=np.array([0, 0.3, 0]), p_hat=0.5,
                    p_real=0.25)
    img = draw_frame(frame, mark, K, E)
    assert frame.sum() == 0  # the input is untouched
    orange = lambda px: px[0] > 200 and 100 < px[1] < 160 and px[2] < 30  # noqa: E731 (anti-aliased edges)
    green = lambda px: px[1] > 170 and px[0] < 60 and px[2] < 80  # noqa: E731
    assert orange(img[64, 80]) and not orange(img[80, 64])  # on the arrow from (64, 64) towards (94, 64)
    assert green(img[94, 64]) and not green(img[64, 94])  # the real position's dot at (64, 94)
    assert tuple(img[124, 20]) == (40, 200, 60) and tuple(img[124, 100]) != (40, 200, 60)  # t / T = 0.25
    bar = img[120, :, :]
    assert (bar == (255, 140, 0)).all(-1)[:60].all() and not (bar == (255, 140, 0)).all(-1)[70:].any()


@pytest.mark.sim
def test_the_render_cameras_matrices_project_like_the_renderer():
    """A point on the render camera's optical axis lands on its principal point; the gripper lands in the image."""
    from scvla.envs import EnvConfig
    from scvla.envs.factory import ScvlaEnv
    from scvla.eval.overlay import camera_matrices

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
