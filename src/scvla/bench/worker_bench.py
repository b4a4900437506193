"""`scvla bench workers`: how long env workers take to start under spawn and under the forkserver
(`scvla.runtime.worker_context`, which env, evaluation and learner workers use).

Each measurement is a fresh Python process. It imports scvla, then starts the clock and builds and resets a
`VectorEnv` of N envs, twice:
    first   the first VectorEnv of a process. Spawn pays every worker's imports (torch, ManiSkill, scvla);
            the forkserver pays its own start and preload once, then forks.
    again   a second VectorEnv in the same process, as a pipeline's later stage, an evaluation's workers or the
            learner start them. Spawn pays the imports again; the forkserver only forks.
The methods alternate round by round, so machine noise hits both alike. Each row is a median, and the ratios
spawn / forkserver are what to compare across machines.
"""

from __future__ import annotations

import multiprocessing as mp
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scvla import checks
from scvla.bench.child import child_result
from scvla.envs.tasks import resolve_tasks
from scvla.errors import ScvlaError
from scvla.io import write_json_atomic

METHODS = ("spawn", "forkserver")


@dataclass(frozen=True)
class WorkerBenchConfig:
    """Benchmark the start of env worker processes (spawn against the forkserver)."""

    task: str = "PlaceSphere-v1"
    num_envs: int = 2
    rounds: int = 3
    out: Path | None = None
    """Also write the rows as JSON (atomically), e.g. results/bench/workers_PlaceSphere-v1.json."""

    def __post_init__(self):
        checks.at_least("--workers.num-envs", self.num_envs, 1)
        checks.at_least("--workers.rounds", self.rounds, 1)
        checks.output_path("--workers.out", self.out, "file")
        if len(resolve_tasks(self.task)) != 1:  # a wrong name fails here, before any process starts
            raise ScvlaError(f"--workers.task {self.task!r}: name one task")


def time_starts(task: str, num_envs: int, method: str) -> dict[str, float]:
    """Seconds to build and reset a VectorEnv, twice in this process, with workers started by `method`."""
    import time

    from scvla.envs.factory import EnvConfig
    from scvla.envs.vector import VectorEnv
    from scvla.runtime import worker_context

    ctx = worker_context() if method == "forkserver" else mp.get_context(method)
    out = {}
    for name in ("first", "again"):
        t0 = time.perf_counter()
        env = VectorEnv(EnvConfig(task=task), num_envs, ctx=ctx)
        env.reset(list(range(num_envs)))
        out[name] = time.perf_counter() - t0
        env.close()
    return out


_MEASURE = ("import sys; from scvla.bench.child import print_result; from scvla.bench.worker_bench import "
            "time_starts; print_result(time_starts(sys.argv[1], int(sys.argv[2]), sys.argv[3]))")


def _fresh_process(task: str, num_envs: int, method: str) -> dict[str, float]:
    return child_result(_MEASURE, task, str(num_envs), method, what=f"scvla bench workers: the {method} process")


def run_worker_bench(cfg: WorkerBenchConfig) -> dict:
    if "forkserver" not in mp.get_all_start_methods():
        print("this platform has no forkserver: scvla's workers use spawn, so there is nothing to compare")
        return {}
    times: dict[str, dict[str, list[float]]] = {m: {"first": [], "again": []} for m in METHODS}
    for r in range(cfg.rounds):
        for method in METHODS if r % 2 == 0 else METHODS[::-1]:
            for name, s in _fresh_process(cfg.task, cfg.num_envs, method).items():
                times[method][name].append(s)
    res: dict = dict(task=cfg.task, num_envs=cfg.num_envs, rounds=cfg.rounds)
    for name in ("first", "again"):
        spawn, fork = (float(np.median(times[m][name])) for m in METHODS)
        res[name] = dict(spawn_s=spawn, forkserver_s=fork, ratio=spawn / fork)
        print(f"{cfg.task} x{cfg.num_envs} envs, {name:5s} VectorEnv of a process: spawn {spawn:5.2f} s, "
              f"forkserver {fork:5.2f} s: forkserver x{spawn / fork:.2f} faster (median of {cfg.rounds})", flush=True)
    res["samples"] = times
    if cfg.out:
        write_json_atomic(cfg.out, res)
    return res
