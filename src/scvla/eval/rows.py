"""The rows and statistics behind `scvla report`, from the result JSON alone (rendering: `scvla.eval.report`).

A result file (`scvla eval`) belongs to one row: a method (kind and variant) on one task at one scope (scope: task
scope and budget, and every setting that makes it another method: RL steps, guidance geometry, execution period,
Stage I state noise, gripper mode, flow noise). A row pools its training seeds, one result each, trained on one
demo set; `comparisons` pairs rows for the paper's claims (`scvla.eval.compare`), `summary` is summary.json, and
`dev_comparisons` pairs the design choices made on development seeds against their base.
"""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

from scvla.data.shipped import shipped_hash
from scvla.eval.compare import SeedResult, paired_comparison, paired_length, row_stats, verdict
from scvla.policies.base import RESIDUAL_DIRECTIONS, SPI_EXECUTE
from scvla.models.dit import DIT_PRESETS
from scvla.profiles import PROFILES, STAGE1_WEIGHT_DECAY
from scvla.runfolder.variants import DEFAULT_GUIDANCE, REFERENCE_GUIDANCE
from scvla.seeds import TEST_SEED_START, seed_range

TASKS = ["StackCube-v1", "PlaceSphere-v1", "LiftPegUpright-v1", "PegInsertionSide-v1"]
SHORT = {"StackCube-v1": "StackCube", "PlaceSphere-v1": "PlaceSphere", "LiftPegUpright-v1": "LiftPegUpright",
         "PegInsertionSide-v1": "PegInsertion"}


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


def execute_of(r: dict) -> int | None:
    return r.get("config", {}).get("execute")


def period_note(r: dict) -> str:
    """', execute N' for a run made under another execution period than today's (blank for today's)."""
    ex = execute_of(r)
    return f", execute {ex}" if ex is not None and ex != SPI_EXECUTE else ""


def features_note(features: str) -> str:
    """', relative state (beyond the paper)' for a base trained on other state features than ManiSkill's raw vector."""
    return "" if features == "raw" else f", {features.replace('_', ' ')} state (beyond the paper)"


PAPER_DEMOS = 100  # demonstrations per task in the paper's protocol (and the shipped sets)


def demos_note(demos: int | None) -> str:
    """', 1,000 demos (beyond the paper's data)' for a base trained on another number of demonstrations per task
    than the paper's 100 (blank for 100, and for results made before the count was recorded: all on 100)."""
    if demos is None or demos == PAPER_DEMOS:
        return ""
    return f", {demos:,} demos" + (" (beyond the paper's data)" if demos > PAPER_DEMOS else "")


def recovery_note(recovery: int | None) -> str:
    """', + 200 recovery demos (DAgger with the planner, beyond the paper's data)' for a base trained on a recovery
    set (`scvla demos --recover-from`: its base set's demos followed by the planner's recoveries from where a policy
    failed; blank for any other set)."""
    if not recovery:
        return ""
    return f", + {recovery:,} recovery demos (DAgger with the planner, beyond the paper's data)"


def history_note(pol: dict) -> str:
    """', 2-frame state history every 8 steps (beyond the paper)' for a base that saw more than the current state
    frame (`--data.obs-history`; blank for one frame, and for results made before the option: all of one)."""
    h = pol.get("obs_history") or 1
    return "" if h == 1 else f", {h}-frame state history every {pol.get('history_stride')} steps (beyond the paper)"


def _recipe_notes(r: dict) -> list[tuple[str, str]]:
    """The Stage I recipe of a base (or a residual's base) where it is not the paper's: its state features
    (`--data.state-features`), its state history (`--data.obs-history`), its number of demonstrations per task, and
    a state noise other than its budget's today; for a base, also another DiT size or regularisation than its
    budget's (`_model_notes`). Rows of such a recipe are their own, compared only with rows of the same recipe (and
    each with its paper-recipe twin, `recipe_comparisons`)."""
    pol = r["policy"]
    residual = pol.get("kind") == "residual"
    features = pol.get("base_state_features" if residual else "state_features") or "raw"
    demos = pol.get("base_demos" if residual else "demos")
    recovery = pol.get("base_recovery_demos" if residual else "recovery_demos") or 0
    notes = [("features", features_note(features)), ("history", history_note(pol)),
             ("demos", demos_note(None if demos is None else demos - recovery)),  # the set it started from
             ("recovery", recovery_note(recovery))]
    noise = pol.get("base_state_noise" if residual else "state_noise")
    noise = 0.0 if noise is None else noise  # unrecorded: made before the option, without noise
    profile = PROFILES.get(pol.get("budget") or "")
    default = profile.base.state_noise if profile is not None else 0.0
    if noise != default:
        notes.append(("state_noise", ", no state noise" if noise == 0 else f", state noise {noise:g}"))
    if not residual and profile is not None:
        notes += _model_notes(pol, DIT_PRESETS[profile.dit_preset])
    return notes


def _model_notes(pol: dict, preset) -> list[tuple[str, str]]:
    """Another DiT size than the budget's preset, or other regularisation (dropout, weight decay): its own row.
    Results made before these were recorded trained the preset at the default weight decay."""
    model = pol.get("model") or {}
    notes = []
    width, depth = model.get("width", preset.width), model.get("depth", preset.depth)
    if (width, depth) != (preset.width, preset.depth):
        notes.append(("model", f", DiT {width} x {depth} (the budget's: {preset.width} x {preset.depth})"))
    reg = []
    if model.get("dropout", preset.dropout) != preset.dropout:
        reg.append(f"dropout {model['dropout']:g}")
    if pol.get("weight_decay", STAGE1_WEIGHT_DECAY) not in (None, STAGE1_WEIGHT_DECAY):
        reg.append(f"weight decay {pol['weight_decay']:g}")
    if reg:
        notes.append(("regularisation", ", " + ", ".join(reg)))
    return notes


@dataclass(frozen=True, order=True)
class Scope:
    """Where a row's method stands, beyond its kind and variant: the task scope ("per-task" or "multi-task"), the
    budget, and one note per setting that makes it another method, as `(what, text)` pairs: `what` names the
    setting (rl_steps, lerobot_steps, guidance, execute, features, history, demos, recovery, state_noise, model,
    regularisation, gripper, flow_noise),
    `text` is how tables print it (", 1,000 demos (beyond the paper's data)"). A scope without notes is the paper's
    protocol at that budget. Tables print `str(scope)`; code asks for a note by name, never by parsing the text."""

    tasks: str
    budget: str
    notes: tuple[tuple[str, str], ...] = ()

    def __str__(self) -> str:
        return f"{self.tasks}, {self.setting}"

    @property
    def setting(self) -> str:
        """The scope less its task scope: "cpu budget, execute 5"."""
        return f"{self.budget} budget" + "".join(text for _, text in self.notes)

    @property
    def notes_text(self) -> str:
        """The notes alone: "execute 5, relative state (beyond the paper)" ("" for the paper's protocol)."""
        return "".join(text for _, text in self.notes).removeprefix(", ")

    def note(self, what: str) -> str | None:
        """The text of the note on setting `what` (None: the scope has none)."""
        return next((text for w, text in self.notes if w == what), None)

    def without(self, *what: str) -> Scope:
        """The same scope less the notes on settings `what`: a row's twin without that setting."""
        return Scope(self.tasks, self.budget, tuple(n for n in self.notes if n[0] not in what))


def row_key(r: dict) -> tuple[str, str, Scope]:
    pol = r["policy"]
    kind = pol.get("kind", "spi")
    variant = (pol.get("ablation", "") if kind == "spi" else pol.get("policy_type", "") if kind == "lerobot"
               else pol.get("variant", kind))
    tasks = "multi-task" if len(pol.get("tasks") or [r["task"]]) > 1 else "per-task"
    notes: list[tuple[str, str]] = []
    if kind == "residual":
        default = PROFILES["cpu"].residual.total_steps.get(r["task"]) if pol.get("budget") == "cpu" else None
        if pol.get("steps") != default:  # shortened runs (e.g. the Fig. 6 ablations) get their own rows
            notes.append(("rl_steps", f", {pol.get('steps') // 1000}k RL steps"))
        guidance = pol.get("guidance", REFERENCE_GUIDANCE)  # unrecorded: made before the option, the reference's
        if guidance != DEFAULT_GUIDANCE:  # another guidance geometry than today's: its own row, not compared
            notes.append(("guidance", f", {guidance} guidance"))
    if kind == "lerobot" and pol.get("budget") in PROFILES and pol.get("steps") is not None:
        default = PROFILES[pol["budget"]].lerobot.steps_for(pol.get("policy_type"))
        if pol["steps"] != default:  # trained longer (a learning curve's snapshot): its own row
            notes.append(("lerobot_steps", f", {pol['steps'] / 1000:g}k steps"))
    if kind in ("spi", "residual"):
        notes.append(("execute", period_note(r)))  # another execution period: its own row, compared only within it
        notes += _recipe_notes(r)  # another Stage I recipe: the same
    gripper = r.get("config", {}).get("gripper", "continuous")  # an execution-time gripper mode: the same
    if gripper != "continuous":
        notes.append(("gripper", f", gripper {gripper}"))
    flow_noise = r.get("config", {}).get("flow_noise", 1.0)  # a sampling temperature: the same
    if flow_noise != 1.0:
        notes.append(("flow_noise", f", flow noise {flow_noise:g}"))
    if kind == "residual" and direction_of(r) != "learned":  # a control: its own variant, compared with the learned
        variant += f"_{direction_of(r)}"
    return kind, variant, Scope(tasks, pol.get("budget") or "?", tuple(n for n in notes if n[1]))


CONTROLS = RESIDUAL_DIRECTIONS[1:]  # `scvla eval --residual-direction` other than "learned": control-row suffixes


def direction_of(r: dict) -> str:
    return r.get("config", {}).get("residual_direction", "learned")


ROW_ORDER = {("lerobot", "diffusion"): -2, ("lerobot", "act"): -1, ("spi", "no_both"): 0, ("spi", "full"): 1, ("residual", "full"): 2,
             ("spi", "no_ds"): 3, ("spi", "no_progress"): 4}
ROW_ORDER |= {("residual", f"full_{c}"): 2 + (i + 1) / 10 for i, c in enumerate(CONTROLS)}  # after the learned row


def sorted_rows(rows: dict) -> list:
    return sorted(rows.items(), key=lambda kv: (ROW_ORDER.get(kv[0][:2], 9), kv[0]))


LEGACY_TRAIN_SEED = 42  # every row made before training seeds were recorded used train-base's default seed


def method_of(kind: str, variant: str) -> str:
    """summary.json's method name: spi, dit (SPI without both queries), spi_oar, dp, act."""
    if kind == "spi":
        return "dit" if variant == "no_both" else "spi"
    if kind == "residual":
        return "spi_oar"
    if kind == "lerobot":
        return {"diffusion": "dp", "act": "act"}.get(variant, variant)
    return kind


def seed_result(r: dict) -> SeedResult:
    pol = r["policy"]
    seed = pol.get("train_seed", LEGACY_TRAIN_SEED if pol.get("kind") in ("spi", "lerobot") else None)
    return SeedResult(train_seed=seed if seed is not None else -1,
                      success={e["seed"]: bool(e["success"]) for e in r["episodes"]},
                      length={e["seed"]: int(e["length"]) for e in r["episodes"]})


@dataclass
class Row:
    """One method on one task at one scope: its results over training seeds and their statistics."""

    kind: str
    variant: str
    scope: Scope
    task: str
    results: list[dict]
    left_out: list[dict] = field(default_factory=list)
    """Results of this method and task trained on another demo set than the row's: never pooled with it."""

    @property
    def seeds(self) -> list[SeedResult]:
        return [seed_result(r) for r in self.results]

    @property
    def demo_hashes(self) -> set:
        return {r["policy"].get("demo_hash") for r in self.results}

    @property
    def demo_hash(self) -> str | None:
        """The one demo set every seed of the row was trained on (None: unknown, or mixed)."""
        h = self.demo_hashes
        return next(iter(h)) if len(h) == 1 else None

    def stats(self) -> dict:
        return row_stats(self.seeds)

    def milestones(self) -> dict[str, float] | None:
        """The fraction of episodes reaching each task milestone, mean over seeds (None unless every seed's
        evaluation recorded them: results made before `scvla.envs.milestones` did not)."""
        per_seed = [r["summary"].get("milestones_reached") for r in self.results]
        if not per_seed or any(m is None for m in per_seed):
            return None
        return {k: sum(m.get(k, 0.0) for m in per_seed) / len(per_seed) for k in per_seed[0]}


def collect_rows(results: list[dict]) -> dict[tuple, dict[str, Row]]:
    """(kind, variant, scope) -> task -> Row; test-seed results only (development seeds choose, they don't report)."""
    rows: dict[tuple, dict[str, Row]] = defaultdict(dict)
    for r in results:
        if not is_final(r):
            continue
        key = row_key(r)
        row = rows[key].setdefault(r["task"], Row(*key, task=r["task"], results=[]))
        same = [x for x in row.results if seed_result(x).train_seed == seed_result(r).train_seed]
        if same:  # one result per training seed: one trained on a recorded demo set beats a legacy one
            if same[0]["policy"].get("demo_hash") is None and r["policy"].get("demo_hash") is not None:
                row.results[row.results.index(same[0])] = r
            continue
        row.results.append(r)
    def recorded(row: Row) -> bool:
        return any(x["policy"].get("demo_hash") for x in row.results)

    for per_task in rows.values():  # a row with results on a recorded demo set drops the legacy, unrecorded ones
        for row in per_task.values():
            if recorded(row):
                row.results = [x for x in row.results if x["policy"].get("demo_hash")]
    # ... and so does the same method under another execution period: a legacy row never resurfaces as its own
    any_period = {(k, v, sc.without("execute"), t) for (k, v, sc), per_task in rows.items()
                  for t, row in per_task.items() if recorded(row)}
    for (k, v, sc), per_task in list(rows.items()):
        for t in [t for t, row in per_task.items()
                  if not recorded(row) and (k, v, sc.without("execute"), t) in any_period]:
            del per_task[t]
        if not per_task:
            del rows[(k, v, sc)]
    for per_task in rows.values():  # a row never pools demo sets: the shipped one's results, else the most seeds'
        for row in per_task.values():
            if len(row.demo_hashes) > 1:
                keep = _row_demo_set(row)
                row.left_out = [x for x in row.results if x["policy"].get("demo_hash") != keep]
                row.results = [x for x in row.results if x["policy"].get("demo_hash") == keep]
    return rows


def _row_demo_set(row: Row) -> str:
    """The demo set a row mixing several keeps: the shipped set (`datasets/`), else the one with the most seeds."""
    hashes = [x["policy"].get("demo_hash") for x in row.results]
    shipped = shipped_hash(row.results[0]["policy"].get("tasks") or [row.task])
    if shipped in hashes:
        return shipped
    return max(sorted(set(hashes), key=str), key=hashes.count)


# (a, b, the paper's claim): each compared on every task where both rows exist, paired by seed.
COMPARISONS = [(("spi", "full"), ("spi", "no_both"), "SPI beats the plain flow-matching DiT (Table 1)"),
               (("spi", "full"), ("spi", "no_ds"), "the ds query helps (Table 3)"),
               (("spi", "full"), ("spi", "no_progress"), "the progress query helps (Table 3)"),
               (("residual", "full"), ("spi", "full"), "OAR improves its SPI base (Table 1)"),
               (("residual", "full"), ("residual", "full_reversed"),
                "OAR's residual points the right way (control: the same residual reversed; not a paper claim)"),
               (("residual", "full"), ("residual", "full_random"),
                "OAR's residual beats a random reflection of itself (control; not a paper claim)"),
               (("residual", "full_reversed"), ("spi", "full"),
                "control: the reversed residual improves the base (*contradicted*: it harms it)"),
               (("residual", "full_random"), ("spi", "full"),
                "control: the random reflection improves the base (*contradicted*: it harms it)")]


def name_of(kind: str, variant: str) -> str:
    return f"{method_of(kind, variant)}/{variant or 'full'}"


def same_base_weights(refined: dict, evaluated: dict) -> bool:
    """False when result `refined` names the base weights it refined and `evaluated` names other weights."""
    a = refined["policy"].get("base_weights_hash")
    b = evaluated["policy"].get("weights_hash")
    return not (a and b and a != b)


def _refining_the_evaluated_weights(ra: Row, rb: Row) -> tuple[list[SeedResult], list[int]]:
    """A's seeds, less those whose result names the base weights it refined (`base_weights_hash`) and B's result
    of that seed names other weights (`weights_hash`); and those seeds. Unrecorded hashes are not checked."""
    evaluated = {seed_result(r).train_seed: r for r in rb.results}
    keep, mismatch = [], []
    for r in ra.results:
        s = seed_result(r)
        if s.train_seed in evaluated and not same_base_weights(r, evaluated[s.train_seed]):
            mismatch.append(s.train_seed)
        else:
            keep.append(s)
    return keep, mismatch


# The notes of a Stage I recipe beyond the paper's (`_recipe_notes`).
RECIPE_NOTES = ("features", "history", "demos", "recovery", "model", "regularisation")


def _beyond_paper_recipe(scope: Scope) -> bool:
    return any(scope.note(what) for what in RECIPE_NOTES)


def comparisons(rows: dict[tuple, dict[str, Row]]) -> tuple[list[dict], list[str]]:
    """The paired comparisons of COMPARISONS, and why each impossible one was refused."""
    out, refused = [], []
    by_kv = defaultdict(dict)  # (kind, variant, per-task scope) -> task -> Row; multi-task rows are not compared
    for (kind, variant, scope), by_task in rows.items():
        if scope.tasks == "per-task" and scope.note("rl_steps") is None and scope.note("guidance") is None:
            by_kv[(kind, variant, scope)].update(by_task)
    for (a, b, claim) in COMPARISONS:
        for (kind, variant, scope), by_task in sorted(by_kv.items()):
            if (kind, variant) != a:
                continue
            setting = scope.setting
            other = by_kv.get((*b, scope), {})
            for task in TASKS:
                ra, rb = by_task.get(task), other.get(task)
                label = f"{name_of(*a)} vs {name_of(*b)} on {SHORT[task]} ({setting.replace(' budget', ' profile')})"
                scopes_b = [st for (k, v, st), rows_b in by_kv.items()
                            if (k, v) == b and st != scope and task in rows_b and st.budget == scope.budget]
                # A beyond-the-paper recipe trains SPI and the plain DiT only: an ablation that exists only on the
                # paper's recipe is not a stale row of this one, so there is nothing to refuse or re-make.
                if _beyond_paper_recipe(scope) and not any(map(_beyond_paper_recipe, scopes_b)):
                    scopes_b = []
                elsewhere = sorted(st.notes_text or "today's" for st in scopes_b)
                if ra is not None and rb is None and elsewhere:
                    refused.append(f"{label}: {name_of(*b)} has rows only under other settings "
                                   f"({'; '.join(elsewhere)}; `scvla reproduce` re-makes the stale rows)")
                    continue
                if ra is None or rb is None:
                    continue
                if ra.demo_hash is None or ra.demo_hash != rb.demo_hash:
                    refused.append(f"{label}: demo sets differ or are unrecorded "
                                   f"({sorted(map(str, ra.demo_hashes))} vs {sorted(map(str, rb.demo_hashes))})")
                    continue
                sa, mismatch = _refining_the_evaluated_weights(ra, rb)
                if mismatch:
                    refused.append(f"{label}, base seed(s) {mismatch}: OAR refined other base weights than the "
                                   "base row evaluated (the base was re-trained since): re-run that OAR row")
                c = paired_comparison(sa, rb.seeds)
                if c is None:
                    refused.append(f"{label}: no training seed and evaluation seed in common")
                    continue
                lengths = paired_length(sa, rb.seeds) or dict(length_diff=None, length_ci95=None,
                                                                     length_p_value=None, length_pairs=0)
                out.append(dict(a=name_of(*a), b=name_of(*b), task=task, profile=scope.budget, claim=claim, **c,
                                **lengths, setting=setting))
    return out, refused


def recipe_comparisons(rows: dict[tuple, dict[str, Row]]) -> list[dict]:
    """Each row of a recipe beyond the paper against its twin without one of its notes (same method, variant,
    budget and settings otherwise), paired by training seed and evaluation seed:
    - a row on another number of demos per task against its twin on the paper's 100: what the data buys. The demo
      sets differ by design; the pairs are the same training seeds on the same test episodes;
    - a row with a state history against its twin on one state frame, on the same demo set: what the history buys;
    - a relative-state row against its twin on ManiSkill's raw state, on the same demo set: what the observation
      design buys (not asked of a row on other demos, whose data twin says more);
    - a row on another DiT size, or with other regularisation, against its twin on the budget's: what capacity or
      regularisation buys, on the same demo set."""
    out = []
    for (kind, variant, scope), by_task in sorted(rows.items()):
        def twin(what: str) -> dict[str, Row]:
            return rows.get((kind, variant, scope.without(what)), {})

        recovery = scope.note("recovery")
        if recovery is not None:  # against the same recipe on the set the recovery demos were added to
            what = recovery.removeprefix(", + ").split(" (")[0]
            _pair_twins(out, kind, variant, scope, by_task, twin("recovery"), same_demos=False, a=f" + {what}",
                        b=" without them", claim=f"{what} help (beyond the paper's data)")
            continue  # its demos twin is the row without recovery demos, whose own comparisons say that
        data = scope.note("demos")
        if data is not None:
            what = data.removeprefix(", ").split(" (")[0]
            _pair_twins(out, kind, variant, scope, by_task, twin("demos"), same_demos=False, a=f" on {what}",
                        b=f" on {PAPER_DEMOS} demos",
                        claim=f"{what} per task beat the paper's {PAPER_DEMOS} (beyond the paper's data)")
        history = scope.note("history")
        if history is not None:
            what = history.removeprefix(", ").split(" (")[0]
            _pair_twins(out, kind, variant, scope, by_task, twin("history"), same_demos=True, a=f" with a {what}",
                        b=" on one state frame", claim=f"a {what} beats one state frame (beyond the paper)")
        features = scope.note("features")
        if features is not None and data is None:
            what = features.removeprefix(", ").split(" state")[0]
            _pair_twins(out, kind, variant, scope, by_task, twin("features"), same_demos=True, a=f" {what} state",
                        b=" raw state", claim=f"{what} state features beat ManiSkill's raw state (beyond the paper)")
        for note, b in (("model", " on the budget's DiT"), ("regularisation", " without it")):
            if text := scope.note(note):
                what = text.removeprefix(", ").split(" (")[0]
                _pair_twins(out, kind, variant, scope, by_task, twin(note), same_demos=True, a=f" with {what}", b=b,
                            claim=f"{what} beats the budget's {note} (beyond the paper)")
    return out


def _pair_twins(out: list[dict], kind: str, variant: str, scope: Scope, by_task: dict[str, Row],
                twin: dict[str, Row], same_demos: bool, a: str, b: str, claim: str) -> None:
    for task in TASKS:
        ra, rb = by_task.get(task), twin.get(task)
        if ra is None or rb is None or ra.demo_hash is None or rb.demo_hash is None:
            continue
        if same_demos and ra.demo_hash != rb.demo_hash:
            continue
        c = paired_comparison(ra.seeds, rb.seeds)
        if c is None:
            continue
        lengths = paired_length(ra.seeds, rb.seeds) or dict(length_diff=None, length_ci95=None,
                                                             length_p_value=None, length_pairs=0)
        out.append(dict(a=name_of(kind, variant) + a, b=name_of(kind, variant) + b, task=task,
                        profile=scope.budget, claim=claim, **c, **lengths))


def summary(results: list[dict]) -> dict:
    """results/summary.json: every row with its seeds and interval, every paired comparison with its verdict."""
    rows = collect_rows(results)
    out_rows = []
    for (kind, variant, scope), by_task in sorted_rows(rows):
        for task in TASKS + sorted(set(by_task) - set(TASKS)):
            if task not in by_task:
                continue
            row = by_task[task]
            st = row.stats()
            out_rows.append(dict(method=method_of(kind, variant), variant=variant or "full", task=task,
                                 profile=row.results[0]["policy"].get("budget") or "?", scope=str(scope),
                                 # what makes the row another method than the paper's, by setting (filterable)
                                 settings={what: text.removeprefix(", ") for what, text in scope.notes},
                                 seeds=st["seeds"], episodes=st["episodes"], success_mean=st["success_mean"],
                                 success_ci95=st["success_ci95"], success_per_seed=st["success_per_seed"],
                                 length_mean=st["length_mean"], milestones_reached=row.milestones(),
                                 demo_hash=row.demo_hash,
                                 sources=[r["_path"] for r in row.results],
                                 left_out=[dict(source=r["_path"], demo_hash=r["policy"].get("demo_hash"))
                                           for r in row.left_out]))
    comps, refused = comparisons(rows)
    return dict(rows=out_rows, comparisons=comps + recipe_comparisons(rows), refused=refused,
                generalisation_gap=generalisation_gap(results))


TABLE8_FOLDER = "oar_table8"  # `scvla reproduce --only table8`: OAR at Table 8's env steps, beside its bases


def in_tables(r: dict) -> bool:
    """False for the Table 8 budget study, whose base re-evaluations (100 episodes) would otherwise join the
    Table 1 rows as extra results of the same seeds; `table8_comparisons` reads it on its own."""
    return Path(r["_path"]).parts[0] != TABLE8_FOLDER


def recipe_label(r: dict) -> str:
    """A base's Stage I recipe in words (a residual's: its base's): the paper's, or what it adds beyond it."""
    return "".join(note for _, note in _recipe_notes(r)).removeprefix(", ") or "the paper's (100 demos)"


def table8_comparisons(results: list[dict]) -> list[dict]:
    """OAR at Table 8's env steps against the very base it refines, on the same test episodes: per base (a claim
    about that checkpoint) and pooled over the bases (a claim about the method, two seeds or more). Success and
    the length on the episodes both succeed in (the paper's Table 2: PlaceSphere 128 -> 110 steps, -14%)."""
    study = [r for r in results if not in_tables(r) and is_final(r)]
    by_task: dict[str, dict[str, dict[int, dict]]] = defaultdict(lambda: defaultdict(dict))
    for r in study:
        kind = r["policy"].get("kind")
        if kind in ("spi", "residual"):
            by_task[r["task"]][kind][seed_result(r).train_seed] = r
    out = []
    for task, kinds in sorted(by_task.items()):
        pairs = [(s, kinds["residual"][s], kinds["spi"][s]) for s in sorted(kinds["residual"])
                 if s in kinds["spi"] and same_base_weights(kinds["residual"][s], kinds["spi"][s])]
        groups = [([s], [(oar, base)]) for s, oar, base in pairs]
        if len(pairs) >= 2:
            groups.append(([s for s, _, _ in pairs], [(oar, base) for _, oar, base in pairs]))
        for seeds, rs in groups:
            a, b = [seed_result(o) for o, _ in rs], [seed_result(x) for _, x in rs]
            c = paired_comparison(a, b, min_seeds=1 if len(seeds) == 1 else 2)
            if c is None:
                continue
            lengths = paired_length(a, b) or dict(length_diff=None, length_ci95=None, length_p_value=None,
                                                 length_pairs=0)
            both = [(sa.length[e], sb.length[e]) for sa, sb in zip(a, b) for e in sa.success
                    if e in sb.success and sa.success[e] and sb.success[e]]
            base_len = float(sum(x for _, x in both) / len(both)) if both else None
            rel = (lengths["length_diff"] / base_len) if base_len and lengths["length_diff"] is not None else None
            lo_hi = lengths["length_ci95"]
            shorter = (verdict(-lo_hi[1], -lo_hi[0], lengths["length_p_value"], len(seeds),
                               1 if len(seeds) == 1 else 2) if lo_hi else "not shown")
            oar = rs[0][0]["policy"]
            out.append(dict(task=task, base_seeds=seeds, base_recipe=recipe_label(rs[0][1]), steps=oar.get("steps"),
                            batch_size=oar.get("batch_size"), learner=oar.get("learner", "sync"), **c, **lengths,
                            base_length_on_pairs=base_len, length_rel=rel, shorter_verdict=shorter,
                            sources=[x["_path"] for pair in rs for x in pair]))
    return out


def is_final(r: dict) -> bool:
    """Evaluated on test seeds (a final row), not on development seeds (a recipe choice) nor on the demos' own
    initial states (`scvla eval --states demos`, a generalisation probe)."""
    cfg = r.get("config", {})
    return cfg.get("states", "new") == "new" and seed_range(cfg.get("seed", TEST_SEED_START)) == "test"


def demos_of(r: dict) -> int:
    """Demonstrations per task a base was trained on, its recovery demos apart (unrecorded: the paper's 100)."""
    pol = r["policy"]
    return PAPER_DEMOS if pol.get("demos") is None else pol["demos"] - (pol.get("recovery_demos") or 0)


def batch_of(r: dict) -> tuple[int | None, bool]:
    """A training's batch size and whether the result recorded it (results made before session 32 did not: their
    named budget's batch, which every final row trained at, stands in)."""
    pol = r["policy"]
    if pol.get("batch_size") is not None:
        return int(pol["batch_size"]), True
    prof = PROFILES.get(pol.get("budget"))
    if prof is None:
        return None, False
    return (prof.lerobot.batch_size if pol.get("kind") == "lerobot" else prof.base.batch_size), False


def samples_of(r: dict) -> int | None:
    """Training samples seen (optimiser steps x batch; None: unrecorded)."""
    batch, steps = batch_of(r)[0], r["policy"].get("steps")
    return None if batch is None or steps is None else int(steps) * batch


STAGE1_STUDY = "stage1_"  # results/dev/stage1_<task>_s<seed>[_e<period>]/: `scripts/dev_stage1.sh`'s studies


def _counts_by_demo_set(results: list[dict]) -> dict[str, tuple[int, int]]:
    """Demo hash -> (demonstrations per task, recovery demos among them), from the results that record the counts
    (results made before session 21 record the set's hash only)."""
    out = {}
    for r in results:
        pol = r["policy"]
        if pol.get("demo_hash") and pol.get("demos") is not None:
            out.setdefault(pol["demo_hash"], (pol["demos"], pol.get("recovery_demos") or 0))
    return out


def _with_counts(r: dict, counts: dict[str, tuple[int, int]]) -> dict:
    """`r` with its demo counts filled in from another result on the same demo set, where it did not record them."""
    pol = r["policy"]
    if pol.get("demo_hash") not in counts or (pol.get("demos") is not None and "recovery_demos" in pol):
        return r
    demos, recovery = counts[pol["demo_hash"]]
    return r | {"policy": pol | {"demos": demos} | ({"recovery_demos": recovery} if recovery else {})}


def is_snapshot(r: dict) -> bool:
    """An evaluation of a training's intermediate snapshot (`scvla curve`), not of the training's result."""
    return Path(r["policy"].get("checkpoint") or "").parent.name == "snapshots"


def demo_curves(results: list[dict]) -> list[dict]:
    """Success against the number of demonstrations per task (issue 32: "learning curves over the number of
    demonstrations, with compute scaled to fit them"): Stage I bases whose recipe differs only in that number and in
    the training samples, one curve per (seed range, method, recipe, task) with two demo counts or more.

    Test seeds: the tables' rows (`collect_rows`), mean over training seeds with its interval. Development seeds:
    the Stage I studies (`scripts/dev_stage1.sh`: dev/stage1_<task>_s<seed>[_e<period>]/, each a training seed's
    base beside its options), one evaluation per training seed and point; a point never pools demo sets (the set
    with the most seeds is kept).
    Recovery sets are their own recipe (`Scope` note "recovery")."""
    counts = _counts_by_demo_set(results)
    results = [_with_counts(r, counts) for r in results]
    # (seed range, kind, variant, scope less demos, task) -> (demos, samples) -> demo hash -> train seed -> result
    curves: dict[tuple, dict[tuple, dict]] = defaultdict(lambda: defaultdict(lambda: defaultdict(dict)))
    for (kind, variant, scope), by_task in collect_rows(results).items():
        if kind != "spi":
            continue
        for task, row in by_task.items():
            for r in row.results:
                point = curves[("test", kind, variant, scope.without("demos"), task)][(demos_of(r), samples_of(r))]
                point[r["policy"].get("demo_hash")][seed_result(r).train_seed] = r
    seen: set[tuple] = set()
    for r in sorted(results, key=lambda r: r["_path"]):
        cfg = r.get("config", {})
        parts = Path(r["_path"]).parts
        if (len(parts) != 3 or parts[0] != "dev" or not parts[1].startswith(STAGE1_STUDY)
                or r["policy"].get("kind", "spi") != "spi" or cfg.get("states", "new") != "new" or is_snapshot(r)
                or seed_range(cfg.get("seed", TEST_SEED_START)) != "dev"):
            continue
        same = (r["policy"].get("weights_hash") or r["_path"], cfg.get("seed"), r["summary"]["episodes"],
                execute_of(r), cfg.get("gripper"), cfg.get("flow_noise"))
        if same in seen:
            continue
        seen.add(same)
        kind, variant, scope = row_key(r)
        point = curves[("dev", kind, variant, scope.without("demos"), r["task"])][(demos_of(r), samples_of(r))]
        point[r["policy"].get("demo_hash")].setdefault(seed_result(r).train_seed, r)
    out = []
    for (seeds, kind, variant, scope, task), points in sorted(curves.items(), key=lambda kv: (
            kv[0][0] != "test", TASKS.index(kv[0][4]) if kv[0][4] in TASKS else 9, ROW_ORDER.get(kv[0][1:3], 9),
            str(kv[0][3]))):
        if len({d for d, _ in points}) < 2:
            continue
        pts = []
        for (demos, samples), by_set in sorted(points.items(), key=lambda kv: (kv[0][0], kv[0][1] or 0)):
            demo_hash, by_seed = max(sorted(by_set.items(), key=lambda kv: str(kv[0])), key=lambda kv: len(kv[1]))
            st = row_stats([seed_result(r) for _, r in sorted(by_seed.items())])
            pts.append(dict(demos=demos, samples=samples, demo_hash=demo_hash, train_seeds=st["seeds"],
                            episodes=st["episodes"], success_mean=st["success_mean"], success_ci95=st["success_ci95"],
                            success_per_seed=st["success_per_seed"],
                            sources=[r["_path"] for _, r in sorted(by_seed.items())]))
        out.append(dict(seeds=seeds, method=name_of(kind, variant), kind=kind, variant=variant, scope=str(scope),
                        recipe=scope.notes_text or "the paper's recipe", task=task, points=pts))
    return out


def generalisation_gap(results: list[dict]) -> list[dict]:
    """Every evaluation on a checkpoint's own demo states (`--states demos`) beside the same weights on new test
    states: success there minus success here is how much the policy memorises instead of generalising."""
    new = {}
    for r in results:
        if is_final(r) and r["policy"].get("weights_hash"):
            new.setdefault((r["task"], r["policy"]["weights_hash"]), r)
    out = []
    for r in results:
        if r.get("config", {}).get("states") != "demos":
            continue
        twin = new.get((r["task"], r["policy"].get("weights_hash")))
        s = r["summary"]
        out.append(dict(task=r["task"], method=name_of(*row_key(r)[:2]), scope=str(row_key(r)[2]),
                        train_seed=r["policy"].get("train_seed"), source=r["_path"],
                        demo_states=s["success_rate"], demo_episodes=s["episodes"],
                        new_states=None if twin is None else twin["summary"]["success_rate"],
                        new_source=None if twin is None else twin["_path"],
                        gap=None if twin is None else s["success_rate"] - twin["summary"]["success_rate"]))
    return out


def fig6_groups(results: list[dict]) -> dict[str, list[dict]]:
    """Per task, the residual runs (test seeds: development studies are not figures) whose learning curves are
    embedded, when there are at least two."""
    groups: dict[str, list[dict]] = defaultdict(list)
    for r in results:
        if (is_final(r) and r["policy"].get("kind") == "residual" and direction_of(r) == "learned"
                and (r["policy"].get("curves") or {}).get("train")):
            groups[r["task"]].append(r)
    return {t: sorted(g, key=lambda r: (r["policy"]["variant"] != "full", r["policy"]["variant"],
                                        r["policy"]["steps"]))
            for t, g in sorted(groups.items()) if len(g) >= 2}


def dev_comparisons(results: list[dict]) -> list[dict]:
    """Design choices made on development seeds: every result in a <results>/dev/<study>/ folder that holds a
    `base.json`, against that base, paired by evaluation seed (e.g. `scripts/dev_oar.sh`'s Stage II options)."""
    studies: dict[str, dict[str, dict]] = defaultdict(dict)
    for r in results:
        parts = Path(r["_path"]).parts
        if len(parts) == 3 and parts[0] == "dev":
            studies[parts[1]][Path(parts[2]).stem] = r
    out = []
    for study, files in sorted(studies.items()):
        base = files.get("base")
        if base is None:
            continue
        for option, other in sorted(files.items()):
            if option == "base" or not same_base_weights(other, base):
                continue
            a, b = seed_result(other), seed_result(base)
            c = paired_comparison([a], [b], min_seeds=1)  # a choice made on this one checkpoint
            if c is None:
                continue
            c = {k: v for k, v in c.items() if k != "seeds"}  # one training seed: the pairs are evaluation seeds
            sa, sb = other["summary"], base["summary"]
            out.append(dict(study=study, option=option, task=other["task"],
                            seeds=[min(a.success), max(a.success)], success=sa["success_rate"],
                            base_success=sb["success_rate"], length=sa.get("mean_length_success"),
                            base_length=sb.get("mean_length_success"), **c))
    return out
