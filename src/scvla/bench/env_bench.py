"""`scvla bench env`: env steps/s per task and the wrapper's overhead against bare ManiSkill.

Both envs are built and stepped in the same run, alternating in rounds so machine noise
hits both alike; the ratio (wrapper / bare) is what to compare across machines.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from scvla import checks
from scvla.errors import ScvlaError

from scvla.envs.factory import EnvConfig, ScvlaEnv, make_maniskill_env
from scvla.envs.tasks import resolve_tasks


@dataclass(frozen=True)
class EnvBenchConfig:
    """Benchmark env stepping (one thread)."""

    tasks: str = "all"
    """'all' (the paper's four) or a comma-separated list."""
    obs_modes: tuple[str, ...] = ("state", "rgb")
    steps: int = 300
    """Steps per round in state mode (rgb uses steps // 20)."""
    rounds: int = 3
    camera_size: int = 128
    seed: int = 0

    def __post_init__(self):
        checks.at_least("--env.steps", self.steps, 1)
        checks.at_least("--env.rounds", self.rounds, 1)
        checks.at_least("--env.camera-size", self.camera_size, 16)
        checks.at_least("--env.seed", self.seed, 0)
        bad = [m for m in self.obs_modes if m not in ("state", "rgb")]
        if bad or not self.obs_modes:
            raise ScvlaError(f"--env.obs-modes {' '.join(self.obs_modes)!r}: use state, rgb or both")


def _rate(step, n: int, actions: np.ndarray) -> float:
    t0 = time.perf_counter()
    for i in range(n):
        step(actions[i])
    return n / (time.perf_counter() - t0)


def run_env_bench(cfg: EnvBenchConfig) -> list[dict]:
    torch.set_num_threads(1)
    rows = []
    for task in resolve_tasks(cfg.tasks):
        for mode in cfg.obs_modes:
            ecfg = EnvConfig(task=task, obs_mode=mode, camera_size=cfg.camera_size)
            n = cfg.steps if mode == "state" else max(cfg.steps // 20, 5)
            bare = make_maniskill_env(ecfg)
            wrapped = ScvlaEnv(ecfg)
            bare.reset(seed=cfg.seed)
            wrapped.reset(seed=cfg.seed)
            rng = np.random.default_rng(cfg.seed)
            acts = rng.uniform(-0.3, 0.3, size=(n, 7)).astype(np.float32)
            acts_t = torch.from_numpy(acts).unsqueeze(1)
            bare_rates, wrap_rates = [], []
            for _ in range(cfg.rounds):
                bare.reset(seed=cfg.seed)
                wrapped.reset(seed=cfg.seed)
                bare_rates.append(_rate(bare.step, n, acts_t))
                wrap_rates.append(_rate(wrapped.step, n, acts))
            b, w = float(np.median(bare_rates)), float(np.median(wrap_rates))
            rows.append(dict(task=task, obs_mode=mode, bare_steps_per_s=b, scvla_steps_per_s=w, ratio=w / b))
            print(f"{task:22s} {mode:5s}  bare {b:7.1f} steps/s   scvla {w:7.1f} steps/s   ratio {w / b:5.3f}", flush=True)
            bare.close()
            wrapped.close()
    return rows
