#!/usr/bin/env bash
# Creates the project's virtualenv and installs scvla with its pinned dependencies.
# torch==2.13.0 (pinned in pyproject.toml) resolves to the CPU wheel on this machine's disk;
# it is installed first and alone so no resolver ever reaches for a multi-GB CUDA build.
set -euo pipefail
venv=${1:-.venv}
py=${PYTHON:-python3}
if ! "$py" -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 11) else 1)'; then
  echo "[setup] error: scvla needs Python 3.11 ($py is $("$py" --version 2>&1)); set PYTHON=python3.11" >&2
  exit 1
fi
[ -x "$venv/bin/python" ] || "$py" -m venv "$venv"
quiet() { { "$@" 2>&1; } | { grep -v "is neither a file nor a directory" || true; }; }  # this machine's pip.conf lists absent local indexes
quiet "$venv/bin/pip" install -q "torch==2.13.0"
quiet "$venv/bin/pip" install -q -e ".[test]"
"$venv/bin/python" -c "import torch, mani_skill, numpy; assert numpy.__version__ < '2', numpy.__version__; print('[setup] ok: torch', torch.__version__, '| mani_skill', mani_skill.__version__, '| numpy', numpy.__version__)"
