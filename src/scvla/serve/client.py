"""A served policy as a local `Policy`: the evaluation harness (or a robot loop) cannot tell the difference.

    policy = connect("ws://127.0.0.1:8000")   # API key: api_key=... or $SCVLA_API_KEY
    policy.reset(); policy.reseed(seed)        # per episode (optional for a robot)
    out = policy.infer(obs)                    # {"actions": (16, 7), "progress": (1,), "delta_state": (7,)}

It is a `Policy` like any other (`infer_batch` on one env's observation): a residual server sends a 1-action
chunk every step, marked `planned` where its base re-planned, and `info.execute` is its base's period.
"""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidStatus, InvalidURI
from websockets.sync.client import ClientConnection, connect as ws_connect

from scvla.errors import ScvlaError
from scvla.policies.base import BatchedPolicy, Chunks, PolicyInfo
from scvla.serve import codec
from scvla.serve import protocol as P

API_KEY_ENV = "SCVLA_API_KEY"


def _open(uri: str, api_key: str | None, timeout: float) -> tuple[ClientConnection, dict]:
    key = api_key if api_key is not None else os.environ.get(API_KEY_ENV)
    headers = {"Authorization": f"Api-Key {key}"} if key else None
    try:
        # entered by hand: the connection lives as long as this policy, not a `with` block (websockets >= 17.1
        # warns about a bare connect())
        ws = ws_connect(uri, additional_headers=headers, compression=None, max_size=None,
                        open_timeout=timeout).__enter__()
    except InvalidStatus as e:
        body = (e.response.body or b"").decode(errors="replace").strip()
        raise ScvlaError(f"policy server at {uri} refused the connection: HTTP {e.response.status_code} {body}") from None
    except InvalidURI:
        raise ScvlaError(f"{uri!r} is not a websocket address: use ws://HOST:PORT") from None
    except (OSError, TimeoutError) as e:
        raise ScvlaError(f"no policy server at {uri} ({e}): start one with `scvla serve --checkpoint C`") from None
    try:
        metadata = codec.unpackb(ws.recv(timeout=timeout))
    except ConnectionClosed as e:
        raise ScvlaError(f"policy server at {uri} closed the connection: {e.rcvd.reason if e.rcvd else e}") from None
    if not isinstance(metadata, dict) or metadata.get("protocol") != P.PROTOCOL:
        ws.close()
        raise ScvlaError(f"{uri} is not an `scvla serve` server (no {P.PROTOCOL!r} metadata frame)")
    return ws, metadata


class RemotePolicy(BatchedPolicy):
    """A policy served by `scvla serve` (one websocket connection, one policy state on the server, one env)."""

    def __init__(self, uri: str, api_key: str | None = None, timeout: float = 30.0):
        self.uri, self.timeout = uri, timeout
        self.ws, self.metadata = _open(uri, api_key, timeout)
        self.keys = list(self.metadata["observation"])
        self.last_timing: dict = {}
        per_step = self.metadata["policy_kind"] == "residual"  # re-plans its base chunk server-side
        self.info = PolicyInfo(chunk_length=int(self.metadata["chunk_length"]),
                               execute=int(self.metadata["checkpoint"]["execute"]) if per_step else None)

    def request(self, msg: dict) -> dict:
        """Send one message, return its reply; a server error becomes an `ScvlaError`."""
        try:
            self.ws.send(codec.packb(msg))
            reply = codec.unpackb(self.ws.recv(timeout=self.timeout))
        except ConnectionClosed as e:
            raise ScvlaError(f"policy server at {self.uri} closed the connection: "
                             f"{e.rcvd.reason if e.rcvd and e.rcvd.reason else e}") from None
        except TimeoutError:
            raise ScvlaError(f"policy server at {self.uri} sent no reply within {self.timeout:.0f} s") from None
        if P.ERROR in reply:
            raise ScvlaError(f"policy server at {self.uri}: {reply[P.ERROR]}")
        return reply

    def reset(self, envs: Sequence[int] | None = None) -> None:
        self.request({P.CONTROL: P.RESET})

    def reseed(self, seed: int) -> None:
        self.request({P.CONTROL: P.RESEED, P.SEED: int(seed)})

    def infer_batch(self, obs: Sequence[dict[str, np.ndarray]], envs: Sequence[int] | None = None) -> Chunks:
        if len(obs) != 1:
            raise ValueError(f"RemotePolicy serves one env per connection, got {len(obs)} observations")
        reply = self.request({k: obs[0][k] for k in self.keys})
        self.last_timing = reply.get(P.SERVER_TIMING, {})
        return Chunks(actions=reply[P.ACTIONS][None],  # p_hat, ds_hat: float32 -> float -> float32 is exact
                      progress=np.array([[reply[P.P_HAT]]], dtype=np.float32) if P.P_HAT in reply else None,
                      delta_state=np.array([reply[P.DS_HAT]], dtype=np.float32) if P.DS_HAT in reply else None,
                      planned=np.array([bool(reply[P.PLANNED])]) if P.PLANNED in reply else None)

    def close(self) -> None:
        self.ws.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def connect(uri: str, api_key: str | None = None, task: str | None = None, timeout: float = 30.0) -> RemotePolicy:
    """The policy served at `uri`; `task` (if given) must be the served one."""
    policy = RemotePolicy(uri, api_key, timeout)
    served = policy.metadata["task"]
    if task is not None and task != served:
        policy.close()
        raise ScvlaError(f"the server at {uri} serves {served!r}, not {task!r}: evaluate with --task {served}")
    return policy


def served_checkpoint(uri: str, api_key: str | None = None) -> dict:
    """The served checkpoint's record (from the metadata frame); `tasks` is the one task it is served for."""
    with RemotePolicy(uri, api_key) as policy:
        record = policy.metadata["checkpoint"]
        return dict(record, tasks=[policy.metadata["task"]], trained_tasks=record["tasks"])
