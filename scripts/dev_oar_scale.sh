#!/usr/bin/env bash
# Stage II evaluation scale lambda_eval on development seeds: one run of dev_oar.sh evaluated at other scales,
# paired by seed with its study's base.json -- an evaluation-time choice, no re-training.
#   bash scripts/dev_oar_scale.sh TASK BASE_SEED NAME [SCALE ...]     (default scales: 0.01 0.02)
# BASE_LABEL and EXECUTE name the study as in dev_oar.sh.
set -euo pipefail
task=${1:?usage: dev_oar_scale.sh TASK BASE_SEED NAME [SCALE...]}; seed=$2; name=$3; shift 3
bin=.venv/bin
period=${EXECUTE:-$($bin/python -c 'from scvla.policies.base import SPI_EXECUTE; print(SPI_EXECUTE)')}
source "$(dirname "$0")/dev_base.sh"  # tag (the study name, as dev_oar.sh names it)
study=oar_${task%-v*}_b${seed}${tag}_e${period}
run="runs/dev/${study}_${name}/checkpoint"
dev=results/dev/$study
[ -f "$dev/base.json" ] || { echo "$dev/base.json is missing: run scripts/dev_oar.sh for this study first" >&2; exit 2; }
[ -d "$run" ] || { echo "$run is missing: run scripts/dev_oar.sh $task $seed $name first" >&2; exit 2; }
for s in ${@:-0.01 0.02}; do
  [ -f "$dev/${name}_lam_eval_$s.json" ] || $bin/scvla eval --checkpoint "$run" --task "$task" --episodes 50 \
    --seed 3000000 --workers 1 --out "$dev/${name}_lam_eval_$s.json" --residual-scale "$s"
done
