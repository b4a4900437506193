"""The `scvla` command: one entry point, one sub-command per pipeline stage.

Exit codes: 0 done; 2 a user error (bad input, a folder another process is writing), one line; 75 an environment
fault (a full disk, a quota, a read-only or failing disk, a permission taken away): one line, nothing finished
lost, the same command re-run after the fix resumes; 130 interrupted.
"""

from __future__ import annotations

import errno
import os
import sys
import threading
import typing
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Iterator, Literal, Union

import tyro

from scvla.baselines.export import ExportLeRobotConfig, export_lerobot
from scvla.baselines.train_lerobot import TrainLeRobotConfig, train_lerobot
from scvla.bench.env_bench import EnvBenchConfig, run_env_bench
from scvla.bench.model_bench import ModelBenchConfig, bench_latency, bench_train
from scvla.bench.rl_bench import RLBenchConfig, run_rl_bench
from scvla.bench.serve_bench import ServeBenchConfig, run_serve_bench
from scvla.bench.worker_bench import WorkerBenchConfig, run_worker_bench
from scvla.data.demos import DemoConfig, make_demos
from scvla.data.format import load_manifest
from scvla.errors import EXIT_CODE as FAULT_EXIT_CODE
from scvla.errors import ScvlaError, environment_fault, is_environment_fault
from scvla.eval.curve import CurveConfig, run_curve
from scvla.eval.open_loop import OpenLoopConfig, run_open_loop
from scvla.eval.report import ReportConfig, write_report
from scvla.eval.rollout import EvalConfig, run_eval
from scvla.io import single_writer
from scvla.pipeline.main_job import PipelineConfig, run_pipeline
from scvla.pipeline.reproduce import ReproduceConfig, run_reproduce
from scvla.serve.server import ServeConfig, run_server
from scvla.train.base import TrainBaseConfig, train_base
from scvla.train.diagnose import DiagnoseConfig, run_diagnose
from scvla.train.recovery import make_recovery_demos
from scvla.train.residual import TrainResidualConfig, train_residual


@dataclass(frozen=True)
class Demos(DemoConfig):
    """Make N successful pd_ee_delta_pose demonstrations with ManiSkill's motion planners."""

    def run(self) -> None:
        make = make_recovery_demos if self.recover_from is not None else make_demos
        folder = make(self, progress=self.progress)
        m = load_manifest(folder)
        s = m["stats"]
        rates = ("" if s["planner_success_rate"] is None else  # None: the first N of a shipped set (`shipped.py`)
                 f"planner success {s['planner_success_rate']:.2f}  replay success {s['replay_success_rate']:.2f}  ")
        print(f"{m['task']}: {m['num_episodes']} demos in {folder}  mean length {m['mean_length']:.1f}  {rates}"
              f"({s['attempts']} seeds tried)")
        if rec := m.get("recovery"):
            ways = ", ".join(f"{why} {n}" for why, n in rec.get("handovers", {}).items())
            print(f"  {rec['base_episodes']} from {rec['base']} + {rec['recovery_episodes']} recovery demos from the "
                  f"failures of {rec['checkpoint']} ({rec['checkpoint_weights']}); rollouts: {ways}")


@dataclass(frozen=True)
class Bench:
    """Benchmarks, printed as ratios against a baseline measured in the same run.
    env: env steps/s per task and the scvla wrapper's overhead against bare ManiSkill.
    latency: one action chunk (p50/p95, one thread) against its FLOP / matmul lower bound.
    train: base-policy training steps/s and samples/s.
    rl: Stage II collection / training steps/s against the bare simulator (1 -> 2 workers), SAC update cost.
    serve: `scvla serve` round trip over loopback against in-process inference (p50/p95), throughput at 1/2/4 clients.
    workers: env worker start (build + reset of a VectorEnv) under spawn against the forkserver, fresh processes."""

    what: tyro.conf.Positional[Literal["env", "latency", "train", "rl", "serve", "workers"]] = "env"
    env: EnvBenchConfig = EnvBenchConfig()
    model: ModelBenchConfig = ModelBenchConfig()
    rl: RLBenchConfig = RLBenchConfig()
    serve: ServeBenchConfig = ServeBenchConfig()
    workers: WorkerBenchConfig = WorkerBenchConfig()

    def run(self) -> None:
        if self.what == "env":
            run_env_bench(self.env)
        elif self.what == "latency":
            bench_latency(self.model)
        elif self.what == "rl":
            run_rl_bench(self.rl)
        elif self.what == "serve":
            run_serve_bench(self.serve)
        elif self.what == "workers":
            run_worker_bench(self.workers)
        else:
            bench_train(self.model)


@dataclass(frozen=True)
class TrainBase(TrainBaseConfig):
    """Train the Stage I SPI base policy (flow-matching DiT with progress / delta-state heads)."""

    def run(self) -> None:
        train_base(self)


@dataclass(frozen=True)
class TrainResidual(TrainResidualConfig):
    """Train the Stage II residual SAC policy (online action refinement) on top of a frozen SPI base policy."""

    def run(self) -> None:
        train_residual(self)


@dataclass(frozen=True)
class Eval(EvalConfig):
    """Closed-loop evaluation in ManiSkill: success rate (95% interval), completion length, imagination error."""

    def run(self) -> None:
        run_eval(self)


@dataclass(frozen=True)
class Curve(CurveConfig):
    """Success on development seeds against training samples, from a run's snapshots (table, plot, JSON)."""

    def run(self) -> None:
        run_curve(self)


@dataclass(frozen=True)
class OpenLoop(OpenLoopConfig):
    """A policy fed its own demos' frames: its actions against theirs per dimension and its gripper closes (did it
    fit its data, or does it drift off it in closed loop?)."""

    def run(self) -> None:
        run_open_loop(self)


@dataclass(frozen=True)
class Diagnose(DiagnoseConfig):
    """Why a Stage II run does or does not improve its base: reward terms, what the critic learned about the
    residual, and how far the residual moves actions, read from the run's checkpoint (no simulation)."""

    def run(self) -> None:
        run_diagnose(self)


@dataclass(frozen=True)
class Serve(ServeConfig):
    """Serve a checkpoint to a robot: openpi's websocket protocol (msgpack + numpy), metadata on connect, /healthz."""

    def run(self) -> None:
        run_server(self)


@dataclass(frozen=True)
class Report(ReportConfig):
    """Rebuild results/README.md (tables next to the paper's numbers) from the result JSON alone."""

    def run(self) -> None:
        write_report(self)


@dataclass(frozen=True)
class Pipeline(PipelineConfig):
    """The main job on one task: demos -> SPI -> eval -> OAR -> eval -> report; every stage cached and resumable."""

    def run(self) -> None:
        run_pipeline(self)


@dataclass(frozen=True)
class Reproduce(ReproduceConfig):
    """The paper's Tables 1-3 and Fig. 6 at a named budget profile, as cached stages (resumable in pieces)."""

    def run(self) -> None:
        run_reproduce(self)


@dataclass(frozen=True)
class ExportLeRobot(ExportLeRobotConfig):
    """Write a demo folder as a LeRobotDataset with LeRobot's own writer (in the isolated LeRobot venv)."""

    def run(self) -> None:
        export_lerobot(self)


@dataclass(frozen=True)
class TrainLeRobot(TrainLeRobotConfig):
    """Train LeRobot's Diffusion Policy or ACT (`lerobot-train`, isolated venv) on a task's demos; resumable."""

    def run(self) -> None:
        train_lerobot(self)


Commands = Union[
    Annotated[Pipeline, tyro.conf.subcommand("pipeline")],
    Annotated[Reproduce, tyro.conf.subcommand("reproduce")],
    Annotated[Demos, tyro.conf.subcommand("demos")],
    Annotated[Bench, tyro.conf.subcommand("bench")],
    Annotated[TrainBase, tyro.conf.subcommand("train-base")],
    Annotated[TrainResidual, tyro.conf.subcommand("train-residual")],
    Annotated[Eval, tyro.conf.subcommand("eval")],
    Annotated[Curve, tyro.conf.subcommand("curve")],
    Annotated[OpenLoop, tyro.conf.subcommand("open-loop")],
    Annotated[Diagnose, tyro.conf.subcommand("diagnose")],
    Annotated[Serve, tyro.conf.subcommand("serve")],
    Annotated[Report, tyro.conf.subcommand("report")],
    Annotated[ExportLeRobot, tyro.conf.subcommand("export-lerobot")],
    Annotated[TrainLeRobot, tyro.conf.subcommand("train-lerobot")],
]


def _written(cmd) -> tuple[Path, bool] | None:
    """The folder `cmd` writes and whether its lock lies beside it (a file, or a folder replaced whole) rather
    than inside it; None for a reader (serve, eval without --out, pipeline --dry-run, diagnose and bench without
    --out). Locks are per folder: the stages `pipeline` and `reproduce` run as child processes each lock their own
    folder, never the parent's, so nothing waits on an enclosing lock."""
    match cmd:
        case Demos():
            return cmd.folder(), False
        case TrainBase():  # under torchrun every rank runs this: rank 0 writes the run
            return (cmd.run_dir(), False) if os.environ.get("RANK", "0") == "0" else None
        case TrainResidual() | TrainLeRobot():
            return cmd.run_dir(), False
        case Eval():
            return (cmd.out_path(), True) if cmd.out is not None else None
        case Curve():
            return cmd.out_dir(), False
        case OpenLoop():
            return cmd.out_path(), True
        case Report():
            return cmd.out_path().parent, False  # README.md, summary.json, figures/
        case ExportLeRobot():
            return cmd.out_dir(), True
        case Diagnose() if cmd.out is not None:
            return Path(cmd.out), True
        case Bench() if cmd.what in ("rl", "serve") and getattr(cmd, cmd.what).out is not None:
            return Path(getattr(cmd, cmd.what).out), True
        case Pipeline():
            return (cmd.out, False) if not cmd.dry_run else None
        case Reproduce():  # its stage record and logs (run_reproduce's root); --dry-run records adoptions too
            return Path(f"runs/reproduce_{cmd.profile}"), False
    return None


NAMES = {typing.get_args(a)[0]: typing.get_args(a)[1].name for a in typing.get_args(Commands)}


def _one_writer(cmd):
    out = _written(cmd)
    return nullcontext() if out is None else single_writer(out[0], f"scvla {NAMES[type(cmd)]}", beside=out[1])


@contextmanager
def _faults_of_threads() -> Iterator[list[BaseException]]:
    """A thread's environment fault (TensorBoard's event writer, say) prints no traceback: the main thread
    reports it as one line when it surfaces there, or at the end if it never does."""
    faults: list[BaseException] = []
    previous = threading.excepthook

    def hook(args):
        if is_environment_fault(args.exc_value):
            faults.append(args.exc_value)
        else:
            previous(args)

    threading.excepthook = hook
    try:
        yield faults
    finally:
        threading.excepthook = previous


# Errors of the file system the user controls (a name too long, a file where a folder should be or the reverse;
# permissions and full or read-only disks are environment faults, reported first): one line naming the path.
# Any other OSError, or one without a path, is a bug and keeps its traceback.
USER_FS_ERRORS = {errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOSPC, errno.EDQUOT, errno.ENAMETOOLONG,
                  errno.EISDIR, errno.ENOTDIR, errno.EEXIST, errno.ENOTEMPTY, errno.ELOOP, errno.EFBIG}


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    try:
        with _faults_of_threads() as thread_faults:
            cmd = tyro.cli(Commands, args=argv, prog="scvla")
            with _one_writer(cmd):
                type(cmd).run(cmd)  # not cmd.run(): a config field may be called `run` (`scvla curve --run`)
        if thread_faults:
            raise thread_faults[0]
    except KeyboardInterrupt:
        print("scvla: interrupted; re-run the same command to resume", file=sys.stderr)
        return 130
    except Exception as e:
        if is_environment_fault(e):  # before ScvlaError: a message built on a failed read ("is corrupt") misleads
            print(f"scvla: error: {environment_fault(e)}", file=sys.stderr)
            return FAULT_EXIT_CODE
        if isinstance(e, ScvlaError):
            print(f"scvla: error: {e}", file=sys.stderr)
            return 2
        if not isinstance(e, OSError) or e.filename is None or e.errno not in USER_FS_ERRORS:
            raise
        print(f"scvla: error: cannot access {e.filename}: {e.strerror}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
