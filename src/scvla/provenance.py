"""Where a result came from: package version and git commit (with a dirty flag)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import scvla


def code_version() -> dict:
    root = Path(scvla.__file__).resolve().parents[2]
    out = {"scvla": scvla.__version__, "commit": None, "dirty": None}
    try:
        out["commit"] = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                       timeout=5, check=True).stdout.strip()
        # Only the code counts: results and docs written while a run goes on do not make its code "dirty".
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", "src", "pyproject.toml"],
                                cwd=root, capture_output=True, text=True, timeout=5, check=True).stdout
        out["dirty"] = bool(status.strip())
    except Exception:
        pass
    return out


def portable_path(path: str | Path | None) -> str | None:
    """A path as results may record it: relative to the working directory, never this machine's absolute path."""
    if path is None:
        return None
    p = Path(path)
    return os.path.relpath(p) if p.is_absolute() else str(p)

