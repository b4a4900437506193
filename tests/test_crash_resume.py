"""kill -9 and torn checkpoint writes, on real tiny trainings: a resumed run ends where an uninterrupted one does.

train-base: a real `scvla train-base` process is SIGKILLed right after its first checkpoint appears; the
same command, re-run, resumes from that step and ends with exactly the weights and validation numbers of
an uninterrupted run (training is deterministic: see test_base_policy). A copy of the killed run is then
put in the state a kill *inside* a later checkpoint write leaves (the live checkpoint renamed to
.checkpoint.old, torn temporary folders next to it): the re-run recovers .checkpoint.old, resumes from its
step (not 0), removes the torn folders and ends the same.

train-residual: a resumed run starts fresh episodes (those in flight are dropped, by design), so it is
compared with the run that stopped cleanly at the same checkpoint and was then extended: weights, replay
buffer and every log row are equal, and the rows written before the kill are kept as they were.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from scvla.checkpoint import META, WEIGHTS, load_train_state
from scvla.cli import main
from tests.conftest import read_csv

pytestmark = pytest.mark.e2e

TASK = "PlaceSphere-v1"
ROOT = Path(__file__).parents[1]


def _env() -> dict:
    src = str(ROOT / "src")
    return dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=os.pathsep.join(
        p for p in (src, os.environ.get("PYTHONPATH")) if p))


def _kill_when(argv: list[str], ready, what: str, timeout: float = 300) -> None:
    """Start `scvla argv` in its own process and SIGKILL it as soon as `ready()` holds (`what`: what it waits for)."""
    proc = subprocess.Popen([sys.executable, "-m", "scvla.cli", *argv], cwd=ROOT, env=_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        t0 = time.time()
        while not ready():
            if proc.poll() is not None:
                pytest.fail(f"the run ended before {what}: {proc.stderr.read().decode()[-2000:]}")
            if time.time() - t0 > timeout:
                pytest.fail(f"no {what} appeared")
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # worker processes it started, if any outlived it
        except ProcessLookupError:
            pass
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL


def _run_and_kill(argv: list[str], ckpt: Path, timeout: float = 300) -> int:
    """Start `scvla argv` in its own process, SIGKILL it as soon as `ckpt` holds a checkpoint; its step."""
    _kill_when(argv, lambda: (ckpt / META).exists(), "its first checkpoint", timeout)
    return json.loads((ckpt / META).read_text())["step"]


def _main(argv: list[str], capsys) -> str:
    assert main(argv) == 0
    return capsys.readouterr().out


def _leftovers(run: Path) -> list[str]:
    return sorted(p.name for p in run.iterdir() if p.name.startswith(".checkpoint"))


def _same_weights(a: Path, b: Path) -> None:
    wa, wb = load_file(str(a / WEIGHTS)), load_file(str(b / WEIGHTS))
    assert wa.keys() == wb.keys()
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], rtol=0, atol=0, msg=k)


def test_train_base_kill9_and_torn_write_resume_exactly(place_sphere_demos, tmp_path, capsys):
    steps = 200  # the tiny budget checkpoints every 20 steps: the kill lands well before the end
    argv = lambda out: ["train-base", "--task", TASK, "--data-root", str(place_sphere_demos.parent), "--out", str(out),
                        "--budget", "tiny", "--steps", str(steps), "--policy.dit-preset", "tiny",
                        "--policy.state-tokens", "2", "--no-progress"]
    straight = tmp_path / "straight"
    _main(argv(straight), capsys)

    killed = tmp_path / "killed"
    step = _run_and_kill(argv(killed), killed / "checkpoint")
    assert 0 < step < steps and step % 20 == 0
    out = _main(argv(killed), capsys)
    assert f"resuming {killed} from step {step} of {steps}" in out

    # A kill inside the next write: the live checkpoint already moved aside, torn temporary folders left behind.
    torn = tmp_path / "torn"
    step = _run_and_kill(argv(torn), torn / "checkpoint")
    os.replace(torn / "checkpoint", torn / ".checkpoint.old")
    for name in (".checkpoint.tmp-k1ll3d", ".checkpoint.a1b2c3d4"):  # this version's and the older naming
        (torn / name).mkdir()
        (torn / name / WEIGHTS).write_bytes(b"\x00" * 1000)
    out = _main(argv(torn), capsys)
    assert f"resuming {torn} from step {step} of {steps}" in out

    for run in (killed, torn):
        _same_weights(straight / "checkpoint", run / "checkpoint")
        meta = json.loads((run / "checkpoint" / META).read_text())
        assert meta["step"] == steps and meta["done"]
        summary = {k: v for k, v in json.loads((run / "train_summary.json").read_text()).items() if k != "seconds"}
        assert summary == {k: v for k, v in json.loads((straight / "train_summary.json").read_text()).items()
                           if k != "seconds"}
        assert _leftovers(run) == [], run  # no torn folder, no stale .checkpoint.old


def test_train_residual_kill9_resumes_like_a_clean_stop(residual_run, tmp_path, capsys):
    """kill -9 right after the first checkpoint, then the same command: the run equals the shared `residual_run`,
    the same config stopped cleanly at that checkpoint (160) and resumed (`tests/conftest.py`)."""
    base, clean = residual_run["base"], residual_run["out"]
    argv = lambda out, *extra: ["train-residual", "--base", str(base), "--task", TASK, "--budget", "tiny",
                                "--out", str(out), "--max-episode-steps", "50", "--no-progress", *extra]
    # The tiny budget: 320 steps, checkpoint and evaluation every 160.
    killed = tmp_path / "killed"
    step = _run_and_kill(argv(killed), killed / "checkpoint")
    assert step == 160
    before = {name: [r for r in read_csv(killed / name) if int(r["env_step"]) <= step]
              for name in ("episodes.csv", "eval.csv")}
    out = _main(argv(killed), capsys)
    assert f"resuming {killed} from step 160 of 320" in out

    _same_weights(clean / "checkpoint", killed / "checkpoint")
    a, b = load_train_state(clean / "checkpoint"), load_train_state(killed / "checkpoint")
    assert a["step"] == b["step"] == 320 and a["updates"] == b["updates"] > 0
    for k in a["buffer"]:
        va, vb = a["buffer"][k], b["buffer"][k]
        assert (va == vb).all() if hasattr(va, "shape") else va == vb, k
    for name in ("episodes.csv", "eval.csv"):
        rows = read_csv(killed / name)
        assert rows == read_csv(clean / name), name
        assert rows[: len(before[name])] == before[name]  # what was logged before the kill is kept as it was
    assert [int(r["env_step"]) for r in read_csv(killed / "eval.csv")] == [0, 160, 320]
    assert _leftovers(killed) == []


def test_eval_kill9_resumes_with_the_episodes_it_finished(tiny_base, tmp_path):
    """`scvla eval` SIGKILLed after its first finished episode: the same command, re-run, keeps that episode
    (from `<out>.partial`), runs only the rest, and writes the result an uninterrupted evaluation writes."""
    argv = lambda out: ["eval", "--checkpoint", str(tiny_base), "--task", TASK, "--episodes", "3", "--workers", "1",
                        "--max-episode-steps", "40", "--seed", "3000000", "--out", str(out), "--no-progress"]
    out = tmp_path / "resumed.json"
    partial = out.with_name(out.name + ".partial")
    # killed once the header and one episode are journalled
    _kill_when(argv(out), lambda: partial.exists() and len(partial.read_text().splitlines()) >= 2,
               "its first journalled episode")
    assert not out.exists()
    kept = [json.loads(line)["record"]["seed"] for line in partial.read_text().splitlines()[1:]]
    assert 1 <= len(kept) < 3
    rerun = subprocess.run([sys.executable, "-m", "scvla.cli", *argv(out)], cwd=ROOT, env=_env(), check=True,
                           stdout=subprocess.PIPE, text=True).stdout
    assert f"resuming: {len(kept)} of 3 episodes kept" in rerun  # not run again
    assert not partial.exists()  # removed once the result is written
    clean = tmp_path / "clean.json"
    assert main(argv(clean)) == 0
    resumed, uninterrupted = json.loads(out.read_text()), json.loads(clean.read_text())
    assert resumed["episodes"] == uninterrupted["episodes"] and resumed["summary"] == uninterrupted["summary"]
    assert [e["seed"] for e in resumed["episodes"]] == [3000000, 3000001, 3000002]
