"""What a checkpoint folder holds, read and validated once: `describe(folder) -> CheckpointInfo`.

Every reader of a checkpoint's config.json (evaluation, the policy loaders, Stage II's base, the
server, learning curves) goes through here, so a missing entry, a wrong type, an unknown kind or
another architecture's policy is one clear line (`ScvlaError`) wherever the folder is used.
The on-disk format is unchanged; entries that early checkpoints did not record get the values
they were always read with (`LEGACY_DS_HORIZON`, weights "raw", LeRobot seed 42).

    info = describe("runs/base/StackCube-v1__full__s42/checkpoint")
    info.kind, info.tasks, info.obs_mode, info.ds_horizon, info.trained.seed, info.spi.policy.ablation
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from scvla import checks
from scvla.checkpoint import META, read_meta, require
from scvla.data.normalize import Normalizer
from scvla.errors import ScvlaError
from scvla.models.policy_config import PolicyConfig
from scvla.runfolder.variants import trained_guidance, variant_of

SPI_BASE, RESIDUAL, LEROBOT = "spi_base", "sac_residual", "lerobot"
WRITTEN_BY = {SPI_BASE: ("an SPI base policy", "scvla train-base"),
              RESIDUAL: ("a residual policy", "scvla train-residual"),
              LEROBOT: ("a LeRobot baseline", "scvla train-lerobot")}
KINDS = tuple(WRITTEN_BY)
# The entries each kind's config.json must hold, with their types (checked before anything is built).
REQUIRED: dict[str, dict[str, type]] = {
    SPI_BASE: dict(policy=dict, normalizer=dict, instructions=list, tasks=list, obs_mode=str),
    RESIDUAL: dict(task=str, tasks=list, sac=dict, base_checkpoint=str, execute=int, obs_mode=str),
    LEROBOT: dict(policy_type=str, n_action_steps=int, tasks=list),
}
# The SAC entries a residual policy is rebuilt from (`scvla.policies.residual.build_actor` and its scales).
ACTOR_KEYS = ("hidden_dims", "log_std_min", "log_std_max", "residual_scale_eval", "action_low", "action_high")
LEGACY_DS_HORIZON = 5  # the delta-state horizon of checkpoints written before it was recorded
LEGACY_LEROBOT_SEED = 42  # train-lerobot's default seed, for a LeRobot checkpoint without its train_config


@dataclass(frozen=True)
class Provenance:
    """How the policy was trained; None where the checkpoint did not record it."""

    seed: int | None
    """Training seed (Stage I, LeRobot); for a residual, its RL seed (its base's is in the base's info)."""
    demo_hash: str | None
    """Hash of the demonstrations (multi-task: per-task hashes joined with '+')."""
    code: dict | None
    """scvla version, commit and dirty flag of the training code."""
    budget: str | None
    """Named budget of the training ('paper', 'cpu', 'tiny')."""
    step: int | None
    """Training steps done (Stage I, LeRobot: optimiser steps; residual: env transitions)."""
    seconds: float | None = None
    """Wall seconds the training took (Stage I: summed over resumes; LeRobot: its last, resuming session)."""
    demos: int | None = None
    """Demonstrations per task it trained on (Stage I; None: unrecorded, or tasks with different counts)."""
    recovery_demos: int | None = None
    """Of `demos`, how many are recovery demos (`scvla demos --recover-from`; None: none, or unrecorded)."""


@dataclass(frozen=True)
class SPIBaseInfo:
    policy: PolicyConfig
    normalizer: Normalizer
    instructions: list[str]
    weights: str
    """'ema' (the weight average) or 'raw'."""
    batch_size: int | None
    """Stage I batch size (training samples = step x batch_size; its wall time is `Provenance.seconds`)."""
    state_noise: float = 0.0
    """Std of the state-noise augmentation it trained with (`TrainBaseConfig.state_noise`; unrecorded: none)."""
    weight_decay: float | None = None
    """AdamW weight decay it trained with (`TrainBaseConfig.weight_decay`; None: unrecorded)."""


@dataclass(frozen=True)
class ResidualInfo:
    task: str
    base_checkpoint: Path
    """The frozen SPI base policy it refines."""
    sac: dict
    """The `SACConfig` it was trained with, as its flat record (`SACConfig.to_record`): actor shape, scales, bounds."""
    train_cfg: dict
    """The `TrainResidualConfig` it was trained with, as recorded."""
    variant: str
    """Reward variant (`scvla.runfolder.variants`)."""
    base_weights_hash: str | None = None
    """`scvla.checkpoint.weights_hash` of the base when training started (None: recorded before it was hashed)."""
    guidance: str = "step"
    """Guidance reward geometry it trained with (`TrainResidualConfig.guidance`; older runs: the reference 'step')."""

    def scale(self, residual_scale: float | None = None) -> float:
        """lambda to run the residual at: `residual_scale` where given (`--residual-scale` of `scvla eval` and
        `scvla serve`), else the checkpoint's evaluation scale (`residual_scale_eval`: Table 8's, or its override)."""
        checks.residual_scale("--residual-scale", residual_scale)
        return float(self.sac["residual_scale_eval"] if residual_scale is None else residual_scale)


@dataclass(frozen=True)
class LeRobotInfo:
    policy_type: str
    """'diffusion' or 'act'."""
    budget_changes: dict | None
    """What the cpu budget changed from the paper's settings."""
    batch_size: int | None = None
    """Training batch size (training samples = step x batch_size)."""


@dataclass(frozen=True)
class CheckpointInfo:
    folder: Path
    kind: str
    """One of `KINDS`."""
    tasks: list[str]
    obs_mode: str
    execute: int | None
    """Actions executed per plan, fixed by training (residual: its re-planning period; LeRobot: n_action_steps);
    None for an SPI base, whose period is chosen at evaluation (one with a state history: its history stride)."""
    ds_horizon: int
    """Steps ahead of the delta-state the (base) policy imagines."""
    trained: Provenance
    spi: SPIBaseInfo | None = None
    residual: ResidualInfo | None = None
    lerobot: LeRobotInfo | None = None


def describe(folder: str | Path, kinds: tuple[str, ...] = KINDS, hint: str = "") -> CheckpointInfo:
    """The checkpoint at `folder`, validated. `kinds`: those the caller takes; another kind is one line, which ends
    with `hint` (what to do instead) if given."""
    folder = Path(folder)
    meta = read_meta(folder)
    kind = meta.get("kind")
    if kind not in kinds:
        wanted = " or ".join(f"{WRITTEN_BY[k][0]} (from `{WRITTEN_BY[k][1]}`)" for k in kinds)
        what = f"is a {kind!r} checkpoint" + (f" ({WRITTEN_BY[kind][0]})" if kind in WRITTEN_BY else "")
        raise ScvlaError(f"{folder} {what}, not {wanted}" + (f": {hint}" if hint else ""))
    require(folder, meta, **REQUIRED[kind])
    train_cfg = (meta.get("train_config") or {}).get("cfg") or {}
    common = dict(folder=folder, kind=kind, tasks=meta["tasks"])
    if kind == SPI_BASE:
        # Demos made before hashes were recorded give None; a multi-task policy joins its per-task hashes.
        hashes = [d.get("demo_hash") for d in meta.get("demos") or []]
        demo_hash = "+".join(hashes) if hashes and all(hashes) else None
        counts = {d.get("episodes") for d in meta.get("demos") or []}
        recovered = {d.get("recovery_episodes") for d in meta.get("demos") or []}
        spi = _spi_base(folder, meta)
        n = spi.normalizer  # a base that sees a state history re-plans on the period its frames were trained at
        return CheckpointInfo(**common, obs_mode=meta["obs_mode"],
                              execute=n.history_stride if n.obs_history > 1 else None,
                              ds_horizon=(train_cfg.get("data") or {}).get("ds_horizon", LEGACY_DS_HORIZON),
                              trained=Provenance(train_cfg.get("seed"), demo_hash, meta.get("code"),
                                                 train_cfg.get("budget"), meta.get("step"), meta.get("train_seconds"),
                                                 counts.pop() if len(counts) == 1 else None,
                                                 recovered.pop() if len(recovered) == 1 else None),
                              spi=spi)
    if kind == RESIDUAL:
        missing = [k for k in ACTOR_KEYS if k not in meta["sac"]]
        if missing:
            raise ScvlaError(f"{folder / META}: 'sac' is incomplete or malformed (no {missing[0]!r}); use another "
                             "checkpoint or re-train")
        return CheckpointInfo(**common, obs_mode=meta["obs_mode"], execute=meta["execute"],
                              ds_horizon=meta.get("ds_horizon", LEGACY_DS_HORIZON),
                              trained=Provenance(train_cfg.get("seed"), None, meta.get("code"),
                                                 train_cfg.get("budget"), meta.get("step")),
                              residual=ResidualInfo(meta["task"], Path(meta["base_checkpoint"]), meta["sac"],
                                                    train_cfg, variant_of(train_cfg),
                                                    (meta.get("train_config") or {}).get("base_weights_hash"),
                                                    trained_guidance(train_cfg.get("recipe"),
                                                                     train_cfg.get("guide_origin"))))
    return CheckpointInfo(**common, obs_mode=meta.get("obs_mode", "state"), execute=meta["n_action_steps"],
                          ds_horizon=LEGACY_DS_HORIZON,
                          trained=Provenance(train_cfg.get("seed", LEGACY_LEROBOT_SEED), meta.get("demo_hash"),
                                             meta.get("code"), meta.get("budget"), meta.get("step"),
                                             meta.get("seconds_last_session")),
                          lerobot=LeRobotInfo(meta["policy_type"], meta.get("budget_changes"), _lerobot_batch(meta)))


def _lerobot_batch(meta: dict) -> int | None:
    """The batch size of a LeRobot checkpoint (recorded since the learning curves; before, only in its arguments)."""
    if "batch_size" in meta:
        return int(meta["batch_size"])
    args = [a for a in meta.get("lerobot_args") or [] if str(a).startswith("--batch_size=")]
    return int(args[0].split("=", 1)[1]) if args else None


def _spi_base(folder: Path, meta: dict) -> SPIBaseInfo:
    """The architecture and normaliser of an SPI base checkpoint (another architecture's policy: one line)."""
    path = folder / META
    try:
        policy = PolicyConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in meta["policy"].items()})
    except (TypeError, ScvlaError) as e:  # unknown or bad architecture entries
        raise ScvlaError(f"{path}: 'policy' does not describe an SPI policy ({e}); use another checkpoint or "
                         "re-train") from None
    try:
        normalizer = Normalizer.from_dict(meta["normalizer"])
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise ScvlaError(f"{path}: 'normalizer' is incomplete or malformed ({type(e).__name__}: {e}); use another "
                         "checkpoint or re-train") from None
    train_config = meta.get("train_config") or {}
    budget = train_config.get("budget") or {}
    return SPIBaseInfo(policy, normalizer, meta["instructions"], meta.get("weights", "raw"), budget.get("batch_size"),
                       recorded_state_noise(train_config), (train_config.get("cfg") or {}).get("weight_decay"))


def recorded_state_noise(train_config: dict) -> float:
    """The state noise a Stage I run trained with, from its recorded train config: the budget names it since it has
    had a default; before, the run's own `--state-noise` flag did (or nothing: none)."""
    budget = train_config.get("budget") or {}
    return float(budget.get("state_noise", (train_config.get("cfg") or {}).get("state_noise") or 0.0))


__all__ = ["KINDS", "LEROBOT", "RESIDUAL", "SPI_BASE", "CheckpointInfo", "LeRobotInfo", "Provenance", "ResidualInfo",
           "SPIBaseInfo", "describe", "recorded_state_noise"]
