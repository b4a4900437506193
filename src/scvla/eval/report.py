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
from scvla.rl.config import CPU_TOTAL_STEPS as CPU_RL_STEPS

TASKS = ["StackCube-v1", "PlaceSphere-v1", "LiftPegUpright-v1", "PegInsertionSide-v1"]
SHORT = {"StackCube-v1": "StackCube", "PlaceSphere-v1": "PlaceSphere", "LiftPegUpright-v1": "LiftPegUpright",
         "PegInsertionSide-v1": "PegInsertion"}
# The paper's numbers (reference.md section 3), for comparison only.
PAPER_SUCCESS = {
    "DP (multi-task)": [0.46, 0.90, 0.10, 0.00],
    "DP (per-task)": [0.88, 1.00, 0.80, 0.40],
    "ACT (multi-task)": [0.50, 0.88, 0.60, 0.12],
    "ACT (per-task)": [0.64, 0.90, 0.46, 0.04],
    "pi0": [0.66, 0.86, 0.48, 0.22],
    "GR00T N1.5": [0.78, 1.00, 0.72, 0.40],
    "SC-VLA (SPI)": [0.96, 1.00, 0.82, 0.50],
    "SC-VLA (SPI, OAR)": [1.00, 1.00, 0.88, 0.56],
}
PAPER_LENGTH = {
    "DP (multi-task)": [162, 146, 202, 800],
    "DP (per-task)": [132, 125, 197, 233],
    "ACT (multi-task)": [148, 131, 207, 250],
    "ACT (per-task)": [198, 126, 203, 230],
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
    variant = (pol.get("ablation", "") if kind == "spi" else pol.get("policy_type", "") if kind == "lerobot"
               else pol.get("variant", kind))
    scope = "multi-task" if len(pol.get("tasks") or [r["task"]]) > 1 else "per-task"
    scope = f"{scope}, {pol.get('budget') or '?'} budget"
    if kind == "residual":
        default = CPU_RL_STEPS.get(r["task"]) if pol.get("budget") == "cpu" else None
        if pol.get("steps") != default:  # shortened runs (e.g. the Fig. 6 ablations) get their own rows
            scope += f", {pol.get('steps') // 1000}k RL steps"
    return kind, variant, scope


def _name(kind: str, variant: str) -> str:
    if kind == "spi":
        return ROW_NAMES.get(variant, f"SPI ({variant})")
    if kind == "lerobot":
        return {"diffusion": "Diffusion Policy (LeRobot)", "act": "ACT (LeRobot)"}.get(variant, f"LeRobot {variant}")
    if kind == "residual":
        return "SC-VLA (SPI, OAR)" if variant in ("", "full", "residual") else f"SPI + OAR ({variant})"
    return f"{kind} ({variant})" if variant else kind


ROW_ORDER = {("lerobot", "diffusion"): -2, ("lerobot", "act"): -1, ("spi", "no_both"): 0, ("spi", "full"): 1, ("residual", "full"): 2, ("spi", "no_ds"): 3,
             ("spi", "no_progress"): 4}


def _sorted_rows(rows: dict) -> list:
    return sorted(rows.items(), key=lambda kv: (ROW_ORDER.get(kv[0][:2], 9), kv[0]))


def build_tables(results: list[dict]) -> str:
    rows: dict[tuple, dict[str, dict]] = defaultdict(dict)
    for r in results:
        rows[_row_key(r)][r["task"]] = r
    lines = ["## Table 1: success rate (50 episodes, 95% Wilson interval)", "",
             "| method | " + " | ".join(SHORT[t] for t in TASKS) + " | avg |", "|---" * (len(TASKS) + 2) + "|"]
    for name, vals in PAPER_SUCCESS.items():
        lines.append(f"| paper: {name} | " + " | ".join(f"{v:.2f}" for v in vals) + f" | {sum(vals) / 4:.2f} |")
    for (kind, variant, scope), by_task in _sorted_rows(rows):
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
    for (kind, variant, scope), by_task in _sorted_rows(rows):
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
        lines += ["", "## Table 3: SPI ablations, success rate per task and average (paper: average only)", "",
                  "| variant | paper avg | " + " | ".join(SHORT[t] for t in TASKS) + " | ours avg |",
                  "|---" * (len(TASKS) + 3) + "|"]
        for label, key in (("w/o ds", "no_ds"), ("w/o progress", "no_progress"), ("w/o both", "no_both"),
                           ("full", "full")):
            by = ablations.get(key, {})
            cells = [f"{by[t]['summary']['success_rate']:.2f}" if t in by else "—" for t in TASKS]
            avg = (f"{sum(by[t]['summary']['success_rate'] for t in TASKS) / 4:.2f}"
                   if all(t in by for t in TASKS) else "—")
            lines.append(f"| {label} | {PAPER_ABLATION_AVG[label]:.2f} | " + " | ".join(cells) + f" | {avg} |")
    lines += fig6_section(results)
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


FIG6_LABELS = {"full": "SC-VLA (OAR)", "no_guidance+sparse": "w/o guidance reward (sparse r_env)",
               "no_guidance": "w/o guidance reward", "constant_eta": "constant guidance weight"}


def _fig6_groups(results: list[dict]) -> dict[str, list[dict]]:
    """Per task, the residual runs whose learning curves are embedded, when there are at least two."""
    groups: dict[str, list[dict]] = defaultdict(list)
    for r in results:
        if r["policy"].get("kind") == "residual" and (r["policy"].get("curves") or {}).get("train"):
            groups[r["task"]].append(r)
    return {t: sorted(g, key=lambda r: (r["policy"]["variant"] != "full", r["policy"]["variant"],
                                        r["policy"]["steps"]))
            for t, g in sorted(groups.items()) if len(g) >= 2}


def _fig6_label(r: dict) -> str:
    pol = r["policy"]
    return f"{FIG6_LABELS.get(pol['variant'], pol['variant'])}, {pol['steps'] // 1000}k"


def fig6_section(results: list[dict]) -> list[str]:
    groups = _fig6_groups(results)
    if not groups:
        return []
    lines = ["", "## Fig. 6: OAR ablations (learning curves: trailing mean of 20 training episodes)", "",
             "| task | variant | RL steps | eval success (50 ep.) | completion length | full OAR run at the same "
             "step (its periodic eval) | figure |", "|---|---|---|---|---|---|---|"]
    for task, group in groups.items():
        full = next((r for r in group if r["policy"]["variant"] == "full"), None)
        for r in group:
            s = r["summary"]
            ml = "—" if s["mean_length_success"] is None else f"{s['mean_length_success']:.0f}"
            fig = f"![](figures/fig6_{task}.png)" if r is group[0] else ""
            same = "—"
            if full is not None and r is not full and (full["policy"].get("curves") or {}).get("eval"):
                before = [row for row in full["policy"]["curves"]["eval"]["rows"] if row[0] <= r["policy"]["steps"]]
                if before:
                    same = f"{before[-1][1]:.2f} at {before[-1][0]:.0f} steps"
            lines.append(f"| {SHORT.get(task, task)} | {FIG6_LABELS.get(r['policy']['variant'], r['policy']['variant'])} "
                         f"| {r['policy']['steps']} | {s['success_rate']:.2f} [{s['success_ci95'][0]:.2f}, "
                         f"{s['success_ci95'][1]:.2f}] | {ml} | {same} | {fig} |")
    return lines


def write_figures(results: list[dict], root: Path) -> list[Path]:
    """results/figures/fig6_<task>.png from the curves embedded in the residual result JSON."""
    from scvla.eval.plots import curve_from_rows, plot_learning_curves

    out = []
    for task, group in _fig6_groups(results).items():
        runs = {_fig6_label(r): curve_from_rows(r["policy"]["curves"]["train"]["rows"], "train") for r in group}
        out.append(plot_learning_curves(runs, root / "figures" / f"fig6_{task}.png",
                                        title=f"{task}: OAR ablations (cpu budget)"))
    return out


def write_report(cfg: ReportConfig) -> Path:
    results = load_results(cfg.results)
    out = cfg.out or cfg.results / "README.md"
    figures = write_figures(results, out.parent)
    head = ("# Results\n\nGenerated by `scvla report` from the JSON files below (do not edit by hand). "
            "`cpu` budget: 12k Stage I steps of the 1.6M-parameter 128 x 4 DiT on 100 demos (the paper: 50k steps "
            "of GR00T N1.5's 16 x 1536 head on a VLM backbone), state observations, 5 of 16 actions executed; "
            "Stage II `cpu` budget: 40k env steps (LiftPegUpright 48k; the paper 0.5M-3M) at batch 256 (paper 1024), "
            "Table 8's other settings; Fig. 6 ablation runs 16k env steps; LeRobot baselines (`scvla train-lerobot`, "
            "LeRobot 0.4.4's own training and policies, state mode, the paper's horizons: DP 2 frames in, 16 out, 8 "
            "executed; ACT 1 in, 50 out, 20 executed) `cpu` budget: 1.5k steps of batch 32 (the paper 200k of 64), "
            "DP U-Net widths [64,128,256] with 10 DDIM steps, ACT width 256 / 1024 with 2 encoder layers and lr 1e-4 "
            "(each change is also in the result JSON); evaluation seeds 1000000 onwards, 50 episodes. "
            "`scvla reproduce --profile cpu` re-runs all of it. Demonstrations are re-drawn whenever they are re-made "
            "(ManiSkill's motion planner is not seedable), so rows trained at different commits may come from "
            "different draws of 100 demos; `demos/` holds the manifests of the latest draw.\n\n")
    with atomic_path(out) as tmp:
        tmp.write_text(head + build_tables(results))
    print(f"[report] {len(results)} result files, {len(figures)} figures -> {out}")
    return out
