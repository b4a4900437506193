"""Learning curves of residual runs (like the paper's Fig. 6), from the CSV logs alone.

    plot_learning_curves({"OAR": "runs/residual/PlaceSphere-v1__full__s0",
                          "w/o guidance": "runs/residual/PlaceSphere-v1__no_guidance_sparse__s0"},
                         "fig6_placesphere.png")

Each run is a run folder (or a CSV file) written by `scvla.train.residual`. Two panels share
the env-step axis: success rate and episode length. source="train" reads episodes.csv and
smooths each run with a moving average over its last `window` episodes; source="eval" reads
eval.csv (deterministic residual at the eval scale; success rate and mean episode length).
`from_step` starts the curves there (the paper plots the main phase only: pass
learning_starts + exploration_steps).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from scvla.io import write_png_atomic

SOURCES = {"train": "episodes.csv", "eval": "eval.csv"}


def read_curve(path: str | Path, source: str = "train", window: int = 20) -> dict[str, np.ndarray]:
    """(env_step, success_rate, length) arrays of one run; train curves are moving averages."""
    if source not in SOURCES:
        raise ValueError(f"source must be one of {sorted(SOURCES)}, got {source!r}")
    path = Path(path)
    if path.is_dir():
        path = path / SOURCES[source]
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    cols = ("env_step", "success_rate", "mean_length") if source == "eval" else ("env_step", "success", "length")
    return curve_from_rows([[float(r[c]) for c in cols] for r in rows], source, window)


def curve_from_rows(rows: list[list[float]], source: str = "train", window: int = 20) -> dict[str, np.ndarray]:
    """Rows of (env_step, success, length): per episode ("train", smoothed here) or per evaluation ("eval")."""
    a = np.asarray(rows, dtype=np.float64).reshape(-1, 3)
    a = a[np.argsort(a[:, 0], kind="stable")]
    step, success, length = a[:, 0], a[:, 1], a[:, 2]
    if source == "train" and len(a):
        cs, cl = np.cumsum(np.r_[0.0, success]), np.cumsum(np.r_[0.0, length])
        hi = np.arange(1, len(a) + 1)
        lo = np.maximum(hi - window, 0)
        success, length = (cs[hi] - cs[lo]) / (hi - lo), (cl[hi] - cl[lo]) / (hi - lo)  # trailing means
    return dict(env_step=step, success_rate=success, length=length)


def plot_learning_curves(runs: dict[str, str | Path | dict], out: str | Path, source: str = "train", window: int = 20,
                         from_step: int = 0, title: str | None = None,
                         ylabels: tuple[str, str] | None = None) -> Path:
    """Success rate and episode length vs env steps, one line per run, saved as a PNG at `out`.
    A run is a run folder / CSV file, or a curve dict from `curve_from_rows` (then `ylabels` says what it holds)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not runs:
        raise ValueError("plot_learning_curves: no runs given")
    fig, (ax_s, ax_l) = plt.subplots(1, 2, figsize=(10, 3.8))
    for label, path in runs.items():
        c = path if isinstance(path, dict) else read_curve(path, source, window)
        keep = c["env_step"] >= from_step
        ax_s.plot(c["env_step"][keep], c["success_rate"][keep], label=label)
        ax_l.plot(c["env_step"][keep], c["length"][keep], label=label)
    what = "eval" if source == "eval" else f"train, last {window} episodes"
    y_s, y_l = ylabels or (f"success rate ({what})", f"episode length ({what})")
    ax_s.set(xlabel="env steps", ylabel=y_s, ylim=(-0.02, 1.02))
    ax_l.set(xlabel="env steps", ylabel=y_l)
    for ax in (ax_s, ax_l):
        ax.grid(alpha=0.3)
    ax_s.legend(loc="best", fontsize="small")
    if title:
        fig.suptitle(title)
    return write_png_atomic(fig, out, dpi=120)


def plot_demo_curves(curves: list[dict], out: str | Path) -> Path:
    """Success against demonstrations per task (`scvla.eval.rows.demo_curves`): one panel per task, one line per
    curve through its points' mean success (log demo axis), each training seed's success as a dot; test-seed
    curves solid, development-seed ones dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not curves:
        raise ValueError("plot_demo_curves: no curves given")
    tasks = list(dict.fromkeys(c["task"] for c in curves))
    fig, axes = plt.subplots(1, len(tasks), figsize=(5.2 * len(tasks), 4.2), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for c in (c for c in curves if c["task"] == task):
            x = [p["demos"] for p in c["points"]]
            line, = ax.plot(x, [p["success_mean"] for p in c["points"]], "-" if c["seeds"] == "test" else "--",
                            marker="o", label=f"{c['seeds']}: {c['method']}, {c['recipe']}")
            for p in c["points"]:
                ax.scatter([p["demos"]] * len(p["success_per_seed"]), p["success_per_seed"], s=10, alpha=0.5,
                           color=line.get_color())
        ax.set(xscale="log", xlabel="demonstrations per task", ylabel="success rate", ylim=(-0.02, 1.02), title=task)
        counts = sorted({p["demos"] for c in curves if c["task"] == task for p in c["points"]})
        ax.set_xticks(counts, [f"{n:,}" for n in counts])
        ax.minorticks_off()
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize="x-small")
    return write_png_atomic(fig, out, dpi=110)
