"""What a user reads to see whether Stage II is working: one row per logging period, TensorBoard and a plot.

Every `training_freq` env steps the residual run averages what happened since the last row and writes it
to `<run>/diagnostics.csv` (append-only, cut back to the resumed step on resume) and to TensorBoard under
`diagnostics/`; at the end (and on demand: `plot_diagnostics(run)`) `<run>/diagnostics.png` draws them:

    critic        qf_loss, q_mean (mean Q of the replayed actions), alpha
    residual      a_res_abs_mean, a_res_abs_max (|a_res| before the scale lambda), lam
    reward        guide (the cosine r_guide), guide_term (eta w_guide r_guide), env (r_env), total
    imagination   ds_align_err_m: |P after `execute` steps - P_goal|, the distance between where the base's
                  imagination said the TCP would be and where it went (grows if the residual fights it)
    outcome       train_success, train_length (the latest 20 training episodes)
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from scvla.io import write_png_atomic

FIELDS = ("env_step", "lam", "qf_loss", "q_mean", "alpha", "a_res_abs_mean", "a_res_abs_max", "guide", "guide_term",
          "env", "total", "ds_align_err_m", "train_success", "train_length")
FILE, PLOT = "diagnostics.csv", "diagnostics.png"


class Diagnostics:
    """Accumulates values between rows; `row(step)` averages (maxima for *_max) and returns the row."""

    def __init__(self):
        self._acc: dict[str, list[float]] = {}

    def add(self, name: str, value) -> None:
        self._acc.setdefault(name, []).append(float(np.max(value) if name.endswith("_max") else np.mean(value)))

    def row(self, step: int, **fixed) -> dict:
        out = {k: "" for k in FIELDS}
        for k, v in self._acc.items():
            if k in out:
                out[k] = float(np.max(v) if k.endswith("_max") else np.mean(v))
        out.update({k: v for k, v in fixed.items() if k in out}, env_step=step)
        self._acc = {}
        return out


def read_diagnostics(run: Path) -> dict[str, np.ndarray]:
    with open(Path(run) / FILE, newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) if r.get(k) not in ("", None) else np.nan for r in rows]) for k in FIELDS}


def plot_diagnostics(run: Path, title: str | None = None) -> Path:
    """<run>/diagnostics.png: the panels of the module docstring against env steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = read_diagnostics(run)
    x = d["env_step"] / 1e3
    panels = [("critic loss", ["qf_loss"]), ("mean Q", ["q_mean"]), ("alpha", ["alpha"]),
              ("|a_res| (before lambda)", ["a_res_abs_mean", "a_res_abs_max"]), ("lambda", ["lam"]),
              ("reward terms (per step)", ["guide", "guide_term", "env", "total"]),
              ("ds_hat alignment error (m)", ["ds_align_err_m"]), ("training success (last 20)", ["train_success"]),
              ("training length (last 20)", ["train_length"])]
    fig, axes = plt.subplots(3, 3, figsize=(12, 8), sharex=True)
    for ax, (name, keys) in zip(axes.flat, panels):
        for k in keys:
            ax.plot(x, d[k], label=k, lw=1)
        ax.set_title(name, fontsize=9)
        ax.grid(alpha=0.3)
        if len(keys) > 1:
            ax.legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("env steps (thousands)")
    fig.suptitle(title or Path(run).name, fontsize=10)
    return write_png_atomic(fig, Path(run) / PLOT, dpi=100)
