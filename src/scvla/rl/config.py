"""`SACConfig`: every knob of the residual SAC stage (paper Appendix D, Table 8), at a named budget.

    cfg = sac_config_for("StackCube-v1", budget="cpu")
    cfg = cfg.override(eta_schedule="constant")   # an ablation
    cfg.algo.gamma, cfg.reward.w_guide, cfg.schedule.total_steps

Three parts, composed with the task and seed in `SACConfig`:
    SACSchedule   the run's length and lambda phases (Table 8's per-task row, scaled by the budget)
    SACAlgorithm  the SAC learner: discount, rates, batch, UTD, networks, entropy, critic input
    SACReward     the shaped reward: guidance weight, eta schedule, time penalty
A checkpoint keeps them as ONE flat record (`to_record` / `from_record`), as it always has.

Budgets (their numbers: `scvla.profiles`):
    paper  Table 8 as printed (sized for a GPU).
    cpu    one task in well under 30 min on this 2-core machine, one thread (arithmetic below).
    tiny   a few hundred steps and small networks, for tests; still reaches gradient updates.

CPU arithmetic (`SACAgent.update`, one thread, 3x256 actor and twin critics, measured here
three times on the shared 2-core machine):
    batch 1024: 62-86 ms per update (Table 8's setting: ~30-43 ms per env step at UTD 0.5);
    batch 256: 21-27 ms per update; act() ~0.2 ms.
    Per env step at batch 256, UTD 0.5: 10.5-13.5 ms of updates + ~4 ms simulator
    (~8.7 ms PegInsertionSide) + ~3.6 ms base policy (18 ms per chunk, 5 actions executed)
    + 0.2 ms actor = 18-21 ms (23-26 ms PegInsertionSide).
    StackCube, PlaceSphere: 40k * 18-21 ms = 12-14 min; LiftPegUpright: 48k (Table 8's 6:5
    ratio to StackCube) -> 14-17 min; PegInsertionSide: 40k * 23-26 ms = 15-17 min.
    That leaves ~10 min of the 30 for evaluation rollouts and slower moments.
    learning_starts and exploration_steps keep Table 8's fractions of the total steps.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass, field, fields, replace

from scvla.checks import did_you_mean
from scvla.profiles import get_profile
from scvla.rl.rewards import ETA_SCHEDULES

OBS_DIM = 16
"""o_w: TCP pose 7 + gripper 1 + ds_hat 7 + p_hat 1 (see `scvla.rl.sac.imagination_obs`)."""
ACT_DIM = 7
"""pd_ee_delta_pose: delta position 3, delta rotation 3, gripper 1."""

CRITIC_INPUTS = ("executed", "base_res", "base_raw_res")
OBS_NORMS = ("none", "base_stats")


def _check(part, ok: bool, name: str, cond: str) -> None:
    if not ok:
        raise ValueError(f"{type(part).__name__}.{name} must be {cond}, got {getattr(part, name)!r}")


def _positive_ints(part, *names: str) -> None:
    for f in names:
        v = getattr(part, f)
        _check(part, isinstance(v, numbers.Integral) and v > 0, f, "a positive int")


def _finite(part, *names: str, positive: bool = False) -> None:
    for f in names:
        v = getattr(part, f)
        ok = math.isfinite(v) and (v > 0 if positive else v >= 0)
        _check(part, ok, f, "finite and > 0" if positive else "finite and >= 0")


@dataclass(frozen=True)
class SACSchedule:
    """How long the run is and when the residual comes in: Table 8's per-task row, at a budget's length."""

    total_steps: int
    """Environment transitions (summed over parallel envs) of the whole run."""
    learning_starts: int
    """Phase-1 length: lambda = 0, no gradient updates."""
    exploration_steps: int
    """Phase-2 length: lambda ramps linearly from 0 to residual_scale_train."""
    residual_scale_train: float
    """lambda in the main phase."""
    residual_scale_eval: float
    """lambda for evaluation rollouts."""
    buffer_size: int
    """Replay capacity in transitions (Table 8: the total steps)."""

    def __post_init__(self):
        _positive_ints(self, "total_steps", "buffer_size")
        for f in ("learning_starts", "exploration_steps"):
            v = getattr(self, f)
            _check(self, isinstance(v, numbers.Integral) and v >= 0, f, "an int >= 0")
        _check(self, self.learning_starts + self.exploration_steps <= self.total_steps, "exploration_steps",
               f"<= total_steps - learning_starts ({self.total_steps - self.learning_starts})")
        _finite(self, "residual_scale_train", "residual_scale_eval")


@dataclass(frozen=True)
class SACAlgorithm:
    """The SAC learner: its updates, networks and entropy (Table 8's shared rows)."""

    gamma: float = 0.97
    """Discount; bootstrapping is cut on termination only, never on truncation."""
    tau: float = 0.01
    """Polyak factor of the target critics: target <- (1 - tau) target + tau online."""
    batch_size: int = 1024
    """Transitions per gradient update."""
    policy_lr: float = 1e-4
    """Adam learning rate of the residual actor."""
    q_lr: float = 1e-4
    """Adam learning rate of the twin critics."""
    alpha_lr: float = 1e-4
    """Adam learning rate of log_alpha (auto-tuned entropy only)."""
    autotune_alpha: bool = True
    """True: tune alpha to the target entropy (reference code); False: alpha fixed (Table 8)."""
    alpha: float = 0.2
    """Fixed entropy coefficient, or the initial one when auto-tuned."""
    target_entropy: float = -float(ACT_DIM)
    """Entropy target of the auto-tuned alpha (-action_dim)."""
    grad_clip: float = 50.0
    """Max global gradient norm, actor and critics separately."""
    utd: float = 0.5
    """Update-to-data ratio: gradient updates per environment transition."""
    training_freq: int = 64
    """Every `training_freq` env transitions, run `int(training_freq * utd)` updates."""
    hidden_dims: tuple[int, ...] = (256, 256, 256)
    """Hidden widths of the actor and of each critic."""
    log_std_min: float = -5.0
    """Lower clamp of the actor's log standard deviation."""
    log_std_max: float = 2.0
    """Upper clamp of the actor's log standard deviation."""
    critic_input: str = "executed"
    """"executed": Q(o_w, clip(a_base + lambda a_res)); "base_res": Q(o_w, a_base, lambda a_res);
    "base_raw_res": Q(o_w, a_base, a_res) (the residual at O(1))."""
    obs_norm: str = "none"
    """"none": o_w in raw units (the paper's); "base_stats": normalised with the base policy's dataset statistics
    (`scvla train-residual`'s default, see `TrainResidualConfig.obs_norm`)."""
    critic_layernorm: bool = False
    """Beyond the paper (RLPD, Ball et al. 2023): LayerNorm after every hidden layer of the critics, which bounds
    Q's growth on out-of-distribution actions early in training."""
    critic_warmup: int = 0
    """Beyond the paper (ResFiT): the first `critic_warmup` gradient updates train the critics only, so the actor's
    first steps follow a critic that has already seen the base policy's returns (0: off, the paper's)."""
    n_step: int = 1
    """Beyond the paper (ResFiT: 5): n-step TD targets, r_t + ... + gamma^(n-1) r_(t+n-1) + gamma^n V(o_(t+n)), cut at
    episode ends; values travel n steps per update through the long, penalised episodes (1: the paper's)."""
    residual_hold: bool = False
    """Beyond the paper (a chunk-level residual): the residual is drawn once per base chunk, where the base re-plans,
    and held for the chunk's executed actions; the critics and actor learn from those decisions only, with the
    chunk's discounted reward sum and a bootstrap at the next decision (semi-MDP targets, `ReplayBuffer`). One
    decision then moves the end effector for `execute` steps, not one (False: a residual every step, the paper's)."""
    action_low: float = -1.0
    """Lower bound of the executed (normalised) action."""
    action_high: float = 1.0
    """Upper bound of the executed (normalised) action."""

    def __post_init__(self):
        _positive_ints(self, "batch_size", "training_freq")
        _check(self, 0.0 < self.gamma <= 1.0, "gamma", "in (0, 1]")
        _check(self, 0.0 < self.tau <= 1.0, "tau", "in (0, 1]")
        _finite(self, "policy_lr", "q_lr", "alpha_lr", "alpha", "grad_clip", "utd", positive=True)
        _check(self, self.updates_per_train >= 1, "utd",
               f"large enough that training_freq * utd >= 1 (training_freq={self.training_freq})")
        _check(self, math.isfinite(self.target_entropy), "target_entropy", "finite")
        hidden = self.hidden_dims
        _check(self, len(hidden) >= 1 and all(isinstance(h, numbers.Integral) and h > 0 for h in hidden),
               "hidden_dims", "a non-empty tuple of positive ints")
        _check(self, self.log_std_min < self.log_std_max, "log_std_min", f"< log_std_max ({self.log_std_max})")
        _check(self, self.critic_input in CRITIC_INPUTS, "critic_input", f"one of {CRITIC_INPUTS}")
        _check(self, self.obs_norm in OBS_NORMS, "obs_norm", f"one of {OBS_NORMS}")
        _check(self, isinstance(self.critic_warmup, numbers.Integral) and self.critic_warmup >= 0, "critic_warmup",
               "an int >= 0")
        _check(self, isinstance(self.n_step, numbers.Integral) and self.n_step >= 1, "n_step", "an int >= 1")
        _check(self, not (self.residual_hold and self.n_step > 1), "n_step",
               "1 with residual_hold (a held residual's target already spans its chunk)")
        _check(self, self.action_low < self.action_high, "action_low", f"< action_high ({self.action_high})")

    @property
    def updates_per_train(self) -> int:
        """Gradient updates run every `training_freq` env transitions (Table 8: 64 * 0.5 = 32)."""
        return int(self.training_freq * self.utd)


@dataclass(frozen=True)
class SACReward:
    """The shaped reward r = eta(p_hat) * w_guide * r_guide + r_env - c (`scvla.rl.rewards.final_reward`)."""

    w_guide: float = 0.6
    """Guidance reward weight."""
    time_penalty: float = 1.0
    """c, the per-step time penalty (reference code: 1 with normalized_dense env reward)."""
    eta_schedule: str = "reference"
    """Name in scvla.rl.rewards.ETA_SCHEDULES; "constant" is the paper's ablation."""
    use_guidance: bool = True
    """False: the "no guidance reward" ablation (r = r_env - c)."""
    guide_min_norm: float = 1e-4
    """Moves or predicted offsets shorter than this (m) give guidance 0."""
    guide_local_frame: bool = True
    """ds_hat position is in the TCP frame at t (rotate by R_t); False: world frame."""

    def __post_init__(self):
        _finite(self, "w_guide", "guide_min_norm")
        _check(self, math.isfinite(self.time_penalty), "time_penalty", "finite")
        _check(self, self.eta_schedule in ETA_SCHEDULES, "eta_schedule", f"one of {sorted(ETA_SCHEDULES)}")


_PART_TYPES = dict(schedule=SACSchedule, algo=SACAlgorithm, reward=SACReward)  # SACConfig's field -> its type


@dataclass(frozen=True)
class SACConfig:
    """A residual SAC run: its task and seed, and the three parts above."""

    task: str
    """ManiSkill task id, e.g. StackCube-v1."""
    schedule: SACSchedule
    """Run length, warm-up, injection ramp, residual scales, replay capacity."""
    seed: int = 0
    """Seeds the networks, the agent's sampling generator and the replay sampler."""
    algo: SACAlgorithm = field(default_factory=SACAlgorithm)
    """The learner (what `SACAgent` reads)."""
    reward: SACReward = field(default_factory=SACReward)
    """The shaped reward (what the training loop's `collect` reads)."""

    def __post_init__(self):
        if self.schedule.learning_starts < self.algo.batch_size:  # the one rule across parts
            raise ValueError(f"SACSchedule.learning_starts must be >= batch_size ({self.algo.batch_size}) so the "
                             f"first update has a full batch, got {self.schedule.learning_starts!r}")

    def to_record(self) -> dict:
        """The flat record a checkpoint keeps (config.json "sac"): one key per field, in the order checkpoints
        have always had, tuples as lists; eval, serving and resume read it."""
        record = dict(task=self.task, **asdict(self.schedule), seed=self.seed, **asdict(self.algo),
                      **asdict(self.reward))
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in record.items()}

    @classmethod
    def from_record(cls, record: dict) -> SACConfig:
        """Back from a flat record; a field the record lacks (an older checkpoint) takes its default here."""
        known = {"task", "seed"} | {f.name for part in _PART_TYPES.values() for f in fields(part)}
        if unknown := sorted(set(record) - known):
            raise KeyError(f"not SACConfig fields: {unknown}")
        value = {k: (tuple(v) if isinstance(v, list) else v) for k, v in record.items()}
        parts = {name: part(**{f.name: value[f.name] for f in fields(part) if f.name in value})
                 for name, part in _PART_TYPES.items()}
        return cls(task=value["task"], seed=value.get("seed", 0), **parts)

    def override(self, **changes) -> SACConfig:
        """A copy with fields changed by their flat names, each in its part: `cfg.override(eta_schedule="constant")`.
        An unknown name raises TypeError, as `dataclasses.replace` does."""
        parts = {}
        for name in _PART_TYPES:
            part = getattr(self, name)
            mine = {f.name: changes.pop(f.name) for f in fields(part) if f.name in changes}
            parts[name] = replace(part, **mine) if mine else part
        return replace(self, **parts, **changes)


# Table 8, per task: total steps, learning starts, exploration steps, residual scale train / eval.
TABLE8: dict[str, tuple[int, int, int, float, float]] = {
    "StackCube-v1": (500_000, 30_000, 100_000, 0.01, 0.005),
    "PlaceSphere-v1": (500_000, 8_000, 30_000, 0.01, 0.005),
    "LiftPegUpright-v1": (600_000, 30_000, 100_000, 0.01, 0.005),
    "PegInsertionSide-v1": (3_000_000, 60_000, 200_000, 0.1, 0.03),
}

SCALE_RULES = ("table8", "spread")
# "spread": lambda_train = SPREAD_FRACTION x the mean std of the base's demo position actions, lambda_eval half of it.
# Table 8's 0.01 is 0.11 / 0.15 / 0.19 of that spread on StackCube / PlaceSphere / LiftPegUpright (measured on the
# 100-demo sets here: 0.089 / 0.066 / 0.054); its PegInsertionSide 0.1 is ~1.5x, as large as the base's own actions.
SPREAD_FRACTION = 0.15
# A task outside Table 8 gets StackCube's schedule (total / warm-up / injection), scaled per budget like the others.
DEFAULT_SCHEDULE = (500_000, 30_000, 100_000)


def spread_scales(action_std) -> tuple[float, float]:
    """(lambda_train, lambda_eval) from the per-dimension std of the base's demonstration actions."""
    import numpy as np

    pos = float(np.mean(np.asarray(action_std, dtype=np.float64)[:3]))
    train = float(f"{SPREAD_FRACTION * pos:.3g}")
    return train, float(f"{train / 2:.3g}")


def sac_config_for(task: str, budget: str = "paper", scale_rule: str = "table8", action_std=None) -> SACConfig:
    """The SAC configuration for `task` at a named budget ("paper", "cpu" or "tiny").

    scale_rule "table8": Table 8's residual scales; "spread": from the base's action spread (`spread_scales`, needs
    `action_std`). A task outside Table 8 uses StackCube's schedule and the "spread" scales whatever the rule says.
    """
    budgeted = get_profile(budget).residual
    if scale_rule not in SCALE_RULES:
        raise KeyError(f"unknown residual scale rule {scale_rule!r}; known: {list(SCALE_RULES)}")
    known = task in TABLE8
    hint = did_you_mean(task, TABLE8, n=1, cutoff=0.8)
    if not known and hint:  # a typo of a Table 8 task, not another task
        raise KeyError(f"unknown task {task!r}; known: {sorted(TABLE8)}.{hint}")
    if known:
        total, starts, explore, scale_train, scale_eval = TABLE8[task]
    else:
        (total, starts, explore), scale_rule = DEFAULT_SCHEDULE, "spread"
    if scale_rule == "spread":
        if action_std is None:
            raise KeyError(f"{task!r} is not in Table 8: its residual scale comes from the base policy's action "
                           "spread, so pass the base's action std")
        scale_train, scale_eval = spread_scales(action_std)
    run = budgeted.steps_for(task, total)
    frac = run / total  # a shorter run keeps Table 8's warm-up and injection fractions (unless the budget fixes them)
    starts = round(starts * frac) if budgeted.learning_starts is None else budgeted.learning_starts
    explore = round(explore * frac) if budgeted.exploration_steps is None else budgeted.exploration_steps
    changed = {k: getattr(budgeted, k) for k in ("batch_size", "training_freq", "hidden_dims")
               if getattr(budgeted, k) is not None}
    schedule = SACSchedule(total_steps=run, learning_starts=starts, exploration_steps=explore, buffer_size=run,
                           residual_scale_train=scale_train, residual_scale_eval=scale_eval)
    return SACConfig(task=task, schedule=schedule, algo=SACAlgorithm(**changed))


__all__ = ["ACT_DIM", "OBS_DIM", "SCALE_RULES", "TABLE8", "SACAlgorithm", "SACConfig", "SACReward", "SACSchedule",
           "sac_config_for", "spread_scales"]
