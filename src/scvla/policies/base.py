"""The one policy contract (openpi style, batched) and the one wrapper that executes its chunks.

A `Policy` plans for a batch of observations at once: `infer_batch(obs, envs)` -> `Chunks`, one action
chunk per observation plus the imagination that came with it (progress p_hat, delta-state ds_hat).
`envs` names the env slot of each observation; only policies with per-env state read it (base +
residual keeps a base chunk in force per env, LeRobot its own action queue). `infer(obs)` is the
one-observation form openpi's clients and our server speak.

Implemented by: `SPIPolicy` (16-action chunks), `ResidualPolicy` (base + residual: a new 1-action chunk
every step), `LeRobotPolicy` (1-action chunks from LeRobot's own queue), `RemotePolicy` (whatever the
server serves). A policy that chunks internally says so in `info.execute` and marks the rows whose
imagination comes from a plan made in this call (`Chunks.planned`).

`ChunkExecutor` turns any policy into one action per env per step: per-env action queues, the first
`execute` actions of each chunk, then a new chunk; all envs that need one are planned in ONE
`infer_batch` call, in env order. Evaluation, Stage II collection and the server all go through it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, Sequence

import numpy as np

from scvla.errors import ScvlaError

Obs = dict[str, np.ndarray]  # one env's observation (see ScvlaEnv)


@dataclass(frozen=True)
class PolicyInfo:
    """What a policy tells whoever executes it."""

    chunk_length: int
    """Actions per chunk."""
    execute: int | None = None
    """The re-planning period a policy keeps itself (base + residual: its base's; LeRobot: n_action_steps);
    None: the executor's choice."""


@dataclass
class Chunks:
    """One row per observation; actions in env units."""

    actions: np.ndarray  # (B, H, 7)
    progress: np.ndarray | None = None  # (B, 1) p_hat; None: the policy has no progress head
    delta_state: np.ndarray | None = None  # (B, 7) ds_hat; None: no delta-state head
    planned: np.ndarray | None = None  # (B,) bool: the row's imagination is a new plan; None: every row is

    def row(self, i: int) -> dict[str, np.ndarray]:
        """Row i as openpi's dict: 'actions' (H, 7), and 'progress' (1,), 'delta_state' (7,), 'planned' if present."""
        out = {"actions": self.actions[i]}
        if self.progress is not None:
            out["progress"] = self.progress[i]
        if self.delta_state is not None:
            out["delta_state"] = self.delta_state[i]
        if self.planned is not None:
            out["planned"] = self.planned[i]
        return out


class Policy(Protocol):
    info: PolicyInfo

    def reset(self, envs: Sequence[int] | None = None) -> None:
        """Forget the per-env state of `envs` (all if None): a new episode starts there."""
        ...

    def reseed(self, seed: int) -> None:
        """Fix the policy's noise stream (the harness does this per episode seed)."""
        ...

    def infer_batch(self, obs: Sequence[Obs], envs: Sequence[int] | None = None) -> Chunks:
        """A chunk for each observation; envs[k] is the env slot of obs[k] (default 0, 1, ...)."""
        ...

    def infer(self, obs: Obs) -> dict[str, np.ndarray]:
        """One observation (env slot 0): `infer_batch([obs]).row(0)`."""
        ...


class BatchedPolicy:
    """Mix-in: the one-observation `infer` and a no-op `reset` of a policy written as `infer_batch`."""

    def reset(self, envs: Sequence[int] | None = None) -> None:
        pass

    def infer(self, obs: Obs) -> dict[str, np.ndarray]:
        return self.infer_batch([obs]).row(0)


@dataclass
class Plan:
    """One env's chunk in force."""

    actions: list[np.ndarray]  # the actions still to execute, each (7,)
    progress: np.ndarray | None = None  # (1,)
    delta_state: np.ndarray | None = None  # (7,)
    planned: bool = True  # its imagination is new (see Chunks.planned)


@dataclass
class Step:
    """The executor's output for one env step of all envs."""

    actions: np.ndarray  # (N, 7)
    planned: np.ndarray  # (N,) bool: a new plan was made for this env at this step
    progress: np.ndarray | None = None  # (N, 1) of the plans in force
    delta_state: np.ndarray | None = None  # (N, 7)


class BinaryGripper(BatchedPolicy):
    """Any policy with its gripper command (the last action dimension) snapped to the two values its task's motion
    planner uses: open +1, closed `closed` (-1; LiftPegUpright -0.6, `TaskSpec.gripper_closed`), at their midpoint.

    Motion-planned demonstrations only ever give those two commands, but a flow or diffusion policy averages between
    them near a decision (-0.4, +0.8, ...): a half-closed command grips with less force and drifts towards release,
    or closes the fingers part-way in the air (LeRobot's DP on the peg tasks, docs/development.md). This executes what
    the demonstrations did. An execution-time choice, off by default (`scvla eval --gripper binary`); imagination and
    every other dimension pass through unchanged."""

    def __init__(self, policy: Policy, closed: float = -1.0):
        self.policy, self.info, self.closed = policy, policy.info, float(closed)
        self.threshold = (1.0 + self.closed) / 2

    def reset(self, envs: Sequence[int] | None = None) -> None:
        self.policy.reset(envs)

    def reseed(self, seed: int) -> None:
        self.policy.reseed(seed)

    def infer_batch(self, obs: Sequence[Obs], envs: Sequence[int] | None = None) -> Chunks:
        chunks = self.policy.infer_batch(obs, envs)
        actions = np.array(chunks.actions, copy=True)
        actions[..., -1] = np.where(actions[..., -1] < self.threshold, self.closed, 1.0)
        return Chunks(actions=actions, progress=chunks.progress, delta_state=chunks.delta_state,
                      planned=chunks.planned)


class GripperLatch(BatchedPolicy):
    """A binary gripper with hysteresis: it closes (to `closed`, as `BinaryGripper`) as soon as the policy commands
    closing (below the midpoint of open and closed), and opens only once the policy has commanded opening for `hold`
    consecutive executed steps.

    Why: StackCube failures on development seeds (`results/dev/milestones_e8/`) grasp the cube in 94% of episodes
    but often let it go mid-carry: a new chunk asks to open, the next to close again, so the gripper chatters at
    the re-planning period and drops what it holds. With `hold` above the executed part of one chunk, a single
    chunk's contrary plan cannot open the gripper; a deliberate release (every chunk from then on says open) is
    delayed by `hold` steps. An execution-time choice for evaluation (`scvla eval --gripper latch`): the state is
    per env and advances through the `execute` actions the executor will run of each chunk, so the wrapped policy
    must be driven by a `ChunkExecutor` with that period. Every other dimension and the imagination pass through."""

    def __init__(self, policy: Policy, execute: int, hold: int | None = None, closed: float = -1.0):
        self.policy, self.info, self.execute = policy, policy.info, execute
        self.closed, self.threshold = float(closed), (1.0 + float(closed)) / 2
        self.hold = execute + 1 if hold is None else hold
        if self.hold < 1:
            raise ScvlaError(f"gripper latch hold={self.hold}: must be >= 1")
        self.state: dict[int, tuple[bool, int]] = {}  # env -> (closed, consecutive open commands while closed)

    def reset(self, envs: Sequence[int] | None = None) -> None:
        self.policy.reset(envs)
        for env in list(self.state) if envs is None else envs:
            self.state.pop(env, None)

    def reseed(self, seed: int) -> None:
        self.policy.reseed(seed)

    def infer_batch(self, obs: Sequence[Obs], envs: Sequence[int] | None = None) -> Chunks:
        chunks = self.policy.infer_batch(obs, envs)
        actions = np.array(chunks.actions, copy=True)
        for k, env in enumerate(range(len(obs)) if envs is None else envs):
            closed, opens = self.state.get(env, (False, 0))  # episodes start open, as the demonstrations do
            after_executed = None
            for j in range(actions.shape[1]):
                if actions[k, j, -1] < self.threshold:
                    closed, opens = True, 0
                elif closed:
                    opens += 1
                    if opens >= self.hold:
                        closed, opens = False, 0
                actions[k, j, -1] = self.closed if closed else 1.0
                if j + 1 == self.execute:
                    after_executed = (closed, opens)
            self.state[env] = after_executed or (closed, opens)
        return Chunks(actions=actions, progress=chunks.progress, delta_state=chunks.delta_state,
                      planned=chunks.planned)


GRIPPER_MODES = ("continuous", "binary", "latch")
RESIDUAL_DIRECTIONS = ("learned", "reversed", "random")
"""A base + residual policy's residual as trained, and two evaluation controls (`ResidualPolicy.direction`)."""


SPI_EXECUTE = 8
"""Actions an SPI policy executes from each 16-action chunk before re-planning. The reference code executes 5;
8 was chosen on development seeds (results/dev/execute_*: LiftPegUpright +0.19 [+0.07, +0.31] over three base
seeds, no task worse). `--execute 5` runs the reference code's period."""


@dataclass
class ChunkExecutor:
    """Executes the first `execute` actions of each chunk of `policy`, per env, then asks for a new one."""

    policy: Policy
    execute: int = SPI_EXECUTE
    num_envs: int = 1
    plans: list[Plan | None] = field(init=False)
    fresh: set[int] = field(init=False, default_factory=set)  # envs with a new plan not yet acted on

    def __post_init__(self):
        if self.execute < 1:
            raise ValueError(f"execute={self.execute}: must be >= 1")
        own = self.policy.info.execute
        if own is not None and own != self.execute:
            raise ScvlaError(f"this policy re-plans every {own} steps, not {self.execute}: evaluate it with "
                             f"--execute {own}")
        self.plans = [None] * self.num_envs

    def reset(self, envs: Sequence[int] | None = None) -> None:
        self.policy.reset(envs)
        for i in range(self.num_envs) if envs is None else envs:
            self.drop(i)

    def reseed(self, seed: int) -> None:
        self.policy.reseed(seed)

    def drop(self, env: int) -> None:
        """The env's chunk goes (its episode ended); the next step plans anew."""
        self.plans[env] = None
        self.fresh.discard(env)

    def remaining(self, env: int) -> int:
        """Actions left in the env's chunk in force."""
        plan = self.plans[env]
        return 0 if plan is None else len(plan.actions)

    def plan(self, obs: Sequence[Obs], extra: Sequence[tuple[int, Obs]] = ()) -> tuple[list[int], list[Plan]]:
        """ONE policy query: a chunk for each (env, observation) of `extra` (returned, not executed; Stage II
        bootstraps from them), then one for every env whose chunk ran out. -> (the envs planned, extra's plans)."""
        need = [i for i in range(self.num_envs) if not self.remaining(i)]
        if not need and not extra:
            return [], []
        chunks = self.policy.infer_batch([o for _, o in extra] + [obs[i] for i in need],
                                         envs=[e for e, _ in extra] + need)
        plans = [Plan(list(chunks.actions[k][: self.execute]),
                      None if chunks.progress is None else chunks.progress[k],
                      None if chunks.delta_state is None else chunks.delta_state[k],
                      True if chunks.planned is None else bool(chunks.planned[k])) for k in range(len(chunks.actions))]
        for i, plan in zip(need, plans[len(extra):]):
            self.plans[i] = plan
            self.fresh.add(i)
        return need, plans[: len(extra)]

    def act(self, obs: Sequence[Obs]) -> Step:
        """The action each env executes now (planning those whose chunk ran out first)."""
        self.plan(obs)
        plans = self.plans
        planned = np.array([i in self.fresh and plans[i].planned for i in range(self.num_envs)])
        self.fresh.clear()
        actions = np.stack([p.actions.pop(0) for p in plans])  # (N, 7)
        progress = None if plans[0].progress is None else np.stack([p.progress for p in plans])
        delta_state = None if plans[0].delta_state is None else np.stack([p.delta_state for p in plans])
        return Step(actions, planned, progress, delta_state)
