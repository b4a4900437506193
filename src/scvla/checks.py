"""Option checks for config `__post_init__`: each failure is one `ScvlaError` that names the
option as it is typed on the command line (`--steps 0: must be >= 1`).

Path checks leave nothing behind: an output path whose name is too long, that sits under a file,
that is a file where a folder is expected (or the reverse), or whose first existing folder is not
writable (judged by trying: an empty probe file, removed at once) fails before any work is done.
"""

from __future__ import annotations

import difflib
import math
import numbers
import os
import tempfile
from pathlib import Path

from scvla.errors import ScvlaError


def _bad(option: str, value, why: str) -> ScvlaError:
    return ScvlaError(f"{option} {value!r}: {why}" if isinstance(value, str) else f"{option} {value}: {why}")


def at_least(option: str, value, lo) -> None:
    """`value >= lo` (None passes: the option was left to its default). NaN fails."""
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not value >= lo:
        raise _bad(option, value, f"must be >= {lo}")
    if isinstance(value, float) and not math.isfinite(value):
        raise _bad(option, value, "must be finite")


def positive(option: str, value) -> None:
    """A finite number > 0 (None passes)."""
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (math.isfinite(value) and value > 0):
        raise _bad(option, value, "must be a finite number > 0")


def residual_scale(option: str, value) -> None:
    """lambda, the residual scale of a = clip(a_base + lambda a_res): a finite number >= 0 (None passes: the default,
    e.g. the checkpoint's evaluation scale). The one check of lambda wherever it comes in: `scvla eval` and
    `scvla serve` --residual-scale, `train-residual --residual-scale-train / --residual-scale-eval`,
    `ResidualPolicy`, `ResidualSchedule`."""
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (math.isfinite(value) and value >= 0):
        raise _bad(option, value, "must be a finite number >= 0")


def finite(option: str, value) -> None:
    if value is not None and not math.isfinite(value):
        raise _bad(option, value, "must be finite")


def in_range(option: str, value, lo, hi, hi_open: bool = True) -> None:
    """lo <= value < hi (or <= hi with hi_open=False); None passes."""
    if value is None:
        return
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and (
        lo <= value < hi if hi_open else lo <= value <= hi)
    if not ok:
        raise _bad(option, value, f"must be in [{lo}, {hi}{')' if hi_open else ']'}")


def did_you_mean(name: str, known, n: int = 2, cutoff: float = 0.6) -> str:
    """" Did you mean 'a' or 'b'?" for the names in `known` closest to `name`, or "" if none is close."""
    close = difflib.get_close_matches(name, list(known), n=n, cutoff=cutoff)
    return f" Did you mean {' or '.join(map(repr, close))}?" if close else ""


def one_of(option: str, value, choices) -> None:
    if value is not None and value not in choices:
        raise _bad(option, value, f"use one of {', '.join(map(str, choices))}")


def _name_max(folder: Path) -> int:
    try:
        return os.pathconf(folder, "PC_NAME_MAX")
    except (OSError, ValueError):
        return 255


def _exists(path: Path) -> bool:
    try:
        return path.exists()
    except OSError:  # e.g. a name too long to look up
        return False


def output_path(option: str, path: str | os.PathLike | None, kind: str = "dir") -> None:
    """An output path (`kind` 'dir' or 'file') that can be written, judged without writing anything."""
    if path is None:
        return
    path = Path(path)
    if not str(path):
        raise _bad(option, str(path), "empty path")
    ancestor = path.absolute()
    while not _exists(ancestor) and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    limit = _name_max(ancestor if ancestor.is_dir() else ancestor.parent)
    for part in path.absolute().parts:
        if len(os.fsencode(part)) > limit:
            raise _bad(option, str(path)[:60] + "...", f"the name {part[:24]}... is {len(os.fsencode(part))} bytes "
                                                       f"long; the file system allows {limit}")
    if path.exists():
        if kind == "dir" and not path.is_dir():
            raise _bad(option, str(path), "is a file, not a folder: pass a folder path")
        if kind == "file" and path.is_dir():
            raise _bad(option, str(path), "is a folder, not a file: pass a file path")
        target = path if kind == "dir" else path.parent
        why = _not_writable(target)
        if why:
            raise _bad(option, str(path), f"cannot write into {target} ({why})")
        return
    if not ancestor.is_dir():
        raise _bad(option, str(path), f"{ancestor} is a file, not a folder")
    why = _not_writable(ancestor)
    if why:
        raise _bad(option, str(path), f"cannot create it in {ancestor} ({why})")


def _not_writable(folder: Path) -> str | None:
    """Why files cannot be created in `folder`, or None. Permission bits first, then a real try (a
    read-only mount, or root on a file system that refuses writes): an empty file, removed at once."""
    if not os.access(folder, os.W_OK | os.X_OK):
        return "read-only or not writable by you"
    try:
        fd, probe = tempfile.mkstemp(prefix=".scvla-probe-", dir=folder)
    except OSError as e:
        return e.strerror or type(e).__name__
    os.close(fd)
    os.unlink(probe)
    return None


def input_dir(option: str, path: str | os.PathLike | None, what: str = "folder") -> None:
    """An input folder that must exist."""
    if path is None:
        return
    path = Path(path)
    if not path.exists():
        raise _bad(option, str(path), f"does not exist (no such {what})")
    if not path.is_dir():
        raise _bad(option, str(path), f"is a file, not a {what}")
