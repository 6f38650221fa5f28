"""A policy server that speaks openpi's websocket protocol, for the tap tests and ``bench tap``.

It behaves as ``openpi.serving.websocket_policy_server.WebsocketPolicyServer`` does: on connect it
sends the metadata map; each binary frame is an observation (``openpi_client.msgpack_numpy``),
answered with the packed map the policy returns; an exception in the policy is answered with the
traceback as a text frame and a close with code 1011; ``GET /healthz`` is answered 200 "OK\\n"
from ``process_request``; no compression, no size limit. What it serves is a plain function
``policy(obs) -> dict`` (deterministic in the tests: no timing field is added), so a test can
compare a direct connection with one through a tap frame for frame. Loopback only.

Needs ``websockets`` and ``openpi-client`` (the dev extra).
"""

from __future__ import annotations

import asyncio
import http
import threading
import traceback
from typing import Any, Callable


class OpenpiProtocolServer:
    """``with OpenpiProtocolServer(policy, metadata) as server: server.url`` (a free port)."""

    def __init__(self, policy: Callable[[dict], dict], metadata: dict | None = None, host: str = "127.0.0.1",
                 port: int = 0) -> None:
        self.policy = policy
        self.metadata = dict(metadata or {})
        self.host, self.port = host, port
        self.received: list[bytes] = []   # every observation frame, as it arrived
        self.requests: list[tuple[str, dict]] = []  # (path, headers) of every websocket handshake
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def start(self, timeout: float = 10.0) -> "OpenpiProtocolServer":
        ready = threading.Event()
        failure: list[BaseException] = []

        def run() -> None:
            try:
                asyncio.run(self._serve(ready))
            except BaseException as exc:  # noqa: BLE001 - reported to the starting thread
                failure.append(exc)
                ready.set()

        self._thread = threading.Thread(target=run, name="openpi-protocol-server", daemon=True)
        self._thread.start()
        if not ready.wait(timeout) or failure:
            raise RuntimeError(f"the openpi-protocol server did not start: {failure[:1]}")
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            try:
                self._loop.call_soon_threadsafe(self._stop.set)
            except RuntimeError:
                pass
        if self._thread is not None:
            self._thread.join(10)

    def __enter__(self) -> "OpenpiProtocolServer":
        return self.start()

    def __exit__(self, *_: object) -> None:
        self.stop()

    async def _serve(self, ready: threading.Event) -> None:
        from websockets.asyncio.server import serve

        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        async with serve(self._handler, self.host, self.port, compression=None, max_size=None,
                         process_request=_health_check) as server:
            self.port = server.sockets[0].getsockname()[1]
            ready.set()
            await self._stop.wait()

    async def _handler(self, websocket: Any) -> None:
        import websockets
        from openpi_client import msgpack_numpy

        self.requests.append((websocket.request.path, dict(websocket.request.headers.raw_items())))
        packer = msgpack_numpy.Packer()
        await websocket.send(packer.pack(self.metadata))
        while True:
            try:
                frame = await websocket.recv()
                self.received.append(frame)
                obs = msgpack_numpy.unpackb(frame)
                await websocket.send(packer.pack(self.policy(obs)))
            except websockets.ConnectionClosed:
                return
            except Exception:  # noqa: BLE001 - what openpi's server does with a failing policy
                await websocket.send(traceback.format_exc())
                await websocket.close(code=1011, reason="Internal server error. Traceback included in previous frame.")
                return


def _health_check(connection: Any, request: Any) -> Any:
    if request.path == "/healthz":
        return connection.respond(http.HTTPStatus.OK, "OK\n")
    return None


def chunk_bank_policy(horizon: int, dim: int, steps: int = 64, seed: int = 0) -> Callable[[dict], dict]:
    """A policy answering observation ``step`` k with chunk ``k % steps`` of one synthetic episode
    (``bench.synthetic.random_walk_episode``), as float32, like a π0 response's ``actions``."""
    import numpy as np

    from .synthetic import random_walk_episode

    bank = random_walk_episode(np.random.default_rng(seed), steps, horizon, dim)
    return lambda obs: {"actions": bank[int(obs.get("step", 0)) % steps]}


def main(argv: list[str] | None = None) -> int:
    """``python -m actprobe.bench.openpi_server --port P --horizon H --dim D``: serve the chunk
    bank until SIGTERM / SIGINT (the ``bench tap`` server process; ready when /healthz answers)."""
    import argparse
    import signal

    ap = argparse.ArgumentParser(prog="python -m actprobe.bench.openpi_server")
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--dim", type=int, default=7)
    a = ap.parse_args(argv)
    server = OpenpiProtocolServer(chunk_bank_policy(a.horizon, a.dim), {"action_horizon": a.horizon}, port=a.port)
    stopped = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stopped.set())
    server.start()
    stopped.wait()
    server.stop()
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
