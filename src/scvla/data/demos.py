"""Demonstrations: ManiSkill motion planners -> pd_ee_delta_pose by replay -> HDF5.

For each seed a worker process (1) runs the task's Panda motion-planning solution in
`pd_joint_pos` (holding the last pose with the gripper open for a few steps if success
is not yet reached: PlaceSphere's sphere is often still rolling), (2) converts the plan
to `pd_ee_delta_pose` by replaying it from the same initial simulator state with
ManiSkill's own controller conversion, recording every frame, and (3) keeps the episode
only if the converted replay succeeds at its last step.

Seeds are tried in order; each finished episode is written atomically to its own file
and every attempt is logged, so an interrupted run resumes without duplicates or losses.
The dataset is the first N successful seeds, which makes it independent of timing.
"""

from __future__ import annotations

import contextlib
import io
import json
import multiprocessing as mp
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import h5py
import numpy as np

from scvla.runtime import progress_bar
from scvla.data.format import (
    CONTROL_MODE,
    FORMAT_VERSION,
    MANIFEST_FILE,
    TRAJ_FILE,
    DemoHasher,
    Episode,
    load_dataset_episodes,
    load_episode_file,
    save_episode_file,
    write_episode,
)
from scvla.checkpoint import weights_hash
from scvla.data.shipped import install_shipped, planned_note, shipped_folder
from scvla.envs.factory import EnvConfig, ScvlaEnv, make_maniskill_env
from scvla.envs.tasks import get_task, motion_planning_solutions
from scvla.errors import EnvironmentFault, ScvlaError, environment_fault, is_environment_fault
from scvla.io import append_jsonl, atomic_path, read_jsonl, write_json_atomic
from scvla.provenance import portable_path


@dataclass(frozen=True)
class DemoConfig:
    """`scvla demos`: make N successful pd_ee_delta_pose demonstrations of a task."""

    task: str = "PlaceSphere-v1"
    """ManiSkill task id."""
    num: int = 100
    """Number of successful demonstrations to keep."""
    out: Path | None = None
    """Output folder (default: data/demos/<task>)."""
    obs: Literal["state", "rgb"] = "state"
    """Record the state vector only, or also two camera views."""
    camera_size: int = 128
    """Camera width/height in rgb mode."""
    seed_start: int = 0
    """First seed tried; seeds go up from here. Keep evaluation seeds disjoint (>= 1_000_000)."""
    workers: int = 2
    """Worker processes (one simulator each)."""
    max_attempts: int | None = None
    """Stop after this many attempted seeds (default: 20 x num)."""
    action_noise: float = 0.0
    """Beyond the paper: DART-style recovery data. Each recorded step executes its action plus Gaussian noise of
    this std on the six arm dimensions (units of the normalised pd_ee_delta_pose action, 1 = 0.1 m / 0.1 rad;
    gripper untouched) and records the clean action; the conversion to end-effector control is closed-loop, so
    the next recorded action is the one that steers back to the planned path. 0: off (the paper's demos). The
    noise is drawn from the episode seed: the set stays a pure function of its settings. Default folder:
    data/demos_dart<std>/<task>."""
    recover_from: Path | None = None
    """Beyond the paper: recovery demos, DAgger with the motion planner as the expert (`scvla.train.recovery`).
    An SPI checkpoint: from each seed's initial state (seeds from --seed-start) its policy runs until it has lost
    a milestone it had reached, or stopped moving, or --recover-max-steps; the planner's continuation from that
    simulator state is the demo (a seed the policy succeeds from gives none). The set is --recover-base's demos
    followed by --num recovery demos: one folder, one hash. Default folder: data/demos_recover/<task>."""
    recover_base: Path | None = None
    """With --recover-from: the demo folder the set starts with (the one the checkpoint was trained on); --seed-start
    must lie past its last seed."""
    recover_max_steps: int | None = None
    """With --recover-from: hand over to the planner after at most this many policy steps (default: the task's
    step limit)."""
    progress: bool = True
    """Show a progress bar (only on a terminal); not part of the dataset's record."""
    plan: bool = False
    """Plan on this machine even where the repository ships this very set (`datasets/<task>/`, what the committed
    results train on; planning on another CPU gives other last bits, see `scvla.data.shipped`)."""

    def __post_init__(self):
        get_task(self.task)  # unknown task -> one line with the supported ones
        for name, value, low in (("--num", self.num, 1), ("--workers", self.workers, 1),
                                 ("--camera-size", self.camera_size, 16), ("--seed-start", self.seed_start, 0)):
            if value < low:
                raise ScvlaError(f"{name} {value}: must be >= {low}")
        if self.max_attempts is not None and self.max_attempts < self.num:
            raise ScvlaError(f"--max-attempts {self.max_attempts}: must be at least --num ({self.num})")
        if not (np.isfinite(self.action_noise) and 0.0 <= self.action_noise <= 1.0):
            raise ScvlaError(f"--action-noise {self.action_noise}: must be a std in [0, 1] (0: off)")
        if (self.recover_from is None) != (self.recover_base is None):
            raise ScvlaError("--recover-from and --recover-base go together: the checkpoint whose failures are "
                             "recovered and the demo folder it was trained on")
        if self.recover_from is not None and (self.action_noise or self.obs != "state"):
            raise ScvlaError("--recover-from makes state demos without --action-noise: drop --obs rgb / --action-noise")
        if self.recover_max_steps is not None and self.recover_max_steps < 1:
            raise ScvlaError(f"--recover-max-steps {self.recover_max_steps}: must be >= 1")
        if self.out is not None and self.out.exists() and not self.out.is_dir():
            raise ScvlaError(f"--out {self.out} is a file, not a folder: choose a folder path")

    def folder(self) -> Path:
        if self.out is not None:
            return self.out
        root = (f"data/demos_dart{self.action_noise:g}" if self.action_noise else
                "data/demos_recover" if self.recover_from else "data/demos")
        return Path(root) / self.task  # `train-base --data-root` takes the root

    def env_config(self) -> EnvConfig:
        return EnvConfig(task=self.task, obs_mode=self.obs, camera_size=self.camera_size)


# -- one episode (runs inside a worker process) ------------------------------------------
class _Recorder:
    """Wraps the target env: records every action and the frame after it."""

    def __init__(self, env: ScvlaEnv, action_noise: float = 0.0, seed: int = 0):
        self.env = env
        self.unwrapped = env.unwrapped
        self.frames: list[dict] = []
        self.actions: list[np.ndarray] = []
        self.success: list[bool] = []
        self.action_noise = action_noise
        self.rng = np.random.default_rng([seed, DART_STREAM])

    def start(self, obs: dict) -> None:
        self.frames, self.actions, self.success = [obs], [], []

    def step(self, action):
        a = action.detach().cpu().numpy() if hasattr(action, "detach") else np.asarray(action)
        executed = a.reshape(-1).astype(np.float32)
        if self.action_noise > 0:  # DART: execute a perturbed action, record the clean one
            executed = executed.copy()
            executed[:6] = np.clip(executed[:6] + self.rng.normal(0.0, self.action_noise, 6), -1.0, 1.0)
        obs, reward, term, trunc, info = self.env.step(executed)
        self.frames.append(obs)
        self.actions.append(a.reshape(-1).astype(np.float32))
        self.success.append(info["success"])
        return obs, reward, term, trunc, info


class _PlanRecorder:
    """Wraps the planning env: remembers the initial state and the joint-position actions."""

    def __init__(self, env):
        self.env = env
        self.unwrapped = env.unwrapped
        self.actions: list[np.ndarray] = []
        self.init_state = None
        self.start: dict | None = None  # a simulator state to plan from instead of the seed's initial one

    def reset(self, **kw):
        out = self.env.reset(**kw)  # the planner resets by seed, then reads the scene: the start state goes in here
        if self.start is not None:
            self.env.unwrapped.set_state_dict(self.start)
        self.actions = []
        self.init_state = self.env.unwrapped.get_state_dict()
        return out

    def step(self, action):
        a = action.detach().cpu().numpy() if hasattr(action, "detach") else np.asarray(action)
        self.actions.append(a.reshape(-1).astype(np.float32))
        return self.env.step(action)

    def __getattr__(self, name):
        return getattr(self.env, name)


class DemoWorker:
    """Per-process simulators, built once and reused for every seed."""

    def __init__(self, cfg: DemoConfig):
        self.cfg = cfg
        self.spec = get_task(cfg.task)
        ecfg = cfg.env_config()
        plan_cfg = EnvConfig(task=cfg.task, obs_mode="state", render_backend="none")
        self.plan_env = _PlanRecorder(make_maniskill_env(plan_cfg, control_mode="pd_joint_pos", obs_mode="none"))
        self.ori_env = make_maniskill_env(plan_cfg, control_mode="pd_joint_pos", obs_mode="none")
        self.target = ScvlaEnv(ecfg)
        self.solve = motion_planning_solutions()[cfg.task]

    def _plan(self, seed: int) -> bool:
        with contextlib.redirect_stdout(io.StringIO()):
            try:
                res = self.solve(self.plan_env, seed=seed, debug=False, vis=False)
            except Exception as e:
                if is_environment_fault(e):  # the planner writing its cache on a full disk: not the seed's failure
                    raise
                return False
        if res == -1:
            return False
        success = bool(np.asarray(res[-1]["success"]).reshape(-1)[0])
        # Hold the final joint targets with the gripper open until success holds.
        hold = self.plan_env.actions[-1].copy()
        hold[-1] = 1.0
        for _ in range(self.spec.settle_steps if not success else 0):
            _, _, _, _, info = self.plan_env.step(hold)
            if bool(np.asarray(info["success"]).reshape(-1)[0]):
                return True
        return success

    def run(self, seed: int, start: dict | None = None) -> dict:
        """Attempt one seed (from `start`, a simulator state, if given). Returns the attempt record; writes the
        episode file on success."""
        from mani_skill.trajectory.utils.actions.conversion import from_pd_joint_pos

        t0 = time.time()
        rec = dict(seed=seed, planned=False, replayed=False, length=0)
        self.plan_env.start = start
        rec["planned"] = self._plan(seed)
        if rec["planned"]:
            init = self.plan_env.init_state
            self.ori_env.reset(seed=seed)
            self.ori_env.unwrapped.set_state_dict(init)
            self.target.reset(seed=seed)
            recorder = _Recorder(self.target, self.cfg.action_noise, seed)
            recorder.start(self.target.set_state_dict(init))
            with contextlib.redirect_stdout(io.StringIO()):
                from_pd_joint_pos(CONTROL_MODE, np.stack(self.plan_env.actions), self.ori_env, recorder)
            rec["replayed"] = bool(recorder.success and recorder.success[-1])
            rec["length"] = len(recorder.actions)
            if rec["replayed"]:
                frames = recorder.frames
                ep = Episode(
                    seed=seed,
                    actions=np.stack(recorder.actions),
                    state=np.stack([f["state"] for f in frames]),
                    tcp_pose=np.stack([f["tcp_pose"] for f in frames]),
                    gripper=np.stack([f["gripper"][0] for f in frames]),
                    qpos=np.stack([f["qpos"] for f in frames]),
                    success=np.asarray(recorder.success),
                    env_state_init=_to_numpy_tree(init),
                    instruction=self.spec.instruction,
                    rgb=np.stack([f["rgb"] for f in frames]) if "rgb" in frames[0] else None,
                )
                save_episode_file(episode_path(self.cfg.folder(), seed), ep)
        rec["seconds"] = round(time.time() - t0, 3)
        return rec


def _to_numpy_tree(d):
    if isinstance(d, dict):
        return {k: _to_numpy_tree(v) for k, v in d.items()}
    return d.detach().cpu().numpy() if hasattr(d, "detach") else np.asarray(d)


# One per worker process, built by its initializer: a Pool worker's state can live nowhere else, and the Pool
# gives the per-seed processes (rgb), submission-order results and error transport `make_demos` relies on.
DART_STREAM = 0xDA27  # the noise stream of an episode: np.random.default_rng([seed, DART_STREAM])
FAULT = "environment_fault"  # a per-seed child's report of a full disk (or the like) instead of its record
_WORKER: DemoWorker | None = None


def _init_worker(cfg: DemoConfig, worker_cls: type[DemoWorker]) -> None:
    global _WORKER
    import torch

    torch.set_num_threads(1)
    _WORKER = worker_cls(cfg)


def _run_seed(seed: int) -> dict:
    """Attempt one seed in a child forked from the freshly built worker.

    The simulator is not bit-for-bit history-free: a plan made after another episode in the
    same process differs from a fresh one in the last float bits (PhysX contact state), and
    the planner's re-plans amplify that into different demos. A fork of the worker as it was
    built gives every seed the same starting process, so an episode depends on (task, seed,
    settings) only: not on what ran before, how the seeds were split over workers or runs,
    or where a run was interrupted. (Measured: ~0.6 s per seed, against ~3.3 s to rebuild the
    three simulators in a new process.)
    Camera rendering (rgb mode) needs the renderer's worker threads, which a fork does not inherit (the
    child would wait for a render forever), so rgb demos get a new worker process per seed instead: the
    same purity, at ~5 s more per seed.
    """
    assert _WORKER is not None
    if not _fork_per_seed(_WORKER.cfg):
        return _WORKER.run(seed)  # this worker process was started for this one seed
    read_fd, write_fd = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: one attempt, its record through the pipe, then exit without cleanup
        code = 0
        try:
            os.close(read_fd)
            with os.fdopen(write_fd, "wb") as f:
                try:
                    rec = _WORKER.run(seed)
                except BaseException as e:
                    if not is_environment_fault(e):
                        raise
                    rec = {FAULT: str(environment_fault(e))}  # the machine's fault, not the seed's: sent, not logged
                f.write(json.dumps(rec).encode())
        except BaseException:  # noqa: BLE001 - reported to the parent as a failed attempt
            import traceback

            traceback.print_exc()
            code = 1
        finally:
            os._exit(code)
    os.close(write_fd)
    with os.fdopen(read_fd, "rb") as f:
        data = f.read()
    _, status = os.waitpid(pid, 0)
    if status != 0 or not data:
        # A crash inside the planner or simulator (a segfault in the child) is a failed seed, not a failed run.
        return dict(seed=seed, planned=False, replayed=False, length=0, crashed=True)
    rec = json.loads(data)
    if FAULT in rec:  # stops the run (the Pool hands it to make_demos): this seed is tried again on resume
        raise EnvironmentFault(rec[FAULT])
    return rec


def _fork_per_seed(cfg: DemoConfig) -> bool:
    return cfg.obs == "state"


# -- the driver --------------------------------------------------------------------------
def episode_path(folder: Path, seed: int) -> Path:
    return folder / "episodes" / f"seed_{seed:08d}.h5"


def _versions() -> dict:
    from importlib.metadata import version

    out = {"python": platform.python_version()}
    for pkg in ("scvla", "mani-skill", "sapien", "torch", "numpy", "mplib"):
        try:
            out[pkg] = version(pkg)
        except Exception:
            out[pkg] = None
    return out


def _check_settings(folder: Path, cfg: DemoConfig) -> None:
    """A folder holds one kind of dataset: refuse to mix obs modes or tasks on resume."""
    settings = dict(task=cfg.task, obs=cfg.obs, camera_size=cfg.camera_size, control_mode=CONTROL_MODE,
                    format_version=FORMAT_VERSION)
    if cfg.action_noise:  # recorded only when set: the folders made before the option keep their settings
        settings["action_noise"] = cfg.action_noise
    if cfg.recover_from is not None:
        settings.update(recover_from=portable_path(cfg.recover_from), recover_weights=weights_hash(cfg.recover_from),
                        recover_base=portable_path(cfg.recover_base), recover_max_steps=cfg.recover_max_steps)
    spath = folder / "settings.json"
    if spath.exists():
        try:
            old = json.loads(spath.read_text())
        except Exception:
            old = None
        if old is not None and old != settings:
            diff = {k: (old.get(k), v) for k, v in settings.items() if old.get(k) != v}
            raise ScvlaError(
                f"{folder} already holds demos made with other settings {diff}: use another --out or delete the folder"
            )
    write_json_atomic(spath, settings)


def make_demos(cfg: DemoConfig, progress: bool = True, worker_cls: type[DemoWorker] | None = None) -> Path:
    """Make (or finish) the dataset; returns its folder. `worker_cls`: what attempts a seed (default `DemoWorker`,
    looked up at the call; recovery demos bring their own, `scvla.train.recovery`, which sits above this layer)."""
    if cfg.recover_from is not None and worker_cls is None:
        raise ScvlaError("recovery demos are made by scvla.train.recovery.make_recovery_demos (`scvla demos "
                         "--recover-from`), which rolls the policy out")
    worker_cls = worker_cls or DemoWorker
    folder = cfg.folder()
    try:
        (folder / "episodes").mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ScvlaError(f"cannot create {folder / 'episodes'}: {e.strerror}; choose another --out") from None
    _check_settings(folder, cfg)
    log_path = folder / "attempts.jsonl"
    shipped = (None if cfg.plan or cfg.action_noise or cfg.recover_from else
               shipped_folder(cfg.task, cfg.num, cfg.obs, cfg.seed_start))
    if shipped is not None:
        if not (log_path.exists() or any((folder / "episodes").glob("*.h5"))):  # nothing planned here yet
            return install_shipped(shipped, folder, cfg.num)
        if note := planned_note(folder, shipped):
            print(note, file=sys.stderr)
    attempts = {r["seed"]: r for r in read_jsonl(log_path)}
    # An attempt logged as successful counts only if its episode file is intact.
    for seed, r in list(attempts.items()):
        if r["replayed"] and load_episode_file(episode_path(folder, seed)) is None:
            del attempts[seed]
    # A kill between an episode file's rename into place and its attempt record leaves an intact episode
    # without a record: adopt it (re-planning would only re-make the same bytes).
    for path in sorted((folder / "episodes").glob("*.h5")):
        seed = _seed_of_episode_file(path)
        if seed is None or seed in attempts:
            continue
        ep = load_episode_file(path)
        if ep is not None and ep.seed == seed and path == episode_path(folder, seed):
            rec = dict(seed=ep.seed, planned=True, replayed=True, length=len(ep.actions), seconds=0.0, recovered=True)
            append_jsonl(log_path, rec)
            attempts[ep.seed] = rec
    successes = sorted(s for s, r in attempts.items() if r["replayed"])
    max_attempts = 20 * cfg.num if cfg.max_attempts is None else cfg.max_attempts
    t_start = time.time()

    if len(successes) < cfg.num:
        bar = progress_bar(cfg.num, f"demos {cfg.task}", min(len(successes), cfg.num), progress)
        todo = (s for s in range(cfg.seed_start, cfg.seed_start + max_attempts) if s not in attempts)
        ctx = mp.get_context("spawn")
        per_seed_process = None if _fork_per_seed(cfg) else 1  # see _run_seed
        with ctx.Pool(cfg.workers, initializer=_init_worker, initargs=(cfg, worker_cls),
                      maxtasksperchild=per_seed_process) as pool:
            pending: list = []

            def submit() -> bool:
                # Never more seeds in flight than demos still needed: a seed planned past the last one kept is
                # wasted work (with rgb, a new process each). The set is the same either way: the first num
                # successful seeds, all seeds before the last kept one tried.
                if len(pending) >= min(cfg.workers * 2, cfg.num - len(successes)):
                    return False
                seed = next(todo, None)
                if seed is None:
                    return False
                pending.append(pool.apply_async(_run_seed, (seed,)))
                return True

            while submit():
                pass
            while pending:
                res = pending.pop(0).get()
                append_jsonl(log_path, res)
                attempts[res["seed"]] = res
                if res["replayed"]:
                    successes.append(res["seed"])
                    bar.update(1 if len(successes) <= cfg.num else 0)
                n_att = len(attempts)
                bar.set_postfix(ok=f"{len(successes)}/{n_att}", refresh=False,
                                planner=f"{sum(r['planned'] for r in attempts.values())}/{n_att}")
                while submit():
                    pass
        bar.close()
        successes.sort()

    if len(successes) < cfg.num:
        raise ScvlaError(
            f"only {len(successes)} of {cfg.num} demos succeeded in {len(attempts)} attempts for {cfg.task}: "
            "raise --max-attempts or ask for fewer"
        )
    _write_dataset(folder, cfg, successes[: cfg.num], attempts, time.time() - t_start)
    return folder


def _seed_of_episode_file(path: Path) -> int | None:
    """The seed in an episode file's name (`episode_path`), or None for a file of another name."""
    try:
        return int(path.stem.rsplit("_", 1)[1])
    except (IndexError, ValueError):
        return None


def _write_dataset(folder: Path, cfg: DemoConfig, seeds: list[int], attempts: dict, seconds: float) -> None:
    """Consolidate the chosen episodes into trajectories.h5 + manifest.json, atomically."""
    records, hasher = [], DemoHasher()
    base_manifest, base = ({}, []) if cfg.recover_base is None else load_dataset_episodes(cfg.recover_base)
    with atomic_path(folder / TRAJ_FILE) as tmp:
        with h5py.File(tmp, "w") as f:
            for ep in base:  # recovery sets: the base set's demos first, as they are
                write_episode(f.create_group(f"traj_{len(records)}"), ep)
                records.append(dict(episode_id=len(records), seed=ep.seed, length=ep.length, source="base"))
                hasher.update(ep)
            for seed in seeds:
                ep = load_episode_file(episode_path(folder, seed))
                if ep is None:
                    raise ScvlaError(f"{episode_path(folder, seed)} is unreadable: delete it and re-run the same command")
                write_episode(f.create_group(f"traj_{len(records)}"), ep)
                records.append(dict(episode_id=len(records), seed=seed, length=ep.length)
                               | ({"source": "recovery"} if base else {}))
                hasher.update(ep)
    tried = [r for r in attempts.values() if r["seed"] <= max(seeds)]
    handed = [r for r in tried if r.get("handover") != "policy succeeded"]
    lengths = [r["length"] for r in records]
    manifest = dict(
        format_version=FORMAT_VERSION,
        task=cfg.task,
        instruction=get_task(cfg.task).instruction,
        control_mode=CONTROL_MODE,
        obs_mode=cfg.obs,
        camera_size=cfg.camera_size if cfg.obs == "rgb" else None,
        max_episode_steps=get_task(cfg.task).max_episode_steps,
        num_episodes=len(records),
        demo_hash=hasher.hexdigest(),
        mean_length=float(np.mean(lengths)),
        stats=dict(
            attempts=len(tried),
            planner_successes=sum(r["planned"] for r in tried),
            replay_successes=sum(r["replayed"] for r in tried),
            # of the seeds handed to the planner (a recovery rollout the policy finished itself never reaches it)
            planner_success_rate=sum(r["planned"] for r in tried) / max(len(handed), 1),
            replay_success_rate=sum(r["replayed"] for r in tried) / max(sum(r["planned"] for r in tried), 1),
            worker_seconds=round(sum(r.get("seconds", 0.0) for r in tried), 1),
            wall_seconds_last_run=round(seconds, 1),
        ),
        config={k: (portable_path(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items() if k != "progress"},
        command=" ".join(["scvla"] + sys.argv[1:]) if sys.argv and sys.argv[0].endswith("scvla") else None,
        versions=_versions(),
        episodes=records,
    )
    if base:  # what the set is made of: whose failures, recovered on top of which demos
        manifest["recovery"] = dict(checkpoint=portable_path(cfg.recover_from),
                                    checkpoint_weights=weights_hash(cfg.recover_from),
                                    base=portable_path(cfg.recover_base), base_demo_hash=base_manifest["demo_hash"],
                                    base_episodes=len(base), recovery_episodes=len(seeds),
                                    handovers={why: sum(r.get("handover") == why for r in tried)
                                               for why in dict.fromkeys(r.get("handover") for r in tried)})
    write_json_atomic(folder / MANIFEST_FILE, manifest)
