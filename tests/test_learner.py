"""The async SAC learner (`scvla.rl.learner`): its process computes exactly what the loop would, round for round."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from scvla.rl import ReplayBuffer, SACAgent, sac_config_for
from scvla.rl.config import ACT_DIM, OBS_DIM
from scvla.rl.learner import AsyncLearner, to_numpy, to_torch, train_round

pytestmark = pytest.mark.unit


def _rows(rng: np.random.Generator, n: int = 2) -> dict:
    return dict(obs=rng.standard_normal((n, OBS_DIM)), a_base=rng.uniform(-1, 1, (n, ACT_DIM)),
                a_res=rng.uniform(-1, 1, (n, ACT_DIM)), reward=rng.standard_normal(n),
                next_obs=rng.standard_normal((n, OBS_DIM)), a_base_next=rng.uniform(-1, 1, (n, ACT_DIM)),
                terminated=(rng.random(n) < 0.05).astype(np.float32), lam=np.full(n, 0.01),
                ended=(rng.random(n) < 0.05).astype(np.float32), decision=np.ones(n, np.float32))


def test_the_learner_process_gives_the_rounds_the_loop_would_run():
    sac = sac_config_for("PlaceSphere-v1", "tiny").override(n_step=3)
    torch.set_num_threads(1)
    here, rb = SACAgent(sac), ReplayBuffer(400, seed=sac.seed)
    rng = np.random.default_rng(0)
    learner = AsyncLearner(sac, None, rb.capacity, here.state_dict(), rb.state_dict())
    try:
        for period in range(3):  # three training periods: store rows, then one round each
            for _ in range(sac.algo.training_freq // 2):
                row = _rows(rng)
                rb.add(**row)
                learner.add(**row)
            lam = 0.004 * (period + 1)
            learner.submit([(period, lam)])
            want = train_round(here, rb, sac.algo, lam)  # the same round, here, while the learner runs it there
            result = learner.wait()
            assert [s for s, _ in result.rounds] == [period]
            assert result.rounds[0][1] == want  # every loss, Q value and gradient norm, update for update
            for k, v in here.actor.state_dict().items():
                assert torch.equal(result.actor[k], v), k
        agent, sampler = learner.state()
        assert sampler == rb.rng.bit_generator.state
        for k, v in here.critic.state_dict().items():
            assert torch.equal(agent["critic"][k], v), k
        assert agent["num_updates"] == here.num_updates == 3 * sac.algo.updates_per_train
    finally:
        learner.close()
    assert not learner.proc.is_alive()


def test_a_failing_learner_is_one_error_in_the_loop():
    sac = sac_config_for("PlaceSphere-v1", "tiny")
    rb = ReplayBuffer(64, seed=0)
    learner = AsyncLearner(sac, None, rb.capacity, SACAgent(sac).state_dict(), rb.state_dict())
    try:
        learner.submit([(0, 0.01)])  # a round on an empty buffer
        with pytest.raises(RuntimeError, match="(?s)learner process failed.*buffer is empty"):
            learner.wait()
    finally:
        learner.close()


def test_states_cross_the_pipe_as_numpy_and_back():
    state = {"a": torch.arange(3.0), "b": [torch.ones(2), 5, ("x", torch.zeros(1))], "c": None}
    back = to_torch(to_numpy(state))
    assert torch.equal(back["a"], state["a"]) and torch.equal(back["b"][0], state["b"][0])
    assert back["b"][1] == 5 and back["b"][2][0] == "x" and back["c"] is None
    assert isinstance(to_numpy(state)["a"][1], np.ndarray)
