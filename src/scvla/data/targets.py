"""SPI training targets: task progress and the 7-d local-frame delta-state (paper Sec. 4.1).

    p_t  = t / T
    ds_t = [ R_t^T (P_t' - P_t),  Euler(R_t^T R_t'),  g_t' - g_t ],   t' = t + H + delta

with delta ~ U{-D..D} and t' clamped to [t, T] (T = number of actions; frames run 0..T).
Euler angles follow the reference code: intrinsic ZYX (yaw, pitch, roll) returned in
the order (roll, pitch, yaw), which equals scipy's `as_euler("ZYX")[::-1]`.
"""

from __future__ import annotations

import numpy as np


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions w, x, y, z -> (..., 3, 3) rotation matrices."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    m = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return m.reshape(*q.shape[:-1], 3, 3)


def matrix_to_rpy(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 3) (roll, pitch, yaw) with m = Rz(yaw) Ry(pitch) Rx(roll)."""
    sy = -np.clip(m[..., 2, 0], -1.0, 1.0)
    pitch = np.arcsin(sy)
    cos_p = np.sqrt(m[..., 0, 0] ** 2 + m[..., 1, 0] ** 2)
    regular = cos_p > 1e-6
    roll = np.where(regular, np.arctan2(m[..., 2, 1], m[..., 2, 2]), np.arctan2(-m[..., 1, 2], m[..., 1, 1]))
    yaw = np.where(regular, np.arctan2(m[..., 1, 0], m[..., 0, 0]), 0.0)  # gimbal lock: put it all in roll
    return np.stack([roll, pitch, yaw], axis=-1)


def delta_state(tcp_pose_t: np.ndarray, grip_t: np.ndarray, tcp_pose_f: np.ndarray, grip_f: np.ndarray) -> np.ndarray:
    """The delta-state between a current and a future frame. Poses (..., 7) = pos + quat wxyz."""
    r_t = quat_wxyz_to_matrix(tcp_pose_t[..., 3:])
    r_f = quat_wxyz_to_matrix(tcp_pose_f[..., 3:])
    r_t_inv = np.swapaxes(r_t, -1, -2)
    dpos = np.einsum("...ij,...j->...i", r_t_inv, tcp_pose_f[..., :3] - tcp_pose_t[..., :3])
    drot = matrix_to_rpy(r_t_inv @ r_f)
    dgrip = np.asarray(grip_f - grip_t)[..., None]
    return np.concatenate([dpos, drot, dgrip], axis=-1).astype(np.float32)


def future_index(t: np.ndarray | int, length: int, horizon: int, jitter: int, rng: np.random.Generator | None) -> np.ndarray:
    """t' = t + H + delta, delta ~ U{-D..D} (0 without an rng), clamped to [t, length]."""
    t = np.asarray(t)
    delta = rng.integers(-jitter, jitter + 1, size=t.shape) if (rng is not None and jitter > 0) else 0
    return np.clip(t + horizon + delta, t, length)


def progress(t: np.ndarray | int, length: int) -> np.ndarray:
    return (np.asarray(t, dtype=np.float32) / float(length)).astype(np.float32)
