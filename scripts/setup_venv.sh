#!/usr/bin/env bash
# Creates the project's virtualenv and installs scvla with its pinned dependencies.
# The installer is uv (from PyPI, into the venv): it resolves the same versions as pip but installs the ~100 wheels
# in ~25 s where pip takes ~2 min, which is most of a clean clone's `make test` set-up.
# torch==2.13.0 (pinned in pyproject.toml) is installed first and alone, from pip's configured find-links where
# there are any (this machine: the CPU wheel on its disk; uv does not read pip.conf), so no resolver ever reaches
# for a multi-GB CUDA build.
set -euo pipefail
venv=${1:-.venv}
py=${PYTHON:-python3}
if ! "$py" -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 11) else 1)'; then
  echo "[setup] error: scvla needs Python 3.11 ($py is $("$py" --version 2>&1)); set PYTHON=python3.11" >&2
  exit 1
fi
[ -x "$venv/bin/python" ] || "$py" -m venv "$venv"
quiet() { { "$@" 2>&1; } | { grep -v "is neither a file nor a directory" || true; }; }  # this machine's pip.conf lists absent local indexes
# uv pinned: the installer's resolution and its flags are part of what the set-up promises.
quiet "$venv/bin/pip" install -q --disable-pip-version-check "uv==0.13.15"
links=()
for dir in $("$venv/bin/pip" config get global.find-links 2>/dev/null || true); do
  [ -d "$dir" ] && links+=(--find-links "$dir")
done
uv() { "$venv/bin/uv" pip "$1" -q --python "$venv/bin/python" "${@:2}"; }
uv install ${links[@]+"${links[@]}"} "torch==2.13.0"
uv install -e ".[test]"
"$venv/bin/python" -c "import torch, mani_skill, numpy; assert numpy.__version__ < '2', numpy.__version__; print('[setup] ok: torch', torch.__version__, '| mani_skill', mani_skill.__version__, '| numpy', numpy.__version__)"
