"""`scvla serve`: the policy behind openpi's websocket protocol, safe to leave running next to a robot.

Unlike a loop that runs the model inside the event loop, inference runs in a bounded thread pool
(`max_concurrent_inferences`), so one client's inference never stalls another's handshake, health check
or reply; torch releases the GIL inside its kernels, so two inferences use two cores. Each connection is
served in order (one request in flight per connection), so its policy state needs no lock.

Safety: loopback only unless `allow_remote`; an optional API key checked on the handshake (HTTP 401
before any websocket frame); a frame size limit (`max_frame_bytes`: a bigger frame closes that connection
with code 1009); a connection limit (an extra connection is closed with code 1013 and a reason); every
bad request gets an {"error": ...} reply and the connection goes on. No pickle: see `codec`.
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import logging
import signal
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from http import HTTPStatus
from pathlib import Path

from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from scvla import checks
from scvla.errors import ScvlaError
from scvla.policies.base import SPI_EXECUTE
from scvla.runtime import Device, resolve_device
from scvla.serve import codec
from scvla.serve import protocol as P
from scvla.serve.sessions import ServedPolicy, Session, load_served

log = logging.getLogger("scvla.serve")
HEALTH_PATH = "/healthz"
CLOSE_TRY_AGAIN_LATER = 1013  # RFC 6455 registry: "Try Again Later"


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name other than localhost may resolve to anything


def ws_uri(host: str, port: int) -> str:
    """Where a client on this machine reaches a server bound to host:port."""
    host = {"0.0.0.0": "127.0.0.1", "::": "::1"}.get(host, host)
    return f"ws://[{host}]:{port}" if ":" in host else f"ws://{host}:{port}"


@dataclass(frozen=True)
class ServerConfig:
    """Where and how the server listens; its limits."""

    host: str = "127.0.0.1"
    """Address to bind. Loopback by default; anything else needs --allow-remote."""
    port: int = 8000
    """TCP port (0: any free port, printed at start)."""
    allow_remote: bool = False
    """Allow binding a non-loopback address (reachable from the network: set --api-key too)."""
    api_key: str | None = None
    """Require the header 'Authorization: Api-Key <key>' (what openpi's client sends). Default: $SCVLA_API_KEY."""
    max_connections: int = 8
    """Open connections at once; more are closed with code 1013 (try again later)."""
    max_concurrent_inferences: int = 2
    """Inferences running at once (thread pool size); more wait in line."""
    max_frame_bytes: int = 8 * 2**20
    """Largest frame accepted; a bigger one closes the connection with code 1009."""
    threads: int = 1
    """torch intra-op threads per inference."""

    def __post_init__(self):
        if not 0 <= self.port <= 65535:
            raise ScvlaError(f"port={self.port}: must be in 0..65535 (0 picks a free port)")
        for name in ("max_connections", "max_concurrent_inferences", "threads"):
            if getattr(self, name) < 1:
                raise ScvlaError(f"{name}={getattr(self, name)}: must be >= 1")
        if self.max_frame_bytes < 1024:
            raise ScvlaError(f"max_frame_bytes={self.max_frame_bytes}: must be >= 1024 (an observation frame)")
        if not is_loopback(self.host) and not self.allow_remote:
            raise ScvlaError(f"host={self.host!r} is not a loopback address: the policy would be reachable from "
                             "the network; pass --allow-remote (and --api-key) to bind it on purpose")
        if self.api_key is not None and not self.api_key.strip():
            raise ScvlaError("api_key is empty: pass a non-empty key or leave it out")


@dataclass(frozen=True, kw_only=True)
class ServeConfig(ServerConfig):
    """`scvla serve`: an openpi-compatible websocket policy server for a trained checkpoint."""

    checkpoint: Path
    """SPI base (`scvla train-base`) or residual (`scvla train-residual`) checkpoint folder."""
    task: str | None = None
    """Task to serve (default: the checkpoint's only task)."""
    execute: int = SPI_EXECUTE
    """SPI only: actions a client should execute from each 16-action chunk before re-planning (in the metadata)."""
    residual_scale: float | None = None
    """Residual only: lambda, the residual scale (default: the checkpoint's evaluation scale; as `scvla eval
    --residual-scale`)."""
    device: Device = "auto"
    """Where the networks run: 'auto' (CUDA if torch sees a GPU, else the CPU), 'cpu' or 'cuda'."""

    def __post_init__(self):
        super().__post_init__()
        if self.execute < 1:
            raise ScvlaError(f"execute={self.execute}: must be >= 1")
        checks.residual_scale("--residual-scale", self.residual_scale)


class PolicyServer:
    """Serves one `ServedPolicy` on `cfg.host:cfg.port`; `start()` inside a running event loop."""

    def __init__(self, served: ServedPolicy, cfg: ServerConfig):
        self.served, self.cfg = served, cfg
        import torch

        # torch's intra-op thread count is set per thread: give each inference thread the configured one
        self.executor = ThreadPoolExecutor(cfg.max_concurrent_inferences, thread_name_prefix="scvla-infer",
                                           initializer=torch.set_num_threads, initargs=(cfg.threads,))
        limits = dict(max_connections=cfg.max_connections, max_concurrent_inferences=cfg.max_concurrent_inferences,
                      max_frame_bytes=cfg.max_frame_bytes)
        self.metadata_frame = codec.packb(dict(served.metadata(), limits=limits))
        self.open_connections = 0
        self.server = None

    @property
    def port(self) -> int:
        return self.server.sockets[0].getsockname()[1]

    async def start(self) -> None:
        if not is_loopback(self.cfg.host):
            key = "an API key is required" if self.cfg.api_key else "NO API key is set (pass --api-key)"
            print(f"scvla serve: warning: binding {self.cfg.host} makes the policy reachable from the network; "
                  f"{key}", file=sys.stderr, flush=True)
        # compression off (openpi's client asks for none; arrays do not deflate); max_size bounds each frame
        self.server = await serve(self._handle, self.cfg.host, self.cfg.port, process_request=self._check_request,
                                  max_size=self.cfg.max_frame_bytes, compression=None)

    async def close(self) -> None:
        if self.server is not None:
            self.server.close()
            await self.server.wait_closed()
        self.executor.shutdown(wait=True, cancel_futures=True)

    # -- handshake: health check and API key, before any websocket frame ----------------------------
    def _check_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path == HEALTH_PATH:
            return connection.respond(HTTPStatus.OK, "OK\n")
        if self.cfg.api_key is not None:
            got = request.headers.get("Authorization", "")
            if not hmac.compare_digest(got.encode(), f"Api-Key {self.cfg.api_key}".encode()):
                reason = "missing" if not got else "wrong"
                return connection.respond(HTTPStatus.UNAUTHORIZED,
                                          f"{reason} API key: send the header 'Authorization: Api-Key <key>'\n")
        return None

    # -- one connection ---------------------------------------------------------------------------
    async def _handle(self, ws: ServerConnection) -> None:
        if self.open_connections >= self.cfg.max_connections:  # checked and counted without an await between
            await ws.close(CLOSE_TRY_AGAIN_LATER, f"server busy: {self.cfg.max_connections} connections open "
                                                  "(its --max-connections); try again later")
            return
        self.open_connections += 1
        session = self.served.new_session()
        try:
            await ws.send(self.metadata_frame)
            async for frame in ws:
                await ws.send(await self._reply(session, frame))
        except ConnectionClosed:
            pass  # the client left, possibly mid-request: its reply is dropped, nothing else is affected
        finally:
            self.open_connections -= 1

    async def _reply(self, session: Session, frame: bytes | str) -> bytes:
        t0 = time.perf_counter()
        try:
            msg = codec.unpackb(frame)
            if isinstance(msg, dict) and P.CONTROL in msg:
                cmd, seed = P.check_control(msg)
                if cmd == P.RESET:
                    session.reset()
                else:
                    session.reseed(seed)
                return codec.packb({P.OK: True})
            obs = P.check_observation(msg, self.served.fields)
        except (codec.WireError, P.ProtocolError) as e:
            return codec.packb({P.ERROR: str(e)})
        t1 = time.perf_counter()

        def timed_step() -> tuple[dict, float, float]:
            started = time.perf_counter()
            out = session.step(obs)
            return out, started, time.perf_counter()

        try:
            out, started, done = await asyncio.get_running_loop().run_in_executor(self.executor, timed_step)
        except Exception as e:  # a failing inference answers this request; the server goes on
            log.exception("inference failed")
            return codec.packb({P.ERROR: f"inference failed: {type(e).__name__}: {e}"})
        out[P.SERVER_TIMING] = {"decode_ms": (t1 - t0) * 1e3, "queue_ms": (started - t1) * 1e3,
                                "infer_ms": (done - started) * 1e3, "total_ms": (time.perf_counter() - t0) * 1e3}
        return codec.packb(out)


class ServerThread:
    """A `PolicyServer` on its own event loop in a background thread (tests, benchmarks, notebooks).

    with ServerThread(served, cfg) as s: ...  # s.uri is ws://host:port
    """

    def __init__(self, served: ServedPolicy, cfg: ServerConfig):
        self.server = PolicyServer(served, cfg)
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._run, name="scvla-serve", daemon=True)

    @property
    def uri(self) -> str:
        return ws_uri(self.server.cfg.host, self.server.port)

    def _run(self) -> None:
        async def main() -> None:
            self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
            try:
                await self.server.start()
            except BaseException as e:
                self._error = e
                self._ready.set()
                return
            self._ready.set()
            await self._stop.wait()
            await self.server.close()

        asyncio.run(main())

    def __enter__(self) -> "ServerThread":
        self._thread.start()
        self._ready.wait()
        if self._error is not None:
            raise ScvlaError(f"cannot serve on {self.server.cfg.host}:{self.server.cfg.port}: {self._error}")
        return self

    def __exit__(self, *exc) -> None:
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join()


def run_server(cfg: ServeConfig) -> None:
    """The `scvla serve` command: load, bind, print where, serve until Ctrl-C."""
    import os

    import torch

    if cfg.api_key is None and os.environ.get("SCVLA_API_KEY"):
        import dataclasses

        cfg = dataclasses.replace(cfg, api_key=os.environ["SCVLA_API_KEY"])
    device = resolve_device(cfg.device)
    torch.set_num_threads(cfg.threads)
    served = load_served(cfg.checkpoint, cfg.task, execute=cfg.execute, residual_scale=cfg.residual_scale,
                         device=device)

    async def main() -> None:
        server = PolicyServer(served, cfg)
        try:
            await server.start()
        except OSError as e:
            raise ScvlaError(f"cannot bind {cfg.host}:{cfg.port} ({e.strerror}): pick another --port") from None
        uri = ws_uri(cfg.host, server.port)
        print(f"scvla serve: {served.kind} policy for {served.task} on {uri} ({device.type}, chunk "
              f"{served.chunk_length} x 7, execute {served.execute}; health: "
              f"{uri.replace('ws://', 'http://')}{HEALTH_PATH}); Ctrl-C stops", flush=True)
        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):  # Ctrl-C, or a service manager stopping us
            asyncio.get_running_loop().add_signal_handler(sig, stop.set)
        try:
            await stop.wait()
        finally:
            await server.close()
        print("scvla serve: stopped", file=sys.stderr)

    asyncio.run(main())
