"""A LeRobot policy (Diffusion Policy, ACT) driven by our evaluation harness through a process boundary.

The policy runs in the isolated LeRobot venv (`lerobot_side/policy_server.py`); this side sends one
observation per env step and gets one action back. LeRobot keeps its own observation history and action
queue, so the policy executes exactly as LeRobot's evaluation would (DP 8 of 16, ACT 20 of 50). To the
harness it is a `Policy` of 1-action chunks that keeps its own re-planning period (`info.execute`) and
marks the steps LeRobot planned a new chunk at, like base + residual. One server is one env.
"""

from __future__ import annotations

import io
import os
import struct
import subprocess
from pathlib import Path
from typing import Sequence

import numpy as np

from scvla.baselines.lerobot_env import SIDE, lerobot_python
from scvla.envs.tasks import get_task
from scvla.errors import ScvlaError
from scvla.policies.base import BatchedPolicy, Chunks, PolicyInfo

PRETRAINED = "pretrained_model"  # LeRobot's own saved policy inside our checkpoint folder


def _send(stream, **arrays) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    data = buf.getvalue()
    stream.write(struct.pack("<Q", len(data)) + data)
    stream.flush()


def _recv(stream) -> dict:
    head = stream.read(8)
    if len(head) < 8:
        raise ScvlaError("the LeRobot policy server exited: see the error above (LeRobot's own message)")
    (n,) = struct.unpack("<Q", head)
    with np.load(io.BytesIO(stream.read(n)), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


class LeRobotPolicy(BatchedPolicy):
    """One LeRobot policy server per instance (per eval worker); closed with the instance."""

    def __init__(self, checkpoint: str | Path, task: str):
        pretrained = Path(checkpoint) / PRETRAINED
        if not (pretrained / "config.json").exists():
            raise ScvlaError(f"{checkpoint} has no LeRobot policy ({PRETRAINED}/config.json missing): "
                             "pass a folder written by `scvla train-lerobot`")
        self.instruction = get_task(task).instruction
        env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
        self.proc = subprocess.Popen([str(lerobot_python()), str(SIDE / "policy_server.py"), str(pretrained)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
        hello = _recv(self.proc.stdout)
        self.policy_type = str(hello["type"])
        self.info = PolicyInfo(chunk_length=1, execute=int(hello["n_action_steps"]))

    def reset(self, envs: Sequence[int] | None = None) -> None:
        _send(self.proc.stdin, cmd=np.array("reset"))
        _recv(self.proc.stdout)

    def reseed(self, seed: int) -> None:
        """Seed torch's generator in the server, which DP's noise draws use (ACT's inference draws none): an
        episode is then a pure function of its seed, as with every other policy (whatever ran before it)."""
        _send(self.proc.stdin, cmd=np.array("seed"), seed=np.array(int(seed)))
        _recv(self.proc.stdout)

    def infer_batch(self, obs: Sequence[dict], envs: Sequence[int] | None = None) -> Chunks:
        """The action LeRobot executes now (from its own queue), as a 1-action chunk; `planned`: a new chunk."""
        if len(obs) != 1:
            raise ValueError(f"LeRobotPolicy runs one env per policy server, got {len(obs)} observations")
        o = obs[0]
        _send(self.proc.stdin, cmd=np.array("act"), state=o["state"], tcp_pose=o["tcp_pose"], gripper=o["gripper"],
              task=np.array(self.instruction))
        rep = _recv(self.proc.stdout)
        return Chunks(actions=rep["action"].astype(np.float32)[None, None], planned=np.array([bool(rep["planned"])]))

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
