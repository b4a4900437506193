"""`scvla report`: rebuild the results tables from the result JSON alone.

Reads every evaluation JSON under a results folder and writes a Markdown report with
our rows next to the paper's (Table 1 success rate, Table 2 completion length, Table 3
SPI ablations). Each of our cells carries its 95% interval and episode count; every
row names its budget, and the JSON files it came from carry command, seed and commit.
This module renders; the rows, their statistics and the paired comparisons are `scvla.eval.rows`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from scvla import checks
from scvla.eval.plots import curve_from_rows, plot_demo_curves, plot_learning_curves
from scvla.eval.rows import (CONTROLS, SHORT, TASKS, Row, Scope, batch_of, collect_rows, comparisons, demo_curves,
                             dev_comparisons, execute_of, fig6_groups, generalisation_gap, in_tables, is_final,
                             load_results, period_note, recipe_comparisons, row_key, sorted_rows, summary, table8_comparisons)
from scvla.io import atomic_path
from scvla.profiles import PROFILES
from scvla.runfolder.variants import LABELS as VARIANT_LABELS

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
    """Folder of result JSON (made by `scvla eval`), searched recursively."""
    out: Path | None = None
    """Default: <results>/README.md."""

    def __post_init__(self):
        checks.input_dir("--results", self.results, "results folder")
        out = self.out_path()
        checks.output_path("--out", out, "file")
        checks.output_path("--out", out.parent / "figures", "dir")

    def out_path(self) -> Path:
        return self.results / "README.md" if self.out is None else self.out


def _name(kind: str, variant: str) -> str:
    if kind == "spi":
        return ROW_NAMES.get(variant, f"SPI ({variant})")
    if kind == "lerobot":
        return {"diffusion": "Diffusion Policy (LeRobot)", "act": "ACT (LeRobot)"}.get(variant, f"LeRobot {variant}")
    if kind == "residual":
        for control in CONTROLS:
            if variant.endswith(f"_{control}"):
                return f"control: {_name(kind, variant.removesuffix(f'_{control}'))}, residual {control}"
        return "SC-VLA (SPI, OAR)" if variant in ("", "full", "residual") else f"SPI + OAR ({variant})"
    return f"{kind} ({variant})" if variant else kind


def _cell(row: Row) -> str:
    st = row.stats()
    n = f"n={st['episodes']}" if len(st["seeds"]) == 1 else f"{len(st['seeds'])} seeds x {st['episodes'] // len(st['seeds'])}"
    return f"{st['success_mean']:.2f} [{st['success_ci95'][0]:.2f}, {st['success_ci95'][1]:.2f}] ({n})"


def _p(p: float) -> str:
    return "< 0.001" if p < 0.001 else f"= {p:.3f}"


def build_tables(results: list[dict]) -> str:
    results = [r for r in results if is_final(r)]
    rows = collect_rows(results)
    lines = ["## Table 1: success rate (50 episodes, 95% Wilson interval)", "",
             "| method | " + " | ".join(SHORT[t] for t in TASKS) + " | avg |", "|---" * (len(TASKS) + 2) + "|"]
    for name, vals in PAPER_SUCCESS.items():
        lines.append(f"| paper: {name} | " + " | ".join(f"{v:.2f}" for v in vals) + f" | {sum(vals) / 4:.2f} |")
    for (kind, variant, scope), by_task in sorted_rows(rows):
        cells, rates = [], []
        for t in TASKS:
            row = by_task.get(t)
            if row is None:
                cells.append("—")
                continue
            rates.append(row.stats()["success_mean"])
            cells.append(_cell(row))
        avg = f"{sum(rates) / len(rates):.2f}" if len(rates) == len(TASKS) else "—"
        lines.append(f"| ours: {_name(kind, variant)} ({scope}) | " + " | ".join(cells) + f" | {avg} |")
    lines += ["", "## Table 2: mean completion length of successful episodes (steps)", "",
              "| method | " + " | ".join(SHORT[t] for t in TASKS) + " | avg |", "|---" * (len(TASKS) + 2) + "|"]
    for name, vals in PAPER_LENGTH.items():
        lines.append(f"| paper: {name} | " + " | ".join(str(v) for v in vals) + f" | {sum(vals) / 4:.0f} |")
    for (kind, variant, scope), by_task in sorted_rows(rows):
        cells, lens = [], []
        for t in TASKS:
            row = by_task.get(t)
            ml = None if row is None else row.stats()["length_mean"]
            n_succ = 0 if row is None else sum(sum(s.success.values()) for s in row.seeds)
            cells.append("—" if ml is None else f"{ml:.0f} (n={n_succ})")
            if ml is not None:
                lens.append(ml)
        avg = f"{sum(lens) / len(lens):.0f}" if len(lens) == len(TASKS) else "—"
        lines.append(f"| ours: {_name(kind, variant)} ({scope}) | " + " | ".join(cells) + f" | {avg} |")
    lines += milestone_section(rows)
    lines += compute_section(rows)
    # one block of ablation rows per per-task recipe (scope): rows of different recipes or data are never merged, and
    # the paper's protocol (the shortest scope, nothing beyond the paper) comes first
    ablations: dict[Scope, dict] = {}
    for (k, v, sc), by in rows.items():
        if k == "spi" and sc.tasks == "per-task":
            ablations.setdefault(sc, {})[v] = by
    if ablations:
        lines += ["", "## Table 3: SPI ablations, success rate per task and average (paper: average only)", "",
                  "| variant | paper avg | " + " | ".join(SHORT[t] for t in TASKS) + " | ours avg |",
                  "|---" * (len(TASKS) + 3) + "|"]
        scopes = sorted(ablations, key=lambda s: (len(s.notes), s))
        paper = [sc for sc in scopes if not sc.notes]  # nothing beyond the paper's protocol
        for sc in scopes:
            unnamed = paper == [sc]  # the one paper-protocol block lists every variant, under the paper's names
            for label, key in (("w/o ds", "no_ds"), ("w/o progress", "no_progress"), ("w/o both", "no_both"),
                               ("full", "full")):
                if not unnamed and key not in ablations[sc]:  # other recipes list the variants they have
                    continue
                by = {t: row.stats()["success_mean"] for t, row in ablations[sc].get(key, {}).items()}
                cells = [f"{by[t]:.2f}" if t in by else "—" for t in TASKS]
                avg = f"{sum(by[t] for t in TASKS) / 4:.2f}" if all(t in by for t in TASKS) else "—"
                name = label if unnamed else f"{label} ({sc.setting})"
                lines.append(f"| {name} | {PAPER_ABLATION_AVG[label]:.2f} | " + " | ".join(cells) + f" | {avg} |")
    comps, refused = comparisons(rows)
    comps = comps + recipe_comparisons(rows)
    lines += ["", "## Paired comparisons (the paper's claims)", "",
              "Paired by training seed and evaluation seed; 95% interval from a two-level bootstrap (seeds, then "
              "episodes); p from a sign-flip randomisation test within pairs, which treats every pair alike and so "
              "asks only whether these checkpoints differ on these episodes: the interval alone carries "
              "seed-to-seed spread, hence a verdict needs both. *reproduced*: interval above 0 and "
              "p < 0.05; *contradicted*: below 0 and p < 0.05; otherwise *not shown*, and always *not shown* with "
              "one paired training seed (its interval holds no seed-to-seed spread).", ""]
    if comps:
        lines += ["| claim | task | A - B | 95% interval | p | seeds | verdict | length A - B where both succeed "
                  "[95%], p (pairs) |", "|---|---|---|---|---|---|---|---|"]
        for c in comps:
            ln = ("-" if c["length_diff"] is None else f"{c['length_diff']:+.1f} [{c['length_ci95'][0]:+.1f}, "
                  f"{c['length_ci95'][1]:+.1f}], p {_p(c['length_p_value'])} ({c['length_pairs']})")
            extra = c.get("setting", "").split(", ", 1)[1] if ", " in c.get("setting", "") else ""
            claim = c["claim"] + (f" ({extra})" if extra else "")  # rows made under another setting say which
            lines.append(f"| {c['a']} vs {c['b']}: {claim} | {SHORT[c['task']]} | {c['diff']:+.2f} | "
                         f"[{c['ci95'][0]:+.2f}, {c['ci95'][1]:+.2f}] | {c['p_value']:.3f} | {c['seeds']} | "
                         f"**{c['verdict']}** | {ln} |")
    else:
        lines.append("No comparison can be made yet: no two rows share a recorded demonstration set.")
    if refused:
        lines += ["", "Refused (rows trained on other demonstrations are not compared):", ""]
        lines += [f"- {x}" for x in refused]
    left = [(row, x) for _, by_task in sorted_rows(rows) for row in by_task.values() for x in row.left_out]
    if left:
        lines += ["", "Left out of their rows (a row never pools demo sets: it keeps the shipped set's seeds, "
                  "`datasets/`, else the set with the most; `scvla reproduce` re-runs these on it):", ""]
        lines += [f"- `{x['_path']}`: trained on {x['policy'].get('demo_hash')}, the row on {row.demo_hash}"
                  for row, x in left]
    lines += fig6_section(results)
    lines += ["", "## Sources", "", "| file | task | policy | budget | train steps | train seed | demo hash | eval seeds "
              "| trained at | evaluated at |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        pol, cfg = r["policy"], r.get("config", {})
        lines.append(f"| `{r['_path']}` | {r['task']} | {_name(*row_key(r)[:2])} | {pol.get('budget')} | "
                     f"{pol.get('steps')} | {pol.get('train_seed', '42 (not recorded)')} | "
                     f"{pol.get('demo_hash') or 'not recorded'} | "
                     f"{cfg.get('seed')}..{cfg.get('seed', 0) + cfg.get('episodes', 0) - 1} | "
                     f"{_commit(pol.get('train_code'))} | {_commit(r.get('code'))} |")
    return "\n".join(lines) + "\n"


def _commit(code: dict | None) -> str:
    """A code record (`scvla.provenance.code_version`) as the report names it: its commit, and whether it was dirty."""
    if not code or not code.get("commit"):
        return "not recorded"
    return f"`{code['commit'][:10]}`" + (" (uncommitted changes)" if code.get("dirty") else "")


def milestone_section(rows: dict[tuple, dict[str, Row]]) -> list[str]:
    """Where episodes stop: per row and task, the fraction of episodes reaching each milestone of the task
    (`scvla.envs.milestones`), beside the success rate; only rows whose every seed recorded them."""
    lines = []
    for (kind, variant, scope), by_task in sorted_rows(rows):
        for t in TASKS + sorted(set(by_task) - set(TASKS)):
            row = by_task.get(t)
            reached = None if row is None else row.milestones()
            if reached is None:
                continue
            marks = ", ".join(f"{k} {v:.2f}" for k, v in reached.items()) or "-"
            lines.append(f"| ours: {_name(kind, variant)} ({scope}) | {SHORT.get(t, t)} | {len(row.results)} | "
                         f"{marks} | {row.stats()['success_mean']:.2f} |")
    if not lines:
        return []
    return ["", "## Where episodes stop: task milestones reached (fraction of episodes, mean over seeds)", "",
            "Each milestone counts an episode that reached it at any step (`scvla.envs.milestones`): StackCube "
            "grasped / red cube on green, PlaceSphere grasped / on the target, LiftPegUpright grasped / upright, "
            "PegInsertionSide grasped / lined up with the hole. A gap between the last milestone and success is "
            "where the failures stop.", "",
            "| method | task | seeds | milestones reached | success |", "|---|---|---|---|---|"] + lines


def compute_section(rows: dict[tuple, dict[str, Row]]) -> list[str]:
    """What each Stage I and LeRobot row cost to train: optimiser steps x batch = samples seen, and the mean wall time
    of one training, beside the paper's budgets (issue 32: "report each row's training compute beside ours")."""
    lines = []
    for (kind, variant, scope), by_task in sorted_rows(rows):
        if kind not in ("spi", "lerobot"):
            continue
        cells: dict[tuple, list[str]] = {}
        for t in TASKS + sorted(set(by_task) - set(TASKS)):
            row = by_task.get(t)
            if row is None:
                continue
            steps = sorted({r["policy"].get("steps") for r in row.results if r["policy"].get("steps") is not None})
            batches = {batch_of(r) for r in row.results}
            secs = [r["policy"]["train_seconds"] for r in row.results if r["policy"].get("train_seconds")]
            batch = {b for b, _ in batches}
            if len(steps) != 1 or len(batch) != 1 or None in batch:
                shape, samples = "mixed or unrecorded", "—"
            else:
                b = next(iter(batch))
                recorded = all(rec for _, rec in batches)
                shape = f"{steps[0]:,} x {b}" + ("" if recorded else " (the budget's batch)")
                samples = f"{steps[0] * b / 1e6:.2f}M"
            wall = f"{sum(secs) / len(secs) / 3600:.1f} h" if secs else "—"
            if secs and len(secs) < len(row.results):
                wall += f" ({len(secs)} of {len(row.results)} recorded)"
            cells.setdefault((len(row.results), shape, samples, wall), []).append(SHORT.get(t, t))
        for (n, shape, samples, wall), tasks in cells.items():  # tasks that cost the same share a line
            lines.append(f"| ours: {_name(kind, variant)} ({scope}) | {', '.join(tasks)} | {n} | {shape} | {samples} "
                         f"| {wall} |")
    if not lines:
        return []
    paper = PROFILES["paper"]
    return ["", "## Training compute per row (Stage I and the LeRobot baselines)", "",
            f"Samples seen = optimiser steps x batch size; wall time: one training's mean over the row's seeds, on "
            f"the machine that trained it (this project's: a 2-core CPU, one training per core), with whatever ran "
            f"beside it, so compare samples rather than hours; `—`: not recorded. The paper: Stage I "
            f"{paper.base.steps:,} x {paper.base.batch_size} = {paper.base.steps * paper.base.batch_size / 1e6:.2f}M "
            f"samples of a 16 x 1536 head on a pretrained VLM; DP and ACT {paper.lerobot.steps:,} x "
            f"{paper.lerobot.batch_size} = {paper.lerobot.steps * paper.lerobot.batch_size / 1e6:.1f}M samples.", "",
            "| method | tasks | seeds | steps x batch | samples | wall time per training |",
            "|---|---|---|---|---|---|"] + lines


def demo_curve_section(curves: list[dict], root: Path) -> list[str]:
    """Success against the number of demonstrations per task (`demo_curves`), one line per curve, and its figure."""
    if not curves:
        return []
    lines = ["", "## Success against the number of demonstrations (Stage I, beyond the paper's 100)", "",
             "Bases whose recipe differs only in the number of demonstrations per task and in the training samples "
             "fitted to them (steps x batch, in brackets). Test seeds: the tables' rows, mean over training seeds "
             "[95% interval]; development seeds (3,000,000 on, recipe choices): each training seed's success, in "
             "seed order. Whether a step up is an effect is read from the paired comparisons, not from this table.",
             "", "| seeds | method | recipe | task | demos: success (samples) |", "|---|---|---|---|---|"]
    for c in curves:
        cells = []
        for p in c["points"]:
            samples = "?" if p["samples"] is None else f"{p['samples'] / 1e3:.0f}k"
            if c["seeds"] == "test":
                lo, hi = p["success_ci95"]
                value = f"{p['success_mean']:.2f} [{lo:.2f}, {hi:.2f}] ({len(p['train_seeds'])} seeds, {samples})"
            else:
                per = " / ".join(f"{v:.2f}" for v in p["success_per_seed"])
                value = f"{per} (s{', s'.join(map(str, p['train_seeds']))}; {samples})"
            cells.append(f"{p['demos']:,}: {value}")
        lines.append(f"| {c['seeds']} | {_name(c['kind'], c['variant'])} | {c['recipe']} | "
                     f"{SHORT.get(c['task'], c['task'])} | {' -> '.join(cells)} |")
    figure = root / "figures" / "demo_curves.png"
    if figure.exists():
        lines += ["", f"![]({figure.relative_to(root).as_posix()})"]
    return lines + [""]


FIG6_LABELS = VARIANT_LABELS


def _fig6_name(r: dict) -> str:
    """Variant, execution period and base seed: two full runs on the seed-42 and seed-43 bases are two lines."""
    pol = r["policy"]
    seed = f", base s{pol['train_seed']}" if pol.get("train_seed") is not None else ""
    return f"{FIG6_LABELS.get(pol['variant'], pol['variant'])}{period_note(r)}{seed}"


def _fig6_label(r: dict) -> str:
    return f"{_fig6_name(r)}, {r['policy']['steps'] // 1000}k"


def fig6_section(results: list[dict]) -> list[str]:
    groups = fig6_groups(results)
    if not groups:
        return []
    lines = ["", "## Fig. 6: OAR ablations (learning curves: trailing mean of 20 training episodes)", "",
             "| task | variant | RL steps | eval success (50 ep.) | completion length | full OAR run at the same "
             "step (its periodic eval) | figure |", "|---|---|---|---|---|---|---|"]
    for task, group in groups.items():
        for r in group:
            full = next((f for f in group if f["policy"]["variant"] == "full" and execute_of(f) == execute_of(r)
                         and f["policy"].get("train_seed") == r["policy"].get("train_seed")),
                        None)  # the full run under the same execution period, on the same base
            s = r["summary"]
            ml = "—" if s["mean_length_success"] is None else f"{s['mean_length_success']:.0f}"
            fig = f"![](figures/fig6_{task}.png)" if r is group[0] else ""
            same = "—"
            if full is not None and r is not full and (full["policy"].get("curves") or {}).get("eval"):
                before = [row for row in full["policy"]["curves"]["eval"]["rows"] if row[0] <= r["policy"]["steps"]]
                if before:
                    same = f"{before[-1][1]:.2f} at {before[-1][0]:.0f} steps"
            lines.append(f"| {SHORT.get(task, task)} | {_fig6_name(r)} "
                         f"| {r['policy']['steps']} | {s['success_rate']:.2f} [{s['success_ci95'][0]:.2f}, "
                         f"{s['success_ci95'][1]:.2f}] | {ml} | {same} | {fig} |")
    return lines


def write_figures(results: list[dict], root: Path) -> list[Path]:
    """results/figures/fig6_<task>.png from the curves embedded in the residual result JSON."""
    out = []
    for task, group in fig6_groups(results).items():
        runs = {_fig6_label(r): curve_from_rows(r["policy"]["curves"]["train"]["rows"], "train") for r in group}
        out.append(plot_learning_curves(runs, root / "figures" / f"fig6_{task}.png",
                                        title=f"{task}: OAR ablations (cpu budget)"))
    return out


def dev_section(root: Path) -> list[str]:
    """The development-seed learning curves (`scvla curve`) under <results>/dev: they chose recipes, they are
    not results; listed so a reader sees what training compute bought."""
    curves = sorted((root / "dev").glob("*/curve.json")) if (root / "dev").is_dir() else []
    if not curves:
        return []
    lines = ["", "## Development seeds: what training compute buys (`scvla curve`, not final rows)", "",
             "| run | task | eval seeds | training samples -> success (95% interval) | last snapshot against the one "
             "before it (paired) | table | plot |", "|---|---|---|---|---|---|---|"]
    for path in curves:
        try:
            c = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            continue
        pts = ", ".join(f"{p['samples'] / 1e3:.0f}k: {p['success']:.2f} [{p['ci95'][0]:.2f}, {p['ci95'][1]:.2f}]"
                        for p in sorted(c["points"], key=lambda p: p["samples"]))
        rel = path.parent.relative_to(root)
        last = max(c["points"], key=lambda p: p["samples"]).get("vs_previous")
        trend = "—" if last is None else (f"{last['diff']:+.2f} [{last['ci95'][0]:+.2f}, {last['ci95'][1]:+.2f}]: "
                                          + ("still rising" if last["rising"] else "plateau (not shown rising)"))
        lines.append(f"| {c['run']} | {c['task']} | {c['seeds'][0]}..{c['seeds'][1]} | {pts} | {trend} | "
                     f"[curve.md]({rel}/curve.md) | ![]({rel}/curve.png) |")
    return lines + [""]


def dev_milestone_section(results: list[dict]) -> list[str]:
    """Development-seed evaluations that recorded task milestones (`scvla.envs.milestones`), one line each."""
    lines = []
    for r in sorted(results, key=lambda r: r["_path"]):
        reached = r.get("summary", {}).get("milestones_reached")
        if not reached or Path(r["_path"]).parts[0] != "dev":
            continue
        marks = ", ".join(f"{k} {v:.2f}" for k, v in reached.items())
        lo = r.get("config", {}).get("seed", 0)
        n = r["summary"]["episodes"]
        failed = round(n * (1 - r["summary"]["success_rate"]))
        at_end = r["summary"].get("failures_at_end")  # evaluations since `milestones_at_end`; older ones: "-"
        end = "-" if at_end is None else f"{failed}: " + ", ".join(f"{k} {v:.2f}" for k, v in at_end.items())
        lines.append(f"| `{r['_path']}` | {SHORT.get(r['task'], r['task'])} | {lo}..{lo + n - 1} "
                     f"| {marks} | {end} | {r['summary']['success_rate']:.2f} |")
    if not lines:
        return []
    return ["", "## Development seeds: where episodes stop (task milestones reached, fraction of episodes)", "",
            "*Failures at their last step*: how many episodes failed, and the fraction of them in which each milestone "
            "still holds at the step limit (StackCube: `grasped`, still holding the red cube; `on_cube_b`, it rests "
            "on the green cube, yet the episode failed: not let go, or not at rest).", "",
            "| file | task | eval seeds | milestones reached | failures at their last step | success |",
            "|---|---|---|---|---|---|"] + lines + [""]


def dev_comparison_section(rows: list[dict]) -> list[str]:
    if not rows:
        return []
    fmt = lambda v: "-" if v is None else f"{v:.0f}"  # noqa: E731
    lines = ["", "## Development seeds: design choices against their base (paired by evaluation seed, not final rows)",
             "", "| study | option | task | eval seeds | success (option / base) | difference [95%] | p | "
             "length of successes (option / base) |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['study']} | {r['option']} | {r['task']} | {r['seeds'][0]}..{r['seeds'][1]} | "
                     f"{r['success']:.2f} / {r['base_success']:.2f} | {r['diff']:+.2f} [{r['ci95'][0]:+.2f}, "
                     f"{r['ci95'][1]:+.2f}] | {r['p_value']:.2f} | {fmt(r['length'])} / {fmt(r['base_length'])} |")
    return lines + [""]


def diagnosis_section(root: Path) -> list[str]:
    """`scvla diagnose --out <results>/<any>/diagnosis.json`: why each Stage II run does or does not help."""
    lines = []
    for path in sorted(root.rglob("diagnosis.json")):
        try:
            d = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            continue
        if not isinstance(d, dict) or d.get("kind") != "diagnosis":
            continue
        if not lines:
            lines = ["", "## Stage II diagnosis: why OAR does or does not move its base (`scvla diagnose`)", "",
                     "Main phase of each run. Reward shares are of the per-step magnitude; 'Q over residuals' is the "
                     "std of min(Q1, Q2) over random a_res at replayed states, against the critic's one-step TD "
                     "error there; 'action change' is lambda_eval |a_res| at evaluation against the spread of the "
                     "base's own actions (position dimensions); 'cos' is between the residual's position part and "
                     "the imagined motion R_t ds_hat (the base's own action's in brackets).", "",
                     "| run | base's demo set | env steps | penalty / guide / env share | Q over residuals / TD error | "
                     "position action change / base spread | cos to imagination | file |",
                     "|---|---|---|---|---|---|---|---|"]
        for r in d.get("runs", []):
            c, w = r["critic"], r.get("reward") or {}
            sh = w.get("share", {})
            shares = "-" if not sh else f"{sh['penalty']:.0%} / {sh['guide_term']:.0%} / {sh['env']:.0%}"
            change, spread = sum(c["eval_action_change"][:3]) / 3, sum(c["base_action_std"][:3]) / 3  # position
            cos = ("-" if c.get("a_res_imagination_cos") is None else
                   f"{c['a_res_imagination_cos']:+.2f} ({c['a_base_imagination_cos']:+.2f})")
            demos = (r.get("demo_hash") or "unrecorded")[:23]  # run folders are re-made under one name
            lines.append(f"| {r['run']} | {demos} | {r['steps']} | {shares} | {c['q_std_over_residuals']:.3f} / "
                         f"{c['td_error_rms']:.3f} | {change:.4f} / {spread:.3f} ({change / max(spread, 1e-12):.1%}) | "
                         f"{cos} | {path.relative_to(root)} |")
    return lines + [""] if lines else []


def gap_section(results: list[dict]) -> list[str]:
    gaps = generalisation_gap(results)
    if not gaps:
        return []
    lines = ["", "## Generalisation: the demos' own initial states against new ones (`scvla eval --states demos`)", "",
             "The same weights from the initial states of the demonstrations they were trained on, and from new test "
             "states: a large gap is a policy that memorises its demos instead of generalising from them.", "",
             "| task | policy | train seed | demo states | new states (test seeds) | gap | source |",
             "|---|---|---|---|---|---|---|"]
    for g in gaps:
        new = "—" if g["new_states"] is None else f"{g['new_states']:.2f}"
        gap = "—" if g["gap"] is None else f"{g['gap']:+.2f}"
        lines.append(f"| {SHORT.get(g['task'], g['task'])} | {g['method']} ({g['scope']}) | {g['train_seed']} | "
                     f"{g['demo_states']:.2f} (n={g['demo_episodes']}) | {new} | {gap} | `{g['source']}` |")
    return lines


def table8_section(results: list[dict], root: Path) -> list[str]:
    comps = table8_comparisons(results)
    if not comps:
        return []
    lines = ["", "## OAR at Table 8's env steps (`scvla reproduce --only table8`)", "",
             "Each OAR run against the very base it refines, on the same 100 test episodes (1,000,000 on): success, "
             "and completion length on the episodes both succeed in (the paper's Table 2: PlaceSphere 128 -> 110 "
             "steps, -14%, at 500k env steps and batch 1024). One base is a claim about that checkpoint; the pooled "
             "row, over bases, is the claim about the method.", "",
             "| task | base seed(s) | base recipe | env steps | batch | learner | success OAR - base [95% CI], p | "
             "verdict | length of paired successes, OAR - base [95% CI], p (n) | shorter? |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for c in comps:
        seeds = ", ".join(map(str, c["base_seeds"]))
        if c["length_diff"] is None:
            length = "— (no episode both succeed in)"
        else:
            lo, hi = c["length_ci95"]
            rel = f" ({100 * c['length_rel']:+.1f}% of {c['base_length_on_pairs']:.0f})" if c["length_rel"] else ""
            length = (f"{c['length_diff']:+.1f}{rel} [{lo:+.1f}, {hi:+.1f}], p {_p(c['length_p_value'])} "
                      f"(n={c['length_pairs']})")
        lo, hi = c["ci95"]
        lines.append(f"| {SHORT.get(c['task'], c['task'])} | {seeds} | {c['base_recipe']} | {c['steps']:,} | "
                     f"{c['batch_size']} | {c['learner']} | {c['diff']:+.2f} [{lo:+.2f}, {hi:+.2f}], "
                     f"p {_p(c['p_value'])} | {c['verdict']} | {length} | {c['shorter_verdict']} |")
    curves = sorted(p.relative_to(root).as_posix() for p in (root / "figures").glob("table8_*.png"))
    lines += ["", *[f"![]({c})" for c in curves]]
    return lines


def write_table8_figures(results: list[dict], root: Path) -> list[Path]:
    """results/figures/table8_<task>.png: every Table 8 run's in-training evaluations (development seeds); `results`
    holds the Table 8 study's files only (`write_report` splits them off)."""
    out = []
    by_task: dict[str, list[dict]] = {}
    for r in results:
        if r["policy"].get("kind") == "residual" and (r["policy"].get("curves") or {}).get("eval"):
            by_task.setdefault(r["task"], []).append(r)
    for task, rows in sorted(by_task.items()):
        # the paper's completion length, over successes; a result made before it was recorded: over all episodes
        key = "eval_successes" if all(r["policy"]["curves"].get("eval_successes") for r in rows) else "eval"
        length = "length of successes" if key == "eval_successes" else "episode length"
        runs = {f"base s{r['policy'].get('train_seed')}": curve_from_rows(r["policy"]["curves"][key]["rows"], "eval")
                for r in rows}
        out.append(plot_learning_curves(runs, root / "figures" / f"table8_{task}.png",
                                        title=f"{task}: OAR at Table 8's env steps (in-training evaluations)",
                                        ylabels=("success rate (dev-seed episodes)", f"{length} (same episodes)")))
    return out


def write_report(cfg: ReportConfig) -> Path:
    results = load_results(cfg.results)
    table8 = [r for r in results if not in_tables(r)]
    results = [r for r in results if in_tables(r)]
    out = cfg.out_path()
    curves = demo_curves(results)
    figures = write_figures(results, out.parent) + write_table8_figures(table8, out.parent)
    if curves:
        figures.append(plot_demo_curves(curves, out.parent / "figures" / "demo_curves.png"))
    dev = dev_comparisons(results)
    head = ("# Results\n\nGenerated by `scvla report` from the JSON files below (do not edit by hand). "
            "`cpu` budget: 12k Stage I steps of the 1.6M-parameter 128 x 4 DiT on 100 demos (the paper: 50k steps "
            "of GR00T N1.5's 16 x 1536 head on a VLM backbone), state observations, 8 of 16 actions executed (SPI_EXECUTE); "
            "Stage II `cpu` budget: 40k env steps (LiftPegUpright 48k; the paper 0.5M-3M) at batch 256 (paper 1024), "
            "Table 8's other settings; Fig. 6 ablation runs 16k env steps; LeRobot baselines (`scvla train-lerobot`, "
            "LeRobot 0.4.4's own training and policies, state mode, the paper's horizons: DP 2 frames in, 16 out, 8 "
            "executed; ACT 1 in, 50 out, 20 executed) `cpu` budget: Stage I's compute per training, DP 3k and ACT "
            "2k steps of batch 32 (rows made before: 1.5k steps, their JSON says; the paper 200k of 64), "
            "DP U-Net widths [64,128,256] with 10 DDIM steps, ACT width 256 / 1024 with 2 encoder layers and lr 1e-4 "
            "(each change is also in the result JSON); evaluation seeds 1000000 onwards, 50 episodes. "
            "`scvla reproduce --profile cpu` re-runs all of it. Demonstrations are a pure function of (task, seed, "
            "settings) and every new result records the content hash of the demo set it was trained on; rows "
            "without a recorded hash were trained on earlier, different draws (the planner's process state leaked "
            "between seeds then) and are never compared with each other. Test seeds 1,000,000 on only; development "
            "seeds (3,000,000 on) choose recipes and are reported under `dev/`. Machine-readable: `summary.json`.\n\n")
    with atomic_path(out) as tmp:
        sections = (table8_section(table8, out.parent) + demo_curve_section(curves, out.parent) + gap_section(results)
                    + diagnosis_section(cfg.results) + dev_section(cfg.results) + dev_comparison_section(dev)
                    + dev_milestone_section(results))
        tmp.write_text(head + build_tables(results) + "\n".join(sections))
    with atomic_path(out.parent / "summary.json") as tmp:
        tmp.write_text(json.dumps(summary(results) | {"dev_comparisons": dev, "demo_curves": curves,
                                                       "oar_table8": table8_comparisons(table8)}, indent=2) + "\n")
    print(f"[report] {len(results)} result files, {len(figures)} figures -> {out} (+ summary.json)")
    return out
