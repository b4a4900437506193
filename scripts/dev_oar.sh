#!/usr/bin/env bash
# Stage II design choices on development seeds (3,000,000 on), never the test seeds:
# the base and each Stage II option evaluated on the same 50 dev episodes, paired by seed.
#   bash scripts/dev_oar.sh TASK BASE_SEED NAME [extra train-residual flags]
#   e.g. bash scripts/dev_oar.sh StackCube-v1 42 critic_executed --critic-input executed
# The base is reproduce's (train-base's default folder at --budget cpu); BASE_RUN=<run folder> BASE_LABEL=<word> refines another
# (e.g. a Stage I option's run from dev_stage1.sh), kept as its own study: oar_<task>_b<seed>_<label>_e<period>/.
# One study per execution period (EXECUTE=5 ... to choose; default SPI_EXECUTE), so every option in a study refines
# the very base it is compared with: results/dev/oar_<task>_b<seed>_e<period>/ (the study made at the reference
# code's period 5 before the period was a choice is results/dev/oar_StackCube_b42/).
set -euo pipefail
task=${1:?usage: dev_oar.sh TASK BASE_SEED NAME [FLAGS...]}; seed=$2; name=$3; shift 3
bin=.venv/bin
source "$(dirname "$0")/dev_base.sh"  # base_run, tag
base="$base_run/checkpoint"
period=${EXECUTE:-$($bin/python -c 'from scvla.policies.base import SPI_EXECUTE; print(SPI_EXECUTE)')}
study=oar_${task%-v*}_b${seed}${tag}_e${period}
dev=results/dev/$study
mkdir -p "$dev"
[ -f "$dev/base.json" ] || $bin/scvla eval --checkpoint "$base" --task "$task" --episodes 50 --seed 3000000 \
  --execute "$period" --workers 1 --out "$dev/base.json"
out="runs/dev/${study}_${name}"
$bin/scvla train-residual --base "$base" --task "$task" --budget cpu --execute "$period" --out "$out" "$@"
$bin/scvla eval --checkpoint "$out/checkpoint" --task "$task" --episodes 50 --seed 3000000 --workers 1 \
  --out "$dev/${name}.json"
