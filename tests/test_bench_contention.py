"""The contention benchmark (`scvla bench train --model.contention`): real subprocess runs, no timing asserted."""

import pytest

pytestmark = pytest.mark.sim  # four fresh processes, two of them beside a spinning core: tens of seconds


def test_contention_benchmark_times_both_wait_policies_in_fresh_processes(capsys):
    """`scvla bench train --model.contention` at a tiny size: every number from a real run, none asserted."""
    from scvla.bench.model_bench import ModelBenchConfig, bench_train

    # one thread: the plumbing (four fresh processes, the hog, both policies) at the least cost; two threads beside
    # a spinning core is the slow case the benchmark exists to show, and would only make the test slow
    res = bench_train(ModelBenchConfig(dit_preset="tiny", iters=10, threads=1, batch_size=2, contention=True))
    for policy in ("active", "passive"):
        assert res[f"{policy}_alone_ms"] > 0 and res[f"{policy}_busy_ms"] > 0
        assert res[f"{policy}_slowdown"] == pytest.approx(res[f"{policy}_busy_ms"] / res[f"{policy}_alone_ms"])
    assert "OMP_WAIT_POLICY=PASSIVE" in capsys.readouterr().out
