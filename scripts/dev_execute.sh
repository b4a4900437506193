#!/usr/bin/env bash
# Stage I execution period (actions run from each 16-step chunk before re-planning) on development seeds,
# against the default 5, paired by seed: an evaluation-time choice, no re-training.
#   bash scripts/dev_execute.sh TASK BASE_SEED [PERIOD ...]
set -euo pipefail
task=${1:?usage: dev_execute.sh TASK BASE_SEED [PERIOD...]}; seed=$2; shift 2
bin=.venv/bin
base_run=$($bin/python -c "from scvla.train.base import TrainBaseConfig as C; print(C(task='$task', seed=$seed).run_dir())")
tag=${base_run##*__s$seed}; tag=${tag//__/_}  # '' or e.g. _noise0.1: a base of another recipe is its own study
base="${BASE_RUN:-$base_run}/checkpoint"
[ -n "${BASE_LABEL:-}" ] && tag=""  # a study of another base run (BASE_RUN) is named by its label alone
if [ -n "${BASE_RUN:-}" ] && [ -z "${BASE_LABEL:-}" ]; then echo "BASE_RUN needs a BASE_LABEL to name its study" >&2; exit 2; fi
dev=results/dev/execute_${task%-v*}_b${seed}${tag}${BASE_LABEL:+_$BASE_LABEL}
mkdir -p "$dev"
run() { [ -f "$2" ] || $bin/scvla eval --checkpoint "$base" --task "$task" --episodes 50 --seed 3000000 \
  --execute "$1" --workers 1 --no-progress --out "$2"; }
run 5 "$dev/base.json"
for k in ${@:-2 8 16}; do run "$k" "$dev/execute_$k.json"; done
