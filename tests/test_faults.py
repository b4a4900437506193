"""Faults lose nothing: one writer per folder, and a full disk (or another environment fault) is one line.

Single writer: every command that writes a folder holds an flock on it (`scvla.io.single_writer`); a second
writer, here a lock held from another open file description or another process, gets one line naming the folder
and the holder's pid and exits 2 having touched nothing; a lock whose holder died never blocks; the stages of
`pipeline` and `reproduce` lock their own folders, never their parent's.

Environment faults: the real errno (or the error a library really raises on a full disk: torch.save's
RuntimeError, safetensors' SafetensorError, TensorBoard's thread) is injected at each write site by patching the
write: the command stops with one line (what, where, what to do) and exit code 75, leaves no partial file, and
re-run without the fault ends byte-identical to an uninterrupted run. Demonstrations are planned here by a stand-in
for the simulator (`_FakeWorker`, run through the real driver, the real per-seed fork and the real files), so the
tier needs no ManiSkill; tests/test_faults_sim.py repeats the demo and checkpoint cases on the real thing.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import signal
import stat
import subprocess
import sys
import threading
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import tyro

from scvla import cli
from scvla.checkpoint import TMP_INFIX, checkpoint_exists, load_train_state, load_weights, read_meta, save_checkpoint
from scvla.cli import main
from scvla.data import demos
from scvla.data.format import Episode, save_episode_file
from scvla.errors import EXIT_CODE, EnvironmentFault, ScvlaError, fault_errno, is_environment_fault
from scvla.io import append_jsonl, read_jsonl, single_writer, write_json_atomic, writer_lock_path

pytestmark = pytest.mark.unit

TASK = "PlaceSphere-v1"
ROOT = Path(__file__).parents[1]
TORCH_FULL = "[enforce fail at inline_container.cc:672] . unexpected pos 576 vs 534"  # torch.save, disk full


def _enospc(path=None) -> OSError:
    return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), *([str(path)] if path is not None else []))


def _snapshot(root: Path) -> dict[str, tuple]:
    """Every path under `root` with its content hash and mtime (files) or mode (folders)."""
    out = {}
    for p in sorted(root.rglob("*")):
        st = p.lstat()
        out[str(p.relative_to(root))] = ((hashlib.sha256(p.read_bytes()).hexdigest(), st.st_mtime_ns)
                                         if stat.S_ISREG(st.st_mode) else ("dir", stat.S_IMODE(st.st_mode)))
    return out


def _cli(argv: list[str], capsys) -> tuple[int, list[str]]:
    capsys.readouterr()
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return code, [line for line in err.splitlines() if line.strip()]


def _one_fault_line(code: int, lines: list[str], *words: str) -> str:
    assert code == EXIT_CODE == 75, (code, lines)
    assert len(lines) == 1 and lines[0].startswith("scvla: error: "), lines
    for w in ("re-run the same command", "nothing finished was lost", *words):
        assert w in lines[0], (w, lines[0])
    return lines[0]


def _leftovers(root: Path) -> list[Path]:
    """Temporary or lock files a write or a lock left behind."""
    return [p for p in root.rglob("*") if ".tmp" in p.name or p.name.endswith((".scvla.lock", ".partial"))]


def _failing(real, when, exc):
    """`real`, raising `exc` instead where `when(*args)` holds."""
    def fake(*args, **kw):
        if when(*args):
            raise exc
        return real(*args, **kw)
    return fake


def _raising(exc):
    def fake(*args, **kw):
        raise exc
    return fake


# -- which errors are the environment's -------------------------------------------------------------------------
def test_environment_faults_are_told_from_data_errors():
    assert fault_errno(_enospc()) == errno.ENOSPC
    for code in (errno.EDQUOT, errno.EROFS, errno.EIO, errno.EACCES):
        assert is_environment_fault(OSError(code, os.strerror(code)))
    assert not is_environment_fault(FileNotFoundError(errno.ENOENT, "gone"))
    assert not is_environment_fault(ValueError("bad value"))
    assert fault_errno(RuntimeError(TORCH_FULL)) == 0  # torch.save gives no errno
    assert fault_errno(RuntimeError("PytorchStreamWriter failed writing file data/0: file write failed")) == 0
    assert fault_errno(Exception("Error while serializing: I/O error: No space left on device (os error 28)")) == 28
    try:  # behind a message that would mislead ("corrupt: delete it"): __context__ is walked
        try:
            raise OSError(errno.EIO, os.strerror(errno.EIO))
        except OSError:
            raise ScvlaError("train_state.pt is corrupt: delete the run") from None
    except ScvlaError as e:
        assert fault_errno(e) == errno.EIO


def test_a_fault_behind_any_error_is_one_line_with_exit_code_75(tmp_path, capsys, monkeypatch):
    (tmp_path / "results").mkdir()
    monkeypatch.chdir(tmp_path)

    def torch_full(cfg):
        raise RuntimeError(TORCH_FULL)

    monkeypatch.setattr(cli, "write_report", torch_full)
    line = _one_fault_line(*_cli(["report", "--results", "results"], capsys), "free space")
    assert "part-way" in line

    def unreadable(cfg):
        try:
            raise OSError(errno.EIO, os.strerror(errno.EIO), "results/x.json")
        except OSError:
            raise ScvlaError("results/x.json is corrupt: delete it") from None

    monkeypatch.setattr(cli, "write_report", unreadable)
    line = _one_fault_line(*_cli(["report", "--results", "results"], capsys), "(EIO)", "results/x.json")
    assert "delete" not in line  # a failing disk is not a corrupt file
    assert not _leftovers(tmp_path)


def test_a_thread_fault_prints_no_traceback(capfd):
    def disk_full():
        raise _enospc()

    with cli._faults_of_threads() as faults:
        t = threading.Thread(target=disk_full)
        t.start()
        t.join()
    assert len(faults) == 1 and "Traceback" not in capfd.readouterr().err


# -- single writer ------------------------------------------------------------------------------------------------
def _hold(lock: Path, text: str = "pid 4242 (scvla demos)\n"):
    """Hold `lock` from another open file description, as another process would."""
    lock.parent.mkdir(parents=True, exist_ok=True)
    f = open(lock, "a+")
    fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    f.truncate(0)
    f.write(text)
    f.flush()
    return f


def _workspace(root: Path) -> dict[str, str]:
    for d in ("data", "run", "results", "ckpt", "nodemos"):
        (root / d).mkdir(parents=True)
    (root / "data" / "manifest.json").write_text("{}")
    return {k: str(root / k) for k in ("data", "run", "results", "ckpt", "nodemos")} | {"w": str(root)}


# command line, the folder it writes, whether its lock lies beside it
WRITERS = {
    "demos": ("demos --task PlaceSphere-v1 --num 2 --out {w}/demos", "{w}/demos", False),
    "train-base": ("train-base --task PlaceSphere-v1 --data-root {nodemos} --out {w}/tb", "{w}/tb", False),
    "train-residual": ("train-residual --base {ckpt} --task PlaceSphere-v1 --out {w}/tr", "{w}/tr", False),
    "eval": ("eval --checkpoint {ckpt} --task PlaceSphere-v1 --out {w}/e.json", "{w}/e.json", True),
    "curve": ("curve --run {run} --out {w}/curve", "{w}/curve", False),
    "report": ("report --results {results}", "{results}", False),
    "export-lerobot": ("export-lerobot --data {data} --out {w}/ex", "{w}/ex", True),
    "train-lerobot": ("train-lerobot --task PlaceSphere-v1 --out {w}/lr", "{w}/lr", False),
    "pipeline": ("pipeline --out {w}/pl", "{w}/pl", False),
    "reproduce": ("reproduce --tasks PlaceSphere-v1", "runs/reproduce_cpu", False),  # under the working folder
}


@pytest.mark.parametrize("name", list(WRITERS))
def test_a_second_writer_gets_one_line_and_touches_nothing(name, tmp_path, capsys, monkeypatch):
    ws = _workspace(tmp_path)
    monkeypatch.chdir(tmp_path)
    argv, folder, beside = (x.format(**ws) if isinstance(x, str) else x for x in WRITERS[name])
    holder = _hold(writer_lock_path(folder, beside))
    before = _snapshot(tmp_path)
    try:
        code, lines = _cli(argv.split(), capsys)
    finally:
        holder.close()
    assert code == 2 and len(lines) == 1, (code, lines)
    assert f"{folder} is being written by pid 4242 (scvla demos)" in lines[0], lines[0]
    assert _snapshot(tmp_path) == before


def test_the_holder_is_another_process_and_a_dead_one_never_blocks(tmp_path, capsys):
    results = tmp_path / "results"
    results.mkdir()
    code = ("import sys, time; from scvla.io import single_writer\n"
            "with single_writer(sys.argv[1], 'scvla report'):\n    print('held', flush=True); time.sleep(600)\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"))
    proc = subprocess.Popen([sys.executable, "-c", code, str(results)], stdout=subprocess.PIPE, env=env)
    try:
        assert proc.stdout.readline().strip() == b"held"
        code_, lines = _cli(["report", "--results", results], capsys)
        assert code_ == 2 and f"is being written by pid {proc.pid} (scvla report)" in lines[0], lines
        assert not (results / "README.md").exists()
    finally:
        proc.send_signal(signal.SIGKILL)  # dies holding it: the lock file stays, the lock goes with the process
        proc.wait()
    assert (results / ".scvla.lock").read_text().startswith(f"pid {proc.pid} ")
    code_, lines = _cli(["report", "--results", results], capsys)
    assert code_ == 0, lines
    assert (results / "README.md").exists() and not (results / ".scvla.lock").exists()


def test_nested_use_in_one_process_passes_and_a_failed_command_leaves_nothing(tmp_path, capsys):
    folder = tmp_path / "a" / "b"
    with single_writer(folder, "scvla pipeline"):
        with single_writer(folder, "scvla pipeline"):  # a command run in-process by another on its folder
            pass
        assert (folder / ".scvla.lock").read_text() == f"pid {os.getpid()} (scvla pipeline)\n"
    assert not (tmp_path / "a").exists()  # the folders made for the lock are gone with it
    (tmp_path / "nodemos").mkdir()
    before = _snapshot(tmp_path)
    code, lines = _cli(["train-base", "--task", TASK, "--data-root", tmp_path / "nodemos", "--out",
                        tmp_path / "new" / "run"], capsys)
    assert code == 2 and "does not exist" in lines[0], lines  # failed after taking the lock: nothing left
    assert _snapshot(tmp_path) == before


def _written(argv: list[str]):
    return cli._written(tyro.cli(cli.Commands, args=argv))


def test_readers_take_no_lock(tmp_path, monkeypatch):
    ckpt = str(tmp_path)
    assert _written(["eval", "--checkpoint", ckpt, "--task", TASK]) is None
    assert _written(["serve", "--checkpoint", ckpt]) is None
    assert _written(["pipeline", "--out", ckpt, "--dry-run"]) is None
    assert _written(["eval", "--checkpoint", ckpt, "--task", TASK, "--out", f"{ckpt}/e.json"]) == (
        Path(f"{ckpt}/e.json"), True)
    assert _written(["reproduce", "--dry-run"]) == (Path("runs/reproduce_cpu"), False)  # it records adoptions
    assert _written(["diagnose", "--runs", ckpt]) is None and _written(["bench", "rl"]) is None
    assert _written(["diagnose", "--runs", ckpt, "--out", f"{ckpt}/d.json"]) == (Path(f"{ckpt}/d.json"), True)
    assert _written(["bench", "serve", "--serve.out", f"{ckpt}/s.json"]) == (Path(f"{ckpt}/s.json"), True)
    assert _written(["open-loop", "--checkpoint", ckpt, "--task", TASK, "--out", f"{ckpt}/o.json"]) == (
        Path(f"{ckpt}/o.json"), True)
    monkeypatch.setenv("RANK", "1")  # torchrun: rank 0 alone writes (and locks) the run
    assert _written(["train-base", "--task", TASK, "--out", f"{ckpt}/tb"]) is None


def test_pipeline_stages_never_wait_on_the_pipelines_lock(tmp_path):
    """Each stage (a child process) locks its own folder, never the pipeline's: all of them can be held at once."""
    from scvla.pipeline.main_job import PipelineConfig, plan

    out = tmp_path / "pl"
    written = [_written(s.argv) for s in plan(PipelineConfig(out=out))]
    locks = [writer_lock_path(p, beside) for p, beside in written]
    assert len(set(locks)) == len(locks) and writer_lock_path(out) not in locks
    with single_writer(out, "scvla pipeline"):
        for lock in locks:
            lock.parent.mkdir(parents=True, exist_ok=True)
            with open(lock, "a") as f:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)  # would raise if it were the pipeline's lock


def test_reproduce_stages_running_at_once_lock_distinct_folders(tmp_path, monkeypatch):
    from scvla.pipeline.reproduce import ReproduceConfig, build_plan

    monkeypatch.chdir(tmp_path)
    stages = build_plan(ReproduceConfig(tasks=TASK, only=("table1", "fig6")))
    locks = [writer_lock_path(*_written(s.argv)) for s in stages if _written(s.argv)]
    assert len(locks) == len(stages) and len(set(locks)) == len(locks)  # --jobs N: no two stages share a lock
    assert writer_lock_path(Path("runs/reproduce_cpu")) not in locks


# -- demonstrations: episode files, the attempt log, the dataset ------------------------------------------------
class _InlinePool:
    """multiprocessing's Pool as make_demos uses it, in this process: the worker forks per seed from here."""

    def __init__(self, processes, initializer, initargs, maxtasksperchild=None):
        initializer(*initargs)

    def apply_async(self, f, args):
        return SimpleNamespace(get=lambda: f(*args))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


class _FakeWorker(demos.DemoWorker):
    """DemoWorker without a simulator: the real `_plan` around a stand-in planner (seed % 3 == 1 fails), and a
    small episode drawn from the seed, written by the real episode writer. `plan_fault` makes the planner raise
    on that seed (a planner writing its cache on a full disk)."""

    plan_fault: int | None = None

    def __init__(self, cfg):
        self.cfg, self.spec = cfg, demos.get_task(cfg.task)
        self.plan_env = SimpleNamespace(actions=[np.zeros(8, np.float32)])
        self.solve = self._solve

    def _solve(self, env, seed, debug, vis):
        if seed == self.plan_fault:
            raise _enospc("/root/.maniskill/planner_cache")
        return -1 if seed % 3 == 1 else [{"success": np.array([True])}]

    def run(self, seed: int) -> dict:
        rec = dict(seed=seed, planned=self._plan(seed), replayed=False, length=0)
        if rec["planned"]:
            rng, t = np.random.default_rng(seed), 4 + seed % 3
            ep = Episode(seed=seed, actions=rng.uniform(-1, 1, (t, 7)).astype(np.float32),
                         state=rng.normal(size=(t + 1, 10)).astype(np.float32),
                         tcp_pose=np.tile(np.float32([0, 0, 0, 1, 0, 0, 0]), (t + 1, 1)),
                         gripper=rng.uniform(size=t + 1).astype(np.float32),
                         qpos=rng.normal(size=(t + 1, 9)).astype(np.float32),
                         success=np.arange(t) == t - 1, env_state_init={"actors": {"obj": rng.normal(size=13)}},
                         instruction=self.spec.instruction)
            save_episode_file(demos.episode_path(self.cfg.folder(), seed), ep)
            rec.update(replayed=True, length=t)
        rec["seconds"] = 0.0
        return rec


@pytest.fixture
def fake_planner(monkeypatch):
    monkeypatch.setattr(demos, "DemoWorker", _FakeWorker)
    monkeypatch.setattr(demos, "mp", SimpleNamespace(get_context=lambda method: SimpleNamespace(Pool=_InlinePool)))
    monkeypatch.setattr(demos, "_WORKER", None)
    monkeypatch.setattr(_FakeWorker, "plan_fault", None)


def _demos(out: Path, capsys, num: int = 4) -> tuple[int, list[str]]:
    return _cli(["demos", "--task", TASK, "--num", str(num), "--out", out, "--workers", "1", "--plan", "--no-progress"],
                capsys)


@pytest.fixture
def uninterrupted(fake_planner, tmp_path, capsys) -> dict:
    code, lines = _demos(tmp_path / "once", capsys)
    assert code == 0, lines
    return json.loads((tmp_path / "once" / "manifest.json").read_text())


def _same_dataset(out: Path, ref: dict) -> None:
    m = json.loads((out / "manifest.json").read_text())
    assert m["demo_hash"] == ref["demo_hash"] and m["episodes"] == ref["episodes"]
    assert m["stats"]["attempts"] == ref["stats"]["attempts"]
    assert not [r for r in read_jsonl(out / "attempts.jsonl") if r.get("crashed")]


def _fault_on_replace(monkeypatch, name: str, code: int = errno.ENOSPC):
    """os.replace (the commit of every atomic write) fails for files called `name`, as on a full disk."""
    monkeypatch.setattr(os, "replace", _failing(os.replace, lambda src, dst: Path(dst).name == name,
                                                OSError(code, os.strerror(code))))


def test_disk_full_writing_an_episode_stops_and_the_resume_equals_an_uninterrupted_run(
        uninterrupted, tmp_path, capsys, monkeypatch):
    out = tmp_path / "faulted"
    with monkeypatch.context() as m:
        _fault_on_replace(m, "seed_00000003.h5")  # in the per-seed child, forked from here
        _one_fault_line(*_demos(out, capsys), f"No space left on device (ENOSPC) writing {out}/episodes/"
                        "seed_00000003.h5", "free space on that disk")
    assert [r["seed"] for r in read_jsonl(out / "attempts.jsonl")] == [0, 1, 2]  # seed 3 is not a failed seed
    assert not (out / "manifest.json").exists() and not _leftovers(out)
    assert _demos(out, capsys)[0] == 0
    _same_dataset(out, uninterrupted)


def test_disk_full_in_the_planner_is_not_a_planning_failure(uninterrupted, tmp_path, capsys, monkeypatch):
    out = tmp_path / "faulted"
    monkeypatch.setattr(_FakeWorker, "plan_fault", 2)
    _one_fault_line(*_demos(out, capsys), "(ENOSPC) writing /root/.maniskill/planner_cache")
    assert [r["seed"] for r in read_jsonl(out / "attempts.jsonl")] == [0, 1]
    monkeypatch.setattr(_FakeWorker, "plan_fault", None)
    assert _demos(out, capsys)[0] == 0
    _same_dataset(out, uninterrupted)


def test_disk_full_writing_the_attempt_log_leaves_no_half_record(uninterrupted, tmp_path, capsys, monkeypatch):
    out = tmp_path / "faulted"
    log = out / "attempts.jsonl"
    calls = []

    def fsync(fd):  # the third record's flush to disk fails
        if os.readlink(f"/proc/self/fd/{fd}") == str(log):
            calls.append(fd)
            if len(calls) == 3:
                raise _enospc()
        return real_fsync(fd)

    real_fsync = os.fsync
    with monkeypatch.context() as m:
        m.setattr(os, "fsync", fsync)
        _one_fault_line(*_demos(out, capsys), f"writing {log}")
    text = log.read_text()
    assert text.endswith("\n") and [json.loads(x)["seed"] for x in text.splitlines()] == [0, 1]
    assert _demos(out, capsys)[0] == 0
    _same_dataset(out, uninterrupted)


@pytest.mark.parametrize("name", ["trajectories.h5", "manifest.json"])
def test_disk_full_writing_the_dataset_keeps_every_episode(name, uninterrupted, tmp_path, capsys, monkeypatch):
    out = tmp_path / "faulted"
    with monkeypatch.context() as m:
        _fault_on_replace(m, name)
        _one_fault_line(*_demos(out, capsys), f"writing {out / name}")
    assert not (out / "manifest.json").exists() and not _leftovers(out)
    episodes = _snapshot(out / "episodes")
    assert _demos(out, capsys)[0] == 0
    assert all(v == _snapshot(out / "episodes")[k] for k, v in episodes.items())  # kept, not re-made
    _same_dataset(out, uninterrupted)


def test_a_fault_in_a_per_seed_child_reaches_the_parent_and_a_crash_stays_a_failed_seed(monkeypatch):
    class Worker:
        cfg = SimpleNamespace(obs="state")

        def run(self, seed):
            raise _enospc("x.h5") if seed == 1 else ValueError("a planner bug")

    monkeypatch.setattr(demos, "_WORKER", Worker())
    with pytest.raises(EnvironmentFault, match=r"\(ENOSPC\) writing x.h5"):
        demos._run_seed(1)
    assert demos._run_seed(2) == dict(seed=2, planned=False, replayed=False, length=0, crashed=True)


def test_a_corrupt_episode_file_is_re_made_but_a_failing_disk_is_raised(tmp_path, monkeypatch):
    from scvla.data import format as fmt

    path = tmp_path / "seed_00000000.h5"
    path.write_bytes(b"not hdf5")
    assert fmt.load_episode_file(path) is None
    monkeypatch.setattr(fmt.h5py, "File", _raising(OSError(errno.EIO, os.strerror(errno.EIO))))
    with pytest.raises(OSError):
        fmt.load_episode_file(path)


# -- result JSON, checkpoints and the training state (with a replay buffer) -----------------------------------
def test_result_json_keeps_the_old_file_on_a_full_disk(tmp_path, monkeypatch):
    path = tmp_path / "eval" / "base.json"
    write_json_atomic(path, {"v": 1})
    _fault_on_replace(monkeypatch, "base.json")
    with pytest.raises(EnvironmentFault, match=f"writing {path}"):
        write_json_atomic(path, {"v": 2})
    assert json.loads(path.read_text()) == {"v": 1} and not _leftovers(tmp_path)


def _train_state(step: int) -> dict:
    from scvla.rl.replay import ReplayBuffer

    buf = ReplayBuffer(8, obs_dim=3, act_dim=2, seed=step)
    return dict(step=step, optimizer={"lr": 0.1 * step}, replay=buf.state_dict(), rng=torch.get_rng_state())


class _SafetensorError(Exception):
    """What safetensors raises on a full disk (its own type, not an OSError)."""


CHECKPOINT_FAULTS = {
    "weights": ("scvla.checkpoint.save_file",
                _SafetensorError("Error while serializing: I/O error: No space left on device (os error 28)")),
    "train-state": ("torch.save", RuntimeError(TORCH_FULL)),
    "commit": ("os.replace", OSError(errno.EIO, os.strerror(errno.EIO))),
}


@pytest.mark.parametrize("site", list(CHECKPOINT_FAULTS))
def test_a_checkpoint_write_fault_keeps_the_previous_checkpoint(site, tmp_path, monkeypatch):
    folder = tmp_path / "run" / "checkpoint"
    model = torch.nn.Linear(3, 2)
    save_checkpoint(folder, model, dict(step=1), _train_state(1))
    weights = {k: v.clone() for k, v in model.state_dict().items()}
    torch.nn.init.zeros_(model.weight)
    target, exc = CHECKPOINT_FAULTS[site]
    if site == "commit":  # the second rename: the live checkpoint is already .checkpoint.old
        monkeypatch.setattr(os, "replace", _failing(os.replace, lambda src, dst: Path(dst) == folder, exc))
    else:
        monkeypatch.setattr(target, _raising(exc))
    with pytest.raises(EnvironmentFault, match=f"writing {folder}: ") as e:
        save_checkpoint(folder, model, dict(step=2), _train_state(2))
    assert "re-run the same command" in str(e.value)
    monkeypatch.undo()
    assert checkpoint_exists(folder) and read_meta(folder)["step"] == 1  # a commit cut short: .checkpoint.old back
    state = load_train_state(folder)
    assert state["step"] == 1 and state["replay"].keys() == _train_state(1)["replay"].keys()
    load_weights(folder, model)
    assert all(torch.equal(v, weights[k]) for k, v in model.state_dict().items())
    assert not [p for p in folder.parent.iterdir() if TMP_INFIX in p.name or p.name.endswith(".old")]


# -- TensorBoard and CSV logs ---------------------------------------------------------------------------------
def test_a_tensorboard_writer_on_a_full_disk_is_one_line_naming_its_folder(tmp_path, monkeypatch, capfd):
    from tensorboard.compat.tensorflow_stub.io import gfile

    from scvla.runfolder.runlog import TensorBoard

    def full(self, filename, *a, **k):
        raise _enospc()

    tb_dir = tmp_path / "run" / "tb"
    with cli._faults_of_threads() as thread_faults:
        tb = TensorBoard(tb_dir)
        monkeypatch.setattr(gfile.LocalFileSystem, "append", full)  # what the event writer's thread calls
        monkeypatch.setattr(gfile.LocalFileSystem, "write", full)
        with pytest.raises(EnvironmentFault, match=f"No space left on device \\(ENOSPC\\) writing {tb_dir}: "):
            tb.add_scalar("a", 1.0, 1)  # the event writer's thread meets the full disk ...
            tb.close()  # ... and the writer raises it here (or at the next call), without a path
    assert "Traceback" not in capfd.readouterr().err and all(is_environment_fault(f) for f in thread_faults)


def test_a_csv_row_a_full_disk_stops_is_cut_off(tmp_path, monkeypatch):
    from scvla.runfolder.runlog import EVAL_FIELDS, CsvLog

    path = tmp_path / "eval.csv"
    log = CsvLog(path, EVAL_FIELDS, None)
    log.write(dict(env_step=1, episodes=5, success_rate=0.2, mean_length=100, mean_length_success="", lam=0.0))
    whole = path.read_bytes()

    class HalfWrites:  # writes half of what it is given, then finds the disk full
        def __init__(self, f):
            self.f, self.calls = f, 0

        def write(self, data):
            self.calls += 1
            if self.calls > 1:
                raise _enospc()
            return self.f.write(bytes(data[: len(data) // 2]))

        def __getattr__(self, name):
            return getattr(self.f, name)

    log.file = HalfWrites(log.file)
    with pytest.raises(EnvironmentFault, match=f"writing {path}"):
        log.write(dict(env_step=2, episodes=5, success_rate=0.4, mean_length=90, mean_length_success=80, lam=0.1))
    log.close()
    assert path.read_bytes() == whole


def test_append_jsonl_takes_back_a_half_record(tmp_path, monkeypatch):
    path = tmp_path / "log.jsonl"
    append_jsonl(path, {"seed": 0})
    monkeypatch.setattr(os, "fsync", _raising(_enospc()))
    with pytest.raises(EnvironmentFault, match=f"writing {path}"):
        append_jsonl(path, {"seed": 1})
    assert path.read_text() == '{"seed": 0}\n'


# -- videos ------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["video.mp4", "video_still.png"])
def test_a_video_on_a_full_disk_leaves_no_half_file(name, tmp_path, monkeypatch):
    from scvla.eval import rollout

    monkeypatch.setattr(rollout, "ScvlaEnv", lambda cfg: SimpleNamespace(close=lambda: None))
    monkeypatch.setattr(rollout, "build_policy", lambda *a: None)
    monkeypatch.setattr(rollout, "run_episode", lambda env, policy, seed, execute, ds_horizon, frames: frames.extend(
        np.full((32, 32, 3), i * 10, np.uint8) for i in range(6)))
    env_cfg = rollout.EnvConfig(task=TASK)
    path = tmp_path / "eval" / "video.mp4"
    with monkeypatch.context() as m:
        _fault_on_replace(m, name)
        with pytest.raises(EnvironmentFault, match=f"writing {tmp_path / 'eval' / name}"):
            rollout.save_video(None, env_cfg, 0, 8, path)
    assert not (tmp_path / "eval" / "video.png").exists()  # a full disk is not "no mp4 writer": no PNG strip
    assert not _leftovers(tmp_path) and not path.exists()
    assert rollout.save_video(None, env_cfg, 0, 8, path) == path and path.stat().st_size > 0


# -- the LeRobot export -------------------------------------------------------------------------------------------
def test_a_lerobot_export_on_a_full_disk_leaves_no_half_dataset(fake_planner, tmp_path, capsys, monkeypatch):
    from scvla.baselines import export

    data = tmp_path / "demos" / TASK
    assert _demos(data, capsys, num=2)[0] == 0
    out = tmp_path / "exports" / TASK

    def side(script, cmd, npz, staging, repo_id, fps):  # LeRobot's writer, in its own venv, meets a full disk
        (Path(staging) / "data").mkdir(parents=True)
        (Path(staging) / "data" / "chunk-000.parquet").write_bytes(b"PAR1 half")
        raise ScvlaError(f"LeRobot step {script} failed (exit 1): OSError: [Errno 28] No space left on device")

    monkeypatch.setattr(export, "run_side", side)
    before = _snapshot(data)
    _one_fault_line(*_cli(["export-lerobot", "--data", data, "--out", out], capsys),
                    f"(ENOSPC) writing {out.parent / ('.' + out.name + '.partial')}")
    assert _snapshot(data) == before and not out.exists() and not _leftovers(tmp_path / "exports")
