#!/usr/bin/env bash
# Stage II design choices on development seeds (3,000,000 on), never the test seeds:
# the base and each Stage II option evaluated on the same 50 dev episodes, paired by seed.
#   bash scripts/dev_oar.sh TASK BASE_SEED NAME [extra train-residual flags]
#   e.g. bash scripts/dev_oar.sh StackCube-v1 42 critic_executed --critic-input executed
set -euo pipefail
task=${1:?usage: dev_oar.sh TASK BASE_SEED NAME [FLAGS...]}; seed=$2; name=$3; shift 3
bin=.venv/bin
base="runs/base/${task}__full__s${seed}/checkpoint"
dev=results/dev/oar_${task%-v*}_b${seed}
mkdir -p "$dev"
# A study keeps the execution period its base row was made with (the default when it starts), so every option in
# it refines the very base it is compared with.
if [ -f "$dev/base.json" ]; then
  period=$($bin/python -c 'import json, sys; print(json.load(open(sys.argv[1]))["config"]["execute"])' "$dev/base.json")
else
  period=$($bin/python -c 'from scvla.policies.base import SPI_EXECUTE; print(SPI_EXECUTE)')
fi
[ -f "$dev/base.json" ] || $bin/scvla eval --checkpoint "$base" --task "$task" --episodes 50 --seed 3000000 \
  --execute "$period" --workers 1 --no-progress --out "$dev/base.json"
out="runs/dev/oar_${task%-v*}_b${seed}_${name}"
$bin/scvla train-residual --base "$base" --task "$task" --budget cpu --execute "$period" --out "$out" --no-progress "$@"
$bin/scvla eval --checkpoint "$out/checkpoint" --task "$task" --episodes 50 --seed 3000000 --workers 1 \
  --no-progress --out "$dev/${name}.json"
