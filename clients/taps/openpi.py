"""``actprobe tap openpi``: a proxy in front of an openpi policy server (DESIGN §12).

The robot's unmodified ``openpi_client.websocket_client_policy.WebsocketClientPolicy`` connects
to the tap instead of the policy server. The tap is a byte relay: for each connection it opens
one to ``upstream`` and copies the bytes both ways as they come, the client's HTTP request
(path, query and headers such as ``Authorization`` included) and the server's answer too. So
every frame passes unchanged, masks included: the metadata frame the server sends on connect,
the observations, the responses, the text frame with a server traceback, pings, and the close
frames with their codes and reasons; and a plain HTTP request (openpi answers ``GET /healthz``
from ``process_request`` with 200 "OK") is answered by the server itself, as is a handshake the
server refuses. Only an upstream that cannot be reached is answered by the tap, 502, and a
connection past ``max_connections`` in all or ``max_connections_per_peer`` from one address, 503.

Beside the copy, the tap reads the websocket frames of both directions (``frames.FrameScanner``;
after a ``101`` only). Of each observation it reads ``prompt`` and ``actprobe/episode_end``,
once the observation has been forwarded; of each response, after it has been forwarded, the
``actions`` (``frames.top_level_fields``: nothing else is decoded, images are skipped). The
three values go through a pipe to the tap's reporter process (``reporter_process``), which
decodes the actions with the project's array codec and sends the chunk with ``Episode.send``.
The proxy's process holds no Zenoh session and never waits for the pipe, so the sidecar being
slow, stopped or absent changes nothing on the policy's path; the thin client replays an episode
to a sidecar that restarts. Server frames are forwarded whole (a frame is passed on once its
last byte is in), client frames as their bytes arrive; the server's close goes on behind all it
sent (frames waiting for a score, the start of a frame it cut). Reading has a budget per connection
(``READ_BURST`` steps at once, ``READ_RATE`` a second; a step is a frame or a msgpack value):
past it, or at a message over ``MAX_READ`` bytes, the connection is passed on unread for the
rest of its life (server bytes as they come), so no robot's or server's frames can hold the
event loop every connection shares, or the tap's memory.

Robots: ``?robot=NAME`` in the client's URL (``WebsocketClientPolicy("ws://tap:8001/?robot=arm-1")``),
else ``--robot``, else the peer address (``127.0.0.1-50412``: new at every reconnect). Episodes:
the rules of ``reporter`` (new connection, new prompt, idle gap, the ``actprobe/episode_end``
observation key).

``--annotate`` is the one mode that alters a frame: each response gets an ``actprobe`` entry
``{p, p_max, alert, tau, step, fresh}`` appended to its top-level map (``frames.append_entry``:
the original entries' bytes are untouched; the frame is re-framed with the new length). The tap
waits up to ``annotate_budget_ms`` (from the response's arrival) for that chunk's score
(``fresh: true``); otherwise the entry carries the newest score of the open episode (``fresh:
false``; all None before the first score). This adds up to the budget to every response.

Not read (passed on, not scored): compressed messages (permessage-deflate; openpi negotiates
none) and text messages. ``wss://`` upstreams are supported; the tap itself listens on plain TCP.
When the tap stops it sends each robot a close frame (1001) and closes both sides.
"""

from __future__ import annotations

import asyncio
import dataclasses
import http
import ipaddress
import logging
import ssl
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any, Callable
from urllib.parse import parse_qs, urlsplit

from .. import protocol as proto
from ..protocol import DEFAULT_ENDPOINT, DEFAULT_PREFIX
from .frames import (OP_BINARY, OP_CLOSE, Budget, FrameScanner, OverBudget, View, append_entry, encode_frame,
                     top_level_fields)
from .reporter import ACTIONS_KEY, OBS_EPISODE_END, PROMPT_KEY, EpisodeRules
from .reporter_process import ReporterConfig, ReporterLink

log = logging.getLogger("actprobe.tap")

ANNOTATION_KEY = "actprobe"
HEAD_LIMIT = 1 << 20  # the longest HTTP head accepted
CLOSE_TIMEOUT = 10.0  # seconds the other direction may go on once one has ended
# Reading steps (a frame, a msgpack value) one connection may take at once and per second, past
# which it is passed on unread: 1-2 µs each on the one event loop every robot shares, so the
# burst is the longest any connection can hold the others up (18-22 ms measured, 2 cores, load 6),
# and the rate its share of the loop (10-20 %). An openpi request takes about 60 steps (arrays are
# one bin value), so the rate reads a robot asking up to ~1,600 times a second; at 20,000 a
# simulated policy's fast loop (~1,000 a second) was cut unread after 300 requests. A 128 x 64
# chunk sent as nested lists takes 8,320.
READ_BURST = 10_000
READ_RATE = 100_000
MAX_READ = 64 << 20  # the largest message read (held whole until its end): openpi's observations are a few MB
# The largest prompt, marker or actions value read (encoded): past it the turn is not reported.
# A default sidecar takes no chunk message over 1 MiB, task included, nor actions over 128 x 64.
MAX_VALUE = proto.MAX_PAYLOAD
PENDING_OBSERVATIONS = 16  # observations read and not answered yet, kept per connection (openpi: 1)
# With --annotate, the server bytes of one connection waiting for their annotation: past this the
# server is not read until half have gone on to the robot (the server waits on TCP). Unbounded, a
# server pushing responses nobody asked for grew the tap to 0.6-1.3 GB, and the event loop every
# robot shares held other robots' responses up to 0.9 s (attack runs).
ANNOTATE_QUEUE_BYTES = 8 << 20
# A refused connection is read (the bytes dropped) for REFUSE_LINGER seconds at most: it gets its
# 503 and our EOF once its request head is in (websockets' client fails on an answer that comes
# before its request is sent), then it has until then to close (closing a socket with bytes unread
# would reset it, and the client could lose the 503). At most REFUSING connections linger so;
# past that (a flood) a refused connection is closed at once, with no answer.
REFUSE_LINGER = 1.0
REFUSING = 64


class TapConfigError(ValueError):
    """A tap setting that cannot work; the message names it."""


@dataclass
class OpenpiTapConfig:
    """Settings of ``actprobe tap openpi`` (each field is the flag of the same name)."""

    upstream: str = "ws://127.0.0.1:8000"            # the openpi policy server
    listen: str = "127.0.0.1:8001"                   # HOST:PORT the robot connects to (port 0: any free one)
    connect: list[str] | None = None  # sidecar (or router) endpoints; None: the zenoh_config file's, else the default
    zenoh_config: str | None = None                  # a Zenoh config file for the client session
    prefix: str = DEFAULT_PREFIX
    robot: str | None = None                         # robot name when the URL has no ?robot= (else the peer address)
    stride: int = 5                                  # actions executed per chunk (openpi: replan_steps)
    task: str | None = None                          # task text when observations carry no prompt
    episode_timeout: int | None = None               # episode budget T in chunks, sent at step 0
    idle_gap: float = 10.0                           # seconds without a request that start a new episode (0: off)
    max_chunks: int = EpisodeRules.max_chunks        # chunks an episode holds before the next opens (0: no limit)
    annotate: bool = False                           # add the "actprobe" entry to every response
    annotate_budget_ms: float = 2.0                  # how long a response may wait for its chunk's score
    max_pending: int = 256                           # chunks queued for the sidecar before new ones are dropped
    head_timeout: float = 2.0                        # seconds a new connection has to send its request head
    open_timeout: float = 10.0                       # seconds for the upstream connection and its answer
    max_connections: int = 64                        # connections open at once, all peers together (past it: 503)
    max_connections_per_peer: int = 8                # connections open at once from one peer address (past it: 503)

    def __post_init__(self) -> None:
        parts = urlsplit(self.upstream)
        if parts.scheme not in ("ws", "wss") or not parts.hostname:
            raise TapConfigError(f"upstream must be a ws:// or wss:// URL with a host, got {self.upstream!r}")
        try:
            parts.port  # noqa: B018 - it raises for a port that is not a number within 0..65535
        except ValueError as exc:
            raise TapConfigError(f"upstream {self.upstream!r}: {exc}") from None
        self.listen_address()
        if isinstance(self.connect, str):
            self.connect = [self.connect]
        if self.connect is None and self.zenoh_config is None:
            self.connect = [DEFAULT_ENDPOINT]
        if self.connect is not None and not self.connect:
            raise TapConfigError("connect needs at least one sidecar (or router) endpoint")
        # checked here: the reporter process opens the session later, and a setting that fails
        # there had it crash and restart every second, for good, with nothing monitored
        from ..client import client_zenoh_config
        from ..session import zenoh_reason

        try:
            client_zenoh_config(self.connect, self.zenoh_config)
        except Exception as exc:  # noqa: BLE001 - zenoh's ZError: a malformed endpoint, a file it cannot read
            raise TapConfigError(f"the sidecar connection settings do not work (connect {self.connect}, zenoh_config "
                                 f"{self.zenoh_config!r}): {zenoh_reason(exc)}") from None
        if self.robot is not None:
            try:
                proto.check_key_chunk(self.robot, "robot")
            except proto.ProtocolError as exc:
                raise TapConfigError(str(exc)) from None
        if not (isinstance(self.annotate_budget_ms, (int, float)) and 0 <= self.annotate_budget_ms <= 10_000):
            raise TapConfigError(f"annotate_budget_ms must be within 0..10000, got {self.annotate_budget_ms!r}")
        for name in ("max_pending", "max_connections", "max_connections_per_peer"):
            if type(getattr(self, name)) is not int or getattr(self, name) < 1:
                raise TapConfigError(f"{name} must be an integer >= 1, got {getattr(self, name)!r}")
        for name in ("head_timeout", "open_timeout"):
            if not (isinstance(getattr(self, name), (int, float)) and getattr(self, name) > 0):
                raise TapConfigError(f"{name} must be > 0 seconds, got {getattr(self, name)!r}")
        try:
            self.rules()
        except ValueError as exc:
            raise TapConfigError(str(exc)) from None

    def rules(self) -> EpisodeRules:
        return EpisodeRules(stride=self.stride, idle_gap=self.idle_gap, task=self.task,
                            episode_timeout=self.episode_timeout, max_chunks=self.max_chunks)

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
            log.warning("tap: ignoring ?robot=%s (%s)", proto.short(query_robot), exc.message)
    if configured:
        return configured
    host, port = (peer[0], peer[1]) if isinstance(peer, (tuple, list)) and len(peer) >= 2 else (str(peer), "")
    name = "".join(c if c.isascii() and (c.isalnum() or c in "_.-") else "-" for c in f"{host}-{port}").strip("-")
    return name[:64] or "robot"


def query_robot(target: str) -> str | None:
    """The ``robot`` of a request target's query. None without one, and for a target that
    ``urlsplit`` refuses (``//[``: "Invalid IPv6 URL"), which a server may still take as a path."""
    try:
        query = urlsplit(target).query
    except ValueError:
        return None
    return (parse_qs(query).get("robot") or [None])[0]


def observation_fields(payload: bytes | View, budget: Budget | None = None) -> dict:
    """What the reporter needs of an observation: its prompt and ``actprobe/episode_end``."""
    obs = top_level_fields(payload, (PROMPT_KEY, OBS_EPISODE_END), budget, MAX_VALUE)
    return {"prompt": obs.get(PROMPT_KEY), "end": obs.get(OBS_EPISODE_END)}


def response_fields(payload: bytes | View, budget: Budget | None = None) -> dict:
    """What the reporter needs of a response: its ``actions``, still the ndarray map (the
    reporter decodes it with the project's array codec)."""
    return {"actions": top_level_fields(payload, (ACTIONS_KEY,), budget, MAX_VALUE).get(ACTIONS_KEY)}


def annotation(score: dict | None, fresh: bool) -> dict:
    """The ``actprobe`` entry of an annotated response (``score``: ``reporter_process.piped_score``)."""
    if score is None:
        return {"p": None, "p_max": None, "alert": None, "tau": None, "step": None, "fresh": False}
    return {**score, "fresh": fresh}


def http_response(status: int, text: str, headers: str = "") -> bytes:
    """A complete plain-text HTTP/1.1 response that closes the connection (``headers``: more
    header lines, each ending in CRLF)."""
    body = text.encode()
    return (f"HTTP/1.1 {status} {http.HTTPStatus(status).phrase}\r\nContent-Type: text/plain; charset=utf-8\r\n"
            f"Content-Length: {len(body)}\r\n{headers}Connection: close\r\n\r\n").encode() + body


def peer_host(transport: asyncio.BaseTransport) -> str:
    """The address a connection comes from, without its port, as ``peer_group`` writes it: what
    the per-peer cap counts."""
    peer = transport.get_extra_info("peername")
    return peer_group(str(peer[0]) if isinstance(peer, (tuple, list)) and peer else str(peer))


def peer_group(address: str) -> str:
    """What one peer is, for the per-peer cap: its IP address, written one way. An IPv4 address
    mapped into IPv6 (``::ffff:a.b.c.d``, a dual-stack socket's view of an IPv4 peer) is that
    IPv4 address, and an IPv6 zone (``fe80::1%eth0``) is dropped. IPv6 addresses are not grouped
    by their /64: robots on one lab network share a /64 (SLAAC), so a /64 cap would refuse the
    ninth robot of a LAN; a host with many addresses is held by the total cap instead. Anything
    that is not an IP address (a Unix socket's name) is kept as it is."""
    try:
        ip = ipaddress.ip_address(address.split("%", 1)[0])
    except ValueError:
        return address
    if ip.version == 6 and ip.ipv4_mapped is not None:
        return str(ip.ipv4_mapped)
    return str(ip)


@dataclass
class Request:
    """The head of the client's HTTP request: what the tap needs of it."""

    method: str
    target: str
    headers: dict[str, str]  # lower-case names, the first value of each

    @classmethod
    def parse(cls, head: bytes) -> "Request | None":
        lines = head.decode("latin-1").split("\r\n")
        parts = lines[0].split(" ")
        if len(parts) != 3 or not parts[2].startswith("HTTP/"):
            return None
        headers: dict[str, str] = {}
        for line in lines[1:]:
            name, sep, value = line.partition(":")
            if sep:
                headers.setdefault(name.strip().lower(), value.strip())
        return cls(parts[0], parts[1], headers)

    @property
    def upgrade(self) -> bool:
        return self.headers.get("upgrade", "").lower() == "websocket"


def _status(head: bytes) -> int:
    parts = head.split(b" ", 2)
    return int(parts[1]) if len(parts) > 1 and parts[1].isdigit() else 0


class OpenpiTap:
    """The proxy. ``serve()`` runs it in the caller's event loop until ``stop()``; ``start()`` runs
    it on a thread of its own (tests, embedding). The chunks go to the sidecar from a reporter
    process (``reporter_process``), started by ``serve()`` and ended (every open episode ended
    first) when it returns."""

    def __init__(self, config: OpenpiTapConfig | None = None) -> None:
        self.config = config or OpenpiTapConfig()
        c = self.config
        self.link = ReporterLink(ReporterConfig(connect=None if c.connect is None else list(c.connect), prefix=c.prefix, zenoh_config=c.zenoh_config,
                                                rules=dataclasses.asdict(c.rules()), max_pending=c.max_pending,
                                                annotate=c.annotate))
        up = urlsplit(c.upstream)
        self._upstream_host, self._upstream_port = up.hostname, up.port or (443 if up.scheme == "wss" else 80)
        self._upstream_path = up.path.rstrip("/")
        self._tls = ssl.create_default_context() if up.scheme == "wss" else None
        self.address: tuple[str, int] | None = None
        self._stats: Counter[str] = Counter()
        self._stats_lock = threading.Lock()
        self._connections: set[asyncio.Task] = set()  # one per connection accepted, until it is closed
        self._per_peer: Counter[str] = Counter()      # of those, how many each peer address holds
        self._refusing: set[asyncio.BaseTransport] = set()  # refused connections lingering (REFUSE_LINGER)
        self._websockets: dict[asyncio.Task, _Side] = {}  # the robot's side of each websocket
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self._closed = False

    # ---- lifecycle ------------------------------------------------------------------------------
    async def serve(self, on_ready: Callable[["OpenpiTap"], Any] | None = None) -> None:
        """Listen and proxy until ``stop()``; ``on_ready`` is called once the port is open."""
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        host, port = self.config.listen_address()
        await self.link.start()
        server = None
        try:
            def accept() -> _Side:
                side = _Side()
                side.on_accept = self._accepted
                return side

            server = await self._loop.create_server(accept, host, port)
            self.address = server.sockets[0].getsockname()[:2]
            if on_ready is not None:
                on_ready(self)
            await self._stop.wait()
        finally:
            if server is not None:
                server.close()
            going_away = encode_frame(OP_CLOSE, (1001).to_bytes(2, "big") + b"actprobe tap stopping")
            for side in list(self._websockets.values()):
                if side.transport is not None and not side.transport.is_closing():
                    side.transport.write(going_away)  # between whole frames: servers' are relayed whole
            for task in list(self._connections):
                task.cancel()
            for refused in list(self._refusing):
                refused.close()
            await asyncio.gather(*self._connections, return_exceptions=True)
            await self.link.close()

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
        """Stop and wait (from a thread other than the tap's); the open episodes are ended."""
        if self._closed:
            return
        self._closed = True
        self.stop()
        if self._thread is not None:
            self._thread.join(30)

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

    def wait_for_sidecar(self, timeout: float = 10.0) -> bool:
        """True once the reporter's Zenoh session sees a sidecar (it reports five times a second)."""
        end = time.monotonic() + timeout
        while not self.link.sidecars:
            if time.monotonic() > end:
                return False
            time.sleep(0.02)
        return True

    def stats(self) -> dict[str, int]:
        """The proxy's counters (connections, observations, responses, http_relayed, ...) and the
        reporter's (chunks_sent, scores, episodes_opened, dropped, ...; as of its last report)."""
        with self._stats_lock:
            own = Counter(self._stats)
        own.update(self.link.stats())
        return dict(own)

    def _count(self, what: str, n: int = 1) -> None:
        with self._stats_lock:
            self._stats[what] += n

    # ---- one connection -------------------------------------------------------------------------
    def _accepted(self, side: "_Side") -> None:
        host = peer_host(side.transport)
        refusal = self._over_cap(host)
        if refusal is not None:
            self._refuse(side, *refusal)
            return
        self._per_peer[host] += 1
        task = asyncio.ensure_future(self._handle(side))
        self._connections.add(task)
        task.add_done_callback(lambda t: self._finished(t, host))

    def _finished(self, task: asyncio.Task, host: str) -> None:
        self._connections.discard(task)
        self._per_peer[host] -= 1
        if not self._per_peer[host]:
            del self._per_peer[host]  # the counter holds only the peers connected now

    def _over_cap(self, host: str) -> tuple[str, str] | None:
        """(counter, reason) if a new connection from ``host`` would be past a cap, else None."""
        c = self.config
        if len(self._connections) >= c.max_connections:
            return "connections_refused_total", f"{c.max_connections} connections open (--max-connections)"
        if self._per_peer[host] >= c.max_connections_per_peer:
            return ("connections_refused_per_peer",
                    f"{c.max_connections_per_peer} connections from {host} open (--max-connections-per-peer)")
        return None

    def _refuse(self, side: "_Side", counter: str, reason: str) -> None:
        """Answer 503 and open nothing upstream: no upstream connection, no reading budget, no
        task, the bytes received only searched for the head's end; the open connections' traffic
        is not touched."""
        self._count(counter)
        transport = side.transport
        if len(self._refusing) >= REFUSING or not transport.can_write_eof():
            transport.close()
            return
        self._refusing.add(transport)
        answer = http_response(503, f"actprobe tap: busy, {reason}\n", "Retry-After: 1\r\n")
        seen = b""  # the last bytes received, for a head's end cut between two reads

        def received(data: bytes) -> None:
            nonlocal seen
            if side.eof_sent:
                return  # answered: the rest is dropped
            seen = seen[-3:] + data
            if b"\r\n\r\n" in seen:
                transport.write(answer)
                transport.write_eof()
                side.eof_sent = True  # so the client's own EOF closes the connection (``_close_if_done``)

        side.on_data = received
        linger = asyncio.get_running_loop().call_later(REFUSE_LINGER, transport.close)

        def gone(_lost: asyncio.Future) -> None:
            linger.cancel()
            self._refusing.discard(transport)

        side.lost.add_done_callback(gone)

    async def _handle(self, client: "_Side") -> None:
        upstream: _Side | None = None
        try:
            # Its own, short deadline: a connection still sending its head holds a place under the
            # caps, and 64 half-sent heads had held every place for the 10 s open timeout (new
            # robots refused 503 for that long, again at every reconnect: a review's run).
            head = await client.read_head(self.config.head_timeout)
            if head is None:
                return
            request = Request.parse(head)
            if request is None:
                client.transport.write(http_response(400, "actprobe tap: not an HTTP request\n"))
                return
            if self._upstream_path:  # --upstream ws://host:port/base: the request goes to /base/...
                first, sep, rest = head.partition(b"\r\n")
                method, target, version = first.split(b" ")
                head = b" ".join((method, self._upstream_path.encode() + target, version)) + sep + rest
            url = f"{self.config.upstream} ({self._upstream_host}:{self._upstream_port})"
            loop = asyncio.get_running_loop()
            try:
                _t, upstream = await asyncio.wait_for(loop.create_connection(
                    _Side, self._upstream_host, self._upstream_port, ssl=self._tls,
                    server_hostname=self._upstream_host if self._tls else None), self.config.open_timeout)
            except (OSError, asyncio.TimeoutError, ssl.SSLError) as exc:
                self._count("upstream_unreachable")
                client.transport.write(http_response(502, f"actprobe tap: upstream {url} unreachable: "
                                                          f"{exc or type(exc).__name__}\n"))
                return
            client.peer, upstream.peer = upstream, client
            upstream.transport.write(head)
            if not request.upgrade:
                self._count("http_relayed")
                await self._relay(client, upstream, upstream.transport.write, client.transport.write)
                return
            answer = await upstream.read_head(self.config.open_timeout)
            if answer is None:
                self._count("upstream_unreachable")
                client.transport.write(http_response(502, f"actprobe tap: upstream {url} sent no handshake answer\n"))
                return
            client.transport.write(answer)
            if _status(answer) != 101:
                self._count("handshakes_refused_upstream")
                await self._relay(client, upstream, upstream.transport.write, client.transport.write)
                return
            await self._relay_websocket(request, client, upstream)
        except asyncio.CancelledError:
            pass
        finally:
            for side in (client, upstream):
                if side is not None and side.transport is not None:
                    side.transport.close()

    async def _relay(self, client: "_Side", upstream: "_Side", to_upstream: Callable[[bytes], Any],
                     to_client: Callable[[bytes], Any]) -> None:
        """Relay until both connections are closed; once one is, the other gets ``CLOSE_TIMEOUT``."""
        client.start(to_upstream, upstream)
        upstream.start(to_client, client)
        done, rest = await asyncio.wait([client.lost, upstream.lost], return_when=asyncio.FIRST_COMPLETED)
        if rest:
            await asyncio.wait(rest, timeout=CLOSE_TIMEOUT)

    async def _relay_websocket(self, request: Request, client: "_Side", upstream: "_Side") -> None:
        peer = client.transport.get_extra_info("peername")
        robot = robot_name(query_robot(request.target), self.config.robot, peer)
        stream = self.link.open_stream(robot, {"source": "actprobe tap openpi",
                                               "peer": f"{peer[0]}:{peer[1]}" if peer else None})
        self._count("connections")
        log.info("tap: %s connected as robot %s", peer, robot)
        # fields of forwarded observations waiting for their response; a client that sends more
        # before any answer (or a server that never answers) makes the tap forget the oldest
        observations: deque = deque(maxlen=PENDING_OBSERVATIONS)
        requests, responses = FrameScanner(MAX_READ), FrameScanner(MAX_READ)
        send_up, send_client = upstream.transport.write, client.transport.write
        state = {"metadata": True, "unread": False}
        queue = _AnnotateQueue(upstream) if self.config.annotate else None
        budget = Budget(READ_BURST, READ_RATE)
        task = asyncio.current_task()

        def pass_unread(data: bytes) -> None:
            """Server bytes of a connection no longer read: on as they come, behind any queued frame."""
            if not data:
                return
            if queue is not None:
                queue.put((_Unread(data), None, None, False, 0.0), len(data))
            else:
                send_client(data)

        def server_ended(pass_end: Callable[[], None]) -> None:
            """The server's EOF or loss reaches the robot behind every byte before it: the start
            of a frame the close cut (the scanner's), and with --annotate the queued frames."""
            pass_unread(responses.rest())
            if queue is not None:
                queue.put((_End(pass_end), None, None, False, 0.0), 0)
            else:
                pass_end()

        def stop_reading(why: OverBudget, held: bytes = b"") -> None:
            """Over the reading budget: both directions pass on unread from now on, first the server
            bytes read and not passed on (``held``, a frame, and what the scanner holds)."""
            state["unread"] = True
            self._websockets.pop(task, None)  # server bytes now pass as they come: no close frame of ours
            requests.rest()
            pass_unread(held + responses.rest())
            self._count("connections_unread")
            log.warning("tap: %s (robot %s): %s; passed on unread from now on", peer, robot, why)

        def from_client(data: bytes) -> None:
            send_up(data)  # first: the bytes go on as they came, then they are read
            if state["unread"]:
                return
            asked = time.monotonic()
            budget.refill(asked)
            try:
                for frame in requests.feed(data, budget):
                    message = requests.message(frame)
                    if message is None:
                        continue
                    fields = None
                    if message.opcode == OP_BINARY and not message.compressed:
                        try:
                            fields = observation_fields(message.view(), budget)
                        except OverBudget:
                            raise
                        except Exception:  # noqa: BLE001 - not a msgpack map: passed on, read as no prompt
                            self._count("undecodable")
                    # when the request came: the idle gap is the robot's pause from the previous response
                    observations.append(None if fields is None else {**fields, "asked": asked})
                    self._count("observations")
            except OverBudget as exc:
                stop_reading(exc)

        def from_server(data: bytes) -> None:
            if state["unread"]:
                return pass_unread(data)
            arrived = time.monotonic()
            budget.refill(arrived)
            held = None  # a frame read and not passed on yet: it goes on as it came if reading stops
            try:
                for frame in responses.feed(data, budget):
                    held = frame
                    message = responses.message(frame)
                    answered, scored = None, False
                    if message is not None:
                        if not state["metadata"]:
                            answered = observations.popleft() if observations else None
                            scored = message.opcode == OP_BINARY and not message.compressed
                        state["metadata"] = False
                    if scored:
                        self._count("responses")  # before the robot can see it: counts are never behind
                    if queue is None:  # passed on before it is read: the response never waits for us
                        send_client(frame.raw)  # whole frames only, so ``serve`` can add a close frame
                        held = None
                    fields = self._fields(answered, message.view(), budget) if scored else None
                    if queue is not None:
                        queue.put((frame, message, fields, scored, arrived), len(frame.raw))
                        held = None
                    elif fields is not None:
                        self.link.submit(stream, fields, arrived)
            except OverBudget as exc:
                stop_reading(exc, b"" if held is None else held.raw)

        annotator = asyncio.ensure_future(self._annotate_in_order(queue, send_client, stream)) if queue else None
        upstream.on_end = server_ended
        self._websockets[task] = client
        try:
            await self._relay(client, upstream, from_client, from_server)
        finally:
            self._websockets.pop(task, None)
            if annotator is not None:
                annotator.cancel()
            self.link.close_stream(stream)
            log.info("tap: %s (robot %s) disconnected", peer, robot)

    async def _annotate_in_order(self, queue: "_AnnotateQueue", send_client: Callable[[bytes], Any], stream: int) -> None:
        while True:
            frame, message, fields, scored, arrived = await queue.get()
            if isinstance(frame, _End):
                frame.pass_end()
                continue
            if scored and len(message.frames) == 1:
                send_client(await self._annotated(frame, fields, stream, arrived))
                continue
            send_client(frame.raw)  # a fragmented response: passed on as it came, scored, not annotated
            if fields is not None:
                self.link.submit(stream, fields, arrived)

    def _fields(self, observation: dict | None, payload: bytes | View, budget: Budget | None = None) -> dict | None:
        try:
            return {**(observation or {}), **response_fields(payload, budget)}
        except OverBudget:
            raise
        except Exception:  # noqa: BLE001 - a response that is not a msgpack map: passed on, not scored
            self._count("undecodable")
            return None

    async def _annotated(self, frame, fields: dict | None, stream: int, arrived: float) -> bytes:
        waiter = None if fields is None else self.link.submit(stream, fields, arrived, want_score=True)
        score = None
        if waiter is not None:
            remaining = self.config.annotate_budget_ms / 1e3 - (time.monotonic() - arrived)
            try:
                score = await asyncio.wait_for(waiter, max(remaining, 0.0))
            except asyncio.TimeoutError:
                pass
        fresh = score is not None
        view = View(frame.view_parts())
        try:
            out = append_entry(view.read(0, view.size), ANNOTATION_KEY,
                               annotation(score if fresh else self.link.latest(stream), fresh))
        except ValueError:  # not a map: passed on unchanged
            return frame.raw
        self._count("annotated_fresh" if fresh else "annotated_latest")
        return encode_frame(OP_BINARY, out)


@dataclass
class _Unread:
    """Server bytes of a connection no longer read, in the annotator's queue like a frame."""

    raw: bytes


class _AnnotateQueue:
    """One connection's server frames waiting for their annotation, in order; past
    ANNOTATE_QUEUE_BYTES the server is not read until half of them have gone on."""

    def __init__(self, upstream: "_Side") -> None:
        self._items: asyncio.Queue = asyncio.Queue()
        self._upstream = upstream
        self.bytes = 0
        self._holding = False

    def put(self, item: tuple, size: int) -> None:
        self._items.put_nowait((item, size))
        self.bytes += size
        if not self._holding and self.bytes > ANNOTATE_QUEUE_BYTES:
            self._holding = True
            self._upstream.hold_reading("annotating")

    async def get(self) -> tuple:
        item, size = await self._items.get()
        self.bytes -= size
        if self._holding and self.bytes <= ANNOTATE_QUEUE_BYTES // 2:
            self._holding = False
            self._upstream.release_reading("annotating")
        return item


@dataclass
class _End:
    """The server's end, in the annotator's queue behind its last frames: passed on when reached."""

    pass_end: Callable[[], None]


class _Side(asyncio.Protocol):
    """One TCP connection of a relayed pair. Until ``start``, what it receives is kept (the HTTP
    heads are read from it); after, each chunk goes to ``on_data`` as it arrives. When its own
    writes back up it pauses reading the other side; its end (EOF) and loss are passed on."""

    def __init__(self) -> None:
        loop = asyncio.get_running_loop()
        self.transport: asyncio.Transport | None = None
        self.pending = bytearray()
        self.on_data: Callable[[bytes], Any] | None = None
        self.peer: _Side | None = None
        self.lost: asyncio.Future = loop.create_future()
        self.ended = False      # it sent its EOF (or is gone)
        self.eof_sent = False   # we passed the other side's EOF on to it
        self._waiter: asyncio.Future | None = None
        self.on_accept: Callable[[_Side], Any] | None = None
        self.on_end: Callable[[Callable[[], None]], Any] | None = None  # see ``_pass_end``
        self.writing_paused = False  # our transport's buffer is full: the other side is not read
        self._held = False           # not read: ``pending`` holds a head's worth already
        self._read_holds: set[str] = set()  # why this side is not read now ("peer_full", "annotating")

    def connection_made(self, transport) -> None:
        self.transport = transport
        if self.on_accept is not None:
            self.on_accept(self)

    def data_received(self, data: bytes) -> None:
        if self.on_data is not None:
            try:
                self.on_data(data)
            except Exception:  # noqa: BLE001 - a relay must not die of one chunk; the bytes went on first
                log.exception("tap: reading a chunk failed")
            return
        self.pending += data
        if len(self.pending) > HEAD_LIMIT and self.transport is not None:
            self._held = True  # bytes behind a head wait for the upstream's answer: no more until then
            self.transport.pause_reading()
        self._wake()

    def eof_received(self) -> bool:
        self.ended = True
        self._wake()
        if self.on_data is not None:
            self._pass_end(self._pass_eof)
        self._close_if_done()
        return True  # keep our writing side open: the other direction may go on (half-close)

    def _pass_end(self, action: Callable[[], None]) -> None:
        """Our EOF or loss goes to the other side: through ``on_end`` (which calls ``action`` once
        what it still holds of ours has gone on), else at once."""
        if self.on_end is not None:
            self.on_end(action)
        else:
            action()

    def _pass_eof(self) -> None:
        peer = self.peer
        if peer is None or peer.transport is None:
            return
        if peer.transport.can_write_eof() and not peer.transport.is_closing():
            peer.transport.write_eof()
            peer.eof_sent = True
            peer._close_if_done()
        else:
            peer.transport.close()

    def _pass_loss(self, exc: Exception | None) -> None:
        peer = self.peer
        if peer is None or peer.transport is None:
            return
        if exc is not None:
            peer.transport.abort()
        elif not peer.transport.is_closing():
            peer.transport.close()

    def _close_if_done(self) -> None:
        """Both directions of this connection have ended: close it."""
        if self.ended and self.eof_sent and self.transport is not None:
            self.transport.close()

    def connection_lost(self, exc: Exception | None) -> None:
        self.ended = True
        self._wake()
        if not self.lost.done():
            self.lost.set_result(exc)
        if self.on_data is not None:
            self._pass_end(lambda: self._pass_loss(exc))

    def hold_reading(self, why: str) -> None:
        """Stop reading this side until every reason given is released."""
        if not self._read_holds and self.transport is not None:
            self.transport.pause_reading()
        self._read_holds.add(why)

    def release_reading(self, why: str) -> None:
        if why not in self._read_holds:
            return
        self._read_holds.discard(why)
        if not self._read_holds and self.transport is not None and not self.transport.is_closing():
            self.transport.resume_reading()

    def pause_writing(self) -> None:
        self.writing_paused = True
        if self.peer is not None:
            self.peer.hold_reading("peer_full")

    def resume_writing(self) -> None:
        self.writing_paused = False
        if self.peer is not None:
            self.peer.release_reading("peer_full")

    def _wake(self) -> None:
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)

    async def read_head(self, timeout: float) -> bytes | None:
        """The bytes up to and including the first blank line; the rest stays pending. None if
        the connection ends first, the head is over ``HEAD_LIMIT`` or ``timeout`` passes."""
        deadline = time.monotonic() + timeout
        while True:
            end = self.pending.find(b"\r\n\r\n")
            if end >= 0:
                head = bytes(self.pending[: end + 4])
                del self.pending[: end + 4]
                return head
            remaining = deadline - time.monotonic()
            if self.ended or len(self.pending) > HEAD_LIMIT or remaining <= 0:
                return None
            self._waiter = asyncio.get_running_loop().create_future()
            try:
                await asyncio.wait_for(self._waiter, remaining)
            except asyncio.TimeoutError:
                return None

    def start(self, on_data: Callable[[bytes], Any], peer: "_Side") -> None:
        """Relay from now on: what is pending first, then every chunk as it comes."""
        self.peer = peer
        self.on_data = on_data
        if self.pending:
            data, self.pending = bytes(self.pending), bytearray()
            self.data_received(data)
        if self._held:  # read again, unless the other side cannot take more yet (it resumes us then)
            self._held = False
            if not peer.writing_paused and not self._read_holds and self.transport is not None:
                self.transport.resume_reading()
        if self.ended and self.lost.done():
            self.connection_lost(self.lost.result())
        elif self.ended:
            self.eof_received()
