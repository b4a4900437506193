"""What a Stage II run writes besides its checkpoints, and reading it back.

    <run>/episodes.csv      one row per finished training episode
    <run>/eval.csv          one row per periodic evaluation (deterministic residual, development seeds)
    <run>/diagnostics.csv   one row per logging period (`scvla.runfolder.diagnostics`)
    <run>/tb/               TensorBoard: losses/..., charts/..., eval/..., diagnostics/..., hyperparameters

Every CSV is append-only and written a whole row at a time; a resumed run cuts each back to the resumed step and
TensorBoard purges what came after it, so a resumed run's logs read as one run's.
"""

from __future__ import annotations

import csv
import io
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from scvla.errors import ScvlaError
from scvla.io import append_whole, atomic_path, on_fault
from scvla.runfolder.diagnostics import FIELDS as DIAG_FIELDS
from scvla.runfolder.diagnostics import FILE as DIAG_FILE

EPISODE_FIELDS = ("env_step", "episode", "env", "seed", "success", "length", "return", "env_return",
                  "guide_return", "lam", "phase")
EVAL_FIELDS = ("env_step", "episodes", "success_rate", "mean_length", "mean_length_success", "lam")


class TensorBoard:
    """torch's SummaryWriter, whose failures are one line naming its folder: its event writer is a thread that
    meets a full disk first, and the writer raises that (OSError without a path) at the next call."""

    def __init__(self, folder: Path, purge_step: int | None = None):
        from torch.utils.tensorboard import SummaryWriter

        self.folder = folder
        with self._faults():
            self.writer = SummaryWriter(str(folder), purge_step=purge_step)

    @contextmanager
    def _faults(self) -> Iterator[None]:
        try:
            with on_fault(self.folder):
                yield
        except OSError as e:  # another file-system error (tb/ made a file, say): still one line, not a traceback
            raise ScvlaError(f"TensorBoard log {self.folder}: {e.strerror or e}: fix it (or delete {self.folder}) "
                             "and re-run the same command") from e

    def add_scalar(self, tag: str, value, step: int) -> None:
        with self._faults():
            self.writer.add_scalar(tag, value, step)

    def add_text(self, tag: str, text: str) -> None:
        with self._faults():
            self.writer.add_text(tag, text)

    def close(self) -> None:
        with self._faults():
            self.writer.close()


class CsvLog:
    """Append-only CSV, written per row; on resume, rows after the resumed step are dropped."""

    def __init__(self, path: Path, fields: tuple[str, ...], resume_step: int | None):
        self.path, self.fields = path, fields
        if resume_step is not None and path.exists():
            with open(path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["env_step"]) <= resume_step]
            with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
                w = csv.DictWriter(f, fields)
                w.writeheader()
                w.writerows(rows)
        new = not path.exists()
        with on_fault(path):
            self.file = open(path, "ab", buffering=0)  # unbuffered: each row reaches the file whole, or not at all
        if new:
            self._append(None)

    def _append(self, row: dict | None) -> None:
        """One row (None: the header), cut off again if a fault (a full disk) stops it part-way."""
        buf = io.StringIO()
        w = csv.DictWriter(buf, self.fields)
        if row is None:
            w.writeheader()
        else:
            w.writerow(row)
        with on_fault(self.path):
            append_whole(self.file, buf.getvalue().encode(), sync=False)

    def write(self, row: dict) -> None:
        self._append(row)

    def close(self) -> None:
        self.file.close()


class RunLog:
    """The three CSV logs and the TensorBoard writer of one run; `start` > 0: resumed at that step."""

    def __init__(self, run: Path, start: int, resumed: bool):
        import shutil

        if not resumed:  # a fresh run: logs left by one killed before its first checkpoint belong to no checkpoint
            for name in ("episodes.csv", "eval.csv", DIAG_FILE):
                (run / name).unlink(missing_ok=True)
            shutil.rmtree(run / "tb", ignore_errors=True)
        # Everything logged at step <= start came before that checkpoint: purge only what came after it.
        self.tb = TensorBoard(run / "tb", purge_step=start + 1 if start else None)
        cut = start if resumed else None
        self.episodes = CsvLog(run / "episodes.csv", EPISODE_FIELDS, cut)
        self.evals = CsvLog(run / "eval.csv", EVAL_FIELDS, cut)
        self.diagnostics = CsvLog(run / DIAG_FILE, DIAG_FIELDS, cut)

    def hyperparameters(self, record: dict) -> None:
        rows = {**{f"cfg.{k}": v for k, v in record["cfg"].items()}, **{f"sac.{k}": v for k, v in record["sac"].items()}}
        self.tb.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in rows.items()))

    def scalars(self, values: dict, step: int, prefix: str = "") -> None:
        for k, v in values.items():
            self.tb.add_scalar(prefix + k, v, step)

    def episode(self, row: dict) -> None:
        self.episodes.write(row)
        self.scalars({"charts/episode_return": row["return"], "charts/episode_length": row["length"],
                      "charts/success": float(row["success"])}, row["env_step"])

    def evaluation(self, step: int, result: dict, lam: float) -> None:
        mls = result["mean_length_success"]
        self.evals.write(dict(env_step=step, episodes=result["episodes"], success_rate=result["success_rate"],
                              mean_length=result["mean_length"], mean_length_success="" if mls is None else mls, lam=lam))
        self.scalars({"eval/success_rate": result["success_rate"], "eval/mean_length": result["mean_length"]}, step)
        self.scalars({f"eval/reached_{k}": v for k, v in result.get("milestones_reached", {}).items()}, step)
        if mls is not None:
            self.tb.add_scalar("eval/mean_length_success", mls, step)

    def diagnostics_row(self, row: dict) -> None:
        self.diagnostics.write(row)
        self.scalars({k: float(v) for k, v in row.items() if k != "env_step" and v != ""}, row["env_step"],
                     "diagnostics/")

    def close(self) -> None:
        for log in (self.episodes, self.evals, self.diagnostics):
            log.close()

    def close_tb(self) -> None:
        self.tb.close()


def training_curves(run_dir: Path) -> dict | None:
    """A run's learning curves (episodes.csv and eval.csv rows), embedded in the result JSON so that
    `scvla report` can redraw the Fig. 6 plots from results/ alone."""
    out = {}
    # eval_successes: the evaluations' length over their successes only (an evaluation without a success has none),
    # the paper's completion length (Table 8 figures plot it)
    for name, cols in (("train", ("env_step", "success", "length")),
                       ("eval", ("env_step", "success_rate", "mean_length")),
                       ("eval_successes", ("env_step", "success_rate", "mean_length_success"))):
        path = run_dir / f"{'episodes' if name == 'train' else 'eval'}.csv"
        if not path.exists():
            continue
        with open(path, newline="") as f:
            out[name] = dict(columns=list(cols),
                             rows=[[float(r[c]) for c in cols] for r in csv.DictReader(f) if all(r.get(c) for c in cols)])
    return out or None
