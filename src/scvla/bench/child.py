"""Run one measurement in a fresh Python process and read its result back: what each benchmark that must not share
a process with its own earlier runs (imports, thread pools, a started forkserver) does.

The child prints one line `RESULT {json}` (`print_result`); `child_result` returns that JSON, or stops with one
line naming the child's own last error line and exit code."""

from __future__ import annotations

import json
import subprocess
import sys

from scvla.errors import ScvlaError

PREFIX = "RESULT "


def print_result(value: object) -> None:
    """In the child: hand `value` (JSON-serialisable) back to the parent."""
    print(PREFIX + json.dumps(value), flush=True)


def child_result(code: str, *args: str, env: dict | None = None, what: str = "child process") -> object:
    """Run `python -c code *args` (with `env`) and return the JSON of its RESULT line."""
    res = subprocess.run([sys.executable, "-c", code, *args], env=env, capture_output=True, text=True)
    lines = [line for line in res.stdout.splitlines() if line.startswith(PREFIX)]
    if res.returncode != 0 or not lines:
        tail = res.stderr.strip().splitlines()[-1:] or ["(no error output)"]
        raise ScvlaError(f"{what} failed (exit code {res.returncode}): {tail[0]}")
    return json.loads(lines[0][len(PREFIX):])


__all__ = ["PREFIX", "child_result", "print_result"]
