"""`scvla bench rl`: Stage II collection speed against the bare simulator, and the SAC update cost.

Everything is measured in the same run, on the real code path (`scvla.train.residual.train_residual`
on a throwaway run folder), so the ratios can be compared across machines:

    bare        ManiSkill env (`make_maniskill_env`, state obs, dense reward), random actions, this process
    collect xN  train_residual with N env worker processes, updates switched off (learning_starts = total):
                simulator + one batched base-policy query per step + residual actor + reward + replay
    train x2    the same with the budget's SAC updates switched on (batch size, UTD, training frequency)
    update      one `SACAgent.update` at the budget's batch size (and at Table 8's 1024), this process;
                per env step = update time x UTD
    bound       1 / (bare step time + update time x UTD): the simulator and the updates back to back, what
                the loop would reach with a free base policy and no overlap; `bound_over_train` is how far
                the real loop is from it (target: within 1.5x)
    bound 1/2 core(s)  with the base policy's cost too (collection with 1 worker measures sim + base + actor):
                one core runs collection and updates back to back, 1 / (collect step + update x UTD); two cores
                can at best split that work evenly, and the updates alone can use one core only:
                min(2 / (collect step + update x UTD), 1 / (update x UTD)). `bound2_over_train` is the loop's
                distance from the two-core bound (target: within 1.3x).
    Table 8 hours  the wall time of a Table 8 run of the task (500k-3M env steps) at the loop's measured rate for
                the budget's batch, and at batch 1024 scaled by the update cost (same loop overheads)

The steps/s of train_residual exclude its evaluation rollouts. A throwaway base checkpoint is the
given one (default: the Stage I `cpu` run of the task); its weights do not change the cost.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shlex
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from scvla import checks
from scvla.envs.factory import EnvConfig, make_maniskill_env
from scvla.errors import ScvlaError
from scvla.io import write_json_atomic
from scvla.provenance import code_version


@dataclass(frozen=True)
class RLBenchConfig:
    """Benchmark the Stage II loop (one torch thread per process)."""

    task: str = "PlaceSphere-v1"
    base: Path | None = None
    """SPI base checkpoint (default: the folder `scvla train-base --task <task> --budget cpu` trains into)."""
    budget: str = "cpu"
    """SAC settings whose batch size / UTD / training frequency are timed."""
    steps: int = 2048
    """Env transitions per timed train_residual run (summed over workers)."""
    workers: tuple[int, ...] = (1, 2)
    """Worker-process counts of the collection runs."""
    bare_steps: int = 1000
    update_iters: int = 30
    max_episode_steps: int = 200
    """Episode limit during the timed runs (resets are part of the cost)."""
    out: Path | None = None
    """Also write the numbers as JSON here."""

    def __post_init__(self):
        for f in ("steps", "bare_steps", "update_iters", "max_episode_steps"):
            checks.at_least("--rl." + f.replace("_", "-"), getattr(self, f), 1)
        if not self.workers or any(not (isinstance(w, int) and w >= 1) for w in self.workers):
            raise ScvlaError(f"--rl.workers {' '.join(map(str, self.workers))!r}: pass worker counts >= 1")
        checks.output_path("--rl.out", self.out, "file")


def _bare_rate(task: str, n: int, max_episode_steps: int, seed: int = 0) -> float:
    env = make_maniskill_env(EnvConfig(task=task, reward_mode="normalized_dense", max_episode_steps=max_episode_steps))
    rng = np.random.default_rng(seed)
    acts = torch.from_numpy(rng.uniform(-0.3, 0.3, size=(n, 1, 7)).astype(np.float32))
    env.reset(seed=seed)
    t0 = time.perf_counter()
    for i in range(n):
        _, _, term, trunc, _ = env.step(acts[i])
        if bool(term.any()) or bool(trunc.any()):
            env.reset(seed=seed + i + 1)
    rate = n / (time.perf_counter() - t0)
    env.close()
    return rate


def _loop_rate(cfg: RLBenchConfig, base: Path, workers: int, updates: bool, root: Path,
               learner: str = "sync") -> float:
    from scvla.train.residual import TrainResidualConfig, train_residual

    from scvla.rl import sac_config_for

    sac = sac_config_for(cfg.task, cfg.budget)
    # with updates: from the first full batch on, at the budget's batch size / UTD / frequency; without: none
    starts = max(sac.algo.batch_size, sac.algo.training_freq) if updates else cfg.steps
    tr = TrainResidualConfig(base=base, task=cfg.task, budget=cfg.budget, out=root / f"w{workers}_u{int(updates)}_{learner}",
                             num_envs=workers, total_steps=cfg.steps, learning_starts=starts, exploration_steps=0,
                             eval_episodes=1, eval_every=10 * cfg.steps, max_episode_steps=cfg.max_episode_steps,
                             save_buffer=False, progress=False, learner=learner)
    train_residual(tr)
    return json.loads((tr.run_dir() / "train_summary.json").read_text())["env_steps_per_s"]


def _update_ms(batch_size: int, iters: int, budget: str, task: str) -> float:
    """Median time of one SAC update on a buffer of random transitions."""
    from scvla.rl import ReplayBuffer, SACAgent, sac_config_for
    from scvla.rl.config import ACT_DIM, OBS_DIM

    base = sac_config_for(task, budget)
    sac = base.override(batch_size=batch_size, learning_starts=batch_size, exploration_steps=0,
                        total_steps=max(base.schedule.total_steps, batch_size))  # only the update is timed
    agent, rb = SACAgent(sac), ReplayBuffer(4 * batch_size, seed=0)
    rng = np.random.default_rng(0)
    n = 4 * batch_size
    rb.add(rng.standard_normal((n, OBS_DIM)), rng.uniform(-1, 1, (n, ACT_DIM)), rng.uniform(-1, 1, (n, ACT_DIM)),
           rng.standard_normal(n), rng.standard_normal((n, OBS_DIM)), rng.uniform(-1, 1, (n, ACT_DIM)),
           np.zeros(n, dtype=np.float32), lam=np.full(n, sac.schedule.residual_scale_train))
    lam = sac.schedule.residual_scale_train
    for _ in range(3):
        agent.update(rb.sample(batch_size), lam=lam)
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        agent.update(rb.sample(batch_size), lam=lam)  # sampling is part of the cost
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def run_rl_bench(cfg: RLBenchConfig) -> dict:
    from scvla.rl import sac_config_for
    from scvla.train.base import TrainBaseConfig

    torch.set_num_threads(1)
    base = Path(cfg.base or TrainBaseConfig(task=cfg.task, budget="cpu").run_dir() / "checkpoint")
    if not (base / "config.json").exists():
        raise ScvlaError(f"no base checkpoint at {base}: train one with `scvla train-base --task {cfg.task} "
                         "--budget cpu` or pass --base")
    algo = sac_config_for(cfg.task, cfg.budget).algo
    res: dict = dict(task=cfg.task, budget=cfg.budget, steps=cfg.steps, command=shlex.join(["scvla", *sys.argv[1:]]),
                     code=code_version(), cpus=os.cpu_count())
    res["bare_steps_per_s"] = _bare_rate(cfg.task, cfg.bare_steps, cfg.max_episode_steps)
    print(f"bare ManiSkill ({cfg.task}, state, 1 process): {res['bare_steps_per_s']:.1f} steps/s", flush=True)
    with tempfile.TemporaryDirectory(prefix="scvla-rl-bench-") as tmp:
        for w in cfg.workers:
            rate = _loop_rate(cfg, base, w, updates=False, root=Path(tmp))
            res[f"collect_x{w}_steps_per_s"] = rate
            print(f"collection, {w} worker(s): {rate:.1f} steps/s   ratio to bare {rate / res['bare_steps_per_s']:.2f}",
                  flush=True)
        w = max(cfg.workers)
        rate = _loop_rate(cfg, base, w, updates=True, root=Path(tmp))
        res[f"train_x{w}_steps_per_s"] = rate
        print(f"training (collection + SAC updates, batch {algo.batch_size}, UTD {algo.utd}), {w} worker(s): "
              f"{rate:.1f} steps/s   ratio to bare {rate / res['bare_steps_per_s']:.2f}", flush=True)
        rate = _loop_rate(cfg, base, w, updates=True, root=Path(tmp), learner="async")
        res[f"train_async_x{w}_steps_per_s"] = rate
        print(f"training with --learner async (updates in a learner process), {w} worker(s): {rate:.1f} steps/s   "
              f"x{rate / res[f'train_x{w}_steps_per_s']:.2f} the sync loop", flush=True)
    if len(cfg.workers) >= 2:
        lo, hi = min(cfg.workers), max(cfg.workers)
        res["collect_scaling"] = res[f"collect_x{hi}_steps_per_s"] / res[f"collect_x{lo}_steps_per_s"]
        print(f"collection scaling {lo} -> {hi} workers: x{res['collect_scaling']:.2f} (ideal x{hi / lo:.0f})")
    for bs in sorted({algo.batch_size, 1024}):
        ms = _update_ms(bs, cfg.update_iters, cfg.budget, cfg.task)
        res[f"update_ms_batch{bs}"] = ms
        per_step = ms * algo.utd
        print(f"SAC update, batch {bs}: {ms:.1f} ms  = {per_step:.1f} ms per env step at UTD {algo.utd}  "
              f"(bare simulator step: {1e3 / res['bare_steps_per_s']:.1f} ms, ratio {per_step * res['bare_steps_per_s'] / 1e3:.1f}x)")
    # The bound the issue sets: one bare simulator step plus the SAC updates it pays for, run back to back.
    update_per_step_s = res[f"update_ms_batch{algo.batch_size}"] * algo.utd / 1e3
    res["bound_steps_per_s"] = 1.0 / (1.0 / res["bare_steps_per_s"] + update_per_step_s)
    res["bound_over_train"] = res["bound_steps_per_s"] / res[f"train_x{w}_steps_per_s"]
    print(f"bound (bare step + SAC updates at batch {algo.batch_size}, UTD {algo.utd}): {res['bound_steps_per_s']:.1f} "
          f"steps/s; the training loop runs at {1 / res['bound_over_train']:.2f} of it (bound / loop = "
          f"{res['bound_over_train']:.2f}x, target <= 1.5x)")
    # With the base policy's cost: collection with one worker is sim + base + actor + reward + replay per step.
    collect_s = 1.0 / res[f"collect_x{min(cfg.workers)}_steps_per_s"]
    for bs in sorted({algo.batch_size, 1024}):
        upd_s = res[f"update_ms_batch{bs}"] * algo.utd / 1e3
        res[f"bound1_steps_per_s_batch{bs}"] = 1.0 / (collect_s + upd_s)
        res[f"bound2_steps_per_s_batch{bs}"] = min(2.0 / (collect_s + upd_s), 1.0 / upd_s)
    b1, b2 = res[f"bound1_steps_per_s_batch{algo.batch_size}"], res[f"bound2_steps_per_s_batch{algo.batch_size}"]
    res["bound2_over_train"] = b2 / res[f"train_x{w}_steps_per_s"]
    res["bound2_over_train_async"] = b2 / res[f"train_async_x{w}_steps_per_s"]
    print(f"bound with the base policy (collect step + SAC updates, batch {algo.batch_size}): one core {b1:.1f}, "
          f"two cores {b2:.1f} steps/s; the loop ({w} worker(s)) runs at {res[f'train_x{w}_steps_per_s']:.1f} (sync) "
          f"and {res[f'train_async_x{w}_steps_per_s']:.1f} (async): two-core bound / loop = "
          f"{res['bound2_over_train']:.2f}x sync, {res['bound2_over_train_async']:.2f}x async (target <= 1.3x)")
    from scvla.rl.config import TABLE8

    total = TABLE8[cfg.task][0] if cfg.task in TABLE8 else None  # (total, starts, exploration, scales)
    if total:
        res["table8_total_steps"] = total
        res["table8_hours"], res["table8_hours_async"] = {}, {}
        for key, loop in (("table8_hours", res[f"train_x{w}_steps_per_s"]),
                          ("table8_hours_async", res[f"train_async_x{w}_steps_per_s"])):
            # at batch 1024: the sync loop with the update's extra cost per env step added; the async loop is
            # bound by its learner there, so its rate scales with the update cost
            extra = (res["update_ms_batch1024"] - res[f"update_ms_batch{algo.batch_size}"]) * algo.utd / 1e3
            loop1024 = (1.0 / (1.0 / loop + extra) if key == "table8_hours"
                        else loop * res[f"update_ms_batch{algo.batch_size}"] / res["update_ms_batch1024"])
            res[key] = {f"batch{algo.batch_size}": total / loop / 3600, "batch1024": total / loop1024 / 3600}
        for key, name in (("table8_hours", "sync"), ("table8_hours_async", "--learner async")):
            print(f"a Table 8 run of {cfg.task} ({total:,} env steps) on this machine, {name}: "
                  f"{res[key][f'batch{algo.batch_size}']:.1f} h at batch {algo.batch_size}, "
                  f"{res[key]['batch1024']:.1f} h at the paper's batch 1024 ({w} worker(s))")
    if cfg.out:
        write_json_atomic(cfg.out, res)
    return res
