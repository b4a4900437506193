"""Closed-loop evaluation in ManiSkill (`scvla eval`).

Each worker process builds its own env and policy from a picklable `PolicySpec`, then
runs whole episodes for the seeds it is handed; the policy's noise is re-seeded from the
episode seed, so results do not depend on which worker ran what. An episode ends at the
first success (ManiSkill terminates on success) or at the task's step limit. Recorded per
episode: seed, success, length, the task's milestones reached and those still holding at its last step
(`scvla.envs.milestones`: where a failure stopped, and in what state it ended); for SPI policies also the
imagination quality: predicted progress against the realised t / T (successful episodes), and predicted
delta-state against the TCP motion that actually followed.
"""

from __future__ import annotations

import json
import math
import queue
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from scvla import checks
from scvla.runtime import Device, progress_bar, resolve_device, worker_context
from scvla.checkpoint import weights_hash
from scvla.data.format import MANIFEST_FILE
from scvla.data.targets import delta_state
from scvla.envs.factory import EnvConfig, ScvlaEnv
from scvla.envs.milestones import MilestoneTracker
from scvla.envs.tasks import get_task
from scvla.errors import ScvlaError, environment_fault, is_environment_fault
from scvla.eval.factory import PolicySpec, build_policy
from scvla.eval.journal import EpisodeJournal, folder_fingerprint
from scvla.eval.stats import wilson_interval
from scvla.io import atomic_path, write_json_atomic
from scvla.policies.base import GRIPPER_MODES, RESIDUAL_DIRECTIONS, SPI_EXECUTE, ChunkExecutor, Policy
from scvla.provenance import code_version, portable_path
from scvla.runfolder.checkpoint_info import LEROBOT, RESIDUAL, SPI_BASE, CheckpointInfo, describe
from scvla.runfolder.runlog import training_curves
from scvla.runfolder.variants import variant_of
from scvla.seeds import TEST_SEED_START, seed_range
from scvla.serve.client import served_checkpoint

OVERLAY_SCALE = 3.0  # the video's imagined / real motion arrows are drawn 3x their length (5 steps are ~2-5 cm)
EVAL_SEED_START = 1_000_000  # demos use seeds from 0 up; evaluation never overlaps them
SPEC_KINDS = {SPI_BASE: "spi", RESIDUAL: "residual", LEROBOT: "lerobot"}  # checkpoint kind -> PolicySpec kind


def run_episode(env: ScvlaEnv, policy: Policy, seed: int, execute: int, ds_horizon: int = 5,
                frames: list | None = None) -> dict:
    """One closed-loop episode; returns its record (and appends rendered frames if asked).

    The policy's chunks are executed by a `ChunkExecutor` (`execute` actions each); a policy that keeps
    its own re-planning period (base + residual, LeRobot) must be evaluated with that period.
    """
    chunked = ChunkExecutor(policy, execute=execute)
    chunked.reset()
    chunked.reseed(seed)
    obs, info = env.reset_fresh(seed)  # a pure function of its seed, whatever this env ran before
    milestones = MilestoneTracker(env, env.cfg.task, info)
    tcp, grip, preds = [obs["tcp_pose"]], [obs["gripper"][0]], []
    success, length = False, env.cfg.episode_limit
    for t in range(env.cfg.episode_limit):
        step = chunked.act([obs])
        if step.planned[0] and (step.progress is not None or step.delta_state is not None):
            preds.append((t, None if step.progress is None else step.progress[0],
                          None if step.delta_state is None else step.delta_state[0]))
        obs, _, _, truncated, info = env.step(step.actions[0])
        tcp.append(obs["tcp_pose"])
        grip.append(obs["gripper"][0])
        if frames is not None:
            frames.append(env.render_frame())
        milestones.update(info, last=info["success"] or truncated or t + 1 == env.cfg.episode_limit)
        if info["success"]:
            success, length = True, t + 1
            break
        if truncated:
            break
    rec = dict(seed=seed, success=success, length=length, milestones=milestones.reached,
               milestones_at_end=milestones.at_end)
    if frames is not None and preds:  # the video shows what SPI imagined at each plan (`scvla.eval.overlay`)
        from scvla.eval.overlay import camera_matrices, draw_frame, plan_marks

        K, E = camera_matrices(env)
        marks = plan_marks([p.astype(np.float64) for p in tcp], preds, ds_horizon, length)
        start = len(frames) - len(marks)
        for i, mark in enumerate(marks):
            frames[start + i] = draw_frame(frames[start + i], mark, K, E, scale=OVERLAY_SCALE)
    prog_err, ds_pos_err, ds_rot_err = [], [], []
    steps = len(tcp) - 1
    for t, p_hat, ds_hat in preds:
        if p_hat is not None and success:
            prog_err.append(abs(float(p_hat[0]) - t / length))
        if ds_hat is not None:
            tf = min(t + ds_horizon, steps)
            real = delta_state(tcp[t].astype(np.float64), grip[t], tcp[tf].astype(np.float64), grip[tf])
            ds_pos_err.append(float(np.linalg.norm(ds_hat[:3] - real[:3])))
            ds_rot_err.append(float(np.abs(ds_hat[3:6] - real[3:6]).mean()))
    if prog_err:
        rec["progress_mae"] = float(np.mean(prog_err))
    if ds_pos_err:
        rec["ds_pos_err_m"] = float(np.mean(ds_pos_err))
        rec["ds_rot_mae_rad"] = float(np.mean(ds_rot_err))
    return rec


def _episodes(spec: PolicySpec, env_cfg: EnvConfig, execute: int, ds_horizon: int, seeds) -> Iterator[dict]:
    """One process's share: its own env and policy, built once, then one record per seed it is given."""
    import torch

    torch.set_num_threads(1)
    env, policy = ScvlaEnv(env_cfg), build_policy(spec, env_cfg.task, env_cfg.obs_mode)
    for seed in seeds:
        yield run_episode(env, policy, seed, execute, ds_horizon)


def _worker(args: tuple, todo, done) -> None:
    """An evaluation process: episodes for the seeds it takes from `todo` (until None); records (or the error
    that stopped it) into `done`."""
    try:
        for rec in _episodes(*args, iter(todo.get, None)):
            done.put(rec)
    except BaseException as e:  # noqa: BLE001 - the parent re-raises it
        if is_environment_fault(e):  # a failing disk is the machine's, not the policy's: its one line, not ours
            e = environment_fault(e, doing="reading")
        done.put(e if isinstance(e, ScvlaError) else ScvlaError(f"evaluation worker: {type(e).__name__}: {e}"))


def _from_workers(args: tuple, seeds: list[int], workers: int) -> Iterator[dict]:
    """Records as `workers` worker processes finish them (any order)."""
    ctx = worker_context()
    todo, done = ctx.Queue(), ctx.Queue()
    for s in [*seeds, *[None] * workers]:
        todo.put(s)
    procs = [ctx.Process(target=_worker, args=(args, todo, done), daemon=True) for _ in range(workers)]
    for p in procs:
        p.start()
    try:
        for _ in seeds:
            while True:
                try:
                    rec = done.get(timeout=5)
                    break
                except queue.Empty:
                    if not any(p.is_alive() for p in procs):
                        raise ScvlaError("every evaluation worker exited before the episodes were done") from None
            if isinstance(rec, BaseException):
                raise rec
            yield rec
    finally:
        for p in procs:
            p.terminate()


def summarize(records: list[dict]) -> dict:
    n = len(records)
    succ = [r for r in records if r["success"]]
    lo, hi = wilson_interval(len(succ), n)
    out = dict(episodes=n, successes=len(succ), success_rate=len(succ) / max(n, 1), success_ci95=[lo, hi],
               mean_length_success=float(np.mean([r["length"] for r in succ])) if succ else None,
               std_length_success=float(np.std([r["length"] for r in succ])) if succ else None)
    names = [name for r in records for name in r.get("milestones", {})]
    if names:  # the fraction of episodes that reached each milestone, in the task's order
        out["milestones_reached"] = {name: float(np.mean([bool(r.get("milestones", {}).get(name)) for r in records]))
                                     for name in dict.fromkeys(names)}
    failed = [r for r in records if not r["success"] and "milestones_at_end" in r]
    if failed:  # how the failures ended: the fraction of them in which each milestone holds at the last step
        out["failures_at_end"] = {name: float(np.mean([bool(r["milestones_at_end"].get(name)) for r in failed]))
                                  for name in dict.fromkeys(n for r in failed for n in r["milestones_at_end"])}
    for key in ("progress_mae", "ds_pos_err_m", "ds_rot_mae_rad"):
        vals = [r[key] for r in records if key in r]
        if vals:
            out[f"imagination_{key}"] = float(np.mean(vals))
    return out


def evaluate(spec: PolicySpec, env_cfg: EnvConfig, episodes: int, seed: int, execute: int = SPI_EXECUTE,
             workers: int = 2, ds_horizon: int = 5, progress: bool = True,
             seeds: list[int] | None = None, journal: EpisodeJournal | None = None) -> tuple[dict, list[dict]]:
    """Run `episodes` episodes with seeds seed, seed + 1, ... (or the given `seeds`); returns (summary, records).
    With a `journal`, the episodes an interrupted run of the same evaluation finished are kept, not run again."""
    seeds = list(range(seed, seed + episodes)) if seeds is None else list(seeds)
    episodes = len(seeds)
    kept = journal.load(seeds) if journal is not None else {}
    records: list[dict] = list(kept.values())
    todo = [s for s in seeds if s not in kept]
    if kept:
        print(f"[eval] resuming: {len(kept)} of {episodes} episodes kept from {journal.path}")
    bar = progress_bar(episodes, f"eval {env_cfg.task}", len(records), progress)
    args = (spec, env_cfg, execute, ds_horizon)
    workers = min(workers, len(todo))  # a worker with no episode would only import and build an env (~7 s)
    results = (_episodes(*args, todo) if workers == 1 else _from_workers(args, todo, workers) if workers > 1
               else (rec for rec in ()))  # all kept: nothing to build or run
    try:
        for rec in results:
            records.append(rec)
            if journal is not None:
                journal.append(rec)
            bar.update(1)
            ok = sum(r["success"] for r in records)
            bar.set_postfix(success=f"{ok}/{len(records)}", refresh=False)
    finally:
        bar.close()
        results.close()  # stops the worker processes
    records.sort(key=lambda r: r["seed"])
    return summarize(records), records


@dataclass(frozen=True)
class EvalConfig:
    """`scvla eval`: closed-loop success rate and completion length of a policy in ManiSkill."""

    checkpoint: Path | None = None
    """Checkpoint folder (e.g. runs/base/<run>/checkpoint)."""
    remote: str | None = None
    """Instead of a checkpoint: ws://HOST:PORT of `scvla serve`; the same episodes are run against the served
    policy (its checkpoint's record comes from the server's metadata; API key from $SCVLA_API_KEY)."""
    task: str = "PlaceSphere-v1"
    episodes: int = 50
    seed: int = EVAL_SEED_START
    """First evaluation seed; seeds seed .. seed + episodes - 1. 1,000,000 on: the test seeds, for final rows only;
    choose recipes, steps and variants on the development seeds from 3,000,000 (`scvla.seeds`)."""
    execute: int | None = None
    """Actions executed from each chunk before re-planning (default: SPI 8 of 16, SPI_EXECUTE; LeRobot
    policies their own n_action_steps, DP 8, ACT 20)."""
    residual_scale: float | None = None
    """Base + residual checkpoints only: lambda, the residual scale, at evaluation (default: the checkpoint's
    evaluation scale `residual_scale_eval`, Table 8's half of the training scale; `scvla serve` takes the same
    --residual-scale). An evaluation-time choice: pick it on development seeds."""
    gripper: str = "continuous"
    """"binary": execute the gripper command snapped to the only two values the motion-planned demos use (open +1,
    closed -1; LiftPegUpright -0.6; `scvla.policies.base.BinaryGripper`); "latch": binary, closing at once but
    opening only after the policy has asked to open for execute + 1 consecutive executed steps (`GripperLatch`: one
    chunk's contrary plan cannot drop what the gripper holds); "continuous": as the policy outputs it. An
    execution-time choice."""
    flow_noise: float = 1.0
    """SPI and base + residual checkpoints: the scale of the flow's starting noise, a sampling temperature (1: the
    N(0, I) the policy was trained from; 0: one deterministic chunk per observation). An execution-time choice."""
    residual_direction: str = "learned"
    """Base + residual checkpoints: "reversed" executes a_base - lambda * a_res, the learned residual turned the
    other way (same size, same timing); "random" flips each of its dimensions with probability 1/2, once per
    episode (a random reflection). Controls, not methods: if the residual corrects its base, the learned direction
    beats the reversed one by about twice its gain over the base; if it only perturbs, they tie."""
    states: str = "new"
    """Initial states: "new" (episode seeds from --seed on, never a demo's) or "demos" (the initial states of the
    checkpoint's own demonstrations, the first --episodes of them, read from --demos): the gap between the two is
    how much the policy memorises its demos instead of generalising from them."""
    demos: Path | None = None
    """With --states demos: the demo folder the checkpoint was trained on (default: data/demos/<task>); its
    content hash must be the checkpoint's."""
    workers: int = 2
    device: Device = "auto"
    """Where SPI and base + residual networks run, in every worker: 'auto' (CUDA if torch sees a GPU, else the CPU),
    'cpu' or 'cuda' (LeRobot baselines run on the CPU in their own venv)."""
    obs: str | None = None
    """Observation mode (default: the checkpoint's)."""
    max_episode_steps: int | None = None
    """Default: the paper's limit for the task."""
    out: Path | None = None
    """Result JSON (default: <checkpoint>/../eval/<task>__s<seed>__n<episodes>.json)."""
    video: bool = False
    """Also render the first episode to <out>.mp4 (rgb rendering; slow)."""
    video_size: int | None = None
    """Width and height of the video in pixels (default: the task's render camera, 512; a frame costs about its
    pixel count on the CPU renderer)."""
    progress: bool = True

    def __post_init__(self):
        if (self.checkpoint is None) == (self.remote is None):
            raise ScvlaError("pass exactly one of --checkpoint FOLDER (in-process) or --remote ws://HOST:PORT")
        if self.remote is not None and self.video:
            raise ScvlaError("--video renders in-process: pass --checkpoint instead of --remote")
        get_task(self.task)  # an unknown task fails here, in one line
        checks.at_least("--episodes", self.episodes, 1)
        checks.at_least("--seed", self.seed, 0)
        checks.at_least("--execute", self.execute, 1)
        checks.at_least("--workers", self.workers, 1)
        checks.residual_scale("--residual-scale", self.residual_scale)
        checks.one_of("--obs", self.obs, ["state", "rgb"])
        checks.one_of("--states", self.states, list(INITIAL_STATES))
        if self.states == "demos" and self.remote is not None:
            raise ScvlaError("--states demos reads the checkpoint's demo record: pass --checkpoint instead of --remote")
        if self.demos is not None and self.states != "demos":
            raise ScvlaError("--demos names the demo set of --states demos: add --states demos or drop --demos")
        checks.one_of("--gripper", self.gripper, list(GRIPPER_MODES))
        if not (math.isfinite(self.flow_noise) and self.flow_noise >= 0):
            raise ScvlaError(f"--flow-noise must be a finite number >= 0, got {self.flow_noise}")
        if self.remote is not None and self.flow_noise != 1.0:
            raise ScvlaError("--flow-noise is set where the policy runs: pass --checkpoint instead of --remote")
        checks.one_of("--residual-direction", self.residual_direction, list(RESIDUAL_DIRECTIONS))
        if self.remote is not None and self.residual_direction != "learned":
            raise ScvlaError("--residual-direction is set where the policy runs: pass --checkpoint instead of --remote")
        if self.remote is not None and self.device != "auto":
            raise ScvlaError("--device is set where the policy runs: pass it to `scvla serve`, or --checkpoint "
                             "instead of --remote")
        checks.at_least("--max-episode-steps", self.max_episode_steps, 1)
        checks.output_path("--out", self.out_path(), "file")
        if self.video:
            checks.output_path("--out", self.out_path().with_suffix(".mp4"), "file")
        if self.video_size is not None:
            checks.at_least("--video-size", self.video_size, 16)
            if not self.video:
                raise ScvlaError("--video-size sets the size of --video: add --video or drop --video-size")

    def out_path(self) -> Path:
        if self.out is not None:
            return self.out
        name = (f"{self.task}__demo_states__n{self.episodes}.json" if self.states == "demos"
                else f"{self.task}__s{self.seed}__n{self.episodes}.json")
        if self.remote is not None:
            return Path("outputs") / "eval_remote" / name
        return Path(self.checkpoint).parent / "eval" / name


INITIAL_STATES = ("new", "demos")


def demo_state_seeds(folder: Path, demo_hash: str | None, episodes: int) -> list[int]:
    """The episode seeds of a demo set's first `episodes` demos, checked to be the set a checkpoint trained on."""
    try:
        manifest = json.loads((folder / MANIFEST_FILE).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ScvlaError(f"--states demos: cannot read {folder / MANIFEST_FILE} ({e}): pass --demos with the folder "
                         "the checkpoint was trained on") from None
    if demo_hash is not None and manifest.get("demo_hash") != demo_hash:
        raise ScvlaError(f"--states demos: {folder} holds demo set {manifest.get('demo_hash')}, but the checkpoint "
                         f"was trained on {demo_hash}: pass --demos with the folder it was trained on")
    seeds = [int(e["seed"]) for e in manifest["episodes"]]
    if episodes > len(seeds):
        raise ScvlaError(f"--states demos: {folder} holds {len(seeds)} demos; pass --episodes {len(seeds)} or fewer")
    return seeds[:episodes]


def residual_variant(train_cfg: dict) -> str:
    """Short name of a residual run's reward variant (`scvla.runfolder.variants`)."""
    return variant_of(train_cfg)


def run_eval(cfg: EvalConfig) -> dict:
    device = resolve_device(cfg.device).type  # first: a missing GPU is one line before any checkpoint is read
    if cfg.remote is not None:
        served = served_checkpoint(cfg.remote)  # the served checkpoint's record: kind, tasks, obs_mode, execute, ...
        source, trained_obs, tasks, period = (cfg.remote, served.get("obs_mode"), served.get("tasks", []),
                                              served.get("execute"))
    else:
        info = describe(cfg.checkpoint)
        source, trained_obs, tasks, period = cfg.checkpoint, info.obs_mode, info.tasks, info.execute
    obs_mode = cfg.obs or trained_obs or "state"
    if trained_obs and obs_mode != trained_obs:
        raise ScvlaError(f"{source} was trained with obs mode {trained_obs!r}, not {obs_mode!r}: "
                         f"drop --obs or pass --obs {trained_obs}")
    if cfg.task not in tasks:
        raise ScvlaError(f"{source} was trained on {tasks}, not {cfg.task!r}: "
                         "evaluate it on one of those tasks")
    env_cfg = EnvConfig(task=cfg.task, obs_mode=obs_mode, max_episode_steps=cfg.max_episode_steps)
    execute = next(v for v in (cfg.execute, period, SPI_EXECUTE) if v is not None)
    if cfg.remote is not None:
        spec = PolicySpec("remote", cfg.remote, gripper=cfg.gripper, execute=execute)
        policy_record = dict(kind="remote", remote=cfg.remote, served=served)
        ds_horizon = served["ds_horizon"]
    else:
        spec = PolicySpec(SPEC_KINDS[info.kind], str(cfg.checkpoint), residual_scale=cfg.residual_scale,
                          gripper=cfg.gripper, execute=execute, flow_noise=cfg.flow_noise,
                          residual_direction=cfg.residual_direction, device=device)
        policy_record, ds_horizon = checkpoint_record(info), info.ds_horizon
        if cfg.device == "cuda" and spec.kind == "lerobot":
            raise ScvlaError(f"--device cuda: {source} is a LeRobot baseline, which runs on the CPU in its own venv: "
                             "drop --device")
        if cfg.residual_scale is not None and spec.kind != "residual":
            raise ScvlaError(f"--residual-scale applies to base + residual checkpoints; {source} is a "
                             f"{info.kind!r} checkpoint: drop --residual-scale")
        if spec.kind == "residual":  # the lambda that ran: --residual-scale, else the checkpoint's evaluation scale
            policy_record["residual_scale_eval"] = info.residual.scale(cfg.residual_scale)
    if spec.kind in ("spi", "residual"):
        build_policy(spec, cfg.task, obs_mode)  # a checkpoint that cannot load fails here, before workers start
    seeds = None
    if cfg.states == "demos":
        seeds = demo_state_seeds(cfg.demos or Path("data/demos") / cfg.task, policy_record.get("demo_hash"),
                                 cfg.episodes)
    out = cfg.out_path()
    # what makes the episodes what they are: the policy's files and the settings they ran under (not the seeds: a
    # journal's records are kept per seed; not the workers or the progress bar)
    journal = EpisodeJournal(out, dict(
        policy=policy_record, files=None if cfg.remote else folder_fingerprint(cfg.checkpoint),
        base_files=(folder_fingerprint(info.residual.base_checkpoint)
                    if cfg.remote is None and info.residual and info.residual.base_checkpoint.exists() else None),
        env=asdict(env_cfg), execute=execute, ds_horizon=ds_horizon, device=device,
        settings={k: str(getattr(cfg, k)) for k in ("remote", "task", "residual_scale", "gripper", "flow_noise",
                                                    "residual_direction", "states", "demos")}))
    summary, records = evaluate(spec, env_cfg, cfg.episodes, cfg.seed, execute, cfg.workers,
                                ds_horizon=ds_horizon, progress=cfg.progress, seeds=seeds, journal=journal)
    result = dict(
        kind="eval", task=cfg.task, policy=policy_record,
        summary=summary,
        config={k: (portable_path(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()}
        | {"execute": execute, "seed_range": "demo" if seeds is not None else seed_range(cfg.seed)}
        | ({"device": device} if cfg.remote is None else {}),  # the device that ran (remote: the server's)
        command=" ".join(["scvla"] + sys.argv[1:]), code=code_version(), seconds=round(journal.seconds(), 1),
        episodes=records,
    )
    write_json_atomic(out, result)
    journal.remove()
    if cfg.video:
        save_video(spec, env_cfg, seeds[0] if seeds else cfg.seed, execute, out.with_suffix(".mp4"), ds_horizon,
                   size=cfg.video_size)
    s = summary
    ml = f"{s['mean_length_success']:.1f}" if s["mean_length_success"] is not None else "-"
    reached = "".join(f", {k} {v:.2f}" for k, v in s.get("milestones_reached", {}).items())
    ended = "".join(f", {k} {v:.2f}" for k, v in s.get("failures_at_end", {}).items())
    print(f"{cfg.task}: success {s['successes']}/{s['episodes']} = {s['success_rate']:.2f} "
          f"[{s['success_ci95'][0]:.2f}, {s['success_ci95'][1]:.2f}]  mean length (successes) {ml}"
          f"{'  reached: ' + reached[2:] if reached else ''}"
          f"{'  failures end with: ' + ended[2:] if ended else ''}  -> {out}")
    return result


def checkpoint_record(info: CheckpointInfo) -> dict:
    """What an evaluation result records about the local checkpoint it evaluated."""
    t, ckpt = info.trained, portable_path(info.folder)
    if info.kind == LEROBOT:
        return dict(kind="lerobot", policy_type=info.lerobot.policy_type, checkpoint=ckpt, train_seed=t.seed,
                    demo_hash=t.demo_hash, steps=t.step, train_seconds=t.seconds, budget=t.budget,
                    batch_size=info.lerobot.batch_size, n_action_steps=info.execute,
                    budget_changes=info.lerobot.budget_changes, train_code=t.code, tasks=info.tasks)
    if info.kind == RESIDUAL:
        res = info.residual
        base_seed, base_hash, base_noise, base_features, base_demos = None, None, None, None, None  # base may be gone
        base_recovery = None
        if res.base_checkpoint.exists():
            base = describe(res.base_checkpoint, (SPI_BASE,))
            base_seed, base_hash, base_noise = base.trained.seed, base.trained.demo_hash, base.spi.state_noise
            base_features, base_demos = base.spi.normalizer.state_features, base.trained.demos
            base_recovery = base.trained.recovery_demos
        return dict(kind="residual", variant=res.variant, checkpoint=ckpt, steps=t.step, budget=t.budget,
                    base_checkpoint=portable_path(res.base_checkpoint), train_seed=base_seed, rl_seed=t.seed,
                    demo_hash=base_hash, base_state_noise=base_noise, base_state_features=base_features,
                    base_demos=base_demos, base_recovery_demos=base_recovery,
                    base_weights_hash=res.base_weights_hash,
                    guidance=res.guidance,
                    residual_scale_eval=res.scale(), train_code=t.code, tasks=info.tasks,
                    batch_size=res.sac.get("batch_size"), learner=res.train_cfg.get("learner", "sync"),
                    curves=training_curves(info.folder.parent))
    dit = info.spi.policy.dit_config()
    return dict(kind="spi", checkpoint=ckpt, ablation=info.spi.policy.ablation, train_seed=t.seed,
                demo_hash=t.demo_hash, demos=t.demos, recovery_demos=t.recovery_demos, weights=info.spi.weights,
                weights_hash=weights_hash(info.folder), steps=t.step, batch_size=info.spi.batch_size,
                train_seconds=t.seconds, budget=t.budget, state_noise=info.spi.state_noise,
                state_features=info.spi.normalizer.state_features, obs_history=info.spi.normalizer.obs_history,
                history_stride=info.spi.normalizer.history_stride, train_code=t.code, tasks=info.tasks,
                model=dict(width=dit.width, depth=dit.depth, dropout=dit.dropout), weight_decay=info.spi.weight_decay)


def save_video(spec: PolicySpec, env_cfg: EnvConfig, seed: int, execute: int, path: Path,
               ds_horizon: int = 5, size: int | None = None) -> Path:
    """Render one episode to an mp4 (falls back to a PNG strip without an mp4 writer), SPI's imagination drawn on
    it, and a still of its middle frame to <path stem>_still.png (what a report embeds)."""
    import dataclasses

    import matplotlib.pyplot as plt

    env = ScvlaEnv(dataclasses.replace(env_cfg, render_mode="rgb_array", render_size=size))
    policy = build_policy(spec, env_cfg.task, env_cfg.obs_mode)
    frames: list = []
    run_episode(env, policy, seed, execute, ds_horizon=ds_horizon, frames=frames)
    env.close()
    if frames:  # each file written whole or not at all (a full disk leaves no half video for a report to copy)
        with atomic_path(path.with_name(path.stem + "_still.png")) as tmp:
            plt.imsave(tmp, frames[len(frames) // 2], format="png")
    try:
        import imageio.v2 as imageio

        with atomic_path(path, keep_suffix=True) as tmp:  # ffmpeg picks the container from the name
            imageio.mimsave(tmp, frames, fps=20)
        return path
    except Exception as e:
        if is_environment_fault(e):
            raise
        picks = np.linspace(0, len(frames) - 1, 8).astype(int)
        strip = np.concatenate([frames[i] for i in picks], axis=1)
        png = path.with_suffix(".png")
        with atomic_path(png) as tmp:
            plt.imsave(tmp, strip, format="png")
        return png
