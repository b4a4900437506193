"""Find the isolated LeRobot venv and run one of the `lerobot_side/` scripts in it."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

from scvla.errors import ScvlaError

SIDE = Path(__file__).parent / "lerobot_side"
DEFAULT_VENV = Path(".venv-lerobot")


def lerobot_python() -> Path:
    venv = Path(os.environ.get("SCVLA_LEROBOT_VENV", DEFAULT_VENV))
    py = venv / "bin" / "python"
    if not (venv / ".lerobot-stamp").exists() or not py.exists():
        raise ScvlaError(f"the LeRobot environment {venv} is not set up: run `make lerobot-env` once "
                         "(LeRobot 0.4.4 + torch 2.9.1, about 8 GB; or point SCVLA_LEROBOT_VENV at one)")
    return py


def run_side(script: str, *args: str) -> dict:
    """Run lerobot_side/<script> in the LeRobot venv; its last stdout line is a JSON result."""
    cmd = [str(lerobot_python()), str(SIDE / script), *map(str, args)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["(no output)"]
        raise ScvlaError(f"LeRobot step {script} failed (exit {proc.returncode}): {tail[0]}")
    lines = [l for l in proc.stdout.strip().splitlines() if l.startswith("{")]
    if not lines:
        raise ScvlaError(f"LeRobot step {script} printed no result")
    return json.loads(lines[-1])
