"""scripts/trace_episodes.py: it replays an evaluation's episodes on real ManiSkill, step for step the episodes the
evaluation ran, and refuses a record its replay does not match."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from scvla.eval.rollout import EvalConfig, run_eval

pytestmark = pytest.mark.sim

_spec = importlib.util.spec_from_file_location("trace_episodes",
                                               Path(__file__).parents[1] / "scripts" / "trace_episodes.py")
te = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(te)


def _run(monkeypatch, *args: str) -> None:
    monkeypatch.setattr(sys, "argv", ["trace_episodes.py", *args])
    te.main()


def test_a_trace_replays_the_evaluated_episodes_and_refuses_one_it_does_not_match(tiny_base, tmp_path, monkeypatch):
    ev = tmp_path / "eval.json"
    run_eval(EvalConfig(checkpoint=tiny_base, task="PlaceSphere-v1", episodes=2, seed=3_000_000, workers=1,
                        max_episode_steps=40, out=ev, progress=False, device="cpu"))
    records = json.loads(ev.read_text())["episodes"]
    out = tmp_path / "trace.json"
    _run(monkeypatch, "--eval", str(ev), "--seeds", "3000000", "3000001", "--out", str(out))
    written = json.loads(out.read_text())
    traces = written["traces"]
    assert [(t["seed"], t["success"], t["length"]) for t in traces] == \
        [(r["seed"], r["success"], r["length"]) for r in records]
    for t in traces:
        assert t["grasps"] == sum(e["event"] == "grasped on" for e in t["events"])
    for ok, group in (("successes", True), ("failures", False)):
        mine = [t for t in traces if t["success"] == group]
        assert (ok in written["summary"]) == bool(mine)
        if mine:
            assert written["summary"][ok]["episodes"] == len(mine)
            assert written["summary"][ok]["grasped_again"] == sum(t["grasps"] >= 2 for t in mine)
    for t, r in zip(traces, records):
        assert t["at_end"] == r["milestones_at_end"]  # the final state, probed the way the evaluation probes it
        assert all(0 <= e["step"] <= t["length"] for e in t["events"])
        for name in t["at_end"]:  # a milestone's events alternate on / off and end in its final state
            flips = [e["event"].split()[-1] for e in t["events"] if e["event"].split()[0] == name]
            assert all(a != b for a, b in zip(flips, flips[1:]))
            if flips:
                assert (flips[-1] == "on") == t["at_end"][name]
    doctored = json.loads(ev.read_text())
    doctored["episodes"][0]["length"] -= 1  # a record the replay cannot be
    ev.write_text(json.dumps(doctored))
    with pytest.raises(SystemExit, match="is not the evaluated episode"):
        _run(monkeypatch, "--eval", str(ev), "--seeds", "3000000")


def test_the_scene_objects_it_reports_are_the_movable_ones():
    from scvla.envs.factory import EnvConfig, ScvlaEnv

    env = ScvlaEnv(EnvConfig(task="StackCube-v1", obs_mode="state"))
    env.reset(seed=0)
    found = te.objects(env.env.unwrapped)
    assert sorted(found) == sorted(te.RELEASE_PAIR["StackCube-v1"])  # the two cubes; not the table or the ground
    a, b = (found[k] for k in te.RELEASE_PAIR["StackCube-v1"])
    assert a != b and all(abs(z - 0.02) < 1e-3 for z in (a[2], b[2]))  # both resting on the table, 4 cm cubes
