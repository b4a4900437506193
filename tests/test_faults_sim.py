"""Faults lose nothing, on the real thing: ManiSkill's planners and a real tiny Stage I training.

A full disk (the error the write really raises, injected by patching it) stops the command with one line and exit
code 75; the same command re-run ends exactly where an uninterrupted run does: the same demo hash, the same weights.
The fault sites themselves are covered one by one, without a simulator, in tests/test_faults.py.
"""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from scvla.checkpoint import META, WEIGHTS
from scvla.cli import main
from scvla.io import read_jsonl

pytestmark = pytest.mark.sim

TASK = "PlaceSphere-v1"
TORCH_FULL = "[enforce fail at inline_container.cc:672] . unexpected pos 576 vs 534"  # torch.save, disk full


def _cli(argv: list, capsys) -> tuple[int, list[str]]:
    capsys.readouterr()
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return code, [line for line in err.splitlines() if line.strip() and line.startswith("scvla: ")]


def _fault_line(code: int, lines: list[str], *words: str) -> None:
    assert code == 75 and len(lines) == 1, (code, lines)
    for w in ("re-run the same command; nothing finished was lost", *words):
        assert w in lines[0], lines[0]


def test_real_demos_after_a_full_disk_resume_to_the_uninterrupted_hash(demo_root, tmp_path, capsys, monkeypatch):
    out = tmp_path / "StackCube-v1"
    log = out / "attempts.jsonl"
    real_fsync, calls = os.fsync, []

    def fsync(fd):  # the second attempt record's flush to disk finds the disk full
        if os.readlink(f"/proc/self/fd/{fd}") == str(log):
            calls.append(fd)
            if len(calls) == 2:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_fsync(fd)

    argv = ["demos", "--task", "StackCube-v1", "--num", "2", "--out", out, "--workers", "2", "--plan", "--no-progress"]
    with monkeypatch.context() as m:
        m.setattr(os, "fsync", fsync)
        _fault_line(*_cli(argv, capsys), f"writing {log}: free space")
    assert len(read_jsonl(log)) == 1 and log.read_text().endswith("\n")
    assert not (out / "manifest.json").exists()
    assert _cli(argv, capsys)[0] == 0
    resumed = json.loads((out / "manifest.json").read_text())
    fresh = json.loads((demo_root / "StackCube-v1" / "manifest.json").read_text())
    assert resumed["demo_hash"] == fresh["demo_hash"] and resumed["episodes"] == fresh["episodes"]
    assert not [r for r in read_jsonl(log) if r.get("crashed")]


def _train(out: Path, demos: Path) -> list:
    return ["train-base", "--task", TASK, "--data-root", demos.parent, "--out", out, "--budget", "tiny",
            "--policy.dit-preset", "tiny", "--policy.state-tokens", "2", "--no-progress"]


def test_train_base_on_a_full_disk_keeps_its_checkpoint_and_resumes_exactly(place_sphere_demos, tmp_path, capsys,
                                                                            monkeypatch):
    """The tiny budget: 40 steps, a checkpoint every 20; torch.save fails at the second (the training state)."""
    straight, faulted = tmp_path / "straight", tmp_path / "faulted"
    assert _cli(_train(straight, place_sphere_demos), capsys)[0] == 0
    real_save, saves = torch.save, []

    def save(obj, f, *a, **k):
        saves.append(f)
        if len(saves) == 2:
            raise RuntimeError(TORCH_FULL)
        return real_save(obj, f, *a, **k)

    with monkeypatch.context() as m:
        m.setattr(torch, "save", save)
        _fault_line(*_cli(_train(faulted, place_sphere_demos), capsys), f"writing {faulted / 'checkpoint'}: ")
    assert json.loads((faulted / "checkpoint" / META).read_text())["step"] == 20
    assert not [p for p in faulted.iterdir() if p.name.startswith(".")]  # no half checkpoint, no lock
    code, _ = _cli(_train(faulted, place_sphere_demos), capsys)  # the same command
    assert code == 0
    a, b = load_file(str(straight / "checkpoint" / WEIGHTS)), load_file(str(faulted / "checkpoint" / WEIGHTS))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_train_base_with_tensorboard_on_a_full_disk_is_one_line(place_sphere_demos, tmp_path, capsys, monkeypatch):
    from tensorboard.compat.tensorflow_stub.io import gfile

    def full(self, filename, *a, **k):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    run = tmp_path / "run"
    monkeypatch.setattr(gfile.LocalFileSystem, "append", full)  # the event writer thread's writes
    _fault_line(*_cli(_train(run, place_sphere_demos), capsys), f"(ENOSPC) writing {run / 'tb'}: ")
