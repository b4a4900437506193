#!/usr/bin/env bash
# Keep the machine's cores busy with a list of long commands: start the next line of QUEUEFILE (run with bash -c,
# its own session and process group, output to LOGDIR/q_<epoch>.log) whenever fewer than SLOTS heavy jobs run.
#   setsid nohup bash scripts/queue.sh QUEUEFILE [SLOTS] > queue.log 2>&1 &
# A heavy job is a training, an evaluation, a curve or a demo planner (HEAVY, a pgrep -f pattern over the python
# processes; a planner or evaluation with --workers N counts once), whoever started it. The file is read afresh
# for each line, by its number, so lines can be added, or lines not yet started edited, while the queue runs (an
# editor that replaces the file is fine). Blank lines and lines starting with # are skipped. Each started line is
# echoed with the time; a killed queue leaves its jobs running, and a new queue on the same file starts again at
# line 1 (remove or comment out what has run).
set -euo pipefail
qf=${1:?usage: queue.sh QUEUEFILE [SLOTS]}; slots=${2:-2}
logs=${LOGDIR:-/tmp/logs}
# the python processes only: a queued `bash -c "... scvla eval ..."` line names the command too
heavy_pattern=${HEAVY:-'python[^ ]* (-m )?[^ ]*scvla(\.cli)? (train-base|train-residual|eval|curve|demos) |python[^ ]* [^ ]*lerobot_side/train\.py'}
mkdir -p "$logs"
heavy() { pgrep -fc "$heavy_pattern" || true; }
n=0
while true; do
  n=$((n + 1))
  total=$(awk 'END { print NR }' "$qf")  # a last line without its newline counts too
  if [ "$n" -gt "$total" ]; then
    echo "$(date -u +%H:%M) queue empty after line $total"
    exit 0
  fi
  line=$(sed -n "${n}p" "$qf")
  case "$line" in ''|'#'*) continue ;; esac
  while [ "$(heavy)" -ge "$slots" ]; do sleep 60; done
  echo "$(date -u +%H:%M) line $n: $line"
  setsid bash -c "$line" > "$logs/q_$(date +%s).log" 2>&1 < /dev/null &
  sleep "${PAUSE:-120}"  # let it start its heavy process before counting again
done
