"""`scvla pipeline`: the whole method on one task, end to end (what `make demo` runs).

    demonstrations -> Stage I SPI training -> evaluation -> Stage II OAR training -> evaluation
    -> a rollout video -> report folder (report.md, result JSON, learning-curve PNGs)

The embedded default (PlaceSphere-v1, 40 demos, 4k SPI steps, 12k RL steps, 20 evaluation
episodes each) takes about 10 minutes on a 2-core CPU (measured from a fresh clone). Every stage is cached in <out>/stages.json:
re-running after an interrupt continues where it stopped, and changing one stage's settings
re-runs that stage and the ones after it only. `--dry-run` prints the plan and what is cached.
"""

from __future__ import annotations

import dataclasses
import json
import shlex
from dataclasses import dataclass
from pathlib import Path

from scvla import checks
from scvla.envs.tasks import resolve_tasks
from scvla.errors import ScvlaError
from scvla.io import atomic_path, write_json_atomic
from scvla.pipeline.stages import Stage, StageRunner, assign_keys
from scvla.profiles import PROFILES
from scvla.provenance import code_version

BUDGET = "cpu"  # the profile of every setting the pipeline does not set itself (batch sizes, evaluation cadence, ...)


@dataclass(frozen=True)
class PipelineConfig:
    """`scvla pipeline`: demos -> SPI -> eval -> OAR -> eval -> report, on one task, every stage cached."""

    task: str = "PlaceSphere-v1"
    out: Path = Path("outputs/pipeline")
    """Everything goes here: demos/, base/, residual/, eval/, report/, stages.json."""
    demos: int = 40
    """Successful motion-planner demonstrations to make (the paper: 100)."""
    demo_workers: int = 2
    base_steps: int = 4000
    """Stage I optimiser steps (batch 32; the `cpu` budget is 12k, the paper 50k)."""
    base_threads: int = 0
    """Torch threads of the Stage I training (0: the cores free when it starts; on a quiet machine both)."""
    rl_steps: int = 12000
    """Stage II env transitions (the `cpu` budget is 40k, the paper 500k)."""
    rl_learning_starts: int = 1000
    """Stage II warm-up: base policy only, lambda = 0."""
    rl_exploration_steps: int = 3000
    """Stage II ramp of lambda from 0 to the task's residual scale."""
    eval_episodes: int = 20
    """Episodes per evaluation (seeds 1000000 onwards; the paper: 50)."""
    rl_eval_episodes: int = 5
    """Episodes of each of Stage II's four in-training evaluations (its learning curve; development seeds)."""
    seed: int = 0
    """Seeds Stage I (seed + 42, the `train-base` default) and Stage II (seed)."""
    max_episode_steps: int | None = None
    """Episode limit of Stage II and the evaluations (default: the paper's limit for the task, 500 for PlaceSphere)."""
    video: bool = True
    """Render one rollout of the final policy (mp4; a PNG strip without an mp4 writer)."""
    video_size: int | None = None
    """Its width and height in pixels (default: the task's render camera, 512)."""
    dry_run: bool = False
    """Print the stages and whether each is cached, then stop."""
    progress: bool = True
    """Progress of the stages: a bar on a terminal, a line a minute into a log file (their stage keys and cached
    results do not depend on it: stages are recorded with --no-progress)."""

    def __post_init__(self):
        resolve_tasks(self.task)  # a wrong task name fails here, in one line
        if "," in self.task or self.task == "all":
            raise ScvlaError(f"--task {self.task!r}: scvla pipeline runs one task; use `scvla reproduce` for several")
        for f in ("demos", "demo_workers", "base_steps", "rl_steps", "eval_episodes", "rl_eval_episodes",
                  "max_episode_steps"):
            checks.at_least("--" + f.replace("_", "-"), getattr(self, f), 1)
        checks.at_least("--base-threads", self.base_threads, 0)
        checks.at_least("--rl-learning-starts", self.rl_learning_starts, 0)
        checks.at_least("--rl-exploration-steps", self.rl_exploration_steps, 0)
        checks.at_least("--seed", self.seed, 0)
        checks.at_least("--video-size", self.video_size, 16)
        checks.output_path("--out", self.out, "dir")
        # The Stage II settings as its stage will pass them: a bad combination fails now, not after Stage I.
        from scvla.train.residual import TrainResidualConfig

        try:
            TrainResidualConfig(base=self.out / "base" / "checkpoint", task=self.task, budget=BUDGET,
                                out=self.out / "residual", seed=self.seed, total_steps=self.rl_steps,
                                learning_starts=self.rl_learning_starts, exploration_steps=self.rl_exploration_steps,
                                max_episode_steps=self.max_episode_steps)
        except ScvlaError as e:
            msg = str(e)
            for ours, theirs in (("--rl-steps", "--total-steps"), ("--rl-learning-starts", "--learning-starts"),
                                 ("--rl-exploration-steps", "--exploration-steps")):
                msg = msg.replace(theirs, ours)
            batch = PROFILES[BUDGET].residual.batch_size
            raise ScvlaError(f"{msg} (Stage II runs at the {BUDGET} budget's batch size {batch})") from None


def plan(cfg: PipelineConfig) -> list[Stage]:
    t, o = cfg.task, cfg.out
    demos, base, res = o / "demos" / t, o / "base", o / "residual"
    ev = o / "eval"
    limit = [] if cfg.max_episode_steps is None else ["--max-episode-steps", str(cfg.max_episode_steps)]
    eval_args = ["--task", t, "--episodes", str(cfg.eval_episodes), "--workers", "2", *limit]
    stages = [
        Stage("demos", ["demos", "--task", t, "--num", str(cfg.demos), "--workers", str(cfg.demo_workers),
                        "--out", str(demos)], [demos / "manifest.json"]),
        Stage("train-base", ["train-base", "--task", t, "--data-root", str(o / "demos"), "--out", str(base),
                             "--budget", BUDGET, "--steps", str(cfg.base_steps), "--seed", str(cfg.seed + 42),
                             "--num-threads", str(cfg.base_threads)],
              [base / "checkpoint" / "config.json", base / "train_summary.json"], needs=["demos"]),
        Stage("eval-base", ["eval", "--checkpoint", str(base / "checkpoint"), *eval_args, "--out",
                            str(ev / "base.json")], [ev / "base.json"], needs=["train-base"]),
        Stage("train-residual", ["train-residual", "--base", str(base / "checkpoint"), "--task", t, "--budget", BUDGET,
                                 "--out", str(res), "--seed", str(cfg.seed), "--total-steps", str(cfg.rl_steps),
                                 "--learning-starts", str(cfg.rl_learning_starts),
                                 "--exploration-steps", str(cfg.rl_exploration_steps),
                                 "--eval-every", str(max(cfg.rl_steps // 4, 1)), "--eval-episodes",
                                 str(cfg.rl_eval_episodes), *limit],
              [res / "checkpoint" / "config.json", res / "train_summary.json"], needs=["train-base"]),
        Stage("eval-residual", ["eval", "--checkpoint", str(res / "checkpoint"), *eval_args, "--out",
                                str(ev / "residual.json")], [ev / "residual.json"], needs=["train-residual"]),
    ]
    if cfg.video:
        stages.append(Stage("video", ["eval", "--checkpoint", str(res / "checkpoint"), "--task", t, "--episodes", "1",
                                      "--workers", "1", "--video", "--no-progress", *limit,
                                      *([] if cfg.video_size is None else ["--video-size", str(cfg.video_size)]),
                                      "--out", str(ev / "video.json")],
                            [ev / "video.json"], needs=["train-residual"]))
    return stages


def command_of(cfg: PipelineConfig) -> str:
    """The `scvla pipeline` command line that gives `cfg` (non-default settings only)."""
    default = PipelineConfig()
    args = ["scvla", "pipeline"]
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if v != getattr(default, f.name) and f.name != "dry_run":
            flag = "--" + f.name.replace("_", "-")
            args += [flag if v is True else "--no-" + flag[2:]] if isinstance(v, bool) else [flag, str(v)]
    return shlex.join(args)


def _row(name: str, r: dict) -> str:
    s = r["summary"]
    ml = "—" if s["mean_length_success"] is None else f"{s['mean_length_success']:.1f}"
    lo, hi = s["success_ci95"]
    return f"| {name} | {s['successes']}/{s['episodes']} = {s['success_rate']:.2f} [{lo:.2f}, {hi:.2f}] | {ml} |"


def _seed_result(r: dict) -> "SeedResult":
    from scvla.eval.compare import SeedResult

    eps = r["episodes"]
    return SeedResult(0, {e["seed"]: bool(e["success"]) for e in eps}, {e["seed"]: int(e["length"]) for e in eps})


def oar_effect(base_r: dict, res_r: dict) -> tuple[dict, str]:
    """OAR against the very base it refines, paired by episode seed: success, and length on the episodes both
    succeed in, each with its 95% interval, p-value and the project's verdict. One checkpoint: the verdict speaks
    for it, not for the method (that needs several training seeds, `scvla reproduce`)."""
    from scvla.eval.compare import paired_comparison, paired_length, verdict

    a, b = [_seed_result(res_r)], [_seed_result(base_r)]
    sr = paired_comparison(a, b, min_seeds=1)
    ln = paired_length(a, b)
    out = dict(success=sr, length=ln)
    text = (f"OAR effect (paired on {sr['pairs']} episodes, this checkpoint): success {sr['diff']:+.2f} "
            f"[{sr['ci95'][0]:+.2f}, {sr['ci95'][1]:+.2f}], p = {sr['p_value']:.2f}, {sr['verdict']}")
    if ln is None:
        text += "; length: no episode succeeds under both, nothing to compare"
    else:
        lo, hi = ln["length_ci95"]
        # "OAR shortens episodes" is the claim: its verdict reads the difference the other way round
        ln["verdict"] = verdict(-hi, -lo, ln["length_p_value"], seeds=1, min_seeds=1)
        text += (f"; length on the {ln['length_pairs']} episodes both succeed in {ln['length_diff']:+.1f} steps "
                 f"[{lo:+.1f}, {hi:+.1f}], p = {ln['length_p_value']:.2f}, shorter: {ln['verdict']}")
    if sr["verdict"] == "not shown" and (ln is None or ln["verdict"] == "not shown"):
        half = 1.96 * 0.5 / max(sr["pairs"], 1) ** 0.5
        text += (f". {sr['pairs']} episodes cannot show a success difference under about +-{half:.2f}: "
                 "use --eval-episodes 100 or more, and several training seeds, for a claim")
    return out, text + "."


def write_report(cfg: PipelineConfig, stages: list[Stage]) -> Path:
    """<out>/report/: report.md, results.json, learning curves, the rollout video (copied from the stages)."""
    from scvla.eval.plots import plot_learning_curves

    o = cfg.out
    rep = o / "report"
    rep.mkdir(parents=True, exist_ok=True)
    base_r = json.loads((o / "eval" / "base.json").read_text())
    res_r = json.loads((o / "eval" / "residual.json").read_text())
    manifest = json.loads((o / "demos" / cfg.task / "manifest.json").read_text())
    base_sum = json.loads((o / "base" / "train_summary.json").read_text())
    res_sum = json.loads((o / "residual" / "train_summary.json").read_text())
    figs = [plot_learning_curves({"SPI + OAR (training episodes)": o / "residual"}, rep / "oar_train_curve.png",
                                 source="train", window=20, title=f"{cfg.task}: Stage II training episodes"),
            plot_learning_curves({"SPI + OAR (deterministic, eval scale)": o / "residual"}, rep / "oar_eval_curve.png",
                                 source="eval", title=f"{cfg.task}: Stage II periodic evaluation (5 episodes)")]
    media = []
    for ext in (".mp4", ".png", "_still.png"):
        src = o / "eval" / f"video{ext}"
        if src.exists():
            with atomic_path(rep / f"rollout{ext}") as tmp:
                tmp.write_bytes(src.read_bytes())
            media.append(f"rollout{ext}")
    effect, effect_text = oar_effect(base_r, res_r)
    write_json_atomic(rep / "results.json", dict(task=cfg.task, config={k: str(v) for k, v in vars(cfg).items()},
                                                 code=code_version(), base=base_r, residual=res_r,
                                                 oar_effect=effect))
    table = ["| policy | success (95% interval) | mean completion length of successes |", "|---|---|---|",
             _row("SC-VLA (SPI), Stage I", base_r), _row("SC-VLA (SPI, OAR), Stage I + II", res_r)]
    seeds = f"{base_r['config']['seed']}..{base_r['config']['seed'] + cfg.eval_episodes - 1}"
    lines = [f"# SC-VLA pipeline report: {cfg.task}", "",
             f"Made by `{command_of(cfg)}` at commit `{(code_version().get('commit') or '?')[:10]}`. Evaluation seeds {seeds} (never used for demos "
             "or training).", "", *table, "",
             effect_text, "",
             "## Stages", "", "| stage | command | seconds |", "|---|---|---|"]
    state = json.loads((o / "stages.json").read_text())
    for s in stages:
        lines.append(f"| {s.name} | `{s.command}` | {state.get(s.name, {}).get('seconds', '—')} |")
    lines += ["", "## Details", "",
              f"* Demonstrations: {manifest['num_episodes']} successful ({manifest['stats']['attempts']} seeds tried), "
              f"mean length {manifest['mean_length']:.1f}, control mode {manifest.get('control_mode')}.",
              f"* Stage I: {base_sum['steps']} steps in {base_sum['seconds']:.0f} s; validation "
              + ", ".join(f"{k.split('/')[-1]} {v:.4f}" for k, v in base_sum.items() if k.startswith("val/")) + ".",
              f"* Stage II: {res_sum['steps']} env steps, {res_sum['updates']} SAC updates, {res_sum['episodes']} "
              f"episodes in {res_sum['seconds']:.0f} s ({res_sum['env_steps_per_s']} env steps/s without evaluation).",
              "", "## Figures", "", "![Stage II training](oar_train_curve.png)", "",
              "![Stage II evaluation](oar_eval_curve.png)", ""]
    lines += [f"Rollout of the final policy (seed {base_r['config']['seed']}): [{m}]({m})" for m in media
              if not m.endswith("_still.png")]
    if "rollout_still.png" in media:
        lines += ["", "What SPI imagines at each plan, mid-episode: the orange arrow runs from the gripper to where it "
                  "expects to be ds_horizon steps later, the green dot is where it really was (both offsets drawn 3x); the "
                  "bottom bars are predicted progress (orange) against t / T (green).", "",
                  "![imagination overlay](rollout_still.png)"]
    with atomic_path(rep / "report.md") as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    print("\n" + "\n".join(table))
    print(f"report: {rep / 'report.md'}  (+ results.json, {', '.join(p.name for p in figs)}"
          + (f", {', '.join(media)}" if media else "") + ")")
    print("\n" + effect_text)  # the last line: what the run's own data supports, with its interval
    return rep / "report.md"


def run_pipeline(cfg: PipelineConfig) -> Path | None:
    stages = plan(cfg)
    runner = StageRunner(cfg.out / "stages.json", jobs=1, progress=cfg.progress)
    if cfg.dry_run:
        assign_keys(stages)
        for i, s in enumerate(stages, 1):
            print(f"[{i}/{len(stages)}] {s.name:15s} {runner.status(s):8s} $ {s.command}")
        return None
    print(f"[pipeline] {cfg.task}: {len(stages)} stages -> {cfg.out} (re-run to resume; finished stages are cached)")
    runner.run(stages, header=lambda i, n, s, what: print(f"\n=== [{i}/{n}] {s.name}: {what}", flush=True))
    return write_report(cfg, stages)


__all__ = ["PipelineConfig", "command_of", "plan", "run_pipeline", "write_report"]
