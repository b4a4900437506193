"""The recovery rollout's hand-over rule (`scvla.train.recovery.Handover`) on constructed milestone sequences."""

import numpy as np
import pytest

pytestmark = pytest.mark.unit


def test_the_handover_names_a_lost_milestone_or_a_still_arm_and_nothing_else():
    from scvla.train.recovery import IDLE_STEPS, LOST_STEPS, Handover

    def run(holds_seq, moving=True):
        h, tcp = Handover(2, np.zeros(3)), np.zeros(3)
        for t, holds in enumerate(holds_seq):
            tcp = tcp + (0.01 if moving else 0.0)  # 1 cm a step, or still
            if why := h.update(list(holds), tcp):
                return t + 1, why
        return None

    grasp, carry, placed, released, neither = (1, 0), (1, 0), (1, 1), (0, 1), (0, 0)
    # A stack: grasped, carried, set on the green cube and let go: the later milestone holds, nothing is lost.
    assert run([neither] * 5 + [grasp] * 30 + [placed] * 3 + [released] * 40) is None
    # A grasp probe that flickers for a few steps is no loss.
    assert run([grasp] * 10 + [neither] * 3 + [carry] * 40) is None
    # The cube tips off the green one after the release: handed over LOST_STEPS steps later.
    assert run([grasp] * 10 + [placed] * 2 + [released] * 3 + [neither] * 60) == (15 + LOST_STEPS, "lost")
    # Dropped while carried.
    assert run([grasp] * 10 + [neither] * 60) == (10 + LOST_STEPS, "lost")
    # An arm that stops, whatever the milestones say.
    assert run([neither] * 100, moving=False) == (IDLE_STEPS, "idle")
