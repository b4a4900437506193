"""`scvla report`: rebuild the results tables from the result JSON alone.

Reads every evaluation JSON under a results folder and writes a Markdown report with
our rows next to the paper's (Table 1 success rate, Table 2 completion length, Table 3
SPI ablations). Each of our cells carries its 95% interval and episode count; every
row names its budget, and the JSON files it came from carry command, seed and commit.
"""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

from scvla.io import atomic_path

TASKS = ["StackCube-v1", "PlaceSphere-v1", "LiftPegUpright-v1", "PegInsertionSide-v1"]
SHORT = {"StackCube-v1": "StackCube", "PlaceSphere-v1": "PlaceSphere", "LiftPegUpright-v1": "LiftPegUpright",
         "PegInsertionSide-v1": "PegInsertion"}
# The paper's numbers (reference.md section 3), for comparison only.
PAPER_SUCCESS = {
    "DP (per-task)": [0.88, 1.00, 0.80, 0.40],
    "ACT (per-task)": [0.64, 0.90, 0.46, 0.04],
    "pi0": [0.66, 0.86, 0.48, 0.22],
    "GR00T N1.5": [0.78, 1.00, 0.72, 0.40],
    "SC-VLA (SPI)": [0.96, 1.00, 0.82, 0.50],
    "SC-VLA (SPI, OAR)": [1.00, 1.00, 0.88, 0.56],
}
PAPER_LENGTH = {
    "DP (per-task)": [132, 125, 197, 233],
    "GR00T N1.5": [192, 122, 209, 257],
    "SC-VLA (SPI)": [169, 128, 190, 262],
    "SC-VLA (SPI, OAR)": [158, 110, 189, 173],
}
PAPER_ABLATION_AVG = {"w/o ds": 0.78, "w/o progress": 0.80, "w/o both": 0.72, "full": 0.82}
ROW_NAMES = {"no_both": "flow-matching DiT, no imagination (our GR00T N1.5-style row)",
             "full": "SC-VLA (SPI)", "no_ds": "SPI w/o ds", "no_progress": "SPI w/o progress"}


@dataclass(frozen=True)
class ReportConfig:
    """`scvla report`: tables from result JSON (nothing typed by hand)."""

    results: Path = Path("results")
    out: Path | None = None
    """Default: <results>/README.md."""


def load_results(root: Path) -> list[dict]:
    out = []
    for p in sorted(root.rglob("*.json")):
        try:
            d = json.loads(p.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            continue
        if isinstance(d, dict) and d.get("kind") == "eval":
            d["_path"] = str(p.relative_to(root))
            out.append(d)
    return out


def _row_key(r: dict) -> tuple[str, str, str]:
    pol = r["policy"]
    kind = pol.get("kind", "spi")
    variant = pol.get("ablation", "") if kind == "spi" else pol.get("variant", kind)
    scope = "multi-task" if len(pol.get("tasks") or [r["task"]]) > 1 else "per-task"
    return kind, variant, f"{scope}, {pol.get('budget') or '?'} budget"


def _name(kind: str, variant: str) -> str:
    if kind == "spi":
        return ROW_NAMES.get(variant, f"SPI ({variant})")
    if kind == "residual":
        return "SC-VLA (SPI, OAR)" if variant in ("", "full", "residual") else f"SPI + OAR ({variant})"
    return f"{kind} ({variant})" if variant else kind


def build_tables(results: list[dict]) -> str:
    rows: dict[tuple, dict[str, dict]] = defaultdict(dict)
    for r in results:
        rows[_row_key(r)][r["task"]] = r
    lines = ["## Table 1: success rate (50 episodes, 95% Wilson interval)", "",
             "| method | " + " | ".join(SHORT[t] for t in TASKS) + " | avg |", "|---" * (len(TASKS) + 2) + "|"]
    for name, vals in PAPER_SUCCESS.items():
        lines.append(f"| paper: {name} | " + " | ".join(f"{v:.2f}" for v in vals) + f" | {sum(vals) / 4:.2f} |")
    for (kind, variant, scope), by_task in sorted(rows.items()):
        cells, rates = [], []
        for t in TASKS:
            r = by_task.get(t)
            if r is None:
                cells.append("—")
                continue
            s = r["summary"]
            rates.append(s["success_rate"])
            cells.append(f"{s['success_rate']:.2f} [{s['success_ci95'][0]:.2f}, {s['success_ci95'][1]:.2f}] (n={s['episodes']})")
        avg = f"{sum(rates) / len(rates):.2f}" if len(rates) == len(TASKS) else "—"
        lines.append(f"| ours: {_name(kind, variant)} ({scope}) | " + " | ".join(cells) + f" | {avg} |")
    lines += ["", "## Table 2: mean completion length of successful episodes (steps)", "",
              "| method | " + " | ".join(SHORT[t] for t in TASKS) + " | avg |", "|---" * (len(TASKS) + 2) + "|"]
    for name, vals in PAPER_LENGTH.items():
        lines.append(f"| paper: {name} | " + " | ".join(str(v) for v in vals) + f" | {sum(vals) / 4:.0f} |")
    for (kind, variant, scope), by_task in sorted(rows.items()):
        cells, lens = [], []
        for t in TASKS:
            r = by_task.get(t)
            ml = None if r is None else r["summary"]["mean_length_success"]
            cells.append("—" if ml is None else f"{ml:.0f} (n={r['summary']['successes']})")
            if ml is not None:
                lens.append(ml)
        avg = f"{sum(lens) / len(lens):.0f}" if len(lens) == len(TASKS) else "—"
        lines.append(f"| ours: {_name(kind, variant)} ({scope}) | " + " | ".join(cells) + f" | {avg} |")
    ablations = {v: by for (k, v, sc), by in rows.items() if k == "spi" and sc.startswith("per-task")}
    if ablations:
        lines += ["", "## Table 3: SPI ablations, average success over the four tasks", "",
                  "| variant | paper | ours |", "|---|---|---|"]
        for label, key in (("w/o ds", "no_ds"), ("w/o progress", "no_progress"), ("w/o both", "no_both"),
                           ("full", "full")):
            by = ablations.get(key, {})
            ours = (f"{sum(by[t]['summary']['success_rate'] for t in TASKS) / 4:.2f}"
                    if all(t in by for t in TASKS) else "— (" + ", ".join(SHORT[t] for t in TASKS if t in by) + " done)"
                    if by else "—")
            lines.append(f"| {label} | {PAPER_ABLATION_AVG[label]:.2f} | {ours} |")
    lines += ["", "## Sources", "", "| file | task | policy | budget | train steps | eval seeds | commit |",
              "|---|---|---|---|---|---|---|"]
    for r in results:
        pol, cfg = r["policy"], r.get("config", {})
        code = pol.get("train_code") or r.get("code") or {}
        commit = (code.get("commit") or "?")[:10] + (" (uncommitted changes)" if code.get("dirty") else "")
        lines.append(f"| `{r['_path']}` | {r['task']} | {_name(*_row_key(r)[:2])} | {pol.get('budget')} | "
                     f"{pol.get('steps')} | {cfg.get('seed')}..{cfg.get('seed', 0) + cfg.get('episodes', 0) - 1} | "
                     f"`{commit}` |")
    return "\n".join(lines) + "\n"


def write_report(cfg: ReportConfig) -> Path:
    results = load_results(cfg.results)
    out = cfg.out or cfg.results / "README.md"
    head = ("# Results\n\nGenerated by `scvla report` from the JSON files below (do not edit by hand). "
            "`cpu` budget: 12k Stage I steps of the 1.6M-parameter 128 x 4 DiT on 100 demos (the paper: 50k steps "
            "of GR00T N1.5's 16 x 1536 head on a VLM backbone), state observations, 5 of 16 actions executed, "
            "evaluation seeds 1000000 onwards.\n\n")
    with atomic_path(out) as tmp:
        tmp.write_text(head + build_tables(results))
    print(f"[report] {len(results)} result files -> {out}")
    return out
