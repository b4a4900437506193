"""Task milestones (`scvla.envs.milestones`) in ManiSkill: a shipped demo reaches every one of its task's
milestones, in order, and ends with the last one holding; an idle arm reaches none (their summary: test_eval_units)."""

from __future__ import annotations

import numpy as np
import pytest

from scvla.data.format import load_dataset_episodes
from scvla.data.shipped import SHIPPED_ROOT, install_shipped
from scvla.envs import EnvConfig, make_env
from scvla.envs.milestones import PAPER_MILESTONES, MilestoneTracker

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def first_demos(tmp_path_factory):
    """The first shipped demo of each paper task (installed once for the module)."""
    out = {}
    for task in PAPER_MILESTONES:
        folder = install_shipped(SHIPPED_ROOT / task, tmp_path_factory.mktemp(task))
        out[task] = load_dataset_episodes(folder, load_rgb=False)[1][0]
    return out


@pytest.mark.parametrize("task", list(PAPER_MILESTONES))
def test_a_shipped_demo_reaches_each_milestone_and_an_idle_arm_none(task, first_demos):
    ep = first_demos[task]
    env = make_env(EnvConfig(task=task))
    try:
        _, info = env.reset(seed=ep.seed)
        env.set_state_dict(ep.env_state_init)
        idle = MilestoneTracker(env, task, info, every=1)
        for _ in range(3):  # the gripper open, the arm still: nothing grasped, nothing placed
            _, _, _, _, info = env.step(np.zeros(7, dtype=np.float32))
            idle.update(info)
        assert idle.reached == {m.name: False for m in PAPER_MILESTONES[task]}
        idle.update(info, last=True)
        assert idle.at_end == {m.name: False for m in PAPER_MILESTONES[task]}

        _, info = env.reset(seed=ep.seed)
        env.set_state_dict(ep.env_state_init)
        demo = MilestoneTracker(env, task, info)
        order = []
        for a in ep.actions:
            _, _, _, _, info = env.step(a)
            demo.update(info, last=bool(info["success"]))
            order += [name for name, hit in demo.reached.items() if hit and name not in order]
        assert info["success"]
        # every milestone, in the task's order (grasp first)
        assert order == [m.name for m in PAPER_MILESTONES[task]]
        # at the success step the placement holds (the gripper may have let go: grasped is the task's own)
        assert demo.at_end[PAPER_MILESTONES[task][-1].name]
    finally:
        env.close()
