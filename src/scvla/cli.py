"""The `scvla` command: one entry point, one sub-command per pipeline stage."""

from __future__ import annotations

import errno
import os
import sys
from dataclasses import dataclass
from typing import Annotated, Literal, Union

import tyro

from scvla.baselines.export import ExportLeRobotConfig, export_lerobot
from scvla.baselines.train_lerobot import TrainLeRobotConfig, train_lerobot
from scvla.bench.env_bench import EnvBenchConfig, run_env_bench
from scvla.bench.model_bench import ModelBenchConfig, bench_latency, bench_train
from scvla.bench.rl_bench import RLBenchConfig, run_rl_bench
from scvla.bench.serve_bench import ServeBenchConfig, run_serve_bench
from scvla.data.demos import DemoConfig, make_demos
from scvla.data.format import load_manifest
from scvla.errors import ScvlaError
from scvla.eval.curve import CurveConfig, run_curve
from scvla.eval.report import ReportConfig, write_report
from scvla.eval.rollout import EvalConfig, run_eval
from scvla.pipeline.main_job import PipelineConfig, run_pipeline
from scvla.pipeline.reproduce import ReproduceConfig, run_reproduce
from scvla.serve.server import ServeConfig, run_server
from scvla.train.base import TrainBaseConfig, train_base
from scvla.train.diagnose import DiagnoseConfig, run_diagnose
from scvla.train.residual import TrainResidualConfig, train_residual


@dataclass(frozen=True)
class Demos(DemoConfig):
    """Make N successful pd_ee_delta_pose demonstrations with ManiSkill's motion planners."""

    def run(self) -> None:
        folder = make_demos(self, progress=self.progress)
        m = load_manifest(folder)
        s = m["stats"]
        print(
            f"{m['task']}: {m['num_episodes']} demos in {folder}  mean length {m['mean_length']:.1f}  "
            f"planner success {s['planner_success_rate']:.2f}  replay success {s['replay_success_rate']:.2f}  "
            f"({s['attempts']} seeds tried)"
        )


@dataclass(frozen=True)
class Bench:
    """Benchmarks, printed as ratios against a baseline measured in the same run.
    env: env steps/s per task and the scvla wrapper's overhead against bare ManiSkill.
    latency: one action chunk (p50/p95, one thread) against its FLOP / matmul lower bound.
    train: base-policy training steps/s and samples/s.
    rl: Stage II collection / training steps/s against the bare simulator (1 -> 2 workers), SAC update cost.
    serve: `scvla serve` round trip over loopback against in-process inference (p50/p95), throughput at 1/2/4 clients."""

    what: tyro.conf.Positional[Literal["env", "latency", "train", "rl", "serve"]] = "env"
    env: EnvBenchConfig = EnvBenchConfig()
    model: ModelBenchConfig = ModelBenchConfig()
    rl: RLBenchConfig = RLBenchConfig()
    serve: ServeBenchConfig = ServeBenchConfig()

    def run(self) -> None:
        if self.what == "env":
            run_env_bench(self.env)
        elif self.what == "latency":
            bench_latency(self.model)
        elif self.what == "rl":
            run_rl_bench(self.rl)
        elif self.what == "serve":
            run_serve_bench(self.serve)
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
    Annotated[Diagnose, tyro.conf.subcommand("diagnose")],
    Annotated[Serve, tyro.conf.subcommand("serve")],
    Annotated[Report, tyro.conf.subcommand("report")],
    Annotated[ExportLeRobot, tyro.conf.subcommand("export-lerobot")],
    Annotated[TrainLeRobot, tyro.conf.subcommand("train-lerobot")],
]


# Errors of the file system the user controls (permissions, a read-only disk, a full disk, a name too long,
# a file where a folder should be or the reverse): one line naming the path. Any other OSError, or one
# without a path, is a bug and keeps its traceback.
USER_FS_ERRORS = {errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOSPC, errno.EDQUOT, errno.ENAMETOOLONG,
                  errno.EISDIR, errno.ENOTDIR, errno.EEXIST, errno.ENOTEMPTY, errno.ELOOP, errno.EFBIG}


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    try:
        cmd = tyro.cli(Commands, args=argv, prog="scvla")
        type(cmd).run(cmd)  # not cmd.run(): a config field may be called `run` (`scvla curve --run`)
    except ScvlaError as e:
        print(f"scvla: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        if e.filename is None or e.errno not in USER_FS_ERRORS:
            raise
        print(f"scvla: error: cannot access {e.filename}: {e.strerror}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("scvla: interrupted; re-run the same command to resume", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
