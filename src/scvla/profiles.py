"""The named profiles `paper`, `cpu` and `tiny`: the model and every stage's budget, defined once.

    p = get_profile("cpu")
    p.dit_preset, p.base.steps, p.residual.steps_for("StackCube-v1", 500_000), p.lerobot.steps_for("act"), p.reproduce.demos

`--budget NAME` (train-base, train-residual, train-lerobot, bench rl) and `--profile NAME` (reproduce) look
NAME up here; `scvla pipeline` runs its stages at the `cpu` profile where it does not set a value itself.

    paper  the paper's step counts (Stage I 50k, Stage II Table 8, LeRobot Appendix B) and its DiT; a GPU.
    cpu    what fits this 2-core machine, one thread per training (the arithmetic is next to each number).
    tiny   tests: seconds per stage, still reaching gradient updates.

Stage II's per-task schedule and residual scales are the paper's Table 8 (`scvla.rl.config.TABLE8`);
a profile says how many env steps to run and what it changes from Table 8's SAC settings.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from scvla import checks

Budget = Literal["paper", "cpu", "tiny"]
"""A profile name, as the `--budget` options take it."""


@dataclass(frozen=True)
class BaseBudget:
    """Stage I (`scvla train-base`)."""

    steps: int
    """Optimiser steps."""
    batch_size: int
    """Global batch size (split across DDP ranks)."""
    val_every: int
    """Steps between validation passes."""
    ckpt_every: int
    """Steps between checkpoints."""
    state_noise: float = 0.0
    """Std of the Gaussian noise on the normalised state inputs of every batch (`TrainBaseConfig.state_noise`;
    0: off, the paper's recipe). A base trained with another value names it in its run folder (`base_run_tag`)."""


@dataclass(frozen=True)
class ResidualBudget:
    """Stage II (`scvla train-residual`): env transitions and what differs from Table 8's SAC settings."""

    total_steps: dict[str, int] | None
    """Env transitions per task (summed over envs); None: Table 8's."""
    other_task_steps: int | None
    """Env transitions of a task missing from `total_steps` (None: Table 8's default schedule)."""
    eval_every: int
    """Env steps between evaluations."""
    eval_episodes: int
    """Episodes per evaluation."""
    batch_size: int | None = None
    """SAC batch size (None: Table 8's 1024, `SACAlgorithm`'s default)."""
    learning_starts: int | None = None
    """Warm-up transitions (None: Table 8's fraction of the total)."""
    exploration_steps: int | None = None
    """Residual-injection ramp (None: Table 8's fraction of the total)."""
    training_freq: int | None = None
    """Transitions between rounds of updates (None: `SACAlgorithm`'s default)."""
    hidden_dims: tuple[int, ...] | None = None
    """Actor and critic widths (None: `SACAlgorithm`'s default)."""

    def steps_for(self, task: str, table8_total: int) -> int:
        """Env transitions for `task`, whose Table 8 (or default) schedule runs `table8_total`."""
        if self.total_steps is None:
            return table8_total
        return self.total_steps.get(task, self.other_task_steps)


@dataclass(frozen=True)
class LeRobotBudget:
    """LeRobot baselines (`scvla train-lerobot`)."""

    steps: int
    batch_size: int
    save_every: int
    """Steps between LeRobot's own checkpoints (what a resume restarts from)."""
    policy_steps: dict[str, int] | None = None
    """Steps per LeRobot policy type where it differs from `steps` (e.g. equal compute per training)."""

    def steps_for(self, policy: str) -> int:
        return (self.policy_steps or {}).get(policy, self.steps)


@dataclass(frozen=True)
class ReproduceSettings:
    """`scvla reproduce`: the protocol around the trainings."""

    fig6_steps: int | None
    """Env steps of the Fig. 6 ablation runs (None: the profile's own Stage II steps)."""
    demos: int = 100
    """Demonstrations per task."""
    episodes: int = 50
    """Evaluation episodes per row."""
    seeds: tuple[int, ...] = (42, 43, 44)
    """Training seeds of every per-task Stage I row (Tables 1 and 3): a row's interval holds seed-to-seed spread."""
    oar_base_seeds: tuple[int, ...] = (42, 43)
    """Stage I seeds whose checkpoints Stage II refines (50 test episodes each, paired with that very base)."""


@dataclass(frozen=True)
class Profile:
    name: str
    dit_preset: str
    """The DiT a Stage I training builds unless --policy.dit-preset says otherwise (`scvla.models.dit.DIT_PRESETS`)."""
    base: BaseBudget
    residual: ResidualBudget
    lerobot: LeRobotBudget
    reproduce: ReproduceSettings


PROFILES: dict[str, Profile] = {p.name: p for p in (
    Profile(
        "paper", dit_preset="paper",  # GR00T N1.5's 16 x 1536 action head
        base=BaseBudget(steps=50_000, batch_size=32, val_every=2_500, ckpt_every=2_500),
        # Reference code: evaluate every 100k steps, 50 episodes.
        residual=ResidualBudget(total_steps=None, other_task_steps=None, eval_every=50_000, eval_episodes=50),
        lerobot=LeRobotBudget(steps=200_000, batch_size=64, save_every=20_000),  # Appendix B, LeRobot defaults
        reproduce=ReproduceSettings(fig6_steps=None),
    ),
    Profile(
        # Stage I: 12k steps of the 128 x 4 DiT at 60-110 ms per batch-32 step on one thread (reference.md
        # section 4); with two trainings side by side on this 2-core machine a training takes 27-32 min (measured
        # 2026-12-17), so Tables 1 and 3 (48 trainings) are about 12 hours, in resumable pieces.
        # No state noise: `--state-noise 0.1` helped StackCube on development seeds but not LiftPegUpright
        # (results/dev/stage1_*_e8/), so by the rule fixed beforehand (results/dev/preregistration_2026-12-17_s11.md)
        # it stays an option.
        "cpu", dit_preset="cpu",
        base=BaseBudget(steps=12_000, batch_size=32, val_every=2_000, ckpt_every=1_000, state_noise=0.0),
        # Stage II: one task in well under 30 min (the arithmetic: `scvla.rl.config`); LiftPegUpright gets Table 8's
        # 6:5 ratio to StackCube; learning_starts and exploration_steps keep Table 8's fractions of the total.
        residual=ResidualBudget(total_steps={"StackCube-v1": 40_000, "PlaceSphere-v1": 40_000,
                                             "LiftPegUpright-v1": 48_000, "PegInsertionSide-v1": 40_000},
                                other_task_steps=40_000, eval_every=5_000, eval_episodes=10, batch_size=256),
        # LeRobot: the same compute per training as Stage I's (smaller nets: train_lerobot.CPU_CHANGES). CPU seconds
        # per step on one thread, each the slope between a 20- and a longer run of the same command, on this
        # machine with two other trainings running: Stage I 0.064 (12k steps: ~760 s), DP 0.253, ACT 0.358;
        # so DP 3k and ACT 2k steps of batch 32 (the rows before this were 1.5k steps of both).
        lerobot=LeRobotBudget(steps=2_000, batch_size=32, save_every=500, policy_steps={"diffusion": 3_000}),
        reproduce=ReproduceSettings(fig6_steps=16_000),
    ),
    Profile(
        "tiny", dit_preset="tiny",
        base=BaseBudget(steps=40, batch_size=8, val_every=20, ckpt_every=20),
        # 320 steps; after 64 warm-up steps, 16 rounds of 8 updates (128 in all).
        residual=ResidualBudget(total_steps={}, other_task_steps=320, eval_every=160, eval_episodes=1, batch_size=32,
                                learning_starts=64, exploration_steps=64, training_freq=16, hidden_dims=(32, 32)),
        lerobot=LeRobotBudget(steps=200, batch_size=16, save_every=100),
        # (`scvla reproduce --profile` offers paper and cpu only; these keep a tiny plan well-formed)
        reproduce=ReproduceSettings(fig6_steps=None, demos=4, episodes=2, seeds=(42,), oar_base_seeds=(42,)),
    ),
)}
NAMES = tuple(PROFILES)
STAGE1_WEIGHT_DECAY = 1e-5  # AdamW's on Stage I weights (`train-base --weight-decay`); rows name a run that changed it


def get_profile(name: str) -> Profile:
    if name not in PROFILES:
        raise KeyError(f"unknown budget {name!r}; known: {list(PROFILES)}.{checks.did_you_mean(name, PROFILES)}")
    return PROFILES[name]


__all__ = ["NAMES", "PROFILES", "BaseBudget", "Budget", "LeRobotBudget", "Profile", "ReproduceSettings", "ResidualBudget",
           "STAGE1_WEIGHT_DECAY", "get_profile"]
