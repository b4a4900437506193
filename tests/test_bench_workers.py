"""The worker-start benchmark (`scvla bench workers`): real envs started by a real forkserver, a real failing
process, and the bookkeeping of rounds on given timings. No timing is asserted."""

import json

import pytest

from scvla.errors import ScvlaError


@pytest.mark.sim
def test_time_starts_builds_and_resets_real_envs_twice():
    from scvla.bench.worker_bench import time_starts

    # in this process, as each of the benchmark's fresh processes does it (a full run pays ~10 s of imports per
    # process and per spawned worker, which is the benchmark's point and only slows the suite)
    t = time_starts("StackCube-v1", 1, "forkserver")
    assert set(t) == {"first", "again"} and all(s > 0 for s in t.values())


@pytest.mark.unit
def test_worker_bench_names_a_failing_process(monkeypatch):
    from scvla.bench import worker_bench

    script = "import sys; sys.exit('the env would not build')"  # a real process that fails the way a worker can
    monkeypatch.setattr(worker_bench, "_MEASURE", script)
    with pytest.raises(ScvlaError, match="spawn process failed \\(exit code 1\\): the env would not build"):
        worker_bench.run_worker_bench(worker_bench.WorkerBenchConfig(task="StackCube-v1", num_envs=1, rounds=1))


@pytest.mark.unit
def test_worker_bench_alternates_methods_and_takes_medians(monkeypatch, tmp_path, capsys):
    from scvla.bench import worker_bench

    calls = []
    fake = {"spawn": [9.0, 7.0, 8.0], "forkserver": [3.0, 5.0, 4.0]}  # seconds of "first"; "again" is half

    def measure(task, num_envs, method):
        calls.append(method)
        s = fake[method][sum(m == method for m in calls) - 1]
        return {"first": s, "again": s / 2}

    monkeypatch.setattr(worker_bench, "_fresh_process", measure)
    out = tmp_path / "w.json"
    res = worker_bench.run_worker_bench(worker_bench.WorkerBenchConfig(rounds=3, out=out))
    assert calls == ["spawn", "forkserver", "forkserver", "spawn", "spawn", "forkserver"]  # noise hits both alike
    assert res["first"] == dict(spawn_s=8.0, forkserver_s=4.0, ratio=2.0)
    assert res["again"] == dict(spawn_s=4.0, forkserver_s=2.0, ratio=2.0)
    assert json.loads(out.read_text()) == json.loads(json.dumps(res))
    assert "forkserver x2.00 faster" in capsys.readouterr().out


@pytest.mark.unit
def test_worker_bench_rejects_bad_sizes():
    from scvla.bench.worker_bench import WorkerBenchConfig

    with pytest.raises(ScvlaError, match="num-envs"):
        WorkerBenchConfig(num_envs=0)
    with pytest.raises(ScvlaError, match="rounds"):
        WorkerBenchConfig(rounds=0)
    with pytest.raises(ScvlaError, match="NoSuchTask-v9"):
        WorkerBenchConfig(task="NoSuchTask-v9")
