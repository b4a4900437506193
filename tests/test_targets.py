"""Delta-state and progress targets against an independent computation (scipy rotations)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation as R

from scvla.data.targets import delta_state, future_index, matrix_to_rpy, progress, quat_wxyz_to_matrix

pytestmark = pytest.mark.unit


def pose(pos, rot: R) -> np.ndarray:
    x, y, z, w = rot.as_quat()  # scipy is xyzw
    return np.array([*pos, w, x, y, z], dtype=np.float64)


def scipy_delta(p_t, p_f, g_t, g_f):
    rt = R.from_quat([*p_t[4:], p_t[3]])
    rf = R.from_quat([*p_f[4:], p_f[3]])
    dpos = rt.inv().apply(p_f[:3] - p_t[:3])
    drot = (rt.inv() * rf).as_euler("ZYX")[::-1]  # reference code: ZYX reordered to roll, pitch, yaw
    return np.concatenate([dpos, drot, [g_f - g_t]])


def test_identity_gives_zero():
    p = pose([0.1, -0.2, 0.3], R.identity())
    np.testing.assert_allclose(delta_state(p, 0.02, p, 0.02), np.zeros(7), atol=1e-7)


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("angle", [0.3, -1.0, np.pi / 2 - 1e-3, -(np.pi / 2 - 1e-3), 2.5])
def test_pure_rotation_about_each_axis(axis, angle):
    p_t = pose([0.0, 0.0, 0.0], R.identity())
    vec = np.zeros(3)
    vec[axis] = angle
    p_f = pose([0.0, 0.0, 0.0], R.from_rotvec(vec))
    ds = delta_state(p_t, 0.0, p_f, 0.0)
    if axis != 1 or abs(angle) < np.pi / 2:  # pitch lives in [-pi/2, pi/2]
        expected = np.zeros(7)
        expected[3 + axis] = angle
        np.testing.assert_allclose(ds, expected, atol=2e-5)
    np.testing.assert_allclose(ds, scipy_delta(p_t, p_f, 0.0, 0.0), atol=2e-5)


def test_local_frame_translation():
    # TCP yawed by +90 deg: a world +y motion is local +x.
    p_t = pose([0.0, 0.0, 0.0], R.from_euler("z", 90, degrees=True))
    p_f = pose([0.0, 0.05, 0.0], R.from_euler("z", 90, degrees=True))
    np.testing.assert_allclose(delta_state(p_t, 0.04, p_f, 0.01)[:3], [0.05, 0.0, 0.0], atol=1e-6)
    assert delta_state(p_t, 0.04, p_f, 0.01)[6] == pytest.approx(-0.03)


def test_random_poses_match_scipy():
    rng = np.random.default_rng(0)
    for _ in range(200):
        p_t = pose(rng.normal(size=3), R.random(random_state=rng.integers(1 << 30)))
        p_f = pose(rng.normal(size=3), R.random(random_state=rng.integers(1 << 30)))
        np.testing.assert_allclose(delta_state(p_t, 0.01, p_f, 0.03), scipy_delta(p_t, p_f, 0.01, 0.03), atol=1e-4)


def test_gimbal_lock_reconstructs_rotation():
    for pitch in (np.pi / 2, -np.pi / 2):
        rot = R.from_euler("ZYX", [0.4, pitch, 0.0])
        rpy = matrix_to_rpy(rot.as_matrix())
        back = R.from_euler("ZYX", rpy[::-1]).as_matrix()
        np.testing.assert_allclose(back, rot.as_matrix(), atol=1e-6)


def test_quaternion_matrix_matches_scipy():
    rot = R.random(50, random_state=1)
    q = np.concatenate([rot.as_quat()[:, 3:], rot.as_quat()[:, :3]], 1)
    np.testing.assert_allclose(quat_wxyz_to_matrix(q), rot.as_matrix(), atol=1e-9)


def test_future_index_clamps_at_episode_end():
    rng = np.random.default_rng(0)
    t = np.arange(100)
    f = future_index(t, 100, horizon=5, jitter=1, rng=rng)
    assert f.max() == 100 and (f >= t).all()
    assert set(np.unique(f[:90] - t[:90])) == {4, 5, 6}
    np.testing.assert_array_equal(future_index(np.array([98, 99]), 100, 5, 0, None), [100, 100])
    assert progress(25, 100) == pytest.approx(0.25)
