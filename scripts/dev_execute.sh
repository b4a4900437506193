#!/usr/bin/env bash
# Stage I execution period (actions run from each 16-step chunk before re-planning) on development seeds,
# against the default 5, paired by seed: an evaluation-time choice, no re-training.
#   bash scripts/dev_execute.sh TASK BASE_SEED [PERIOD ...]
set -euo pipefail
task=${1:?usage: dev_execute.sh TASK BASE_SEED [PERIOD...]}; seed=$2; shift 2
bin=.venv/bin
source "$(dirname "$0")/dev_base.sh"  # base_run, tag
base="$base_run/checkpoint"
dev=results/dev/execute_${task%-v*}_b${seed}${tag}
mkdir -p "$dev"
run() { [ -f "$2" ] || $bin/scvla eval --checkpoint "$base" --task "$task" --episodes 50 --seed 3000000 \
  --execute "$1" --workers 1 --out "$2"; }
run 5 "$dev/base.json"
for k in ${@:-2 8 16}; do run "$k" "$dev/execute_$k.json"; done
