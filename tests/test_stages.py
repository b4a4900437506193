"""The stage runner: caching, downstream-only re-runs on a config change, failures, corrupt state.

The stand-in program is a few lines of Python that write the stage's output file and log each
run, so these tests check the runner's decisions, not a simulator."""

import json
import sys

import pytest

from scvla.errors import ScvlaError
from scvla.pipeline.stages import Stage, StageRunner, assign_keys, unmet

pytestmark = pytest.mark.unit  # a stand-in program, no simulator

PROGRAM = """
import sys, pathlib
out, tag, log = sys.argv[1], sys.argv[2], sys.argv[3]
with open(log, "a") as f:
    f.write(tag + "\\n")
if tag.startswith("fault"):
    sys.exit(75)  # scvla's exit code for a fault of the machine (a full disk)
if tag.startswith("fail"):
    sys.exit(3)
pathlib.Path(out).write_text(tag[len("json:"):] if tag.startswith("json:") else tag)
"""


@pytest.fixture
def setup(tmp_path):
    prog = tmp_path / "prog.py"
    prog.write_text(PROGRAM)
    log = tmp_path / "runs.log"

    def plan(b_tag="b1", c_tag="c1"):
        return [Stage("a", [str(tmp_path / "a.txt"), "a1", str(log)], [tmp_path / "a.txt"]),
                Stage("b", [str(tmp_path / "b.txt"), b_tag, str(log)], [tmp_path / "b.txt"], needs=["a"]),
                Stage("c", [str(tmp_path / "c.txt"), c_tag, str(log)], [tmp_path / "c.txt"], needs=["b"])]

    def runner(jobs=1):
        return StageRunner(tmp_path / "stages.json", jobs=jobs, program=[sys.executable, str(prog)])

    def ran():
        return log.read_text().split() if log.exists() else []

    return tmp_path, plan, runner, ran


def test_cached_then_only_downstream_of_a_change_reruns(setup):
    tmp, plan, runner, ran = setup
    assert runner().run(plan()) == {"a": "ran", "b": "ran", "c": "ran"}
    assert runner().run(plan()) == {"a": "cached", "b": "cached", "c": "cached"}
    assert ran() == ["a1", "b1", "c1"]
    out = runner().run(plan(b_tag="b2"))  # b's config changed: b and c re-run, a is kept
    assert out == {"a": "cached", "b": "ran", "c": "ran"} and ran() == ["a1", "b1", "c1", "b2", "c1"]
    assert (tmp / "b.txt").read_text() == "b2"
    assert runner().run(plan(b_tag="b2", c_tag="c2")) == {"a": "cached", "b": "cached", "c": "ran"}
    # an upstream output that went missing is not remade while everything after it is done ...
    (tmp / "a.txt").unlink()
    assert runner().run(plan(b_tag="b2", c_tag="c2")) == {"a": "skipped", "b": "cached", "c": "cached"}
    # ... but it is as soon as a stage that reads it has to run
    assert runner(jobs=2).run(plan(b_tag="b3", c_tag="c2")) == {"a": "ran", "b": "ran", "c": "ran"}
    assert ran()[-3:] == ["a1", "b3", "c2"]


def test_a_stage_another_runner_finished_meanwhile_is_not_run_again(setup):
    tmp, plan, runner, ran = setup
    first, second = runner(), runner()  # both read the (empty) record now
    assert second.run(plan()) == {"a": "ran", "b": "ran", "c": "ran"}
    assert first.run(plan()) == {"a": "cached", "b": "cached", "c": "cached"}  # it re-reads before starting each
    assert ran() == ["a1", "b1", "c1"]
    assert runner().run(plan(c_tag="c2")) == {"a": "cached", "b": "cached", "c": "ran"}  # a change still re-runs


def test_failure_stops_keeps_finished_stages_and_resumes(setup):
    tmp, plan, runner, ran = setup
    with pytest.raises(ScvlaError, match="stage 'b' failed .exit code 3.*re-run"):
        runner().run(plan(b_tag="fail"))
    assert ran() == ["a1", "fail"] and not (tmp / "c.txt").exists()
    assert set(json.loads((tmp / "stages.json").read_text())) == {"a"}
    assert runner().run(plan()) == {"a": "cached", "b": "ran", "c": "ran"}


def test_a_stage_stopped_by_a_fault_of_the_machine_stops_the_plan_as_one(setup):
    from scvla.errors import EnvironmentFault

    tmp, plan, runner, ran = setup
    with pytest.raises(EnvironmentFault, match="stage 'b' stopped on a fault of the machine.*re-run"):
        runner().run(plan(b_tag="fault"))  # the CLI exits 75 for it, as the stage did
    assert runner().run(plan()) == {"a": "cached", "b": "ran", "c": "ran"}


def test_adopted_outputs_and_corrupt_state(setup):
    tmp, plan, _, ran = setup
    (tmp / "a.txt").write_text("made earlier")
    r = StageRunner(tmp / "stages.json", adopt=lambda s: s.name == "a" and (tmp / "a.txt").exists(),
                    program=[sys.executable, str(tmp / "prog.py")])
    assert r.run(plan())["a"] == "cached" and ran() == ["b1", "c1"]
    # a training stage whose evaluation was adopted is not run again (its run folder may be long gone)
    (tmp / "c.txt").write_text("made earlier")
    r2 = StageRunner(tmp / "stages2.json", adopt=lambda s: s.name == "c", program=[sys.executable, str(tmp / "prog.py")])
    assert r2.run(plan(b_tag="bX")) == {"a": "skipped", "b": "skipped", "c": "cached"} and ran() == ["b1", "c1"]
    (tmp / "stages.json").write_text('{"a": {"key": ')  # torn write of an old, non-atomic tool
    with pytest.raises(ScvlaError, match="not a valid stage record"):
        StageRunner(tmp / "stages.json")


def test_a_record_made_at_other_settings_is_stale_and_reruns(setup):
    """Same command, other settings behind it (`--budget cpu` at another step count): `expect` catches it."""
    tmp, _, runner, _ = setup

    def plan(writes: int, expects: int):
        return [Stage("t", [str(tmp / "t.json"), f'json:{{"steps": {writes}, "policy": {{"budget": "cpu"}}}}',
                            str(tmp / "runs.log")], [tmp / "t.json"], expect={"steps": expects, "policy.budget": "cpu"})]

    assert runner().run(plan(100, 100)) == {"t": "ran"}
    assert runner().run(plan(100, 100)) == {"t": "cached"}
    stale = plan(100, 200)[0]
    assign_keys([stale])
    assert runner().status(stale) == "stale" and unmet(stale) == {"steps": (200, 100)}
    # the command still writes the old step count: the runner says so instead of recording a wrong 'done'
    with pytest.raises(ScvlaError, match=r"records steps = 100 \(the plan expects 200\)"):
        runner().run(plan(100, 200))
    assert runner().run(plan(200, 200)) == {"t": "ran"} and len((tmp / "runs.log").read_text().splitlines()) == 3
    # adoption obeys it too: an earlier record at another step count is not taken as done
    r = StageRunner(tmp / "other.json", adopt=lambda s: True, program=[sys.executable, str(tmp / "prog.py")])
    assert r.run(plan(200, 200)) == {"t": "cached"}
    (tmp / "t.json").write_text("{torn")
    assert unmet(plan(200, 200)[0]) == {"steps": (200, None), "policy.budget": ("cpu", None)}


def test_stage_that_writes_nothing_is_an_error(setup):
    tmp, _, runner, _ = setup
    bad = [Stage("a", [str(tmp / "elsewhere.txt"), "a1", str(tmp / "log")], [tmp / "a.txt"])]
    with pytest.raises(ScvlaError, match="without writing"):
        runner().run(bad)


def test_sigterm_stops_the_running_stage(tmp_path):
    import os
    import signal
    import subprocess
    import time

    slow = tmp_path / "slow.py"
    slow.write_text("import sys, time, pathlib\npathlib.Path(sys.argv[1]).write_text('started')\ntime.sleep(60)\n")
    driver = tmp_path / "driver.py"
    driver.write_text(f"""
import sys
from pathlib import Path
from scvla.pipeline.stages import Stage, StageRunner, assign_keys, unmet
r = StageRunner(Path({str(tmp_path / 'stages.json')!r}), program=[sys.executable, {str(slow)!r}])
try:
    r.run([Stage("slow", [{str(tmp_path / 'pid.txt')!r}], [Path({str(tmp_path / 'never.txt')!r})])])
except KeyboardInterrupt:
    print("stopped")
""")
    proc = subprocess.Popen([sys.executable, str(driver)], stdout=subprocess.PIPE, text=True)
    deadline = time.time() + 30
    while not (tmp_path / "pid.txt").exists() and time.time() < deadline:
        time.sleep(0.1)
    os.kill(proc.pid, signal.SIGTERM)
    out, _ = proc.communicate(timeout=40)
    assert "stopped" in out
    left = subprocess.run(["pgrep", "-f", str(slow)], capture_output=True, text=True).stdout.split()
    assert left == [], "the stage's child process outlived the runner"


def test_progress_bars_change_what_runs_not_the_stage_keys(tmp_path):
    """--progress turns a stage's --no-progress into --progress (a bar on the terminal, lines into a stage's log);
    the key hashes the argv as defined, so a pipeline cached without bars stays cached with them."""
    s = Stage("t", ["train-base", "--seed", "1", "--no-progress"], [tmp_path / "x"])
    assign_keys([s])
    key = s.key
    quiet = StageRunner(tmp_path / "a.json")
    shown = StageRunner(tmp_path / "b.json", progress=True)
    assert quiet.argv_to_run(s, None) == s.argv
    assert shown.argv_to_run(s, None) == ["train-base", "--seed", "1", "--progress"]
    assert shown.argv_to_run(s, tmp_path / "log") == shown.argv_to_run(s, None)  # into a log: a line a minute
    assign_keys([s])
    assert s.key == key and s.argv[-1] == "--no-progress"
