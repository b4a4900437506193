"""Evaluation helpers with exact values: Wilson interval, action-chunk broker, summaries."""

import numpy as np
import pytest

from scvla.eval.rollout import summarize
from scvla.eval.stats import wilson_interval
from scvla.policies.base import ChunkedPolicy

pytestmark = pytest.mark.unit


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(48, 50)
    assert lo == pytest.approx(0.8654, abs=1e-3) and hi == pytest.approx(0.9890, abs=1e-3)
    assert wilson_interval(0, 50)[0] == 0.0 and wilson_interval(0, 50)[1] == pytest.approx(0.0713, abs=1e-3)
    assert wilson_interval(50, 50)[1] == 1.0


class Counter:
    def __init__(self):
        self.calls = 0

    def reset(self):
        self.calls = 0

    def infer(self, obs):
        self.calls += 1
        return {"actions": np.full((16, 7), float(self.calls))}


def test_chunked_policy_executes_first_k_then_replans():
    p = ChunkedPolicy(Counter(), execute=5)
    got = [p.act({})for _ in range(11)]
    assert [a[0][0] for a in got] == [1.0] * 5 + [2.0] * 5 + [3.0]
    assert [planned for _, planned in got] == [True, False, False, False, False] * 2 + [True]
    with pytest.raises(ValueError):
        ChunkedPolicy(Counter(), execute=0)


def test_summary_counts_lengths_of_successes_only():
    recs = [dict(seed=0, success=True, length=100), dict(seed=1, success=False, length=500),
            dict(seed=2, success=True, length=140)]
    s = summarize(recs)
    assert s["successes"] == 2 and s["success_rate"] == pytest.approx(2 / 3)
    assert s["mean_length_success"] == 120.0
    assert summarize([dict(seed=0, success=False, length=5)])["mean_length_success"] is None
