#!/usr/bin/env bash
# Stage II at the `cpu` budget on top of a finished Stage I run, then 50 evaluation episodes.
#   bash scripts/run_oar_cpu.sh StackCube-v1 [extra train-residual flags, e.g. --eta constant]
set -euo pipefail
task=${1:?usage: run_oar_cpu.sh TASK [FLAGS...]}
shift
variant=${OAR_VARIANT:-full}
bin=.venv/bin
out="runs/residual/${task}__${variant}__s0"
$bin/scvla train-residual --base "runs/base/${task}__full__s42/checkpoint" --task "$task" --budget cpu \
  --out "$out" --no-progress "$@"
$bin/scvla eval --checkpoint "$out/checkpoint" --task "$task" --episodes 50 --workers 1 --no-progress \
  --out "results/oar_cpu/${task}__${variant}.json"
