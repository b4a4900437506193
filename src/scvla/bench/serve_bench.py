"""`scvla bench serve`: what serving costs, against in-process inference of the same chunk in the same run.

The server runs in its own process (as it would next to a robot's control process), one torch thread per
inference; the client is ours (`RemotePolicy`, the same msgpack frames openpi's client sends). Latency:
in-process `infer` and a loopback round trip alternate, one call each, so machine noise hits both alike;
reported as p50 / p95, their ratio and the added milliseconds. Throughput: 1, 2, 4 clients in threads,
each with its own connection, replies per second over a fixed time.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import shlex
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

BENCH_TASK = "bench"  # the synthetic policy's one task


@dataclass(frozen=True)
class ServeBenchConfig:
    checkpoint: Path | None = None
    """SPI checkpoint to serve (default: a randomly initialised policy of `dit_preset` on a synthetic state;
    the timing does not depend on the weights)."""
    dit_preset: str = "cpu"
    state_dim: int = 48
    """Synthetic policy only: width of the state vector (StackCube's is 48)."""
    iters: int = 300
    """Latency samples of each kind (after 30 warm-up calls)."""
    clients: tuple[int, ...] = (1, 2, 4)
    seconds: float = 3.0
    """Throughput: seconds per number of clients."""
    max_concurrent_inferences: int = 2
    out: Path | None = None
    """Result JSON (e.g. results/bench/serve.json)."""


def _served(cfg: ServeBenchConfig):
    import torch

    from scvla.serve.sessions import load_served, served_spi

    torch.set_num_threads(1)
    if cfg.checkpoint is not None:
        return load_served(cfg.checkpoint)
    from scvla.bench.model_bench import _synthetic_normalizer
    from scvla.policies.spi import PolicyConfig, SPIPolicyModel

    torch.manual_seed(0)
    model = SPIPolicyModel(PolicyConfig(dit_preset=cfg.dit_preset), _synthetic_normalizer(cfg.state_dim),
                           [BENCH_TASK]).eval()
    return served_spi(model, BENCH_TASK, "state", 5, dict(kind="spi", name=f"synthetic-{cfg.dit_preset}"))


def _server_process(cfg: ServeBenchConfig, ports, stop) -> None:
    from scvla.serve.server import ServerConfig, ServerThread

    served = _served(cfg)
    with ServerThread(served, ServerConfig(port=0, max_concurrent_inferences=cfg.max_concurrent_inferences)) as server:
        ports.put(server.server.port)
        stop.wait()


def _observation(fields) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {f.key: (rng.normal(0, 0.1, f.shape).astype(f.dtype) if f.dtype == "float32"
                    else rng.integers(0, 255, f.shape).astype(f.dtype)) for f in fields}


def _throughput(uri: str, obs: dict, clients: int, seconds: float) -> float:
    from scvla.serve.client import RemotePolicy

    policies = [RemotePolicy(uri) for _ in range(clients)]
    counts = [0] * clients
    start = threading.Barrier(clients + 1)
    deadline: list[float] = []

    def work(i: int) -> None:
        start.wait()
        while time.perf_counter() < deadline[0]:
            policies[i].infer(obs)
            counts[i] += 1

    threads = [threading.Thread(target=work, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    deadline.append(time.perf_counter() + seconds)
    t0 = time.perf_counter()
    start.wait()
    for t in threads:
        t.join()
    elapsed = time.perf_counter() - t0
    for p in policies:
        p.close()
    return sum(counts) / elapsed


def run_serve_bench(cfg: ServeBenchConfig) -> dict:
    from scvla.io import write_json_atomic
    from scvla.provenance import code_version
    from scvla.serve.client import RemotePolicy

    served = _served(cfg)  # the in-process twin of what the server process serves
    local = served.new_policy()
    obs = _observation(served.fields)
    ctx = mp.get_context("spawn")
    ports, stop = ctx.Queue(), ctx.Event()
    proc = ctx.Process(target=_server_process, args=(cfg, ports, stop), daemon=True)
    proc.start()
    try:
        uri = f"ws://127.0.0.1:{ports.get(timeout=120)}"
        remote = RemotePolicy(uri)
        for _ in range(30):
            local.infer(obs)
            remote.infer(obs)
        t_local, t_remote, t_server = [], [], []
        for _ in range(cfg.iters):
            t0 = time.perf_counter()
            local.infer(obs)
            t1 = time.perf_counter()
            remote.infer(obs)
            t2 = time.perf_counter()
            t_local.append(t1 - t0)
            t_remote.append(t2 - t1)
            t_server.append(remote.last_timing["infer_ms"] / 1e3)
        remote.close()
        throughput = {str(n): _throughput(uri, obs, n, cfg.seconds) for n in cfg.clients}
    finally:
        stop.set()
        proc.join(timeout=30)
    ms = lambda ts, q: float(np.percentile(ts, q) * 1e3)  # noqa: E731
    res = dict(command=shlex.join(["scvla", *sys.argv[1:]]), code=code_version(), cpus=os.cpu_count(),
               load_avg_1m=os.getloadavg()[0],  # this machine is shared: the load says how noisy the numbers are
               policy=served.record.get("name"), chunk=[served.chunk_length, 7], iters=cfg.iters,
               max_concurrent_inferences=cfg.max_concurrent_inferences,
               inprocess_p50_ms=ms(t_local, 50), inprocess_p95_ms=ms(t_local, 95),
               remote_p50_ms=ms(t_remote, 50), remote_p95_ms=ms(t_remote, 95),
               server_infer_p50_ms=ms(t_server, 50),
               # per call: round trip minus the server's own inference time = what the wire and the loop add
               transport_p50_ms=ms(np.subtract(t_remote, t_server), 50),
               transport_p95_ms=ms(np.subtract(t_remote, t_server), 95))
    res.update(ratio_p50=res["remote_p50_ms"] / res["inprocess_p50_ms"],
               ratio_p95=res["remote_p95_ms"] / res["inprocess_p95_ms"],
               overhead_p50_ms=res["remote_p50_ms"] - res["inprocess_p50_ms"],
               overhead_p95_ms=res["remote_p95_ms"] - res["inprocess_p95_ms"],
               inprocess_chunks_per_s=1.0 / float(np.mean(t_local)),
               throughput_chunks_per_s=throughput,
               throughput_scaling={n: v / throughput[str(cfg.clients[0])] for n, v in throughput.items()})
    print(f"serve ({res['policy']}, chunk {served.chunk_length} x 7): in-process p50 {res['inprocess_p50_ms']:.2f} ms "
          f"p95 {res['inprocess_p95_ms']:.2f} | loopback round trip p50 {res['remote_p50_ms']:.2f} ms "
          f"p95 {res['remote_p95_ms']:.2f} | ratio p50 {res['ratio_p50']:.2f}x, p95 {res['ratio_p95']:.2f}x | "
          f"added p50 {res['overhead_p50_ms']:.2f} ms, p95 {res['overhead_p95_ms']:.2f} ms | round trip minus "
          f"server inference p50 {res['transport_p50_ms']:.2f} ms, p95 {res['transport_p95_ms']:.2f}")
    print("throughput (chunks/s): " + ", ".join(f"{n} client{'s' if n != '1' else ''} {v:.0f}"
                                                for n, v in throughput.items())
          + f" | in-process, one thread {res['inprocess_chunks_per_s']:.0f}")
    if cfg.out is not None:
        write_json_atomic(cfg.out, res)
    return res
