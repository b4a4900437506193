#!/usr/bin/env bash
# The LeRobot baseline environment, kept apart from the main .venv:
#   LeRobot 0.4.4 is the last release for Python 3.11 (0.5+ need Python >= 3.12) and pins
#   torch < 2.11 and torchvision < 0.26, while scvla pins torch 2.13.0. Here: torch 2.9.1 +
#   torchvision 0.24.1 from PyPI (a CUDA build on x86_64: several GB; it runs on the CPU too).
# Idempotent: a stamp records a finished install.
#   bash scripts/setup_lerobot_env.sh [VENV]      (default .venv-lerobot)
set -euo pipefail
venv=${1:-.venv-lerobot}
stamp="$venv/.lerobot-stamp"
[ -f "$stamp" ] && exit 0
PYTHON=${PYTHON:-python3}
t0=$(date +%s)
"$PYTHON" -m venv "$venv"
pip=("$venv/bin/python" -m pip --disable-pip-version-check -q)
log="$venv/pip.log"
install() {  # a failed install stops here with pip's last lines (the full log stays in $log)
  "${pip[@]}" install "$@" >>"$log" 2>&1 || { tail -5 "$log" >&2; echo "[lerobot-env] pip install $* failed: see $log" >&2; exit 1; }
}
install --upgrade pip
# torch / torchvision first, pinned together (LeRobot accepts them; PyPI's torchvision needs this torch)
install "torch==2.9.1" "torchvision==0.24.1"
install "lerobot==0.4.4"
# the pins must hold (never silently replaced by a resolver)
"$venv/bin/python" - <<'PY'
import importlib.metadata as md
want = {"torch": "2.9.1", "torchvision": "0.24.1", "lerobot": "0.4.4"}
got = {k: md.version(k).split("+")[0] for k in want}
assert got == want, f"[lerobot-env] installed {got}, expected {want}"
print("[lerobot-env] ok:", ", ".join(f"{k} {md.version(k)}" for k in want))
PY
echo "[lerobot-env] $(du -sh "$venv" | cut -f1) in $(( $(date +%s) - t0 )) s"
touch "$stamp"
