"""Why a Stage II run did or did not improve its base, read from what the run saved (no simulation).

`scvla diagnose RUN...` loads a residual run's last checkpoint (actor, twin critics, replay buffer) and its
`diagnostics.csv`, and answers the three questions a user asks when OAR does not help:

    reward      which term drives it: the guidance term eta w_guide r_guide, r_env and the time penalty c,
                averaged over the main phase (lambda at its training value), and each term's share of the total
                magnitude. A constant penalty carries no information about the residual.
    critic      what it learned about the residual: on replayed main-phase states, how much Q moves when only
                a_res changes (std over random a_res in [-1, 1]^7, and Q(policy's a_res) - Q(a_res = 0)), against
                how wrong Q is (the RMS of its one-step TD error there). An actor that climbs a Q whose residual-
                dependent part is smaller than its error follows noise.
    residual    what it does at evaluation: lambda_eval |a_res| per action dimension against the spread of the
                base policy's own actions, and whether a_res is a state-dependent correction or a near-constant
                bias (|mean over states| / mean |.|, near 1 for a bias).

Each answer is a number in the JSON and one plain sentence in `findings`; the thresholds are stated there.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from scvla.checkpoint import checkpoint_exists, load_train_state, read_meta
from scvla.errors import ScvlaError
from scvla.io import write_json_atomic
from scvla.provenance import code_version
from scvla.rl.config import SACConfig
from scvla.rl.replay import MAX_HOLD, ReplayBuffer
from scvla.rl.rewards import rotate_to_world
from scvla.rl.sac import OBS_DIM, OBS_SLICES, SACAgent
from scvla.runfolder.checkpoint_info import RESIDUAL as KIND
from scvla.runfolder.checkpoint_info import SPI_BASE, describe
from scvla.runfolder.diagnostics import read_diagnostics

RANDOM_ACTIONS = 32  # random residuals per state for Q's residual-dependent spread


def _load(run: Path) -> tuple[dict, SACConfig, SACAgent, dict]:
    ckpt = run / "checkpoint"
    if not checkpoint_exists(ckpt):
        raise ScvlaError(f"{run}: no Stage II checkpoint there (expected {ckpt}); pass a `scvla train-residual` "
                         "output folder")
    meta = read_meta(ckpt)
    if meta.get("kind") != KIND:
        raise ScvlaError(f"{run}: its checkpoint is a {meta.get('kind')!r} run, not a Stage II residual run")
    state = load_train_state(ckpt)
    if state is None:
        raise ScvlaError(f"{ckpt}: no training state (the critics and the replay buffer live there); "
                         "diagnose a run that saved its training state")
    sac = SACConfig.from_record(meta["sac"])
    # The observation statistics are buffers of the networks: placeholders here, overwritten by the state.
    stats = (np.zeros(OBS_DIM), np.ones(OBS_DIM)) if sac.algo.obs_norm == "base_stats" else None
    agent = SACAgent(sac, obs_stats=stats)
    agent_state = state["agent"]
    if meta.get("device", "cpu") != agent.device.type:  # a CUDA run's sampler state fits no CPU generator; the
        agent_state = dict(agent_state, generator=agent.generator.get_state())  # report draws from its own anyway
    agent.load_state_dict(agent_state)
    return meta, sac, agent, state


def _buffer(sac: SACConfig, state: dict) -> ReplayBuffer:
    buf = state.get("buffer")
    if not buf or not buf.get("size"):
        raise ScvlaError("the run's training state holds no replay buffer; nothing to diagnose yet")
    rb = ReplayBuffer(int(buf["capacity"]), int(buf["obs_dim"]), int(buf["act_dim"]))
    rb.load_state_dict(buf)
    return rb


def _min_q(agent: SACAgent, obs, a_base, a_res, lam) -> torch.Tensor:
    q1, q2 = agent.critic(obs, agent.critic_action(a_base, a_res, lam))
    return torch.min(q1, q2)


@torch.no_grad()
def critic_report(agent: SACAgent, sac: SACConfig, rb: ReplayBuffer, samples: int = 2048, seed: int = 0) -> dict:
    """Q's residual-dependent spread vs its TD error, and the residual's size, on main-phase replay states (a
    held residual: its decision states, with the chunk targets it learns from)."""
    data = {k: v[: rb.size] for k, v in rb._data.items()}
    lam_train = float(sac.schedule.residual_scale_train)
    main = np.isclose(data["lam"], lam_train) if lam_train > 0 else np.ones(len(data["lam"]), bool)
    hold = sac.algo.residual_hold
    main = np.flatnonzero(main & (data["decision"] > 0) if hold else main)
    if len(main) == 0:
        raise ScvlaError("no replayed transition from the main phase (lambda at its training value) yet")
    rng = np.random.default_rng(seed)
    idx = rng.choice(main, size=min(samples, len(main)), replace=False)
    t = {k: torch.as_tensor(v[idx]) for k, v in data.items()}
    discount = torch.full((len(idx),), sac.algo.gamma)
    if hold:  # the semi-MDP target of each decision: its chunk's reward sum, bootstrapped at the next decision
        w = rb.n_step_batch(idx, MAX_HOLD, sac.algo.gamma, until_decision=True)
        t.update(reward=w.reward, next_obs=w.next_obs, a_base_next=w.a_base_next, terminated=w.terminated)
        discount = w.discount
    gen = torch.Generator().manual_seed(seed)
    lam = torch.as_tensor(lam_train)

    mu, _, _ = agent.actor(t["obs"], deterministic=True)  # (B, A) the residual evaluation runs (before lambda)
    q_policy = _min_q(agent, t["obs"], t["a_base"], mu, lam)
    q_zero = _min_q(agent, t["obs"], t["a_base"], torch.zeros_like(mu), lam)
    q_rand = torch.stack([_min_q(agent, t["obs"], t["a_base"], torch.rand(mu.shape, generator=gen) * 2 - 1, lam)
                          for _ in range(RANDOM_ACTIONS)])  # (K, B)

    # One-step (held: one-chunk) soft TD error of the online critic on the action that ran (what its loss measures).
    nxt, logp, _ = agent.actor(t["next_obs"], generator=gen)
    q1_next, q2_next = agent.critic_target(t["next_obs"], agent.critic_action(t["a_base_next"], nxt, lam))
    v_next = torch.min(q1_next, q2_next) - agent.alpha * logp
    target = t["reward"] + discount * (1.0 - t["terminated"]) * v_next
    q1, q2 = agent.critic(t["obs"], agent.critic_action(t["a_base"], t["a_res"], t["lam"][:, None]))
    td_rms = float(torch.sqrt(0.5 * (((q1 - target) ** 2).mean() + ((q2 - target) ** 2).mean())))

    mu_np, base = mu.numpy(), data["a_base"]
    # Does the residual push along the imagined motion? cos(a_res position part, R_t ds_hat position) per state,
    # beside the same cosine of the base's own action (both actions are world-frame position deltas).
    obs = data["obs"][idx]
    goal = rotate_to_world(obs[:, OBS_SLICES["tcp_pose"]][:, 3:7], obs[:, OBS_SLICES["ds_hat"]][:, :3])
    ok = np.linalg.norm(goal, axis=1) > sac.reward.guide_min_norm

    def cos_goal(a: np.ndarray) -> float | None:
        a, g = a[ok, :3], goal[ok]
        den = np.linalg.norm(a, axis=1) * np.linalg.norm(g, axis=1)
        return float(np.mean(np.sum(a * g, 1) / np.maximum(den, 1e-12))) if ok.any() else None
    lam_eval = float(sac.schedule.residual_scale_eval)
    mean_abs = np.abs(mu_np).mean(0)  # (A,)
    return {
        "states": int(len(idx)),
        "q_mean": float(q_policy.mean()),
        "q_std_across_states": float(q_policy.std()),
        "q_std_over_residuals": float(q_rand.std(0).mean()),
        "q_gain_policy_vs_zero": float((q_policy - q_zero).mean()),
        "td_error_rms": td_rms,
        "reward_mean": float(data["reward"][main].mean()),
        "q_fixed_point": float(t["reward"].mean() / (1.0 - float(discount.mean())) if hold
                               else data["reward"][main].mean() / (1.0 - sac.algo.gamma)),
        "a_res_abs_mean": mean_abs.round(4).tolist(),
        "a_res_saturated_frac": float((np.abs(mu_np) > 0.9).mean()),
        "a_res_bias_index": float(np.abs(mu_np.mean(0)).sum() / max(mean_abs.sum(), 1e-12)),
        "a_res_imagination_cos": cos_goal(mu_np),
        "a_base_imagination_cos": cos_goal(base[idx]),
        "lam_eval": lam_eval,
        "eval_action_change": (lam_eval * mean_abs).round(5).tolist(),
        "base_action_std": base[main].std(0).round(4).tolist(),
    }


def reward_report(run: Path, sac: SACConfig) -> dict | None:
    """Mean reward terms per step over the main-phase rows of diagnostics.csv (None without that file)."""
    if not (run / "diagnostics.csv").exists():
        return None
    d = read_diagnostics(run)
    lam_train = float(sac.schedule.residual_scale_train)
    rows = np.isclose(d["lam"], lam_train) if lam_train > 0 else np.ones_like(d["lam"], bool)
    if not rows.any():
        return None
    terms = {"guide_term": float(np.nanmean(d["guide_term"][rows])), "env": float(np.nanmean(d["env"][rows])),
             "penalty": -float(sac.reward.time_penalty)}
    mag = sum(abs(v) for v in terms.values()) or 1.0
    return {"rows": int(rows.sum()), **terms, "total": float(np.nanmean(d["total"][rows])),
            "share": {k: round(abs(v) / mag, 3) for k, v in terms.items()},
            "ds_align_err_m": float(np.nanmean(d["ds_align_err_m"][rows]))}


def position_change(critic: dict) -> tuple[float, float]:
    """(mean lambda_eval |a_res|, mean std of the base's actions) over the 3 position dimensions, the ones the
    residual-scale rules are set against (gripper and rotation actions spread far wider)."""
    return float(np.mean(critic["eval_action_change"][:3])), float(np.mean(critic["base_action_std"][:3]))


def findings(reward: dict | None, critic: dict) -> list[str]:
    """Plain sentences, each with its number and the threshold that triggered it."""
    out = []
    if reward is not None:
        share = reward["share"]
        out.append(f"reward: the time penalty is {share['penalty']:.0%} of the per-step reward's magnitude, "
                   f"the guidance term {share['guide_term']:.0%} (mean {reward['guide_term']:+.3f}), "
                   f"r_env {share['env']:.0%} (mean {reward['env']:+.3f})")
    ratio = critic["q_std_over_residuals"] / max(critic["td_error_rms"], 1e-12)
    verdict = ("below its TD error, so its ranking of residuals is within its own error" if ratio < 1 else
               "above its TD error: the critic ranks residuals")
    out.append(f"critic: Q moves by {critic['q_std_over_residuals']:.3f} (std) over residual actions, "
               f"{ratio:.2f}x its TD error {critic['td_error_rms']:.3f}, {verdict}; the policy's residual gains "
               f"{critic['q_gain_policy_vs_zero']:+.3f} over none")
    level = critic["q_mean"] / critic["q_fixed_point"] if critic["q_fixed_point"] else float("nan")
    out.append(f"critic: mean Q {critic['q_mean']:.2f} is {level:.0%} of the mean reward's fixed point "
               f"{critic['q_fixed_point']:.2f} (r / (1 - gamma))" + ("; still converging" if level < 0.8 else ""))
    change, spread = position_change(critic)
    out.append(f"residual: at evaluation it moves the position actions by {change:.4f} on average (lambda_eval "
               f"{critic['lam_eval']}), {change / max(spread, 1e-12):.1%} of the base's position-action spread "
               f"{spread:.3f}; "
               f"{critic['a_res_saturated_frac']:.0%} of its components are saturated (|a_res| > 0.9)")
    if critic["a_res_imagination_cos"] is not None:
        out.append(f"residual: its position part points along the imagined motion R_t ds_hat with mean cosine "
                   f"{critic['a_res_imagination_cos']:+.2f} (the base's own action: "
                   f"{critic['a_base_imagination_cos']:+.2f}; 0 is no relation)")
    bias = critic["a_res_bias_index"]
    out.append(f"residual: bias index {bias:.2f} (|mean over states| / mean |a_res|; > 0.8 reads as a near-constant "
               "offset, not a state-dependent correction)" + ("; a near-constant offset" if bias > 0.8 else ""))
    return out


def _base_demo_hash(base: Path) -> str | None:
    """The demo set the base was trained on, if the base is still there."""
    try:
        return describe(base, (SPI_BASE,)).trained.demo_hash
    except ScvlaError:
        return None


def diagnose(run: str | Path, samples: int = 2048, seed: int = 0) -> dict:
    run = Path(run)
    meta, sac, agent, state = _load(run)
    critic = critic_report(agent, sac, _buffer(sac, state), samples=samples, seed=seed)
    reward = reward_report(run, sac)
    base = meta.get("base_checkpoint", "")
    return {"run": run.name, "task": sac.task, "steps": int(meta.get("step", state.get("step", 0))),
            "base_checkpoint": Path(base).parent.name if base else None,
            # which base weights and demonstrations: run folders are re-made under the same name
            "base_weights_hash": (meta.get("train_config") or {}).get("base_weights_hash"),
            "demo_hash": _base_demo_hash(Path(base)) if base else None,
            "critic_input": sac.algo.critic_input, "reward": reward, "critic": critic,
            "findings": findings(reward, critic)}


@dataclass(frozen=True)
class DiagnoseConfig:
    runs: tuple[str, ...]
    """Stage II run folders (`scvla train-residual --out`), e.g. runs/residual/StackCube-v1__full__b42__s0."""
    out: str | None = None
    """Write the reports here as JSON ({"runs": [...]}), atomically; none: print only."""
    samples: int = 2048
    """Replayed main-phase states the critic is probed on."""
    seed: int = 0
    """Seeds the state sample and the random residuals."""


def run_diagnose(cfg: DiagnoseConfig) -> list[dict]:
    if cfg.samples < 1:
        raise ScvlaError(f"--samples must be >= 1, got {cfg.samples}")
    reports = []
    for run in cfg.runs:
        report = diagnose(run, samples=cfg.samples, seed=cfg.seed)
        print(f"{report['run']} ({report['task']}, {report['steps']} env steps)")
        for line in report["findings"]:
            print(f"  - {line}")
        reports.append(report)
    if cfg.out is not None:
        command = " ".join(["scvla", "diagnose", "--runs", *cfg.runs, "--out", str(cfg.out)])
        write_json_atomic(cfg.out, {"kind": "diagnosis", "code": code_version(), "command": command, "runs": reports})
    return reports
