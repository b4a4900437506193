"""One factory for every task: Panda, pd_ee_delta_pose, the paper's episode limits, CPU sim.

`make_env` returns a `ScvlaEnv`: a thin gymnasium wrapper around one ManiSkill env that
speaks numpy (no batch dimension) and exposes, at every step, what the method needs:
the TCP pose in the world frame, the gripper opening, the robot/object state vector,
camera frames in rgb mode, and success.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import gymnasium as gym
import numpy as np

from scvla.envs.tasks import get_task
from scvla.errors import ScvlaError
from scvla.runtime import quiet_maniskill

ObsMode = Literal["state", "rgb"]
# panda_wristcam is the Panda with a hand camera: the same arm and TCP as `panda`, and
# with the scene's base camera it gives every task the two views rgb mode needs.
ROBOT = "panda_wristcam"


@dataclass(frozen=True)
class EnvConfig:
    """How to build a task environment."""

    task: str = "PlaceSphere-v1"
    """ManiSkill task id (see `scvla.envs.tasks.supported_tasks()`)."""
    obs_mode: ObsMode = "state"
    """'state' (robot + object state vector) or 'rgb' (two camera views + robot state)."""
    camera_size: int = 128
    """Width and height of each camera view in rgb mode."""
    control_mode: str = "pd_ee_delta_pose"
    max_episode_steps: int | None = None
    """None: the paper's limit for the task (800 / 500 / 800 / 800)."""
    reward_mode: str = "normalized_dense"
    sim_backend: str = "cpu"
    render_backend: str = "cpu"
    """SAPIEN wants a string here: 'cpu' (lavapipe) or 'none'."""
    render_mode: str | None = None
    """'rgb_array' to render videos."""
    render_size: int | None = None
    """Width and height of the video camera (render_mode 'rgb_array'); None: the task's own (512 for the paper's
    tasks). lavapipe renders on the CPU, so a frame costs about its pixel count (0.4 s at 512 here)."""

    def __post_init__(self):
        get_task(self.task)  # unknown task -> one clear error listing the supported ones
        if self.obs_mode not in ("state", "rgb"):
            raise ScvlaError(f"obs_mode={self.obs_mode!r} is not supported: use 'state' or 'rgb'")
        if self.camera_size < 16:
            raise ScvlaError(f"camera_size={self.camera_size} is too small: use 16 or more")
        if self.render_size is not None and self.render_size < 16:
            raise ScvlaError(f"render_size={self.render_size} is too small: use 16 or more")
        if self.max_episode_steps is not None and not self.max_episode_steps >= 1:
            raise ScvlaError(f"max_episode_steps={self.max_episode_steps}: must be >= 1")

    @property
    def episode_limit(self) -> int:
        return get_task(self.task).max_episode_steps if self.max_episode_steps is None else self.max_episode_steps


def _np(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def make_maniskill_env(cfg: EnvConfig, control_mode: str | None = None, obs_mode: str | None = None) -> gym.Env:
    """The bare ManiSkill env for `cfg` (batched torch I/O, as ManiSkill returns it)."""
    import mani_skill.envs  # noqa: F401  (registers the tasks)

    quiet_maniskill()

    kwargs: dict[str, Any] = {}
    if (obs_mode or cfg.obs_mode) == "rgb":
        kwargs["sensor_configs"] = dict(width=cfg.camera_size, height=cfg.camera_size)
    if cfg.render_size is not None:
        kwargs["human_render_camera_configs"] = dict(width=cfg.render_size, height=cfg.render_size)
    return gym.make(
        cfg.task,
        obs_mode=obs_mode or cfg.obs_mode,
        control_mode=control_mode or cfg.control_mode,
        reward_mode=cfg.reward_mode,
        robot_uids=ROBOT,
        sim_backend=cfg.sim_backend,
        render_backend=cfg.render_backend,
        render_mode=cfg.render_mode,
        max_episode_steps=cfg.episode_limit,
        **kwargs,
    )


class ScvlaEnv(gym.Wrapper):
    """A single ManiSkill env with numpy observations.

    Observation: dict with
      state    (D,) float32   robot + task state (privileged object state in 'state' mode)
      tcp_pose (7,) float32   TCP position (world frame) + quaternion wxyz
      qpos     (9,) float32   robot joint positions
      gripper  (1,) float32   gripper opening (last finger joint, 0..0.04 m)
      rgb      (V, H, W, 3) uint8, only in 'rgb' mode (base camera, hand camera)
    """

    def __init__(self, cfg: EnvConfig):
        super().__init__(make_maniskill_env(cfg))
        self.cfg = cfg
        self.instruction = get_task(cfg.task).instruction

    # -- what the method reads at every step -------------------------------------------
    def tcp_pose(self) -> np.ndarray:
        pose = self.env.unwrapped.agent.tcp.pose
        return np.concatenate([_np(pose.p)[0], _np(pose.q)[0]]).astype(np.float32)

    def qpos(self) -> np.ndarray:
        return _np(self.env.unwrapped.agent.robot.get_qpos())[0].astype(np.float32)

    def _convert_obs(self, raw: Any) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        if self.cfg.obs_mode == "state":
            out["state"] = _np(raw)[0].astype(np.float32)
        else:
            from mani_skill.utils import common

            flat = common.flatten_state_dict(dict(agent=raw["agent"], extra=raw["extra"]), use_torch=True)
            out["state"] = _np(flat)[0].astype(np.float32)
            cams = raw["sensor_data"]
            out["rgb"] = np.stack([_np(cams[name]["rgb"])[0] for name in sorted(cams)]).astype(np.uint8)
        out["tcp_pose"] = self.tcp_pose()
        out["qpos"] = self.qpos()
        out["gripper"] = out["qpos"][-1:]
        return out

    # -- gymnasium API --------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        raw, info = self.env.reset(seed=seed, options=options)
        return self._convert_obs(raw), _info(info)

    def step(self, action):
        a = np.asarray(_np(action), dtype=np.float32).reshape(1, -1)
        raw, reward, terminated, truncated, info = self.env.step(a)
        return (
            self._convert_obs(raw),
            float(_np(reward).reshape(-1)[0]),
            bool(_np(terminated).reshape(-1)[0]),
            bool(_np(truncated).reshape(-1)[0]),
            _info(info),
        )

    def reset_fresh(self, seed: int):
        """Reset to `seed`'s initial state as a newly built env would be. A plain reset sets every pose and velocity,
        but the PhysX scene keeps solver and contact caches from the episodes run before it, so an episode would
        drift (by 1e-7 within 8 steps, and by steps of its length) with what this env ran before: an
        evaluation's result would hang on which worker drew which seed. Rebuilding the scene costs ~0.3 s here."""
        return self.reset(seed=seed, options={"reconfigure": True})

    def get_obs(self) -> dict[str, np.ndarray]:
        return self._convert_obs(self.env.unwrapped.get_obs())

    def get_state_dict(self) -> dict:
        return self.env.unwrapped.get_state_dict()

    def set_state_dict(self, state: dict) -> dict[str, np.ndarray]:
        """Restore a simulator state and return the observation there."""
        self.env.unwrapped.set_state_dict(state)
        return self.get_obs()

    def render_frame(self) -> np.ndarray:
        return _np(self.env.render())[0].astype(np.uint8)


def _info(info: dict) -> dict:
    out = {}
    for k, v in info.items():
        arr = _np(v).reshape(-1)
        out[k] = arr[0].item() if arr.size == 1 else arr
    out["success"] = bool(out.get("success", False))
    return out


def make_env(cfg: EnvConfig | None = None, **overrides) -> ScvlaEnv:
    """Build the wrapped env: `make_env(EnvConfig(task=...))` or `make_env(task=...)`."""
    if cfg is None:
        cfg = EnvConfig(**overrides)
    elif overrides:
        from dataclasses import replace

        cfg = replace(cfg, **overrides)
    return ScvlaEnv(cfg)
