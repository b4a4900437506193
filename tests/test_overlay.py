"""The imagination overlay: projection against known cameras, the marks' geometry, and a real rendered frame."""

import numpy as np
import pytest

from scvla.eval.overlay import PlanMark, draw_frame, plan_marks, project, quat_wxyz_to_matrix

pytestmark = pytest.mark.unit  # the real render camera is checked in test_envs.py


def test_projection_of_a_known_pinhole_camera():
    K = np.array([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]])
    E = np.hstack([np.eye(3), [[0.0], [0.0], [2.0]]])  # camera 2 m behind the world origin, looking along +z
    uv, z = project(np.array([[0, 0, 0], [0.2, -0.1, 0], [0, 0, 2]]), K, E)
    np.testing.assert_allclose(uv, [[64, 48], [74, 43], [64, 48]])
    np.testing.assert_allclose(z, [2, 2, 4])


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
