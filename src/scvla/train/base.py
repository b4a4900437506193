"""Stage I training: the SPI base policy on demonstrations (`scvla train-base`).

Single process by default; under `torchrun --nproc_per_node N` the same command trains
with PyTorch DDP (gloo on CPU, nccl on GPUs, one GPU per local rank), each rank drawing its own batches.
`--device cuda` trains on the GPU with bf16 autocast; batches are drawn and augmented on the CPU either
way (the same frames for a seed), then moved. Checkpoints hold the weights, config, normaliser and the
full training state (optimiser, schedule, every random stream), so `--resume` continues exactly where it stopped.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from scvla import checks
from scvla.runtime import Device, check_resume_device, progress_bar, resolve_device, threads_for
from scvla.provenance import code_version
from scvla.checkpoint import (checkpoint_exists, dataclass_dict, load_train_state, load_weights, read_meta,
                              save_checkpoint, with_defaults)
from scvla.runfolder.checkpoint_info import recorded_state_noise
from scvla.data import keys
from scvla.data.dataset import DatasetConfig, DemoDataset
from scvla.data.format import check_manifest
from scvla.envs.tasks import resolve_tasks
from scvla.errors import ScvlaError
from scvla.io import write_json_atomic
from scvla.policies.spi import PolicyConfig, SPIPolicyModel
from scvla.profiles import PROFILES, STAGE1_WEIGHT_DECAY, Budget



@dataclass(frozen=True)
class TrainBaseConfig:
    """`scvla train-base`: train the SPI flow-matching DiT base policy."""

    task: str = "PlaceSphere-v1"
    """Task id, a comma-separated list, or 'all' (one multi-task, language-conditioned policy)."""
    data_root: Path = Path("data/demos")
    """Folder holding one demo folder per task (made by `scvla demos`)."""
    out: Path | None = None
    """Run folder (default: runs/base/<task>__<ablation>__s<seed>)."""
    budget: Budget = "cpu"
    """Named budget: 'paper' (50k steps, batch 32), 'cpu' (fits this machine), 'tiny' (tests)."""
    steps: int | None = None
    """Override the budget's number of optimiser steps."""
    batch_size: int | None = None
    """Override the budget's (global) batch size."""
    lr: float = 1e-4
    weight_decay: float = STAGE1_WEIGHT_DECAY
    warmup_frac: float = 0.05
    """Linear warm-up fraction of the cosine schedule."""
    seed: int = 42
    val_fraction: float = 0.05
    """Episodes per task held out to report validation errors of p_hat / ds_hat (0: none)."""
    val_frames: int = 256
    num_threads: int = 1
    """Torch threads per process (run independent trainings side by side, one thread each; 0: the cores free
    now, `scvla.runtime.threads_for`)."""
    device: Device = "auto"
    """Where the model, its weight average, the batches and the loss live: 'auto' (CUDA if torch sees a GPU, else
    the CPU), 'cpu' or 'cuda' (bf16 autocast; under torchrun each rank takes the GPU of its local rank).
    Checkpoints hold CPU tensors either way; a run resumes on the kind of device it started on."""
    state_noise: float | None = None
    """Beyond the paper: std of Gaussian noise added to the normalised state and proprio inputs of every training
    batch, targets untouched (0: off, the paper's; None: the budget's, `BaseBudget.state_noise`). Motion-planned
    demos never leave their path; the noise shows the policy states near it, a cheap stand-in for recovery data
    against closed-loop drift."""
    ema: bool = True
    """Evaluate an exponential moving average of the weights (decay 1 - (1 + step)^-0.75, capped at 0.9999: the
    schedule of ManiSkill's diffusion-policy baseline). The checkpoint's weights are the average; the raw weights
    travel in its training state for the resume."""
    snapshot_every: int | None = None
    """Also keep a loadable copy of the checkpoint every N steps in <run>/snapshots/step_NNNNNNN (learning curves:
    success against training samples from one run)."""
    resume: bool = True
    """Continue an interrupted run found in --out (False: refuse to touch an existing run)."""
    progress: bool = True
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    data: DatasetConfig = field(default_factory=DatasetConfig)

    def __post_init__(self):
        if not resolve_tasks(self.task):  # an unknown task fails here, in one line
            raise ScvlaError(f"--task {self.task!r}: name at least one task")
        if self.state_noise is not None and not (self.state_noise >= 0.0 and np.isfinite(self.state_noise)):
            raise ScvlaError(f"--state-noise {self.state_noise}: must be a finite std >= 0 (0: off)")
        checks.at_least("--steps", self.steps, 1)
        checks.at_least("--batch-size", self.batch_size, 1)
        checks.positive("--lr", self.lr)
        checks.at_least("--weight-decay", self.weight_decay, 0.0)
        checks.in_range("--warmup-frac", self.warmup_frac, 0.0, 1.0)
        checks.in_range("--val-fraction", self.val_fraction, 0.0, 1.0)
        checks.at_least("--val-frames", self.val_frames, 1)
        checks.at_least("--num-threads", self.num_threads, 0)
        checks.at_least("--snapshot-every", self.snapshot_every, 1)
        checks.at_least("--seed", self.seed, 0)
        checks.output_path("--out", self.run_dir(), "dir")

    def run_dir(self) -> Path:
        if self.out is not None:
            return self.out
        name = "all" if self.task == "all" else self.task.replace(",", "+")
        return base_run_dir(name, self.policy.ablation, self.seed, self.resolved()["state_noise"],
                            self.data.state_features, obs_history=self.data.obs_history,
                            history_stride=self.data.history_stride)

    def resolved(self) -> dict:
        b = dataclasses.asdict(PROFILES[self.budget].base)
        for k in ("steps", "batch_size", "state_noise"):
            if getattr(self, k) is not None:
                b[k] = getattr(self, k)
        return b


def base_run_tag(state_noise: float, state_features: str = "raw", obs_history: int = 1,
                 history_stride: int = 8) -> str:
    """What a run folder adds for a recipe beyond the paper's, so a base trained otherwise keeps its own folder
    (and is never resumed as this one): '', '__noise0.1', '__relative', '__relative__noise0.1', '__hist2x8'."""
    return ("" if state_features == "raw" else f"__{state_features}") + (
        "" if state_noise == 0 else f"__noise{state_noise:g}") + (
        "" if obs_history == 1 else f"__hist{obs_history}x{history_stride}")


def base_run_dir(task_name: str, ablation: str, seed: int, state_noise: float, state_features: str = "raw",
                 demos: int | None = None, obs_history: int = 1, history_stride: int = 8,
                 recovery: int | None = None) -> Path:
    """runs/base/<task>__<ablation>__s<seed>[__relative][__noise<std>]: the default folder of a Stage I training
    (`demos`: a set other than data/demos, e.g. `scvla reproduce --only demos1000`'s, adds __demos<N>; `recovery`:
    that set followed by N recovery demos, `--only demos1000_rec`'s, adds rec<N>)."""
    tail = ("" if demos is None else f"__demos{demos}") + ("" if not recovery else f"rec{recovery}")
    tag = base_run_tag(state_noise, state_features, obs_history, history_stride)
    return Path("runs/base") / f"{task_name}__{ablation}__s{seed}{tag}{tail}"


def demo_record(manifest: dict) -> dict:
    """What a checkpoint records of one demo set it trained on: task, episodes, hash, and for a recovery set
    (`scvla demos --recover-from`) how many of its episodes are recovery demos."""
    out = dict(task=manifest["task"], episodes=manifest["num_episodes"], demo_hash=manifest.get("demo_hash"))
    if (rec := manifest.get("recovery")) is not None:
        out["recovery_episodes"] = rec.get("recovery_episodes")
    return out


EMA_POWER, EMA_MAX = 0.75, 0.9999


def ema_decay(num_averaged: int) -> float:
    """Decay of the weight average after `num_averaged` updates: short memory early, long memory late."""
    return min(1.0 - (1.0 + float(num_averaged)) ** -EMA_POWER, EMA_MAX)


def make_ema(model: torch.nn.Module) -> torch.optim.swa_utils.AveragedModel:
    def avg(averaged: list[torch.Tensor], current: list[torch.Tensor], num_averaged: torch.Tensor) -> None:
        d = ema_decay(int(num_averaged))  # d * averaged + (1 - d) * current, all tensors in one call (foreach)
        torch._foreach_mul_(averaged, d)
        torch._foreach_add_(averaged, current, alpha=1.0 - d)

    return torch.optim.swa_utils.AveragedModel(model, multi_avg_fn=avg, use_buffers=True)


def make_optimizer(model: torch.nn.Module, lr: float, weight_decay: float) -> torch.optim.AdamW:
    """AdamW, weight decay on matrices only. Fused (one kernel for all parameters; a CPU step ~5% faster than the
    per-tensor loop, the same update to rounding); a run resumed from a checkpoint of an older commit keeps the loop
    its optimizer state names."""
    decay = [p for p in model.parameters() if p.ndim >= 2]
    no_decay = [p for p in model.parameters() if p.ndim < 2]
    fused = next(model.parameters()).device.type in ("cpu", "cuda")
    return torch.optim.AdamW([{"params": decay, "weight_decay": weight_decay},
                              {"params": no_decay, "weight_decay": 0.0}], lr=lr, fused=fused)


def lr_at(step: int, total: int, warmup_frac: float) -> float:
    """Multiplier: linear warm-up, then cosine decay to 0."""
    warm = max(1, int(total * warmup_frac))
    if step < warm:
        return (step + 1) / warm
    return 0.5 * (1 + math.cos(math.pi * (step - warm) / max(1, total - warm)))


def _split(ds: DemoDataset, frac: float) -> tuple[np.ndarray, np.ndarray]:
    """Train / validation frame indices: the last `frac` of each task's episodes are held out."""
    val_eps = set()
    if frac > 0:
        tasks = np.array(ds.episode_task)
        for ti in range(len(ds.tasks)):
            eps = np.flatnonzero(tasks == ti)
            n_val = int(round(len(eps) * frac))
            if n_val == 0 and len(eps) >= 2:
                n_val = 1
            val_eps.update(eps[len(eps) - n_val:].tolist())
    is_val = np.isin(ds.index[:, 0], list(val_eps))
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def augment_states(batch: dict[str, torch.Tensor], std: float, gen: torch.Generator) -> dict[str, torch.Tensor]:
    """`TrainBaseConfig.state_noise`: N(0, std^2) on the (normalised) state and proprio inputs, nothing else.
    std 0 returns the batch as it is and draws nothing, so runs without it keep their random streams."""
    if std == 0:
        return batch
    out = dict(batch)
    for k in (keys.STATE, keys.PROPRIO):
        out[k] = batch[k] + std * torch.randn(batch[k].shape, generator=gen, dtype=batch[k].dtype)
    return out


@torch.no_grad()
def validate(model: SPIPolicyModel, ds: DemoDataset, val_idx: np.ndarray, n: int, seed: int) -> dict[str, float]:
    """Errors of sampled actions, p_hat and ds_hat on held-out frames (env units)."""
    if len(val_idx) == 0:
        return {}
    rng = np.random.default_rng(seed)
    idx = rng.choice(val_idx, size=min(n, len(val_idx)), replace=False)
    saved = ds.rng
    ds.rng = np.random.default_rng(seed)
    batch = ds.batch(idx)  # on the CPU, for the errors below; the model samples on its own device
    ds.rng = saved
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    out = model.sample(_to(batch, device), generator=torch.Generator(device=device).manual_seed(seed))
    out = {k: None if v is None else v.cpu() for k, v in out.items()}
    model.train(was_training)
    norm = ds.normalizer
    mask = batch[keys.ACTION_MASK].numpy()[..., None]
    act_err = np.abs(norm.action.unnormalize(out["actions"].numpy()) - norm.action.unnormalize(batch[keys.ACTION].numpy()))
    res = {"val/action_mae": float((act_err * mask).sum() / (mask.sum() * 7))}
    if out["progress"] is not None:
        res["val/progress_mae"] = float(np.abs(out["progress"].numpy() - batch[keys.PROGRESS].numpy()).mean())
    if out["delta_state"] is not None:
        err = np.abs(norm.delta_state.unnormalize(out["delta_state"].numpy())
                     - norm.delta_state.unnormalize(batch[keys.DELTA_STATE].numpy()))
        res["val/ds_pos_mae_m"] = float(err[:, :3].mean())
        res["val/ds_rot_mae_rad"] = float(err[:, 3:6].mean())
        res["val/ds_grip_mae"] = float(err[:, 6].mean())
    return res


def _comparable(record: dict | None) -> dict | None:
    """A run's identity: its config without the switches that don't change the result (its folder among them: a run
    moved or copied to another `--out` is the same run there); options the run predates count at their defaults
    (what it ran with), so adding an option never strands a run in progress."""
    if record is None:
        return None
    defaults = json.loads(json.dumps(dataclass_dict(TrainBaseConfig()), default=str))
    cfg = {k: v for k, v in with_defaults(record["cfg"], defaults).items()
           if k not in ("progress", "resume", "num_threads", "snapshot_every", "device", "out")}
    # The noise a run trains with, however it was recorded: `--state-noise 0.1` and a budget default of 0.1 are the
    # same run.
    budget = dict(record.get("budget") or {}, state_noise=recorded_state_noise(record))
    cfg.pop("state_noise", None)
    return dict(record, cfg=cfg, budget=budget)


def _dist_info(device: torch.device) -> tuple[int, int, torch.device]:
    """(rank, world size, this process's device): under torchrun a CUDA run takes its local rank's GPU, set as the
    current one before the process group starts (nccl needs it); the backend follows the device, not the machine
    (`--device cpu` on a GPU machine is gloo)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if device.type == "cuda":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return rank, world, device


def _to(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    """A batch on `device` (on the CPU: the very same tensors)."""
    return {k: v.to(device) for k, v in batch.items()}


def _autocast(device: torch.device):
    """bf16 autocast on CUDA (fp32 weights, optimiser and EMA; bf16 needs no loss scaling); nothing on the CPU."""
    return torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda" else nullcontext()


def train_base(cfg: TrainBaseConfig) -> Path:
    """Train (or resume, or skip if finished) and return the checkpoint folder."""
    torch.set_num_threads(threads_for(cfg.num_threads))
    rank, world, device = _dist_info(resolve_device(cfg.device))
    budget = cfg.resolved()
    steps, batch_size = budget["steps"], budget["batch_size"]
    if batch_size % world:
        raise ScvlaError(f"batch size {batch_size} is not divisible by the {world} processes")
    run = cfg.run_dir()
    ckpt = run / "checkpoint"
    tasks = resolve_tasks(cfg.task)
    folders = [cfg.data_root / t for t in tasks]
    data_cfg = dataclasses.replace(cfg.data, use_rgb="rgb" in cfg.policy.obs_encoders)
    policy_cfg = cfg.policy
    if policy_cfg.dit_preset is None:  # the budget names the model too: `--budget paper` trains the paper's DiT
        policy_cfg = dataclasses.replace(policy_cfg, dit_preset=PROFILES[cfg.budget].dit_preset)
    if len(tasks) > 1 and "language" not in policy_cfg.obs_encoders:
        policy_cfg = dataclasses.replace(policy_cfg, obs_encoders=(*policy_cfg.obs_encoders, "language"))
    config_record = dict(cfg=json.loads(json.dumps(dataclass_dict(cfg), default=str)), budget=budget, tasks=tasks)

    # The demo folders must hold what the command asks for (task, camera frames) before anything is read.
    for task, folder in zip(tasks, folders):
        check_manifest(folder, task=task, obs_mode="rgb" if data_cfg.use_rgb else None)

    resume_state = None
    if checkpoint_exists(ckpt):  # also recovers a checkpoint a crash left only as .checkpoint.old
        meta = read_meta(ckpt)
        if not cfg.resume:
            raise ScvlaError(f"{run} already holds a run: pass --resume or choose another --out")
        if _comparable(meta.get("train_config")) != _comparable(config_record):
            raise ScvlaError(f"{run} holds a run with another config: use another --out (or delete {run})")
        if meta.get("done"):
            if rank == 0:
                print(f"[train-base] {run} already finished ({meta['step']} steps); nothing to do")
            return ckpt
        check_resume_device(run, meta.get("device"), device)
        resume_state = load_train_state(ckpt)
        if resume_state is None:
            raise ScvlaError(f"{ckpt} has no training state to resume from: delete {run} to train from scratch, "
                             "or choose another --out")

    ds = DemoDataset(folders, data_cfg, seed=cfg.seed + 1000 * rank)
    obs_mode = ds.manifests[0]["obs_mode"]
    train_idx, val_idx = _split(ds, cfg.val_fraction)
    if len(train_idx) == 0:
        raise ScvlaError(f"--val-fraction {cfg.val_fraction} holds out every episode of {', '.join(tasks)}: "
                         "lower it (or make more demos)")
    torch.manual_seed(cfg.seed)  # identical initial weights on every rank
    model = SPIPolicyModel(policy_cfg, ds.normalizer, ds.instructions).to(device)  # initialised on the CPU
    opt = make_optimizer(model, cfg.lr, cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_at(s, steps, cfg.warmup_frac))
    gen = torch.Generator().manual_seed(cfg.seed + 7919 * rank)
    ema = make_ema(model) if cfg.ema else None
    start, prev_seconds = 0, 0.0
    if resume_state is not None:
        if ema is not None:
            load_weights(ckpt, ema.module)  # the checkpoint's weights are the average ...
            ema.n_averaged.fill_(resume_state["ema_n_averaged"])
            model.load_state_dict(resume_state["raw_weights"])  # ... the raw ones are in the training state
        else:
            load_weights(ckpt, model)
        opt.load_state_dict(resume_state["optimizer"])
        sched.load_state_dict(resume_state["scheduler"])
        gen.set_state(resume_state["generators"][rank]["sampler"])
        ds.rng.bit_generator.state = resume_state["generators"][rank]["dataset"]
        torch.set_rng_state(resume_state["generators"][rank]["torch"])
        if device.type == "cuda":  # the loss's flow noise and times are drawn on the GPU
            torch.cuda.set_rng_state(resume_state["generators"][rank]["cuda"], device)
        start = resume_state["step"]
        prev_seconds = resume_state.get("train_seconds", 0.0)
        if rank == 0:
            print(f"[train-base] resuming {run} from step {start} of {steps}")
    elif rank == 0:
        run.mkdir(parents=True, exist_ok=True)
    train_model = model
    if world > 1:
        train_model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None)

    meta_base = dict(kind="spi_base", policy=dataclass_dict(policy_cfg), normalizer=ds.normalizer.to_dict(),
                     instructions=ds.instructions, tasks=ds.tasks, obs_mode=obs_mode, train_config=config_record,
                     num_parameters=sum(p.numel() for p in model.parameters()), code=code_version(),
                     device=device.type,
                     weights="ema" if ema is not None else "raw",
                     demos=[demo_record(m) for m in ds.manifests])

    def gather_generators() -> list[dict]:
        mine = dict(sampler=gen.get_state(), dataset=ds.rng.bit_generator.state, torch=torch.get_rng_state())
        if device.type == "cuda":
            mine["cuda"] = torch.cuda.get_rng_state(device)
        if world == 1:
            return [mine]
        out = [None] * world
        torch.distributed.all_gather_object(out, mine)
        return out

    def save(step: int, done: bool) -> None:
        gens = gather_generators()
        if rank == 0:
            # Milliseconds: a fast host trains a short snapshot interval in under 0.05 s, which 0.1 s rounding records as 0.
            seconds = round(prev_seconds + time.time() - t0, 3)
            state = dict(step=step, optimizer=opt.state_dict(), scheduler=sched.state_dict(), generators=gens,
                         train_seconds=seconds)
            meta = dict(meta_base, step=step, done=done, train_seconds=seconds)
            if ema is not None:
                state.update(raw_weights=model.state_dict(), ema_n_averaged=int(ema.n_averaged))
            save_checkpoint(ckpt, eval_model, meta, state)
            if cfg.snapshot_every and step % cfg.snapshot_every == 0:
                save_checkpoint(run / "snapshots" / f"step_{step:07d}", eval_model, meta)

    writer = None
    if rank == 0:
        import shutil

        from scvla.runfolder.runlog import TensorBoard

        if start == 0:  # a fresh run: events of one killed before its first checkpoint belong to no checkpoint
            shutil.rmtree(run / "tb", ignore_errors=True)
        writer = TensorBoard(run / "tb", purge_step=start if start else None)
        if start == 0:
            writer.add_text("config", "```\n" + json.dumps(config_record, indent=2) + "\n```")
            print(f"[train-base] {', '.join(tasks)}: {len(train_idx)} train / {len(val_idx)} val frames, "
                  f"{meta_base['num_parameters'] / 1e6:.2f}M parameters, {steps} steps x batch {batch_size}, "
                  f"{world} process(es) -> {run}")
    bar = progress_bar(steps, "train-base", start, cfg.progress, enabled=rank == 0)
    model.train()
    eval_model = ema.module if ema is not None else model  # what validation, checkpoints and evaluation use
    per_rank = batch_size // world
    t0 = time.time()
    for step in range(start, steps):
        idx = train_idx[torch.randint(len(train_idx), (per_rank,), generator=gen).numpy()]
        batch = _to(augment_states(ds.batch(idx), budget["state_noise"], gen), device)
        with _autocast(device):
            losses = train_model(batch)  # forward() is the loss, so DDP syncs the gradients
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        if ema is not None:
            ema.update_parameters(model)
        done_steps = step + 1
        if rank == 0:
            bar.update(1)
            if done_steps % 25 == 0 or done_steps == steps:
                vals = {k: float(v.detach()) for k, v in losses.items()}
                bar.set_postfix(loss=f"{vals['loss']:.4f}", fm=f"{vals['fm']:.4f}", prog=f"{vals['prog']:.4f}",
                                ds=f"{vals['ds']:.4f}", refresh=False)
                for k, v in vals.items():
                    writer.add_scalar(f"losses/{k}", v, done_steps)
                writer.add_scalar("charts/lr", sched.get_last_lr()[0], done_steps)
                writer.add_scalar("charts/steps_per_s", (done_steps - start) / (time.time() - t0), done_steps)
            if done_steps % budget["val_every"] == 0 or done_steps == steps:
                for k, v in validate(eval_model, ds, val_idx, cfg.val_frames, cfg.seed).items():
                    writer.add_scalar(k, v, done_steps)
        snap = bool(cfg.snapshot_every) and done_steps % cfg.snapshot_every == 0
        if done_steps % budget["ckpt_every"] == 0 or done_steps == steps or snap:
            save(done_steps, done=done_steps == steps)
    bar.close()
    if rank == 0:
        final = validate(eval_model, ds, val_idx, cfg.val_frames, cfg.seed)
        write_json_atomic(run / "train_summary.json", dict(steps=steps, seconds=round(time.time() - t0, 1), **final))
        writer.close()
        print(f"[train-base] done: {ckpt}  " + "  ".join(f"{k}={v:.4f}" for k, v in final.items()))
    if world > 1:
        torch.distributed.barrier()
    return ckpt
