"""User-facing errors: the CLI prints their message as one line, never a traceback."""

from __future__ import annotations

import errno
import os
import re


class ScvlaError(Exception):
    """Something the user can fix: the message says what is wrong and what to do."""


class EnvironmentFault(ScvlaError):
    """The machine, not the data, failed a read or write (a full disk, a quota, a read-only or failing disk, a
    permission taken away mid-run): the command stops at once, records nothing as a failed attempt, and the
    same command re-run after the fix resumes where it stopped. `scvla` exits with EXIT_CODE."""


EXIT_CODE = 75  # EX_TEMPFAIL (sysexits.h): a temporary failure, re-running the same command is the fix

# What to do about each errno the environment, not the data, is to blame for.
ADVICE = {
    errno.ENOSPC: "free space on that disk",
    errno.EDQUOT: "free space or raise your disk quota",
    errno.EROFS: "the file system turned read-only: remount it read-write",
    errno.EIO: "the disk failed an I/O: check it (dmesg)",
    errno.EACCES: "permission was denied: fix the permissions of that path",
}
# Faults that reach us without an OSError: safetensors (Rust) says "(os error 28)", a child process's last line
# "OSError: [Errno 28] ..."; torch.save's C++ writer says "unexpected pos" or "file write failed" and gives no
# errno (a full disk, as far as it can tell).
_TEXT_ERRNO = re.compile(r"\(os error (\d+)\)|\[Errno (\d+)\]")
_TORCH_WRITE = ("unexpected pos", "file write failed")


def _chain(exc: BaseException | None):
    """`exc` and every exception behind it (__cause__ and __context__), each once."""
    seen, todo = set(), [exc]
    while todo:
        e = todo.pop(0)
        if e is None or id(e) in seen:
            continue
        seen.add(id(e))
        yield e
        todo += [e.__cause__, e.__context__]


def fault_errno(exc: BaseException | None) -> int | None:
    """The errno of the environment fault behind `exc` (0: a torch write that failed part-way), or None."""
    for e in _chain(exc):
        if isinstance(e, EnvironmentFault):
            return getattr(e, "errno", 0)
        if isinstance(e, OSError) and e.errno in ADVICE:
            return e.errno
        m = _TEXT_ERRNO.search(str(e))
        if m and int(m.group(1) or m.group(2)) in ADVICE:
            return int(m.group(1) or m.group(2))
        if isinstance(e, RuntimeError) and any(s in str(e) for s in _TORCH_WRITE):
            return 0
    return None


def is_environment_fault(exc: BaseException | None) -> bool:
    return fault_errno(exc) is not None


def _path_of(exc: BaseException) -> str | None:
    for e in _chain(exc):
        if isinstance(e, OSError) and e.filename is not None:
            return os.fsdecode(e.filename)
    return None


def environment_fault(exc: BaseException, path: str | os.PathLike | None = None,
                      doing: str = "writing") -> EnvironmentFault:
    """The one-line EnvironmentFault for `exc` (an environment fault, `is_environment_fault`), naming `path`
    (default: the path the OSError names). An EnvironmentFault already made is returned as it is."""
    for e in _chain(exc):
        if isinstance(e, EnvironmentFault):
            return e
    code = fault_errno(exc)
    where = path if path is not None else _path_of(exc)
    if code:
        what = f"{os.strerror(code)} ({errno.errorcode[code]})"
        advice = ADVICE[code]
    else:
        what = "the write stopped part-way (torch: the disk is most likely full)"
        advice = ADVICE[errno.ENOSPC]
    at = f" {doing} {os.fspath(where)}" if where is not None else ""
    fault = EnvironmentFault(f"{what}{at}: {advice}, then re-run the same command; nothing finished was lost")
    fault.errno = code
    return fault
