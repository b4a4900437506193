"""OAR rewards: directional guidance reward, progress schedules eta(p), final reward.

Paper Sec. "Online Action Refinement", Eq. (final_reward):

    r_t = eta(p_hat_t) * w_guide * r_guide_t + r_env_t - c

    r_guide_t = cos(P_{t+n} - P_t, P_goal - P_t),   P_goal = P_t + R_t @ ds_hat_pos

All functions are batched over N parallel environments and work on numpy arrays
(float64 inside, whatever float dtype comes out of np.asarray outside). Torch CPU
tensors are accepted too (np.asarray converts them); results are always numpy.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from scvla.checks import did_you_mean

# ---------------------------------------------------------------------------
# Geometry
# ---------------------------------------------------------------------------


def rotate_to_world(quat_wxyz, v) -> np.ndarray:
    """Rotate vectors `v` (..., 3) from a body frame to the world by unit quaternions (..., 4), wxyz.

    ManiSkill's `tcp.pose.q` is wxyz. The quaternion is normalised here, so a slightly
    non-unit one (float32 round-off) still gives a pure rotation.
    Uses v' = v + 2 w (u x v) + 2 u x (u x v), u = (x, y, z).
    """
    q = np.asarray(quat_wxyz, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, u = q[..., :1], q[..., 1:]
    uv = np.cross(u, v)
    return v + 2.0 * w * uv + 2.0 * np.cross(u, uv)


def guidance_reward(
    pos_t,
    pos_next,
    quat_t,
    ds_hat,
    *,
    min_norm: float = 1e-4,
    local_frame: bool = True,
) -> np.ndarray:
    """Cosine between the TCP's actual move and the base policy's imagined move. (N,) in [-1, 1].

    Args:
        pos_t: (N, 3) TCP position P_t in the world frame, when ds_hat was predicted.
        pos_next: (N, 3) TCP position P_{t+n} after executing the action(s).
        quat_t: (N, 4) TCP orientation at time t, wxyz (used only if `local_frame`).
        ds_hat: (N, >=3) predicted delta state; only its first 3 entries (the position
            change, in metres, i.e. *unscaled* by any training-time normalisation) are used.
        min_norm: either vector shorter than this (metres) gives reward 0: a standing
            TCP or a vanishing prediction carries no direction.
        local_frame: ds_hat's position part is in the TCP frame at t (the reference code
            and this project's targets `R_t^T (P_t' - P_t)`), so rotate it by R_t first.
            False reads it as a world-frame offset (the paper's literal P_t + ds_hat_pos).
    """
    pos_t = np.asarray(pos_t, dtype=np.float64)
    move = np.asarray(pos_next, dtype=np.float64) - pos_t  # (N, 3)
    goal = np.asarray(ds_hat, dtype=np.float64)[..., :3]  # (N, 3), P_goal - P_t
    if local_frame:
        goal = rotate_to_world(quat_t, goal)
    n_move = np.linalg.norm(move, axis=-1)  # (N,)
    n_goal = np.linalg.norm(goal, axis=-1)  # (N,)
    valid = (n_move >= min_norm) & (n_goal >= min_norm)
    denom = np.where(valid, n_move * n_goal, 1.0)
    cos = np.sum(move * goal, axis=-1) / denom
    return np.where(valid, np.clip(cos, -1.0, 1.0), 0.0)


# ---------------------------------------------------------------------------
# Progress schedules eta(p): how much the guidance counts at predicted progress p
# ---------------------------------------------------------------------------


def eta_reference(p) -> np.ndarray:
    """Reference code: 1 for p < 0.5, then linear down to 0.2 at p = 0.9, floored at 0.1."""
    p = np.asarray(p, dtype=np.float64)
    return np.where(p < 0.5, 1.0, np.maximum(0.1, 1.0 - 0.8 * (p - 0.5) / 0.4))


def eta_constant(p) -> np.ndarray:
    """Ablation (paper Fig. 6): the guidance weight does not depend on progress."""
    return np.ones_like(np.asarray(p, dtype=np.float64))


def eta_linear(p) -> np.ndarray:
    """A simpler alternative: linear from 1 at p = 0 to 0.1 at p = 1, clamped outside [0, 1]."""
    p = np.clip(np.asarray(p, dtype=np.float64), 0.0, 1.0)
    return 1.0 - 0.9 * p


ETA_SCHEDULES: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "reference": eta_reference,
    "constant": eta_constant,
    "linear": eta_linear,
}
"""Name -> eta(p). Every entry except "constant" must be monotone non-increasing (tested)."""


def get_eta_schedule(name: str) -> Callable[[np.ndarray], np.ndarray]:
    """Look up an eta schedule by name; an unknown name answers with the closest known ones."""
    if name not in ETA_SCHEDULES:
        raise KeyError(f"unknown eta schedule {name!r}; known: {sorted(ETA_SCHEDULES)}.{did_you_mean(name, ETA_SCHEDULES)}")
    return ETA_SCHEDULES[name]


# ---------------------------------------------------------------------------
# Final reward
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class RewardTerms:
    """Every term of the final reward, each (N,), so training can log them separately.

    total = guide_term + env - penalty, guide_term = eta * w_guide * guide.
    """

    guide: np.ndarray  # raw cosine r_guide in [-1, 1] (zeros when guidance is off)
    eta: np.ndarray  # eta(p_hat)
    guide_term: np.ndarray  # eta * w_guide * guide (zeros when guidance is off)
    env: np.ndarray  # r_env as given
    penalty: np.ndarray  # c, broadcast to (N,)
    total: np.ndarray  # the reward stored in the replay buffer

    def as_dict(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in ("guide", "eta", "guide_term", "env", "penalty", "total")}


def final_reward(
    r_guide,
    p_hat,
    r_env,
    *,
    w_guide: float = 0.6,
    time_penalty: float = 1.0,
    eta: str = "reference",
    use_guidance: bool = True,
) -> RewardTerms:
    """r = eta(p_hat) * w_guide * r_guide + r_env - c, batched (N,).

    Args:
        r_guide: (N,) from `guidance_reward`; may be None when `use_guidance` is False.
        p_hat: (N,) progress predicted at time t (the step whose action is rewarded).
        r_env: (N,) environment reward (the reference code: ManiSkill `normalized_dense`).
        w_guide: guidance weight (paper: 0.6).
        time_penalty: c, subtracted every step (reference code: 1).
        eta: name in ETA_SCHEDULES.
        use_guidance: False is the "no guidance reward" ablation: r = r_env - c.
    """
    r_env = np.asarray(r_env, dtype=np.float64).reshape(-1)
    p_hat = np.asarray(p_hat, dtype=np.float64).reshape(-1)
    eta_v = get_eta_schedule(eta)(p_hat)
    if use_guidance:
        if r_guide is None:
            raise ValueError("final_reward: r_guide is None but use_guidance=True")
        guide = np.asarray(r_guide, dtype=np.float64).reshape(-1)
    else:
        guide = np.zeros_like(r_env)
    guide_term = eta_v * w_guide * guide if use_guidance else np.zeros_like(r_env)
    penalty = np.full_like(r_env, float(time_penalty))
    return RewardTerms(
        guide=guide, eta=eta_v, guide_term=guide_term, env=r_env, penalty=penalty,
        total=guide_term + r_env - penalty,
    )
