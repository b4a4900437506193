"""The batched policy contract with exact values: the chunk executor and base + residual, on scripted policies.

The base here is a stand-in that numbers its chunks (the real SPI base is checked against the residual in
test_residual); the residual actor is the real network.
"""

import numpy as np
import pytest
import torch

from scvla.errors import ScvlaError
from scvla.policies.base import BatchedPolicy, BinaryGripper, ChunkExecutor, Chunks, GripperLatch, PolicyInfo
from scvla.policies.residual import ResidualPolicy
from scvla.rl import ResidualActor
from scvla.rl.sac import combine_action

pytestmark = pytest.mark.unit


class Numbered(BatchedPolicy):
    """Chunk k (over all calls) holds actions 100 k + t / 100 (t = 0..H-1); records each call's env slots."""

    def __init__(self, horizon: int = 16, heads: bool = True):
        self.info = PolicyInfo(chunk_length=horizon)
        self.horizon, self.heads, self.chunks, self.calls = horizon, heads, 0, []

    def reseed(self, seed):
        pass

    def infer_batch(self, obs, envs=None):
        self.calls.append(list(range(len(obs)) if envs is None else envs))
        k = self.chunks + np.arange(len(obs), dtype=np.float32)  # (B,)
        self.chunks += len(obs)
        acts = (100 * k[:, None, None] + np.arange(self.horizon, dtype=np.float32)[None, :, None] / 100
                ) * np.ones((1, 1, 7), np.float32) / 1e4  # (B, H, 7), inside [-1, 1]
        if not self.heads:
            return Chunks(actions=acts)
        return Chunks(actions=acts, progress=(k[:, None] / 100).astype(np.float32),
                      delta_state=np.stack([o["tcp_pose"] for o in obs]).astype(np.float32) / 10)


def _obs(n: int, t: int = 0) -> list[dict]:
    return [dict(tcp_pose=np.full(7, 0.1 * (i + 1) + 0.01 * t, np.float32), gripper=np.ones(1, np.float32),
                 state=np.zeros(3, np.float32)) for i in range(n)]


def test_executor_replans_each_env_when_its_chunk_runs_out():
    base = Numbered()
    ex = ChunkExecutor(base, execute=3, num_envs=2)
    planned, first = [], []
    for t in range(7):
        if t == 1:
            ex.drop(1)  # env 1's episode ended: it re-plans at once, env 0 keeps its period
        step = ex.act(_obs(2, t))
        planned.append(step.planned.tolist())
        first.append(step.actions[:, 0].tolist())
        assert step.progress.shape == (2, 1) and step.delta_state.shape == (2, 7)
    assert planned == [[True, True], [False, True], [False, False], [True, False], [False, True], [False, False],
                       [True, False]]
    assert base.calls == [[0, 1], [1], [0], [1], [0]]  # one batched query per step, only the envs that need one
    e = 1e-4
    assert np.allclose(first, [[0, 100 * e], [0.01 * e, 200 * e], [0.02 * e, 200.01 * e], [300 * e, 200.02 * e],
                               [300.01 * e, 400 * e], [300.02 * e, 400.01 * e], [500 * e, 400.02 * e]])
    assert ex.remaining(0) == 2 and ex.remaining(1) == 0


def test_executor_periods_and_heads():
    with pytest.raises(ValueError):
        ChunkExecutor(Numbered(), execute=0)
    own = Numbered(horizon=1)
    own.info = PolicyInfo(chunk_length=1, execute=5)  # a policy that re-plans itself every 5 steps
    with pytest.raises(ScvlaError, match="re-plans every 5 steps, not 4: evaluate it with --execute 5"):
        ChunkExecutor(own, execute=4)
    ex = ChunkExecutor(own, execute=5)  # 1-action chunks: asked every step
    for _ in range(3):
        ex.act(_obs(1))
    assert own.calls == [[0]] * 3
    plain = ChunkExecutor(Numbered(heads=False), execute=16)
    step = plain.act(_obs(1))
    assert step.progress is None and step.delta_state is None and plain.remaining(0) == 15
    assert Numbered().infer(_obs(1)[0])["actions"].shape == (16, 7)  # openpi's one-observation form


def _actor() -> ResidualActor:
    """A residual far from 0 (a fresh actor's mean is exactly 0)."""
    actor = ResidualActor(hidden=(32, 32))
    with torch.no_grad():
        actor.mean.weight.normal_(0.0, 1.0, generator=torch.Generator().manual_seed(0))
    return actor.eval()


def test_lam_zero_residual_gives_the_base_actions_bit_for_bit():
    actor = _actor()
    res = ResidualPolicy(Numbered(), actor, lam=0.0, execute=4, num_envs=2)
    ref = ChunkExecutor(Numbered(), execute=4, num_envs=2)
    on = ResidualPolicy(Numbered(), actor, lam=0.5, execute=4, num_envs=2)
    for t in range(9):
        obs = _obs(2, t)
        out, want, moved = res.infer_batch(obs), ref.act(obs), on.infer_batch(obs)
        assert out.actions.shape == (2, 1, 7) and out.actions.dtype == want.actions.dtype
        np.testing.assert_array_equal(out.actions[:, 0], want.actions)
        np.testing.assert_array_equal(out.a_base, want.actions)
        assert out.planned.tolist() == want.planned.tolist() == [t % 4 == 0] * 2
        assert np.abs(out.a_res).max() > 0.1 and np.abs(moved.actions[:, 0] - want.actions).max() > 1e-3
        np.testing.assert_array_equal(out.progress, want.progress)  # the imagination of the chunk in force


def test_a_held_residual_is_drawn_where_the_base_plans_and_kept_for_its_chunk():
    actor = _actor()
    gen = torch.Generator().manual_seed(5)
    held = ResidualPolicy(Numbered(), actor, lam=0.5, execute=3, num_envs=2, deterministic=False, generator=gen,
                          hold=True)
    free = ResidualPolicy(Numbered(), actor, lam=0.5, execute=3, num_envs=2, deterministic=False,
                          generator=torch.Generator().manual_seed(5))
    outs = [(held.infer_batch(_obs(2, t)), free.infer_batch(_obs(2, t))) for t in range(6)]
    for t, (h, f) in enumerate(outs):
        assert h.planned.tolist() == [t % 3 == 0] * 2
        chunk_start = outs[t - t % 3][1].a_res  # what the free policy drew at the chunk's first step
        np.testing.assert_array_equal(h.a_res, chunk_start)  # the same stream, kept for the chunk
        np.testing.assert_array_equal(h.actions[:, 0], combine_action(h.a_base, h.a_res, 0.5))
    assert np.abs(outs[0][0].a_res - outs[3][0].a_res).min() > 0  # a new chunk, a new residual


def test_deterministic_and_stochastic_modes():
    actor, obs = _actor(), _obs(2)
    det = [ResidualPolicy(Numbered(), actor, lam=0.1, num_envs=2).infer_batch(obs) for _ in range(2)]
    np.testing.assert_array_equal(det[0].a_res, det[1].a_res)
    with torch.no_grad():
        np.testing.assert_array_equal(det[0].a_res, torch.tanh(actor.dist_params(torch.from_numpy(det[0].o_w))[0]))

    torch_rng = torch.get_rng_state()
    sampled = [ResidualPolicy(Numbered(), actor, lam=0.1, num_envs=2, deterministic=False,
                              generator=torch.Generator().manual_seed(3)).infer_batch(obs) for _ in range(2)]
    np.testing.assert_array_equal(sampled[0].a_res, sampled[1].a_res)  # the given generator alone decides
    assert torch.equal(torch_rng, torch.get_rng_state())  # ... the global stream is not touched
    assert np.abs(sampled[0].a_res - det[0].a_res).min() > 0
    gen = torch.Generator().manual_seed(3)
    pol = ResidualPolicy(Numbered(), actor, lam=0.1, num_envs=2, deterministic=False, generator=gen)
    a, b = pol.infer_batch(obs).a_res, pol.infer_batch(obs).a_res
    assert np.abs(a - b).min() > 0  # the stream moves on from step to step


def test_next_inputs_at_the_end_of_an_episode():
    """Where an episode ended, (o_w', a_base') come from the chunk in force if it has an action left, else from
    a base chunk at the final observation, drawn in the same query as the live envs' new chunks (first)."""
    base = Numbered()
    pol = ResidualPolicy(base, _actor(), lam=0.0, execute=2, num_envs=2)
    pol.plan(_obs(2))
    pol.infer_batch(_obs(2))  # one action of each chunk executed, one left
    final = _obs(2, t=9)
    pol.end_episode(0, final[0])  # env 0 ends with an action left in its chunk
    pol.infer_batch(_obs(2, 1))  # env 0 plans afresh; env 1 executes its last action
    pol.end_episode(1, final[1])  # env 1 ends with its chunk spent
    calls = len(base.calls)
    pol.plan(_obs(2, 2))
    assert base.calls[calls:] == [[1, 1]]  # the final observation of env 1, then env 1's new episode
    o_w, a_base = pol.next_inputs(_obs(2, 2))
    assert a_base[0, 0] == pytest.approx(0.01e-4)  # chunk 0's second action (env 0's old chunk)
    assert a_base[1, 0] == pytest.approx(300e-4)  # chunk 3: the one drawn at env 1's final observation
    np.testing.assert_array_equal(o_w[:, :7], np.stack([final[0]["tcp_pose"], final[1]["tcp_pose"]]))
    np.testing.assert_array_equal(o_w[1, 8:15], final[1]["tcp_pose"] / 10)  # ds_hat of that chunk
    o_w2, a_base2 = pol.next_inputs(_obs(2, 2))  # used once: afterwards the live envs' own inputs
    np.testing.assert_array_equal(o_w2[:, :7], np.stack([o["tcp_pose"] for o in _obs(2, 2)]))
    with pytest.raises(ValueError, match="all its 2 envs"):
        pol.infer_batch(_obs(1))


def test_binary_gripper_snaps_only_the_gripper_and_keeps_the_rest():
    class Fixed(Numbered):
        def infer_batch(self, obs, envs=None):
            c = super().infer_batch(obs, envs)
            c.actions[..., -1] = np.linspace(-0.9, 0.9, c.actions.shape[1])[None]  # a gripper between the modes
            c.actions[0, 3, -1] = 0.0
            return c

    inner, wrapped = Fixed(), BinaryGripper(Fixed())
    raw, got = inner.infer_batch(_obs(2)), wrapped.infer_batch(_obs(2))
    assert set(np.unique(got.actions[..., -1])) == {-1.0, 1.0}
    np.testing.assert_array_equal(got.actions[..., -1], np.where(raw.actions[..., -1] < 0, -1.0, 1.0))
    assert got.actions[0, 3, -1] == 1.0  # 0 counts as open
    np.testing.assert_array_equal(got.actions[..., :-1], raw.actions[..., :-1])
    np.testing.assert_array_equal(got.progress, raw.progress)
    np.testing.assert_array_equal(got.delta_state, raw.delta_state)
    assert wrapped.info == inner.info and wrapped.infer(_obs(1)[0])["actions"].shape == (16, 7)
    # LiftPegUpright's planner closes to -0.6: snapped there, at the midpoint 0.2 of its two commands
    peg = BinaryGripper(Fixed(), closed=-0.6).infer_batch(_obs(2)).actions[..., -1]
    np.testing.assert_array_equal(peg, np.where(raw.actions[..., -1] < 0.2, np.float32(-0.6), 1.0))
    assert set(np.unique(peg)) == {np.float32(-0.6), 1.0} and peg[0, 3] == np.float32(-0.6)  # 0 closes there


def test_gripper_latch_closes_at_once_and_opens_only_after_hold_executed_open_steps():
    """Over chunks: only the executed part of a chunk advances the latch; a reset env starts open again."""
    class Scripted(Numbered):
        def __init__(self, grips):
            super().__init__()
            self.grips = list(grips)  # one (16,) gripper column per call

        def infer_batch(self, obs, envs=None):
            c = super().infer_batch(obs, envs)
            c.actions[..., -1] = np.asarray(self.grips.pop(0), np.float32)[None]
            return c

    open_, close = [0.7] * 16, [-0.6] * 16
    chunk2 = [0.9] * 3 + [-0.2] + [0.8] * 12  # asks to open: 3 steps, a close, then opening to the end
    inner = Scripted([[0.5] * 5 + close[:11], chunk2, open_, open_])
    latch = GripperLatch(inner, execute=8, hold=4)
    ex = ChunkExecutor(latch, execute=8)
    ex.reset()
    got = [float(ex.act(_obs(1)).actions[0, -1]) for _ in range(24)]
    assert got[:5] == [1.0] * 5 and got[5:8] == [-1.0] * 3  # open, then closed the step it was asked to
    # chunk 2: 3 open commands (fewer than hold), a close resets the count; 4 more open commands then open it
    assert got[8:16] == [-1.0] * 3 + [-1.0] + [-1.0] * 3 + [1.0]
    # the unexecuted half of chunk 2 did not count: chunk 3 starts from (open) and stays open
    assert got[16:24] == [1.0] * 8
    # the other dimensions pass through, and a reset env starts open with its count cleared
    np.testing.assert_array_equal(latch.infer_batch(_obs(1)).actions[..., :-1],
                                  Numbered().infer_batch(_obs(4)).actions[3:4, :, :-1])
    latch.reset()
    assert latch.state == {}
    with pytest.raises(ScvlaError, match="hold"):
        GripperLatch(Numbered(), execute=8, hold=0)
    assert GripperLatch(Numbered(), execute=8).hold == 9  # default: more than one chunk's executed part
    peg = GripperLatch(Scripted([[0.5] * 4 + [0.1] * 12]), execute=8, closed=-0.6)  # 0.1 < 0.2: closes, to -0.6
    assert peg.infer_batch(_obs(1)).actions[0, :, -1].tolist() == pytest.approx([1.0] * 4 + [-0.6] * 12)
