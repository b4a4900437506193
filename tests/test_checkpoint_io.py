"""Checkpoint folders on disk: crash leftovers cleaned, .checkpoint.old recovered, mismatches caught before loading."""

from __future__ import annotations

import json
import os

import pytest
import torch

from scvla.checkpoint import (META, TRAIN_STATE, WEIGHTS, checkpoint_exists, load_train_state, load_weights, weights_hash,
                              read_meta, save_checkpoint)
from scvla.errors import ScvlaError

pytestmark = pytest.mark.unit


def _model(width: int = 4) -> torch.nn.Module:
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(3, width), torch.nn.Linear(width, 2))


def test_save_replaces_and_cleans_what_a_crash_left(tmp_path):
    ckpt = tmp_path / "checkpoint"
    torn = [tmp_path / ".checkpoint.tmp-dead01", tmp_path / ".checkpoint.x7k2m9q0"]
    for t in torn:  # a killed write of either naming, half a weights file inside
        t.mkdir()
        (t / WEIGHTS).write_bytes(b"\x00" * 100)
    keep = tmp_path / ".checkpoint.json"  # not ours: never touched
    keep.write_text("{}")
    save_checkpoint(ckpt, _model(), dict(step=1), dict(step=1))
    assert not any(t.exists() for t in torn) and keep.exists()
    save_checkpoint(ckpt, _model(), dict(step=2), dict(step=2))
    assert read_meta(ckpt)["step"] == 2 and load_train_state(ckpt) == dict(step=2)
    assert sorted(p.name for p in tmp_path.iterdir()) == [".checkpoint.json", "checkpoint"]
    assert oct(ckpt.stat().st_mode & 0o777) != oct(0o700)  # not mkdtemp's private mode


def test_a_lone_old_checkpoint_is_recovered_not_deleted(tmp_path):
    ckpt = tmp_path / "checkpoint"
    save_checkpoint(ckpt, _model(), dict(step=20), dict(step=20))
    os.replace(ckpt, tmp_path / ".checkpoint.old")  # killed between the two renames of the next save
    (tmp_path / ".checkpoint.tmp-abc").mkdir()
    assert checkpoint_exists(ckpt)  # what train-base / train-residual ask before deciding to resume
    assert read_meta(ckpt)["step"] == 20 and load_train_state(ckpt) == dict(step=20)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint"]
    os.replace(ckpt, tmp_path / ".checkpoint.old")
    assert read_meta(ckpt)["step"] == 20  # a reader (eval) recovers it too
    assert not checkpoint_exists(tmp_path / "other")


def test_weights_checked_against_the_model_before_loading(tmp_path):
    ckpt = tmp_path / "checkpoint"
    save_checkpoint(ckpt, _model(width=4), dict(step=1))
    with pytest.raises(ScvlaError, match=r"mis-shaped 3 tensors; e\.g\. 0\.weight is \[4, 3\] in the file but \[8, 3\]"):
        load_weights(ckpt, _model(width=8))
    with pytest.raises(ScvlaError, match="missing 2, unexpected 0"):
        load_weights(ckpt, torch.nn.Sequential(*_model(), torch.nn.Linear(2, 2)))
    m = _model(width=4)
    torch.nn.init.zeros_(m[0].weight)
    load_weights(ckpt, m)
    torch.testing.assert_close(m[0].weight, _model()[0].weight)
    (ckpt / WEIGHTS).write_bytes((ckpt / WEIGHTS).read_bytes()[:50])  # torn
    with pytest.raises(ScvlaError, match="missing or corrupt"):
        load_weights(ckpt, m)


def test_bad_meta_and_train_state_are_one_clear_error(tmp_path):
    ckpt = tmp_path / "run" / "checkpoint"
    save_checkpoint(ckpt, _model(), dict(step=1), dict(step=1))
    (ckpt / TRAIN_STATE).write_bytes(b"not a torch file")
    with pytest.raises(ScvlaError, match=f"cannot be resumed; delete {tmp_path / 'run'}"):
        load_train_state(ckpt)
    (ckpt / META).write_text(json.dumps([1, 2]))
    with pytest.raises(ScvlaError, match="JSON list, not an object"):
        read_meta(ckpt)


def test_weights_hash_names_the_weights_not_the_folder(tmp_path):
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 2)
    a = save_checkpoint(tmp_path / "a", model, {"kind": "x"})
    b = save_checkpoint(tmp_path / "b", model, {"kind": "y"})  # same weights, other folder and config
    h = weights_hash(a)
    assert h.startswith("sha256:") and len(h) == len("sha256:") + 16 and weights_hash(b) == h
    with torch.no_grad():
        model.weight[0, 0] += 1e-6
    assert weights_hash(save_checkpoint(tmp_path / "a", model, {"kind": "x"})) != h  # one weight moved
    assert weights_hash(tmp_path / "none") is None
