#!/usr/bin/env bash
# The GPU path end to end, on a machine with CUDA after `make setup` (issue 34, item 8), in about 5-8 minutes:
#   1. the shipped PlaceSphere demos (installed in seconds)
#   2. train-base --device cuda, a few hundred steps of the cpu budget's model (bf16 autocast)
#   3. eval --device cuda of that checkpoint, a few development-seed episodes (two GPU workers)
#   4. a serve round trip: serve --device cuda in the background, eval --remote against it, the server stopped
#   5. ManiSkill's GPU simulation: physx_cuda with 256 envs, env steps/s under random actions
# What it measured, the exact commands, the GPU (from torch), torch's and mani-skill's versions go to
# results/bench/gpu_check.json; logs and the run stay in a temporary folder (printed at the end).
# Without a CUDA device visible to torch it stops at once: one line, exit code 1.
#   bash scripts/gpu_check.sh        (STEPS=300 EPISODES=4 NUM_ENVS=256 SIM_STEPS=200 to change the sizes)
set -euo pipefail
cd "$(dirname "$0")/.."
bin=.venv/bin
steps=${STEPS:-300}
episodes=${EPISODES:-4}
num_envs=${NUM_ENVS:-256}
sim_steps=${SIM_STEPS:-200}
remote_episodes=$((episodes < 2 ? episodes : 2))  # the first seeds of the in-process evaluation
task=PlaceSphere-v1
out=results/bench/gpu_check.json

[ -x "$bin/scvla" ] || { echo "gpu_check: $bin/scvla is missing: run make setup first" >&2; exit 1; }
$bin/python - <<'EOF'
import sys

import torch

if not torch.cuda.is_available():
    why = (f"torch {torch.__version__} is a CPU build" if torch.version.cuda is None
           else f"torch {torch.__version__}, built for CUDA {torch.version.cuda}, sees no GPU")
    sys.exit(f"gpu_check: no CUDA device is visible to torch ({why}): run this on a GPU machine, with a CUDA build "
             "of torch in .venv")
EOF

tmp=$(mktemp -d -t scvla_gpu_check.XXXXXX)
log="$tmp/steps.jsonl"  # one line per step: name, exact command, seconds, exit code
server_pid=""
stop_server() {
  if [ -n "$server_pid" ] && kill -0 "$server_pid" 2>/dev/null; then
    kill -TERM "$server_pid"  # serve stops cleanly on SIGTERM
    wait "$server_pid" || true
  fi
  server_pid=""
}
trap stop_server EXIT

fail() { echo "gpu_check: $*" >&2; exit 1; }

# record NAME T0 RC CMD...: one line of $log (seconds since T0, from `date +%s.%N`).
record() {
  $bin/python -c 'import json, sys, time; print(json.dumps(dict(name=sys.argv[1], command=" ".join(sys.argv[4:]),
    seconds=round(time.time() - float(sys.argv[2]), 1), rc=int(sys.argv[3]))))' "$@" >>"$log"
}

# step NAME LIMIT_S CMD...: run CMD (output to $tmp/NAME.log) under a time limit; record it; stop on failure.
step() {
  local name=$1 limit=$2 t0 rc=0
  shift 2
  echo "gpu_check: $name: $*"
  t0=$(date +%s.%N)
  timeout "$limit" "$@" >"$tmp/$name.log" 2>&1 || rc=$?
  record "$name" "$t0" "$rc" "$@"
  local why="exit $rc"
  [ "$rc" != 124 ] || why="over its ${limit} s"
  [ "$rc" = 0 ] || fail "$name failed ($why): $(tail -n 1 "$tmp/$name.log"); log: $tmp/$name.log"
}

step demos 120 $bin/scvla demos --task $task --num 100 --out "$tmp/demos/$task" --no-progress
step train_base 300 $bin/scvla train-base --task $task --data-root "$tmp/demos" --budget cpu --steps "$steps" \
  --device cuda --out "$tmp/base" --no-progress
step eval_cuda 240 $bin/scvla eval --checkpoint "$tmp/base/checkpoint" --task $task --episodes "$episodes" \
  --seed 3000000 --max-episode-steps 200 --workers 2 --device cuda --out "$tmp/eval_cuda.json" --no-progress

port=$($bin/python -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
serve_cmd=($bin/scvla serve --checkpoint "$tmp/base/checkpoint" --port "$port" --device cuda)
echo "gpu_check: serve: ${serve_cmd[*]} (background)"
t0=$(date +%s.%N)
"${serve_cmd[@]}" >"$tmp/serve.log" 2>&1 &
server_pid=$!
up=0
$bin/python - "$port" "$server_pid" <<'EOF' || up=$?
import os, sys, time, urllib.request

port, pid = sys.argv[1], int(sys.argv[2])
for _ in range(240):  # up to 120 s: import, CUDA start-up, the checkpoint onto the GPU
    try:
        os.kill(pid, 0)
    except OSError:
        sys.exit(1)  # the server exited
    try:
        urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=1).read()
        sys.exit(0)
    except OSError:
        time.sleep(0.5)
sys.exit(1)
EOF
[ "$up" = 0 ] || fail "serve did not come up: $(tail -n 1 "$tmp/serve.log"); log: $tmp/serve.log"
record serve_up "$t0" 0 "${serve_cmd[@]}"  # seconds until it answered its health check
step eval_remote 180 $bin/scvla eval --remote "ws://127.0.0.1:$port" --task $task --episodes "$remote_episodes" \
  --seed 3000000 --max-episode-steps 200 --workers 1 --out "$tmp/eval_remote.json" --no-progress
stop_server
grep -q "(cuda, chunk" "$tmp/serve.log" || fail "serve did not say it ran on cuda; log: $tmp/serve.log"

step gpu_sim 240 $bin/python - "$task" "$num_envs" "$sim_steps" "$tmp/gpu_sim.json" <<'EOF'
"""ManiSkill's GPU simulation alone: env steps/s (num_envs x steps / seconds) under random actions, as ManiSkill's
own benchmark (mani_skill/examples/benchmarking/gpu_sim.py) measures it, with the robot and controller scvla uses."""
import json, sys, time

import gymnasium as gym
import mani_skill.envs  # noqa: F401  (registers the tasks)
import torch

from scvla.envs.factory import ROBOT

task, n, steps, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
errors = {}
# The GPU renderer needs NVIDIA's Vulkan driver; state observations need no renderer, but the wrist camera of
# scvla's robot may: without one, the plain panda (the same arm and controller).
for render, robot in (("cuda", ROBOT), ("none", ROBOT), ("none", "panda")):
    try:
        env = gym.make(task, num_envs=n, sim_backend="physx_cuda", render_backend=render, obs_mode="state",
                       control_mode="pd_ee_delta_pose", robot_uids=robot)
        break
    except Exception as e:  # noqa: BLE001 - recorded, then the next choice
        errors[f"{render}/{robot}"] = f"{type(e).__name__}: {e}"
else:
    sys.exit(f"gym.make({task!r}, sim_backend='physx_cuda') failed: {errors}")
with torch.inference_mode():
    env.reset(seed=0)
    shape, device = env.action_space.shape, env.unwrapped.device
    env.step(2 * torch.rand(shape, device=device) - 1)  # warm-up (GPU buffers, kernels)
    torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(2 * torch.rand(shape, device=device) - 1)
    torch.cuda.synchronize()
    seconds = time.perf_counter() - t0
env.close()
json.dump(dict(task=task, num_envs=n, steps=steps, seconds=seconds, env_steps_per_s=n * steps / seconds,
               render_backend=render, robot=robot, errors=errors, how="random actions, scripts/gpu_check.sh"),
          open(out, "w"))
print(f"{task}: {n} envs x {steps} steps in {seconds:.2f} s = {n * steps / seconds:,.0f} env steps/s")
EOF

$bin/python - "$tmp" "$out" <<'EOF'
import json, sys
from pathlib import Path

import mani_skill
import torch

from scvla.io import write_json_atomic
from scvla.provenance import code_version

tmp, out = Path(sys.argv[1]), Path(sys.argv[2])
read = lambda p: json.loads((tmp / p).read_text())  # noqa: E731
local, remote = read("eval_cuda.json"), read("eval_remote.json")
train = read("base/train_summary.json")
meta = read("base/checkpoint/config.json")
same = {e["seed"]: e for e in local["episodes"]}
result = dict(
    gpu=torch.cuda.get_device_name(0), torch=torch.__version__, torch_cuda=torch.version.cuda,
    mani_skill=mani_skill.__version__, code=code_version(),
    commands=[json.loads(line) for line in (tmp / "steps.jsonl").read_text().splitlines()],
    # seconds: the loop, its checkpoint and validations included (train_summary.json)
    train_base=dict(steps=train["steps"], seconds=train["seconds"],
                    steps_per_s=train["steps"] / max(train["seconds"], 1e-9),
                    checkpoint_device=meta.get("device"), budget="cpu", dit_preset=meta["policy"]["dit_preset"],
                    **{k: v for k, v in train.items() if k.startswith("val/")}),
    eval_cuda=dict(device=local["config"].get("device"), seconds=local["seconds"],
                   **{k: local["summary"][k] for k in ("episodes", "successes")}),
    eval_remote=dict(**{k: remote["summary"][k] for k in ("episodes", "successes")}, seconds=remote["seconds"],
                     # the same seeds in-process (both on the GPU): equal unless GPU kernels are non-deterministic
                     matches_in_process=all(same[e["seed"]][k] == e[k] for e in remote["episodes"]
                                            for k in ("success", "length"))),
    gpu_sim=read("gpu_sim.json"),
)
write_json_atomic(out, result)
print(f"gpu_check: ok on {result['gpu']}: train-base {result['train_base']['steps_per_s']:.1f} steps/s, eval "
      f"{local['summary']['successes']}/{local['summary']['episodes']}, remote matches in-process: "
      f"{result['eval_remote']['matches_in_process']}, physx_cuda {result['gpu_sim']['env_steps_per_s']:,.0f} env "
      f"steps/s at {result['gpu_sim']['num_envs']} envs -> {out}")
EOF
echo "gpu_check: logs and the run in $tmp"
