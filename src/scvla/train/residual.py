"""Stage II: online action refinement (OAR) with residual SAC (`scvla train-residual`), Algorithm 1.

Reads top to bottom: config -> guidance geometry -> the run's named steps (`OnlineRefinement`) ->
`train_residual`, which sets the run up (or resumes it) and loops. One iteration advances all `num_envs`
environments by one step (num_envs transitions), Algorithm 1 line by line:

    query_base   (a_base, p_hat, ds_hat) ~ pi_base: ONE batched base query for every env whose chunk ran out,
                 and for every finished episode whose chunk ran out, at its true last observation
    store        last step's transitions, completed with (o_w', a_base'), into the replay buffer
    evaluate / checkpoint when due (the buffer then holds every transition before `step`)
    collect      a = clip(a_base + lambda(step) * a_res), a_res ~ pi_res(o_w) (the `ResidualPolicy` in its
                 stochastic mode); step the envs; r = eta(p_hat) * w_guide * r_guide + r_env - c
    update       every `training_freq` transitions, once the schedule allows: `updates_per_train` SAC updates
    log_period   reward terms, schedule, speed, a diagnostics row (`scvla.runfolder.runlog`)

Guidance (reference code, `guide_origin="step"`): each base chunk fixes a goal point
P_goal = P_plan + R_plan ds_hat_pos (the local-frame prediction rotated into the world), and
r_guide_t = cos(P_{t+1} - P_t, P_goal - P_t). `guide_origin="chunk"` measures both vectors
from P_plan instead (the paper's P_{t+n} - P_t, n steps after the plan). Both aim at a point `ds_horizon` (5)
steps ahead, so with an execution period longer than that the base's own steps 6-8 of a chunk, having reached
it, are punished for going on. `guide_origin="heading"` (beyond the paper) compares each step's move with the
chunk's imagined heading P_goal - P_plan instead, which says the same as "step" while the TCP is on its way and
does not flip sign past the imagination horizon (`guidance_of`).

Resume: a checkpoint holds the SAC agent (networks, optimisers, alpha, sampling generator),
the schedule step, every random stream and (with `save_buffer`) the replay buffer. A resumed
run continues from the saved step with fresh episodes (episodes in flight are dropped; their
transitions up to the checkpoint are in the buffer). Pass a larger `total_steps` to extend a run.
"""

from __future__ import annotations

import dataclasses
import json
import re
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from scvla import checks
from scvla.runtime import Device, check_resume_device, progress_bar, resolve_device, threads_for
from scvla.checkpoint import (checkpoint_exists, load_train_state, read_meta, require, save_checkpoint, weights_hash,
                              with_defaults)
from scvla.runfolder.checkpoint_info import SPI_BASE, describe
from scvla.envs.factory import EnvConfig, ScvlaEnv
from scvla.envs.tasks import get_task
from scvla.envs.vector import VectorEnv
from scvla.errors import ScvlaError
from scvla.eval.plots import plot_learning_curves, read_curve
from scvla.eval.rollout import run_episode, summarize
from scvla.seeds import DEV_SEED_START, RL_SEEDS_PER_RUN, RL_TRAIN_SEED_START
from scvla.io import write_json_atomic
from scvla.policies.loading import load_policy
from scvla.policies.base import SPI_EXECUTE
from scvla.policies.residual import KIND, ResidualPolicy, plan_imagination
from scvla.policies.spi import SPIPolicy
from scvla.profiles import PROFILES, Budget
from scvla.provenance import code_version
from scvla.rl import (ReplayBuffer, ResidualSchedule, SACAgent, SACConfig, final_reward, get_eta_schedule,
                      guidance_reward, rotate_to_world, sac_config_for)
from scvla.rl.config import TABLE8
from scvla.rl.learner import LEARNERS, AsyncLearner, train_round
from scvla.runfolder.variants import DEFAULT_GUIDANCE, GUIDE_ORIGINS, file_name, reward_variant, trained_guidance
from scvla.runfolder.diagnostics import Diagnostics, plot_diagnostics
from scvla.runfolder.runlog import RunLog
from scvla.rl.sac import imagination_obs_stats

COLLECT_STREAM = 0x5EED  # --learner async: the loop's residual samples are seeded apart from the learner's
SAC_OVERRIDES = ("total_steps", "learning_starts", "exploration_steps", "residual_scale_train",
                 "residual_scale_eval", "batch_size", "utd", "training_freq", "buffer_size", "w_guide")
PARSE_TIME_ACTION_STD = (0.1,) * 6 + (1.0,)
TRAIN_SEED_START = RL_TRAIN_SEED_START  # training episodes never overlap demo, test or development seeds
# Switches that do not change what a run computes (a resumed run may change them).
NOT_IDENTITY = ("progress", "resume", "num_threads", "total_steps", "eval_every", "eval_episodes", "ckpt_every",
                "save_buffer", "out", "base", "device")  # device: the one resolved is checked on its own


@dataclass(frozen=True)
class TrainResidualConfig:
    """`scvla train-residual`: Stage II, a residual SAC policy on top of a frozen SPI base policy."""

    base: Path
    """Base policy checkpoint folder (runs/base/<run>/checkpoint, from `scvla train-base`); stays frozen."""
    task: str = "PlaceSphere-v1"
    """ManiSkill task id; the base policy must have been trained on it."""
    budget: Budget = "cpu"
    """SAC settings by name (`scvla.rl.sac_config_for`): 'paper' (Table 8), 'cpu' (this machine), 'tiny' (tests)."""
    seed: int = 0
    """Seeds the networks, the SAC and replay samplers, the base policy's noise and the training episodes."""
    out: Path | None = None
    """Run folder (default: runs/residual/<task>__<variant>__s<seed>)."""
    num_envs: int = 2
    """Parallel environments, one worker process each; the base policy runs batched in the main process."""
    total_steps: int | None = None
    """Override the budget's total env transitions (summed over envs); raise it to extend a finished run."""
    learning_starts: int | None = None
    """Override the buffer warm-up (phase 1: lambda = 0, no updates)."""
    exploration_steps: int | None = None
    """Override the residual-injection ramp (phase 2: lambda from 0 to the train scale)."""
    residual_scale_train: float | None = None
    """Override lambda, the residual scale, of the main phase (Table 8: 0.01, PegInsertionSide 0.1)."""
    residual_scale_eval: float | None = None
    """Override lambda of evaluation rollouts, and the checkpoint's default for `scvla eval` and `scvla serve`
    (their --residual-scale; Table 8: 0.005, PegInsertionSide 0.03)."""
    batch_size: int | None = None
    """Override the SAC batch size."""
    utd: float | None = None
    """Override the update-to-data ratio."""
    training_freq: int | None = None
    """Override how many transitions pass between rounds of updates."""
    buffer_size: int | None = None
    """Override the replay capacity (default: the budget's, i.e. its total steps)."""
    w_guide: float | None = None
    """Override the guidance weight (paper: 0.6)."""
    recipe: Literal["default", "paper"] = "default"
    """'paper': the paper's recipe exactly (raw o_w, critic on the executed action, Table 8 scales, none of the
    beyond-the-paper options), overriding the options below; 'default': those options as given."""
    obs_norm: Literal["base_stats", "none"] = "base_stats"
    """o_w into the actor and critics: normalised with the base's dataset statistics, or raw (the paper's)."""
    critic_input: Literal["executed", "base_res", "base_raw_res"] = "base_raw_res"
    """What the critics score with o_w: the executed action (the paper's), [a_base, lambda a_res], or [a_base, a_res]
    (default: the critic sees the residual at O(1), not moved by lambda <= 0.01; chosen on development seeds:
    results/dev/oar_StackCube_b42, +0.12 over the base against +0.06 for the executed action, neither significant)."""
    critic_layernorm: bool = False
    """Beyond the paper (RLPD): LayerNorm in the critics' hidden layers ('paper' recipe: off)."""
    critic_warmup: int = 0
    """Beyond the paper (ResFiT): gradient updates that train the critics only before the actor starts
    ('paper' recipe: 0)."""
    n_step: int = 1
    """Beyond the paper (ResFiT: 5): n-step TD targets, cut at episode ends ('paper' recipe: 1)."""
    residual_hold: bool = False
    """Beyond the paper: one residual per base chunk, held for its executed actions, learned from chunk-level
    (semi-MDP) targets (`SACAlgorithm.residual_hold`; 'paper' recipe: off)."""
    learner: Literal["sync", "async"] = "sync"
    """Where the SAC updates run (`scvla.rl.learner`): 'sync', in the loop between collection periods (the paper's
    schedule); 'async', in a learner process beside the loop, so collection and updates use two cores; collection
    then runs one training period (training_freq transitions) behind the updates."""
    residual_scale_rule: Literal["table8", "spread"] = "table8"
    """Where the residual scales come from: Table 8, or the base's demo action spread (tasks outside Table 8: always
    spread); --residual-scale-train / --residual-scale-eval override either."""
    eta: str = "reference"
    """Progress schedule eta(p_hat) of the guidance weight (`scvla.rl.ETA_SCHEDULES`); 'constant' is an ablation."""
    use_guidance: bool = True
    """False: the no-guidance ablation, r = r_env - c (the paper's also uses r_env 'sparse')."""
    r_env: Literal["normalized_dense", "sparse"] = "normalized_dense"
    """ManiSkill reward mode of r_env (reference code: normalized_dense)."""
    time_penalty: float = 1.0
    """c, subtracted from the reward every step."""
    guide_origin: Literal["step", "chunk", "heading"] = DEFAULT_GUIDANCE
    """Guidance reward geometry (`guidance_of`): the step's move against the goal as seen from the TCP now ('step',
    reference code), the move since the plan against the goal from the plan ('chunk', the paper's formula), or the
    step's move against the chunk's imagined heading ('heading', beyond the paper; 'paper' recipe: 'step')."""
    execute: int = SPI_EXECUTE
    """Base actions executed from each 16-step chunk before re-planning: the base's own evaluation period
    (SPI_EXECUTE; the reference code's 5 with --execute 5), so OAR refines the base as it is evaluated."""
    max_episode_steps: int | None = None
    """Episode limit for training and evaluation (default: the paper's limit for the task)."""
    eval_every: int | None = None
    """Env steps between evaluations (default by budget: paper 50k, cpu 5k, tiny 160); also at 0 and the end."""
    eval_episodes: int | None = None
    """Episodes per evaluation, deterministic residual at the eval scale (default: paper 50, cpu 10, tiny 1)."""
    ckpt_every: int | None = None
    """Env steps between checkpoints (default: eval_every); one is always written at the end."""
    save_buffer: bool = True
    """Keep the replay buffer in checkpoints (a resume without it refills before updating again)."""
    resume: bool = True
    """Continue the run found in the run folder (False: refuse to touch an existing run)."""
    num_threads: int = 1
    """Torch threads of the main process (each env worker uses one; 0: the cores free now)."""
    device: Device = "auto"
    """Where the frozen base policy, the SAC networks and their replay batches (and an async learner) run: 'auto'
    (CUDA if torch sees a GPU, else the CPU), 'cpu' or 'cuda'. The simulator's env workers stay on the CPU."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self):
        checks.at_least("--num-envs", self.num_envs, 1)
        checks.in_range("--execute", self.execute, 1, 16, hi_open=False)  # 16: the chunk length
        checks.one_of("--r-env", self.r_env, ["normalized_dense", "sparse"])
        checks.one_of("--guide-origin", self.guide_origin, list(GUIDE_ORIGINS))
        checks.one_of("--learner", self.learner, list(LEARNERS))
        for f in ("eval_every", "eval_episodes", "ckpt_every", "max_episode_steps"):
            checks.at_least(_flag(f), getattr(self, f), 1)
        checks.at_least("--num-threads", self.num_threads, 0)
        checks.at_least("--seed", self.seed, 0)
        checks.finite("--time-penalty", self.time_penalty)
        checks.residual_scale("--residual-scale-train", self.residual_scale_train)
        checks.residual_scale("--residual-scale-eval", self.residual_scale_eval)
        try:
            get_eta_schedule(self.eta)
        except KeyError as e:
            raise ScvlaError(f"--eta {self.eta!r}: {e.args[0]}") from None
        get_task(self.task)  # an unknown task fails here, in one line
        if self.residual_hold and self.n_step > 1:
            raise ScvlaError(f"--residual-hold with --n-step {self.n_step}: a held residual's target already spans "
                             "its chunk; drop --n-step")
        # Every override and their combination, checked now rather than at the first update; the base's action
        # spread (for derived residual scales) is not read yet, a stand-in of the right shape takes its place.
        self.sac_config(action_std=PARSE_TIME_ACTION_STD)
        checks.output_path("--out", self.run_dir(), "dir")

    @property
    def variant(self) -> str:
        return reward_variant(self.use_guidance, self.eta, self.r_env)

    @property
    def guidance(self) -> str:
        """The guidance geometry this run trains with: the 'paper' recipe keeps the reference code's."""
        return trained_guidance(self.recipe, self.guide_origin)

    def run_dir(self) -> Path:
        if self.out is not None:
            return self.out
        return Path("runs/residual") / f"{self.task}__{file_name(self.variant)}__s{self.seed}"

    def sac_config(self, action_std=None) -> SACConfig:
        """The budget's SACConfig with this config's overrides, seed and reward settings.
        `action_std`: the base's demo action std (for the "spread" residual scale and tasks outside Table 8)."""
        over = {k: getattr(self, k) for k in SAC_OVERRIDES if getattr(self, k) is not None}
        paper = self.recipe == "paper"
        try:
            base = sac_config_for(self.task, self.budget, scale_rule="table8" if paper else self.residual_scale_rule,
                                  action_std=action_std)
            return base.override(seed=self.seed, eta_schedule=self.eta, use_guidance=self.use_guidance,
                                 time_penalty=self.time_penalty,
                                 obs_norm="none" if paper else self.obs_norm,
                                 critic_input="executed" if paper else self.critic_input,
                                 critic_layernorm=self.critic_layernorm and not paper,
                                 critic_warmup=0 if paper else self.critic_warmup,
                                 n_step=1 if paper else self.n_step,
                                 residual_hold=self.residual_hold and not paper, **over)
        except (KeyError, ValueError) as e:
            # "SACAlgorithm.batch_size must be ..." -> "--batch-size must be ...": the option the user typed
            msg = re.sub(r"SAC\w+\.(\w+)", lambda m: _flag(m.group(1)) if m.group(1) in SAC_OVERRIDES
                         else m.group(0), str(e.args[0]))
            raise ScvlaError(msg) from None

    def cadence(self) -> tuple[int, int, int]:
        budget = PROFILES[self.budget].residual
        every, episodes = budget.eval_every, budget.eval_episodes
        every = every if self.eval_every is None else self.eval_every
        episodes = episodes if self.eval_episodes is None else self.eval_episodes
        return every, episodes, every if self.ckpt_every is None else self.ckpt_every


def _flag(field: str) -> str:
    return "--" + field.replace("_", "-")


def scale_report(sac: SACConfig, action_std) -> dict:
    """How the residual scale compares with the base's own action spread (printed and kept in the checkpoint)."""
    pos_std = float(np.mean(np.asarray(action_std, dtype=np.float64)[:3]))
    run = sac.schedule
    table8 = sac.task in TABLE8 and TABLE8[sac.task][3:] == (run.residual_scale_train, run.residual_scale_eval)
    return dict(rule="Table 8" if table8 else "derived from the base's action spread / overridden",
                base_pos_action_std=pos_std, base_action_std=[float(x) for x in np.asarray(action_std)],
                train_over_base_pos_std=run.residual_scale_train / max(pos_std, 1e-9))


# ----------------------------------------------------------------------------- guidance geometry


@dataclass
class Goal:
    """Where a base chunk's imagination says the TCP goes, fixed when the chunk is planned (guidance reward)."""

    origin: np.ndarray  # (3,) TCP position when the chunk was planned
    point: np.ndarray  # (3,) P_goal = origin + R ds_hat_pos (world frame)


def chunk_goal(obs: dict, ds_hat: np.ndarray, local_frame: bool) -> Goal:
    pos, quat = obs["tcp_pose"][:3].astype(np.float64), obs["tcp_pose"][3:]
    offset = rotate_to_world(quat, ds_hat[:3]) if local_frame else ds_hat[:3].astype(np.float64)
    return Goal(pos, pos + offset)


def guidance_of(kind: str, pos_t: np.ndarray, pos_next: np.ndarray, goals: list[Goal],
                min_norm: float = 1e-4) -> np.ndarray:
    """r_guide (N,) of one step from P_t to P_{t+1} under the chunks' goals, by `TrainResidualConfig.guide_origin`:

        step     cos(P_{t+1} - P_t,    P_goal - P_t)      reference code
        chunk    cos(P_{t+1} - P_plan, P_goal - P_plan)   the paper's P_{t+n} - P_t
        heading  cos(P_{t+1} - P_t,    P_goal - P_plan)   beyond the paper: never aims back once P_goal is passed
    """
    if kind not in GUIDE_ORIGINS:
        raise ValueError(f"unknown guidance geometry {kind!r}; known: {list(GUIDE_ORIGINS)}")
    origin = np.stack([g.origin for g in goals])
    point = np.stack([g.point for g in goals])
    start = origin if kind == "chunk" else pos_t
    target = point - (pos_t if kind == "step" else origin)
    return guidance_reward(start, pos_next, np.zeros((len(goals), 4)), target, min_norm=min_norm, local_frame=False)


@dataclass
class Transition:
    """Last step's transitions of all envs, waiting for (o_w', a_base'): known after the next base query."""

    o_w: np.ndarray  # (N, 16)
    a_base: np.ndarray  # (N, 7)
    a_res: np.ndarray  # (N, 7)
    lam: float
    reward: np.ndarray  # (N,)
    terminated: np.ndarray  # (N,) bool
    ended: np.ndarray  # (N,) bool: terminated or truncated
    decision: np.ndarray  # (N,) bool: a_res was drawn at t (always, unless held for a chunk)


RENAMED = {"residual_scale": "residual_scale_rule"}  # train-residual options renamed since a run recorded them


def _comparable(record: dict) -> dict:
    """A run's identity. An option the recorded run predates counts at its default (what that run ran with), so
    adding an option never strands a run in progress as 'another config'."""
    defaults = {f.name: f.default for f in dataclasses.fields(TrainResidualConfig)
                if f.default is not dataclasses.MISSING}
    recorded = {RENAMED.get(k, k): v for k, v in record["cfg"].items()}  # an option renamed since: its new name
    cfg = with_defaults(recorded, json.loads(json.dumps(defaults, default=str)))
    cfg = {k: v for k, v in cfg.items() if k not in NOT_IDENTITY}
    sac = {k: v for k, v in SACConfig.from_record(record["sac"]).to_record().items() if k != "total_steps"}
    # (the base's weights hash is checked on its own, with its own message: `train_residual`)
    return dict({k: v for k, v in record.items() if k != "base_weights_hash"}, cfg=cfg, sac=sac)


def evaluate_live(env: ScvlaEnv, policy: ResidualPolicy, episodes: int, execute: int, ds_horizon: int) -> dict:
    """The shared harness's episodes and summary, on the live actor (no checkpoint round trip)."""
    # Development seeds: the periodic evaluation steers nothing, but test seeds are kept for final rows only.
    records = [run_episode(env, policy, DEV_SEED_START + k, execute, ds_horizon) for k in range(episodes)]
    return dict(summarize(records), mean_length=float(np.mean([r["length"] for r in records])))


class OnlineRefinement:
    """One Stage II run: its state and the named steps of Algorithm 1 (module docstring), which `train_residual`
    calls in order. The store and checkpoint sit between the base query and the residual's sample, so that a
    checkpoint holds the transitions of every step before it, completed by that step's base query.
    """

    def __init__(self, cfg: TrainResidualConfig, sac: SACConfig, schedule: ResidualSchedule, base: SPIPolicy,
                 agent: SACAgent, rb: ReplayBuffer, env_cfg: EnvConfig, ckpt: Path, meta: dict, ds_horizon: int,
                 cadence: tuple[int, int, int]):
        self.cfg, self.sac, self.schedule, self.base, self.agent, self.rb = cfg, sac, schedule, base, agent, rb
        self.env_cfg, self.ckpt, self.meta, self.ds_horizon = env_cfg, ckpt, meta, ds_horizon
        self.n = n = cfg.num_envs
        self.eval_every, self.eval_episodes, self.ckpt_every = cadence  # env steps, episodes, env steps
        self.step, self.updates, self.episodes = 0, 0, 0
        first_update = schedule.learning_starts + sac.algo.training_freq
        self.next_train, self.next_eval, self.next_ckpt = first_update, 0, self.ckpt_every
        self.ep_index = [0] * n  # index of the episode running in each env (its seed follows from it)
        # Training collection: the residual sampled with the agent's generator, lambda set per step.
        low, high = sac.algo.action_low, sac.algo.action_high
        hold = sac.algo.residual_hold
        self.policy = ResidualPolicy(base, agent.actor, 0.0, cfg.execute, low, high,
                                     num_envs=n, deterministic=False, generator=agent.generator, hold=hold)
        self.eval_policy = ResidualPolicy(SPIPolicy(base.model, cfg.task), agent.actor, schedule.lam_eval(),
                                          cfg.execute, low, high, hold=hold)
        self.goals: list[Goal | None] = [None] * n
        self.pending: Transition | None = None
        self.lam = 0.0
        self.recent = deque(maxlen=20)  # (success, length) of the latest training episodes
        self.ep_ret, self.ep_env, self.ep_guide, self.ep_len = (np.zeros(n) for _ in range(4))
        self.terms_acc: dict[str, list[float]] = {}
        self.diag = Diagnostics()
        self.eval_env: ScvlaEnv | None = None
        self.last_eval: dict | None = None
        self.start = 0
        self.learner: AsyncLearner | None = None  # --learner async: the updates run there
        if cfg.learner == "async":  # the loop's residual samples get their own stream, the learner keeps the agent's
            self.collect_generator = torch.Generator(device=agent.device).manual_seed(sac.seed + COLLECT_STREAM)
            self.policy.generator = self.collect_generator

    def restore(self, state: dict) -> None:
        self.agent.load_state_dict(state["agent"])
        if self.cfg.learner == "async":
            self.collect_generator.set_state(state["collect_generator"])
        self.base.generator.set_state(state["base_generator"])
        torch.set_rng_state(state["torch_rng"])
        if state["buffer"] is not None:
            self.rb.load_state_dict(state["buffer"])
        self.rb.rng.bit_generator.state = state["buffer_rng"]
        self.step, self.updates, self.episodes = state["step"], state["updates"], state["episodes"]
        self.next_train, self.next_eval, self.next_ckpt = state["next_train"], state["next_eval"], state["next_ckpt"]
        self.ep_index = [k + 1 for k in state["ep_index"]]  # episodes in flight are dropped ...
        self.rb.end_episodes_in_flight()  # ... so no n-step window runs from them into the new ones

    def start_learner(self, obs_stats) -> None:
        """--learner async: the learner process, from the agent and buffer as they are now (fresh or restored)."""
        if self.cfg.learner == "async":
            self.learner = AsyncLearner(self.sac, obs_stats, self.rb.capacity, self.agent.state_dict(),
                                        self.rb.state_dict(), device=str(self.agent.device))

    def open_logs(self, resumed: bool) -> None:
        self.start = self.step
        self.log = RunLog(self.cfg.run_dir(), self.start, resumed)
        self.venv = VectorEnv(self.env_cfg, self.n)
        self.bar = progress_bar(self.sac.schedule.total_steps, "train-residual", self.start, self.cfg.progress)
        self.next_log = self.step + self.sac.algo.training_freq
        self.t0, self.eval_seconds, self.sps = time.time(), 0.0, 0.0

    def seed_of(self, env: int, k: int) -> int:
        return TRAIN_SEED_START + RL_SEEDS_PER_RUN * self.cfg.seed + k * self.n + env

    def reset_envs(self) -> None:
        self.obs = self.venv.reset([self.seed_of(i, self.ep_index[i]) for i in range(self.n)])

    def query_base(self) -> None:
        for i in self.policy.plan(self.obs):  # each new chunk fixes a goal point
            _, ds_hat = plan_imagination(self.policy.base.plans[i])
            self.goals[i] = chunk_goal(self.obs[i], ds_hat, self.sac.reward.guide_local_frame)

    def store(self) -> None:
        if self.pending is None:
            return
        p = self.pending
        o_w_next, a_base_next = self.policy.next_inputs(self.obs)
        row = dict(obs=p.o_w, a_base=p.a_base, a_res=p.a_res, reward=p.reward, next_obs=o_w_next,
                   a_base_next=a_base_next, terminated=p.terminated.astype(np.float32), lam=np.full(self.n, p.lam),
                   ended=p.ended.astype(np.float32), decision=p.decision.astype(np.float32))
        self.rb.add(**row)
        if self.learner is not None:
            self.learner.add(**row)  # its copy of the buffer gets the same rows, in the same order
        self.pending = None

    def evaluate(self) -> None:
        t_eval = time.time()
        self.sync_learner()  # the actor of every round submitted so far
        if self.eval_env is None:
            self.eval_env = ScvlaEnv(self.env_cfg)
        self.last_eval = evaluate_live(self.eval_env, self.eval_policy, self.eval_episodes, self.cfg.execute,
                                       self.ds_horizon)
        self.log.evaluation(self.step, self.last_eval, self.schedule.lam_eval())
        self.plot_curves()
        while self.next_eval <= self.step:
            self.next_eval += self.eval_every
        self.eval_seconds += time.time() - t_eval

    def plot_curves(self) -> None:
        """<run>/curves.png, rewritten at every evaluation: the learning curves so far, readable while a long run
        goes on (TensorBoard has the same under tb/)."""
        run = self.cfg.run_dir()  # (the CSV logs are unbuffered: every row is on disk)
        curves = {"evaluations (deterministic, eval scale)": read_curve(run, "eval")}
        train = read_curve(run, "train")
        if len(train["env_step"]):
            curves["training episodes (trailing 20)"] = train
        plot_learning_curves(curves, run / "curves.png", title=f"{self.cfg.task} Stage II, {self.step:,} of "
                             f"{self.sac.schedule.total_steps:,} env steps")

    def checkpoint(self, done: bool = False) -> None:
        if not done:
            while self.next_ckpt <= self.step:
                self.next_ckpt += self.ckpt_every
        if self.learner is None:
            agent, buffer_rng, extra = self.agent.state_dict(), self.rb.rng.bit_generator.state, {}
        else:  # the learner holds the agent that trains and the buffer's sampler
            self.sync_learner()
            agent, buffer_rng = self.learner.state()
            extra = dict(collect_generator=self.collect_generator.get_state())
        train_state = dict(step=self.step, updates=self.updates, episodes=self.episodes, next_train=self.next_train,
                           next_eval=self.next_eval, next_ckpt=self.next_ckpt, ep_index=self.ep_index,
                           agent=agent, base_generator=self.base.generator.get_state(),
                           torch_rng=torch.get_rng_state(),
                           buffer=self.rb.state_dict() if self.cfg.save_buffer else None,
                           buffer_rng=buffer_rng, **extra)
        save_checkpoint(self.ckpt, self.agent.actor, dict(self.meta, step=self.step, updates=self.updates, done=done),
                        train_state)

    def collect(self) -> None:
        reward, n = self.sac.reward, self.n
        self.lam = self.policy.lam = self.schedule.lam(self.step)
        pos_t = np.stack([o["tcp_pose"][:3] for o in self.obs]).astype(np.float64)  # (N, 3)
        p_hat, _ = self.policy.imagination()  # (N, 1), of the chunks in force at t
        out = self.policy.infer_batch(self.obs)  # base action of the chunk in force + sampled scaled residual
        self.diag.add("a_res_abs_mean", np.abs(out.a_res))
        self.diag.add("a_res_abs_max", np.abs(out.a_res))
        reset_seeds = [self.seed_of(i, self.ep_index[i] + 1) for i in range(n)]
        next_obs, r_env, term, trunc, infos = self.venv.step(out.actions[:, 0], reset_seeds)
        self.step += n

        # r = eta(p_hat) * w_guide * r_guide + r_env - c (p_hat, P_goal of the chunk in force at t).
        last_obs = [info["final_obs"] if (term[i] or trunc[i]) else next_obs[i] for i, info in enumerate(infos)]
        pos_next = np.stack([o["tcp_pose"][:3] for o in last_obs]).astype(np.float64)
        r_guide = guidance_of(self.cfg.guidance, pos_t, pos_next, self.goals, min_norm=reward.guide_min_norm)
        terms = final_reward(r_guide, p_hat, r_env, w_guide=reward.w_guide, time_penalty=reward.time_penalty,
                             eta=reward.eta_schedule, use_guidance=reward.use_guidance)
        for k, v in terms.as_dict().items():
            self.terms_acc.setdefault(k, []).append(float(v.mean()))
            self.diag.add(k, v)
        done_chunks = [i for i in range(n) if not self.policy.base.remaining(i)]  # imagination vs what happened
        if done_chunks:
            self.diag.add("ds_align_err_m", [float(np.linalg.norm(pos_next[i] - self.goals[i].point))
                                             for i in done_chunks])
        self.ep_ret += terms.total
        self.ep_env += terms.env
        self.ep_guide += terms.guide_term
        self.ep_len += 1
        self.pending = Transition(out.o_w, out.a_base, out.a_res, self.lam,
                                  np.array([float(x) for x in terms.total]), np.array([bool(x) for x in term]),
                                  np.array([bool(a) or bool(b) for a, b in zip(term, trunc)]),
                                  np.asarray(out.planned, dtype=bool) if self.sac.algo.residual_hold else np.ones(n, bool))
        for i in range(n):
            if term[i] or trunc[i]:
                self.policy.end_episode(i, infos[i]["final_obs"])
                self.end_episode(i, bool(infos[i]["success"]))
        self.obs = next_obs

    def end_episode(self, i: int, success: bool) -> None:
        self.episodes += 1
        self.recent.append((success, int(self.ep_len[i])))
        self.log.episode(dict(env_step=self.step, episode=self.episodes, env=i, seed=self.seed_of(i, self.ep_index[i]),
                              success=int(success), length=int(self.ep_len[i]), **{"return": float(self.ep_ret[i])},
                              env_return=float(self.ep_env[i]), guide_return=float(self.ep_guide[i]), lam=self.lam,
                              phase=self.schedule.phase(self.step - self.n).name.lower()))
        self.ep_index[i] += 1
        self.ep_ret[i] = self.ep_env[i] = self.ep_guide[i] = self.ep_len[i] = 0.0

    def update(self) -> None:
        """The rounds of SAC updates now due: run here (sync), or handed to the learner process (async) once it
        has returned the previous ones, whose actor the next period then collects with."""
        algo = self.sac.algo
        if not self.schedule.updates_allowed(self.step):
            return
        due = []
        while self.step >= self.next_train:
            self.next_train += algo.training_freq
            if len(self.rb) < algo.batch_size:
                continue  # resumed without the buffer: refill first
            due.append((self.step, self.schedule.lam(self.step)))
        if not due:
            return
        self.updates += len(due) * algo.updates_per_train
        if self.learner is None:
            for step, lam in due:
                self.log_round(step, train_round(self.agent, self.rb, algo, lam))
            return
        self.sync_learner()
        self.learner.submit(due)

    def sync_learner(self) -> None:
        """--learner async: wait for the round in flight, log it and load its actor into the loop's policy."""
        if self.learner is None:
            return
        result = self.learner.wait()
        for step, stats in result.rounds:
            self.log_round(step, stats)
        if result.actor is not None:
            self.agent.actor.load_state_dict(result.actor)

    def log_round(self, step: int, round_stats: dict[str, list[float]]) -> None:
        self.log.scalars({k: float(np.mean(v)) for k, v in round_stats.items()}, step)
        for name, key in (("qf_loss", "losses/qf_loss"), ("q_mean", "losses/qf1_values"), ("alpha", "losses/alpha")):
            self.diag.add(name, round_stats[key])

    def log_period(self) -> None:
        """Reward terms, schedule and speed (steps/s without evaluation time); the progress bar."""
        step, lam, recent = self.step, self.lam, self.recent
        self.sps = (step - self.start) / max(time.time() - self.t0 - self.eval_seconds, 1e-9)
        if step >= self.next_log:
            self.next_log += self.sac.algo.training_freq
            self.log.scalars({k: float(np.mean(v)) for k, v in self.terms_acc.items()}, step, "charts/reward_")
            self.terms_acc = {}
            self.log.scalars({"lambda": lam, "phase": int(self.schedule.phase(step)), "sps": self.sps,
                              "buffer_size": len(self.rb), "updates": self.updates}, step, "charts/")
            self.log.diagnostics_row(self.diag.row(
                step, lam=lam, train_success=np.mean([x for x, _ in recent]) if recent else "",
                train_length=np.mean([n for _, n in recent]) if recent else ""))
        self.bar.update(self.n)
        post = dict(sps=f"{self.sps:.0f}", lam=f"{lam:.4f}", phase=self.schedule.phase(step).name.lower())
        if recent:  # the latest 20 training episodes
            post.update(succ=f"{np.mean([s for s, _ in recent]):.2f}", len=f"{np.mean([n for _, n in recent]):.0f}")
        self.bar.set_postfix(post, refresh=False)

    def close(self) -> None:
        if self.learner is not None:
            self.learner.close()
        self.bar.close()
        self.venv.close()
        if self.eval_env is not None:
            self.eval_env.close()
        self.log.close()

    def finish(self) -> Path:
        """The diagnostics plot, train_summary.json and the closing line (after the last checkpoint)."""
        cfg, run = self.cfg, self.cfg.run_dir()
        plot_diagnostics(run, title=f"{cfg.task} Stage II ({cfg.variant}, recipe {cfg.recipe})")
        seconds = time.time() - self.t0
        collected = self.step > self.start  # False: a finished run whose summary was being completed
        summary = dict(steps=self.step, resumed_from=self.start, updates=self.updates, episodes=self.episodes,
                       seconds=round(seconds, 1), eval_seconds=round(self.eval_seconds, 1),
                       env_steps_per_s=round(self.sps, 1) if collected else None, eval=self.last_eval)
        write_json_atomic(run / "train_summary.json", summary)
        self.log.close_tb()
        ev = self.last_eval
        pace = f"{self.sps:.0f} env steps/s" if collected else "no steps left to run"
        print(f"[train-residual] done: {self.ckpt}  {self.step} steps, {self.updates} updates, {pace}; "
              f"eval success {ev['successes']}/{ev['episodes']}")
        return self.ckpt


# ----------------------------------------------------------------------------- training


def train_residual(cfg: TrainResidualConfig) -> Path:
    """Train (or resume, or skip if finished) and return the checkpoint folder."""
    device = resolve_device(cfg.device)
    torch.set_num_threads(threads_for(cfg.num_threads))
    run, n_envs = cfg.run_dir(), cfg.num_envs
    ckpt = run / "checkpoint"
    base_ckpt = Path(cfg.base).resolve()
    base_info = describe(base_ckpt, (SPI_BASE,))
    if cfg.task not in base_info.tasks:
        raise ScvlaError(f"--base {cfg.base} was trained on {base_info.tasks}, not {cfg.task!r}")
    base_norm = base_info.spi.normalizer
    if base_norm.obs_history > 1:  # Stage II queries the base at ended episodes' last states, out of order
        raise ScvlaError(f"--base {cfg.base} sees {base_norm.obs_history} state frames (--data.obs-history): "
                         "Stage II drives bases of one frame only; train its base without --data.obs-history")
    sac = cfg.sac_config(action_std=base_norm.action.std)
    schedule, total = ResidualSchedule.from_config(sac.schedule), sac.schedule.total_steps
    eval_every, eval_episodes, ckpt_every = cfg.cadence()
    obs_stats = imagination_obs_stats(base_norm.proprio.mean, base_norm.proprio.std, base_norm.delta_state.mean,
                                      base_norm.delta_state.std)
    scale_note = scale_report(sac, base_norm.action.std)
    record = dict(cfg=dataclasses.asdict(cfg), sac=sac.to_record(), base_checkpoint=str(base_ckpt),
                  base_step=base_info.trained.step, base_weights_hash=weights_hash(base_ckpt))
    record = json.loads(json.dumps(record, default=str))  # exactly as the checkpoint meta will hold it

    state = None
    if checkpoint_exists(ckpt):  # also recovers a checkpoint a crash left only as .checkpoint.old
        meta = read_meta(ckpt)
        if not cfg.resume:
            raise ScvlaError(f"{run} already holds a run: pass --resume or choose another --out")
        if meta.get("kind") == KIND:
            require(ckpt, meta, train_config=dict, step=int)
        if meta.get("kind") != KIND or _comparable(meta["train_config"]) != _comparable(record):
            raise ScvlaError(f"{run} holds a run with another config: use another --out (or delete {run})")
        was = meta["train_config"].get("base_weights_hash")  # None: recorded before weights were hashed
        if was is not None and was != record["base_weights_hash"]:
            raise ScvlaError(f"{run} refines other weights than {base_ckpt} holds now ({was}, now "
                             f"{record['base_weights_hash']}): the base was re-trained; use another --out (or delete "
                             f"{run})")
        if meta["step"] >= total and (run / "train_summary.json").exists():
            print(f"[train-residual] {run} already finished ({meta['step']} steps); nothing to do")
            return ckpt
        check_resume_device(run, meta.get("device"), device)  # its generators' states are that device's
        if meta["step"] >= total:  # killed after its last checkpoint, before its summary: evaluate and write it
            print(f"[train-residual] {run} finished ({meta['step']} steps) without its summary; completing it")
        state = load_train_state(ckpt)
        if state is None:
            raise ScvlaError(f"{ckpt} has no training state to resume from: delete {run} to train from scratch, "
                             "or choose another --out")
        if meta["step"] < total:
            print(f"[train-residual] resuming {run} from step {meta['step']} of {total}")

    # The frozen base policy (main process, batched over envs), the agent and the buffer.
    base = load_policy(base_ckpt, cfg.task, seed=cfg.seed, device=device)
    ds_horizon = base_info.ds_horizon
    agent = SACAgent(sac, device=device, obs_stats=obs_stats)
    rb = ReplayBuffer(sac.schedule.buffer_size, seed=sac.seed)
    meta = dict(kind=KIND, task=cfg.task, tasks=[cfg.task], base_checkpoint=str(base_ckpt),
                obs_mode=base_info.obs_mode, execute=cfg.execute, sac=sac.to_record(),
                train_config=record, num_parameters=agent.num_params(), code=code_version(), device=device.type,
                residual_scale_check=scale_note, ds_horizon=ds_horizon)
    env_cfg = EnvConfig(task=cfg.task, obs_mode=base_info.obs_mode, max_episode_steps=cfg.max_episode_steps,
                        reward_mode=cfg.r_env)
    oar = OnlineRefinement(cfg, sac, schedule, base, agent, rb, env_cfg, ckpt, meta, ds_horizon,
                           (eval_every, eval_episodes, ckpt_every))
    if state is not None:
        oar.restore(state)
    oar.start_learner(obs_stats)
    run.mkdir(parents=True, exist_ok=True)
    oar.open_logs(resumed=state is not None)
    if oar.start == 0:
        oar.log.hyperparameters(record)
        print(f"[train-residual] {cfg.task} ({cfg.variant}, recipe {cfg.recipe}): {total} steps, "
              f"{n_envs} envs, {agent.num_params() / 1e3:.1f}k SAC parameters, base {cfg.base} -> {run}")
        print(f"[train-residual] residual scale: train {schedule.train_scale}, eval {schedule.eval_scale} "
              f"({scale_note['rule']}); {scale_note['train_over_base_pos_std']:.2f} of the base's position-action "
              f"std {scale_note['base_pos_action_std']:.4f}; o_w {sac.algo.obs_norm}, "
              f"critic sees {sac.algo.critic_input}" + (", LayerNorm critics" if sac.algo.critic_layernorm else "")
              + (f", critic warm-up {sac.algo.critic_warmup} updates" if sac.algo.critic_warmup else "")
              + (f", {sac.algo.n_step}-step targets" if sac.algo.n_step > 1 else "")
              + (f", one residual per chunk of {cfg.execute} (chunk-level targets)" if sac.algo.residual_hold else ""))

    # Algorithm 1, one iteration = one step of every env (num_envs transitions).
    try:
        oar.reset_envs()
        while True:
            oar.query_base()
            oar.store()
            finished = oar.step >= total
            if oar.step >= oar.next_eval or finished:
                oar.evaluate()
            if finished:
                break
            if oar.step >= oar.next_ckpt:
                oar.checkpoint()
            oar.collect()
            oar.update()
            oar.log_period()
        oar.checkpoint(done=True)  # (async: the learner's state, so before it closes)
    finally:
        oar.close()
    return oar.finish()
