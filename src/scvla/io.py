"""Atomic file writes: a crash leaves either the old file or the new one, never half of one.
A full disk (or another environment fault) while writing is one line naming the file (`on_fault`), and a
folder has one writer at a time (`single_writer`)."""

from __future__ import annotations

import fcntl
import json
import os
import tempfile
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Iterator

from scvla.errors import ScvlaError, environment_fault, is_environment_fault


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def on_fault(path: str | os.PathLike, doing: str = "writing") -> Iterator[None]:
    """An environment fault (a full disk, ...) in the block becomes one EnvironmentFault line naming `path`
    (h5py, safetensors, torch and TensorBoard raise theirs without a path, or without an OSError at all)."""
    try:
        yield
    except BaseException as e:
        if not is_environment_fault(e):
            raise
        fault = environment_fault(e, path, doing)
        if fault is e:
            raise
        raise fault from e


@contextmanager
def atomic_path(path: str | os.PathLike, keep_suffix: bool = False) -> Iterator[Path]:
    """Yield a temporary path next to `path` (ending in `path`'s suffix too with `keep_suffix`, for writers
    that pick the format from it); on success it replaces `path` in one rename. On any error the temporary
    file is removed (a later run never sees half a file), and an environment fault names `path`."""
    path = Path(path)
    with on_fault(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        suffix = ".tmp" + (path.suffix if keep_suffix else "")
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
        os.close(fd)
        tmp_path = Path(tmp)
        try:
            yield tmp_path
            with open(tmp_path, "rb+") as f:
                os.fsync(f.fileno())
            os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600; give the file normal permissions
            os.replace(tmp_path, path)
        finally:
            if tmp_path.exists():
                tmp_path.unlink()


@contextmanager
def exclusive(lock: str | os.PathLike) -> Iterator[None]:
    """Hold an exclusive advisory lock on the file `lock` (created if missing) for the `with` block.

    Two processes that make the same output (two LeRobot trainings of one task exporting its dataset, say)
    take turns instead of racing; the lock is released when the block ends or the process dies.
    """
    lock = Path(lock)
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "a") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


LOCK_FILE = ".scvla.lock"
_HELD: dict[str, int] = {}  # lock files this process holds -> nesting depth


def writer_lock_path(target: str | os.PathLike, beside: bool = False) -> Path:
    """The lock file of a folder a command writes: inside it, or (`beside`: a file, or a folder the command
    replaces whole) next to it as .<name>.scvla.lock."""
    target = Path(target)
    return target.parent / f".{target.name}{LOCK_FILE}" if beside else target / LOCK_FILE


def _missing_parents(folder: Path) -> list[Path]:
    """`folder` and its ancestors that do not exist yet, deepest first."""
    out = []
    while not folder.exists() and folder != folder.parent:
        out.append(folder)
        folder = folder.parent
    return out


def _lock_once(lock: Path) -> int | None:
    """An fd holding the flock of the file now at `lock`, or None if the file was replaced meanwhile."""
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)  # not inherited by child processes (PEP 446)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        try:  # the holder before us removes the file on release: make sure the locked file is the one there now
            same = os.path.samestat(os.fstat(fd), os.stat(lock))
        except FileNotFoundError:
            same = False
        if same:
            return fd
    except BaseException:
        os.close(fd)
        raise
    os.close(fd)
    return None


@contextmanager
def single_writer(target: str | os.PathLike, what: str, beside: bool = False) -> Iterator[None]:
    """Be the only writer of the folder (or file) `target` for the block, or fail at once with one line naming
    it and the holder's pid, touching nothing. An flock: the OS releases it when the holder dies, so a stale
    lock never blocks. Nested use in one process (a command run in-process by another) passes through. The lock
    file, and folders made for it, are removed on release (a command that fails on bad input leaves nothing)."""
    target = Path(target)
    lock = writer_lock_path(target, beside)
    key = os.path.abspath(lock)
    if key in _HELD:
        _HELD[key] += 1
        try:
            yield
        finally:
            _HELD[key] -= 1
        return
    made = _missing_parents(lock.parent)
    fd = None
    try:
        with on_fault(lock):
            lock.parent.mkdir(parents=True, exist_ok=True)
            while fd is None:
                try:
                    fd = _lock_once(lock)
                except BlockingIOError:
                    holder = lock.read_text(errors="replace").strip() if lock.exists() else ""
                    raise ScvlaError(f"{target} is being written by {holder or 'another process'}: wait for it to "
                                     "finish (or stop it), then re-run; two writers would mix their work") from None
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"pid {os.getpid()} ({what})\n".encode(), 0)
        _HELD[key] = 1
        yield
    finally:
        _HELD.pop(key, None)
        if fd is not None:
            with suppress(OSError):  # still holding it: one that opened it meanwhile re-checks (_lock_once)
                lock.unlink(missing_ok=True)
            os.close(fd)
        for folder in made:
            try:
                folder.rmdir()  # only if the command left it empty
            except OSError:
                break


def write_json_atomic(path: str | os.PathLike, obj) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n")


def write_png_atomic(fig, path: str | os.PathLike, dpi: int) -> Path:
    """Lay out the matplotlib figure `fig`, write it as a PNG at `path` (atomically) and close it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
    return Path(path)


def append_whole(f, data: bytes, sync: bool = True) -> None:
    """Append `data` to the unbuffered binary file `f` whole, or cut the file back to where it ended if a fault
    (a full disk) stops the write part-way: no half record is left for a reader to take for data."""
    end = f.seek(0, os.SEEK_END)
    try:
        view = memoryview(data)
        while view:
            view = view[f.write(view):]
        if sync:
            os.fsync(f.fileno())
    except BaseException:
        f.truncate(end)
        raise


def append_jsonl(path: str | os.PathLike, obj) -> None:
    """Append one record and flush it to disk, whole or not at all (`append_whole`); a torn last line a kill
    leaves is skipped by `read_jsonl` and ended by the next append."""
    data = (json.dumps(obj) + "\n").encode()
    with on_fault(path), open(path, "a+b", buffering=0) as f:
        if f.seek(0, os.SEEK_END) > 0:
            f.seek(-1, os.SEEK_END)
            if f.read(1) != b"\n":
                data = b"\n" + data  # end a torn line left by a crash, so this record stays whole
        append_whole(f, data)


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    path = Path(path)
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # the half-written last line of an interrupted run
    return out
