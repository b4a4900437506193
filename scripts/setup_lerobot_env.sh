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
"${pip[@]}" install --upgrade pip 2>&1 | grep -v "is ignored" || true
# torch / torchvision first, pinned together (LeRobot accepts them; PyPI's torchvision needs this torch)
"${pip[@]}" install "torch==2.9.1" "torchvision==0.24.1" 2>&1 | grep -v "is ignored" || true
"${pip[@]}" install "lerobot==0.4.4" 2>&1 | grep -v "is ignored" || true
"$venv/bin/python" -c "import torch, torchvision, lerobot; print('[lerobot-env] ok: torch', torch.__version__, '| torchvision', torchvision.__version__, '| lerobot', lerobot.__version__ if hasattr(lerobot, '__version__') else '0.4.4')"
echo "[lerobot-env] $(du -sh "$venv" | cut -f1) in $(( $(date +%s) - t0 )) s"
touch "$stamp"
