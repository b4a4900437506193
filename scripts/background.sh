#!/usr/bin/env bash
# Start a long command in the background: its own session and process group, stdout and stderr to LOG, detached
# from the shell that started it. Stop it with `kill -- -PGID`; pause and resume it losslessly with
# `kill -STOP -- -PGID` / `kill -CONT -- -PGID`.
#   scripts/background.sh LOG CMD...         normal priority
#   LOW=1 scripts/background.sh LOG CMD...   idle priority: it runs on the CPU other jobs leave
# LOW sets the nice of the job's scheduling group, not only of its processes: with sched_autogroup (Debian's default)
# every session is its own group and `nice` orders processes only inside one, so a plain `nice -n 19` job in its own
# session still takes an equal share from a job in another. Measured: two LOW Stage I trainings beside a Table 8 run
# (`--learner async`, learner-bound) left it at 53-55 env steps/s against 55 alone, and took ~0.9 core between them.
# The same grouping halves a multi-process job: `scvla reproduce --jobs 2`'s two stages share its session, so beside
# one other background job they got one core between them (50% each, measured s34); start the other LOW=1.
set -euo pipefail
if [ $# -lt 2 ]; then
  echo "usage: [LOW=1] scripts/background.sh LOG CMD... (got $# argument(s))" >&2
  exit 2
fi
log=$1; shift
mkdir -p "$(dirname "$log")"
# shellcheck disable=SC2016  # the inner script expands its own "$@"
setsid bash -c 'if [ "${LOW:-0}" = 1 ]; then echo 19 > /proc/self/autogroup 2>/dev/null || true; exec nice -n 19 "$@"; fi
exec "$@"' background "$@" > "$log" 2>&1 < /dev/null &
echo "started process group $! -> $log"
