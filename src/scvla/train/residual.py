"""Stage II: online action refinement (OAR) with residual SAC (`scvla train-residual`), Algorithm 1.

Reads top to bottom: config -> run folder and resume -> envs and frozen base policy -> loop.
One loop iteration advances all `num_envs` environments by one step (num_envs transitions):

    1. query the base policy ONCE (one batched `infer_batch`) for every env whose chunk ran out,
       and for every finished episode whose chunk ran out at its true last observation;
    2. complete last step's transitions with (o_w', a_base') and add them to the replay buffer;
    3. evaluate / checkpoint when due (the buffer then holds every transition before `step`);
    4. a = clip(a_base + lambda(step) * a_res), a_res ~ pi_res(o_w); step the envs;
    5. r = eta(p_hat) * w_guide * r_guide + r_env - c, every term logged;
    6. every `training_freq` transitions, once the schedule allows: `updates_per_train` SAC updates.

Guidance (reference code, `guide_origin="step"`): each base chunk fixes a goal point
P_goal = P_plan + R_plan ds_hat_pos (the local-frame prediction rotated into the world), and
r_guide_t = cos(P_{t+1} - P_t, P_goal - P_t). `guide_origin="chunk"` measures both vectors
from P_plan instead (the paper's P_{t+n} - P_t, n steps after the plan).

Resume: a checkpoint holds the SAC agent (networks, optimisers, alpha, sampling generator),
the schedule step, every random stream and (with `save_buffer`) the replay buffer. A resumed
run continues from the saved step with fresh episodes (episodes in flight are dropped; their
transitions up to the checkpoint are in the buffer). Pass a larger `total_steps` to extend a run.
"""

from __future__ import annotations

import csv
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
from scvla.checkpoint import checkpoint_exists, dataclass_dict, load_train_state, read_meta, require, save_checkpoint
from scvla.checkpoint_info import SPI_BASE, describe
from scvla.envs.factory import EnvConfig, ScvlaEnv
from scvla.envs.tasks import get_task
from scvla.envs.vector import VectorEnv
from scvla.errors import ScvlaError
from scvla.eval.rollout import run_episode, summarize
from scvla.seeds import DEV_SEED_START, RL_SEEDS_PER_RUN, RL_TRAIN_SEED_START
from scvla.io import atomic_path, write_json_atomic
from scvla.policies.loading import load_policy
from scvla.policies.residual import KIND, ResidualPolicy, plan_imagination
from scvla.policies.spi import SPIPolicy
from scvla.profiles import PROFILES, Budget
from scvla.provenance import code_version
from scvla.rl import (ReplayBuffer, ResidualSchedule, SACAgent, SACConfig, combine_action, final_reward,
                      get_eta_schedule, guidance_reward, imagination_obs, rotate_to_world, sac_config_for)
from scvla.rl.config import TABLE8
from scvla.rl.variants import file_name, reward_variant
from scvla.train.diagnostics import FIELDS as DIAG_FIELDS
from scvla.train.diagnostics import FILE as DIAG_FILE
from scvla.train.diagnostics import Diagnostics, plot_diagnostics
from scvla.rl.sac import imagination_obs_stats

SAC_OVERRIDES = ("total_steps", "learning_starts", "exploration_steps", "residual_scale_train",
                 "residual_scale_eval", "batch_size", "utd", "training_freq", "buffer_size", "w_guide")
PARSE_TIME_ACTION_STD = (0.1,) * 6 + (1.0,)
TRAIN_SEED_START = RL_TRAIN_SEED_START  # training episodes never overlap demo, test or development seeds
EPISODE_FIELDS = ("env_step", "episode", "env", "seed", "success", "length", "return", "env_return",
                  "guide_return", "lam", "phase")
EVAL_FIELDS = ("env_step", "episodes", "success_rate", "mean_length", "mean_length_success", "lam")
# Switches that do not change what a run computes (a resumed run may change them).
NOT_IDENTITY = ("progress", "resume", "num_threads", "total_steps", "eval_every", "eval_episodes", "ckpt_every",
                "save_buffer", "out", "base")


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
    """Override lambda of the main phase (Table 8: 0.01, PegInsertionSide 0.1)."""
    residual_scale_eval: float | None = None
    """Override lambda of evaluation rollouts (Table 8: 0.005, PegInsertionSide 0.03)."""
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
    """'paper': the paper's recipe exactly (raw o_w, critic on the executed action, Table 8 scales), overriding the
    three options below; 'default': those options as given."""
    obs_norm: Literal["base_stats", "none"] = "base_stats"
    """o_w into the actor and critics: normalised with the base's dataset statistics, or raw (the paper's)."""
    critic_input: Literal["executed", "base_res", "base_raw_res"] = "executed"
    """What the critics score with o_w: the executed action, [a_base, lambda a_res], or [a_base, a_res]."""
    residual_scale: Literal["table8", "spread"] = "table8"
    """Residual scales from Table 8, or from the base's demo action spread (tasks outside Table 8: always spread)."""
    eta: str = "reference"
    """Progress schedule eta(p_hat) of the guidance weight (`scvla.rl.ETA_SCHEDULES`); 'constant' is an ablation."""
    use_guidance: bool = True
    """False: the no-guidance ablation, r = r_env - c (the paper's also uses r_env 'sparse')."""
    r_env: Literal["normalized_dense", "sparse"] = "normalized_dense"
    """ManiSkill reward mode of r_env (reference code: normalized_dense)."""
    time_penalty: float = 1.0
    """c, subtracted from the reward every step."""
    guide_origin: Literal["step", "chunk"] = "step"
    """Guidance vectors from the current TCP position ('step', reference code) or from the plan's ('chunk')."""
    execute: int = 5
    """Base actions executed from each 16-step chunk before re-planning (reference code: 5)."""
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
    """Torch threads of the main process (each env worker uses one)."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self):
        checks.at_least("--num-envs", self.num_envs, 1)
        checks.in_range("--execute", self.execute, 1, 16, hi_open=False)  # 16: the chunk length
        checks.one_of("--r-env", self.r_env, ["normalized_dense", "sparse"])
        checks.one_of("--guide-origin", self.guide_origin, ["step", "chunk"])
        for f in ("eval_every", "eval_episodes", "ckpt_every", "max_episode_steps", "num_threads"):
            checks.at_least(_flag(f), getattr(self, f), 1)
        checks.at_least("--seed", self.seed, 0)
        checks.finite("--time-penalty", self.time_penalty)
        try:
            get_eta_schedule(self.eta)
        except KeyError as e:
            raise ScvlaError(f"--eta {self.eta!r}: {e.args[0]}") from None
        get_task(self.task)  # an unknown task fails here, in one line
        # Every override and their combination, checked now rather than at the first update; the base's action
        # spread (for derived residual scales) is not read yet, a stand-in of the right shape takes its place.
        self.sac_config(action_std=PARSE_TIME_ACTION_STD)
        checks.output_path("--out", self.run_dir(), "dir")

    @property
    def variant(self) -> str:
        return reward_variant(self.use_guidance, self.eta, self.r_env)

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
            base = sac_config_for(self.task, self.budget, scale="table8" if paper else self.residual_scale,
                                  action_std=action_std)
            return dataclasses.replace(base, seed=self.seed, eta_schedule=self.eta, use_guidance=self.use_guidance,
                                       time_penalty=self.time_penalty,
                                       obs_norm="none" if paper else self.obs_norm,
                                       critic_input="executed" if paper else self.critic_input, **over)
        except (KeyError, ValueError) as e:
            # "SACConfig.batch_size must be ..." -> "--batch-size must be ...": the option the user typed
            msg = re.sub(r"SACConfig\.(\w+)", lambda m: _flag(m.group(1)) if m.group(1) in SAC_OVERRIDES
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
    table8 = sac.task in TABLE8 and TABLE8[sac.task][3:] == (sac.residual_scale_train, sac.residual_scale_eval)
    return dict(rule="Table 8" if table8 else "derived from the base's action spread / overridden",
                base_pos_action_std=pos_std, base_action_std=[float(x) for x in np.asarray(action_std)],
                train_over_base_pos_std=sac.residual_scale_train / max(pos_std, 1e-9))


# ----------------------------------------------------------------------------- per-env bookkeeping


@dataclass
class Plan:
    """The base chunk in force for one env."""

    actions: list[np.ndarray]  # base actions still to execute, each (7,)
    p_hat: np.ndarray  # (1,)
    ds_hat: np.ndarray  # (7,)
    origin: np.ndarray  # (3,) TCP position when the chunk was planned
    goal: np.ndarray  # (3,) P_goal = origin + R ds_hat_pos (world frame)


def make_plan(out: dict, obs: dict, execute: int, local_frame: bool) -> Plan:
    p_hat, ds_hat = plan_imagination(out)
    pos, quat = obs["tcp_pose"][:3].astype(np.float64), obs["tcp_pose"][3:]
    offset = rotate_to_world(quat, ds_hat[:3]) if local_frame else ds_hat[:3].astype(np.float64)
    return Plan(list(out["actions"][:execute]), p_hat, ds_hat, pos, pos + offset)


@dataclass
class Pending:
    """A transition waiting for (o_w', a_base'), known only after the next base query."""

    o_w: np.ndarray
    a_base: np.ndarray
    a_res: np.ndarray
    lam: float
    reward: float
    terminated: bool
    final_obs: dict | None = None  # the episode ended here: its true last observation
    final_plan: Plan | None = None  # ... and the chunk in force there, if it had actions left


def o_w_of(obs_list: list[dict], plans: list[Plan]) -> np.ndarray:
    return imagination_obs(np.stack([o["tcp_pose"] for o in obs_list]), np.stack([o["gripper"] for o in obs_list]),
                           np.stack([p.ds_hat for p in plans]), np.stack([p.p_hat for p in plans]))  # (N, 16)


class CsvLog:
    """Append-only CSV, flushed per row; on resume, rows after the resumed step are dropped."""

    def __init__(self, path: Path, fields: tuple[str, ...], resume_step: int | None):
        self.path, self.fields = path, fields
        if resume_step is not None and path.exists():
            with open(path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["env_step"]) <= resume_step]
            with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
                w = csv.DictWriter(f, fields)
                w.writeheader()
                w.writerows(rows)
        new = not path.exists()
        self.file = open(path, "a", newline="")
        self.writer = csv.DictWriter(self.file, fields)
        if new:
            self.writer.writeheader()
            self.file.flush()

    def write(self, row: dict) -> None:
        self.writer.writerow(row)
        self.file.flush()

    def close(self) -> None:
        self.file.close()


def _comparable(record: dict) -> dict:
    cfg = {k: v for k, v in record["cfg"].items() if k not in NOT_IDENTITY}
    sac = {k: v for k, v in record["sac"].items() if k != "total_steps"}
    return dict(record, cfg=cfg, sac=sac)


def evaluate_live(env: ScvlaEnv, policy: ResidualPolicy, episodes: int, execute: int, ds_horizon: int) -> dict:
    """The shared harness's episodes and summary, on the live actor (no checkpoint round trip)."""
    # Development seeds: the periodic evaluation steers nothing, but test seeds are kept for final rows only.
    records = [run_episode(env, policy, DEV_SEED_START + k, execute, ds_horizon) for k in range(episodes)]
    return dict(summarize(records), mean_length=float(np.mean([r["length"] for r in records])))


# ----------------------------------------------------------------------------- training


def train_residual(cfg: TrainResidualConfig) -> Path:
    """Train (or resume, or skip if finished) and return the checkpoint folder."""
    torch.set_num_threads(cfg.num_threads)
    run, n_envs = cfg.run_dir(), cfg.num_envs
    ckpt = run / "checkpoint"
    base_ckpt = Path(cfg.base).resolve()
    base_info = describe(base_ckpt, (SPI_BASE,))
    if cfg.task not in base_info.tasks:
        raise ScvlaError(f"--base {cfg.base} was trained on {base_info.tasks}, not {cfg.task!r}")
    base_norm = base_info.spi.normalizer
    sac = cfg.sac_config(action_std=base_norm.action.std)
    schedule = ResidualSchedule.from_config(sac)
    eval_every, eval_episodes, ckpt_every = cfg.cadence()
    obs_stats = imagination_obs_stats(base_norm.proprio.mean, base_norm.proprio.std, base_norm.delta_state.mean,
                                      base_norm.delta_state.std)
    scale_note = scale_report(sac, base_norm.action.std)
    record = dict(cfg=dataclasses.asdict(cfg), sac=dataclass_dict(sac), base_checkpoint=str(base_ckpt),
                  base_step=base_info.trained.step)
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
        if meta["step"] >= sac.total_steps:
            print(f"[train-residual] {run} already finished ({meta['step']} steps); nothing to do")
            return ckpt
        state = load_train_state(ckpt)
        if state is None:
            raise ScvlaError(f"{ckpt} has no training state to resume from: delete {run} to train from scratch, "
                             "or choose another --out")
        print(f"[train-residual] resuming {run} from step {meta['step']} of {sac.total_steps}")

    # The frozen base policy (main process, batched over envs), the agent and the buffer.
    base = load_policy(base_ckpt, cfg.task, seed=cfg.seed)
    ds_horizon = base_info.ds_horizon
    agent = SACAgent(sac, obs_stats=obs_stats)
    rb = ReplayBuffer(sac.buffer_size, seed=sac.seed)
    step, updates, ep_done = 0, 0, 0
    next_train, next_eval, next_ckpt = sac.learning_starts + sac.training_freq, 0, ckpt_every
    ep_index = [0] * n_envs  # index of the episode running in each env (its seed follows from it)
    if state is not None:
        agent.load_state_dict(state["agent"])
        base.generator.set_state(state["base_generator"])
        torch.set_rng_state(state["torch_rng"])
        if state["buffer"] is not None:
            rb.load_state_dict(state["buffer"])
        rb.rng.bit_generator.state = state["buffer_rng"]
        step, updates, ep_done = state["step"], state["updates"], state["episodes"]
        next_train, next_eval, next_ckpt = state["next_train"], state["next_eval"], state["next_ckpt"]
        ep_index = [k + 1 for k in state["ep_index"]]  # episodes in flight are dropped
    run.mkdir(parents=True, exist_ok=True)
    start = step

    def seed_of(env: int, k: int) -> int:
        return TRAIN_SEED_START + RL_SEEDS_PER_RUN * cfg.seed + k * n_envs + env

    meta_base = dict(kind=KIND, task=cfg.task, tasks=[cfg.task], base_checkpoint=str(base_ckpt),
                     obs_mode=base_info.obs_mode, execute=cfg.execute, sac=dataclass_dict(sac),
                     train_config=record, num_parameters=agent.num_params(), code=code_version(),
                     residual_scale_check=scale_note, ds_horizon=ds_horizon)

    def save(done: bool) -> None:
        train_state = dict(step=step, updates=updates, episodes=ep_done, next_train=next_train, next_eval=next_eval,
                           next_ckpt=next_ckpt, ep_index=ep_index, agent=agent.state_dict(),
                           base_generator=base.generator.get_state(), torch_rng=torch.get_rng_state(),
                           buffer=rb.state_dict() if cfg.save_buffer else None, buffer_rng=rb.rng.bit_generator.state)
        save_checkpoint(ckpt, agent.actor, dict(meta_base, step=step, updates=updates, done=done), train_state)

    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    # Everything logged at step <= start came before that checkpoint: purge only what came after it.
    writer = SummaryWriter(str(run / "tb"), purge_step=start + 1 if start else None)
    if start == 0:
        rows = {**{f"cfg.{k}": v for k, v in record["cfg"].items()},
                **{f"sac.{k}": v for k, v in record["sac"].items()}}
        writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in rows.items()))
        print(f"[train-residual] {cfg.task} ({cfg.variant}, recipe {cfg.recipe}): {sac.total_steps} steps, "
              f"{n_envs} envs, {agent.num_params() / 1e3:.1f}k SAC parameters, base {base_ckpt} -> {run}")
        print(f"[train-residual] residual scale: train {sac.residual_scale_train}, eval {sac.residual_scale_eval} "
              f"({scale_note['rule']}); {scale_note['train_over_base_pos_std']:.2f} of the base's position-action "
              f"std {scale_note['base_pos_action_std']:.4f}; o_w {sac.obs_norm}, critic sees {sac.critic_input}")
    ep_log = CsvLog(run / "episodes.csv", EPISODE_FIELDS, start if state else None)
    eval_log = CsvLog(run / "eval.csv", EVAL_FIELDS, start if state else None)
    diag, diag_log = Diagnostics(), CsvLog(run / DIAG_FILE, DIAG_FIELDS, start if state else None)
    env_cfg = EnvConfig(task=cfg.task, obs_mode=base_info.obs_mode, max_episode_steps=cfg.max_episode_steps,
                        reward_mode=cfg.r_env)
    venv = VectorEnv(env_cfg, n_envs)
    eval_env = None
    eval_policy = ResidualPolicy(SPIPolicy(base.model, cfg.task), agent.actor, schedule.lam_eval(), cfg.execute,
                                 sac.action_low, sac.action_high)
    bar = tqdm(total=sac.total_steps, initial=start, desc="train-residual", disable=not cfg.progress,
               dynamic_ncols=True)
    recent = deque(maxlen=20)  # (success, length) of the latest training episodes
    ep_ret, ep_env, ep_guide, ep_len = (np.zeros(n_envs) for _ in range(4))
    terms_acc: dict[str, list[float]] = {}
    next_log = step + sac.training_freq
    t0, eval_seconds, last_eval, sps = time.time(), 0.0, None, 0.0
    try:
        obs = venv.reset([seed_of(i, ep_index[i]) for i in range(n_envs)])
        plans: list[Plan | None] = [None] * n_envs
        pending: list[Pending | None] = [None] * n_envs
        while True:
            # 1. One batched base query: finished episodes whose chunk ran out, envs that need a new chunk.
            asks = [(i, pending[i].final_obs, True) for i in range(n_envs)
                    if pending[i] is not None and pending[i].final_obs is not None and pending[i].final_plan is None]
            asks += [(i, obs[i], False) for i in range(n_envs) if plans[i] is None or not plans[i].actions]
            if asks:
                outs = base.infer_batch([o for _, o, _ in asks])
                for (i, o, final), out in zip(asks, outs):
                    plan = make_plan(out, o, cfg.execute, sac.guide_local_frame)
                    if final:
                        pending[i].final_plan = plan
                    else:
                        plans[i] = plan

            # 2. Complete last step's transitions: o_w' and a_base' at the next (or true last) observation.
            if pending[0] is not None:
                nxt = [(p.final_obs, p.final_plan) if p.final_obs is not None else (obs[i], plans[i])
                       for i, p in enumerate(pending)]
                rb.add(np.stack([p.o_w for p in pending]), np.stack([p.a_base for p in pending]),
                       np.stack([p.a_res for p in pending]), np.array([p.reward for p in pending]),
                       o_w_of([o for o, _ in nxt], [pl for _, pl in nxt]), np.stack([pl.actions[0] for _, pl in nxt]),
                       np.array([p.terminated for p in pending], dtype=np.float32),
                       lam=np.array([p.lam for p in pending]))
                pending = [None] * n_envs

            # 3. Evaluate (deterministic residual at the eval scale), checkpoint, stop.
            finished = step >= sac.total_steps
            if step >= next_eval or finished:
                t_eval = time.time()
                if eval_env is None:
                    eval_env = ScvlaEnv(env_cfg)
                last_eval = evaluate_live(eval_env, eval_policy, eval_episodes, cfg.execute, ds_horizon)
                mls = last_eval["mean_length_success"]
                eval_log.write(dict(env_step=step, episodes=last_eval["episodes"],
                                    success_rate=last_eval["success_rate"], mean_length=last_eval["mean_length"],
                                    mean_length_success="" if mls is None else mls, lam=schedule.lam_eval()))
                writer.add_scalar("eval/success_rate", last_eval["success_rate"], step)
                writer.add_scalar("eval/mean_length", last_eval["mean_length"], step)
                if mls is not None:
                    writer.add_scalar("eval/mean_length_success", mls, step)
                while next_eval <= step:
                    next_eval += eval_every
                eval_seconds += time.time() - t_eval
            if finished:
                break
            if step >= next_ckpt:
                while next_ckpt <= step:
                    next_ckpt += ckpt_every
                save(done=False)

            # 4. Act: base action of the chunk in force + scaled residual sampled from the actor.
            lam = schedule.lam(step)
            o_w = o_w_of(obs, plans)  # (N, 16)
            pos_t = np.stack([o["tcp_pose"][:3] for o in obs]).astype(np.float64)  # (N, 3)
            a_base = np.stack([p.actions.pop(0) for p in plans])  # (N, 7)
            a_res = agent.act(o_w)  # (N, 7), stochastic
            diag.add("a_res_abs_mean", np.abs(a_res))
            diag.add("a_res_abs_max", np.abs(a_res))
            action = combine_action(a_base, a_res, lam, sac.action_low, sac.action_high)
            reset_seeds = [seed_of(i, ep_index[i] + 1) for i in range(n_envs)]
            next_obs, r_env, term, trunc, infos = venv.step(action, reset_seeds)
            step += n_envs

            # 5. Reward: r = eta(p_hat) * w_guide * r_guide + r_env - c (p_hat, P_goal of the chunk in force at t).
            last_obs = [info["final_obs"] if (term[i] or trunc[i]) else next_obs[i] for i, info in enumerate(infos)]
            pos_next = np.stack([o["tcp_pose"][:3] for o in last_obs]).astype(np.float64)
            origin = pos_t if cfg.guide_origin == "step" else np.stack([p.origin for p in plans])
            goal = np.stack([p.goal for p in plans])
            r_guide = guidance_reward(origin, pos_next, np.zeros((n_envs, 4)), goal - origin,
                                      min_norm=sac.guide_min_norm, local_frame=False)
            terms = final_reward(r_guide, np.stack([p.p_hat for p in plans]), r_env, w_guide=sac.w_guide,
                                 time_penalty=sac.time_penalty, eta=sac.eta_schedule, use_guidance=sac.use_guidance)
            for k, v in terms.as_dict().items():
                terms_acc.setdefault(k, []).append(float(v.mean()))
                diag.add(k, v)
            done_chunks = [i for i in range(n_envs) if not plans[i].actions]  # imagination vs what happened
            if done_chunks:
                diag.add("ds_align_err_m", [float(np.linalg.norm(pos_next[i] - plans[i].goal)) for i in done_chunks])
            ep_ret += terms.total
            ep_env += terms.env
            ep_guide += terms.guide_term
            ep_len += 1
            for i in range(n_envs):
                pending[i] = Pending(o_w[i], a_base[i], a_res[i], lam, float(terms.total[i]), bool(term[i]))
                if term[i] or trunc[i]:
                    pending[i].final_obs = infos[i]["final_obs"]
                    pending[i].final_plan = plans[i] if plans[i].actions else None
                    plans[i] = None
                    ep_done += 1
                    success = bool(infos[i]["success"])
                    recent.append((success, int(ep_len[i])))
                    ep_log.write(dict(env_step=step, episode=ep_done, env=i, seed=seed_of(i, ep_index[i]),
                                      success=int(success), length=int(ep_len[i]), **{"return": float(ep_ret[i])},
                                      env_return=float(ep_env[i]), guide_return=float(ep_guide[i]), lam=lam,
                                      phase=schedule.phase(step - n_envs).name.lower()))
                    writer.add_scalar("charts/episode_return", ep_ret[i], step)
                    writer.add_scalar("charts/episode_length", ep_len[i], step)
                    writer.add_scalar("charts/success", float(success), step)
                    ep_index[i] += 1
                    ep_ret[i] = ep_env[i] = ep_guide[i] = ep_len[i] = 0.0
            obs = next_obs

            # 6. SAC updates every `training_freq` transitions once phase 2 has begun.
            if schedule.updates_allowed(step):
                while step >= next_train:
                    next_train += sac.training_freq
                    if len(rb) < sac.batch_size:
                        continue  # resumed without the buffer: refill first
                    round_stats: dict[str, list[float]] = {}
                    for _ in range(sac.updates_per_train):
                        for k, v in agent.update(rb.sample(sac.batch_size), lam=schedule.lam(step)).items():
                            round_stats.setdefault(k, []).append(v)
                        updates += 1
                    for k, v in round_stats.items():
                        writer.add_scalar(k, float(np.mean(v)), step)
                    for name, key in (("qf_loss", "losses/qf_loss"), ("q_mean", "losses/qf1_values"),
                                      ("alpha", "losses/alpha")):
                        diag.add(name, round_stats[key])

            # Logging: reward terms, schedule and speed (steps/s without evaluation time).
            sps = (step - start) / max(time.time() - t0 - eval_seconds, 1e-9)
            if step >= next_log:
                next_log += sac.training_freq
                for k, v in terms_acc.items():
                    writer.add_scalar(f"charts/reward_{k}", float(np.mean(v)), step)
                terms_acc = {}
                for k, v in {"lambda": lam, "phase": int(schedule.phase(step)), "sps": sps, "buffer_size": len(rb),
                             "updates": updates}.items():
                    writer.add_scalar(f"charts/{k}", v, step)
                row = diag.row(step, lam=lam, train_success=np.mean([x for x, _ in recent]) if recent else "",
                               train_length=np.mean([n for _, n in recent]) if recent else "")
                diag_log.write(row)
                for k, v in row.items():
                    if k != "env_step" and v != "":
                        writer.add_scalar(f"diagnostics/{k}", float(v), step)
            bar.update(n_envs)
            post = dict(sps=f"{sps:.0f}", lam=f"{lam:.4f}", phase=schedule.phase(step).name.lower())
            if recent:  # the latest 20 training episodes
                post.update(succ=f"{np.mean([s for s, _ in recent]):.2f}", len=f"{np.mean([n for _, n in recent]):.0f}")
            bar.set_postfix(post, refresh=False)
    finally:
        bar.close()
        venv.close()
        if eval_env is not None:
            eval_env.close()
        ep_log.close()
        eval_log.close()
        diag_log.close()
    save(done=True)
    plot_diagnostics(run, title=f"{cfg.task} Stage II ({cfg.variant}, recipe {cfg.recipe})")
    seconds = time.time() - t0
    summary = dict(steps=step, resumed_from=start, updates=updates, episodes=ep_done, seconds=round(seconds, 1),
                   eval_seconds=round(eval_seconds, 1), env_steps_per_s=round(sps, 1), eval=last_eval)
    write_json_atomic(run / "train_summary.json", summary)
    writer.close()
    print(f"[train-residual] done: {ckpt}  {step} steps, {updates} updates, {sps:.0f} env steps/s; eval success "
          f"{last_eval['successes']}/{last_eval['episodes']}")
    return ckpt
