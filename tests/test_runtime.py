"""`scvla.runtime`: threads that fit the free cores, ManiSkill's harmless warnings dropped (only those)."""

import io
import logging
import os

import pytest

from scvla import runtime

pytestmark = pytest.mark.unit


def test_threads_follow_the_free_cores(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    monkeypatch.setattr(os, "getloadavg", lambda: (1.1, 0.0, 0.0))
    assert runtime.free_cores() == 1  # one of two cores is busy
    assert runtime.threads_for(0) == 1 and runtime.threads_for(3) == 3  # an explicit count is kept
    monkeypatch.setattr(os, "getloadavg", lambda: (5.0, 0.0, 0.0))
    assert runtime.free_cores() == 1  # never below one
    monkeypatch.setattr(os, "getloadavg", lambda: (0.2, 0.0, 0.0))
    assert runtime.free_cores() == 2


def test_openmp_threads_sleep_when_idle():
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    code = "import os, scvla; print(os.environ['OMP_WAIT_POLICY'])"
    assert subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True).stdout.strip() == "PASSIVE"
    env["OMP_WAIT_POLICY"] = "ACTIVE"  # a user's own choice wins
    assert subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True).stdout.strip() == "ACTIVE"


def test_only_the_known_harmless_maniskill_warnings_are_dropped():
    runtime.quiet_maniskill()
    runtime.quiet_maniskill()  # idempotent
    from mani_skill.utils.logging_utils import logger as log
    assert sum(isinstance(f, runtime._DropHarmless) for f in log.filters) == 1
    seen = []
    probe = logging.Handler()
    probe.emit = lambda record: seen.append(record.getMessage())
    log.addHandler(probe)  # ManiSkill's logger does not propagate: listen on it directly
    try:
        log.warning("panda_wristcam is not in the task's list of supported robots. Code may not run as intended")
        log.warning("No initial pose set for actor builder of sphere, setting to default pose")
        log.warning("something else went wrong")
    finally:
        log.removeHandler(probe)
    assert seen == ["something else went wrong"]


def test_into_a_log_file_progress_is_a_plain_line_a_minute_and_none_without_the_flag(monkeypatch):
    class Log(io.StringIO):
        def isatty(self):
            return False

    log = Log()
    monkeypatch.setattr("sys.stderr", log)
    bar = runtime.progress_bar(300, "train-base", initial=100)
    for _ in range(200):
        bar.update(1)  # well inside LOG_EVERY_S: no line until the end
    bar.close()
    lines = log.getvalue().splitlines()
    assert "\r" not in log.getvalue() and len(lines) == 2, lines
    assert lines[0].startswith("train-base:  33%") and "100/300" in lines[0] and "300/300" in lines[1]
    quiet = Log()
    monkeypatch.setattr("sys.stderr", quiet)
    for bar in (runtime.progress_bar(5, "eval", progress=False), runtime.progress_bar(5, "eval", enabled=False)):
        bar.update(5)
        bar.close()
    assert quiet.getvalue() == ""



def test_every_forkserver_preload_still_imports():
    # multiprocessing skips a preload that fails to import, so a renamed module would only make workers slower
    import importlib.util

    for name in runtime.WORKER_PRELOAD:
        assert importlib.util.find_spec(name) is not None, f"runtime.WORKER_PRELOAD names {name}, which is gone"
