"""N `ScvlaEnv`s stepped in parallel worker processes (`scvla.runtime.worker_context`), over pipes.

    venv = VectorEnv(EnvConfig(task="PlaceSphere-v1"), num_envs=2)
    obs = venv.reset(seeds=[10, 11])                      # list of N obs dicts
    obs, r, term, trunc, infos = venv.step(actions, reset_seeds=[12, 13])

Same-step auto-reset: when env i's episode ends (terminated or truncated), its worker
resets it at once with `reset_seeds[i]` and returns the new episode's first observation;
the true last observation of the finished episode is in `infos[i]["final_obs"]` (and its
info in `infos[i]["final_info"]`). The caller owns the seeds, so runs are reproducible.
Messages are pickled over local `multiprocessing` pipes between our own processes.
"""

from __future__ import annotations

import traceback
from multiprocessing.context import BaseContext

import numpy as np

from scvla.envs.factory import EnvConfig, ScvlaEnv
from scvla.errors import ScvlaError
from scvla.runtime import worker_context


def _worker(remote, cfg: EnvConfig) -> None:
    import torch

    torch.set_num_threads(1)
    try:
        env = ScvlaEnv(cfg)
    except Exception:
        remote.send(("error", traceback.format_exc()))
        remote.close()
        return
    remote.send(("ok", None))
    try:
        while True:
            cmd, data = remote.recv()
            if cmd == "reset":
                obs, _ = env.reset(seed=data)
                remote.send(("ok", obs))
            elif cmd == "step":
                action, reset_seed = data
                obs, reward, terminated, truncated, info = env.step(action)
                if terminated or truncated:
                    info = dict(final_obs=obs, final_info=info, success=info["success"])
                    obs, _ = env.reset(seed=reset_seed)
                remote.send(("ok", (obs, reward, terminated, truncated, info)))
            elif cmd == "close":
                break
            else:
                raise ValueError(f"unknown command {cmd!r}")
    except (EOFError, KeyboardInterrupt):
        pass  # the main process went away
    except Exception:
        remote.send(("error", traceback.format_exc()))
    finally:
        env.close()
        remote.close()


class VectorEnv:
    """`num_envs` copies of the task, each in its own process; numpy in, lists of obs dicts out."""

    def __init__(self, cfg: EnvConfig, num_envs: int, ctx: BaseContext | None = None):
        """`ctx`: the workers' start method (default `worker_context()`; `scvla bench workers` times the others)."""
        if num_envs < 1:
            raise ScvlaError(f"num_envs={num_envs}: must be >= 1")
        self.cfg, self.num_envs = cfg, num_envs
        ctx = ctx or worker_context()
        self.remotes, self.procs = [], []
        for _ in range(num_envs):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(child, cfg), daemon=True)
            proc.start()
            child.close()
            self.remotes.append(parent)
            self.procs.append(proc)
        self._gather()  # wait until every env is built (or fail with the worker's traceback)

    def _gather(self) -> list:
        out = []
        for i, remote in enumerate(self.remotes):
            try:
                status, data = remote.recv()
            except EOFError:
                self.procs[i].join(timeout=5)
                code = self.procs[i].exitcode
                self.close()
                raise ScvlaError(f"env worker {i} died (exit code {code}); under the forkserver or spawn start "
                                 "method the launching script needs an `if __name__ == '__main__':` guard") from None
            if status == "error":
                self.close()
                raise ScvlaError(f"env worker {i} failed:\n{data}")
            out.append(data)
        return out

    def reset(self, seeds: list[int]) -> list[dict[str, np.ndarray]]:
        for remote, seed in zip(self.remotes, seeds, strict=True):
            remote.send(("reset", int(seed)))
        return self._gather()

    def step(self, actions: np.ndarray, reset_seeds: list[int]):
        """-> (obs list, rewards (N,), terminated (N,), truncated (N,), infos list); see the module docstring."""
        actions = np.asarray(actions, dtype=np.float32)
        if actions.shape[0] != self.num_envs:
            raise ValueError(f"VectorEnv.step: {actions.shape[0]} actions for {self.num_envs} envs")
        for remote, a, seed in zip(self.remotes, actions, reset_seeds, strict=True):
            remote.send(("step", (a, int(seed))))
        results = self._gather()
        obs, rewards, terminated, truncated, infos = zip(*results)
        return (list(obs), np.asarray(rewards, dtype=np.float64), np.asarray(terminated, dtype=bool),
                np.asarray(truncated, dtype=bool), list(infos))

    def close(self) -> None:
        for remote in self.remotes:
            try:
                remote.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for proc in self.procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()  # our own child, stuck
                proc.join(timeout=5)
        for remote in self.remotes:
            remote.close()
        self.remotes, self.procs = [], []

    def __enter__(self) -> "VectorEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
