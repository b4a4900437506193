"""`scvla curve`: what training compute buys. Success on development seeds against training samples.

A Stage I run trained with `--snapshot-every N` keeps a loadable checkpoint every N steps
(`<run>/snapshots/step_NNNNNNN`, EMA weights); a LeRobot run (`scvla train-lerobot`) has LeRobot's own
checkpoints every `--save-every` steps, made into the same snapshots. Each snapshot is evaluated closed loop on the
development seeds (3,000,000 on: never the test seeds, this chooses recipes), one result JSON
per snapshot; re-running evaluates only the snapshots that have none yet, so the command can
follow a training that is still running. Written next to the results: a table (Markdown), a
plot (PNG) and the points (JSON), each with the training samples and wall-clock time, and each snapshot paired
episode by episode with the one before it: the curve is still rising if its last step's 95% interval lies above zero.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from scvla import checks
from scvla.baselines.train_lerobot import is_lerobot_run, lerobot_snapshots
from scvla.errors import ScvlaError
from scvla.eval.compare import paired_comparison
from scvla.eval.rollout import EvalConfig, run_eval
from scvla.eval.rows import seed_result
from scvla.io import atomic_path, write_json_atomic, write_png_atomic
from scvla.runfolder.checkpoint_info import LEROBOT, SPI_BASE, describe
from scvla.seeds import DEV_SEED_START


@dataclass(frozen=True)
class CurveConfig:
    """`scvla curve`: evaluate a run's snapshots on development seeds; plot success against samples."""

    run: Path
    """Stage I run folder trained with --snapshot-every (holds snapshots/step_*), or a `scvla train-lerobot` run."""
    task: str | None = None
    """Task to evaluate (default: the run's only task)."""
    episodes: int = 50
    seed: int = DEV_SEED_START
    """First development seed."""
    out: Path | None = None
    """Folder for the per-snapshot JSON, curve.md/.png/.json (default: results/dev/<run name>)."""
    workers: int = 1
    execute: int | None = None
    max_episode_steps: int | None = None
    """Default: the paper's limit for the task."""
    demo_states: bool = False
    """Also evaluate every snapshot on its own demos' initial states (`scvla eval --states demos`): the curve then
    shows both, and the gap between them says whether more compute fits the demos or generalises beyond them."""
    demos: Path | None = None
    """With --demo-states: the demo folder the run trained on (default: data/demos/<task>)."""
    every: int | None = None
    """Evaluate only the snapshots at multiples of this many steps (default: every snapshot)."""
    progress: bool = True

    def __post_init__(self):
        if self.episodes < 1:
            raise ScvlaError(f"--episodes {self.episodes}: must be >= 1")
        if self.workers < 1:
            raise ScvlaError(f"--workers {self.workers}: must be >= 1")
        if self.seed < DEV_SEED_START:
            raise ScvlaError(f"--seed {self.seed}: learning curves choose recipes, so they use development seeds "
                             f"(>= {DEV_SEED_START}); test seeds are for final rows only")
        checks.at_least("--execute", self.execute, 1)
        checks.at_least("--every", self.every, 1)
        checks.at_least("--max-episode-steps", self.max_episode_steps, 1)
        checks.input_dir("--run", self.run, "run folder")
        checks.output_path("--out", self.out_dir(), "dir")

    def out_dir(self) -> Path:
        return self.out if self.out is not None else Path("results/dev") / self.run.name


def snapshots(run: Path) -> list[Path]:
    if is_lerobot_run(run):  # a LeRobot run: its numbered checkpoints, as snapshots (made as they appear)
        lerobot_snapshots(run)
    folder = run / "snapshots"
    if not folder.is_dir():
        raise ScvlaError(f"{run} has no snapshots/: train it with `scvla train-base --snapshot-every N` "
                         "(or `scvla train-lerobot`, whose checkpoints every --save-every steps are its snapshots)")
    return sorted(p for p in folder.glob("step_*") if (p / "config.json").exists())


def run_curve(cfg: CurveConfig) -> Path:
    snaps = [p for p in snapshots(cfg.run) if cfg.every is None or int(p.name.split("_")[1]) % cfg.every == 0]
    if not snaps:
        raise ScvlaError(f"{cfg.run}/snapshots holds no finished snapshot yet"
                         + (f" at a multiple of --every {cfg.every} steps" if cfg.every else ""))
    out = cfg.out_dir()
    points, previous = [], None
    for snap in snaps:
        info = describe(snap, (SPI_BASE, LEROBOT))
        task = cfg.task or info.tasks[0]
        path = out / f"{snap.name}__{task}__s{cfg.seed}__n{cfg.episodes}.json"
        if not path.exists():
            run_eval(EvalConfig(checkpoint=snap, task=task, episodes=cfg.episodes, seed=cfg.seed, workers=cfg.workers,
                                execute=cfg.execute, max_episode_steps=cfg.max_episode_steps, out=path,
                                progress=cfg.progress))
        res = json.loads(path.read_text())
        step, s = info.trained.step, res["summary"]
        batch = info.spi.batch_size if info.spi else info.lerobot.batch_size
        points.append(dict(step=step, samples=step * batch, success=s["success_rate"],
                           ci95=s["success_ci95"], mean_length=s["mean_length_success"],
                           train_seconds=info.trained.seconds, source=path.name))
        # What the last interval of training bought, paired by episode (one checkpoint against the one before it).
        c = None if previous is None else paired_comparison([seed_result(res)], [seed_result(previous)], min_seeds=1)
        if c is not None:
            points[-1]["vs_previous"] = dict(diff=c["diff"], ci95=c["ci95"], p_value=c["p_value"],
                                             rising=c["ci95"][0] > 0)
        previous = res
        if cfg.demo_states:
            dpath = out / f"{snap.name}__{task}__demo_states__n{cfg.episodes}.json"
            if not dpath.exists():
                run_eval(EvalConfig(checkpoint=snap, task=task, episodes=cfg.episodes, states="demos",
                                    demos=cfg.demos, workers=cfg.workers, execute=cfg.execute,
                                    max_episode_steps=cfg.max_episode_steps, out=dpath, progress=cfg.progress))
            d = json.loads(dpath.read_text())["summary"]
            points[-1] |= dict(demo_success=d["success_rate"], demo_ci95=d["success_ci95"])
    # Still rising when the last snapshot beats the one before it with a paired 95% interval above zero.
    rising = points[-1]["vs_previous"]["rising"] if "vs_previous" in points[-1] else None
    write_json_atomic(out / "curve.json", dict(run=cfg.run.name, task=cfg.task or describe(snaps[0]).tasks[0],
                                               seeds=[cfg.seed, cfg.seed + cfg.episodes - 1], points=points,
                                               still_rising=rising))
    _table(points, out / "curve.md", cfg)
    _plot(points, out / "curve.png", cfg.run.name)
    for p in points:
        print(f"step {p['step']:>7}  samples {p['samples']:>9}  success {p['success']:.2f} "
              f"[{p['ci95'][0]:.2f}, {p['ci95'][1]:.2f}]" + (f"  vs previous {_vs(p)}" if "vs_previous" in p else ""))
    if rising is not None:
        print("still rising: the last snapshot beats the one before it" if rising else
              "plateau: the last snapshot is not shown better than the one before it (not shown rising; not shown flat "
              "either)")
    return out


def _table(points: list[dict], path: Path, cfg: CurveConfig) -> None:
    weights = "LeRobot's saved policy" if is_lerobot_run(cfg.run) else "EMA weights"
    lines = [f"# {cfg.run.name}: success on development seeds {cfg.seed}..{cfg.seed + cfg.episodes - 1} "
             "against training samples", "", f"Generated by `scvla curve` ({weights} of each snapshot).", "",
             "| step | samples | train wall time (s) | success | 95% interval | against the previous snapshot "
             "(paired) | length of successes | demo states |", "|---|---|---|---|---|---|---|---|"]
    for p in points:
        ml = "—" if p["mean_length"] is None else f"{p['mean_length']:.0f}"
        wall = "—" if p["train_seconds"] is None else f"{p['train_seconds']:.0f}"
        demo = "—" if "demo_success" not in p else f"{p['demo_success']:.2f}"
        vs = _vs(p) if "vs_previous" in p else "—"
        lines.append(f"| {p['step']} | {p['samples']} | {wall} | {p['success']:.2f} | "
                     f"[{p['ci95'][0]:.2f}, {p['ci95'][1]:.2f}] | {vs} | {ml} | {demo} |")
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")


def _vs(p: dict) -> str:
    v = p["vs_previous"]
    return f"{v['diff']:+.2f} [{v['ci95'][0]:+.2f}, {v['ci95'][1]:+.2f}]"


def _plot(points: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [p["samples"] / 1e3 for p in points]
    y = [p["success"] for p in points]
    lo = [p["success"] - p["ci95"][0] for p in points]
    hi = [p["ci95"][1] - p["success"] for p in points]
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.errorbar(x, y, yerr=[lo, hi], marker="o", capsize=3, label="new states (dev seeds)")
    if all("demo_success" in p for p in points):
        d = [p["demo_success"] for p in points]
        dlo = [p["demo_success"] - p["demo_ci95"][0] for p in points]
        dhi = [p["demo_ci95"][1] - p["demo_success"] for p in points]
        ax.errorbar(x, d, yerr=[dlo, dhi], marker="s", capsize=3, label="its demos' initial states")
        ax.legend(fontsize=7)
    ax.set_xlabel("training samples (thousands)")
    ax.set_ylabel("success")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    write_png_atomic(fig, path, dpi=120)
