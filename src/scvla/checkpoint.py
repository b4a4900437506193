"""Checkpoints: one folder = weights (safetensors) + config, normaliser and metadata (JSON)
+ optionally the training state for an exact resume. Written to a temporary folder and
renamed into place, so a crash never leaves a half checkpoint that loads."""

from __future__ import annotations

import copy
import hashlib
import json
import os
import re
import shutil
import tempfile
from dataclasses import asdict
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from scvla.errors import ScvlaError
from scvla.io import on_fault

CHECKPOINT_FORMAT = 1
WEIGHTS, META, TRAIN_STATE = "model.safetensors", "config.json", "train_state.pt"


TMP_INFIX = ".tmp-"  # temporary folders: .<name>.tmp-XXXX (older versions: .<name>.XXXXXXXX)


def _old(folder: Path) -> Path:
    return folder.with_name(f".{folder.name}.old")


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_tree(root: Path) -> None:
    """Every file and folder under `root` on disk before it is renamed into place."""
    for dirpath, _, files in os.walk(root):
        for name in files:
            with open(Path(dirpath) / name, "rb") as f:
                os.fsync(f.fileno())
        _fsync_dir(Path(dirpath))


def remove_stale_temps(folder: str | Path) -> list[Path]:
    """Delete the temporary folders a killed write left next to `folder` (never `folder` or its .old)."""
    folder = Path(folder)
    pattern = re.compile(rf"^\.{re.escape(folder.name)}\.({re.escape(TMP_INFIX[1:])}.*|[a-z0-9_]{{8}})$")
    removed = []
    if folder.parent.is_dir():
        for p in folder.parent.iterdir():
            if pattern.match(p.name) and p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
                removed.append(p)
    return removed


def recover_checkpoint(folder: str | Path) -> bool:
    """A crash between the two renames of a save leaves only .<name>.old: put it back. True if it did."""
    folder = Path(folder)
    old = _old(folder)
    if not folder.exists() and (old / META).exists():
        os.replace(old, folder)
        _fsync_dir(folder.parent)
        return True
    return False


def checkpoint_exists(folder: str | Path) -> bool:
    """Whether `folder` holds a checkpoint, after cleaning what a crash left (temp folders, a lone .old)."""
    folder = Path(folder)
    remove_stale_temps(folder)
    recover_checkpoint(folder)
    return (folder / META).exists()


def new_temp_folder(folder: Path) -> Path:
    """An empty temporary folder next to `folder` (normal permissions), for `commit_folder`."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(folder)
    recover_checkpoint(folder)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}{TMP_INFIX}", dir=folder.parent))
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(tmp, 0o777 & ~mask)  # mkdtemp makes 0700
    return tmp


def commit_folder(tmp: Path, folder: Path) -> None:
    """Replace `folder` with the complete `tmp`: fsync, then two renames. A crash at any point leaves
    the previous checkpoint loadable (as `folder`, or as .<name>.old, which `recover_checkpoint` restores)."""
    _fsync_tree(tmp)
    old = _old(folder)
    if folder.exists():
        shutil.rmtree(old, ignore_errors=True)
        os.replace(folder, old)
    os.replace(tmp, folder)
    _fsync_dir(folder.parent)
    shutil.rmtree(old, ignore_errors=True)  # the new one is in place (and on disk): the old one is no longer needed


def cpu_tensors(tree):
    """`tree` (dicts, lists, tuples) with every tensor on the CPU: a CUDA run's optimiser and network states, so
    its checkpoint loads on any machine. CPU tensors are kept as they are (`Tensor.cpu` returns them itself)."""
    if isinstance(tree, torch.Tensor):
        return tree.cpu()
    if isinstance(tree, dict):
        out = copy.copy(tree)  # keeps the type and attributes (a module state_dict's _metadata)
        out.update((k, cpu_tensors(v)) for k, v in tree.items())
        return out
    if type(tree) in (list, tuple):
        return type(tree)(cpu_tensors(v) for v in tree)
    return tree


def save_checkpoint(folder: str | Path, model: torch.nn.Module, meta: dict, train_state: dict | None = None) -> Path:
    """Weights, config.json and the training state (optimiser, generators, a replay buffer) as one folder, every
    tensor on the CPU, committed whole: a fault (a full disk: safetensors, torch.save and json each fail their own
    way) leaves the previous checkpoint in place, removes the partial one, and is one line naming `folder`."""
    folder = Path(folder)
    with on_fault(folder):
        tmp = new_temp_folder(folder)
        try:
            state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
            save_file(state, str(tmp / WEIGHTS))
            (tmp / META).write_text(json.dumps(dict(meta, checkpoint_format=CHECKPOINT_FORMAT), indent=2))
            if train_state is not None:
                torch.save(cpu_tensors(train_state), tmp / TRAIN_STATE)
            commit_folder(tmp, folder)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return folder


def read_meta(folder: str | Path) -> dict:
    folder = Path(folder)
    if not (folder / META).exists() and not recover_checkpoint(folder):
        raise ScvlaError(f"no checkpoint at {folder} ({META} missing): pass a folder written by `scvla train-base`")
    try:
        meta = json.loads((folder / META).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise ScvlaError(f"{folder / META} is corrupt: use another checkpoint or re-train") from None
    if not isinstance(meta, dict):
        raise ScvlaError(f"{folder / META} holds a JSON {type(meta).__name__}, not an object: it was not written "
                         "by scvla; use another checkpoint or re-train")
    if meta.get("checkpoint_format") != CHECKPOINT_FORMAT:
        raise ScvlaError(f"{folder} has checkpoint format {meta.get('checkpoint_format')} but this scvla reads "
                         f"{CHECKPOINT_FORMAT}: re-train it with this version")
    return meta


def require(folder: str | Path, meta: dict, **fields: type) -> None:
    """Each named entry of a checkpoint's config.json is present and of the given type, or one clear error."""
    path = Path(folder) / META
    for key, typ in fields.items():
        if key not in meta:
            raise ScvlaError(f"{path} has no {key!r} entry: the checkpoint is incomplete or was written by other "
                             "code; use another checkpoint or re-train")
        ok = isinstance(meta[key], typ) and not (typ is int and isinstance(meta[key], bool))
        if not ok:
            raise ScvlaError(f"{path}: {key!r} is a {type(meta[key]).__name__}, not a {typ.__name__}: the file was "
                             "edited or written by other code; use another checkpoint or re-train")


def weights_hash(folder: str | Path) -> str | None:
    """Content hash of a checkpoint's weights ("sha256:<16 hex>", as demo hashes), None without a weights file.
    Results record it, so a Stage II run is paired only with evaluations of the very base weights it refined
    (a base re-trained on another machine keeps its folder name but may not keep its weights)."""
    path = Path(folder) / WEIGHTS
    if not path.is_file():
        return None
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return "sha256:" + h.hexdigest()[:16]


def weights_shapes(path: Path) -> dict[str, tuple[int, ...]]:
    """Tensor name -> shape, from a safetensors file's header alone (no tensor is read)."""
    with open(path, "rb") as f:
        n = int.from_bytes(f.read(8), "little")
        if not 2 <= n <= 100_000_000:
            raise ValueError(f"header length {n}")
        header = json.loads(f.read(n))
    return {k: tuple(v["shape"]) for k, v in header.items() if k != "__metadata__"}


def load_weights(folder: str | Path, model: torch.nn.Module) -> None:
    """Load `model`'s weights, after checking every name and shape in the file against the model built from
    the checkpoint's config.json (a mismatch is one line, not a `size mismatch` traceback)."""
    path = Path(folder) / WEIGHTS
    try:
        shapes = weights_shapes(path)
    except (OSError, ValueError, UnicodeDecodeError, KeyError, TypeError, AttributeError) as e:
        raise ScvlaError(f"{path} is missing or corrupt ({type(e).__name__}): use another checkpoint or re-train") from None
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    missing = [k for k in expected if k not in shapes]
    unexpected = [k for k in shapes if k not in expected]
    bad = [k for k in expected if k in shapes and shapes[k] != expected[k]]
    if missing or unexpected or bad:
        example = (f"e.g. {bad[0]} is {list(shapes[bad[0]])} in the file but {list(expected[bad[0]])} by the config"
                   if bad else f"e.g. {(missing or unexpected)[0]} is {'missing' if missing else 'unexpected'}")
        raise ScvlaError(f"{path} does not match {Path(folder) / META} (missing {len(missing)}, unexpected "
                         f"{len(unexpected)}, mis-shaped {len(bad)} tensors; {example}): the config was edited or "
                         "the weights come from other code; use another checkpoint or re-train")
    try:
        state = load_file(str(path))
    except Exception as e:  # safetensors raises its own error types for a torn file
        raise ScvlaError(f"{path} is missing or corrupt ({type(e).__name__}): use another checkpoint or re-train") from None
    model.load_state_dict(state, strict=True)


def load_train_state(folder: str | Path) -> dict | None:
    path = Path(folder) / TRAIN_STATE
    if not path.exists():
        return None
    try:
        return torch.load(path, weights_only=False)
    except Exception as e:
        raise ScvlaError(f"{path} is corrupt ({type(e).__name__}): this run cannot be resumed; delete "
                         f"{Path(folder).parent} (or choose another --out) to train from scratch") from None


def dataclass_dict(obj) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(obj).items()}


def with_defaults(recorded: dict, defaults: dict) -> dict:
    """A recorded config with every entry it lacks (an option added after it was written) at its default,
    nested dicts too: what a run made before the option existed ran with (resume identity checks)."""
    return {**defaults, **{k: with_defaults(v, defaults[k]) if isinstance(v, dict) and isinstance(defaults.get(k), dict)
                           else v for k, v in recorded.items()}}
