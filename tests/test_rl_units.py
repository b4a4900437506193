"""Unit tests of scvla.rl: rewards, eta schedules, lambda schedule, actor, SAC update, replay, config.

Exact values on hand-made inputs; one short SAC learning check on a 7-d bandit. CPU, one thread.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from scvla.rl.replay import MAX_HOLD
from scvla.rl import (ETA_SCHEDULES, OBS_SLICES, TABLE8, Phase, ReplayBuffer, ResidualActor,
                      ResidualSchedule, SACAgent, SACConfig, combine_action, final_reward, get_eta_schedule,
                      guidance_reward, imagination_obs, rotate_to_world, sac_config_for)

pytestmark = pytest.mark.unit

torch.set_num_threads(1)

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])  # wxyz
ROT_Z90 = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])  # 90 degrees about z


def tiny_cfg(**kw) -> SACConfig:
    return sac_config_for("StackCube-v1", "tiny").override(**kw)


def filled_buffer(n: int = 256, seed: int = 0, lam: float = 0.5) -> ReplayBuffer:
    rng = np.random.default_rng(seed)
    rb = ReplayBuffer(n, seed=seed)
    rb.add(rng.normal(size=(n, 16)), rng.uniform(-1, 1, (n, 7)), rng.uniform(-1, 1, (n, 7)), rng.normal(size=n),
           rng.normal(size=(n, 16)), rng.uniform(-1, 1, (n, 7)), (rng.random(n) < 0.1).astype(np.float32), lam=lam)
    return rb


# ----------------------------------------------------------------------------- guidance reward


def test_guidance_reward_hand_made_cases():
    p0 = np.zeros((6, 3))
    ds = np.zeros((6, 7))
    ds[:, :3] = [[0.02, 0, 0], [0.02, 0, 0], [0.02, 0, 0], [0.02, 0, 0], [5e-5, 0, 0], [0, 0.03, 0.04]]
    p1 = np.array([
        [0.005, 0, 0],  # aligned (shorter than the goal: only direction counts) -> 1
        [-0.01, 0, 0],  # opposite -> -1
        [0, 0.01, 0],  # orthogonal -> 0
        [0, 0, 0],  # no motion -> 0
        [0.01, 0, 0],  # tiny predicted goal (5e-5 m < 1e-4 m) -> 0
        [0, 0.04, -0.03],  # (0, .03, .04) . (0, .04, -.03) = 0 -> 0
    ])
    r = guidance_reward(p0, p1, np.tile(IDENTITY, (6, 1)), ds)
    np.testing.assert_allclose(r, [1.0, -1.0, 0.0, 0.0, 0.0, 0.0], atol=1e-12)
    # a 45-degree move: cos = 1/sqrt(2); and the threshold is configurable
    r45 = guidance_reward(np.zeros((1, 3)), [[0.01, 0.01, 0]], [IDENTITY], [[0.02, 0, 0]])
    np.testing.assert_allclose(r45, [1 / math.sqrt(2)], atol=1e-12)
    r_small = guidance_reward(np.zeros((1, 3)), [[5e-5, 0, 0]], [IDENTITY], [[5e-5, 0, 0]], min_norm=1e-5)
    np.testing.assert_allclose(r_small, [1.0], atol=1e-12)


def test_guidance_reward_rotates_the_local_goal_into_the_world():
    np.testing.assert_allclose(rotate_to_world(ROT_Z90, [1.0, 0, 0]), [0, 1.0, 0], atol=1e-12)
    np.testing.assert_allclose(rotate_to_world(ROT_Z90, [0, 1.0, 0]), [-1.0, 0, 0], atol=1e-12)
    # 180 degrees about x: y -> -y, z -> -z; an unnormalised quaternion is normalised
    np.testing.assert_allclose(rotate_to_world([0, 2.0, 0, 0], [0.1, 0.2, 0.3]), [0.1, -0.2, -0.3], atol=1e-12)
    p0 = np.array([[0.1, -0.2, 0.3], [0.1, -0.2, 0.3]])
    p1 = p0 + np.array([[0, 0.01, 0], [0.01, 0, 0]])  # world +y, world +x
    q = np.tile(ROT_Z90, (2, 1))
    ds = np.tile([0.02, 0, 0, 0.1, 0.2, 0.3, 0.4], (2, 1))  # local +x (rotation/gripper entries ignored)
    np.testing.assert_allclose(guidance_reward(p0, p1, q, ds), [1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(guidance_reward(p0, p1, q, ds, local_frame=False), [0.0, 1.0], atol=1e-12)


def test_guidance_geometries_past_the_imagination_horizon():
    """A chunk plans at the origin and imagines +2 cm in x. The base walks +1 cm per step along x. At the goal's
    far side 'step' aims back at the goal (punishing the plan), 'heading' keeps the imagined direction, 'chunk'
    scores the whole move since the plan. Off-line steps, a standing TCP and a bad name are checked too."""
    from scvla.train.residual import Goal, guidance_of

    goal = [Goal(np.zeros(3), np.array([0.02, 0.0, 0.0]))]

    def r(kind, p0, p1):
        return float(guidance_of(kind, np.array([p0], float), np.array([p1], float), goal)[0])

    before, after = ([0.0, 0, 0], [0.01, 0, 0]), ([0.02, 0, 0], [0.03, 0, 0])  # steps 1 and 3 of the walk
    assert [r(k, *before) for k in ("step", "chunk", "heading")] == pytest.approx([1.0, 1.0, 1.0])
    assert [r(k, *after) for k in ("step", "chunk", "heading")] == pytest.approx([0.0, 1.0, 1.0])  # at P_goal
    past = ([0.03, 0, 0], [0.04, 0, 0])
    assert [r(k, *past) for k in ("step", "chunk", "heading")] == pytest.approx([-1.0, 1.0, 1.0])
    # a sideways step from (0.01, 0, 0): 'step' and 'heading' see the step alone, 'chunk' the path since the plan
    side = ([0.01, 0, 0], [0.01, 0.01, 0])
    assert r("step", *side) == pytest.approx(0.0, abs=1e-12) and r("heading", *side) == pytest.approx(0.0, abs=1e-12)
    assert r("chunk", *side) == pytest.approx(1 / math.sqrt(2))
    assert r("heading", [0.01, 0, 0], [0.01, 0, 0]) == 0.0  # no move, no direction
    with pytest.raises(ValueError, match="unknown guidance geometry"):
        guidance_of("goal", np.zeros((1, 3)), np.ones((1, 3)), goal)


# ----------------------------------------------------------------------------- eta and final reward


def test_eta_reference_and_constant_values():
    p = np.array([0.0, 0.49, 0.5, 0.7, 0.9, 1.0])
    np.testing.assert_allclose(get_eta_schedule("reference")(p), [1.0, 1.0, 1.0, 0.6, 0.2, 0.1], atol=1e-12)
    np.testing.assert_array_equal(get_eta_schedule("constant")(p), np.ones(6))
    np.testing.assert_allclose(get_eta_schedule("linear")(p), [1.0, 0.559, 0.55, 0.37, 0.19, 0.1], atol=1e-12)
    with pytest.raises(KeyError, match="Did you mean 'reference'"):
        get_eta_schedule("referance")


def test_eta_schedules_monotone_non_increasing():
    grid = np.linspace(-0.2, 1.2, 1401)
    checked = 0
    for name, eta in ETA_SCHEDULES.items():
        values = eta(grid)
        assert values.shape == grid.shape and np.all(values > 0), name
        if name == "constant":
            continue
        assert np.all(np.diff(values) <= 0), name
        assert values[0] > values[-1], name  # actually decreasing somewhere
        checked += 1
    assert checked >= 1


def test_final_reward_terms():
    kw = dict(w_guide=0.6, time_penalty=1.0)
    t = final_reward([1.0, -0.5], [0.2, 0.7], [0.3, 0.0], eta="reference", **kw)
    np.testing.assert_allclose(t.eta, [1.0, 0.6], atol=1e-12)
    np.testing.assert_allclose(t.guide, [1.0, -0.5])
    np.testing.assert_allclose(t.guide_term, [0.6, -0.18], atol=1e-12)
    np.testing.assert_allclose(t.env, [0.3, 0.0])
    np.testing.assert_allclose(t.penalty, [1.0, 1.0])
    np.testing.assert_allclose(t.total, [-0.1, -1.18], atol=1e-12)
    assert set(t.as_dict()) == {"guide", "eta", "guide_term", "env", "penalty", "total"}
    const = final_reward([1.0, -0.5], [0.2, 0.7], [0.3, 0.0], eta="constant", **kw)
    np.testing.assert_allclose(const.guide_term, [0.6, -0.3], atol=1e-12)
    off = final_reward(None, [0.2, 0.7], [0.3, 0.0], use_guidance=False, w_guide=0.6, time_penalty=0.5)
    np.testing.assert_array_equal(off.guide_term, [0.0, 0.0])
    np.testing.assert_allclose(off.total, [-0.2, -0.5], atol=1e-12)
    with pytest.raises(ValueError, match="r_guide"):
        final_reward(None, [0.2], [0.0])


# ----------------------------------------------------------------------------- lambda schedule


def test_residual_schedule_phase_boundaries():
    s = ResidualSchedule(learning_starts=100, exploration_steps=50, train_scale=0.01, eval_scale=0.005)
    cases = [  # step, phase, lambda
        (0, Phase.WARMUP, 0.0), (99, Phase.WARMUP, 0.0),
        (100, Phase.INJECTION, 0.0), (125, Phase.INJECTION, 0.005), (149, Phase.INJECTION, 0.01 * 49 / 50),
        (150, Phase.MAIN, 0.01), (10**7, Phase.MAIN, 0.01),
    ]
    for step, phase, lam in cases:
        assert s.phase(step) is phase, step
        assert s.lam(step) == pytest.approx(lam, abs=1e-15), step
    assert not s.updates_allowed(99) and s.updates_allowed(100)
    assert s.lam_eval() == 0.005  # separate from the training scale, at every step
    jump = ResidualSchedule(learning_starts=10, exploration_steps=0, train_scale=0.1, eval_scale=0.03)
    assert jump.phase(9) is Phase.WARMUP and jump.lam(9) == 0.0
    assert jump.phase(10) is Phase.MAIN and jump.lam(10) == 0.1
    paper = ResidualSchedule.from_config(sac_config_for("PegInsertionSide-v1").schedule)
    assert (paper.learning_starts, paper.exploration_steps, paper.train_scale, paper.eval_scale) == (
        60_000, 200_000, 0.1, 0.03)
    with pytest.raises(ValueError, match="exploration_steps"):
        ResidualSchedule(learning_starts=10, exploration_steps=-1, train_scale=0.1, eval_scale=0.03)


# ----------------------------------------------------------------------------- actions and observations


def test_combine_action_lam_zero_is_bitwise_base_and_clips():
    a_base = np.array([[-1.0, 1.0, -0.0, 0.0, 0.3, -0.7, 1e-8]], dtype=np.float32)
    a_res = np.array([[0.5, -0.5, 0.9, -0.9, np.nan, 1.0, -1.0]], dtype=np.float32)
    out = combine_action(a_base, a_res, 0.0)
    assert out.dtype == np.float32 and out.tobytes() == a_base.tobytes()
    out_t = combine_action(torch.from_numpy(a_base), torch.from_numpy(a_res), 0.0)
    assert out_t.numpy().tobytes() == a_base.tobytes()
    # clipping at the bounds, and plain arithmetic inside them
    a_base = np.array([[0.995, -1.0, 0.5]], dtype=np.float32)
    a_res = np.array([[1.0, -0.5, -1.0]], dtype=np.float32)
    np.testing.assert_allclose(combine_action(a_base, a_res, 0.01), [[1.0, -1.0, 0.49]], atol=1e-7)
    np.testing.assert_allclose(combine_action(a_base, a_res, 1.0, low=-0.8, high=0.8), [[0.8, -0.8, -0.5]])


def test_imagination_obs_order():
    n = 2
    tcp = np.tile(np.arange(7.0), (n, 1))  # 0..6
    ds = np.tile(np.arange(10.0, 17.0), (n, 1))  # 10..16
    o = imagination_obs(tcp, np.full(n, 7.0), ds, np.full((n, 1), 99.0))
    assert o.shape == (n, 16) and o.dtype == np.float32
    np.testing.assert_array_equal(o[0], [0, 1, 2, 3, 4, 5, 6, 7, 10, 11, 12, 13, 14, 15, 16, 99])
    np.testing.assert_array_equal(o[:, OBS_SLICES["p_hat"]], [[99.0], [99.0]])
    with pytest.raises(ValueError, match="ds_hat"):
        imagination_obs(tcp, np.zeros(n), ds[:, :3], np.zeros(n))


# ----------------------------------------------------------------------------- actor


def test_actor_initial_mean_residual_is_zero():
    agent = SACAgent(sac_config_for("StackCube-v1", "paper"))  # the real 3x256 actor
    obs = torch.randn(64, 16) * 5
    _, _, mean_action = agent.actor(obs)
    assert torch.equal(mean_action, torch.zeros(64, 7))
    assert np.array_equal(agent.act(obs.numpy(), deterministic=True), np.zeros((64, 7), np.float32))
    a, logp, _ = agent.actor(obs, generator=torch.Generator().manual_seed(0))
    assert a.abs().max() < 1 and torch.isfinite(logp).all() and a.std() > 0.1  # stochastic mode explores


def _set_actor(actor: ResidualActor, mean: float, log_std: float):
    with torch.no_grad():
        actor.log_std.weight.zero_()
        actor.log_std.bias.fill_(log_std)
        actor.mean.bias.fill_(mean)  # mean weights are zero: the distribution does not depend on obs


def test_tanh_gaussian_log_prob_analytic_and_monte_carlo():
    torch.manual_seed(0)
    actor = ResidualActor(16, 7, (32, 32))
    mu, log_std = 0.3, -1.0
    _set_actor(actor, mu, log_std)
    obs = torch.randn(4000, 16)
    with torch.no_grad():
        a, logp, mean_action = actor(obs, generator=torch.Generator().manual_seed(1))
        logp_given = actor.log_prob(obs, a)
    # analytic: p_Y(y) = N(atanh y; mu, sigma) / (1 - y^2), independent dims
    y = a.double().numpy()
    x = np.arctanh(y)
    sigma = math.exp(log_std)
    ref = (-0.5 * ((x - mu) / sigma) ** 2 - log_std - 0.5 * math.log(2 * math.pi) - np.log1p(-y**2)).sum(-1)
    np.testing.assert_allclose(logp.double().numpy(), ref, atol=2e-3)
    np.testing.assert_allclose(logp_given.numpy(), logp.numpy(), atol=2e-3)
    assert torch.allclose(mean_action, torch.full_like(mean_action, math.tanh(mu)))
    # the density integrates to 1, and the sample mean matches its first moment (1-d actor)
    actor1 = ResidualActor(16, 1, (8,))
    _set_actor(actor1, mu, log_std)
    grid = torch.linspace(-0.999999, 0.999999, 200_001, dtype=torch.float64)[:, None]
    with torch.no_grad():
        dens = actor1.double().log_prob(torch.zeros(len(grid), 16, dtype=torch.float64), grid).exp().numpy()
    g = grid[:, 0].numpy()
    assert np.trapz(dens, g) == pytest.approx(1.0, abs=1e-4)
    with torch.no_grad():
        mc_mean = actor1.float()(torch.zeros(20_000, 16), generator=torch.Generator().manual_seed(2))[0].mean().item()
    assert mc_mean == pytest.approx(np.trapz(g * dens, g), abs=0.01)


# ----------------------------------------------------------------------------- SAC update


def test_sac_learns_a_one_step_bandit():
    target = np.array([0.5, -0.3, 0.2, 0.0, -0.6, 0.4, 0.1], np.float32)
    cfg = tiny_cfg(hidden_dims=(64, 64), batch_size=128, learning_starts=128, q_lr=3e-3, policy_lr=1e-3,
                   alpha_lr=1e-2)
    agent, rb = SACAgent(cfg), ReplayBuffer(1024, seed=0)
    n_env = 32
    obs = np.tile(np.random.default_rng(0).normal(size=(1, 16)).astype(np.float32), (n_env, 1))
    zero = np.zeros((n_env, 7), np.float32)

    def collect():  # a_base = 0, lam = 1: the executed action is the residual itself; every step terminates
        a_res = agent.act(obs)
        a_exec = combine_action(zero, a_res, 1.0)
        rb.add(obs, zero, a_res, -((a_exec - target) ** 2).sum(1), obs, zero, np.ones(n_env), lam=1.0)

    start_err = np.linalg.norm(agent.act(obs[:1], deterministic=True)[0] - target)
    assert start_err == pytest.approx(np.linalg.norm(target), abs=1e-6)  # starts at a_res = 0
    while len(rb) < 4 * cfg.algo.batch_size:
        collect()
    for _ in range(300):
        collect()
        for _ in range(2):
            metrics = agent.update(rb.sample(cfg.algo.batch_size), 1.0)
    err = np.linalg.norm(agent.act(obs[:1], deterministic=True)[0] - target)
    assert err < 0.25 < start_err - 0.5, (start_err, err)
    assert all(math.isfinite(v) for v in metrics.values())
    assert -1.0 < metrics["losses/qf1_values"] <= 0.1  # Q = reward = -||a - target||^2 near the optimum
    assert metrics["losses/alpha"] < cfg.algo.alpha  # entropy above target -7 -> alpha was tuned down


def test_target_bootstraps_on_termination_only_and_uses_next_base_action():
    agent = SACAgent(tiny_cfg(autotune_alpha=False))
    snap = agent.state_dict()
    b = filled_buffer(64).sample(64)
    done = dataclasses.replace(b, terminated=torch.ones(64))
    assert agent.update(done, 0.01)["losses/target_q"] == pytest.approx(b.reward.mean().item(), abs=1e-6)
    results = []
    for batch in (dataclasses.replace(b, terminated=torch.zeros(64)),
                  dataclasses.replace(b, terminated=torch.zeros(64), a_base_next=-b.a_base_next),
                  dataclasses.replace(b, terminated=torch.zeros(64))):
        agent.load_state_dict(snap)
        results.append(agent.update(batch, 0.5)["losses/target_q"])
    assert results[0] != pytest.approx(b.reward.mean().item(), abs=1e-3)  # bootstrapped (truncation is not an end)
    assert results[1] != results[0]  # the next executed action uses a_base_next
    assert results[2] == results[0]  # and the same state gives the same target
    # the critic scores the action that ran: rebuilt with the lambda stored with each transition
    agent.load_state_dict(snap)
    with torch.no_grad():
        q_ran = agent.critic(b.obs, combine_action(b.a_base, b.a_res, b.lam[:, None]))[0].mean().item()
        q_now = agent.critic(b.obs, combine_action(b.a_base, b.a_res, 0.01))[0].mean().item()
    assert agent.update(b, 0.01)["losses/qf1_values"] == pytest.approx(q_ran, abs=1e-6)
    assert q_ran != pytest.approx(q_now, abs=1e-4)


def test_update_matches_the_soft_bellman_target_and_polyak_step():
    cfg = tiny_cfg(autotune_alpha=False, alpha=0.3, gamma=0.9, tau=0.25)
    agent = SACAgent(cfg)
    b = filled_buffer(64).sample(64)
    lam = 0.5
    g = torch.Generator().manual_seed(0)
    g.set_state(agent.generator.get_state())  # the noise the update will draw for a_res'
    old_target = [p.clone() for p in agent.critic_target.parameters()]
    with torch.no_grad():
        next_res, next_logp, _ = agent.actor(b.next_obs, generator=g)
        q1, q2 = agent.critic_target(b.next_obs, combine_action(b.a_base_next, next_res, lam))
        y = b.reward + 0.9 * (1 - b.terminated) * (torch.min(q1, q2) - 0.3 * next_logp)
    metrics = agent.update(b, lam)
    assert metrics["losses/target_q"] == pytest.approx(y.mean().item(), abs=1e-6)
    assert metrics["losses/alpha"] == pytest.approx(0.3) and metrics["losses/alpha_loss"] == 0.0
    for p_old, p, p_t in zip(old_target, agent.critic.parameters(), agent.critic_target.parameters()):
        torch.testing.assert_close(p_t, 0.75 * p_old + 0.25 * p, rtol=0, atol=1e-7)


@pytest.mark.parametrize("critic_input,autotune", [("executed", True), ("base_res", False)])
def test_agent_state_dict_gives_an_exact_resume(critic_input, autotune):
    cfg = tiny_cfg(critic_input=critic_input, autotune_alpha=autotune)
    rb = filled_buffer(256)
    a = SACAgent(cfg)
    for _ in range(3):
        a.update(rb.sample(cfg.algo.batch_size), 0.005)
    agent_state, buffer_state = a.state_dict(), rb.state_dict()
    ref = [a.update(rb.sample(cfg.algo.batch_size), 0.01) for _ in range(3)]
    ref_act = a.act(np.ones((2, 16)))

    b = SACAgent(dataclasses.replace(cfg, seed=1))  # different init and RNG, then overwritten
    rb2 = ReplayBuffer(256, seed=1)
    fresh = b.update(filled_buffer(256).sample(cfg.algo.batch_size), 0.01)
    assert fresh != ref[0]  # the comparison below can fail
    b.load_state_dict(agent_state)
    rb2.load_state_dict(buffer_state)
    assert [b.update(rb2.sample(cfg.algo.batch_size), 0.01) for _ in range(3)] == ref
    np.testing.assert_array_equal(b.act(np.ones((2, 16))), ref_act)
    for m1, m2 in ((a.actor, b.actor), (a.critic, b.critic), (a.critic_target, b.critic_target)):
        for p1, p2 in zip(m1.state_dict().values(), m2.state_dict().values()):
            assert torch.equal(p1, p2)
    assert a.alpha == b.alpha


def test_layernorm_critics_and_critic_warmup():
    """Beyond-the-paper options: LayerNorm in the critics only; the warm-up's updates leave the actor and alpha
    as they were, its counter survives a resume, and the update after it moves the actor."""
    plain, normed = SACAgent(tiny_cfg()), SACAgent(tiny_cfg(critic_layernorm=True))
    assert not any(isinstance(m, torch.nn.LayerNorm) for m in plain.critic.modules())
    assert sum(isinstance(m, torch.nn.LayerNorm) for m in normed.critic.q1) == len(tiny_cfg().algo.hidden_dims)
    assert not any(isinstance(m, torch.nn.LayerNorm) for m in normed.actor.modules())
    cfg = tiny_cfg(critic_warmup=2)
    agent, rb = SACAgent(cfg), filled_buffer(256)
    actor0 = [p.clone() for p in agent.actor.parameters()]
    critic0 = [p.clone() for p in agent.critic.parameters()]
    alpha0 = agent.alpha
    for _ in range(2):
        metrics = agent.update(rb.sample(cfg.algo.batch_size), 0.01)
    assert all(torch.equal(a, b) for a, b in zip(actor0, agent.actor.parameters())) and agent.alpha == alpha0
    assert not all(torch.equal(a, b) for a, b in zip(critic0, agent.critic.parameters()))
    assert metrics["losses/actor_grad_norm"] == 0.0
    resumed = SACAgent(cfg)
    resumed.load_state_dict(agent.state_dict())
    assert resumed.num_updates == 2
    resumed.update(rb.sample(cfg.algo.batch_size), 0.01)
    assert not all(torch.equal(a, b) for a, b in zip(actor0, resumed.actor.parameters()))
    with pytest.raises(ValueError, match="critic_warmup"):
        tiny_cfg(critic_warmup=-1)


# ----------------------------------------------------------------------------- replay buffer


def test_n_step_targets_by_hand():
    """Two envs (stride 2). Env 0: rewards 1, 2, 4 then terminated; env 1: rewards 10, 20, then truncated, then a
    new episode with 30. 3-step targets: sums cut at episode ends, bootstrap from the window's last row."""
    rb = ReplayBuffer(16, obs_dim=1, act_dim=1, seed=0)
    rows = [  # (reward, terminated, ended) for env 0, env 1
        ((1, 0, 0), (10, 0, 0)), ((2, 0, 0), (20, 0, 1)), ((4, 1, 1), (30, 0, 0))]
    for t, pair in enumerate(rows):
        r, term, end = (np.array(v, dtype=np.float32) for v in zip(*pair))
        obs = np.array([[t], [100 + t]], dtype=np.float32)
        rb.add(obs, np.zeros((2, 1)), np.zeros((2, 1)), r, obs + 0.5, np.zeros((2, 1)), term, lam=0.01, ended=end)
    g = 0.5
    b = rb.n_step_batch(np.array([0, 1, 2, 3, 5]), 3, g)
    # env 0, t=0: 1 + .5*2 + .25*4, terminated at the last row -> no bootstrap; discount .5^3
    # env 1, t=0: 10 + .5*20, truncated at t=1 -> bootstrap from row 3's next_obs (101.5) with .5^2
    # env 0, t=1: 2 + .5*4 (terminated); env 1, t=1: 20 (truncated, one step); env 1, t=2: 30 (the newest row)
    np.testing.assert_allclose(b.reward.numpy(), [3.0, 20.0, 4.0, 20.0, 30.0])
    np.testing.assert_allclose(b.discount.numpy(), [g ** 3, g ** 2, g ** 2, g, g])
    np.testing.assert_allclose(b.next_obs[:, 0].numpy(), [2.5, 101.5, 2.5, 101.5, 102.5])
    np.testing.assert_allclose(b.terminated.numpy(), [1, 0, 1, 0, 0])
    np.testing.assert_allclose(b.obs[:, 0].numpy(), [0, 100, 1, 101, 102])  # Q's input stays row t's
    one = rb.n_step_batch(np.array([0, 1]), 1, g)  # n = 1 is the one-step transition
    np.testing.assert_allclose(one.reward.numpy(), [1, 10]) and np.testing.assert_allclose(one.discount.numpy(), [g, g])
    # a resume restarts the envs: the newest row of each env becomes an episode end
    rb.end_episodes_in_flight()
    assert rb.n_step_batch(np.array([4]), 3, g).reward.item() == 4.0
    rb.add(np.zeros((3, 1)), np.zeros((3, 1)), np.zeros((3, 1)), 0.0, np.zeros((3, 1)), np.zeros((3, 1)), 0.0,
           lam=0.0)  # three at once after two at a time: which row follows which is lost
    with pytest.raises(ValueError, match="the same number"):
        rb.n_step_batch(np.array([0]), 3, g)


def test_decision_targets_span_the_held_chunk_by_hand():
    """A residual held per chunk: env 0 decides at t=0 and t=3 (chunks of 3); env 1 at t=0, and its episode is
    truncated at t=1, a new one decides at t=2. Each decision's target sums its chunk and bootstraps at the row
    before the next decision (whose next_obs is the next decision's o_w); held rows are never sampled."""
    rb = ReplayBuffer(16, obs_dim=1, act_dim=1, seed=0)
    rows = [  # (reward, ended, decision) for env 0, env 1
        ((1, 0, 1), (10, 0, 1)), ((2, 0, 0), (20, 1, 0)), ((4, 0, 0), (30, 0, 1)), ((8, 0, 1), (40, 0, 0))]
    for t, pair in enumerate(rows):
        r, end, dec = (np.array(v, dtype=np.float32) for v in zip(*pair))
        obs = np.array([[t], [100 + t]], dtype=np.float32)
        rb.add(obs, np.zeros((2, 1)), np.zeros((2, 1)), r, obs + 0.5, np.zeros((2, 1)), np.zeros(2), lam=0.01,
               ended=end, decision=dec)
    g = 0.5
    b = rb.n_step_batch(np.array([0, 1, 5, 6]), MAX_HOLD, g, until_decision=True)
    # env 0, t=0: 1 + .5*2 + .25*4, bootstrap at row 4 (t=2)'s next_obs 2.5 = o_w at its next decision, .5^3
    # env 1, t=0: 10 + .5*20, its episode ended at t=1: bootstrap there (101.5), .5^2
    # env 1, t=2: 30 + .5*40 (the newest row cuts the window); env 0, t=3: 8 (the newest row)
    np.testing.assert_allclose(b.reward.numpy(), [3.0, 20.0, 50.0, 8.0])
    np.testing.assert_allclose(b.discount.numpy(), [g ** 3, g ** 2, g ** 2, g])
    np.testing.assert_allclose(b.next_obs[:, 0].numpy(), [2.5, 101.5, 103.5, 3.5])
    sampled = rb.sample_decisions(64, g)
    assert set(sampled.obs[:, 0].tolist()) == {0.0, 100.0, 102.0, 3.0}  # decision rows only
    # a buffer saved before decisions were recorded: every row was one
    state = rb.state_dict()
    del state["decision"]
    old = ReplayBuffer(16, obs_dim=1, act_dim=1, seed=0)
    old.load_state_dict(state)
    assert old._data["decision"][: old.size].tolist() == [1.0] * 8
    with pytest.raises(ValueError, match="residual_hold"):
        tiny_cfg(residual_hold=True, n_step=3)


def test_n_step_one_samples_exactly_as_before_and_the_update_uses_its_discount():
    rb = filled_buffer(64)
    a, b = copy.deepcopy(rb), copy.deepcopy(rb)
    one, nstep = a.sample(32), b.sample(32, n_step=1, gamma=0.9)
    assert one.discount is None and all(torch.equal(getattr(one, k), getattr(nstep, k)) for k in
                                        ("obs", "a_base", "a_res", "lam", "reward", "next_obs", "terminated"))
    # the learner's target with a per-sample discount equal to gamma is the one-step target
    cfg = tiny_cfg(autotune_alpha=False)
    x, y = SACAgent(cfg), SACAgent(cfg)
    batch = rb.sample(64)
    mx = x.update(batch, 0.5)
    my = y.update(dataclasses.replace(batch, discount=torch.full((64,), cfg.algo.gamma)), 0.5)
    assert mx["losses/target_q"] == pytest.approx(my["losses/target_q"], abs=1e-6)
    with pytest.raises(ValueError, match="n_step"):
        tiny_cfg(n_step=0)


def test_replay_buffer_wraps_and_round_trips():
    rb = ReplayBuffer(5, obs_dim=16, act_dim=7, seed=3)

    def add(ids):
        ids = np.asarray(ids, dtype=np.float32)
        n = len(ids)
        rb.add(np.repeat(ids[:, None], 16, 1), np.zeros((n, 7)), np.zeros((n, 7)), ids, np.zeros((n, 16)),
               np.zeros((n, 7)), np.zeros(n), lam=0.01)

    add([0, 1, 2])
    assert (len(rb), rb.ptr) == (3, 3)
    add([3, 4, 5])  # rows 3, 4, then wraps to row 0
    assert (len(rb), rb.ptr) == (5, 1)
    np.testing.assert_array_equal(rb._data["reward"], [5, 1, 2, 3, 4])
    np.testing.assert_array_equal(rb._data["obs"][:, 0], [5, 1, 2, 3, 4])
    np.testing.assert_allclose(rb._data["lam"], 0.01)
    add([6, 7, 8, 9, 10])  # a full lap
    np.testing.assert_array_equal(rb._data["reward"], [10, 6, 7, 8, 9])

    batch = rb.sample(8)
    assert batch.obs.shape == (8, 16) and batch.next_obs.shape == (8, 16)
    assert batch.a_base.shape == batch.a_res.shape == batch.a_base_next.shape == (8, 7)
    assert batch.reward.shape == batch.terminated.shape == batch.lam.shape == (8,)
    assert batch.obs.dtype == torch.float32
    assert torch.equal(batch.obs[:, 0], batch.reward)  # rows stay together

    state = rb.state_dict()
    copy = ReplayBuffer(5, seed=99)
    copy.load_state_dict(state)
    for k in rb._data:
        np.testing.assert_array_equal(copy._data[k], rb._data[k])
    assert (copy.ptr, len(copy)) == (rb.ptr, len(rb))
    assert torch.equal(copy.sample(16).reward, rb.sample(16).reward)  # the sampler state travels too
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(6).load_state_dict(state)
    with pytest.raises(ValueError, match="exceed"):
        add(np.arange(6))


# ----------------------------------------------------------------------------- config


def test_config_budgets_and_validation():
    for task, (total, starts, explore, train, ev) in TABLE8.items():
        cfg = sac_config_for(task)
        run, algo = cfg.schedule, cfg.algo
        assert (run.total_steps, run.learning_starts, run.exploration_steps) == (total, starts, explore)
        assert (run.residual_scale_train, run.residual_scale_eval, run.buffer_size) == (train, ev, total)
        assert (algo.gamma, algo.tau, algo.batch_size, algo.policy_lr, algo.q_lr) == (0.97, 0.01, 1024, 1e-4, 1e-4)
        assert (algo.grad_clip, algo.utd, algo.training_freq, cfg.reward.w_guide, cfg.seed) == (50.0, 0.5, 64, 0.6, 0)
        assert algo.autotune_alpha and algo.alpha == 0.2 and algo.target_entropy == -7.0
        assert algo.updates_per_train == 32 and algo.hidden_dims == (256, 256, 256)
        cpu = sac_config_for(task, "cpu")
        assert cpu.algo.batch_size == 256 and cpu.schedule.total_steps <= 48_000
        assert cpu.schedule.learning_starts >= cpu.algo.batch_size
        assert cpu.schedule.exploration_steps / cpu.schedule.total_steps == pytest.approx(explore / total, abs=1e-3)
        tiny = sac_config_for(task, "tiny")
        # reaches gradient updates
        assert tiny.schedule.learning_starts + tiny.algo.training_freq <= tiny.schedule.total_steps <= 1000
    assert sac_config_for("PlaceSphere-v1", "cpu").schedule.learning_starts == 640
    with pytest.raises(ValueError, match=r"SACAlgorithm\.gamma.*1\.5"):
        tiny_cfg(gamma=1.5)
    with pytest.raises(ValueError, match=r"SACAlgorithm\.critic_input.*'q'"):
        tiny_cfg(critic_input="q")
    with pytest.raises(ValueError, match=r"SACSchedule\.learning_starts.*batch_size"):
        tiny_cfg(learning_starts=8)
    with pytest.raises(ValueError, match=r"SACReward\.eta_schedule"):
        tiny_cfg(eta_schedule="cosine")
    with pytest.raises(TypeError):
        tiny_cfg(gama=0.9)  # a misspelt field fails, as with dataclasses.replace
    with pytest.raises(KeyError, match="Did you mean 'StackCube-v1'"):
        sac_config_for("StackCube")
    with pytest.raises(KeyError, match="Did you mean 'cpu'"):
        sac_config_for("StackCube-v1", "cpuu")


# The "sac" record of a checkpoint written before SACConfig was split in parts (runs/dev, StackCube, cpu budget).
OLD_RECORD = {
    "task": "StackCube-v1", "total_steps": 40000, "learning_starts": 2400, "exploration_steps": 8000,
    "residual_scale_train": 0.01, "residual_scale_eval": 0.005, "buffer_size": 40000, "seed": 0, "gamma": 0.97,
    "tau": 0.01, "batch_size": 256, "policy_lr": 0.0001, "q_lr": 0.0001, "alpha_lr": 0.0001, "autotune_alpha": True,
    "alpha": 0.2, "target_entropy": -7.0, "grad_clip": 50.0, "utd": 0.5, "training_freq": 64,
    "hidden_dims": [256, 256, 256], "log_std_min": -5.0, "log_std_max": 2.0, "critic_input": "executed",
    "obs_norm": "base_stats", "action_low": -1.0, "action_high": 1.0, "w_guide": 0.6, "time_penalty": 1.0,
    "eta_schedule": "reference", "use_guidance": True, "guide_min_norm": 0.0001, "guide_local_frame": True,
}


def test_config_parts_keep_the_flat_checkpoint_record():
    """Schedule, algorithm and reward write and read the one flat record checkpoints have always held."""
    old = SACConfig.from_record(OLD_RECORD)
    assert (old.schedule.total_steps, old.algo.obs_norm, old.reward.w_guide) == (40000, "base_stats", 0.6)
    assert old.algo.hidden_dims == (256, 256, 256)
    since = ("critic_layernorm", "critic_warmup", "n_step", "residual_hold")  # added after that record, at defaults
    now = old.to_record()
    assert {k: v for k, v in now.items() if k not in since} == OLD_RECORD  # same values ...
    assert [k for k in now if k not in since] == list(OLD_RECORD)  # ... same order
    assert (now["critic_layernorm"], now["critic_warmup"], now["n_step"], now["residual_hold"]) == (False, 0, 1, False)
    # what `train-residual --budget cpu --obs-norm base_stats` builds today is that same record
    assert sac_config_for("StackCube-v1", "cpu").override(obs_norm="base_stats").to_record() == now
    cfg = tiny_cfg(seed=3, eta_schedule="constant", critic_input="base_res", total_steps=960)
    assert SACConfig.from_record(json.loads(json.dumps(cfg.to_record()))) == cfg  # through config.json
    older = {k: v for k, v in OLD_RECORD.items() if k not in ("critic_input", "obs_norm")}  # before those options
    assert SACConfig.from_record(older).algo == dataclasses.replace(old.algo, obs_norm="none")
    with pytest.raises(KeyError, match="gama"):
        SACConfig.from_record(dict(OLD_RECORD, gama=0.9))


def test_run_logs_of_a_fresh_run_drop_what_a_run_killed_before_its_first_checkpoint_left(tmp_path):
    """A fresh Stage II run starts its CSVs and TensorBoard empty; a resumed one keeps rows up to its step."""
    from scvla.runfolder.runlog import RunLog

    run = tmp_path / "run"
    (run / "tb").mkdir(parents=True)
    (run / "tb" / "events.out.tfevents.stale").write_bytes(b"x")
    stale = "env_step,episode\n252,1\n278,2\n"
    for name in ("episodes.csv", "eval.csv", "diagnostics.csv"):
        (run / name).write_text(stale)
    log = RunLog(run, 0, resumed=False)
    log.close()
    import csv

    for name in ("episodes.csv", "eval.csv", "diagnostics.csv"):
        assert list(csv.DictReader(open(run / name))) == [], name
    assert not (run / "tb" / "events.out.tfevents.stale").exists()
    (run / "episodes.csv").write_text("env_step,episode\n252,1\n278,2\n")
    log = RunLog(run, 260, resumed=True)
    log.close()
    assert [r["env_step"] for r in csv.DictReader(open(run / "episodes.csv"))] == ["252"]


def test_a_run_recorded_before_an_option_existed_resumes_as_the_same_config():
    """Resume compares configs with the options a run predates at their defaults: adding an option never strands
    a run in progress as 'another config', while setting it to something else still does."""
    from pathlib import Path

    from scvla.train.residual import TrainResidualConfig, _comparable

    def record(**kw):
        cfg = TrainResidualConfig(base=Path("runs/base/x/checkpoint"), task="StackCube-v1", **kw)
        sac = cfg.sac_config(action_std=[0.1] * 7).to_record()
        return dict(cfg=json.loads(json.dumps(dataclasses.asdict(cfg), default=str)), sac=sac, base_step=1)

    new = ("critic_layernorm", "critic_warmup", "n_step")
    now = record()
    older = dict(now, cfg={k: v for k, v in now["cfg"].items() if k not in new},
                 sac={k: v for k, v in now["sac"].items() if k not in new})
    assert _comparable(older) == _comparable(now)
    assert _comparable(older) != _comparable(record(critic_warmup=100))
    assert _comparable(older) != _comparable(record(critic_layernorm=True))
    assert _comparable(older) != _comparable(record(n_step=5))
    # an option renamed since (the rule `--residual-scale` is `--residual-scale-rule`): read under its new name
    def as_recorded_before(rec):
        return dict(rec, cfg={("residual_scale" if k == "residual_scale_rule" else k): v for k, v in rec["cfg"].items()})

    spread = record(residual_scale_rule="spread")
    assert _comparable(as_recorded_before(now)) == _comparable(now)
    assert _comparable(as_recorded_before(spread)) == _comparable(spread) != _comparable(now)
