#!/usr/bin/env bash
# An execution-time option of a Stage I base on development seeds (3,000,000 on), paired by seed with the same
# base executing 5 of 16 (the reference code's period) -- no re-training. Results go beside dev_execute.sh's, so `scvla report` pairs them.
#   bash scripts/dev_eval.sh TASK BASE_SEED NAME [scvla eval flags]
#   e.g. bash scripts/dev_eval.sh StackCube-v1 42 gripper_binary --gripper binary
set -euo pipefail
task=${1:?usage: dev_eval.sh TASK BASE_SEED NAME [FLAGS...]}; seed=$2; name=$3; shift 3
bin=.venv/bin
base_run=$($bin/python -c "from scvla.train.base import TrainBaseConfig as C; print(C(task='$task', seed=$seed).run_dir())")
tag=${base_run##*__s$seed}; tag=${tag//__/_}  # '' or e.g. _noise0.1: a base of another recipe is its own study
base="${BASE_RUN:-$base_run}/checkpoint"
[ -n "${BASE_LABEL:-}" ] && tag=""  # a study of another base run (BASE_RUN) is named by its label alone
if [ -n "${BASE_RUN:-}" ] && [ -z "${BASE_LABEL:-}" ]; then echo "BASE_RUN needs a BASE_LABEL to name its study" >&2; exit 2; fi
dev=results/dev/execute_${task%-v*}_b${seed}${tag}${BASE_LABEL:+_$BASE_LABEL}
mkdir -p "$dev"
ev() { out=$1; shift; [ -f "$out" ] || $bin/scvla eval --checkpoint "$base" --task "$task" --episodes 50 \
  --seed 3000000 --workers 1 --no-progress --out "$out" "$@"; }
ev "$dev/base.json" --execute 5
ev "$dev/${name}.json" "$@"
