"""A checkpoint loaded once for serving, and one policy state per connection.

The weights (DiT, residual actor) are shared by every connection; what is per connection is the
policy's state: the flow-noise generator and, for base + residual, the base chunk being executed.
Connections therefore never see each other's noise stream or chunk queue. The shared modules are
only read (`eval()`, no_grad), so concurrent inferences in the server's thread pool are safe.

Served kinds, through the same `Policy` contract the evaluation harness uses (`infer`, one observation):
  spi       one observation -> the chunk (16 x 7); execute `execute` actions, then re-plan
  residual  base + residual: one observation -> one action (a 1 x 7 chunk) and whether the base re-planned
            ("planned"); the base chunk is re-planned server-side every `execute` steps, so a client sends
            every control step
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from scvla.checkpoint import load_weights
from scvla.errors import ScvlaError
from scvla.policies.base import SPI_EXECUTE, Policy
from scvla.policies.loading import load_model
from scvla.policies.residual import ResidualPolicy, build_actor, from_record
from scvla.policies.spi import SPIPolicy
from scvla.runfolder.checkpoint_info import RESIDUAL, SPI_BASE, CheckpointInfo, describe
from scvla.serve import protocol as P

ACTION_DIM = 7  # pd_ee_delta_pose: 3 position + 3 rotation (axis-angle) deltas + gripper, in [-1, 1]
CONTROL_MODE = "pd_ee_delta_pose"


class Session:
    """One connection's policy: `step(obs)` -> the reply's payload (without server_timing)."""

    def __init__(self, policy: Policy):
        self.policy = policy

    def reset(self) -> None:
        self.policy.reset()

    def reseed(self, seed: int) -> None:
        self.policy.reseed(seed)

    def step(self, obs: dict[str, np.ndarray]) -> dict:
        out = self.policy.infer(obs)
        reply = {P.ACTIONS: out["actions"]}
        if "planned" in out:  # a policy that re-plans itself (base + residual)
            reply[P.PLANNED] = bool(out["planned"])
        # plain numbers, not arrays: openpi's ActionChunkBroker slices every array along the chunk axis
        if "progress" in out:
            reply[P.P_HAT] = float(out["progress"][0])
        if "delta_state" in out:
            reply[P.DS_HAT] = [float(x) for x in out["delta_state"]]
        return reply


@dataclass(frozen=True)
class ServedPolicy:
    """A loaded checkpoint: its metadata frame and a factory of per-connection sessions."""

    kind: str
    task: str
    fields: list[P.ObsField]
    chunk_length: int
    """Actions in each reply."""
    execute: int
    """Actions a client executes from each reply before sending the next observation."""
    record: dict
    """What `scvla eval --remote` records about the served checkpoint (no server paths)."""
    new_policy: Callable[[], Policy]

    def new_session(self) -> Session:
        return Session(self.new_policy())

    def metadata(self) -> dict:
        return {
            "protocol": P.PROTOCOL, "policy_kind": self.kind, "task": self.task, "control_mode": CONTROL_MODE,
            "chunk_length": self.chunk_length, "action_dim": ACTION_DIM, "execute": self.execute,
            "observation": {f.key: f.spec() for f in self.fields},
            "checkpoint": self.record,
        }


def _pick_task(info: CheckpointInfo, task: str | None) -> str:
    tasks = info.tasks
    if task is None:
        if len(tasks) != 1:
            raise ScvlaError(f"{info.folder} was trained on {tasks}: pick the one to serve with --task")
        return tasks[0]
    if task not in tasks:
        raise ScvlaError(f"{info.folder} was trained on {tasks}, not {task!r}: serve one of those with --task")
    return task


def _spi_record(info: CheckpointInfo) -> dict:
    t = info.trained
    return dict(kind="spi", name=info.folder.parent.name, step=t.step, tasks=info.tasks, obs_mode=info.obs_mode,
                ablation=info.spi.policy.ablation, budget=t.budget, train_seed=t.seed, demo_hash=t.demo_hash,
                weights=info.spi.weights, state_noise=info.spi.state_noise, ds_horizon=info.ds_horizon,
                train_code=t.code)


def _fields(model, task: str, obs_mode: str) -> list[P.ObsField]:
    return P.observation_fields(obs_mode, state_dim=model.normalizer.raw_state_width(task),
                                num_views=model.cfg.num_views)


def served_spi(model, task: str, obs_mode: str, execute: int, record: dict) -> ServedPolicy:
    """An in-memory SPI model (`SPIPolicyModel`) as a served chunk policy."""
    horizon = model.dit_cfg.action_horizon
    if not 1 <= execute <= horizon:
        raise ScvlaError(f"execute={execute}: must be in 1..{horizon} (the chunk length)")
    n = model.normalizer
    if n.obs_history > 1 and execute != n.history_stride:  # its frames are the observations it is sent
        raise ScvlaError(f"this checkpoint sees {n.obs_history} state frames {n.history_stride} steps apart: serve it "
                         f"with --execute {n.history_stride}")
    return ServedPolicy("spi", task, _fields(model, task, obs_mode), horizon, execute, dict(record, execute=execute),
                        lambda: SPIPolicy(model, task))


def load_served(checkpoint: str | Path, task: str | None = None, execute: int = SPI_EXECUTE,
                residual_scale: float | None = None, device: str | torch.device = "cpu") -> ServedPolicy:
    """An SPI base checkpoint (`scvla train-base`) or a residual one (`scvla train-residual`), ready to serve.

    execute: for an SPI checkpoint, the actions a client should run from each chunk (recommended in the
    metadata; the server cannot enforce it). A residual checkpoint re-plans at its own training period.
    residual_scale: lambda (default: the checkpoint's evaluation scale, `ResidualInfo.scale`).
    device: where the networks run (every session shares them).
    """
    folder = Path(checkpoint)
    info = describe(folder, (SPI_BASE, RESIDUAL), hint="serve a LeRobot baseline with LeRobot's own policy server")
    task = _pick_task(info, task)
    base_folder = info.residual.base_checkpoint if info.kind == RESIDUAL else folder
    if not (base_folder / "config.json").exists():
        raise ScvlaError(f"{folder} refers to the base checkpoint {base_folder}, which no longer exists")
    model, base_info = load_model(base_folder, device)
    record = _spi_record(base_info)
    if info.kind == SPI_BASE:
        return served_spi(model, task, base_info.obs_mode, execute, record)

    res, t = info.residual, info.trained
    sac = res.sac
    actor = build_actor(sac)
    load_weights(folder, actor)
    actor.to(device).eval()
    scale = res.scale(residual_scale)
    record = dict(kind="residual", name=folder.parent.name, step=t.step, tasks=info.tasks, obs_mode=info.obs_mode,
                  variant=res.variant, budget=t.budget, residual_scale=scale, execute=info.execute,
                  ds_horizon=info.ds_horizon, train_code=t.code, rl_seed=t.seed, train_seed=record["train_seed"],
                  demo_hash=record["demo_hash"], base=record)

    def new_policy() -> ResidualPolicy:
        return from_record(SPIPolicy(model, task), actor, sac, scale, info.execute)

    return ServedPolicy("residual", task, _fields(model, task, base_info.obs_mode), 1, 1, record, new_policy)
