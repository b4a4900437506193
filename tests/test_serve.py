"""`scvla serve` on a real tiny checkpoint, a real server on an ephemeral port, real ManiSkill where an env is needed.

Compatibility is checked with the unmodified `openpi-client` package from PyPI (the `test` extra);
equality with in-process evaluation through the shared harness (`run_episode`, `run_eval`).
"""

from __future__ import annotations

import dataclasses
import json
import pickle
import socket
import threading
import time
import urllib.request
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
from openpi_client import msgpack_numpy as openpi_msgpack
from openpi_client.action_chunk_broker import ActionChunkBroker
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect as ws_connect

from scvla.cli import main
from scvla.envs.factory import EnvConfig, ScvlaEnv
from scvla.errors import ScvlaError
from scvla.eval.rollout import EVAL_SEED_START, EvalConfig, run_eval
from scvla.policies.loading import load_policy
from scvla.serve import codec
from scvla.policies.base import SPI_EXECUTE, PolicyInfo
from scvla.serve.client import RemotePolicy, connect
from scvla.serve.server import ServeConfig, ServerConfig, ServerThread
from scvla.serve.sessions import load_served
from scvla.train.residual import TrainResidualConfig, train_residual

TASK = "PlaceSphere-v1"
KEYS = ("state", "tcp_pose", "gripper")
pytestmark = [pytest.mark.sim, pytest.mark.timeout(300),  # a hung socket fails the test instead of the whole run
              pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager")]  # openpi's
torch.set_num_threads(1)


@pytest.fixture(scope="module")
def tiny_residual(tiny_base, tmp_path_factory) -> Path:
    """A real residual run, just past its first gradient updates (the tiny budget starts learning at 64)."""
    out = tmp_path_factory.mktemp("serve") / "residual"
    return train_residual(TrainResidualConfig(base=tiny_base, task=TASK, budget="tiny", out=out, total_steps=128,
                                              max_episode_steps=50, progress=False))


@pytest.fixture(scope="module")
def obs() -> dict[str, np.ndarray]:
    env = ScvlaEnv(EnvConfig(task=TASK, max_episode_steps=20))
    try:
        o, _ = env.reset(seed=3)
        o2, *_ = env.step(np.zeros(7, dtype=np.float32))
        return {k: o2[k] for k in KEYS}
    finally:
        env.close()


def _serve(checkpoint: Path, **kw) -> ServerThread:
    return ServerThread(load_served(checkpoint), ServerConfig(**{"port": 0, **kw}))  # port 0: a free one


@pytest.fixture(scope="module")
def server(tiny_base):
    with _serve(tiny_base, max_connections=6) as s:
        yield s


def _wait_until(cond, timeout: float = 10.0) -> None:
    t0 = time.time()
    while not cond():
        assert time.time() - t0 < timeout, "condition not reached"
        time.sleep(0.01)


# -- compatibility with the unmodified openpi client --------------------------------------------------------

def test_openpi_client_gets_metadata_and_the_in_process_chunk(tiny_base, server, obs):
    client = WebsocketClientPolicy(server.uri)
    meta = client.get_server_metadata()
    assert meta["task"] == TASK and meta["control_mode"] == "pd_ee_delta_pose" and meta["policy_kind"] == "spi"
    assert (meta["chunk_length"], meta["action_dim"], meta["execute"]) == (16, 7, SPI_EXECUTE)
    state_dim = obs["state"].shape[0]
    assert {k: (v["shape"], v["dtype"]) for k, v in meta["observation"].items()} == {
        "state": ([state_dim], "float32"), "tcp_pose": ([7], "float32"), "gripper": ([1], "float32")}

    local = load_policy(tiny_base, TASK)  # seed 0, as a fresh connection's policy
    for _ in range(2):  # the plain client (no control messages): same noise stream as in-process
        reply, ref = client.infer(dict(obs)), local.infer(obs)
        assert reply["actions"].shape == (16, 7) and reply["actions"].dtype == np.float32
        np.testing.assert_array_equal(reply["actions"], ref["actions"])
        assert np.float32(reply["p_hat"]) == ref["progress"][0]
        np.testing.assert_array_equal(np.float32(reply["ds_hat"]), ref["delta_state"])
        assert {"infer_ms", "queue_ms", "total_ms"} <= set(reply["server_timing"])

    # our optional control message, through openpi's own client: fix the noise as the harness does per episode
    assert client.infer({"control": "reseed", "seed": 123}) == {"ok": True}
    local.reseed(123)
    np.testing.assert_array_equal(client.infer(dict(obs))["actions"], local.infer(obs)["actions"])

    # openpi's ActionChunkBroker (one action per step from each chunk) works on our replies as they are
    broker = ActionChunkBroker(client, action_horizon=5)
    client.infer({"control": "reseed", "seed": 9})
    local.reseed(9)
    chunk = local.infer(obs)["actions"]
    for t in range(5):
        np.testing.assert_array_equal(broker.infer(dict(obs))["actions"], chunk[t])
    assert client.infer({"state": obs["state"][:3]})["error"].startswith("observation is missing")


def test_remote_eval_equals_in_process_for_the_base_policy(tiny_base, server, tmp_path):
    common = dict(task=TASK, episodes=2, workers=1, max_episode_steps=30, progress=False)
    local = run_eval(EvalConfig(checkpoint=tiny_base, out=tmp_path / "local.json", **common))
    remote = run_eval(EvalConfig(remote=server.uri, out=tmp_path / "remote.json", **common))
    assert [r["seed"] for r in remote["episodes"]] == [EVAL_SEED_START, EVAL_SEED_START + 1]
    assert remote["episodes"] == local["episodes"]  # success, length, imagination errors: exactly equal
    assert remote["summary"] == local["summary"] and remote["config"]["execute"] == SPI_EXECUTE
    assert remote["policy"]["kind"] == "remote" and remote["policy"]["served"]["kind"] == "spi"
    assert "ds_pos_err_m" in remote["episodes"][0]


def test_remote_eval_equals_in_process_for_base_plus_residual(tiny_residual, tmp_path):
    common = dict(task=TASK, episodes=2, workers=1, max_episode_steps=30, progress=False)
    local = run_eval(EvalConfig(checkpoint=tiny_residual, out=tmp_path / "local.json", **common))
    with _serve(tiny_residual) as s:
        policy = connect(s.uri)
        assert policy.info == PolicyInfo(chunk_length=1, execute=SPI_EXECUTE)  # re-plans its base itself
        assert (policy.metadata["chunk_length"], policy.metadata["execute"]) == (1, 1)  # one action per step
        policy.close()
        remote = run_eval(EvalConfig(remote=s.uri, out=tmp_path / "remote.json", **common))
    assert remote["episodes"] == local["episodes"]
    assert remote["policy"]["served"]["kind"] == "residual" and remote["policy"]["served"]["residual_scale"] == 0.005


# -- safety --------------------------------------------------------------------------------------------------

def test_loopback_only_by_default_and_a_warning_otherwise(tiny_base, obs, capsys):
    for host in ("127.0.0.1", "localhost", "::1"):
        ServeConfig(checkpoint=tiny_base, host=host)
    for host in ("0.0.0.0", "192.168.1.20", "robot-pc.local"):
        with pytest.raises(ScvlaError, match="allow-remote"):
            ServeConfig(checkpoint=tiny_base, host=host)
    assert main(["serve", "--checkpoint", str(tiny_base), "--host", "0.0.0.0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a loopback address" in err and "Traceback" not in err
    with _serve(tiny_base, host="::1") as s, RemotePolicy(s.uri) as p:  # IPv6 loopback
        assert s.uri.startswith("ws://[::1]:") and p.infer(obs)["actions"].shape == (16, 7)
    with _serve(tiny_base, host="0.0.0.0", allow_remote=True) as s:
        assert "warning" in capsys.readouterr().err
        with RemotePolicy(s.uri) as p:
            assert p.infer(obs)["actions"].shape == (16, 7)


def test_api_key_accepts_the_right_key_and_refuses_others_with_a_reason(tiny_base, obs):
    with _serve(tiny_base, api_key="s3cret") as s:
        assert WebsocketClientPolicy(s.uri, api_key="s3cret").infer(dict(obs))["actions"].shape == (16, 7)
        for key, reason in ((None, "missing API key"), ("wrong", "wrong API key")):
            with pytest.raises(InvalidStatus) as e:
                WebsocketClientPolicy(s.uri, api_key=key)
            assert e.value.response.status_code == 401 and reason in e.value.response.body.decode()
        with pytest.raises(ScvlaError, match="HTTP 401 wrong API key"):
            connect(s.uri, api_key="wrong")
        with urllib.request.urlopen(s.uri.replace("ws://", "http://") + "/healthz") as r:  # health stays open
            assert r.status == 200


def test_oversized_frame_closes_only_that_connection(tiny_base, obs):
    with _serve(tiny_base, max_frame_bytes=4096) as s:
        with ws_connect(s.uri) as ws:
            ws.recv()
            ws.send(openpi_msgpack.packb(dict(obs, padding=np.zeros(8192, np.uint8))))
            with pytest.raises(ConnectionClosed) as e:
                ws.recv()
            assert e.value.rcvd.code == 1009  # message too big
        with RemotePolicy(s.uri) as p:
            assert p.infer(obs)["actions"].shape == (16, 7)


def _object_array_frame() -> bytes:
    return msgpack.packb({"state": {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}})


def test_bad_requests_get_an_error_reply_and_the_connection_goes_on(server, obs):
    ok = openpi_msgpack.packb(obs)
    bad = {
        "malformed msgpack": b"\xc1\x00garbage",
        "text frame": "hello",
        "is missing ['gripper']": openpi_msgpack.packb({k: obs[k] for k in ("state", "tcp_pose")}),
        "has shape [3], expected": openpi_msgpack.packb(dict(obs, state=obs["state"][:3])),
        "has dtype float64, expected float32": openpi_msgpack.packb(dict(obs, tcp_pose=obs["tcp_pose"].astype(float))),
        "NaN or inf": openpi_msgpack.packb(dict(obs, state=np.where(np.arange(obs["state"].size) == 2, np.nan,
                                                                    obs["state"]).astype(np.float32))),
        "contains NaN or inf": openpi_msgpack.packb(dict(obs, gripper=np.array([np.inf], np.float32))),
        "dtype '|O' is not allowed": _object_array_frame(),
        "must be a numpy array": openpi_msgpack.packb(dict(obs, tcp_pose=obs["tcp_pose"].tolist())),
        "do not hold shape": msgpack.packb({"state": {b"__ndarray__": True, b"data": b"\0" * 3, b"dtype": "<f4",
                                                      b"shape": [39]}}),
        "extension type 7": msgpack.packb({"state": msgpack.ExtType(7, b"x")}),
        "expected an observation dict": openpi_msgpack.packb([1, 2]),
        "unknown control": openpi_msgpack.packb({"control": "shutdown"}),
        "needs an integer 'seed'": openpi_msgpack.packb({"control": "reseed", "seed": "7"}),
    }
    with ws_connect(server.uri) as ws:
        ws.recv()
        for expected, frame in bad.items():
            ws.send(frame)
            reply = codec.unpackb(ws.recv())
            assert set(reply) == {"error"} and expected in reply["error"], (expected, reply)
            ws.send(ok)  # the same connection still serves the next valid request
            assert codec.unpackb(ws.recv())["actions"].shape == (16, 7)
    with pytest.raises(codec.WireError, match="not allowed"):
        codec.packb({"a": np.array([object()])})


def test_no_pickle_anywhere_on_the_wire(server, obs, monkeypatch):
    frame = pickle.dumps(obs)  # what a pickling client would send: refused, never unpickled
    def refuse(*a, **k):
        raise AssertionError("pickle was called")

    for name in ("dumps", "loads", "dump", "load", "Pickler", "Unpickler"):
        monkeypatch.setattr(pickle, name, refuse)
    monkeypatch.setattr(np, "load", refuse)
    with ws_connect(server.uri) as ws:
        ws.recv()
        ws.send(frame)
        assert "malformed msgpack" in codec.unpackb(ws.recv())["error"]
    with RemotePolicy(server.uri) as p:  # the whole round trip, server side included, without pickle
        p.reseed(1)
        assert p.infer(obs)["actions"].shape == (16, 7)
    sources = {f.name: f.read_text() for f in Path(codec.__file__).parent.glob("*.py")}
    assert len(sources) >= 5 and not [n for n, text in sources.items() if "import pickle" in text]


# -- robustness ----------------------------------------------------------------------------------------------

def test_client_leaving_mid_request_does_not_disturb_the_server(server, obs):
    before = server.server.open_connections
    for _ in range(3):
        ws = ws_connect(server.uri)
        ws.recv()
        ws.send(openpi_msgpack.packb(obs))
        ws.socket.close()  # gone before the reply: no close handshake
    _wait_until(lambda: server.server.open_connections == before)
    with RemotePolicy(server.uri) as p:
        assert p.infer(obs)["actions"].shape == (16, 7)


def test_slow_inference_and_slow_clients_block_no_one(tiny_base, obs):
    served = load_served(tiny_base)
    gate, entered, made = threading.Event(), threading.Event(), []

    class HeldUp:  # the first connection's inference waits until the test lets it go (a long inference)
        def __init__(self, policy):
            self.policy = policy

        def reset(self):
            self.policy.reset()

        def reseed(self, seed):
            self.policy.reseed(seed)

        def infer(self, o):
            entered.set()
            assert gate.wait(30)
            return self.policy.infer(o)

    def new_policy():
        made.append(1)
        return HeldUp(served.new_policy()) if len(made) == 1 else served.new_policy()

    cfg = ServerConfig(port=0, max_concurrent_inferences=2)
    with ServerThread(dataclasses.replace(served, new_policy=new_policy), cfg) as s:
        stalled = socket.create_connection(("127.0.0.1", s.server.port))  # a client that never finishes its
        stalled.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n")               # handshake
        slow = RemotePolicy(s.uri)
        result: dict = {}
        t = threading.Thread(target=lambda: result.update(slow.infer(obs)))
        t.start()
        assert entered.wait(10)
        t0 = time.perf_counter()
        with urllib.request.urlopen(s.uri.replace("ws://", "http://") + "/healthz", timeout=5) as r:
            assert r.status == 200
        with RemotePolicy(s.uri) as fast:  # connects, gets metadata and a chunk while the other is held up
            assert fast.infer(obs)["actions"].shape == (16, 7)
        assert time.perf_counter() - t0 < 5 and t.is_alive()
        gate.set()
        t.join(10)
        assert result["actions"].shape == (16, 7)
        slow.close()
        stalled.close()


def test_concurrent_clients_keep_their_own_state_up_to_the_limit(tiny_base, obs):
    with _serve(tiny_base, max_connections=3, max_concurrent_inferences=2) as s:
        clients = [WebsocketClientPolicy(s.uri) for _ in range(3)]
        with pytest.raises(ConnectionClosed) as e:  # the 4th is turned away with a reason
            WebsocketClientPolicy(s.uri)
        assert e.value.rcvd.code == 1013 and "server busy" in e.value.rcvd.reason
        with pytest.raises(ScvlaError, match="server busy"):
            connect(s.uri)

        got: dict[int, list] = {}

        def run(i: int) -> None:
            clients[i].infer({"control": "reseed", "seed": 100 + i})
            got[i] = [clients[i].infer(dict(obs))["actions"] for _ in range(4)]

        threads = [threading.Thread(target=run, args=(i,)) for i in range(3)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        for i in range(3):  # interleaved on the server, yet each equals its own in-process sequence
            local = load_policy(tiny_base, TASK)
            local.reseed(100 + i)
            for a in got[i]:
                np.testing.assert_array_equal(a, local.infer(obs)["actions"])
        clients[0]._ws.close()
        _wait_until(lambda: s.server.open_connections == 2)
        assert WebsocketClientPolicy(s.uri).get_server_metadata()["task"] == TASK  # a freed slot is usable again


# -- configuration and benchmark -----------------------------------------------------------------------------

def test_config_errors_are_one_line(tiny_base, capsys, tmp_path):
    for args, msg in ((["--port", "70000"], "port=70000"), (["--max-connections", "0"], "max_connections=0"),
                      (["--max-concurrent-inferences", "0"], "max_concurrent_inferences=0"),
                      (["--task", "StackCube-v1"], "trained on")):
        assert main(["serve", "--checkpoint", str(tiny_base), *args]) == 2
        err = capsys.readouterr().err
        assert err.startswith("scvla: error: ") and msg in err and err.count("\n") == 1
    lerobot = tmp_path / "lerobot"
    lerobot.mkdir()
    (lerobot / "config.json").write_text(json.dumps(dict(kind="lerobot", checkpoint_format=1)))
    with pytest.raises(ScvlaError, match="LeRobot baseline"):
        load_served(lerobot)
    with pytest.raises(ScvlaError, match="exactly one of"):
        EvalConfig(checkpoint=tiny_base, remote="ws://127.0.0.1:1")
    with pytest.raises(ScvlaError, match="no policy server at"):
        connect("ws://127.0.0.1:9", timeout=2)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        with pytest.raises(ScvlaError, match="cannot serve on"):
            _serve(tiny_base, port=taken.getsockname()[1]).__enter__()


def test_serve_benchmark_reports_ratios_and_throughput(tiny_base, tmp_path):
    from scvla.bench.serve_bench import ServeBenchConfig, run_serve_bench

    out = tmp_path / "serve.json"
    res = run_serve_bench(ServeBenchConfig(checkpoint=tiny_base, iters=20, clients=(1, 2), seconds=0.3, out=out))
    assert json.loads(out.read_text()) == json.loads(json.dumps(res))
    assert res["remote_p50_ms"] > 0 and res["ratio_p50"] > 0 and set(res["throughput_chunks_per_s"]) == {"1", "2"}
    assert "/" not in json.dumps(res["policy"])  # no machine paths in results
