"""Atomic writes and the exclusive lock that lets two processes share one output."""

import multiprocessing as mp
import time

import pytest

from scvla.io import exclusive, write_json_atomic

pytestmark = pytest.mark.unit


def _hold(lock, log, hold_s):
    with exclusive(lock):
        with open(log, "a") as f:
            f.write("in\n")
        time.sleep(hold_s)
        with open(log, "a") as f:
            f.write("out\n")


def test_exclusive_lock_makes_processes_take_turns(tmp_path):
    lock, log = tmp_path / "sub" / ".x.lock", tmp_path / "log"
    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_hold, args=(lock, log, 0.3)) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(30)
        assert p.exitcode == 0
    events = log.read_text().split()
    assert events == ["in", "out", "in", "out"], events  # never two holders at once


def test_exclusive_lock_is_released_after_an_error(tmp_path):
    lock = tmp_path / ".x.lock"
    with pytest.raises(RuntimeError):
        with exclusive(lock):
            raise RuntimeError("boom")
    with exclusive(lock):  # would block forever if the first holder had kept it
        write_json_atomic(tmp_path / "a.json", {"ok": True})
    assert (tmp_path / "a.json").read_text().strip().startswith("{")
