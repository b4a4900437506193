"""`scvla train-lerobot`: LeRobot's own Diffusion Policy / ACT training (`lerobot-train`) on our demonstrations.

    scvla train-lerobot --task PlaceSphere-v1 --policy diffusion --budget cpu   # -> runs/lerobot/PlaceSphere-v1__dp__s42
    scvla eval --checkpoint runs/lerobot/PlaceSphere-v1__dp__s42/checkpoint --task PlaceSphere-v1

The demos are exported with LeRobot's writer (`scvla export-lerobot`, re-exported when the demo folder
changes), then `lerobot-train` runs in the isolated LeRobot venv, offline, on the CPU (or `--device cuda`),
state mode. An interrupted run resumes from LeRobot's last checkpoint (`--resume=true`). When it ends, the
run's `checkpoint/` folder holds LeRobot's saved policy (`pretrained_model/`, with its normalisation
processors) and our `config.json`, so `scvla eval` drives it through the same harness as every other row.

Budgets (the paper's Appendix B: LeRobot defaults, 200k iterations, batch 64; DP 2 obs frames, horizon 16,
8 executed; ACT 1 frame, horizon 50, 20 executed): `paper` is exactly that. `cpu` keeps those horizons and
shrinks what a 2-core CPU cannot afford, each change listed in CPU_CHANGES; `tiny` is for tests.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

from scvla import checks
from scvla.baselines.export import ExportLeRobotConfig, export_lerobot
from scvla.baselines.lerobot_env import SIDE, lerobot_python
from scvla.baselines.lerobot_policy import PRETRAINED
from scvla.checkpoint import CHECKPOINT_FORMAT, META, commit_folder, new_temp_folder
from scvla.data.format import MANIFEST_FILE, check_manifest, load_manifest
from scvla.envs.tasks import resolve_tasks
from scvla.errors import ScvlaError
from scvla.io import exclusive, write_json_atomic
from scvla.profiles import PROFILES, Budget
from scvla.provenance import code_version

PolicyType = Literal["diffusion", "act"]
SHORT = {"diffusion": "dp", "act": "act"}
RUN_META = "scvla_run.json"  # what every checkpoint of a run records (command, code, budget), written at its start

# The paper's settings (Appendix B) on top of LeRobot's defaults.
PAPER_ARGS = {
    "diffusion": ["--policy.n_obs_steps=2", "--policy.horizon=16", "--policy.n_action_steps=8"],
    "act": ["--policy.n_obs_steps=1", "--policy.chunk_size=50", "--policy.n_action_steps=20"],
}
# What the `cpu` budget changes, and why (a 2-core CPU; the paper trains 200k steps on an RTX 5090).
CPU_CHANGES = {
    "diffusion": {
        "--policy.down_dims=[64,128,256]": "U-Net widths (default [512,1024,2048]: 263M parameters -> 4.6M)",
        "--policy.noise_scheduler_type=DDIM": "DDIM sampling (default DDPM)",
        "--policy.num_inference_steps=10": "10 denoising steps per chunk at inference (default 100)",
    },
    "act": {
        "--policy.dim_model=256": "transformer width (default 512)",
        "--policy.dim_feedforward=1024": "feed-forward width (default 3200)",
        "--policy.n_encoder_layers=2": "encoder layers (default 4)",
        "--policy.n_vae_encoder_layers=2": "VAE encoder layers (default 4)",
        "--policy.optimizer_lr=1e-4": "learning rate (default 1e-5, set for 100k+ steps)",
    },
}
TINY_CHANGES = {
    "diffusion": ["--policy.down_dims=[32,64]", "--policy.noise_scheduler_type=DDIM", "--policy.num_inference_steps=4",
                  "--policy.diffusion_step_embed_dim=32"],
    "act": ["--policy.dim_model=64", "--policy.dim_feedforward=128", "--policy.n_encoder_layers=1",
            "--policy.n_vae_encoder_layers=1", "--policy.n_heads=4", "--policy.optimizer_lr=1e-4"],
}
def policy_args(policy: str, budget: str) -> list[str]:
    extra = {"paper": [], "cpu": list(CPU_CHANGES[policy]), "tiny": TINY_CHANGES[policy]}[budget]
    return PAPER_ARGS[policy] + extra


@dataclass(frozen=True)
class TrainLeRobotConfig:
    """`scvla train-lerobot`: train LeRobot's Diffusion Policy or ACT (state mode) on a task's demos."""

    task: str = "PlaceSphere-v1"
    """A task id, or 'all': one multi-task policy on the paper's four tasks (the paper's double-dagger rows;
    DP and ACT take no instruction, so the zero-padded state vector is all that tells the tasks apart)."""
    policy: PolicyType = "diffusion"
    """LeRobot policy type: 'diffusion' (Diffusion Policy) or 'act'."""
    budget: Budget = "cpu"
    """'paper' (Appendix B: 200k steps, batch 64, LeRobot defaults), 'cpu' (smaller nets, batch 32, DP 3k / ACT 2k steps: Stage I's compute), 'tiny' (tests)."""
    steps: int | None = None
    """Override the budget's number of training steps."""
    batch_size: int | None = None
    data_root: Path = Path("data/demos")
    """Folder holding one demo folder per task (made by `scvla demos`)."""
    export_root: Path = Path("exports/lerobot")
    """Where the LeRobotDataset exports live (one per task)."""
    out: Path | None = None
    """Run folder (default: runs/lerobot/<task>__<dp|act>__s<seed>)."""
    seed: int = 42
    device: str = "cpu"
    """Torch device for LeRobot ('cpu', 'cuda')."""
    num_threads: int = 1
    """Torch threads of the training process (run trainings side by side, one thread each)."""
    save_every: int | None = None
    """Steps between LeRobot's checkpoints (default: the budget's). Each becomes a snapshot `scvla curve`
    evaluates (`<run>/snapshots/step_NNNNNNN`), and a resume restarts from the last one."""
    progress: bool = True
    """Show LeRobot's progress bar (off: its log lines only, in <run>/lerobot_train.log)."""

    def __post_init__(self):
        resolve_tasks(self.task)  # an unknown task fails here, in one line
        checks.one_of("--policy", self.policy, list(SHORT))
        checks.one_of("--budget", self.budget, list(PROFILES))
        checks.at_least("--steps", self.steps, 1)
        checks.at_least("--batch-size", self.batch_size, 1)
        checks.at_least("--num-threads", self.num_threads, 1)
        checks.at_least("--save-every", self.save_every, 1)
        checks.at_least("--seed", self.seed, 0)
        checks.output_path("--out", self.run_dir(), "dir")
        checks.output_path("--export-root", self.export_root, "dir")

    def run_dir(self) -> Path:
        return Path(self.out or Path("runs/lerobot") / f"{self.task}__{SHORT[self.policy]}__s{self.seed}")

    def total_steps(self) -> int:
        return PROFILES[self.budget].lerobot.steps_for(self.policy) if self.steps is None else self.steps

    def batch(self) -> int:
        return PROFILES[self.budget].lerobot.batch_size if self.batch_size is None else self.batch_size

    def save_freq(self) -> int:
        return min(PROFILES[self.budget].lerobot.save_every if self.save_every is None else self.save_every,
                   self.total_steps())


def _source_digest(folders: list[Path]) -> str:
    h = hashlib.sha256()
    for f in folders:
        h.update((f / MANIFEST_FILE).read_bytes())
    return h.hexdigest()[:16]


def ensure_export(folders: list[Path], out: Path, tasks: list[str] | None = None) -> Path:
    """The LeRobotDataset of `folders`, (re-)exported when missing or made from other demos than theirs."""
    for f in folders:
        load_manifest(f)  # one clear error for a missing or broken demo folder
    for f, task in zip(folders, tasks or []):
        check_manifest(f, task=task)  # the folder of task T holds T's demos
    digest, stamp = _source_digest(folders), out / "scvla_source.json"
    # Two trainings of one task (DP and ACT side by side) share this export: the second waits for the first.
    with exclusive(out.parent / f".{out.name}.lock"):
        if stamp.exists() and json.loads(stamp.read_text()).get("manifest_sha256") == digest:
            return out
        export_lerobot(ExportLeRobotConfig(data=tuple(folders), out=out, overwrite=True))
        write_json_atomic(stamp, dict(data=[str(f) for f in folders], manifest_sha256=digest))
    return out


def _run_logged(cmd: list[str], log: Path, env: dict, progress: bool) -> int:
    """Run `cmd`, appending its output to `log` (and echoing it unless progress is off)."""
    with open(log, "ab") as f:
        f.write(("\n$ " + " ".join(cmd) + "\n").encode())
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env)
        try:
            for chunk in iter(lambda: proc.stdout.read1(4096), b""):
                f.write(chunk)
                f.flush()
                if progress:
                    sys.stdout.buffer.write(chunk)
                    sys.stdout.flush()
            return proc.wait()
        except BaseException:
            proc.terminate()
            proc.wait()
            raise


def _read_json(path: Path, default):
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError):
        return default


def _lerobot_args(cfg: TrainLeRobotConfig, dataset: Path, out: Path) -> list[str]:
    steps = cfg.total_steps()
    return [f"--dataset.repo_id=scvla/{cfg.task}", f"--dataset.root={dataset}", f"--policy.type={cfg.policy}",
            f"--policy.device={cfg.device}", "--policy.push_to_hub=false", "--wandb.enable=false",
            f"--output_dir={out}", f"--steps={steps}", f"--batch_size={cfg.batch()}", "--num_workers=0",
            f"--save_freq={cfg.save_freq()}", f"--log_freq={max(1, min(100, steps // 10))}", "--eval_freq=0",
            f"--seed={cfg.seed}", *policy_args(cfg.policy, cfg.budget)]


def _write_checkpoint(final: Path, pretrained: Path, meta: dict) -> Path:
    """`final` = LeRobot's saved policy + our config.json, made in a temp folder and renamed."""
    tmp = new_temp_folder(final)
    try:
        shutil.copytree(pretrained, tmp / PRETRAINED)
        (tmp / META).write_text(json.dumps(dict(meta, checkpoint_format=CHECKPOINT_FORMAT), indent=2))
        commit_folder(tmp, final)  # fsync, then renames: a crash never leaves the run without a checkpoint
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return final


def train_lerobot(cfg: TrainLeRobotConfig) -> Path:
    run = cfg.run_dir()
    lr_out = run / "lerobot"  # LeRobot's own output folder (its checkpoints, for --resume)
    ckpt = run / "checkpoint"
    steps = cfg.total_steps()
    if _read_json(ckpt / META, {}).get("step") == steps:  # a torn / missing one is rebuilt below
        print(f"[train-lerobot] {run} is complete ({steps} steps); delete it to train again")
        return ckpt
    tasks = resolve_tasks(cfg.task)
    if len(tasks) > 1 and cfg.task != "all":
        raise ScvlaError(f"--task {cfg.task!r}: pass one task or 'all' (the paper's four)")
    dataset = ensure_export([cfg.data_root / t for t in tasks], cfg.export_root / cfg.task, tasks)
    hashes = [load_manifest(cfg.data_root / t).get("demo_hash") for t in tasks]  # what the rows are compared on
    demo_hash = "+".join(hashes) if all(hashes) else None
    run.mkdir(parents=True, exist_ok=True)
    # lerobot-train itself, with its dataset's per-sample queries answered from memory (lerobot_side/train.py: the
    # same samples, ~8x faster to load here)
    train = [str(lerobot_python()), str(SIDE / "train.py")]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": str(cfg.num_threads),
           "MKL_NUM_THREADS": str(cfg.num_threads)}
    last = lr_out / "checkpoints" / "last" / "pretrained_model"
    resuming = (last / "train_config.json").exists()
    if resuming:
        started = _read_json(last / "train_config.json", None)
        if started is None:
            raise ScvlaError(f"LeRobot's last checkpoint in {lr_out} is corrupt: delete {lr_out} to train from scratch")
        if started["steps"] != steps or started["policy"]["type"] != cfg.policy:
            raise ScvlaError(f"{run} holds a {started['policy']['type']} run of {started['steps']} steps, not "
                             f"{cfg.policy} x {steps}: pass another --out, or delete {run} to start over")
        cmd = [*train, f"--config_path={last / 'train_config.json'}", "--resume=true"]
        print(f"[train-lerobot] resuming {run} from LeRobot's last checkpoint")
    else:
        shutil.rmtree(lr_out, ignore_errors=True)  # LeRobot refuses an existing folder without a checkpoint
        cmd = [*train, *_lerobot_args(cfg, dataset.resolve(), lr_out.resolve())]
    t0 = time.time()
    if not resuming or not (run / RUN_META).exists():  # a resume keeps the command and code that started the run
        write_json_atomic(run / RUN_META, dict(
            kind="lerobot", policy_type=cfg.policy, tasks=tasks, obs_mode="state", demo_hash=demo_hash,
            budget=cfg.budget, batch_size=cfg.batch(), lerobot_args=_lerobot_args(cfg, dataset, lr_out),
            budget_changes=CPU_CHANGES[cfg.policy] if cfg.budget == "cpu" else {},
            train_config=dict(cfg={k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()}),
            command=" ".join(["scvla"] + sys.argv[1:]), code=code_version()))
    rc = _run_logged(cmd, run / "lerobot_train.log", env, cfg.progress)
    if rc != 0:
        raise ScvlaError(f"lerobot-train failed (exit {rc}): see {run / 'lerobot_train.log'}; "
                         "re-run the same command to resume from its last checkpoint")
    lerobot_snapshots(run)
    done = json.loads((last / "train_config.json").read_text())
    _write_checkpoint(ckpt, last, dict(_checkpoint_meta(run, last), step=done["steps"],
                                       seconds_last_session=round(time.time() - t0, 1)))
    print(f"[train-lerobot] {cfg.policy} on {cfg.task}: {done['steps']} steps in {time.time() - t0:.0f} s -> {ckpt}")
    return ckpt


def _checkpoint_meta(run: Path, pretrained: Path) -> dict:
    """The config.json of a checkpoint made from LeRobot's saved policy `pretrained` of `run`."""
    meta = _read_json(run / RUN_META, None)
    if meta is None:
        raise ScvlaError(f"{run / RUN_META} is missing or corrupt: re-run `scvla train-lerobot` with the run's "
                         "command (it resumes), or delete the run to train again")
    done = json.loads((pretrained / "train_config.json").read_text())
    return dict(meta, n_action_steps=done["policy"]["n_action_steps"])


def is_lerobot_run(run: Path) -> bool:
    return (run / "lerobot").is_dir()


def lerobot_snapshots(run: Path) -> list[Path]:
    """LeRobot's numbered checkpoints of `run` (`lerobot/checkpoints/NNNNNN`, one per --save-every steps) as
    checkpoints `scvla eval` and `scvla curve` load: `<run>/snapshots/step_NNNNNNN` (made once, atomically, so it
    can follow a training that is still running). Returns the snapshot folders, oldest first."""
    saved = run / "lerobot" / "checkpoints"
    # LeRobot points `last` at a checkpoint once it is fully written: later ones may still be being written
    newest = int((saved / "last").resolve().name) if (saved / "last").is_dir() else -1
    for d in sorted(saved.glob("[0-9]*")) if saved.is_dir() else []:
        pretrained, step = d / PRETRAINED, int(d.name)
        snap = run / "snapshots" / f"step_{step:07d}"
        if step <= newest and not (snap / META).exists():
            (run / "snapshots").mkdir(exist_ok=True)
            _write_checkpoint(snap, pretrained, dict(_checkpoint_meta(run, pretrained), step=step))
    return sorted(p for p in (run / "snapshots").glob("step_*") if (p / META).exists())


__all__ = ["CPU_CHANGES", "TrainLeRobotConfig", "ensure_export", "is_lerobot_run", "lerobot_snapshots", "policy_args", "train_lerobot"]
