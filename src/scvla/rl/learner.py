"""Where the SAC updates run: in the training loop (`sync`, the paper's schedule) or in a learner process beside it
(`async`, `scvla train-residual --learner async`).

    train_round(agent, rb, algo, lam)   one round of `updates_per_train` SAC updates, the only update code path
    AsyncLearner                        the same rounds in a second process, one training period behind

Why a process: on a CPU the SAC updates cost more than the simulator and the base policy together (batch 256:
~20 ms an update, 32 updates per 64 env steps), and while they run the env workers wait. With `async` the learner
holds its own copy of the agent and of the replay buffer (the loop sends it every transition it stores) and
trains round k while the loop collects period k+1 with the actor of round k-1. The loop waits for round k's
weights at the next period boundary, so the schedule is fixed and a run is still a pure function of its seed:
collection runs one training period (64 transitions) behind the updates, and evaluations and checkpoints wait
for the round in flight. That lag is the only change to Algorithm 1; it is a named option, `sync` stays the default.

Tensors cross the process boundary as numpy arrays (pickled by value), never through shared memory.
"""

from __future__ import annotations

import traceback
from dataclasses import dataclass, field

import numpy as np
import torch

from scvla.rl.config import SACAlgorithm, SACConfig
from scvla.rl.replay import ReplayBuffer
from scvla.rl.sac import SACAgent
from scvla.runtime import worker_context

LEARNERS = ("sync", "async")


def train_round(agent: SACAgent, rb: ReplayBuffer, algo: SACAlgorithm, lam: float) -> dict[str, list[float]]:
    """`updates_per_train` SAC updates on batches from `rb`, sampled onto the agent's device; each statistic's
    values, one per update."""
    stats: dict[str, list[float]] = {}
    dev = agent.device
    for _ in range(algo.updates_per_train):
        batch = (rb.sample_decisions(algo.batch_size, algo.gamma, device=dev) if algo.residual_hold
                 else rb.sample(algo.batch_size, device=dev, n_step=algo.n_step, gamma=algo.gamma))
        for k, v in agent.update(batch, lam=lam).items():
            stats.setdefault(k, []).append(v)
    return stats


def to_numpy(tree):
    """A state tree with every tensor as a numpy array (what crosses the pipe)."""
    if isinstance(tree, torch.Tensor):
        return ("__tensor__", tree.detach().cpu().numpy().copy())
    if isinstance(tree, dict):
        return {k: to_numpy(v) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return type(tree)(to_numpy(v) for v in tree)
    return tree


def to_torch(tree):
    """`to_numpy`'s inverse."""
    if isinstance(tree, tuple) and len(tree) == 2 and isinstance(tree[0], str) and tree[0] == "__tensor__":
        return torch.from_numpy(tree[1])
    if isinstance(tree, dict):
        return {k: to_torch(v) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return type(tree)(to_torch(v) for v in tree)
    return tree


@dataclass
class RoundResult:
    """What one request to the learner gave back: per round its lambda and statistics, and the new actor."""

    rounds: list[tuple[int, dict[str, list[float]]]] = field(default_factory=list)  # (env step, stats)
    actor: dict | None = None


def _serve(conn, sac_record: dict, obs_stats, capacity: int, agent_state, buffer_state, device: str) -> None:
    """The learner process: replays the loop's adds into its buffer and runs the rounds it is asked for."""
    torch.set_num_threads(1)
    sac = SACConfig.from_record(sac_record)
    agent = SACAgent(sac, device=device, obs_stats=obs_stats)
    agent.load_state_dict(to_torch(agent_state))
    rb = ReplayBuffer(capacity, seed=sac.seed)
    rb.load_state_dict(buffer_state)  # the loop's rows so far (none in a fresh run) and its sampler
    try:
        while True:
            msg = conn.recv()
            if msg[0] == "stop":
                return
            if msg[0] == "state":
                conn.send(("state", to_numpy(agent.state_dict()), rb.rng.bit_generator.state))
                continue
            _, adds, rounds = msg  # "round": the period's stored transitions, then its rounds
            for kw in adds:
                rb.add(**kw)
            done = [(step, train_round(agent, rb, sac.algo, lam)) for step, lam in rounds]
            conn.send(("round", done, to_numpy(agent.actor.state_dict())))
    except (EOFError, KeyboardInterrupt):
        return  # the loop is gone: nothing to report to
    except BaseException:
        conn.send(("error", traceback.format_exc()))


class AsyncLearner:
    """The learner process and the one request it may have in flight (module docstring). Its agent runs on
    `device` (`scvla train-residual` passes its own --device)."""

    def __init__(self, sac: SACConfig, obs_stats, capacity: int, agent_state: dict, buffer_state: dict,
                 device: str = "cpu"):
        # a clean process: no simulator state, no forked torch threads (and CUDA, unlike under fork, works there)
        ctx = worker_context()
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_serve, name="scvla-learner", daemon=True,
                                args=(child, sac.to_record(), obs_stats, capacity, to_numpy(agent_state),
                                      buffer_state, device))
        self.proc.start()
        child.close()
        self.adds: list[dict] = []  # transitions stored since the last request
        self.in_flight = False

    def add(self, **kw) -> None:
        """Mirror one `ReplayBuffer.add` of the loop (sent with the next request)."""
        self.adds.append({k: (np.array(v, copy=True) if isinstance(v, np.ndarray) else v) for k, v in kw.items()})

    def _recv(self, kind: str):
        try:
            msg = self.conn.recv()
        except EOFError:
            raise RuntimeError(f"the SAC learner process died (exit code {self.proc.exitcode})") from None
        if msg[0] == "error":
            raise RuntimeError(f"the SAC learner process failed:\n{msg[1]}")
        assert msg[0] == kind, msg[0]
        return msg[1:]

    def wait(self) -> RoundResult:
        """The request in flight, finished (an empty result when there is none)."""
        if not self.in_flight:
            return RoundResult()
        rounds, actor = self._recv("round")
        self.in_flight = False
        return RoundResult(rounds, to_torch(actor))

    def submit(self, rounds: list[tuple[int, float]]) -> None:
        """Send the stored transitions and ask for `rounds` ((env step, lambda) each); call `wait` first."""
        assert not self.in_flight, "wait for the round in flight first"
        self.conn.send(("round", self.adds, rounds))
        self.adds, self.in_flight = [], True

    def state(self) -> tuple[dict, dict]:
        """(agent state, replay sampler state) for a checkpoint; call `wait` first."""
        assert not self.in_flight, "wait for the round in flight first"
        self.conn.send(("state",))
        agent, rng = self._recv("state")
        return to_torch(agent), rng

    def close(self) -> None:
        if self.proc.is_alive():
            try:
                self.conn.send(("stop",))
            except (BrokenPipeError, OSError):
                pass
            self.proc.join(timeout=10)
        if self.proc.is_alive():
            self.proc.kill()
        self.conn.close()


__all__ = ["LEARNERS", "AsyncLearner", "RoundResult", "train_round"]
