#!/usr/bin/env bash
# An execution-time option of a Stage I base on development seeds (3,000,000 on), paired by seed with the same
# base executing 5 of 16 (the reference code's period) -- no re-training. Results go beside dev_execute.sh's, so `scvla report` pairs them.
# EXECUTE=8 (today's SPI_EXECUTE) compares at that period instead, both base and option: results/dev/execute_<task>_b<seed>_e8/.
#   bash scripts/dev_eval.sh TASK BASE_SEED NAME [scvla eval flags]
#   e.g. bash scripts/dev_eval.sh StackCube-v1 42 gripper_binary --gripper binary
#        EXECUTE=8 bash scripts/dev_eval.sh StackCube-v1 42 gripper_latch --gripper latch
#        EXECUTE=8 bash scripts/dev_eval.sh StackCube-v1 42 flow_noise_0.5 --flow-noise 0.5
set -euo pipefail
task=${1:?usage: dev_eval.sh TASK BASE_SEED NAME [FLAGS...]}; seed=$2; name=$3; shift 3
bin=.venv/bin
source "$(dirname "$0")/dev_base.sh"  # base_run, tag
base="$base_run/checkpoint"
period=${EXECUTE:-5}
suffix=""; [ "$period" = 5 ] || suffix=_e$period  # the period-5 studies keep their folders
dev=results/dev/execute_${task%-v*}_b${seed}${tag}${suffix}
mkdir -p "$dev"
ev() { out=$1; shift; [ -f "$out" ] || $bin/scvla eval --checkpoint "$base" --task "$task" --episodes 50 \
  --seed 3000000 --workers 1 --out "$out" "$@"; }
ev "$dev/base.json" --execute "$period"
if [ -n "${EXECUTE:-}" ]; then ev "$dev/${name}.json" --execute "$period" "$@"; else ev "$dev/${name}.json" "$@"; fi
