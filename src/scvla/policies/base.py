"""The policy interface the evaluation harness speaks (openpi style).

A `Policy` maps one observation to an action chunk plus whatever else it predicts.
`ChunkedPolicy` turns it into one action per env step: it executes the first
`execute` actions of each chunk, then re-plans. The harness cannot tell a local policy
from a remote one, a base policy from base + residual.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np


class Policy(Protocol):
    def reset(self) -> None: ...

    def infer(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """obs: the env's observation (see ScvlaEnv). Returns at least
        'actions' (H, 7) in env units; SPI policies add 'progress' (1,) and 'delta_state' (7,)."""
        ...


class ChunkedPolicy:
    """Executes the first `execute` actions of each chunk, then asks for a new one."""

    def __init__(self, policy: Policy, execute: int = 5):
        if execute < 1:
            raise ValueError(f"execute={execute}: must be >= 1")
        self.policy, self.execute = policy, execute
        self.queue: list[np.ndarray] = []
        self.last: dict[str, np.ndarray] = {}

    def reset(self) -> None:
        self.policy.reset()
        self.queue = []
        self.last = {}

    def act(self, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, bool]:
        """The next action, and whether a new chunk was planned for it."""
        planned = not self.queue
        if planned:
            self.last = self.policy.infer(obs)
            self.queue = list(self.last["actions"][: self.execute])
        return self.queue.pop(0), planned
