#!/usr/bin/env bash
# Stage II evaluation scale lambda_eval on development seeds: one trained residual run evaluated at several scales,
# paired by seed with its base (dev_oar.sh's base.json) -- an evaluation-time choice, no re-training.
#   bash scripts/dev_oar_scale.sh TASK BASE_SEED [SCALE ...]     (default scales: 0.01 0.02)
set -euo pipefail
task=${1:?usage: dev_oar_scale.sh TASK BASE_SEED [SCALE...]}; seed=$2; shift 2
bin=.venv/bin
base="runs/base/${task}__full__s${seed}/checkpoint"
run="runs/residual/${task}__full__b${seed}__s0/checkpoint"
dev=results/dev/oar_${task%-v*}_b${seed}
mkdir -p "$dev"
ev() { [ -f "$2" ] || $bin/scvla eval --checkpoint "$1" --task "$task" --episodes 50 --seed 3000000 --workers 1 \
  --no-progress --out "$2" "${@:3}"; }
ev "$base" "$dev/base.json"
for s in ${@:-0.01 0.02}; do ev "$run" "$dev/lam_eval_$s.json" --residual-scale "$s"; done
