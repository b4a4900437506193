"""How a command uses the machine: torch threads that fit the free cores, quiet ManiSkill logs, progress bars.

    threads_for(requested)  torch threads: `requested`, or (0) the cores free to this process now
    quiet_maniskill()       drop ManiSkill's known-harmless warnings (and only those)
    progress_bar(...)       a progress bar on a terminal, one plain line a minute into a log file
    resolve_device(name)    `--device auto|cpu|cuda` as a torch.device, or one line saying why not
    check_resume_device     a run resumes on the kind of device it started on
    worker_context()        how worker processes start: a fork of a server that imported torch and ManiSkill once

The OpenMP wait policy is set in `scvla/__init__.py`, before anything imports torch.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import sys
import warnings
from pathlib import Path
from typing import Literal

import torch

from scvla.errors import ScvlaError

AUTO_THREADS = 0
"""`--num-threads 0`: as many threads as cores are free (affinity minus the load of other jobs), at least 1."""


def free_cores() -> int:
    """Cores this process may use that other jobs are not already using (1-minute load average), at least 1."""
    try:
        allowed = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        allowed = os.cpu_count() or 1
    try:
        busy = os.getloadavg()[0]
    except OSError:
        busy = 0.0
    return max(1, min(allowed, round(allowed - busy)))


def threads_for(requested: int) -> int:
    """Torch threads for a job: `requested`, or the free cores for AUTO_THREADS. More threads than free cores
    make OpenMP threads wait on each other's time slices: one job slows by an order of magnitude, not 2x."""
    return free_cores() if requested == AUTO_THREADS else requested


# Messages ManiSkill logs on every env of these tasks that say nothing about our runs:
# - "panda is not in the task's list of supported robots": StackCube/PegInsertionSide default to panda_wristcam;
#   we run the plain panda in state mode on purpose (the paper's robot, no wrist camera).
# - "No initial pose set for actor builder": ManiSkill's own task builders; the poses are set at every reset.
_HARMLESS = ("is not in the task's list of supported robots", "No initial pose set for actor builder")


class _DropHarmless(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.getMessage()
        return not any(h in msg for h in _HARMLESS)


def quiet_maniskill() -> None:
    """Idempotent; called wherever an env is made (also in worker processes)."""
    try:  # ManiSkill 3.0.1 names its logger "mani_skill " (a trailing space): take the object itself
        from mani_skill.utils.logging_utils import logger
    except ImportError:
        logger = logging.getLogger("mani_skill")
    if not any(isinstance(f, _DropHarmless) for f in logger.filters):
        logger.addFilter(_DropHarmless())
    # ManiSkill 3.0.1 calls the deprecated Logger.warn for those same messages
    warnings.filterwarnings("ignore", message="The 'warn' method is deprecated", category=DeprecationWarning)


LOG_EVERY_S = 60.0
"""Seconds between a progress line and the next where stderr is a log file (a background run's)."""


class _Lines:
    """A stream for tqdm that writes each redraw as its own line: a bar redraws with carriage returns, which in a
    log file read as one endless line."""

    def __init__(self, stream):
        self.stream = stream

    def write(self, text: str) -> None:
        text = text.replace("\r", "").strip("\n")
        if text.strip():
            self.stream.write(text + "\n")

    def flush(self) -> None:
        self.stream.flush()


def progress_bar(total: int, desc: str, initial: int = 0, progress: bool = True, enabled: bool = True):
    """A tqdm bar of `total` steps: the usual bar where stderr is a terminal; into a log file (stderr redirected,
    as a background run's is) the same line with its rate and time left, once every LOG_EVERY_S seconds and at the
    end; none with `--no-progress` (`progress` False) or where `enabled` is False (a DDP rank other than 0)."""
    from tqdm import tqdm

    if not (progress and enabled):
        return tqdm(total=total, initial=initial, disable=True)
    if sys.stderr.isatty():
        return tqdm(total=total, initial=initial, desc=desc, dynamic_ncols=True)
    return tqdm(total=total, initial=initial, desc=desc, file=_Lines(sys.stderr), mininterval=LOG_EVERY_S,
                ascii=True)


Device = Literal["auto", "cpu", "cuda"]
"""`--device`: where a command's networks run. 'auto': CUDA where torch sees a GPU, else the CPU."""


def resolve_device(name: str) -> torch.device:
    """The torch.device of `--device name`. 'cuda' on a machine without one fails here in one line, rather than as
    a CUDA traceback at the first tensor moved."""
    if name not in ("auto", "cpu", "cuda"):
        raise ScvlaError(f"--device {name!r}: use auto, cpu or cuda")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ScvlaError("--device cuda: no CUDA device is visible to torch (torch.cuda.is_available() is False); "
                         "use --device cpu or auto")
    return torch.device(name)


def check_resume_device(run: Path, recorded: str | None, device: torch.device) -> None:
    """A run resumes on the kind of device it started on: its random streams belong to that device (a CUDA
    generator's state is not a CPU one's) and so do its numerics (Stage I trains in bf16 on CUDA). `recorded`:
    the checkpoint's "device" (None: recorded before --device existed, when every run was on the CPU)."""
    was = recorded or "cpu"
    if was != device.type:
        raise ScvlaError(f"{run} was trained on {was}, not {device.type}: resume it with --device {was} "
                         "(or choose another --out)")


# What every worker needs, imported once by the forkserver (an import that fails there is skipped and done in the
# worker instead, so the list may name more than a given worker uses; tests/test_runtime.py checks that every name
# still imports, since a stale one would only cost speed, silently).
WORKER_PRELOAD = ("torch", "scvla.envs.factory", "scvla.eval.rollout", "scvla.rl.learner")


def worker_context() -> mp.context.BaseContext:
    """The start method of scvla's env, evaluation and learner workers.

    forkserver where the platform has it: a worker is a fork of a server process that has imported torch, ManiSkill
    and scvla once and done nothing else (no simulator, no torch threads, no CUDA), so it starts as clean as under
    spawn without paying the imports again. (Timed once here, by hand, on a loaded machine: a 2-env VectorEnv built
    and reset in 6.4 s against 13 s under spawn. Not yet a `scvla bench` row.) Elsewhere spawn. Never plain fork
    of the caller, which may hold torch threads, a simulator or CUDA. Demonstrations keep spawn
    (`scvla.data.demos`): their bit-exactness is pinned to it.
    """
    if "forkserver" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(list(WORKER_PRELOAD))
    return ctx
