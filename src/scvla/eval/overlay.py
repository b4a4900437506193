"""Imagination you can see: SPI's predictions drawn onto the rollout video.

At each plan the base policy imagines the task's progress p_hat and the end effector's motion ds_hat over the next
`ds_horizon` steps (in the TCP's own frame). Each frame of the video shows, for the plan in force:

    an arrow    from the gripper to where SPI imagined it `ds_horizon` steps later (orange), projected into the
                image with the render camera's intrinsics and extrinsics, beside a dot where the gripper really
                was then (green);
    a bar       predicted progress (orange) against the realised t / T (green), along the bottom.

    camera_matrices(env)        K (3, 3) and the world-to-camera extrinsic (3, 4), OpenCV convention
    project(points, K, E)       world points (N, 3) -> pixels (N, 2) and depth (N,)
    PlanMark / draw_frame       what one frame shows, and the drawing
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def camera_matrices(env) -> tuple[np.ndarray, np.ndarray]:
    """The render camera's intrinsic K and world-to-camera extrinsic [R | t] (OpenCV: x right, y down, z ahead)."""
    cams = env.unwrapped._human_render_cameras
    cam = cams.get("render_camera") or next(iter(cams.values()))
    params = cam.get_params()
    to_np = lambda x: (x.cpu().numpy() if hasattr(x, "cpu") else np.asarray(x))[0].astype(np.float64)  # noqa: E731
    return to_np(params["intrinsic_cv"]), to_np(params["extrinsic_cv"])


def project(points: np.ndarray, K: np.ndarray, E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) world points -> (N, 2) pixel coordinates (u right, v down) and (N,) depth along the optical axis."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    cam = p @ E[:, :3].T + E[:, 3]
    z = cam[:, 2]
    uv = (cam @ K.T)[:, :2] / np.where(np.abs(z) < 1e-9, 1e-9, z)[:, None]
    return uv, z


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@dataclass(frozen=True)
class PlanMark:
    """What one frame shows: the gripper now, the imagined and the real position `ds_horizon` steps after the
    plan, the predicted and the realised progress."""

    tcp: np.ndarray
    imagined: np.ndarray | None
    real: np.ndarray | None
    p_hat: float | None
    p_real: float


def plan_marks(tcp_poses: list[np.ndarray], plans: list[tuple[int, float | None, np.ndarray | None]],
               ds_horizon: int, length: int) -> list[PlanMark]:
    """One mark per executed step t (frame t shows the state after step t). `plans`: (step, p_hat, ds_hat) at each
    re-plan; ds_hat's position part is in the TCP frame of the planning step and is rotated into the world."""
    marks, k = [], -1
    last = len(tcp_poses) - 1
    for t in range(1, last + 1):
        while k + 1 < len(plans) and plans[k + 1][0] < t:
            k += 1
        imagined = real = p_hat = None
        if k >= 0:
            t0, p_hat, ds_hat = plans[k]
            p0 = tcp_poses[t0]
            real = tcp_poses[min(t0 + ds_horizon, last)][:3]
            if ds_hat is not None:
                imagined = p0[:3] + quat_wxyz_to_matrix(p0[3:7]) @ np.asarray(ds_hat[:3], np.float64)
        marks.append(PlanMark(tcp_poses[t][:3], imagined, real, None if p_hat is None else float(p_hat),
                              t / max(length, 1)))
    return marks


ORANGE, GREEN, WHITE = (255, 140, 0), (40, 200, 60), (255, 255, 255)


def draw_frame(frame: np.ndarray, mark: PlanMark, K: np.ndarray, E: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """A copy of `frame` (H, W, 3 uint8) with the mark drawn. `scale` stretches the imagined and real offsets from
    the gripper so centimetres of motion show as an arrow (the same factor for both, so they stay comparable)."""
    import cv2

    img = np.ascontiguousarray(frame.copy())
    h, w = img.shape[:2]
    (tcp_uv,), _ = project(mark.tcp, K, E)
    px = lambda uv: (int(round(uv[0])), int(round(uv[1])))  # noqa: E731
    if mark.real is not None:
        (uv,), _ = project(mark.tcp + scale * (mark.real - mark.tcp), K, E)
        cv2.circle(img, px(uv), max(2, w // 100), GREEN, -1, cv2.LINE_AA)
    if mark.imagined is not None:
        (uv,), _ = project(mark.tcp + scale * (mark.imagined - mark.tcp), K, E)
        cv2.arrowedLine(img, px(tcp_uv), px(uv), ORANGE, max(1, w // 160), cv2.LINE_AA, tipLength=0.3)
    bar_h, y0 = max(4, h // 40), h - 2 * max(4, h // 40) - 2
    cv2.rectangle(img, (0, y0), (w - 1, h - 1), (30, 30, 30), -1)
    cv2.rectangle(img, (0, y0 + bar_h + 1), (int(mark.p_real * (w - 1)), h - 1), GREEN, -1)
    if mark.p_hat is not None:
        cv2.rectangle(img, (0, y0), (int(np.clip(mark.p_hat, 0, 1) * (w - 1)), y0 + bar_h), ORANGE, -1)
    return img
