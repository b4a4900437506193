"""Build a `Policy` from a picklable description (evaluation workers, `scvla eval --video`).

It assembles every kind of policy an evaluation runs: SPI and base + residual (`scvla.policies`), a LeRobot
baseline (`scvla.baselines`) and a served one (`scvla.serve`), so it sits above all of them.
"""

from __future__ import annotations

from dataclasses import dataclass

from scvla.baselines.lerobot_policy import LeRobotPolicy
from scvla.envs.tasks import get_task
from scvla.errors import ScvlaError
from scvla.policies.base import SPI_EXECUTE, BinaryGripper, GripperLatch, Policy
from scvla.policies.loading import load_policy
from scvla.policies.residual import load_residual_policy
from scvla.serve.client import connect


@dataclass(frozen=True)
class PolicySpec:
    """How a worker builds the policy: picklable, so it crosses process boundaries."""

    kind: str  # "spi", "residual", "lerobot" or "remote"
    checkpoint: str
    """The checkpoint folder; for "remote" the server's ws://HOST:PORT."""
    residual_scale: float | None = None
    """"residual" only: lambda, the residual scale (default: the checkpoint's evaluation scale)."""
    gripper: str = "continuous"
    """"binary": the gripper command snapped to the task planner's closed / open commands (`BinaryGripper`); "latch":
    binary with hysteresis (`GripperLatch`); "continuous": as the policy gives it."""
    execute: int | None = None
    """"latch" only: the actions executed per chunk (default SPI_EXECUTE)."""
    flow_noise: float = 1.0
    """"spi" and "residual" (its base) only: the flow's starting-noise scale (`SPIPolicy.noise_scale`)."""
    residual_direction: str = "learned"
    """"residual" only: "reversed" (a_base - lam * a_res) or "random" (a per-episode random reflection of a_res),
    controls (`ResidualPolicy.direction`)."""
    device: str = "cpu"
    """"spi" and "residual" only: where the networks run, a resolved `--device` ("cpu", "cuda")."""

    def __post_init__(self):  # here, so a caller hears of it before any worker starts
        if self.flow_noise != 1.0 and self.kind not in ("spi", "residual"):
            raise ScvlaError(f"--flow-noise applies to SPI and base + residual checkpoints, not a {self.kind!r} "
                             "policy: drop --flow-noise")
        if self.residual_direction != "learned" and self.kind != "residual":
            raise ScvlaError(f"--residual-direction applies to base + residual checkpoints, not a {self.kind!r} "
                             "policy: drop --residual-direction")


def build_policy(spec: PolicySpec, task: str, obs_mode: str | None) -> Policy:
    policy = _build(spec, task, obs_mode)
    closed = get_task(task).gripper_closed
    if spec.gripper == "binary":
        return BinaryGripper(policy, closed)
    if spec.gripper == "latch":
        return GripperLatch(policy, spec.execute or SPI_EXECUTE, closed=closed)
    if spec.gripper != "continuous":
        raise ScvlaError(f"unknown gripper mode {spec.gripper!r}: use 'continuous', 'binary' or 'latch'")
    return policy


def _build(spec: PolicySpec, task: str, obs_mode: str | None) -> Policy:
    if spec.kind == "spi":
        return load_policy(spec.checkpoint, task, obs_mode=obs_mode, noise_scale=spec.flow_noise, device=spec.device)
    if spec.kind == "residual":
        return load_residual_policy(spec.checkpoint, task, obs_mode=obs_mode, residual_scale=spec.residual_scale,
                                    flow_noise=spec.flow_noise, direction=spec.residual_direction,
                                    device=spec.device)
    if spec.kind == "lerobot":
        return LeRobotPolicy(spec.checkpoint, task)
    if spec.kind == "remote":  # one connection, so one server-side policy state, per worker
        return connect(spec.checkpoint, task=task)
    raise ScvlaError(f"unknown policy kind {spec.kind!r}")
