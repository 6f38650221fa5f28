"""``actprobe tap openpi``: a websocket proxy in front of an openpi policy server (DESIGN §12).

The robot's unmodified ``openpi_client.websocket_client_policy.WebsocketClientPolicy`` connects
to the tap instead of the policy server. For each connection the tap opens one to ``upstream``
(same path and query, the client's headers such as ``Authorization`` passed on) and forwards
every frame unchanged, both ways: the metadata frame the server sends on connect, the
observations, the responses, the text frame carrying a server traceback, and the close code and
reason. A plain HTTP GET (openpi answers ``GET /healthz`` from ``process_request`` with 200
"OK") is relayed to the server and its status, headers and body come back as the server sent
them; an upstream that cannot be reached is answered 502. A handshake the server refuses comes
back with the server's status and body.

Only after a response frame has been forwarded does the tap hand the pair (observation frame,
response frame) to its ``ChunkReporter``: on the reporter's thread the observation's ``prompt``
and ``actprobe/episode_end`` and the response's ``actions`` are read (``frames.top_level_fields``,
nothing else is decoded; the actions go through the project's array codec) and the chunk is
sent to the sidecar with ``Episode.send``. So the sidecar being slow, stopped or absent changes
nothing on the policy's path; the thin client replays an episode to a sidecar that restarts.

Robots: ``?robot=NAME`` in the client's URL (``WebsocketClientPolicy("ws://tap:8001/?robot=arm-1")``),
else ``--robot``, else the peer address (``127.0.0.1-50412``: new at every reconnect). Episodes:
the rules of ``reporter`` (new connection, new prompt, idle gap, the ``actprobe/episode_end``
observation key).

``--annotate`` is the one mode that alters a frame: each response gets an ``actprobe`` entry
``{p, p_max, alert, tau, step, fresh}`` appended to its top-level map (``frames.append_entry``:
the original entries' bytes are untouched). The tap waits up to ``annotate_budget_ms`` (from the
response's arrival) for that chunk's score (``fresh: true``); otherwise the entry carries the
newest score of the open episode (``fresh: false``; all None before the first score). This adds
up to the budget to every response.

Not passed on: websocket subprotocols and extensions (openpi uses neither; the tap offers no
compression, like openpi's server); ``wss://`` upstreams are supported, the tap itself listens
on plain ``ws://``.
"""

from __future__ import annotations

import asyncio
import http
import http.client
import logging
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from functools import partial
from typing import Any, Callable
from urllib.parse import parse_qs, urlsplit

from .. import protocol as proto
from ..client import ProbeClient, Score
from ..msgpack_numpy import decode_array
from ..protocol import DEFAULT_ENDPOINT, DEFAULT_PREFIX
from .frames import append_entry, top_level_fields
from .reporter import ACTIONS_KEY, OBS_EPISODE_END, PROMPT_KEY, ChunkReporter, EpisodeRules, Stream, Turn, turn_from_values

log = logging.getLogger("actprobe.tap")

ANNOTATION_KEY = "actprobe"
# Request headers that belong to one hop (or to the handshake websockets makes itself).
_HOP_HEADERS = frozenset((
    "host", "upgrade", "connection", "keep-alive", "te", "trailer", "transfer-encoding", "content-length",
    "proxy-authorization", "proxy-connection", "user-agent", "sec-websocket-key", "sec-websocket-version",
    "sec-websocket-extensions", "sec-websocket-protocol", "sec-websocket-accept",
))


class TapConfigError(ValueError):
    """A tap setting that cannot work; the message names it."""


@dataclass
class OpenpiTapConfig:
    """Settings of ``actprobe tap openpi`` (each field is the flag of the same name)."""

    upstream: str = "ws://127.0.0.1:8000"            # the openpi policy server
    listen: str = "127.0.0.1:8001"                   # HOST:PORT the robot connects to (port 0: any free one)
    connect: list[str] = field(default_factory=lambda: [DEFAULT_ENDPOINT])  # sidecar (or router) endpoints
    zenoh_config: str | None = None                  # a Zenoh config file for the client session
    prefix: str = DEFAULT_PREFIX
    robot: str | None = None                         # robot name when the URL has no ?robot= (else the peer address)
    stride: int = 5                                  # actions executed per chunk (openpi: replan_steps)
    task: str | None = None                          # task text when observations carry no prompt
    episode_timeout: int | None = None               # episode budget T in chunks, sent at step 0
    idle_gap: float = 10.0                           # seconds without a request that start a new episode (0: off)
    annotate: bool = False                           # add the "actprobe" entry to every response
    annotate_budget_ms: float = 2.0                  # how long a response may wait for its chunk's score
    max_pending: int = 256                           # chunks queued for the sidecar before new ones are dropped
    open_timeout: float = 10.0                       # seconds for the upstream handshake / health GET

    def __post_init__(self) -> None:
        parts = urlsplit(self.upstream)
        if parts.scheme not in ("ws", "wss") or not parts.hostname:
            raise TapConfigError(f"upstream must be a ws:// or wss:// URL with a host, got {self.upstream!r}")
        self.listen_address()
        if isinstance(self.connect, str):
            self.connect = [self.connect]
        if not self.connect:
            raise TapConfigError("connect needs at least one sidecar (or router) endpoint")
        if self.robot is not None:
            try:
                proto.check_key_chunk(self.robot, "robot")
            except proto.ProtocolError as exc:
                raise TapConfigError(str(exc)) from None
        if not (isinstance(self.annotate_budget_ms, (int, float)) and 0 <= self.annotate_budget_ms <= 10_000):
            raise TapConfigError(f"annotate_budget_ms must be within 0..10000, got {self.annotate_budget_ms!r}")
        if type(self.max_pending) is not int or self.max_pending < 1:
            raise TapConfigError(f"max_pending must be an integer >= 1, got {self.max_pending!r}")
        if not (isinstance(self.open_timeout, (int, float)) and self.open_timeout > 0):
            raise TapConfigError(f"open_timeout must be > 0 seconds, got {self.open_timeout!r}")
        try:
            self.rules()
        except ValueError as exc:
            raise TapConfigError(str(exc)) from None

    def rules(self) -> EpisodeRules:
        return EpisodeRules(stride=self.stride, idle_gap=self.idle_gap, task=self.task,
                            episode_timeout=self.episode_timeout)

    def listen_address(self) -> tuple[str, int]:
        host, sep, port = self.listen.rpartition(":")
        host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
        if not sep or not host or not port.isdigit() or int(port) > 65535:
            raise TapConfigError(f"listen must be HOST:PORT, got {self.listen!r}")
        return host, int(port)


def robot_name(query_robot: str | None, configured: str | None, peer: Any) -> str:
    """The connection's robot: ``?robot=`` if it is a valid name, else ``--robot``, else the peer
    address made a key chunk (``127.0.0.1:50412`` -> ``127.0.0.1-50412``)."""
    if query_robot:
        try:
            return proto.check_key_chunk(query_robot, "robot")
        except proto.ProtocolError as exc:
            log.warning("tap: ignoring ?robot=%r (%s)", query_robot, exc.message)
    if configured:
        return configured
    host, port = (peer[0], peer[1]) if isinstance(peer, (tuple, list)) and len(peer) >= 2 else (str(peer), "")
    name = "".join(c if c.isascii() and (c.isalnum() or c in "_.-") else "-" for c in f"{host}-{port}").strip("-")
    return name[:64] or "robot"


def openpi_turn(observation: bytes | str, response: bytes) -> Turn:
    """The ``Turn`` of one openpi request: the observation's prompt and episode marker, the
    response's actions (decoded by the project's array codec, which refuses unsafe arrays)."""
    obs = top_level_fields(observation, (PROMPT_KEY, OBS_EPISODE_END)) if isinstance(observation, bytes) else {}
    actions = top_level_fields(response, (ACTIONS_KEY,)).get(ACTIONS_KEY)
    if isinstance(actions, dict):
        actions = decode_array(actions)
    return turn_from_values(obs.get(PROMPT_KEY), obs.get(OBS_EPISODE_END), actions)


def annotation(score: Score | None, fresh: bool) -> dict:
    """The ``actprobe`` entry of an annotated response."""
    if score is None:
        return {"p": None, "p_max": None, "alert": None, "tau": None, "step": None, "fresh": False}
    return {"p": score.p, "p_max": score.p_max, "alert": score.alert, "tau": score.tau, "step": score.step,
            "fresh": fresh}


def _http_get(url: str, headers: list[tuple[str, str]], timeout: float) -> tuple[int, str, list[tuple[str, str]], bytes]:
    """One HTTP GET (blocking; run in a thread): status, reason, headers, body."""
    parts = urlsplit(url)
    conn_cls = http.client.HTTPSConnection if parts.scheme == "https" else http.client.HTTPConnection
    conn = conn_cls(parts.hostname, parts.port, timeout=timeout)
    try:
        path = parts.path or "/"
        conn.request("GET", path + (f"?{parts.query}" if parts.query else ""), headers=dict(headers))
        resp = conn.getresponse()
        return resp.status, resp.reason, list(resp.getheaders()), resp.read()
    finally:
        conn.close()


class OpenpiTap:
    """The proxy. ``serve()`` runs it in the caller's event loop until ``stop()``; ``start()`` runs
    it on a thread of its own (tests, embedding). ``close()`` also ends the open episodes and
    closes the Zenoh client when the tap made it."""

    def __init__(self, config: OpenpiTapConfig | None = None, client: ProbeClient | None = None) -> None:
        self.config = config or OpenpiTapConfig()
        self._own_client = client is None
        self.client = client if client is not None else ProbeClient(
            self.config.connect, prefix=self.config.prefix, zenoh_config_file=self.config.zenoh_config)
        self.reporter = ChunkReporter(self.client, self.config.rules(), max_pending=self.config.max_pending,
                                      on_alert=self._on_alert)
        self.address: tuple[str, int] | None = None
        self._stats: Counter[str] = Counter()
        self._stats_lock = threading.Lock()
        self._upstreams: dict[Any, Any] = {}  # handshaking client connection -> its upstream connection
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self._closed = False

    # ---- lifecycle ------------------------------------------------------------------------------
    async def serve(self, on_ready: Callable[["OpenpiTap"], Any] | None = None) -> None:
        """Listen and proxy until ``stop()``; ``on_ready`` is called once the port is open."""
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        host, port = self.config.listen_address()
        async with serve(self._handle, host, port, process_request=self._process_request, compression=None,
                         max_size=None, server_header=None) as server:
            self.address = server.sockets[0].getsockname()[:2]
            if on_ready is not None:
                on_ready(self)
            await self._stop.wait()

    def stop(self) -> None:
        """Stop listening and close the connections (thread-safe)."""
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(stop.set)
            except RuntimeError:  # the loop has just closed
                pass

    def start(self, timeout: float = 10.0) -> "OpenpiTap":
        """Serve on a background thread; returns once listening (``address`` is set)."""
        ready = threading.Event()
        failure: list[BaseException] = []

        def run() -> None:
            try:
                asyncio.run(self.serve(lambda _tap: ready.set()))
            except BaseException as exc:  # noqa: BLE001 - reported to the starting thread
                failure.append(exc)
                ready.set()

        self._thread = threading.Thread(target=run, name="actprobe-tap-openpi", daemon=True)
        self._thread.start()
        if not ready.wait(timeout):
            raise TimeoutError(f"the tap did not start listening within {timeout} s")
        if failure:
            raise failure[0]
        return self

    def close(self) -> None:
        """Stop, end every open episode, close the client if the tap opened it."""
        if self._closed:
            return
        self._closed = True
        self.stop()
        if self._thread is not None:
            self._thread.join(10)
        self.reporter.close()
        if self._own_client:
            self.client.close()

    def __enter__(self) -> "OpenpiTap":
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    @property
    def url(self) -> str:
        """``ws://HOST:PORT`` of the tap once it listens."""
        if self.address is None:
            raise RuntimeError("the tap is not listening")
        host, port = self.address
        return f"ws://{f'[{host}]' if ':' in host else host}:{port}"

    def stats(self) -> dict[str, int]:
        """The proxy's counters (connections, observations, responses, http_relayed, ...) and the
        reporter's (chunks_sent, scores, episodes_opened, dropped, ...)."""
        with self._stats_lock:
            own = dict(self._stats)
        return {**own, **self.reporter.stats()}

    def _count(self, what: str, n: int = 1) -> None:
        with self._stats_lock:
            self._stats[what] += n

    def _on_alert(self, alert: Any) -> None:
        log.warning("ALERT robot %s episode %s step %d: p_max %.3f >= tau %.3f (%s)", alert.robot, alert.episode,
                    alert.step, alert.p_max, alert.tau, alert.task)

    # ---- handshake ------------------------------------------------------------------------------
    def _upstream_url(self, path: str, scheme: str | None = None) -> str:
        base = self.config.upstream.rstrip("/")
        if scheme is not None:
            base = scheme + base[base.index(":"):]
        return base + (path if path.startswith("/") else "/" + path)

    @staticmethod
    def _forwarded_headers(request) -> list[tuple[str, str]]:
        return [(k, v) for k, v in request.headers.raw_items() if k.lower() not in _HOP_HEADERS]

    async def _process_request(self, connection, request):
        from websockets.datastructures import Headers
        from websockets.exceptions import InvalidHandshake, InvalidStatus
        from websockets.http11 import Response
        from websockets.asyncio.client import connect

        def relay(status: int, reason: str, headers, body: bytes) -> Response:
            kept = [(k, v) for k, v in headers if k.lower() not in _HOP_HEADERS and k.lower() != "date"]
            out = Headers([("Date", _http_date()), *kept, ("Content-Length", str(len(body))), ("Connection", "close")])
            return Response(status, reason, out, body)

        if request.headers.get("Upgrade", "").lower() != "websocket":
            # a plain HTTP request (openpi's GET /healthz): the server answers it, not the tap
            url = self._upstream_url(request.path, "https" if self.config.upstream.startswith("wss") else "http")
            try:
                status, reason, headers, body = await asyncio.to_thread(
                    _http_get, url, self._forwarded_headers(request), self.config.open_timeout)
            except (OSError, http.client.HTTPException) as exc:
                self._count("upstream_unreachable")
                return connection.respond(http.HTTPStatus.BAD_GATEWAY, f"actprobe tap: upstream {url} unreachable: {exc}\n")
            self._count("http_relayed")
            return relay(status, reason, headers, body)

        url = self._upstream_url(request.path)
        user_agent = request.headers.get("User-Agent")
        try:
            upstream = await connect(url, additional_headers=self._forwarded_headers(request), compression=None,
                                     max_size=None, open_timeout=self.config.open_timeout,
                                     user_agent_header=user_agent)
        except InvalidStatus as exc:  # the server refused the handshake: its answer goes back as is
            r = exc.response
            self._count("handshakes_refused_upstream")
            return relay(r.status_code, r.reason_phrase, list(r.headers.raw_items()), bytes(r.body or b""))
        except (OSError, asyncio.TimeoutError, InvalidHandshake) as exc:
            self._count("upstream_unreachable")
            return connection.respond(http.HTTPStatus.BAD_GATEWAY, f"actprobe tap: upstream {url} unreachable: {exc}\n")
        self._upstreams[connection] = upstream
        asyncio.ensure_future(self._reap(connection))
        return None

    async def _reap(self, connection) -> None:
        """Close an upstream connection whose client never completed its handshake."""
        await connection.wait_closed()
        upstream = self._upstreams.pop(connection, None)
        if upstream is not None:
            await upstream.close()

    # ---- one connection -------------------------------------------------------------------------
    async def _handle(self, client) -> None:
        upstream = self._upstreams.pop(client, None)
        if upstream is None:
            return
        query = parse_qs(urlsplit(client.request.path).query)
        robot = robot_name((query.get("robot") or [None])[0], self.config.robot, client.remote_address)
        peer = client.remote_address
        stream = self.reporter.open_stream(robot, meta={"source": "actprobe tap openpi",
                                                        "peer": f"{peer[0]}:{peer[1]}" if peer else None})
        self._count("connections")
        log.info("tap: %s connected as robot %s", peer, robot)
        observations: deque = deque()  # forwarded observations waiting for their response, oldest first
        pumps = {asyncio.ensure_future(self._pump_requests(client, upstream, observations)),
                 asyncio.ensure_future(self._pump_responses(upstream, client, observations, stream))}
        try:
            done, rest = await asyncio.wait(pumps, return_when=asyncio.FIRST_COMPLETED)
            closed = next(iter(done)).result()
            await _close_like(upstream if closed is client else client, closed)
            for task in rest:
                task.cancel()
            await asyncio.gather(*rest, return_exceptions=True)
        finally:
            self.reporter.close_stream(stream)
            await upstream.close()
            log.info("tap: %s (robot %s) disconnected", peer, robot)

    async def _pump_requests(self, client, upstream, observations: deque):
        """Client -> server; returns the connection that closed."""
        from websockets.exceptions import ConnectionClosed

        try:
            async for frame in client:
                observations.append(frame)  # before the send: its response may come back at once
                try:
                    await upstream.send(frame)
                except ConnectionClosed:
                    return upstream
                self._count("observations")
        except ConnectionClosed:
            pass
        return client

    async def _pump_responses(self, upstream, client, observations: deque, stream: Stream):
        """Server -> client, the metadata frame first; each later frame answers the oldest
        observation. Returns the connection that closed."""
        from websockets.exceptions import ConnectionClosed

        metadata = True
        try:
            async for frame in upstream:
                arrived = time.monotonic()
                observation = None if metadata or not observations else observations.popleft()
                scored = not metadata and isinstance(frame, bytes)
                metadata = False
                if scored and self.config.annotate:
                    frame = await self._annotate(frame, observation, stream, arrived)
                try:
                    await client.send(frame)
                except ConnectionClosed:
                    return client
                if scored:
                    self._count("responses")
                    if not self.config.annotate:
                        self.reporter.submit(stream, partial(openpi_turn, observation, frame), arrived)
        except ConnectionClosed:
            pass
        return upstream

    async def _annotate(self, frame: bytes, observation, stream: Stream, arrived: float) -> bytes:
        loop = asyncio.get_running_loop()
        waiter = loop.create_future()

        def on_score(score: Score | None) -> None:  # worker or Zenoh thread: hand over, never block
            try:
                loop.call_soon_threadsafe(_resolve, waiter, score)
            except RuntimeError:  # the loop closed meanwhile
                pass

        self.reporter.submit(stream, partial(openpi_turn, observation, frame), arrived, on_score)
        remaining = self.config.annotate_budget_ms / 1e3 - (time.monotonic() - arrived)
        score = None
        if remaining > 0:
            try:
                score = await asyncio.wait_for(waiter, remaining)
            except asyncio.TimeoutError:
                pass
        elif waiter.done():
            score = waiter.result()
        fresh = score is not None
        try:
            out = append_entry(frame, ANNOTATION_KEY, annotation(score if fresh else stream.latest, fresh))
        except ValueError:  # not a map: passed on unchanged
            return frame
        self._count("annotated_fresh" if fresh else "annotated_latest")
        return out


def _resolve(waiter: asyncio.Future, score: Score | None) -> None:
    if not waiter.done():
        waiter.set_result(score)


def _http_date() -> str:
    import email.utils

    return email.utils.formatdate(usegmt=True)


async def _close_like(dst, src) -> None:
    """Close ``dst`` the way ``src`` was closed: the same code and reason, no status if ``src``
    sent none, and an abrupt end (no close frame: 1006 at the other end) if ``src`` ended so."""
    received = src.protocol.close_rcvd
    if received is None and src.protocol.close_sent is None:
        dst.transport.abort()
        return
    if received is None:  # we closed src ourselves (server shutdown): pass on what we sent
        received = src.protocol.close_sent
    if received.code == 1005:
        await dst.close(code=None)  # type: ignore[arg-type]  # an empty close frame, like src's
    else:
        await dst.close(received.code, received.reason)
