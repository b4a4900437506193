#!/usr/bin/env bash
# One lane of the Table 1 / Table 3 `cpu`-budget runs: for each task, train the base policy
# with the given SPI ablation, then evaluate it on 50 episodes (seeds 1000000..1000049).
# Run two lanes side by side (one thread each), e.g.:
#   bash scripts/run_table1_cpu.sh full &  bash scripts/run_table1_cpu.sh no_both &
# Every stage resumes / skips when re-run.
set -euo pipefail
ablation=${1:?usage: run_table1_cpu.sh ABLATION [TASK...]}
shift
tasks=${*:-StackCube-v1 PlaceSphere-v1 PegInsertionSide-v1 LiftPegUpright-v1}
bin=.venv/bin
for task in $tasks; do
  $bin/scvla train-base --task "$task" --policy.ablation "$ablation" --budget cpu --no-progress
  $bin/scvla eval --checkpoint "runs/base/${task}__${ablation}__s42/checkpoint" --task "$task" \
    --episodes 50 --workers 1 --no-progress --out "results/base_cpu/${task}__${ablation}.json"
done
