"""Checkpoints: one folder = weights (safetensors) + config, normaliser and metadata (JSON)
+ optionally the training state for an exact resume. Written to a temporary folder and
renamed into place, so a crash never leaves a half checkpoint that loads."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import asdict
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from scvla.errors import ScvlaError

CHECKPOINT_FORMAT = 1
WEIGHTS, META, TRAIN_STATE = "model.safetensors", "config.json", "train_state.pt"


def save_checkpoint(folder: str | Path, model: torch.nn.Module, meta: dict, train_state: dict | None = None) -> Path:
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(tmp, 0o777 & ~mask)  # mkdtemp makes 0700
    try:
        state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
        save_file(state, str(tmp / WEIGHTS))
        (tmp / META).write_text(json.dumps(dict(meta, checkpoint_format=CHECKPOINT_FORMAT), indent=2))
        if train_state is not None:
            torch.save(train_state, tmp / TRAIN_STATE)
        old = None
        if folder.exists():
            old = folder.with_name(f".{folder.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(folder, old)
        os.replace(tmp, folder)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return folder


def read_meta(folder: str | Path) -> dict:
    folder = Path(folder)
    if not (folder / META).exists():
        old = folder.with_name(f".{folder.name}.old")
        if (old / META).exists():  # crashed between the two renames: the previous one is intact
            os.replace(old, folder)
        else:
            raise ScvlaError(f"no checkpoint at {folder} ({META} missing): pass a folder written by `scvla train-base`")
    try:
        meta = json.loads((folder / META).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise ScvlaError(f"{folder / META} is corrupt: use another checkpoint or re-train") from None
    if meta.get("checkpoint_format") != CHECKPOINT_FORMAT:
        raise ScvlaError(f"{folder} has checkpoint format {meta.get('checkpoint_format')} but this scvla reads "
                         f"{CHECKPOINT_FORMAT}: re-train it with this version")
    return meta


def load_weights(folder: str | Path, model: torch.nn.Module) -> None:
    path = Path(folder) / WEIGHTS
    try:
        state = load_file(str(path))
    except Exception as e:
        raise ScvlaError(f"{path} is missing or corrupt ({type(e).__name__}): use another checkpoint or re-train") from None
    missing, unexpected = model.load_state_dict(state, strict=False)
    bad = [k for k in state if k in model.state_dict() and state[k].shape != model.state_dict()[k].shape]
    if missing or unexpected or bad:
        raise ScvlaError(f"{path} does not match its config (missing {len(missing)}, unexpected {len(unexpected)}, "
                         f"mis-shaped {len(bad)} tensors): the checkpoint was written by other code; re-train it")


def load_train_state(folder: str | Path) -> dict | None:
    path = Path(folder) / TRAIN_STATE
    if not path.exists():
        return None
    try:
        return torch.load(path, weights_only=False)
    except Exception as e:
        raise ScvlaError(f"{path} is corrupt ({type(e).__name__}): delete it to restart training from the weights") from None


def dataclass_dict(obj) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(obj).items()}
