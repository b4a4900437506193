"""Open-loop fit on demonstrations (`scvla open-loop`): a policy fed its demos' own frames, its actions beside theirs.

A closed-loop failure is one of two things: the policy did not fit its demonstrations, or it fits them and drifts off
them once its own actions choose the states. Feeding the recorded frames (teacher forcing) tells them apart, as
Isaac-GR00T's open-loop evaluation does for its models. Each demo's frames go through the policy's own executor (its
chunks, its re-planning period, its observation history), with the policy's noise seeded per demo; at every step the
action it would execute is set beside the demo's. Reported per demo and on average:

    error     |a - a_demo| per action dimension, in units of the demos' own standard deviation of that dimension
    gripper   the first step each closes the gripper (the command below the midpoint of the task planner's open and
              closed commands, `TaskSpec.gripper_threshold`) and the TCP height there; the share of steps whose
              open / closed command agrees

A policy that closes at the demos' step and height here but closes early in `scvla eval` fits its data and drifts;
one that closes early here did not learn when to grasp.
"""

from __future__ import annotations

import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from scvla import checks
from scvla.data.format import Episode, check_manifest, load_dataset_episodes
from scvla.envs.tasks import get_task
from scvla.errors import ScvlaError
from scvla.eval.factory import PolicySpec, build_policy
from scvla.eval.rollout import SPEC_KINDS, checkpoint_record
from scvla.io import write_json_atomic, write_png_atomic
from scvla.policies.base import SPI_EXECUTE, ChunkExecutor
from scvla.provenance import code_version, portable_path
from scvla.runfolder.checkpoint_info import describe

ACTION_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")


@dataclass(frozen=True)
class OpenLoopConfig:
    """`scvla open-loop`: a policy's actions on its own demonstrations' recorded frames, against the demos' actions."""

    checkpoint: Path
    """Checkpoint folder (an SPI base, base + residual or a LeRobot baseline)."""
    task: str = "PlaceSphere-v1"
    demos: Path | None = None
    """The demo folder the checkpoint was trained on (default: data/demos/<task>); its hash must be the checkpoint's."""
    episodes: int = 10
    """The first N demos of the folder."""
    seed: int = 0
    """The policy's noise for demo i is seeded with seed + i (DP's and SPI's samples depend on it)."""
    out: Path | None = None
    """Result JSON (default: <checkpoint>/../open_loop/<task>__n<episodes>__s<seed>.json); a PNG of the first demo's
    actions against the policy's goes beside it."""
    plot: bool = True

    def __post_init__(self):
        get_task(self.task)
        checks.at_least("--episodes", self.episodes, 1)
        checks.at_least("--seed", self.seed, 0)
        checks.output_path("--out", self.out_path(), "file")

    def out_path(self) -> Path:
        if self.out is not None:
            return self.out
        return Path(self.checkpoint).parent / "open_loop" / f"{self.task}__n{self.episodes}__s{self.seed}.json"


def _frame(ep: Episode, t: int) -> dict[str, np.ndarray]:
    """Demo frame t as the env presents an observation (`ScvlaEnv._convert_obs`)."""
    obs = dict(state=ep.state[t].astype(np.float32), tcp_pose=ep.tcp_pose[t].astype(np.float32),
               qpos=ep.qpos[t].astype(np.float32))
    obs["gripper"] = obs["qpos"][-1:]
    if ep.rgb is not None:
        obs["rgb"] = ep.rgb[t]
    return obs


def _first(mask: np.ndarray) -> int | None:
    hits = np.flatnonzero(mask)
    return int(hits[0]) if len(hits) else None


def replay(executor: ChunkExecutor, ep: Episode, seed: int) -> np.ndarray:
    """The action the policy would execute at each of the demo's steps, fed the demo's frames. (T, 7)"""
    executor.reset()
    executor.reseed(seed)
    return np.stack([executor.act([_frame(ep, t)]).actions[0] for t in range(ep.length)]).astype(np.float64)


def compare(ep: Episode, actions: np.ndarray, scale: np.ndarray, closed_below: float) -> dict:
    """One demo's record: the error per dimension (in the demos' spread) and both gripper closes."""
    demo = ep.actions.astype(np.float64)
    closed_demo, closed_policy = demo[:, 6] < closed_below, actions[:, 6] < closed_below
    t_demo, t_policy = _first(closed_demo), _first(closed_policy)
    z = lambda t: None if t is None else round(float(ep.tcp_pose[t, 2]), 4)  # noqa: E731
    return dict(seed=ep.seed, length=ep.length,
                error=[round(float(e), 4) for e in (np.abs(actions - demo).mean(0) / scale)],
                gripper_agreement=round(float((closed_demo == closed_policy).mean()), 4),
                close_demo=dict(step=t_demo, tcp_z=z(t_demo)), close_policy=dict(step=t_policy, tcp_z=z(t_policy)),
                close_offset=None if t_demo is None or t_policy is None else t_policy - t_demo)


def summarize(records: list[dict]) -> dict:
    offsets = [r["close_offset"] for r in records if r["close_offset"] is not None]
    return dict(episodes=len(records),
                error=dict(zip(ACTION_NAMES, np.round(np.mean([r["error"] for r in records], 0), 4).tolist())),
                gripper_agreement=round(float(np.mean([r["gripper_agreement"] for r in records])), 4),
                close_offsets=offsets, close_offset_median=float(np.median(offsets)) if offsets else None,
                never_closed=sum(r["close_demo"]["step"] is not None and r["close_policy"]["step"] is None
                                 for r in records))


def plot_episode(ep: Episode, actions: np.ndarray, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(ACTION_NAMES), 1, figsize=(8, 1.5 * len(ACTION_NAMES)), sharex=True)
    for k, (ax, name) in enumerate(zip(axes, ACTION_NAMES)):
        ax.plot(ep.actions[:, k], label="demo", color="black", lw=1.2)
        ax.plot(actions[:, k], label="policy", color="tab:orange", lw=1.0)
        ax.set_ylabel(name)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(f"open loop on demo seed {ep.seed}")
    axes[-1].set_xlabel("step")
    return write_png_atomic(fig, out, dpi=100)


def run_open_loop(cfg: OpenLoopConfig) -> dict:
    info = describe(cfg.checkpoint)
    if cfg.task not in info.tasks:
        raise ScvlaError(f"{cfg.checkpoint} was trained on {info.tasks}, not {cfg.task!r}: pass one of those tasks")
    folder = cfg.demos or Path("data/demos") / cfg.task
    manifest = check_manifest(folder, task=cfg.task, obs_mode=info.obs_mode)
    record = checkpoint_record(info)
    if record.get("demo_hash") and manifest.get("demo_hash") != record["demo_hash"]:
        raise ScvlaError(f"{folder} holds demo set {manifest.get('demo_hash')}, but {cfg.checkpoint} was trained on "
                         f"{record['demo_hash']}: pass --demos with the folder it was trained on")
    if cfg.episodes > manifest["num_episodes"]:
        raise ScvlaError(f"{folder} holds {manifest['num_episodes']} demos; pass --episodes "
                         f"{manifest['num_episodes']} or fewer")
    _, episodes = load_dataset_episodes(folder, load_rgb=info.obs_mode == "rgb")
    episodes = episodes[: cfg.episodes]
    execute = info.execute or SPI_EXECUTE
    spec = PolicySpec(SPEC_KINDS[info.kind], str(cfg.checkpoint), execute=execute)
    policy = build_policy(spec, cfg.task, info.obs_mode)
    executor = ChunkExecutor(policy, execute=execute)
    demo_actions = np.concatenate([ep.actions for ep in episodes]).astype(np.float64)
    scale = np.maximum(demo_actions.std(0), 1e-6)
    closed_below = get_task(cfg.task).gripper_threshold  # where `--gripper binary` would snap it closed
    records, first = [], None
    try:
        for i, ep in enumerate(episodes):
            actions = replay(executor, ep, cfg.seed + i)
            first = actions if first is None else first
            records.append(compare(ep, actions, scale, closed_below))
    finally:
        close = getattr(policy, "close", None)
        if close is not None:
            close()
    summary = summarize(records)
    out = cfg.out_path()
    result = dict(kind="open_loop", task=cfg.task, policy=record, summary=summary, execute=execute,
                  gripper_closed_below=round(closed_below, 4), demos=dict(folder=portable_path(folder),
                                                                         demo_hash=manifest.get("demo_hash")),
                  config={k: (portable_path(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()},
                  command=" ".join(["scvla"] + sys.argv[1:]), code=code_version(), episodes=records)
    write_json_atomic(out, result)
    if cfg.plot:
        plot_episode(episodes[0], first, out.with_suffix(".png"))
    err = ", ".join(f"{k} {v:.2f}" for k, v in summary["error"].items())
    med = summary["close_offset_median"]
    print(f"{cfg.task}: open loop on {len(records)} demos  error (demo std) {err}  gripper agreement "
          f"{summary['gripper_agreement']:.2f}  first close vs the demo's: median "
          f"{'-' if med is None else f'{med:+.0f}'} steps (offsets {summary['close_offsets']})  -> {out}")
    return result
