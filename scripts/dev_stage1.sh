#!/usr/bin/env bash
# Stage I recipe options on development seeds (3,000,000 on), never the test seeds: one training seed's base with
# and without an option, both evaluated on the same 50 dev episodes, paired by seed (`scvla report` compares them).
#   bash scripts/dev_stage1.sh TASK SEED NAME [extra train-base flags]
#   e.g. bash scripts/dev_stage1.sh StackCube-v1 42 state_noise_0.1 --state-noise 0.1
set -euo pipefail
task=${1:?usage: dev_stage1.sh TASK SEED NAME [FLAGS...]}; seed=$2; name=$3; shift 3
bin=.venv/bin
dev=results/dev/stage1_${task%-v*}_s${seed}
mkdir -p "$dev"
[ -f "$dev/base.json" ] || $bin/scvla eval --checkpoint "runs/base/${task}__full__s${seed}/checkpoint" --task "$task" \
  --episodes 50 --seed 3000000 --workers 1 --no-progress --out "$dev/base.json"
out="runs/dev/stage1_${task%-v*}_s${seed}_${name}"
$bin/scvla train-base --task "$task" --budget cpu --seed "$seed" --out "$out" --no-progress "$@"
$bin/scvla eval --checkpoint "$out/checkpoint" --task "$task" --episodes 50 --seed 3000000 --workers 1 \
  --no-progress --out "$dev/${name}.json"
