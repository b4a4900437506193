"""The three-phase residual-scale schedule lambda(step) (paper Appendix C, Fig. prog_explore).

    phase 1, warm-up    [0, L):        lambda = 0 (base policy only; fill the buffer, no updates)
    phase 2, injection  [L, L + E):    lambda = train_scale * (step - L) / E
    phase 3, main       [L + E, ...):  lambda = train_scale

with L = learning_starts, E = exploration_steps. `step` counts environment transitions
summed over the parallel environments (the paper's "total timesteps"). Evaluation uses
its own, smaller `eval_scale` (paper Table 8), independent of the step.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from scvla import checks


class Phase(enum.IntEnum):
    WARMUP = 1
    INJECTION = 2
    MAIN = 3


@dataclass(frozen=True)
class ResidualSchedule:
    learning_starts: int
    """L: steps of pure base-policy data collection (lambda = 0) before any update."""
    exploration_steps: int
    """E: length of the linear injection ramp; 0 jumps straight to the train scale."""
    train_scale: float
    """lambda in the main phase."""
    eval_scale: float
    """lambda used for evaluation rollouts."""

    def __post_init__(self):
        if self.learning_starts < 0:
            raise ValueError(f"ResidualSchedule.learning_starts must be >= 0, got {self.learning_starts!r}")
        if self.exploration_steps < 0:
            raise ValueError(f"ResidualSchedule.exploration_steps must be >= 0, got {self.exploration_steps!r}")
        checks.residual_scale("ResidualSchedule.train_scale", self.train_scale)
        checks.residual_scale("ResidualSchedule.eval_scale", self.eval_scale)

    @classmethod
    def from_config(cls, cfg) -> "ResidualSchedule":
        """Build from an `SACSchedule` (duck-typed: any object with the four fields)."""
        return cls(
            learning_starts=cfg.learning_starts,
            exploration_steps=cfg.exploration_steps,
            train_scale=cfg.residual_scale_train,
            eval_scale=cfg.residual_scale_eval,
        )

    def phase(self, step: int) -> Phase:
        if step < 0:
            raise ValueError(f"step must be >= 0, got {step!r}")
        if step < self.learning_starts:
            return Phase.WARMUP
        if step < self.learning_starts + self.exploration_steps:
            return Phase.INJECTION
        return Phase.MAIN

    def lam(self, step: int) -> float:
        """lambda for a training rollout at `step`."""
        ph = self.phase(step)
        if ph is Phase.WARMUP:
            return 0.0
        if ph is Phase.INJECTION:
            return self.train_scale * (step - self.learning_starts) / self.exploration_steps
        return float(self.train_scale)

    def lam_eval(self) -> float:
        """lambda for evaluation rollouts (does not depend on the training step)."""
        return float(self.eval_scale)

    def updates_allowed(self, step: int) -> bool:
        """Gradient updates start with phase 2 (the buffer holds `learning_starts` transitions)."""
        return self.phase(step) is not Phase.WARMUP
