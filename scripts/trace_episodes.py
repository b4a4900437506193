"""How failing episodes unfold, step by step: when each task milestone starts and stops holding, when the executed
gripper command turns (open <-> closed), and whether the arm is still moving at the end.

`scvla eval` records whether each milestone was reached and whether it holds at the last step; this replays chosen
episodes (by default the failures of an evaluation JSON, under the same checkpoint, execution period, gripper mode and
flow noise) and probes every milestone at every step, so a failure reads as a story: "grasped at 46, released at
104 off the green cube, idle from 300". Each episode is a pure function of its seed, so the replay is the episode
the evaluation ran (the script checks its success and length against the record).

    .venv/bin/python scripts/trace_episodes.py --eval results/dev/<...>.json [--out trace.json] [--limit 10]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from scvla.envs.factory import EnvConfig, ScvlaEnv, _np  # _np: ManiSkill values as numpy
from scvla.envs.milestones import milestones_for
from scvla.eval.factory import PolicySpec, build_policy
from scvla.io import write_json_atomic
from scvla.provenance import code_version, portable_path
from scvla.policies.base import ChunkExecutor

IDLE_WINDOW = 100  # steps: "idle at the end" = the TCP moved under IDLE_CM over the episode's last IDLE_WINDOW steps
IDLE_CM = 1.0
GRIP_TURN = 0.5
# Where a release lands: the horizontal distance between the held object and its target at each "gripper open"
# (StackCube: the red cube's centre from the green one's; a 4 cm cube tips off beyond ~2 cm).
RELEASE_PAIR = {"StackCube-v1": ("cubeA", "cubeB")}


def objects(unwrapped) -> dict[str, list[float]]:
    """Where the scene's movable objects are (ManiSkill's dynamic actors: StackCube's two cubes, the peg), in m."""
    return {name: np.round(_np(a.pose.p).reshape(-1)[:3], 4).tolist() for name, a in unwrapped.scene.actors.items()
            if getattr(a, "px_body_type", None) == "dynamic"}


def trace(env: ScvlaEnv, policy, seed: int, execute: int) -> dict:
    """One episode, replayed; its events in order and how it ended."""
    ex = ChunkExecutor(policy, execute=execute)
    ex.reset()
    ex.reseed(seed)
    obs, info = env.reset_fresh(seed)  # as `scvla eval` resets: a pure function of the seed
    unwrapped = env.env.unwrapped
    milestones = milestones_for(env.cfg.task, info)
    holds = {m.name: bool(m.probe(unwrapped, info)) for m in milestones}
    events, tcp, grip_sign, success, length = [], [obs["tcp_pose"][:3].copy()], None, False, env.cfg.episode_limit
    for t in range(env.cfg.episode_limit):
        step = ex.act([obs])
        cmd = float(step.actions[0][-1])  # a turn counts once the command passes +-GRIP_TURN (near 0 it flickers)
        sign = grip_sign if abs(cmd) < GRIP_TURN else ("open" if cmd > 0 else "close")
        if sign != grip_sign and grip_sign is not None:
            ev = dict(step=t, event=f"gripper {sign}", at_replan=bool(step.planned[0]),
                      tcp=np.round(obs["tcp_pose"][:3], 3).tolist(), objects=objects(unwrapped))
            pair = RELEASE_PAIR.get(env.cfg.task)
            if pair and sign == "open":
                a, b = (np.asarray(ev["objects"][k]) for k in pair)
                ev["xy_off_cm"] = round(float(np.linalg.norm((a - b)[:2]) * 100), 2)
            events.append(ev)
        grip_sign = sign
        obs, _, _, truncated, info = env.step(step.actions[0])
        tcp.append(obs["tcp_pose"][:3].copy())
        for m in milestones:
            now = bool(m.probe(unwrapped, info))
            if now != holds[m.name]:
                events.append(dict(step=t + 1, event=f"{m.name} {'on' if now else 'off'}",
                                   tcp=np.round(obs["tcp_pose"][:3], 3).tolist(), objects=objects(unwrapped)))
                holds[m.name] = now
        if info["success"]:
            success, length = True, t + 1
            break
        if truncated:
            break
    tail = np.asarray(tcp[-IDLE_WINDOW - 1:], dtype=np.float64)
    moved_cm = float(np.linalg.norm(np.diff(tail, axis=0), axis=1).sum() * 100)
    grasps = sum(e["event"] == "grasped on" for e in events)  # 2+: the object was let go of (or lost) and taken again
    return dict(seed=seed, success=success, length=length, events=events, at_end=holds, grasps=grasps,
                objects_at_end=objects(unwrapped), tcp_moved_last_cm=round(moved_cm, 2), idle_at_end=moved_cm < IDLE_CM)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--eval", type=Path, required=True, help="an `scvla eval` result JSON (SPI checkpoint)")
    ap.add_argument("--seeds", type=int, nargs="*", help="episodes to replay (default: the evaluation's failures)")
    ap.add_argument("--limit", type=int, default=None, help="replay at most this many")
    ap.add_argument("--out", type=Path, default=None, help="write the traces as JSON")
    args = ap.parse_args()
    torch.set_num_threads(1)  # one core: it runs beside trainings
    result = json.loads(args.eval.read_text())
    cfg, policy_rec = result["config"], result["policy"]
    if policy_rec.get("kind") != "spi":
        raise SystemExit(f"{args.eval}: traces replay SPI base evaluations, not {policy_rec.get('kind')!r}")
    records = {e["seed"]: e for e in result["episodes"]}
    seeds = args.seeds or [s for s, e in records.items() if not e["success"]]
    seeds = seeds[:args.limit] if args.limit else seeds
    env = ScvlaEnv(EnvConfig(task=result["task"], obs_mode="state", max_episode_steps=cfg.get("max_episode_steps")))
    spec = PolicySpec("spi", cfg["checkpoint"], gripper=cfg.get("gripper", "continuous"), execute=cfg["execute"],
                      flow_noise=cfg.get("flow_noise", 1.0), device="cpu")
    policy = build_policy(spec, result["task"], "state")
    traces = []
    for seed in seeds:
        tr = trace(env, policy, seed, cfg["execute"])
        rec = records.get(seed)
        if rec is not None and (rec["success"], rec["length"]) != (tr["success"], tr["length"]):
            raise SystemExit(f"seed {seed}: the replay ({tr['success']}, {tr['length']} steps) is not the "
                             f"evaluated episode ({rec['success']}, {rec['length']}): re-run with the same code")
        traces.append(tr)
        story = "; ".join(f"{e['event']} {e['step']}" + (f" ({e['xy_off_cm']:.1f} cm off)" if "xy_off_cm" in e else "")
                          for e in tr["events"])
        print(f"seed {seed}: {'success' if tr['success'] else 'failure'} at {tr['length']}: {story}; "
              f"last {IDLE_WINDOW} steps the TCP moved {tr['tcp_moved_last_cm']:.1f} cm", flush=True)
    summary = {}
    for ok in (True, False):
        mine = [tr for tr in traces if tr["success"] == ok]
        if not mine:
            continue
        # the first release of each episode: how far off its target it landed; and how many took the object up again
        # after letting it go or losing it
        firsts = (next((e["xy_off_cm"] for e in tr["events"] if "xy_off_cm" in e), None) for tr in mine)
        offs = sorted(x for x in firsts if x is not None)
        group = summary["successes" if ok else "failures"] = dict(episodes=len(mine),
                                                                  grasped_again=sum(tr["grasps"] >= 2 for tr in mine))
        line = f"{len(mine)} {'successes' if ok else 'failures'}: {group['grasped_again']} grasped the object again"
        if offs:
            group["first_release_xy_off_cm"] = offs
            line += (f"; first release {np.median(offs):.1f} cm off the target (median; {min(offs):.1f}-"
                     f"{max(offs):.1f}, {len(offs)} episodes)")
        print(line)
    if args.out:
        write_json_atomic(args.out, dict(kind="trace", eval=portable_path(args.eval), task=result["task"],
                                         checkpoint=cfg["checkpoint"], execute=cfg["execute"],
                                         command=" ".join(["python", "scripts/trace_episodes.py"] + sys.argv[1:]),
                                         code=code_version(), summary=summary, traces=traces))


if __name__ == "__main__":
    main()
