"""Residual SAC (paper Sec. "Online Action Refinement"; Haarnoja et al. 2018, "SAC: algorithms and
applications", arXiv:1812.05905). Reads bottom-up: observation and action helpers -> actor ->
twin critics -> `SACAgent` with the update in one method.

The residual acts around a frozen base policy:  a = clip(a_base + lambda * a_res, low, high).
Its input is the sparse-world-imagination observation o_w (16,), see `imagination_obs`.

Critic input, a documented choice (`SACAlgorithm.critic_input`):
    "executed" (default): Q(o_w, a), a = clip(a_base + lambda a_res), the action the env ran.
    "base_res":           Q(o_w, [a_base, lambda a_res]), the two parts kept apart.
    "base_raw_res":       Q(o_w, [a_base, a_res]), the residual unscaled: with lambda = 0.01 the executed
                          action moves by at most 0.01 while base actions spread 0.05-0.15 across states,
                          so dQ/da under "executed" mostly measures the base; here it sees the residual at O(1).

Observation normalisation (`SACAlgorithm.obs_norm`): o_w mixes metres (TCP position, ds_hat ~0.01 m),
a unit quaternion, the gripper opening (~0.01 m spread) and p_hat in [0, 1]. With "base_stats" the actor
and critics first map it to O(1) units with fixed statistics from the base policy's own dataset
(`imagination_obs_stats`), stored as buffers in the networks (so in every checkpoint); "none" is the paper's.

Beyond the paper, all off by default (`SACAlgorithm`): LayerNorm critics (`critic_layernorm`, RLPD), a critic
warm-up (`critic_warmup` updates in which only the critics learn, ResFiT) and n-step targets (`n_step`, ResFiT;
the buffer builds them, `ReplayBuffer.n_step_batch`).
The replayed action is rebuilt with the lambda stored with the transition (what ran then); the
target's next action and the actor's action use the current lambda given to `update`.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from scvla.rl.config import ACT_DIM, OBS_DIM, SACConfig
from scvla.rl.replay import Batch

# o_w layout: [x y z qw qx qy qz | gripper | ds_hat (dpos 3, drot 3, dgrip 1) | p_hat]
OBS_SLICES = {"tcp_pose": slice(0, 7), "gripper": slice(7, 8), "ds_hat": slice(8, 15), "p_hat": slice(15, 16)}


def imagination_obs(tcp_pose, gripper, ds_hat, p_hat) -> np.ndarray:
    """o_w = [tcp_pose (7: position 3, quaternion wxyz 4), gripper (1), ds_hat (7), p_hat (1)], (N, 16) float32.

    Inputs are batched over N envs (numpy arrays or CPU torch tensors); gripper and p_hat may
    be (N,) or (N, 1). ds_hat is given as the base policy predicts it (same scaling in training
    and evaluation: the residual only needs it to be consistent).
    """
    tcp_pose = np.asarray(tcp_pose, dtype=np.float32)
    n = tcp_pose.shape[0]
    parts = [tcp_pose, np.asarray(gripper, np.float32).reshape(n, 1), np.asarray(ds_hat, np.float32),
             np.asarray(p_hat, np.float32).reshape(n, 1)]
    for name, part, dim in zip(OBS_SLICES, parts, (7, 1, 7, 1)):
        if part.shape != (n, dim):
            raise ValueError(f"imagination_obs: {name} has shape {part.shape}, expected ({n}, {dim})")
    return np.concatenate(parts, axis=1)  # (N, 16)


def combine_action(a_base, a_res, lam, low: float = -1.0, high: float = 1.0):
    """Executed action clip(a_base + lam * a_res, low, high); numpy or torch, lam scalar or broadcastable.

    Where lam == 0 the result is clip(a_base) bit for bit (no 0 * a_res term, so neither a -0.0
    nor a NaN residual can leak in); for a_base within [low, high] that is a_base itself.
    """
    if isinstance(a_base, torch.Tensor):
        lam = torch.as_tensor(lam, dtype=a_base.dtype, device=a_base.device)
        return torch.where(lam == 0, a_base, a_base + lam * a_res).clamp(low, high)
    a_base = np.asarray(a_base)
    mixed = a_base + np.asarray(lam, dtype=a_base.dtype) * np.asarray(a_res, dtype=a_base.dtype)
    return np.clip(np.where(np.asarray(lam) == 0, a_base, mixed), low, high)


def mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int, layernorm: bool = False) -> nn.Sequential:
    layers, d = [], in_dim
    for h in hidden:
        layers += [nn.Linear(d, h), *([nn.LayerNorm(h)] if layernorm else []), nn.ReLU()]
        d = h
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


class ObsNorm(nn.Module):
    """(o_w - mean) / std with fixed statistics (buffers: saved and loaded with the network's weights)."""

    def __init__(self, mean, std):
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(np.asarray(mean), dtype=torch.float32).clone())
        self.register_buffer("std", torch.as_tensor(np.asarray(std), dtype=torch.float32).clone())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.mean) / self.std


OBS_STD_FLOOR = 1e-3  # a dimension that never moves in the demos (e.g. a quaternion component) stays finite


def imagination_obs_stats(proprio_mean, proprio_std, ds_mean, ds_std) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std of o_w from the base policy's dataset statistics: TCP pose + gripper (its proprio
    stats), ds_hat (its delta-state target stats) and p_hat (uniform on [0, 1]: 0.5, 1/sqrt(12))."""
    mean = np.concatenate([np.asarray(proprio_mean, np.float64).reshape(8), np.asarray(ds_mean, np.float64).reshape(7),
                           [0.5]])
    std = np.concatenate([np.asarray(proprio_std, np.float64).reshape(8), np.asarray(ds_std, np.float64).reshape(7),
                          [1.0 / math.sqrt(12.0)]])
    return mean.astype(np.float32), np.maximum(std, OBS_STD_FLOOR).astype(np.float32)


def _norm_or_identity(obs_norm: ObsNorm | None) -> nn.Module:
    return copy.deepcopy(obs_norm) if obs_norm is not None else nn.Identity()


class ResidualActor(nn.Module):
    """Tanh-Gaussian policy over a_res in (-1, 1)^act_dim; the mean head starts at exactly zero."""

    def __init__(self, obs_dim: int = OBS_DIM, act_dim: int = ACT_DIM, hidden: tuple[int, ...] = (256, 256, 256),
                 log_std_min: float = -5.0, log_std_max: float = 2.0, obs_norm: ObsNorm | None = None):
        super().__init__()
        self.norm = _norm_or_identity(obs_norm)  # Identity has no weights: checkpoints without it still load
        self.trunk = mlp(obs_dim, hidden[:-1], hidden[-1])
        self.mean = nn.Linear(hidden[-1], act_dim)
        self.log_std = nn.Linear(hidden[-1], act_dim)
        nn.init.zeros_(self.mean.weight)  # Policy Decorator: the initial mean residual is 0
        nn.init.zeros_(self.mean.bias)
        self.log_std_min, self.log_std_max = log_std_min, log_std_max

    def dist_params(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = F.relu(self.trunk(self.norm(obs)))  # (B, H)
        mean = self.mean(h)  # (B, A)
        log_std = self.log_std(h).clamp(self.log_std_min, self.log_std_max)  # (B, A)
        return mean, log_std

    @staticmethod
    def _log_prob(x: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
        """log pi(tanh(x)): Gaussian log-density of x minus log|d tanh/dx|, summed over dims. (B,)"""
        gauss = -0.5 * ((x - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
        log_det = 2.0 * (math.log(2.0) - x - F.softplus(-2.0 * x))  # = log(1 - tanh(x)^2), stable
        return (gauss - log_det).sum(-1)

    def forward(self, obs: torch.Tensor, deterministic: bool = False, generator: torch.Generator | None = None):
        """-> (action (B, A), log_prob (B,), mean_action (B, A)); deterministic: action = mean_action."""
        mean, log_std = self.dist_params(obs)
        if deterministic:
            x = mean
        else:
            eps = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
            x = mean + log_std.exp() * eps  # reparameterised sample
        return torch.tanh(x), self._log_prob(x, mean, log_std), torch.tanh(mean)

    def log_prob(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """log pi(action | obs) for given actions in (-1, 1). (B,)"""
        mean, log_std = self.dist_params(obs)
        x = torch.atanh(action.clamp(-1 + 1e-6, 1 - 1e-6))
        return self._log_prob(x, mean, log_std)


class TwinQ(nn.Module):
    """Two independent Q-networks Q_i(o_w, action input) -> (B,)."""

    def __init__(self, obs_dim: int, act_in_dim: int, hidden: tuple[int, ...] = (256, 256, 256),
                 obs_norm: ObsNorm | None = None, layernorm: bool = False):
        super().__init__()
        self.norm = _norm_or_identity(obs_norm)
        self.q1 = mlp(obs_dim + act_in_dim, hidden, 1, layernorm)
        self.q2 = mlp(obs_dim + act_in_dim, hidden, 1, layernorm)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([self.norm(obs), act], dim=-1)  # (B, obs_dim + act_in_dim)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


class SACAgent:
    """Actor, twin critics and their targets, optimisers, temperature; `update` is one SAC step."""

    def __init__(self, cfg: SACConfig, device: str | torch.device = "cpu", obs_dim: int = OBS_DIM,
                 act_dim: int = ACT_DIM, obs_stats: tuple[np.ndarray, np.ndarray] | None = None):
        algo = cfg.algo  # the learner's settings; the schedule and the reward belong to the training loop
        self.algo, self.device = algo, torch.device(device)
        act_in = act_dim if algo.critic_input == "executed" else 2 * act_dim
        if algo.obs_norm == "base_stats" and obs_stats is None:
            raise ValueError("SACAlgorithm.obs_norm='base_stats' needs obs_stats (see imagination_obs_stats)")
        norm = ObsNorm(*obs_stats) if algo.obs_norm == "base_stats" else None
        with torch.random.fork_rng(devices=[]):  # seeded init that leaves the global RNG alone
            torch.manual_seed(cfg.seed)
            self.actor = ResidualActor(obs_dim, act_dim, algo.hidden_dims, algo.log_std_min, algo.log_std_max,
                                       obs_norm=norm)
            self.critic = TwinQ(obs_dim, act_in, algo.hidden_dims, obs_norm=norm, layernorm=algo.critic_layernorm)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        for m in (self.actor, self.critic, self.critic_target):
            m.to(self.device)
        self.generator = torch.Generator(device=self.device).manual_seed(cfg.seed)
        self.log_alpha = torch.tensor(math.log(algo.alpha), device=self.device, requires_grad=algo.autotune_alpha)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=algo.policy_lr)
        self.q_opt = torch.optim.Adam(self.critic.parameters(), lr=algo.q_lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=algo.alpha_lr) if algo.autotune_alpha else None
        self.num_updates = 0  # gradient updates so far (the critic warm-up counts them)

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp())

    def num_params(self) -> int:
        return sum(p.numel() for m in (self.actor, self.critic) for p in m.parameters())

    def critic_action(self, a_base: torch.Tensor, a_res: torch.Tensor, lam) -> torch.Tensor:
        """The action part of the critic input (see the module docstring)."""
        if self.algo.critic_input == "executed":
            return combine_action(a_base, a_res, lam, self.algo.action_low, self.algo.action_high)  # (B, A)
        if self.algo.critic_input == "base_raw_res":
            return torch.cat([a_base, a_res], -1)  # (B, 2A)
        return torch.cat([a_base, torch.as_tensor(lam, dtype=a_res.dtype, device=a_res.device) * a_res], -1)

    @torch.no_grad()
    def act(self, o_w, deterministic: bool = False) -> np.ndarray:
        """Residual a_res (N, A) in (-1, 1) for o_w (N, 16); deterministic = tanh(mean), for evaluation."""
        obs = torch.as_tensor(np.asarray(o_w, dtype=np.float32), device=self.device)
        a_res, _, _ = self.actor(obs, deterministic=deterministic, generator=self.generator)
        return a_res.cpu().numpy()

    def update(self, b: Batch, lam: float) -> dict[str, float]:
        """One gradient step of critics, actor and temperature, then the Polyak target update."""
        algo, gen = self.algo, self.generator
        alpha = self.log_alpha.detach().exp()

        # Critics: soft Bellman target y = r + gamma (1 - done) [min_j Q'_j(o', a') - alpha log pi(a_res'|o')],
        # a' = a_base' + lam * a_res', a_res' ~ pi(.|o'). Bootstrapping stops on termination only.
        with torch.no_grad():
            next_res, next_logp, _ = self.actor(b.next_obs, generator=gen)  # (B, A), (B,)
            q1_next, q2_next = self.critic_target(b.next_obs, self.critic_action(b.a_base_next, next_res, lam))
            soft_v_next = torch.min(q1_next, q2_next) - alpha * next_logp  # (B,)
            discount = algo.gamma if b.discount is None else b.discount  # gamma^m for an n-step target
            target_q = b.reward + discount * (1.0 - b.terminated) * soft_v_next  # (B,)
        q1, q2 = self.critic(b.obs, self.critic_action(b.a_base, b.a_res, b.lam[:, None]))  # action that ran
        qf1_loss, qf2_loss = F.mse_loss(q1, target_q), F.mse_loss(q2, target_q)
        qf_loss = qf1_loss + qf2_loss
        self.q_opt.zero_grad()
        qf_loss.backward()
        qf_grad = nn.utils.clip_grad_norm_(self.critic.parameters(), algo.grad_clip)
        self.q_opt.step()

        # Actor: minimise E_o[alpha log pi(a_res|o) - min_j Q_j(o, a_base + lam a_res)], reparameterised.
        # During the critic warm-up (`critic_warmup` updates) its loss is computed but no step is taken.
        warming = self.num_updates < algo.critic_warmup
        self.num_updates += 1
        self.critic.requires_grad_(False)  # gradients flow through Q to the action only
        a_res, logp, _ = self.actor(b.obs, generator=gen)
        q1_pi, q2_pi = self.critic(b.obs, self.critic_action(b.a_base, a_res, lam))
        actor_loss = (alpha * logp - torch.min(q1_pi, q2_pi)).mean()
        self.actor_opt.zero_grad()
        actor_grad = torch.zeros(())
        if not warming:
            actor_loss.backward()
            actor_grad = nn.utils.clip_grad_norm_(self.actor.parameters(), algo.grad_clip)
            self.actor_opt.step()
        self.critic.requires_grad_(True)

        # Temperature: minimise E[-alpha (log pi + target_entropy)] (SAC v2, Eq. 18); not while warming up.
        alpha_loss = torch.zeros(())
        if self.alpha_opt is not None and not warming:
            alpha_loss = (-self.log_alpha.exp() * (logp.detach() + algo.target_entropy)).mean()
            self.alpha_opt.zero_grad()
            alpha_loss.backward()
            self.alpha_opt.step()

        # Targets: Polyak averaging, target <- (1 - tau) target + tau online.
        with torch.no_grad():
            for p, p_t in zip(self.critic.parameters(), self.critic_target.parameters()):
                p_t.lerp_(p, algo.tau)

        return {
            "losses/qf1_values": q1.mean().item(), "losses/qf2_values": q2.mean().item(),
            "losses/qf1_loss": qf1_loss.item(), "losses/qf2_loss": qf2_loss.item(),
            "losses/qf_loss": qf_loss.item(), "losses/target_q": target_q.mean().item(),
            "losses/actor_loss": actor_loss.item(), "losses/entropy": -logp.mean().item(),
            "losses/alpha": alpha.item(), "losses/alpha_loss": alpha_loss.item(),
            "losses/qf_grad_norm": qf_grad.item(), "losses/actor_grad_norm": actor_grad.item(),
        }

    def state_dict(self) -> dict:
        """A deep copy of everything an exact resume needs (networks, targets, optimisers, alpha, RNG)."""
        return copy.deepcopy({
            "actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(), "actor_opt": self.actor_opt.state_dict(),
            "q_opt": self.q_opt.state_dict(), "log_alpha": self.log_alpha.detach(),
            "alpha_opt": None if self.alpha_opt is None else self.alpha_opt.state_dict(),
            "generator": self.generator.get_state(), "num_updates": self.num_updates,
        })

    def load_state_dict(self, state: dict) -> None:
        if (state["alpha_opt"] is None) != (self.alpha_opt is None):
            raise ValueError("SACAgent.load_state_dict: autotune_alpha differs between the state and this agent")
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.q_opt.load_state_dict(state["q_opt"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])  # in place: alpha_opt holds this very tensor
        if self.alpha_opt is not None:
            self.alpha_opt.load_state_dict(state["alpha_opt"])
        self.generator.set_state(state["generator"])
        self.num_updates = int(state.get("num_updates", 0))  # older states: before the critic warm-up existed
