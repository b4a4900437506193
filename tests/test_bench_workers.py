"""The worker-start benchmark (`scvla bench workers`): real fresh processes and real envs, no timing asserted."""

import json

import pytest

from scvla.errors import ScvlaError

pytestmark = pytest.mark.sim  # two fresh processes, each starting env workers twice


def test_worker_bench_times_both_start_methods_in_fresh_processes(tmp_path, capsys):
    from scvla.bench.worker_bench import WorkerBenchConfig, run_worker_bench

    out = tmp_path / "workers.json"
    res = run_worker_bench(WorkerBenchConfig(task="StackCube-v1", num_envs=1, rounds=1, out=out))
    for name in ("first", "again"):
        row = res[name]
        assert row["spawn_s"] > 0 and row["forkserver_s"] > 0
        assert row["ratio"] == pytest.approx(row["spawn_s"] / row["forkserver_s"])
        assert [len(res["samples"][m][name]) for m in ("spawn", "forkserver")] == [1, 1]
    assert json.loads(out.read_text()) == json.loads(json.dumps(res))
    assert "forkserver" in capsys.readouterr().out


def test_worker_bench_rejects_bad_sizes():
    from scvla.bench.worker_bench import WorkerBenchConfig

    with pytest.raises(ScvlaError, match="num-envs"):
        WorkerBenchConfig(num_envs=0)


def test_worker_bench_names_a_failing_process():
    from scvla.bench.worker_bench import WorkerBenchConfig, run_worker_bench

    with pytest.raises(ScvlaError, match="spawn process failed .*NoSuchTask-v9"):
        run_worker_bench(WorkerBenchConfig(task="NoSuchTask-v9", num_envs=1, rounds=1))
