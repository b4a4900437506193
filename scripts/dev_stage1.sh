#!/usr/bin/env bash
# Stage I recipe options on development seeds (3,000,000 on), never the test seeds: one training seed's base with
# and without an option, both evaluated on the same 50 dev episodes, paired by seed (`scvla report` compares them).
#   bash scripts/dev_stage1.sh TASK SEED NAME [extra train-base flags]
#   e.g. bash scripts/dev_stage1.sh StackCube-v1 42 state_noise_0.1 --state-noise 0.1
# The base is reproduce's own training of that seed (train-base's default folder at --budget cpu, trained first if
# absent).
# One study per execution period (EXECUTE=5 ... ; default SPI_EXECUTE): results/dev/stage1_<task>_s<seed>_e<period>/
# (the study made at the reference code's period 5 before the period was a choice is results/dev/stage1_<task>_s<seed>/).
# PART=base or PART=option runs one half only, so the two trainings can go side by side on two cores.
set -euo pipefail
task=${1:?usage: dev_stage1.sh TASK SEED NAME [FLAGS...]}; seed=$2; name=$3; shift 3
bin=.venv/bin
period=${EXECUTE:-$($bin/python -c 'from scvla.policies.base import SPI_EXECUTE; print(SPI_EXECUTE)')}
unset BASE_RUN BASE_LABEL  # the base is always reproduce's own
source "$(dirname "$0")/dev_base.sh"  # base_run, tag
base=$base_run
dev=results/dev/stage1_${task%-v*}_s${seed}${tag}_e${period}
mkdir -p "$dev"
part=${PART:-both}
case $part in both|base|option) ;; *) echo "PART=$part: use base, option or leave it unset" >&2; exit 2;; esac
if [ "$part" != option ] && [ ! -f "$dev/base.json" ]; then
  [ -f "$base/train_summary.json" ] || $bin/scvla train-base --task "$task" --policy.ablation full --budget cpu \
    --seed "$seed"
  $bin/scvla eval --checkpoint "$base/checkpoint" --task "$task" --episodes 50 --seed 3000000 --execute "$period" \
    --workers 1 --out "$dev/base.json"
fi
[ "$part" = base ] && exit 0
out="runs/dev/stage1_${task%-v*}_s${seed}${tag}_${name}"
$bin/scvla train-base --task "$task" --budget cpu --seed "$seed" --out "$out" "$@"
$bin/scvla eval --checkpoint "$out/checkpoint" --task "$task" --episodes 50 --seed 3000000 --execute "$period" \
  --workers 1 --out "$dev/${name}.json"
