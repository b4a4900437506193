"""`scvla bench latency` / `scvla bench train`: the base policy's speed, as ratios.

latency: p50 / p95 of one action chunk (batch 1, one thread, the full policy: state
encoder + DiT, 4 Euler steps), next to the lower bound FLOPs / matmul throughput, the
throughput measured in the same run on matmuls of the model's own shapes.
train: optimiser steps/s and samples/s at the default config, data loading included.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from scvla import checks
from scvla.data.dataset import DatasetConfig
from scvla.data.normalize import Normalizer
from scvla.data.normalize import Stats
from scvla.policies.spi import PolicyConfig, SPIPolicyModel
from scvla.train.base import make_optimizer


@dataclass(frozen=True)
class ModelBenchConfig:
    dit_preset: str = "cpu"
    state_dim: int = 48
    """Width of the state vector (StackCube's is 48)."""
    iters: int = 300
    threads: int = 1
    batch_size: int = 32
    data: Path | None = None
    """Demo folder for `bench train` (default: synthetic batches, data loading excluded)."""
    contention: bool = False
    """`bench train`: also time the step beside one busy core (a spinning process), under OpenMP's two wait
    policies (ACTIVE: idle threads spin, libgomp's behaviour unset; PASSIVE: they sleep, what scvla sets), each in
    a fresh process: shows whether a busy machine slows a job in proportion or by an order of magnitude."""

    def __post_init__(self):
        from scvla.errors import ScvlaError
        from scvla.models.dit import DIT_PRESETS

        if self.dit_preset not in DIT_PRESETS:
            raise ScvlaError(f"--model.dit-preset {self.dit_preset!r} is unknown: use one of {sorted(DIT_PRESETS)}")
        for f in ("state_dim", "iters", "threads", "batch_size"):
            checks.at_least("--model." + f.replace("_", "-"), getattr(self, f), 1)
        checks.input_dir("--model.data", self.data, "demo folder")


def _synthetic_normalizer(state_dim: int) -> Normalizer:
    one = lambda d: Stats(np.zeros(d), np.ones(d), 1)  # noqa: E731
    return Normalizer(["bench"], {"bench": one(state_dim)}, state_dim, one(7), one(8), one(7))


def _matmul_gflops(shapes: list[tuple[int, int, int]], reps: int = 400) -> float:
    """Single-thread GFLOP/s over a mix of (rows, in, out) matmuls, distinct weights each."""
    mats = [(torch.randn(r, i), torch.randn(i, o)) for r, i, o in shapes]
    for a, b in mats:
        a @ b
    flops = sum(2 * r * i * o for r, i, o in shapes)
    t0 = time.perf_counter()
    for _ in range(reps):
        for a, b in mats:
            a @ b
    return flops * reps / (time.perf_counter() - t0) / 1e9


def bench_latency(cfg: ModelBenchConfig) -> dict:
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(0)
    model = SPIPolicyModel(PolicyConfig(dit_preset=cfg.dit_preset), _synthetic_normalizer(cfg.state_dim), ["bench"])
    model.eval()
    batch = {"observation.state": torch.randn(1, cfg.state_dim), "observation.proprio": torch.randn(1, 8)}
    dit = model.dit
    n_obs = model.cfg.state_tokens
    for _ in range(20):
        model.sample(batch)
    times = []
    for _ in range(cfg.iters):
        t0 = time.perf_counter()
        model.sample(batch)
        times.append(time.perf_counter() - t0)
    p50, p95 = (float(np.percentile(times, q) * 1e3) for q in (50, 95))
    c = dit.cfg
    T, D, hid = dit.seq_len, c.width, int(c.width * c.mlp_ratio)
    shapes = [(T, D, D), (T, D, 3 * D), (T, D, hid), (T, hid, D)] * c.depth
    gflops = _matmul_gflops(shapes)
    enc_flops = sum(2 * m.in_features * m.out_features for m in model.obs_encoder.modules()
                    if isinstance(m, torch.nn.Linear))
    flops = dit.flops_per_chunk(n_obs) + enc_flops
    bound_ms = flops / (gflops * 1e9) * 1e3
    res = dict(preset=cfg.dit_preset, params_m=sum(p.numel() for p in model.parameters()) / 1e6,
               mflop_per_chunk=flops / 1e6, matmul_gflops=gflops, bound_ms=bound_ms, p50_ms=p50, p95_ms=p95,
               ratio_p50_to_bound=p50 / bound_ms)
    print(f"preset {cfg.dit_preset}: {res['params_m']:.2f}M params, {res['mflop_per_chunk']:.0f} MFLOP/chunk | "
          f"matmul {gflops:.1f} GFLOP/s -> bound {bound_ms:.2f} ms | chunk p50 {p50:.2f} ms, p95 {p95:.2f} ms | "
          f"p50 / bound = {p50 / bound_ms:.2f}x")
    return res


def _busy_core():
    """A process that keeps one core busy until killed (what another training beside ours looks like)."""
    import subprocess
    import sys

    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def bench_contention(cfg: ModelBenchConfig) -> dict:
    """ms/step alone and beside one busy core, under OMP_WAIT_POLICY ACTIVE and PASSIVE (fresh processes)."""
    import dataclasses
    import json
    import os

    from scvla.bench.child import child_result

    child = {k: (None if v is None else str(v) if isinstance(v, Path) else v)
             for k, v in dataclasses.asdict(dataclasses.replace(cfg, contention=False)).items()}
    code = ("import json, os; from pathlib import Path; from scvla.bench.child import print_result; "
            "from scvla.bench.model_bench import ModelBenchConfig, bench_train; "
            "c = json.loads(os.environ['SCVLA_BENCH_CFG']); c['data'] = c['data'] and Path(c['data']); "
            "print_result(bench_train(ModelBenchConfig(**c)))")
    res: dict = {}
    for policy in ("ACTIVE", "PASSIVE"):
        for busy in (False, True):
            hog = _busy_core() if busy else None
            try:
                env = {**os.environ, "OMP_WAIT_POLICY": policy, "SCVLA_BENCH_CFG": json.dumps(child)}
                ms = child_result(code, env=env, what=f"scvla bench model --contention ({policy})")["ms_per_step"]
            finally:
                if hog is not None:
                    hog.kill()
                    hog.wait()
            res[f"{policy.lower()}_{'busy' if busy else 'alone'}_ms"] = ms
        slow = res[f"{policy.lower()}_busy_ms"] / res[f"{policy.lower()}_alone_ms"]
        res[f"{policy.lower()}_slowdown"] = slow
        print(f"OMP_WAIT_POLICY={policy}: {res[f'{policy.lower()}_alone_ms']:.1f} ms/step alone, "
              f"{res[f'{policy.lower()}_busy_ms']:.1f} beside one busy core: x{slow:.1f} slower "
              f"({cfg.threads} thread(s))")
    return res


def bench_batch_gather(ds, batch_size: int, reps: int) -> dict:
    """Training's batch gathering (`DemoDataset.batch`) against stacking `ds[i]` item by item, the same indices,
    interleaved in one run."""
    rng = np.random.default_rng(0)
    t_batch = t_items = 0.0
    for _ in range(reps):
        idx = rng.integers(len(ds), size=batch_size)
        t0 = time.perf_counter()
        ds.batch(idx)
        t1 = time.perf_counter()
        items = [ds[int(i)] for i in idx]
        {k: torch.stack([it[k] for it in items]) for k in items[0]}
        t_items += time.perf_counter() - t1
        t_batch += t1 - t0
    res = dict(gather_ms=t_batch / reps * 1e3, item_by_item_ms=t_items / reps * 1e3)
    print(f"data: {res['gather_ms']:.2f} ms per batch of {batch_size} gathered, {res['item_by_item_ms']:.2f} ms item "
          f"by item (x{t_items / t_batch:.1f})")
    return res


def bench_train(cfg: ModelBenchConfig) -> dict:
    if cfg.contention:
        return bench_contention(cfg)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(0)
    if cfg.data is not None:
        from scvla.data.dataset import DemoDataset

        ds = DemoDataset([cfg.data], DatasetConfig())
        norm, instr = ds.normalizer, ds.instructions
        get = lambda: ds.batch(np.random.randint(0, len(ds), cfg.batch_size))  # noqa: E731
        data_res = bench_batch_gather(ds, cfg.batch_size, max(20, cfg.iters // 10))
    else:
        norm, instr = _synthetic_normalizer(cfg.state_dim), ["bench"]
        fixed = {"observation.state": torch.randn(cfg.batch_size, cfg.state_dim),
                 "observation.proprio": torch.randn(cfg.batch_size, 8),
                 "action": torch.randn(cfg.batch_size, 16, 7), "action_mask": torch.ones(cfg.batch_size, 16),
                 "progress": torch.rand(cfg.batch_size, 1), "delta_state": torch.randn(cfg.batch_size, 7)}
        get = lambda: fixed  # noqa: E731
    model = SPIPolicyModel(PolicyConfig(dit_preset=cfg.dit_preset), norm, instr)
    opt = make_optimizer(model, lr=1e-4, weight_decay=0.0)
    n = max(5, cfg.iters // 10)

    def step():
        loss = model.loss(get())["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()

    for _ in range(5):
        step()
    t0 = time.perf_counter()
    for _ in range(n):
        step()
    dt = (time.perf_counter() - t0) / n
    res = dict(preset=cfg.dit_preset, batch_size=cfg.batch_size, threads=cfg.threads, ms_per_step=dt * 1e3,
               samples_per_s=cfg.batch_size / dt, with_data=cfg.data is not None, **(data_res if cfg.data else {}))
    print(f"train {cfg.dit_preset}: batch {cfg.batch_size}, {cfg.threads} thread(s): {dt * 1e3:.1f} ms/step, "
          f"{cfg.batch_size / dt:.0f} samples/s" + (" (data loading included)" if cfg.data else " (synthetic batch)"))
    return res
