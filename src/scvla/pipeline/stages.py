"""Cached, resumable stages: the machinery behind `scvla pipeline` and `scvla reproduce`.

A stage is one `scvla` sub-command (its argv), the paths it writes, and the stages it needs.
Its key hashes its argv and the keys of the stages it needs, so changing one stage's config
changes its key and the keys of everything downstream, and nothing upstream.

    runner = StageRunner(state_file=Path("outputs/demo/stages.json"))
    runner.run([Stage("demos", ["demos", "--task", "PlaceSphere-v1", ...], outputs=[...]), ...])

Per stage, in order:
  * recorded as done with the same key and its outputs present -> cached, skipped;
  * recorded with another key -> its outputs are deleted (only if `owned`) and it runs afresh;
  * otherwise it runs. Every sub-command resumes its own partial work (demos keep finished
    episodes, trainings continue from their last checkpoint), so an interrupted stage continues;
  * `adopt(stage)` may accept outputs made before the runner existed (e.g. an evaluation JSON
    whose recorded command is this stage's command);
  * a stage's `expect` names facts its record (last output, a JSON file) must hold, such as the step count a
    `--budget cpu` resolves to today: a record that says otherwise is stale (same command, other settings)
    and the stage runs again, whether it was recorded or would be adopted.

Stages run as `python -m scvla.cli ARGV` child processes: one at a time with their output on the
terminal, or `jobs` at a time (dependencies respected) with one log file each.
The state file is rewritten atomically after every stage.
"""

from __future__ import annotations

import hashlib
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from scvla.errors import EXIT_CODE as FAULT_EXIT_CODE
from scvla.errors import EnvironmentFault, ScvlaError
from scvla.io import write_json_atomic


@dataclass
class Stage:
    name: str
    """Unique within a plan, e.g. 'train-base/PlaceSphere-v1/full'."""
    argv: list[str]
    """Arguments of the `scvla` command that does the work."""
    outputs: list[Path]
    """Files or folders the stage writes; all must exist for it to count as done."""
    needs: list[str] = field(default_factory=list)
    """Names of the stages whose outputs it reads."""
    owned: bool = True
    """Its outputs belong to this plan alone and may be deleted when its config changes."""
    expect: dict[str, object] = field(default_factory=dict)
    """Dotted keys and the values the stage's record (`outputs[-1]`, JSON) must hold, e.g. {"policy.steps": 12000}."""
    assume: dict[str, object] = field(default_factory=dict)
    """For an `expect` key a record lacks: the value a record made before that entry existed stands for."""
    key: str = ""

    @property
    def command(self) -> str:
        return shlex.join(["scvla", *self.argv])


def unmet(s: Stage) -> dict[str, tuple[object, object]]:
    """The expectations `s`'s record does not meet: {dotted key: (expected, recorded)} (empty: all met)."""
    if not s.expect:
        return {}
    try:
        record = json.loads(Path(s.outputs[-1]).read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        record = None
    missing = object()
    out = {}
    for dotted, want in s.expect.items():
        got = record
        for part in dotted.split("."):
            got = got.get(part, missing) if isinstance(got, dict) else missing
        if got is missing and record is not None and dotted in s.assume:
            got = s.assume[dotted]
        if got != want:
            out[dotted] = (want, None if got is missing else got)
    return out


def assign_keys(stages: list[Stage]) -> None:
    by_name = {s.name: s for s in stages}
    if len(by_name) != len(stages):
        raise ValueError("stage names must be unique")
    for s in stages:  # stages come in dependency order
        missing = [n for n in s.needs if n not in by_name or not by_name[n].key]
        if missing:
            raise ValueError(f"stage {s.name!r} needs {missing}, which must come before it")
        blob = json.dumps([s.argv, [by_name[n].key for n in s.needs]])
        s.key = hashlib.sha256(blob.encode()).hexdigest()[:16]


def _stop_on_sigterm():
    """SIGTERM (a job scheduler, `kill`) stops the stages like Ctrl-C does, so no child is left running."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum, frame):
        raise KeyboardInterrupt

    return signal.signal(signal.SIGTERM, handler)


class StageRunner:
    def __init__(self, state_file: Path, jobs: int = 1, log_dir: Path | None = None,
                 adopt: Callable[[Stage], bool] | None = None, env: dict | None = None,
                 program: list[str] | None = None, progress: bool = False):
        self.state_file = Path(state_file)
        self.jobs = max(1, jobs)
        self.log_dir = Path(log_dir) if log_dir else self.state_file.parent / "logs"
        self.adopt = adopt
        self.env = env
        self.program = program or [sys.executable, "-m", "scvla.cli"]  # tests pass a stand-in
        self.progress = progress  # stages are defined with --no-progress; with it on: a bar, or lines in a log
        self.state = self._load()

    def _load(self) -> dict:
        if not self.state_file.exists():
            return {}
        try:
            state = json.loads(self.state_file.read_text())
            assert isinstance(state, dict)
            return state
        except (json.JSONDecodeError, AssertionError, UnicodeDecodeError):
            raise ScvlaError(f"{self.state_file} is not a valid stage record (corrupt?): delete it to re-check "
                             "every stage (finished work is kept by the stages themselves)") from None

    def _record(self, s: Stage, seconds: float) -> None:
        entry = dict(key=s.key, command=s.command, seconds=round(seconds, 1),
                     finished=time.strftime("%Y-%m-%dT%H:%M:%S"))
        # merge with what is on disk: two runners on different --tasks may share one state file
        on_disk = self._load()
        on_disk.update({k: v for k, v in self.state.items() if k not in on_disk})
        on_disk[s.name] = entry
        self.state = on_disk
        write_json_atomic(self.state_file, self.state)

    def status(self, s: Stage) -> str:
        """'done', 'changed' (done with another config), 'stale' (done by the same command whose settings have
        changed since: its record misses an expectation) or 'todo'."""
        rec = self.state.get(s.name)
        present = all(Path(p).exists() for p in s.outputs)
        if rec and rec.get("key") == s.key and present:
            return "stale" if unmet(s) else "done"
        if rec and rec.get("key") != s.key:
            return "changed"
        return "todo"

    def _done(self, s: Stage) -> bool:
        """Done with this key, or adopted (outputs made earlier by the same command)."""
        st = self.status(s)
        if st == "todo" and self.adopt is not None and self.adopt(s) and not unmet(s):
            self._record(s, 0.0)
            return True
        return st == "done"

    def _done_by_another(self, s: Stage) -> bool:
        """Another runner on this state file (e.g. on overlapping --tasks) finished `s` after this one planned."""
        rec = self._load().get(s.name)
        if not rec or rec == self.state.get(s.name) or rec.get("key") != s.key:
            return False
        self.state[s.name] = rec
        return self.status(s) == "done"

    def needed(self, stages: list[Stage]) -> set[str]:
        """Stages to run: not done, and some stage downstream (or the stage itself, at the end) is not done.
        A training stage whose every evaluation is done is not run again even if its run folder is gone."""
        done = {s.name: self._done(s) for s in stages}
        users: dict[str, list[str]] = {s.name: [] for s in stages}
        for s in stages:
            for d in s.needs:
                users[d].append(s.name)
        needed: set[str] = set()
        for s in reversed(stages):
            if not done[s.name] and (not users[s.name] or any(u in needed for u in users[s.name])):
                needed.add(s.name)
        for s in reversed(stages):  # what a needed stage reads must exist ('done' implies its outputs do)
            if s.name in needed:
                needed.update(d for d in s.needs if not done[d])
        return needed

    def _clear_if_changed(self, s: Stage) -> None:
        if self.status(s) in ("changed", "stale"):
            if s.owned:
                for p in s.outputs:
                    p = Path(p)
                    if p.is_dir():
                        shutil.rmtree(p)
                    elif p.exists():
                        p.unlink()
            self.state.pop(s.name, None)

    def argv_to_run(self, s: Stage, log: Path | None) -> list[str]:
        """The stage's argv as it runs: its --no-progress turned into --progress where progress is on (a bar on the
        terminal, or, several stages at a time, a line a minute into each stage's log: `runtime.progress_bar`); the
        key hashes the argv as defined, so a cached stage stays cached either way."""
        if not self.progress:
            return list(s.argv)
        return ["--progress" if a == "--no-progress" else a for a in s.argv]

    def _spawn(self, s: Stage, log: Path | None) -> subprocess.Popen:
        cmd = [*self.program, *self.argv_to_run(s, log)]
        env = {**os.environ, **(self.env or {})}
        if log is None:
            return subprocess.Popen(cmd, env=env)
        log.parent.mkdir(parents=True, exist_ok=True)
        f = open(log, "ab")
        f.write(f"\n$ {s.command}\n".encode())
        f.flush()
        return subprocess.Popen(cmd, env=env, stdout=f, stderr=subprocess.STDOUT)

    def run(self, stages: list[Stage], header: Callable[[int, int, Stage, str], None] | None = None) -> dict[str, str]:
        """Run what is needed; returns {name: 'cached' | 'skipped' | 'ran'}. Stops at the first failure."""
        assign_keys(stages)
        by_name = {s.name: s for s in stages}
        outcome: dict[str, str] = {}
        pending = list(stages)
        running: dict[str, tuple[subprocess.Popen, float, Path | None]] = {}
        n = len(stages)
        say = header or (lambda i, n, s, what: print(f"[{i}/{n}] {s.name}: {what}", flush=True))
        index = {s.name: i + 1 for i, s in enumerate(stages)}
        needed = self.needed(stages)
        previous = _stop_on_sigterm()
        try:
            while pending or running:
                # start every stage whose needs are met, up to `jobs` at once
                for s in list(pending):
                    if len(running) >= self.jobs:
                        break
                    if any(d not in outcome for d in s.needs):
                        continue
                    pending.remove(s)
                    if s.name in needed and self._done_by_another(s):
                        outcome[s.name] = "cached"
                        say(index[s.name], n, s, "cached (finished by another runner meanwhile)")
                        continue
                    if s.name not in needed:
                        outcome[s.name] = "cached" if self.status(s) == "done" else "skipped"
                        say(index[s.name], n, s, "cached" if outcome[s.name] == "cached"
                            else "skipped (everything after it is done)")
                        continue
                    self._clear_if_changed(s)
                    log = None if self.jobs == 1 else self.log_dir / (s.name.replace("/", "__") + ".log")
                    say(index[s.name], n, s, f"running  $ {s.command}" + (f"  (log: {log})" if log else ""))
                    running[s.name] = (self._spawn(s, log), time.time(), log)
                if not running:
                    if pending:  # needs that can never be met
                        raise ScvlaError(f"stages {[s.name for s in pending]} wait on stages that did not run")
                    break
                time.sleep(0.2)
                for name, (proc, t0, log) in list(running.items()):
                    rc = proc.poll()
                    if rc is None:
                        continue
                    del running[name]
                    s = by_name[name]
                    if rc != 0:
                        where = f"; see {log}" if log else ""
                        if rc == FAULT_EXIT_CODE:  # the machine failed (its one line is above): say so, exit 75 too
                            raise EnvironmentFault(f"stage {name!r} stopped on a fault of the machine{where}. Fix "
                                                   "it and re-run the same command: finished stages are kept")
                        raise ScvlaError(f"stage {name!r} failed (exit code {rc}){where}. Fix the cause and re-run "
                                         "the same command: finished stages are kept, this one resumes")
                    missing = [str(p) for p in s.outputs if not Path(p).exists()]
                    if missing:
                        raise ScvlaError(f"stage {name!r} finished without writing {missing}")
                    wrong = unmet(s)
                    if wrong:
                        said = ", ".join(f"{k} = {got!r} (the plan expects {want!r})" for k, (want, got) in wrong.items())
                        raise ScvlaError(f"stage {name!r} finished but {s.outputs[-1]} records {said}: its outputs "
                                         "were made with other settings; delete them and re-run the same command")
                    self._record(s, time.time() - t0)
                    outcome[name] = "ran"
                    say(index[name], n, s, f"done in {time.time() - t0:.0f} s")
        finally:
            for proc, _, _ in running.values():  # interrupted or failed: stop the others; they resume next time
                if proc.poll() is None:
                    proc.terminate()
            for proc, _, _ in running.values():
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
        return outcome


__all__ = ["Stage", "StageRunner", "assign_keys", "unmet"]
