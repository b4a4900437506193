"""Where a result came from: package version and git commit (with a dirty flag)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import scvla


def code_version() -> dict:
    root = Path(scvla.__file__).resolve().parents[2]
    out = {"scvla": scvla.__version__, "commit": None, "dirty": None}
    try:
        out["commit"] = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                       timeout=5, check=True).stdout.strip()
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                                capture_output=True, text=True, timeout=5, check=True).stdout
        out["dirty"] = bool(status.strip())
    except Exception:
        pass
    return out
