#!/usr/bin/env bash
# A LeRobot baseline trained past the `cpu` budget, then its learning curve on development seeds
# (results/dev/preregistration_2026-12-24_s31_lerobot_plateau.md). Resumable: re-run the same command.
# `scvla reproduce --profile cpu --only baselines_plateau --tasks TASK` runs the same stages, then the chosen
# snapshot's test row (and for DP the s40 gripper rule); it adopts what this script has made.
#   bash scripts/lerobot_plateau.sh TASK diffusion|act
set -euo pipefail
task=${1:?usage: lerobot_plateau.sh TASK diffusion|act}; policy=${2:?usage: lerobot_plateau.sh TASK diffusion|act}
bin=.venv/bin
case $policy in
  diffusion) steps=24000; every=8000; short=dp ;;
  act) steps=16000; every=4000; short=act ;;
  *) echo "policy $policy: use diffusion or act" >&2; exit 2 ;;
esac
run=runs/lerobot/${task}__${short}__s42__$((steps / 1000))k  # apart from the cpu-budget run of the same seed
$bin/scvla train-lerobot --task "$task" --policy "$policy" --budget cpu --steps "$steps" --save-every 2000 \
  --out "$run" --no-progress
$bin/scvla curve --run "$run" --task "$task" --every "$every" --episodes 50 --workers 1
