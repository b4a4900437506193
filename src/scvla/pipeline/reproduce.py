"""`scvla reproduce`: the paper's tables as one resumable plan of stages.

    scvla reproduce --profile cpu --dry-run           # the plan and what is already done
    scvla reproduce --profile cpu --jobs 2            # run what is missing, two stages at a time
    scvla reproduce --profile cpu --only fig6 --tasks PlaceSphere-v1

Groups (`--only`):
    table1     per task: flow-matching DiT without imagination (`no_both`, our GR00T-N1.5-style row),
               SC-VLA (SPI) (`full`), SC-VLA (SPI, OAR); 50 evaluation episodes each (Tables 1 and 2)
    table3     per task: SPI without ds, without progress (with table1's rows: Table 3)
    multitask  one language-conditioned policy on all four tasks, `full` and `no_both`, evaluated per task
               (with `baselines` also one DP and one ACT on all four tasks, the paper's double-dagger rows)
    fig6       PlaceSphere and PegInsertionSide: OAR without the guidance reward (sparse r_env) and
               with a constant guidance weight, next to the full OAR run (Fig. 6)
    baselines  per task: LeRobot's Diffusion Policy and ACT (state mode, `scvla train-lerobot`, in the
               isolated LeRobot venv: `make lerobot-env`), evaluated by the same harness (Tables 1 and 2)
    demos300   (named only; beyond the paper's data) LiftPegUpright: SPI and the plain DiT on 300 demonstrations
               (the shipped 100 and 200 more planned here), raw state, 18k steps, three seeds each, into
               results/base_<profile>_demos300/
    demos1000  (named only; beyond the paper's data) each task's recipe in DATA_GROUPS (StackCube: SPI and the
               plain DiT on 1,000 demonstrations with relative state features, 30k steps, as development seeds
               chose, docs/development.md), three seeds each, into results/base_<profile>_relative_demos1000/;
               the demos are planned here (data/demos_1000, ~20 min of two workers)
    demos1000_hist2  (named only; beyond the paper) the demos1000 rows with a two-frame state history
               (`--data.obs-history 2`, frames 8 steps apart), into results/base_<profile>_relative_hist2_demos1000/
    demos1000_rec  (named only; beyond the paper) the demos1000_hist2 rows on the 1,000 demos followed by 200
               recovery demos (`scvla demos --recover-from`: DAgger with the planner as the expert, from the
               failures of demos1000_hist2's SPI seed 43), into results/base_<profile>_relative_hist2_demos1000_rec200/
               (StackCube); LiftPegUpright: its raw-state 1,000 demos and 200 recovery demos from its seed-43 SPI base,
               one frame, into results/base_<profile>_demos1000_rec200/
    baselines_plateau  (named only; the cpu profile) DP and ACT past the cpu budget, to the plateau of their learning
               curves (results/dev/preregistration_2026-12-24_s31_lerobot_plateau.md): `scvla train-lerobot` for
               PLATEAU's steps with a checkpoint every 2k, `scvla curve` on development seeds, then the snapshot with
               the highest development success (ties: the earliest) on the test seeds, into
               results/baselines_cpu_plateau/; that last stage is planned once its curve exists (run_reproduce
               plans again after each pass). DP also under the s40 rule (preregistration_2026-12-25_s40_dp_gripper.md):
               each curve snapshot with `--gripper binary` on development seeds, and where binary's best snapshot
               beats the continuous one there (paired interval above zero), that snapshot on the test seeds into
               results/baselines_cpu_plateau/<task>__dp_binary.json
    table8     (named only) OAR at Table 8's own env steps (500k; LiftPegUpright 600k) on this machine:
               PlaceSphere, StackCube and LiftPegUpright, on each task's strongest base (TABLE8_BASES: PlaceSphere's
               shipped-set base, the others' recipe beyond the paper's data), seeds s42 and s43, batch 256 and
               `--learner async` (the two deviations, named in every row), evaluations on development seeds every
               50k steps; then 100 test episodes of each OAR run and of its base, paired by seed, into
               results/oar_table8/ (about 2-3 h of both cores a run)

Profiles: `paper` uses the paper's budgets (Stage I 50k steps; Stage II Table 8's 0.5M-3M env steps;
sized for a GPU); `cpu` what fits a 2-core machine (Stage I 12k steps of the 1.6M-parameter DiT,
Stage II 40k-48k env steps at batch 256, Fig. 6 ablations 16k env steps). Both: 100 demos per task,
50 evaluation episodes from seed 1000000 (demos use seeds from 0, Stage II training from 2000000).

Outputs use the standard folders (data/demos, runs/base, runs/residual) and results/<group>_<profile>/,
so runs made by hand with the same commands count as done; `scvla report` rebuilds results/README.md.
"""

from __future__ import annotations

import functools
import json
import shlex
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, get_args

from scvla.data.shipped import shipped_folder, shipped_hash
from scvla.envs.tasks import PAPER_TASK_SPECS, resolve_tasks
from scvla.errors import ScvlaError
from scvla.eval.compare import paired_comparison
from scvla.eval.report import ReportConfig, write_report
from scvla.eval.rows import seed_result
from scvla.io import single_writer
from scvla.pipeline.stages import Stage, StageRunner, assign_keys
from scvla.policies.base import SPI_EXECUTE
from scvla.profiles import PROFILES, ReproduceSettings
from scvla.rl.config import TABLE8
from scvla.runfolder.variants import DEFAULT_GUIDANCE, FIG6_VARIANTS, REFERENCE_GUIDANCE, file_name
from scvla.seeds import DEV_SEED_START
from scvla.train.base import base_run_dir, base_run_tag

Group = Literal["table1", "fig6", "table3", "baselines", "multitask", "relative", "demos300", "demos1000",
                "demos1000_hist2", "demos1000_rec", "baselines_plateau", "table8"]
GROUPS: tuple[str, ...] = get_args(Group)  # in run order; `--only` takes the same names (tyro reads the Literal)
PAPER_GROUPS = GROUPS[:5]
"""The paper's tables and figure; `relative` (beyond the paper: SPI and the plain DiT on relative state features,
`--data.state-features relative`, three seeds each, into results/base_<profile>_relative/) runs only when named, and so
do `demos300`, `demos1000`, `demos1000_hist2` and `demos1000_rec` (beyond the paper's data), `baselines_plateau`
(beyond the cpu budget) and `table8` (long)."""
# Beyond the paper's data (issue 32): per group, the Stage I recipe development seeds chose for each task it covers
# (docs/development.md): the demos per task, the state features, the state history and the recovery demos. The
# trainings fit the larger sets with more steps on this machine (DEMOS_STEPS; the paper profile keeps its 50k).
# StackCube: "Relative state features on 1,000 demos", then "A state history", then "Recovery demos" (the policy of
# SPI seed 43, from seeds past the 1,000-demo set's, which used seeds 0..1023, hands over to the planner where it
# loses the cube or stops). LiftPegUpright's 1,000 used seeds 0..1074; its recovery rollouts start at 1100.
RECOVERY_DEMOS, RECOVERY_FROM_SEED, RECOVERY_SEED_START = 200, 43, 1024


@dataclass(frozen=True)
class DataRecipe:
    """A Stage I recipe beyond the paper's data: `demos` per task in data/demos_<demos>, `features`
    (`--data.state-features`), `history` state frames (`--data.obs-history`), and, with `recovery`, that many
    recovery demos after the set (`scvla demos --recover-from`: the failures of this recipe's SPI seed
    RECOVERY_FROM_SEED without them, rolled out from seeds from `recovery_seed_start`, past the set's own)."""

    demos: int
    features: str = "raw"
    history: int = 1
    recovery: int | None = None
    recovery_seed_start: int = RECOVERY_SEED_START


DEMOS1000 = 1000
# Stage I steps x 32 per demo count on this machine: 300 demos 18k (~8 passes over their ~70k frames; 100 demos at
# the budget's 12k make ~16), 1,000 demos 30k (2.5x the budget's samples for 10x the demos).
DEMOS_STEPS = {"cpu": {300: 18_000, DEMOS1000: 30_000}}
DATA_GROUPS: dict[str, dict[str, DataRecipe]] = {
    # LiftPegUpright: 300 demos (the shipped 100 + 200 planned here) on ManiSkill's raw state (relative features broke
    # its grasp), shown on development seeds: 0.46 / 0.60 -> 0.86 / 0.86, +0.33 [+0.19, +0.48] (seeds 42, 43;
    # results/dev/comparison_liftpeg_demos300_s33.json).
    "demos300": {"LiftPegUpright-v1": DataRecipe(300)},
    # PegInsertionSide: the same recipe, the highest development point (0.56 / 0.56; 1,000 over 300 demos +0.18
    # [+0.08, +0.28], relative over raw on the 1,000 +0.19 [+0.06, +0.32], each shown): chosen by
    # results/dev/preregistration_2026-12-24_s37_peginsertion_final_row.md.
    "demos1000": {"StackCube-v1": DataRecipe(DEMOS1000, "relative"),
                  "PegInsertionSide-v1": DataRecipe(DEMOS1000, "relative")},
    "demos1000_hist2": {"StackCube-v1": DataRecipe(DEMOS1000, "relative", history=2)},
    # LiftPegUpright: the 1,000 on raw state (1,000 = 300 on development seeds, 0.84 / 0.84 against 0.86 / 0.86) and
    # 200 recovery demos, the highest development point (0.88 / 0.92; against the 1,000 +0.06 [-0.02, +0.14], not
    # shown): chosen by results/dev/preregistration_2026-12-24_s36_liftpeg_final_row.md, a selection, not an effect.
    "demos1000_rec": {"StackCube-v1": DataRecipe(DEMOS1000, "relative", history=2, recovery=RECOVERY_DEMOS),
                      "LiftPegUpright-v1": DataRecipe(DEMOS1000, recovery=RECOVERY_DEMOS, recovery_seed_start=1100)},
}
# LeRobot baselines to their plateau (the s31 pre-registration), per policy: the training's steps (the cpu budget's
# networks and batch 32, about two core-hours each here) and the spacing of its curve's points on development seeds
# (a DP episode that fails runs to the step limit, hence fewer DP points).
PLATEAU: dict[str, tuple[int, int]] = {"diffusion": (24_000, 8_000), "act": (16_000, 4_000)}
PLATEAU_SAVE_EVERY = 2_000


def plateau_choice(curve: Path, steps: int) -> int | None:
    """The step of the snapshot a finished curve (`scvla curve`'s curve.json, its last point at `steps`) chose: the
    highest development success, ties to the earliest. None while the curve is missing or does not reach `steps`."""
    try:
        points = json.loads(curve.read_text())["points"]
    except (OSError, json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError):
        return None
    if not points or points[-1].get("step") != steps:
        return None
    return max(points, key=lambda p: (p["success"], -p["step"]))["step"]


# DP with its gripper command snapped to the planner's two values (`scvla eval --gripper binary`, the s40 rule,
# results/dev/preregistration_2026-12-25_s40_dp_gripper.md): each curve snapshot again on the development seeds.
def dp_binary_dev(task: str, step: int) -> Path:
    """Where the s40 rule's development result of DP's snapshot `step` under `--gripper binary` lives."""
    return Path("results/dev") / f"dp_gripper_{task}_{step:07d}" / "binary.json"


def gripper_choice(curve: Path, task: str) -> tuple[int, dict] | None:
    """The s40 rule on a finished DP curve: the snapshot with the highest development success under `--gripper
    binary` (ties: the earliest), and binary - continuous there, paired by episode (the curve's own result of that
    snapshot). Binary is adopted for the task's row where that interval lies above zero (`comparison["ci95"][0] >
    0`). None while the curve or a binary result is missing."""
    try:
        points = json.loads(curve.read_text())["points"]
        binary = {p["step"]: json.loads(dp_binary_dev(task, p["step"]).read_text()) for p in points}
        continuous = {p["step"]: json.loads((curve.parent / p["source"]).read_text()) for p in points}
    except (OSError, json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError):
        return None
    if not points:
        return None
    step = max(binary, key=lambda k: (binary[k]["summary"]["success_rate"], -k))
    comparison = paired_comparison([seed_result(binary[step])], [seed_result(continuous[step])], min_seeds=1)
    return (step, comparison) if comparison is not None else None


FIG6_TASKS = ("PlaceSphere-v1", "PegInsertionSide-v1")
# Table 8's runs refine each task's strongest base, the README's (OAR corrects millimetres, not a missed placement):
# PlaceSphere's shipped-set base already matches the paper (None: the profile's own base); StackCube and
# LiftPegUpright refine the recipe beyond the paper's data that development seeds chose. PegInsertionSide's 3M env
# steps stay a GPU job (README).
TABLE8_BASES: dict[str, DataRecipe | None] = {"PlaceSphere-v1": None,
                                              "StackCube-v1": DATA_GROUPS["demos1000_rec"]["StackCube-v1"],
                                              "LiftPegUpright-v1": DATA_GROUPS["demos1000_rec"]["LiftPegUpright-v1"]}
TABLE8_TASKS = tuple(TABLE8_BASES)
LEROBOT_SHORT = {"diffusion": "dp", "act": "act"}  # a LeRobot policy's name in run folders, stages and result files
TABLE8_EPISODES = 100  # test episodes of each run and of its base, paired by seed
# Table 8's schedule (`--budget paper`) with what this machine changes: batch 256 (1024's updates cost ~3x), the
# updates in a learner process (`--learner async`), 20 development episodes per in-training evaluation (50k apart).
TABLE8_FLAGS = ["--budget", "paper", "--batch-size", "256", "--learner", "async", "--eval-episodes", "20"]


@dataclass(frozen=True)
class ReproduceConfig:
    """`scvla reproduce`: the paper's Tables 1-3 and Fig. 6 as cached, resumable stages."""

    profile: Literal["paper", "cpu"] = "cpu"
    """Budgets: 'paper' (the paper's step counts, for a GPU) or 'cpu' (fits a 2-core machine)."""
    only: tuple[Group, ...] = PAPER_GROUPS
    """Groups of runs to include (default: the paper's; `relative`, `demos300`, `demos1000`, `demos1000_hist2`,
    `demos1000_rec` and `baselines_plateau` are beyond the paper, `table8` a long run)."""
    tasks: str = "all"
    """'all' (the paper's four) or a comma-separated subset (per-task groups only)."""
    jobs: int = 1
    """Stages run at once (one torch thread each); with > 1 each stage logs to runs/reproduce_<profile>/logs/."""
    progress: bool = True
    """Progress of the stages: a bar on a terminal, a line a minute into a log file (their stage keys and cached
    results do not depend on it: stages are recorded with --no-progress)."""
    dry_run: bool = False
    """Print every stage with its state (done / todo / changed) and stop."""
    report: bool = True
    """Rebuild results/README.md at the end."""

    def __post_init__(self):
        if self.jobs < 1:
            raise ScvlaError(f"--jobs {self.jobs}: must be >= 1")
        if not resolve_tasks(self.tasks):  # a wrong task name fails here, in one line
            raise ScvlaError(f"--tasks {self.tasks!r}: name at least one task, or 'all'")
        unknown = [g for g in self.only if g not in GROUPS]
        if unknown or not self.only:
            raise ScvlaError(f"--only {' '.join(self.only)!r}: use one or more of {', '.join(GROUPS)}")
        if "baselines_plateau" in self.only and self.profile != "cpu":
            raise ScvlaError(f"--only baselines_plateau is the cpu profile's (the {self.profile} profile's `baselines` "
                             "already train the paper's 200k steps): use --profile cpu")


def demo_root(num: int, recovery: int | None = None) -> Path:
    """Where `scvla reproduce` keeps demo sets of another size than the paper's: data/demos_<num>/<task>; with
    `recovery`, that set followed by that many recovery demos: data/demos_<num>_rec<recovery>/<task>."""
    return Path(f"data/demos_{num}" + (f"_rec{recovery}" if recovery else ""))


def _eval(name: str, needs: str, ckpt: Path, task: str, out: Path, prof: ReproduceSettings,
          expect: dict[str, object], assume: dict[str, object] | None = None, episodes: int | None = None,
          extra: tuple[str, ...] = ()) -> Stage:
    """`scvla eval` of `ckpt` on `prof.episodes` test episodes (or `episodes`), with `extra` options (a seed, an
    execution mode)."""
    episodes = prof.episodes if episodes is None else episodes
    return Stage(name, ["eval", "--checkpoint", str(ckpt), "--task", task, "--episodes", str(episodes), *extra,
                        "--workers", "1", "--no-progress", "--out", str(out)], [out], needs=[needs], owned=False,
                 expect=expect, assume=assume or {})


def build_plan(cfg: ReproduceConfig) -> list[Stage]:
    budget = cfg.profile  # every training runs at the profile's own budget (`scvla.profiles`)
    profile = PROFILES[cfg.profile]
    prof = profile.reproduce
    # `--budget cpu` is the same command whatever the profile says today, so each stage also names the step count
    # its record must show (`Stage.expect`): results made at an older budget are re-run, not adopted.
    base_steps = profile.base.steps
    # ... and the base's recipe beyond the paper (the state noise) names its run folder, so a base trained at
    # another recipe keeps its folder and is never resumed as this one; its rows are re-made from the new run.
    noise = profile.base.state_noise
    tasks = resolve_tasks(cfg.tasks)
    unknown = [t for t in tasks if t not in PAPER_TASK_SPECS]
    if unknown:
        raise ScvlaError(f"scvla reproduce covers the paper's tasks {list(PAPER_TASK_SPECS)}, not {unknown}")
    res_base, res_oar = Path(f"results/base_{cfg.profile}"), Path(f"results/oar_{cfg.profile}")
    stages: dict[str, Stage] = {}

    def add(s: Stage) -> None:
        stages.setdefault(s.name, s)

    def demos(t: str, num: int | None = None) -> str:
        """The paper's demo set (data/demos, `prof.demos` per task), or `num` per task in data/demos_<num>."""
        if num is None:
            add(Stage(f"demos/{t}", ["demos", "--task", t, "--num", str(prof.demos)],
                      [Path("data/demos") / t / "manifest.json"], owned=False))
            return f"demos/{t}"
        folder = demo_root(num) / t
        add(Stage(f"demos/{t}/{num}", ["demos", "--task", t, "--num", str(num), "--out", str(folder)],
                  [folder / "manifest.json"], owned=False))
        return f"demos/{t}/{num}"

    def recovery_demos(t: str, num: int, recovery: int, features: str, history: int, seed_start: int) -> str:
        """`recovery` recovery demos after the `num`-demo set, from the failures of the SPI base of seed
        RECOVERY_FROM_SEED trained on that set with the same recipe, rolled out from seeds from `seed_start`."""
        policy = base(t, "full", RECOVERY_FROM_SEED, features, num, history)
        ckpt = base_run_dir(t, "full", RECOVERY_FROM_SEED, noise, features, num, obs_history=history) / "checkpoint"
        folder = demo_root(num, recovery) / t
        name = f"demos/{t}/{num}rec{recovery}"
        add(Stage(name, ["demos", "--task", t, "--num", str(recovery), "--recover-from", str(ckpt), "--recover-base",
                         str(demo_root(num) / t), "--seed-start", str(seed_start), "--out", str(folder)],
                  [folder / "manifest.json"], needs=[demos(t, num), policy], owned=False))
        return name

    def base(t: str, ablation: str, seed: int = 42, features: str = "raw", num: int | None = None,
             history: int = 1, recovery: int | None = None, recovery_seed_start: int = RECOVERY_SEED_START) -> str:
        """A Stage I training; with `num`, on data/demos_<num> for DEMOS_STEPS, in its own run folder; with
        `history` > 1, on that many state frames (`--data.obs-history`); with `recovery`, on that set followed by
        that many recovery demos (`recovery_demos`)."""
        needs = ([recovery_demos(t, num, recovery, features, history, recovery_seed_start)] if recovery else
                 [demos(x, num) for x in (PAPER_TASK_SPECS if t == "all" else [t])])
        run = base_run_dir(t, ablation, seed, noise, features, num, obs_history=history, recovery=recovery)
        name = f"train-base/{t}/{ablation}/s{seed}" + recipe_suffix(features, num, history, recovery)
        extra = [] if features == "raw" else ["--data.state-features", features]
        if history != 1:
            extra += ["--data.obs-history", str(history)]
        if num is not None:
            extra += ["--data-root", str(demo_root(num, recovery)), "--steps", str(steps_for(num)), "--out", str(run)]
        add(Stage(name, ["train-base", "--task", t, "--policy.ablation", ablation, "--budget", budget,
                         "--seed", str(seed), *extra, "--no-progress"],
                  [run / "checkpoint" / "config.json", run / "train_summary.json"], needs=needs, owned=False,
                  expect={"steps": steps_for(num)}))
        return name

    def recipe_suffix(features: str, num: int | None, history: int, recovery: int | None = None) -> str:
        """What a stage name adds for a recipe beyond the paper's: "/relative/hist2/demos1000[rec200]"."""
        return (("" if features == "raw" else f"/{features}") + ("" if history == 1 else f"/hist{history}")
                + ("" if num is None else f"/demos{num}") + ("" if not recovery else f"rec{recovery}"))

    def steps_for(num: int | None) -> int:
        return base_steps if num is None else DEMOS_STEPS.get(cfg.profile, {}).get(num, base_steps)

    def eval_base(t: str, ablation: str, on: str | None = None, seed: int = 42, features: str = "raw",
                  num: int | None = None, history: int = 1, recovery: int | None = None,
                  recovery_seed_start: int = RECOVERY_SEED_START) -> None:
        trained = base(t, ablation, seed, features, num, history, recovery, recovery_seed_start)
        on = on or t
        tag = ("" if features == "raw" else f"_{features}") + ("" if history == 1 else f"_hist{history}")
        folder = Path(f"{res_base}{tag}" + ("" if num is None else f"_demos{num}")
                      + ("" if not recovery else f"_rec{recovery}"))
        out = folder / (f"{t}__{ablation}__s{seed}.json" if t != "all" else f"all__{ablation}__{on}__s{seed}.json")
        expect = {"policy.steps": steps_for(num), "policy.budget": budget, "config.execute": SPI_EXECUTE,
                  "policy.state_noise": noise}
        if features != "raw":
            expect["policy.state_features"] = features
        if num is not None:
            expect["policy.demos"] = num + (recovery or 0)
        if recovery:
            expect["policy.recovery_demos"] = recovery
        if history != 1:
            expect["policy.obs_history"] = history
        add(_eval(f"eval-base/{t}/{ablation}/s{seed}" + (f"/{on}" if t == "all" else "")
                  + recipe_suffix(features, num, history, recovery), trained,
                  base_run_dir(t, ablation, seed, noise, features, num, obs_history=history, recovery=recovery)
                  / "checkpoint", on, out,
                  prof, expect, assume={"policy.state_noise": 0.0}))

    def oar(t: str, variant: str, flags: list[str], steps: int | None, seed: int = 42) -> None:
        trained = base(t, "full", seed)
        # The run folder names the base's execution period: OAR trained under another one is another run (kept on
        # disk), not one to resume; its evaluation row is re-made from the new run.
        # ... and its guidance geometry, where it is not the reference code's (whose runs keep their folders).
        geometry = "" if DEFAULT_GUIDANCE == REFERENCE_GUIDANCE else f"__g{DEFAULT_GUIDANCE}"
        run = (Path("runs/residual") /
               f"{t}__{file_name(variant)}__b{seed}{base_run_tag(noise)}__e{SPI_EXECUTE}{geometry}__s0")
        extra = ["--total-steps", str(steps)] if steps else []
        env_steps = steps or profile.residual.steps_for(t, TABLE8[t][0])
        add(Stage(f"train-residual/{t}/{variant}/b{seed}",
                  ["train-residual", "--base", str(base_run_dir(t, "full", seed, noise) / "checkpoint"), "--task",
                   t, "--budget", budget, "--execute", str(SPI_EXECUTE), "--out", str(run), "--no-progress", *extra,
                   *flags],
                  [run / "checkpoint" / "config.json", run / "train_summary.json"], needs=[trained], owned=False,
                  expect={"steps": env_steps}))
        add(_eval(f"eval-residual/{t}/{variant}/b{seed}", f"train-residual/{t}/{variant}/b{seed}", run / "checkpoint",
                  t, res_oar / f"{t}__{file_name(variant)}__b{seed}.json", prof,
                  {"policy.steps": env_steps, "policy.budget": budget, "config.execute": SPI_EXECUTE,
                   "policy.guidance": DEFAULT_GUIDANCE, "policy.base_state_noise": noise},
                  assume={"policy.guidance": REFERENCE_GUIDANCE, "policy.base_state_noise": 0.0}))

    def oar_table8(t: str, seed: int) -> None:
        """OAR at Table 8's env steps (TABLE8_FLAGS) on the task's TABLE8_BASES base, and both evaluated on 100
        test episodes."""
        r = TABLE8_BASES[t]
        if r is None:
            trained, base_dir, base_expect = base(t, "full", seed), base_run_dir(t, "full", seed, noise), {}
        else:
            trained = base(t, "full", seed, r.features, r.demos, r.history, r.recovery, r.recovery_seed_start)
            base_dir = base_run_dir(t, "full", seed, noise, r.features, r.demos, obs_history=r.history,
                                    recovery=r.recovery)
            base_expect = {"policy.demos": r.demos + (r.recovery or 0)}
        ckpt = base_dir / "checkpoint"
        # the base's folder name with b<seed> for s<seed>: runs/residual/<task>__full__b42[<recipe>]__e8__table8__s0
        refines = base_dir.name.replace(f"__full__s{seed}", f"__full__b{seed}", 1)
        run = Path("runs/residual") / f"{refines}__e{SPI_EXECUTE}__table8__s0"
        out = Path("results/oar_table8")
        add(Stage(f"train-residual/{t}/table8/b{seed}",
                  ["train-residual", "--base", str(ckpt), "--task", t, *TABLE8_FLAGS, "--execute", str(SPI_EXECUTE),
                   "--out", str(run), "--no-progress"],
                  [run / "checkpoint" / "config.json", run / "train_summary.json"], needs=[trained], owned=False,
                  expect={"steps": TABLE8[t][0]}))
        add(_eval(f"eval-base/{t}/table8/s{seed}", trained, ckpt, t, out / f"{t}__base__s{seed}.json", prof,
                  {"policy.steps": steps_for(None if r is None else r.demos), "config.execute": SPI_EXECUTE,
                   **base_expect}, episodes=TABLE8_EPISODES))
        add(_eval(f"eval-residual/{t}/table8/b{seed}", f"train-residual/{t}/table8/b{seed}", run / "checkpoint", t,
                  out / f"{t}__full__b{seed}.json", prof,
                  {"policy.steps": TABLE8[t][0], "config.execute": SPI_EXECUTE}, episodes=TABLE8_EPISODES))

    def baseline(t: str, policy: str) -> None:
        short = LEROBOT_SHORT[policy]
        run = Path("runs/lerobot") / f"{t}__{short}__s42"
        name = f"train-lerobot/{t}/{short}"
        needs = [demos(x) for x in (PAPER_TASK_SPECS if t == "all" else [t])]
        add(Stage(name, ["train-lerobot", "--task", t, "--policy", policy, "--budget", budget,
                         "--no-progress"], [run / "checkpoint" / "config.json"], needs=needs, owned=False))
        for on in (PAPER_TASK_SPECS if t == "all" else [t]):
            file = f"{t}__{short}.json" if t != "all" else f"all__{short}__{on}.json"
            add(_eval(f"eval-lerobot/{t}/{short}" + (f"/{on}" if t == "all" else ""), name, run / "checkpoint", on,
                      Path(f"results/baselines_{cfg.profile}") / file, prof,
                      {"policy.steps": profile.lerobot.steps_for(policy), "policy.budget": budget}))

    def baseline_plateau(t: str, policy: str) -> None:
        """DP or ACT trained to PLATEAU's steps, its curve on development seeds, and (once that curve exists) its
        chosen snapshot on the test seeds."""
        steps, every = PLATEAU[policy]
        short = LEROBOT_SHORT[policy]
        run = Path("runs/lerobot") / f"{t}__{short}__s42__{steps // 1000}k"  # apart from the cpu-budget run
        name = f"train-lerobot/{t}/{short}/{steps // 1000}k"
        add(Stage(name, ["train-lerobot", "--task", t, "--policy", policy, "--budget", budget, "--steps", str(steps),
                         "--save-every", str(PLATEAU_SAVE_EVERY), "--out", str(run), "--no-progress"],
                  [run / "checkpoint" / "config.json"], needs=[demos(t)], owned=False))
        curve = Path("results/dev") / run.name / "curve.json"
        add(Stage(f"curve/{t}/{short}/{steps // 1000}k",
                  ["curve", "--run", str(run), "--task", t, "--every", str(every), "--episodes", "50", "--workers", "1",
                   "--no-progress"], [curve], needs=[name], owned=False))
        step = plateau_choice(curve, steps)
        if step is None:
            return
        add(_eval(f"eval-lerobot/{t}/{short}/plateau", f"curve/{t}/{short}/{steps // 1000}k",
                  run / "snapshots" / f"step_{step:07d}", t,
                  Path(f"results/baselines_{cfg.profile}_plateau") / f"{t}__{short}.json", prof,
                  {"policy.steps": step, "policy.budget": budget}))
        if policy != "diffusion":
            return
        # The s40 rule: every curve snapshot under `--gripper binary` on the development seeds, then (adopted) the
        # binary snapshot on the test seeds beside the continuous row.
        for point in json.loads(curve.read_text())["points"]:
            k = point["step"]
            add(_eval(f"eval-lerobot/{t}/dp/binary/{k // 1000}k", f"curve/{t}/{short}/{steps // 1000}k",
                      run / "snapshots" / f"step_{k:07d}", t, dp_binary_dev(t, k), prof,
                      {"policy.steps": k, "config.gripper": "binary"}, episodes=50,
                      extra=("--seed", str(DEV_SEED_START), "--gripper", "binary")))
        chosen = gripper_choice(curve, t)
        if chosen is not None and chosen[1]["ci95"][0] > 0:
            k = chosen[0]
            add(_eval(f"eval-lerobot/{t}/dp_binary/plateau", f"eval-lerobot/{t}/dp/binary/{k // 1000}k",
                      run / "snapshots" / f"step_{k:07d}", t,
                      Path(f"results/baselines_{cfg.profile}_plateau") / f"{t}__dp_binary.json", prof,
                      {"policy.steps": k, "policy.budget": budget, "config.gripper": "binary"},
                      extra=("--gripper", "binary")))

    # Group-major order (the headline rows first): with --jobs N, stages start in this order as their inputs appear.
    for group in [g for g in GROUPS if g in cfg.only]:
        for t in tasks:
            if group == "table1":  # every base seed first (the headline rows), then OAR on its bases
                for seed in prof.seeds:
                    eval_base(t, "no_both", seed=seed)
                    eval_base(t, "full", seed=seed)
                for seed in prof.oar_base_seeds:
                    oar(t, "full", [], None, seed)
            elif group == "fig6" and t in FIG6_TASKS:
                oar(t, "full", [], None)
                for variant, flags in FIG6_VARIANTS.items():
                    oar(t, variant, flags, prof.fig6_steps)
            elif group == "table3":
                for seed in prof.seeds:
                    eval_base(t, "no_ds", seed=seed)
                    eval_base(t, "no_progress", seed=seed)
            elif group == "baselines":
                baseline(t, "diffusion")
                baseline(t, "act")
            elif group == "baselines_plateau":
                baseline_plateau(t, "diffusion")
                baseline_plateau(t, "act")
            elif group == "table8" and t in TABLE8_TASKS:
                for seed in prof.oar_base_seeds:
                    oar_table8(t, seed)
            elif group == "relative":  # beyond the paper: the same rows on relative state features
                for seed in prof.seeds:
                    eval_base(t, "no_both", seed=seed, features="relative")
                    eval_base(t, "full", seed=seed, features="relative")
            elif group in DATA_GROUPS and t in DATA_GROUPS[group]:  # beyond the paper's data
                r = DATA_GROUPS[group][t]
                for ablation in ("full", "no_both"):  # SPI's seeds first
                    for seed in prof.seeds:
                        eval_base(t, ablation, seed=seed, features=r.features, num=r.demos, history=r.history,
                                  recovery=r.recovery, recovery_seed_start=r.recovery_seed_start)
        if group == "multitask":
            for ablation in ("full", "no_both"):
                for t in PAPER_TASK_SPECS:
                    eval_base("all", ablation, on=t)
            if "baselines" in cfg.only:  # the paper's double-dagger rows: one DP / ACT on all four tasks
                baseline("all", "diffusion")
                baseline("all", "act")
    return list(stages.values())


def _strip(argv: list[str]) -> list[str]:
    """An eval command without the switches that do not change its result (workers, progress bar)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        if a == "--workers":
            skip = True
            continue
        if a not in ("--no-progress", "--progress"):
            out.append(a)
    return out


def current_demo_hash(tasks: list[str], demos: int | None = None, root: Path = Path("data/demos")) -> str | None:
    """The demo hash a checkpoint trained now on `tasks` (from `root`) would record (None: a set is not made yet).

    With `demos` (the plan's `scvla demos --num`), a set not made yet counts as the shipped one where that command
    will install it: on a fresh clone the committed rows are adopted, not re-trained before the demos stage runs."""
    hashes = []
    for t in tasks:
        manifest = root / t / "manifest.json"
        if not manifest.exists() and demos is not None and shipped_folder(t, demos, "state", 0) is not None:
            hashes.append(shipped_hash([t]))
            continue
        try:
            hashes.append(json.loads(manifest.read_text()).get("demo_hash"))
        except (OSError, json.JSONDecodeError, UnicodeDecodeError):
            return None
    return "+".join(hashes) if hashes and all(hashes) else None


def _flag(argv: list[str], name: str) -> str | None:
    return argv[argv.index(name) + 1] if name in argv[:-1] else None


def adopt_existing(s: Stage, demos: int | None = None, plan: dict[str, Stage] | None = None) -> bool:
    """An evaluation JSON counts as done if the same command made it (up to workers / progress) from a policy
    trained on today's demo sets (its recorded demo hash equals theirs, or the shipped sets' where `scvla demos
    --num demos` has yet to install them): rows on other draws are re-run. With `plan` (name -> stage), the demo
    sets are those the evaluated training reads (its --data-root, its demos stage's --num).
    (The runner also checks the stage's `expect`: a row at another budget's step count is re-run too.)"""
    if s.argv[0] != "eval" or not s.outputs[0].exists():
        return False
    root = Path("data/demos")
    trained = (plan or {}).get(s.needs[0]) if s.needs else None
    if trained is not None and _flag(trained.argv, "--data-root") is not None:
        root = Path(_flag(trained.argv, "--data-root"))
        made_by = [plan[n] for n in trained.needs if n in plan]
        demos = int(_flag(made_by[0].argv, "--num")) if made_by and _flag(made_by[0].argv, "--num") else None
    try:
        result = json.loads(s.outputs[0].read_text())
        recorded = shlex.split(result.get("command", ""))
    except (json.JSONDecodeError, UnicodeDecodeError, ValueError, AttributeError):
        return False
    if _strip(recorded[1:]) != _strip(s.argv):
        return False
    policy = result.get("policy") or {}
    expected = current_demo_hash(policy.get("tasks") or [result.get("task")], demos, root)
    return expected is not None and policy.get("demo_hash") == expected


def demo_set_notes(tasks: list[str], shipped: Path | None = None) -> list[str]:
    """One line per task whose demo set here is not the one the repository ships (`scvla.data.shipped`).

    Motion planning is a pure function of (task, seed, settings) on one machine, but not across machines, so the
    committed rows train on the shipped sets; a set planned here (`scvla demos --plan`) re-runs every row rather
    than being compared with them. Say it before the first stage starts."""
    notes = []
    for t in tasks:
        here, recorded = current_demo_hash([t]), shipped_hash([t], shipped)
        if here and recorded and here != recorded:
            notes.append(f"[reproduce] {t}: the demos here ({here}) are not the shipped set the committed results "
                         f"train on ({recorded}); their rows re-run on this set (demos planned on another CPU differ "
                         "in their last bits; delete data/demos/" + t + " to install the shipped set)")
    return notes


def dry_run_label(runner: StageRunner, s: Stage, needed: set[str]) -> str:
    """What `--dry-run` says of a stage. A needed demos, training or curve stage whose outputs already exist (made
    outside this runner, e.g. by hand with the same command) 'resumes': it finishes at once (a curve reuses its
    points' results), it does not redo."""
    st = runner.status(s)
    if s.name not in needed:
        return "not needed"
    if st in ("done", "stale"):
        return st
    if not s.owned and s.argv[0] in ("demos", "train-base", "train-residual", "train-lerobot", "curve") and all(
            Path(p).exists() for p in s.outputs):
        return "resumes"
    return "to run"


def run_reproduce(cfg: ReproduceConfig) -> list[Stage]:
    stages = build_plan(cfg)
    for line in demo_set_notes(resolve_tasks(cfg.tasks)):
        print(line)
    root = Path(f"runs/reproduce_{cfg.profile}")
    adopt = functools.partial(adopt_existing, demos=PROFILES[cfg.profile].reproduce.demos,
                              plan={s.name: s for s in stages})
    runner = StageRunner(root / "stages.json", jobs=cfg.jobs, log_dir=root / "logs", adopt=adopt,
                         progress=cfg.progress)
    if cfg.dry_run:
        assign_keys(stages)
        needed = runner.needed(stages)  # records adoptions of earlier results, runs nothing
        counts: dict[str, int] = {}
        for i, s in enumerate(stages, 1):
            st = dry_run_label(runner, s, needed)
            counts[st] = counts.get(st, 0) + 1
            print(f"[{i:3d}/{len(stages)}] {st:10s} {s.name:42s} $ {s.command}")
            if s.argv[0] == "curve" and not any(s.name in x.needs for x in stages):  # its test row is not planned yet
                print(f"      {'later':10s} its chosen snapshot on the test seeds, planned once this curve has run")
        print("  ".join(f"{k}: {v}" for k, v in counts.items()) + "   ('not needed': every result after it exists;"
              " 'stale': made by the same command at settings that have changed since; 'resumes': its outputs are "
              "here, it only checks or finishes them)")
        return stages
    print(f"[reproduce] profile {cfg.profile}, groups {', '.join(cfg.only)}: {len(stages)} stages, {cfg.jobs} at a time")
    runner.run(stages)
    while len(again := build_plan(cfg)) > len(stages):  # stages planned from what the last pass made (a curve's choice)
        stages = again
        print(f"[reproduce] {len(stages)} stages now that earlier ones have chosen what follows them")
        runner.run(stages)
    if cfg.report:
        report = ReportConfig()
        with single_writer(report.out_path().parent, "scvla reproduce (report)"):  # as `scvla report` would
            write_report(report)
    return stages


__all__ = ["GROUPS", "PAPER_GROUPS", "ReproduceConfig", "adopt_existing", "build_plan", "demo_set_notes", "run_reproduce"]
