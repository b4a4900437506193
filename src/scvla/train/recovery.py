"""Recovery demonstrations: DAgger with the motion planner as the expert (beyond the paper).

Why: the 1,000-demo StackCube bases fail one way (`results/dev/placing_hist2_demos1000/`, traced step by step with
`scripts/trace_episodes.py`): they set the red cube down 2-3.5 cm off the green one's centre, it tips off, and the
arm stops where it is for the rest of the 800 steps. No motion-planned demo starts from a cube that fell, so the
policy has never seen what to do there. DAgger's answer (Ross et al., 2011) is to label the states the learner
itself reaches with the expert's actions; here the expert is the task's motion planner, which can plan from any
simulator state.

For each seed (from `--seed-start`, in the demo range, past the base set's seeds) the checkpoint's policy runs
from the seed's initial state, as `scvla eval` runs it (its execution period, the seed's flow noise). It hands
over to the planner at the first of:
  - *lost*: a milestone it had reached (`scvla.envs.milestones`) has not held for `LOST_STEPS` steps while no later
    one holds (StackCube: the cube was on the green one, or in the gripper, and is neither now; releasing the cube
    onto the green one is not a loss, since the later milestone holds);
  - *idle*: the TCP has moved under `IDLE_MM` mm per step for `IDLE_STEPS` steps;
  - `--recover-max-steps` policy steps, or the task's step limit.
A seed the policy succeeds from gives no demo. The planner's plan from the hand-over state, converted to
pd_ee_delta_pose by the same replay as every demo (`scvla.data.demos`), is the recovery demo; it is kept only if
its replay succeeds. The set: the base set's demos, then the first --num recovery demos, one folder, one hash,
with the checkpoint's weights hash in its manifest. Each seed runs in a fork of its worker, so the set is a pure
function of (base set, checkpoint, settings).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from scvla.data.demos import DemoConfig, DemoWorker, make_demos
from scvla.data.format import check_manifest
from scvla.envs.milestones import milestones_for
from scvla.errors import ScvlaError
from scvla.policies.base import SPI_EXECUTE, ChunkExecutor
from scvla.policies.loading import load_policy
from scvla.runfolder.checkpoint_info import SPI_BASE, describe

LOST_STEPS = 20  # a reached milestone gone this long (a grasp probe flickers for a step or two; a cube falls in ~10)
IDLE_STEPS = 50  # the failed bases stop dead (0.0-0.4 cm over their last 100 steps); a working arm never pauses 50
IDLE_MM = 0.5


class Handover:
    """When a rollout is handed to the planner: fed each step's milestones (in the task's order, whether each holds)
    and TCP position, it names the reason the first time one applies ("lost" or "idle"), else None."""

    def __init__(self, milestones: int, tcp: np.ndarray):
        self.reached = [False] * milestones
        self.lost = self.idle = 0
        self.tcp = np.asarray(tcp, dtype=np.float64)

    def update(self, holds: list[bool], tcp: np.ndarray) -> str | None:
        self.reached = [r or h for r, h in zip(self.reached, holds)]
        top_reached = max((i for i, r in enumerate(self.reached) if r), default=-1)
        top_holding = max((i for i, h in enumerate(holds) if h), default=-1)
        self.lost = self.lost + 1 if top_holding < top_reached else 0
        tcp = np.asarray(tcp, dtype=np.float64)
        self.idle = self.idle + 1 if np.linalg.norm(tcp - self.tcp) * 1000 < IDLE_MM else 0
        self.tcp = tcp
        return "lost" if self.lost >= LOST_STEPS else "idle" if self.idle >= IDLE_STEPS else None


class RecoveryWorker(DemoWorker):
    """A demo worker that first rolls the checkpoint's policy out and plans from where it failed."""

    def __init__(self, cfg: DemoConfig):
        super().__init__(cfg)
        info = describe(cfg.recover_from, (SPI_BASE,))
        self.execute = info.execute or SPI_EXECUTE
        self.policy = load_policy(cfg.recover_from, cfg.task, "state")

    def rollout(self, seed: int) -> tuple[dict | None, dict]:
        """The policy from the seed's initial state: (the hand-over simulator state, or None if it succeeded; a
        record of how it went)."""
        env = self.target
        ex = ChunkExecutor(self.policy, execute=self.execute)
        ex.reset()
        ex.reseed(seed)
        obs, info = env.reset(seed=seed)
        unwrapped = env.env.unwrapped
        milestones = milestones_for(self.cfg.task, info)
        handover = Handover(len(milestones), obs["tcp_pose"][:3])
        limit = min(self.cfg.recover_max_steps or env.cfg.episode_limit, env.cfg.episode_limit)
        for t in range(limit):
            obs, _, _, truncated, info = env.step(ex.act([obs]).actions[0])
            if info["success"]:
                return None, dict(policy_steps=t + 1, handover="policy succeeded")
            why = handover.update([bool(m.probe(unwrapped, info)) for m in milestones], obs["tcp_pose"][:3])
            if why or truncated:
                return env.get_state_dict(), dict(policy_steps=t + 1, handover=why or "truncated")
        return env.get_state_dict(), dict(policy_steps=limit, handover="step limit")

    def run(self, seed: int, start: dict | None = None) -> dict:
        state, how = self.rollout(seed)
        if state is None:
            return dict(seed=seed, planned=False, replayed=False, length=0) | how
        return super().run(seed, start=state) | how


def make_recovery_demos(cfg: DemoConfig, progress: bool = True) -> Path:
    """`scvla demos --recover-from CKPT --recover-base FOLDER`: the base set plus --num recovery demos."""
    if not Path(cfg.recover_from).is_dir():
        raise ScvlaError(f"--recover-from {cfg.recover_from}: no such checkpoint folder (runs/base/<run>/checkpoint)")
    info = describe(cfg.recover_from, (SPI_BASE,), hint="recover an SPI base checkpoint's failures")
    if cfg.task not in info.tasks:
        raise ScvlaError(f"--recover-from {cfg.recover_from} was trained on {info.tasks}, not {cfg.task}")
    if info.obs_mode != "state":
        raise ScvlaError(f"--recover-from {cfg.recover_from} takes {info.obs_mode!r} observations; recovery demos "
                         "are state demos: use a state checkpoint")
    base = check_manifest(cfg.recover_base, task=cfg.task, obs_mode="state")
    if info.trained.demo_hash is not None and base["demo_hash"] != info.trained.demo_hash:
        raise ScvlaError(f"--recover-base {cfg.recover_base} holds demo set {base['demo_hash']}, but the checkpoint "
                         f"was trained on {info.trained.demo_hash}: pass the folder it was trained on")
    last = max(int(e["seed"]) for e in base["episodes"])
    if cfg.seed_start <= last:
        raise ScvlaError(f"--seed-start {cfg.seed_start}: the base set's demos use seeds up to {last}; start the "
                         f"recovery seeds past them (--seed-start {last + 1} or later)")
    return make_demos(cfg, progress=progress, worker_cls=RecoveryWorker)
