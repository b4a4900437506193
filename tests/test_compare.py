"""Paired statistics behind the report's verdicts: exact values on constructed outcomes."""

import pytest

from scvla.eval.compare import SeedResult, paired_comparison, paired_length, row_stats, verdict
from scvla.eval.stats import wilson_interval

pytestmark = pytest.mark.unit


def _seed(train_seed, outcomes, start=1_000_000):
    return SeedResult(train_seed, {start + i: bool(x) for i, x in enumerate(outcomes)},
                      {start + i: 100 + i for i in range(len(outcomes))})


def test_one_seed_row_is_the_wilson_interval():
    st = row_stats([_seed(42, [1, 1, 0, 1])])
    assert st["success_mean"] == 0.75 and st["success_ci95"] == list(wilson_interval(3, 4))
    assert st["length_mean"] == (100 + 101 + 103) / 3 and st["seeds"] == [42] and st["episodes"] == 4


def test_sign_flip_p_value_matches_its_exact_value():
    # 5 discordant pairs, all for A: the exact two-sided p of the sign-flip test is 2 / 2^5 = 0.0625.
    a = [_seed(42, [1] * 5 + [1] * 10 + [0] * 5)]
    b = [_seed(42, [0] * 5 + [1] * 10 + [0] * 5)]
    c = paired_comparison(a, b, n_boot=20_000)
    assert c["diff"] == pytest.approx(0.25) and c["discordant"] == 5
    assert c["p_value"] == pytest.approx(0.0625, abs=0.006)
    assert c["verdict"] == "not shown"  # five wins out of twenty episodes is not enough


def test_identical_and_opposite_outcomes():
    same = [_seed(1, [1, 0] * 10)]
    c = paired_comparison(same, same)
    assert c["diff"] == 0 and c["p_value"] == 1.0 and c["verdict"] == "not shown"
    worse = paired_comparison([_seed(1, [0] * 30), _seed(2, [0] * 30)], [_seed(1, [1] * 30), _seed(2, [1] * 30)])
    assert worse["diff"] == -1.0 and worse["ci95"] == [-1.0, -1.0] and worse["verdict"] == "contradicted"


def test_pairing_uses_shared_seeds_only():
    a = [_seed(1, [1] * 10), _seed(2, [1] * 10)]
    b = [_seed(2, [0] * 10), _seed(3, [0] * 10)]
    c = paired_comparison(a, b)
    assert c["seeds"] == 1 and c["pairs"] == 10 and c["diff"] == 1.0
    assert paired_comparison([_seed(1, [1])], [_seed(9, [1])]) is None


def test_verdict_needs_interval_and_p():
    assert verdict(0.01, 0.2, 0.01, seeds=3) == "reproduced"
    assert verdict(-0.01, 0.2, 0.01, seeds=3) == "not shown"
    assert verdict(0.01, 0.2, 0.2, seeds=3) == "not shown"
    assert verdict(-0.3, -0.1, 0.001, seeds=3) == "contradicted"


def test_one_training_seed_gives_no_verdict():
    # one seed, every paired episode lost by A: the interval excludes 0 and p is tiny, yet one checkpoint
    # holds no seed-to-seed spread, so no claim about the method is made
    one = paired_comparison([_seed(1, [0] * 50)], [_seed(1, [1] * 50)])
    assert one["seeds"] == 1 and one["ci95"][1] < 0 and one["p_value"] < 0.05 and one["verdict"] == "not shown"
    two = paired_comparison([_seed(1, [0] * 50), _seed(2, [0] * 50)], [_seed(1, [1] * 50), _seed(2, [1] * 50)])
    assert two["verdict"] == "contradicted"
    assert verdict(-0.3, -0.1, 0.001, seeds=1) == "not shown"


def test_paired_length_uses_only_episodes_both_succeed_in():
    a = SeedResult(42, {1: True, 2: True, 3: False, 4: True}, {1: 100, 2: 90, 3: 800, 4: 50})
    b = SeedResult(42, {1: True, 2: True, 3: True, 4: False}, {1: 110, 2: 100, 3: 120, 4: 800})
    other_seed = SeedResult(7, {1: True}, {1: 1})
    c = paired_length([a, other_seed], [b])
    assert c["length_diff"] == -10.0 and c["length_pairs"] == 2 and c["length_ci95"] == [-10.0, -10.0]
    assert c["length_p_value"] == pytest.approx(0.5, abs=0.03)  # two equal pairs: P(|mean of +-10| >= 10) = 1/2
    assert paired_length([SeedResult(42, {1: False}, {1: 800})], [b]) is None


@pytest.mark.unit
def test_pipeline_oar_sentence_pairs_lengths_and_says_what_twenty_episodes_cannot_show():
    from scvla.pipeline.main_job import oar_effect

    def rec(succ, lens):
        return {"episodes": [dict(seed=1000 + i, success=s, length=l) for i, (s, l) in enumerate(zip(succ, lens))]}

    base = rec([True] * 18 + [False] * 2, [130] * 18 + [500] * 2)
    res = rec([True] * 16 + [False] * 4, [129] * 16 + [500] * 4)
    eff, text = oar_effect(base, res)
    assert eff["success"]["pairs"] == 20 and eff["success"]["diff"] == pytest.approx(-0.10)
    assert eff["length"]["length_pairs"] == 16 and eff["length"]["length_diff"] == pytest.approx(-1.0)
    assert eff["length"]["verdict"] == "reproduced"  # shorter on every paired success, this checkpoint
    assert "not shown" in text and "[" in text and "p = " in text
    long = rec([True] * 100, [110] * 100)
    eff, text = oar_effect(rec([True] * 100, [130] * 100), long)
    assert eff["length"]["verdict"] == "reproduced" and "cannot show" not in text
