"""Evaluation helpers with exact values: Wilson interval, summaries (the chunk executor: test_policy_contract)."""

import numpy as np
import pytest

from scvla.envs.milestones import milestones_for
from scvla.eval.rollout import summarize
from scvla.eval.stats import wilson_interval

pytestmark = pytest.mark.unit


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(48, 50)
    assert lo == pytest.approx(0.8654, abs=1e-3) and hi == pytest.approx(0.9890, abs=1e-3)
    assert wilson_interval(0, 50)[0] == 0.0 and wilson_interval(0, 50)[1] == pytest.approx(0.0713, abs=1e-3)
    assert wilson_interval(50, 50)[1] == 1.0


def test_summary_counts_lengths_of_successes_only():
    recs = [dict(seed=0, success=True, length=100), dict(seed=1, success=False, length=500),
            dict(seed=2, success=True, length=140)]
    s = summarize(recs)
    assert s["successes"] == 2 and s["success_rate"] == pytest.approx(2 / 3)
    assert s["mean_length_success"] == 120.0
    assert summarize([dict(seed=0, success=False, length=5)])["mean_length_success"] is None


def test_a_task_outside_the_paper_gets_its_progress_flags():
    info = {"elapsed_steps": 0, "success": False, "is_obj_placed": False, "is_robot_static": True,
            "is_grasped": np.bool_(False), "reconfigure": False}
    assert [m.name for m in milestones_for("PickCube-v1", info)] == ["obj_placed", "grasped"]
    assert milestones_for("PushT-v1", {"success": False}) == ()


def test_the_summary_gives_the_fraction_of_episodes_reaching_each_milestone_in_order():
    recs = [dict(seed=0, success=True, length=90, milestones={"grasped": True, "on_cube_b": True}),
            dict(seed=1, success=False, length=800, milestones={"grasped": True, "on_cube_b": False}),
            dict(seed=2, success=False, length=800, milestones={"grasped": False, "on_cube_b": False}),
            dict(seed=3, success=False, length=800, milestones={"grasped": True, "on_cube_b": False})]
    reached = summarize(recs)["milestones_reached"]
    assert list(reached) == ["grasped", "on_cube_b"]
    assert reached == {"grasped": 0.75, "on_cube_b": 0.25}
    assert "milestones_reached" not in summarize([dict(seed=0, success=False, length=5)])  # older records


def test_the_summary_says_how_the_failures_ended_and_ignores_the_successes_and_older_records():
    recs = [dict(seed=0, success=True, length=90, milestones={"grasped": True, "on_cube_b": True},
                 milestones_at_end={"grasped": False, "on_cube_b": True}),
            # placed and still held at the step limit: it did not let go
            dict(seed=1, success=False, length=800, milestones={"grasped": True, "on_cube_b": True},
                 milestones_at_end={"grasped": True, "on_cube_b": True}),
            # placed, then knocked off
            dict(seed=2, success=False, length=800, milestones={"grasped": True, "on_cube_b": True},
                 milestones_at_end={"grasped": False, "on_cube_b": False}),
            dict(seed=3, success=False, length=800, milestones={"grasped": True, "on_cube_b": False})]  # older
    ended = summarize(recs)["failures_at_end"]
    assert list(ended) == ["grasped", "on_cube_b"]
    assert ended == {"grasped": 0.5, "on_cube_b": 0.5}
    assert "failures_at_end" not in summarize(recs[:1])  # no failure, nothing to say


def test_episode_journal_keeps_records_of_the_same_evaluation_only(tmp_path):
    from scvla.eval.journal import EpisodeJournal

    out = tmp_path / "eval.json"
    j = EpisodeJournal(out, dict(policy="a", execute=8))
    assert j.load([1, 2, 3]) == {}
    j.append(dict(seed=1, success=True, length=10))
    j.append(dict(seed=2, success=False, length=50))
    with open(j.path, "a") as f:
        f.write('{"record": {"seed": 3, "succ')  # a kill inside a write
    again = EpisodeJournal(out, dict(policy="a", execute=8))
    assert again.load([1, 2, 3]) == {1: dict(seed=1, success=True, length=10),
                                     2: dict(seed=2, success=False, length=50)}
    assert again.prior_seconds >= 0 and again.seconds() >= again.prior_seconds
    assert EpisodeJournal(out, dict(policy="a", execute=8)).load([2, 7]) == {2: dict(seed=2, success=False, length=50)}
    assert EpisodeJournal(out, dict(policy="a", execute=8)).load([1]) == {1: dict(seed=1, success=True, length=10)}
    assert EpisodeJournal(out, dict(policy="a", execute=5)).load([2]) == {}  # another evaluation: started afresh
    assert EpisodeJournal(out, dict(policy="a", execute=8)).load([2]) == {}  # ... and the old records are gone
    j.remove()
    assert not j.path.exists()


class _Oracle:
    """A policy that knows the demo: the chunk planned at frame t is the demo's actions t .. t + 15 (read from the
    step index the test writes into state[0]), so open loop must give the demo back exactly."""

    def __init__(self, actions):
        from scvla.policies.base import PolicyInfo

        self.actions, self.info, self.seeds = actions, PolicyInfo(chunk_length=16), []

    def reset(self, envs=None):
        pass

    def reseed(self, seed):
        self.seeds.append(seed)

    def infer_batch(self, obs, envs=None):
        from scvla.policies.base import Chunks

        t = int(obs[0]["state"][0])
        idx = np.minimum(np.arange(t, t + 16), len(self.actions) - 1)
        return Chunks(actions=self.actions[idx][None].astype(np.float32))


def _episode(length=40, close_at=25):
    from scvla.data.format import Episode

    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.1, 0.1, (length, 7))
    actions[:, 6] = np.where(np.arange(length) < close_at, 1.0, -1.0)
    state = np.zeros((length + 1, 4))
    state[:, 0] = np.arange(length + 1)
    tcp = np.zeros((length + 1, 7))
    tcp[:, 2] = np.linspace(0.2, 0.02, length + 1)
    return Episode(seed=7, actions=actions, state=state, tcp_pose=tcp, gripper=np.full(length + 1, 0.04),
                   qpos=np.zeros((length + 1, 9)), success=np.zeros(length, bool), env_state_init={}, instruction="")


def test_open_loop_gives_a_policy_that_knows_the_demo_its_actions_back_at_every_step():
    from scvla.eval.open_loop import compare, replay, summarize as summarize_open_loop
    from scvla.policies.base import ChunkExecutor

    ep = _episode()
    oracle = _Oracle(ep.actions)
    actions = replay(ChunkExecutor(oracle, execute=8), ep, seed=5)  # chunks of 16, 8 executed: frames 0, 8, 16, ...
    np.testing.assert_allclose(actions, ep.actions, atol=1e-6)
    assert oracle.seeds == [5]
    rec = compare(ep, actions, scale=np.ones(7), closed_below=0.0)
    assert rec["error"] == [0.0] * 7 and rec["gripper_agreement"] == 1.0 and rec["close_offset"] == 0
    assert rec["close_demo"] == dict(step=25, tcp_z=round(float(ep.tcp_pose[25, 2]), 4))

    late = actions.copy()  # a policy that closes 3 steps late and is 0.05 off in dx
    late[25:28, 6] = 1.0
    late[:, 0] += 0.05
    rec = compare(ep, late, scale=np.full(7, 0.1), closed_below=0.0)
    assert rec["close_policy"]["step"] == 28 and rec["close_offset"] == 3
    assert rec["error"][0] == pytest.approx(0.5) and rec["gripper_agreement"] == pytest.approx(37 / 40)
    never = actions.copy()
    never[:, 6] = 1.0
    s = summarize_open_loop([rec, compare(ep, never, np.ones(7), 0.0)])
    assert s["close_offsets"] == [3] and s["never_closed"] == 1 and s["episodes"] == 2
