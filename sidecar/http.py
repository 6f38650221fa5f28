"""``actprobe serve --http HOST:PORT``: what an operator's tools read over HTTP (DESIGN §13).

- ``/metrics``: Prometheus text format (``prometheus-client``), names ``actprobe_*``; see
  ``metric_families`` for the list. The end-to-end latency (chunk put -> score received) is
  measured by the client (``Score.latency_s``) and not reported to the sidecar, so there is no
  end-to-end histogram here: only the sidecar's own processing time, which it measures.
- ``/healthz``: 200 while the serving loop answers (alive), else 503.
- ``/readyz``: 200 when the model is loaded, the subscriptions are declared and the log is
  writable (or not configured); else 503. The JSON body lists every check and ``failed``.
- ``/``: the live fleet page (``sidecar/web/``, shipped as package data: no external asset),
  fed by ``/events`` (server-sent events) and ``/api/fleet`` (the same state as one JSON). These
  pages answer only a Host that is an IP address, localhost or an ``--http-allow-host`` name
  (``allowed_host``: DNS rebinding); the three above answer any. The pages with robots' data
  (``/``, ``/api/fleet``, ``/events``) ask for the ``--http-token-file`` token when there is one
  (``Authorization: Bearer``, or ``/?token=`` once, which sets a cookie the page's requests
  carry); without one they are served only when the server listens on a loopback address
  (``data_pages_open``): on ``0.0.0.0`` every robot's episodes, task texts and p had been open
  to anyone who reached the port. A reverse proxy on the same host makes every client look
  local, so the rule is the listening address, not the client's.

Threads: ``http.server`` answers each connection on its own thread (at most MAX_CONNECTIONS,
MAX_EVENT_STREAMS of them event streams; a request must arrive within REQUEST_DEADLINE, and a
write to a client that does not read gives up after SEND_TIMEOUT: docs/security.md, "Hostile
requests"), and those threads never read the serving state themselves. Every figure comes from
a snapshot taken ON the serving thread (``Sidecar.run_on_serving_thread``, which queues the call
like a status query and waits on a future), so a snapshot is consistent and the serving loop is
never raced. Requests share snapshots, at most one every SNAPSHOT_INTERVAL (``refresh``). The
fleet page's per-episode p history is ``sidecar/fleet.py``'s ``FleetHistory`` (bounded), which
the engine feeds through its ``observer`` hook; a snapshot carries copies of only the traces
changed since the last one (their documents are made here, off the serving thread), and this
module keeps the mirror the page's streams read.
"""

from __future__ import annotations

import concurrent.futures
import hmac
import http.client
import io
import ipaddress
import json
import logging
import math
import re
import socket
import sys
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from typing import Any, Callable, Iterable, Protocol
from urllib.parse import parse_qs

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, GCCollector, PlatformCollector, ProcessCollector, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily, InfoMetricFamily

from ..clients import protocol as proto
from ..logs.schema import END_IDLE, END_LIVELINESS, END_MESSAGE, END_RESTART
from ..models.outputs import finite_or_null
from .config import parse_http_address
from .fleet import FleetHistory, documents
from .quotas import TokenBucket

log = logging.getLogger("actprobe.sidecar")
SIDECAR_ERRORS = [code for code in proto.ERRORS if code not in proto.CLIENT_ERRORS]  # what its replies can carry
# (outcome, reason) of every close a sidecar makes: the robot's end, or its own as aborted
CLOSES = [(outcome, END_MESSAGE) for outcome in proto.OUTCOMES] + \
    [("aborted", reason) for reason in (END_LIVELINESS, END_IDLE, END_RESTART)]

SNAPSHOT_TIMEOUT = 2.0  # seconds the serving loop has to take a snapshot
SNAPSHOT_INTERVAL = 0.1  # seconds between two snapshots, at least, whatever the number of requests
EVENT_INTERVAL = 0.5  # seconds between two updates of the fleet page's stream
# What one HTTP client can hold (docs/security.md, "The HTTP server"): a thread per connection,
# at most MAX_CONNECTIONS of them (beyond: 503 at once), of which at most MAX_EVENT_STREAMS are
# event streams; a request's line and headers must arrive within REQUEST_DEADLINE of the
# connection (or of the previous response: an idle keep-alive connection is closed then), and a
# write gives up after SEND_TIMEOUT on a client that does not read.
MAX_CONNECTIONS = 64
# Whole-fleet documents (/api/fleet, the first state of a new /events stream), at most this many
# a second (2 s of burst), beyond: 429. Each can be megabytes; sent as fast as 16 clients read
# them, they took a core of the sidecar's machine from its robots (1,566 a second of 1.3 MB).
FLEET_DOCUMENTS_PER_SECOND = 5.0
MAX_EVENT_STREAMS = 16
REQUEST_DEADLINE = 10.0
# The most bytes of a request's line and headers: the pages take no body and need few headers.
# http.server's own limits (100 headers of 64 KiB) let 60 connections send 6.4 MB each, which
# took the sidecar to 2.9 GB once they ended at EOF. Over it: 431, and the connection closes.
MAX_HEAD_BYTES = 16 << 10
SEND_TIMEOUT = 10.0
# Requests are read at most this many a second in all (a burst of HTTP_REQUEST_BURST), and new
# connections taken at most this many a second (the rest wait in the kernel's listen backlog):
# the HTTP threads share the GIL with the serving thread, and 60 keep-alive connections sending
# 60 kB requests had raised a calm robot's p99 4-21x (attack runs). A request over the rate waits
# on its own thread before it is read; at most MAX_CONNECTIONS wait, so no wait is much longer
# than MAX_CONNECTIONS / HTTP_REQUESTS_PER_SECOND (0.32 s). Prometheus, probes and a few fleet
# pages need a few a second.
HTTP_REQUESTS_PER_SECOND = 200.0
HTTP_REQUEST_BURST = 50
HTTP_ACCEPTS_PER_SECOND = 200.0
# Pages with robots' data (the fleet page, its assets, /events, /api/fleet) answer only a Host
# that is an IP address, localhost, or a name given with --http-allow-host: with DNS rebinding,
# a web page an operator opens elsewhere could otherwise read them in the operator's browser.
# /metrics, /healthz and /readyz hold no robot's data and answer any Host (a Prometheus target by
# its DNS name).
LOCAL_HOST_NAMES = frozenset({"localhost"})
_WEB = ("index.html", "fleet.js", "fleet.css")
FLEET_PAGES = frozenset({"/", "/events", "/api/fleet", *("/" + name for name in _WEB)})
DATA_PAGES = frozenset({"/", "/index.html", "/events", "/api/fleet"})  # the assets hold no robot's data
# the cookie's name holds the port: browsers do not scope cookies by port, so every HTTP service of
# that host name would be sent it, and the sidecars of `serve --workers` (PORT, PORT+1, ...) would
# overwrite each other's
TOKEN_COOKIE = "actprobe_fleet_{port}"
MIN_TOKEN_CHARS = 16
_TOKEN_CHARS = re.compile(r"[A-Za-z0-9._~-]+")


class HttpTokenError(ValueError):
    """An ``--http-token-file`` that cannot be used, named."""


def read_token(path: str) -> str:
    """The token in ``path`` (surrounding whitespace stripped), at least MIN_TOKEN_CHARS long."""
    try:
        token = Path(path).read_text().strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise HttpTokenError(f"--http-token-file {path}: {exc}") from None
    if len(token) < MIN_TOKEN_CHARS or not _TOKEN_CHARS.fullmatch(token):
        # letters, digits and - . _ ~ only: they pass unchanged in ?token= and in a cookie (a + in
        # a base64 token was read as a space from the query, and that token was refused)
        raise HttpTokenError(f"--http-token-file {path}: the token must be at least {MIN_TOKEN_CHARS} characters "
                             "of A-Z a-z 0-9 - . _ ~ (e.g. python -c 'import secrets; print(secrets.token_urlsafe())')")
    return token


def data_pages_open(host: str) -> bool:
    """Whether the pages with robots' data may be served with no token on a server listening on
    ``host``: only on a loopback address, which no other machine reaches."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False
_CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                  ".css": "text/css; charset=utf-8"}


class ServingSidecar(Protocol):
    """What the HTTP server needs of ``sidecar/server.py``'s ``Sidecar``."""

    engine: Any
    subscribed: bool

    def run_on_serving_thread(self, fn: Callable[[], Any], timeout: float = ...) -> Any: ...

    def status_document(self, episodes: int = 0) -> dict: ...


class ServingLoopTimeout(RuntimeError):
    """The serving loop did not take the snapshot in time (stuck, or not running)."""


# ---- metrics ---------------------------------------------------------------------------------------

def metric_families(snap: dict) -> list:
    """The Prometheus metric families of one snapshot (see ``ObservabilityServer.snapshot``)."""
    st = snap["status"]
    out: list = []

    info = InfoMetricFamily("actprobe_sidecar", "The sidecar and the model it serves.")
    info.add_metric([], {"id": str(st["id"]), "model": str(st["model"].get("name")),
                         "model_version": str(st["model"].get("version")), "prefix": str(st["prefix"]),
                         "protocol": str(st["protocol"])})
    out.append(info)
    out.append(GaugeMetricFamily("actprobe_tau", "Alert threshold on the running max of p (from alpha).", value=st["tau"]))
    out.append(GaugeMetricFamily("actprobe_alpha", "Operating false-alert level the threshold was calibrated for.",
                                 value=st["alpha"]))

    chunks = CounterMetricFamily("actprobe_chunks", "Chunks received, by what became of them: ok (scored), resync "
                                 "(no state for the episode: the client replays), duplicate_replay (a replay of a step "
                                 "already held, ignored). Refused chunks are in actprobe_errors_total.", labels=["status"])
    chunks.add_metric(["ok"], st["chunks"])
    chunks.add_metric(["resync"], st["resyncs"])
    chunks.add_metric(["duplicate_replay"], st["duplicate_replays"])
    out.append(chunks)
    out.append(CounterMetricFamily("actprobe_freezes", "Times this replica found it had been stopped past its lease "
                                   "(SIGSTOP, a paused VM) and left and joined again.", value=st["freezes"]))
    out.append(CounterMetricFamily("actprobe_freeze_dropped_chunks", "Chunks dropped unscored after such a freeze (and "
                                   "ends that ask for an ack, not logged): the clients had sent them to the replica "
                                   "that took its shards.", value=st["freeze_drops"]))
    out.append(CounterMetricFamily("actprobe_resent_ends", "Ends that came again after this sidecar had acknowledged "
                                   "them (the ack lost or late): acknowledged again, not logged twice.",
                                   value=st["ends_resent"]))
    out.append(CounterMetricFamily("actprobe_replayed_chunks", "Chunks scored that were replays (replay: true); "
                                   "included in actprobe_chunks_total{status=\"ok\"}.", value=st["replays"]))
    out.append(CounterMetricFamily("actprobe_replay_batches", "Replay batches received (several replayed chunks in "
                                   "one message, split and handled as if put one by one; docs/protocol.md).",
                                   value=st["replay_batches"]))
    out.append(CounterMetricFamily("actprobe_score_replies", "Score replies put (replays are answered only at their last step).",
                                   value=st["replies"]))
    errors = CounterMetricFamily("actprobe_errors", "Messages (chunks or ends) refused with an error reply, by error code.",
                                 labels=["code"])
    # every code a sidecar answers with, from 0 (Prometheus convention: a series that appears only with
    # its first error makes rate() and alert rules on it miss that error), then any other code seen
    for code, n in {**dict.fromkeys(SIDECAR_ERRORS, 0), **st["errors"]}.items():
        errors.add_metric([code], n)
    out.append(errors)
    # What was dropped without a reply (the clients resend what goes unanswered): in the status
    # document only, before, so silent loss could not be alerted on. One series per cause, from 0.
    dropped = CounterMetricFamily("actprobe_dropped_messages", "Chunks and ends dropped without a reply, by cause: "
                                  "over_quota (the robot over its message rate or episode quota; one refusal a second "
                                  "is answered, in actprobe_errors_total), backlog (its fair-service backlog full), "
                                  "waiting_for_embedding (too many waiting for task embeddings), intake (a replica's "
                                  "callback queue full), long_key (a key longer than any valid one), unheld_end (ends "
                                  "of episodes not held here, past the robot's rate for them). Clients resend what "
                                  "goes unanswered.", labels=["cause"])
    for cause, n in (("over_quota", st["quota_drops"] - st["backlog_drops"] - st["parked_drops"]),
                     ("backlog", st["backlog_drops"]), ("waiting_for_embedding", st["parked_drops"]),
                     ("intake", st["intake_drops"]), ("long_key", st["long_keys_dropped"]),
                     ("unheld_end", st["unheld_ends_not_logged"])):
        dropped.add_metric([cause], n)
    out.append(dropped)
    out.append(CounterMetricFamily("actprobe_alerts", "Episodes' first alerts (p_max >= tau).", value=st["alerts"]))
    out.append(CounterMetricFamily("actprobe_batches", "Batched scoring steps (chunks / batches = mean batch size).",
                                   value=st["batches"]))
    out.append(CounterMetricFamily("actprobe_episodes_opened", "Episodes opened (step 0).", value=st["episodes_opened"]))
    closed = CounterMetricFamily("actprobe_episodes_closed", "Episodes closed, by outcome and by reason (end: the "
                                 "robot's end message; liveliness, idle, restart: closed by the sidecar as aborted). "
                                 "An episode moved to another replica is not closed: actprobe_episodes_moved_total.",
                                 labels=["outcome", "reason"])
    # every close this sidecar makes, from 0 (as the error codes above), then any other seen
    for (outcome, reason), n in sorted({**dict.fromkeys(CLOSES, 0), **snap["closed"]}.items()):
        closed.add_metric([outcome, reason], n)
    out.append(closed)
    alerted = CounterMetricFamily("actprobe_episodes_alerted", "Closed episodes that had alerted, by outcome "
                                  "(outcome=\"success\": false alerts).", labels=["outcome"])
    for outcome, n in sorted({**dict.fromkeys(proto.OUTCOMES, 0), **snap["alerted"]}.items()):
        alerted.add_metric([outcome], n)
    out.append(alerted)
    out.append(CounterMetricFamily("actprobe_episodes_moved", "Open episodes handed to another replica when their "
                                   "shard moved (a replica joined, or came back): the new owner goes on with them.",
                                   value=snap["moved"]))

    out.append(GaugeMetricFamily("actprobe_open_episodes", "Episodes open now.", value=st["open_episodes"]))
    out.append(GaugeMetricFamily("actprobe_owned_shards", "Shards (of 256) this sidecar serves.",
                                 value=len(st["shards"])))  # always the list of owned ids (docs/replicas.md)
    out.append(GaugeMetricFamily("actprobe_replicas_with_other_settings", "Live replicas on this prefix serving another "
                                 "model or other settings than this one (the status document's replica_settings_differ): "
                                 "episodes that move between them are not scored the same.",
                                 value=len(st.get("replica_settings_differ") or {})))
    out.append(GaugeMetricFamily("actprobe_task_embeddings_cached", "Task embeddings held.", value=st["task_embeddings_cached"]))
    out.append(GaugeMetricFamily("actprobe_episode_table_bytes", "Memory of the episode table's arrays.",
                                 value=st["table_bytes"]))

    lg = st.get("log")
    if lg is not None:
        out.append(GaugeMetricFamily("actprobe_log_writable", "1 while an MCAP log file is open for writing, 0 after a "
                                     "disk error until a new file can be opened.", value=1 if lg["file"] else 0))
        out.append(CounterMetricFamily("actprobe_log_write_errors", "MCAP log write errors (disk full, removed, too large).",
                                       value=lg["write_errors"]))
        out.append(CounterMetricFamily("actprobe_log_dropped_records", "Log records lost to write errors.",
                                       value=lg["dropped_records"]))
        out.append(GaugeMetricFamily("actprobe_log_held_records", "Log records held in memory after a disk error "
                                     "until a new file can be written (bounded; beyond, dropped).",
                                     value=lg.get("held_records", 0)))
        out.append(CounterMetricFamily("actprobe_log_pruned_files", "Old log files deleted to keep the log folder "
                                       "under --log-keep-bytes.", value=lg.get("pruned_files", 0)))

    proc = snap["processing"]
    hist = HistogramMetricFamily("actprobe_processing_seconds", "The sidecar's processing time of a scored chunk: "
                                 "received by its Zenoh session -> score handed back to Zenoh.")
    hist.add_metric([], [("+Inf" if math.isinf(le) else repr(le), n) for le, n in proc["buckets"]], proc["sum"])
    out.append(hist)
    return out


class _SidecarCollector:
    """prometheus-client collector: each scrape takes a fresh snapshot on the serving thread."""

    def __init__(self, server: "ObservabilityServer") -> None:
        self._server = server

    def describe(self) -> list:  # no fixed names to pre-register (labels vary)
        return []

    def collect(self) -> Iterable:
        return metric_families(self._server.rendering or self._server.refresh())


# ---- the server -----------------------------------------------------------------------------------

class ObservabilityServer:
    """The HTTP server of one sidecar; ``start()`` serves on a daemon thread, ``close()`` stops."""

    def __init__(self, sidecar: ServingSidecar, address: str, history: FleetHistory | None = None,
                 snapshot_timeout: float = SNAPSHOT_TIMEOUT, event_interval: float = EVENT_INTERVAL,
                 allowed_hosts: Iterable[str] = (), token: str | None = None) -> None:
        host, port = parse_http_address(address)
        self.sidecar = sidecar
        self.token = token
        self.data_open = token is None and data_pages_open(host)
        self.allowed_hosts = frozenset(name.strip().lower() for name in allowed_hosts)  # beside IPs, localhost
        self.history = history or FleetHistory()
        sidecar.engine.observer = self.history  # before serving starts: the engine feeds it from then on
        self.snapshot_timeout, self.event_interval = snapshot_timeout, event_interval
        self.registry = CollectorRegistry(auto_describe=False)
        self.registry.register(_SidecarCollector(self))
        ProcessCollector(registry=self.registry)  # process_cpu_seconds_total, process_resident_memory_bytes, ...
        PlatformCollector(registry=self.registry)
        GCCollector(registry=self.registry)  # python_gc_collections_total{generation}, ... (sidecar/process.py)
        self._lock = threading.Lock()
        self._seq = 0  # FleetHistory.seq of the last snapshot
        self._traces: dict[int, dict] = {}  # uid -> trace document (replaced whole when it changes)
        self._latest: dict | None = None
        self._latest_at = 0.0  # when the latest snapshot was done, and when it was begun (monotonic)
        self._latest_begun = 0.0
        self._render_locks = {"metrics": threading.Lock(), "fleet": threading.Lock()}
        self._fleet_documents = TokenBucket(FLEET_DOCUMENTS_PER_SECOND, 2 * FLEET_DOCUMENTS_PER_SECOND, time.monotonic())
        self._fleet_documents_lock = threading.Lock()
        self._rendered: dict[str, tuple[dict, bytes]] = {}  # page -> (snapshot, its body)
        self.rendering: dict | None = None  # the snapshot the collector reads while metrics_text renders it
        self.closing = threading.Event()
        self._thread: threading.Thread | None = None
        self.web_assets = {"/" + name: resources.files(__package__).joinpath("web").joinpath(name).read_bytes() for name in _WEB}
        self.web_assets["/"] = self.web_assets["/index.html"]
        server_cls = _HTTPServer6 if ":" in host else _HTTPServer
        self._httpd = server_cls((host, port), _Handler)
        self._httpd.app = self
        self.cookie_name = TOKEN_COOKIE.format(port=self.address[1])

    @property
    def address(self) -> tuple[str, int]:
        host, port = self._httpd.server_address[:2]
        return host, port

    @property
    def url(self) -> str:
        host, port = self.address
        return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"

    def start(self) -> "ObservabilityServer":
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="actprobe-http", daemon=True)
        self._thread.start()
        log.info("observability on %s (/metrics, /healthz, /readyz, fleet page /)", self.url)
        return self

    def close(self) -> None:
        self.closing.set()  # ends the event streams within one interval
        if self._thread is not None:
            self._httpd.shutdown()
            self._thread.join(5)
            self._thread = None
        self._httpd.server_close()

    # ---- snapshots --------------------------------------------------------------------------------
    def on_serving_thread(self, fn: Callable[[], Any]) -> Any:
        try:
            return self.sidecar.run_on_serving_thread(fn, self.snapshot_timeout)
        except concurrent.futures.TimeoutError:
            raise ServingLoopTimeout(f"the serving loop did not answer within {self.snapshot_timeout:g} s") from None

    def _take(self, since: int) -> dict:
        """Runs on the serving thread: everything the endpoints and the page need, consistent."""
        engine, h = self.sidecar.engine, self.history
        hist = engine.stats.processing_s
        return {
            "time": time.time(),
            "status": self.sidecar.status_document(0),
            "ready": self._readiness(),
            "processing": {"buckets": hist.cumulative(), "sum": hist.sum, "count": hist.count},
            "closed": dict(h.closed_count),
            "alerted": dict(h.alerted_count),
            "moved": h.moved_count,
            "fleet": h.summary(),
            "traces": h.snapshot(since),  # copies: their documents are made in refresh, off this thread
        }

    def _readiness(self) -> dict:
        """Runs on the serving thread: the checks behind /readyz."""
        engine = self.sidecar.engine
        checks = {
            "model_loaded": {"ok": engine.probe is not None and math.isfinite(engine.tau), "model": engine.model_info},
            "subscriptions_declared": {"ok": bool(self.sidecar.subscribed)},
        }
        if engine.mcap is None:
            checks["log_writable"] = {"ok": True, "logging": False}
        else:
            health = engine.mcap.health()
            checks["log_writable"] = {"ok": health["file"] is not None, "logging": True, **health}
        return checks

    def refresh(self, max_age: float = 0.0) -> dict:
        """A snapshot at most ``max_age`` seconds old, or with 0 one begun after this call (so it
        holds everything the serving loop did before); updates the traces' mirror. Requests share
        snapshots: one is taken at a time, at most one every SNAPSHOT_INTERVAL, and a request
        is answered by the first one begun after it asked. So no number of HTTP clients costs
        the serving loop more than one snapshot per interval. Raises ServingLoopTimeout."""
        asked = time.monotonic()
        with self._lock:
            if self._latest is not None and (self._latest_begun >= asked or time.monotonic() - self._latest_at <= max_age):
                return self._latest
            wait = self._latest_at + SNAPSHOT_INTERVAL - time.monotonic()
            if wait > 0:  # the requests arriving meanwhile wait on the lock and share this one
                time.sleep(wait)
            begun = time.monotonic()
            snap = self.on_serving_thread(lambda: self._take(self._seq))
            changes = snap["traces"] = documents(snap["traces"])
            for doc in changes["changed"]:
                self._traces[doc["uid"]] = doc
            kept = set(changes["kept"])
            for uid in [u for u in self._traces if u not in kept]:
                del self._traces[uid]
            self._seq = changes["seq"]
            self._latest, self._latest_at, self._latest_begun = snap, time.monotonic(), begun
            return snap

    def _render_once(self, page: str, snap: dict, render: Callable[[dict], Any]) -> Any:
        """``render(snap)``, made once per snapshot and page: the requests that share a snapshot
        share its body, so a flood of them costs the process one rendering per snapshot, not one
        per request (a rendering per request on 16 threads kept the serving thread waiting for
        the GIL: a calm robot's chunks at p99 0.3 s beside a page of 128 long episodes)."""
        with self._render_locks[page]:
            held = self._rendered.get(page)
            if held is None or held[0] is not snap:
                held = self._rendered[page] = (snap, render(snap))
            return held[1]

    def metrics_text(self) -> bytes:
        """The /metrics body of a fresh snapshot (``refresh()``)."""
        def render(snap: dict) -> bytes:
            self.rendering = snap  # what the collector reads
            try:
                return generate_latest(self.registry)
            finally:
                self.rendering = None
        return self._render_once("metrics", self.refresh(), render)

    def fleet_text(self) -> bytes:
        """The /api/fleet body: the whole page state, of a snapshot at most half an event interval old."""
        return self.fleet_state(self.refresh(max_age=self.event_interval / 2))[0]

    def fleet_state(self, snap: dict) -> tuple[bytes, dict[int, dict]]:
        """The whole page state of ``snap`` as JSON, and the traces it holds: made once per snapshot
        for /api/fleet and for the first event of every /events stream (which then sends only
        what changed since those traces). Made per stream, a review's 8 clients reopening
        /events on a page of 1,024 long episodes (6.6 MB) took a calm robot's p99 from 2.6 ms
        to 377-523 ms."""
        def render(snap: dict) -> tuple[bytes, dict[int, dict]]:
            traces = self.traces()
            return _dumps(self.fleet_document(snap, traces)), traces
        return self._render_once("fleet", snap, render)

    def fleet_document_allowed(self) -> bool:
        """One more whole-fleet document within FLEET_DOCUMENTS_PER_SECOND (else the caller says 429)."""
        with self._fleet_documents_lock:
            return self._fleet_documents.take(time.monotonic())

    def traces(self) -> dict[int, dict]:
        with self._lock:
            return dict(self._traces)

    # ---- what the endpoints send -------------------------------------------------------------------
    @staticmethod
    def sidecar_summary(snap: dict) -> dict:
        st = snap["status"]
        return {k: st.get(k) for k in ("id", "model", "alpha", "tau", "prefix", "shards", "open_episodes", "chunks",
                                       "replies", "alerts", "errors_total", "episodes_opened", "latency_ms", "log",
                                       "uptime_s", "started")}

    def fleet_document(self, snap: dict, traces: dict[int, dict], cursors: dict | None = None) -> dict:
        """The page's state: the fleet summary, the sidecar, readiness, and the traces. With
        ``cursors`` (uid -> (gen, points, rev) the receiver holds), only what changed: a trace
        whose gen is the same comes as its new points from ``from``."""
        out_traces, removed = [], []
        for uid, doc in traces.items():
            n = len(doc["steps"])
            if cursors is None:
                out_traces.append({**doc, "from": 0})
                continue
            held = cursors.get(uid)
            if held is not None and held[2] == doc["rev"]:
                continue
            start = held[1] if held is not None and held[0] == doc["gen"] and held[1] <= n else 0
            out_traces.append({**doc, "steps": doc["steps"][start:], "p": doc["p"][start:], "from": start})
            cursors[uid] = (doc["gen"], n, doc["rev"])
        if cursors is not None:
            removed = [uid for uid in cursors if uid not in traces]
            for uid in removed:
                del cursors[uid]
        ready = snap["ready"]
        return {"time": snap["time"], "sidecar": self.sidecar_summary(snap), "fleet": snap["fleet"],
                "ready": all(c["ok"] for c in ready.values()), "checks": ready,
                "traces": out_traces, "removed": removed, "max_points": self.history.max_points}


def _dumps(doc: dict) -> bytes:
    """JSON a browser parses: a NaN or infinity becomes null."""
    try:
        return json.dumps(doc, allow_nan=False, default=str).encode()
    except ValueError:
        return json.dumps(finite_or_null(doc), allow_nan=False, default=str).encode()


def _busy_response(message: str) -> bytes:
    body = json.dumps({"error": message}).encode()
    return (b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\nRetry-After: 1\r\n"
            b"Connection: close\r\nContent-Length: %d\r\n\r\n%s" % (len(body), body))


_TOO_MANY_CONNECTIONS = _busy_response(f"at most {MAX_CONNECTIONS} HTTP connections at once")


def allowed_host(header: str | None, names: frozenset[str]) -> bool:
    """Whether a request's Host header may be served the fleet pages: none (an HTTP/1.0 client;
    browsers always send one), an IP address, localhost, or one of ``names`` (lower case), with
    or without a port."""
    if header is None:
        return True
    host = header.strip().lower()
    if host.startswith("["):  # [IPv6]:port
        host = host[1:].split("]", 1)[0]
    elif host.count(":") == 1:
        host = host.split(":", 1)[0]
    if host in LOCAL_HOST_NAMES or host in names:
        return True
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


class _HTTPServer(ThreadingHTTPServer):
    daemon_threads = True  # an open event stream never holds up shutdown
    block_on_close = False
    request_queue_size = 2 * MAX_CONNECTIONS  # listen backlog (socketserver's 5: a burst of 6 made the 6th wait 1 s)
    app: ObservabilityServer

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.connections = threading.BoundedSemaphore(MAX_CONNECTIONS)
        self.streams = threading.BoundedSemaphore(MAX_EVENT_STREAMS)
        now = time.monotonic()
        self.requests = TokenBucket(HTTP_REQUESTS_PER_SECOND, HTTP_REQUEST_BURST, now)
        self._accepts = TokenBucket(HTTP_ACCEPTS_PER_SECOND, HTTP_REQUEST_BURST, now)
        self._pacing_lock = threading.Lock()
        self._idle: dict[_Handler, None] = {}  # handlers waiting for a request, the longest first
        self._idle_lock = threading.Lock()

    def turn_in(self, bucket: TokenBucket) -> float:
        """Seconds until the caller's turn at ``bucket``'s rate (the turn is taken now)."""
        with self._pacing_lock:
            return bucket.reserve(time.monotonic())

    def waiting(self, handler: "_Handler", idle: bool) -> None:
        """``handler`` waits for its next request (``idle``), or has begun to read one."""
        with self._idle_lock:
            if idle:
                self._idle[handler] = None
            else:
                self._idle.pop(handler, None)

    def _close_the_longest_idle(self) -> bool:
        """Close the connection that has waited longest for a request (a keep-alive one between
        requests, or one that has sent nothing yet): its thread ends at once."""
        with self._idle_lock:
            if not self._idle:
                return False
            handler = next(iter(self._idle))
            del self._idle[handler]
        handler.close_idle()
        return True

    def process_request(self, request: socket.socket, client_address: Any) -> None:
        """A thread for the connection, if fewer than MAX_CONNECTIONS are open or one of them is
        idle (it is closed: 64 idle keep-alive connections had kept /healthz at 503); else a
        503, sent without waiting for the client, and closed. Connections are taken at most
        HTTP_ACCEPTS_PER_SECOND: the accepting thread waits, the kernel's backlog holds the rest."""
        pause = self.turn_in(self._accepts)
        if pause > 0:
            time.sleep(pause)
        if not self.connections.acquire(blocking=False) and not (
                self._close_the_longest_idle() and self.connections.acquire(timeout=1.0)):
            try:
                request.setblocking(False)
                request.recv(65536)  # what the client sent already: closing on unread data resets
            except OSError:
                pass
            try:
                request.send(_TOO_MANY_CONNECTIONS)
            except OSError:
                pass
            self.shutdown_request(request)
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            self.connections.release()
            raise

    def process_request_thread(self, request: socket.socket, client_address: Any) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self.connections.release()

    def handle_error(self, request: Any, client_address: Any) -> None:
        """A client that went away (reset, broken pipe) is not an error of the sidecar's: the
        base class printed a traceback to stderr for each one."""
        if isinstance(sys.exc_info()[1], OSError):
            log.debug("http %s: %s", client_address, sys.exc_info()[1])
        else:
            log.exception("http: a request from %s failed", client_address)


class _HeadTooLarge(http.client.HTTPException):
    """A request's line and headers over MAX_HEAD_BYTES (http.server answers 431 for it)."""


class _DeadlineReader(io.RawIOBase):
    """A connection's reads, each allowed only the time left before its handler's deadline: a
    client that sends its request a byte at a time (slowloris) holds a thread no longer than
    REQUEST_DEADLINE. A request may also be read no further than MAX_HEAD_BYTES."""

    def __init__(self, handler: "_Handler") -> None:
        self._handler = handler

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: Any) -> int:
        sock = self._handler.connection
        left = self._handler.deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError(f"the request did not arrive within {REQUEST_DEADLINE:g} s")
        room = MAX_HEAD_BYTES - self._handler.head_bytes
        if room <= 0:
            raise _HeadTooLarge(f"the request's line and headers are over {MAX_HEAD_BYTES} bytes")
        sock.settimeout(left)
        try:
            n = sock.recv_into(memoryview(buffer)[:room])
        finally:
            sock.settimeout(SEND_TIMEOUT)
        if n and not self._handler.head_bytes:  # a request has begun: not idle any more
            self._handler.server.waiting(self._handler, idle=False)
        self._handler.head_bytes += n
        return n


class _HTTPServer6(_HTTPServer):
    address_family = socket.AF_INET6


class _Handler(BaseHTTPRequestHandler):
    server: _HTTPServer
    protocol_version = "HTTP/1.1"
    server_version = "actprobe"
    # The status line and headers and the body are separate writes: with Nagle's algorithm, the
    # body of every keep-alive response waited for the client's delayed ACK (about 40 ms).
    disable_nagle_algorithm = True
    deadline = 0.0  # monotonic time by which the current request's line and headers must be in
    head_bytes = 0  # bytes read for the current request

    def setup(self) -> None:
        super().setup()
        self.connection.settimeout(SEND_TIMEOUT)  # a write to a client that does not read gives up
        self.rfile = io.BufferedReader(_DeadlineReader(self))
        self.closed_idle = threading.Event()

    def close_idle(self) -> None:
        """Called by the accepting thread for a new connection when all are taken and this one
        waits for a request: end it now (its read sees EOF, its pacing wait returns)."""
        self.closed_idle.set()
        try:
            self.connection.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass

    def finish(self) -> None:
        self.server.waiting(self, idle=False)
        super().finish()

    def handle_one_request(self) -> None:
        self.server.waiting(self, idle=True)  # until its first byte (_DeadlineReader)
        pause = self.server.turn_in(self.server.requests)
        if self.closed_idle.wait(pause) if pause > 0 else self.closed_idle.is_set():
            self.close_connection = True
            return
        self.deadline = time.monotonic() + REQUEST_DEADLINE
        self.head_bytes = 0
        try:
            super().handle_one_request()
        except _HeadTooLarge as exc:  # in the request line (http.server answers one in the headers itself)
            self.requestline, self.request_version, self.command = "", "HTTP/1.1", ""
            self.send_error(HTTPStatus.REQUEST_HEADER_FIELDS_TOO_LARGE, "Request head too large", str(exc))
            self.close_connection = True

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base class's name
        log.debug("http %s - %s", self.address_string(), format % args)

    _head_only = False  # this request is a HEAD: headers as GET's, no body

    def do_HEAD(self) -> None:  # noqa: N802 - http.server's name
        """GET's answer without its body (uptime checkers probe /healthz with HEAD; it was 501).
        The event stream has no end to leave out, so it is not offered. The flag is this
        request's: one handler serves every request of a keep-alive connection, and a GET after
        a HEAD had been sent without its body."""
        self._head_only = True
        try:
            if self.path.split("?", 1)[0] == "/events":
                self._send(HTTPStatus.METHOD_NOT_ALLOWED, b"", "application/json", {"Allow": "GET"})
            else:
                self.do_GET()
        finally:
            self._head_only = False

    def do_GET(self) -> None:  # noqa: N802 - http.server's name
        app = self.server.app
        path = self.path.split("?", 1)[0]
        try:
            if path in FLEET_PAGES and not allowed_host(self.headers.get("Host"), app.allowed_hosts):
                self._json(HTTPStatus.FORBIDDEN, {"error": f"the fleet pages are not served to Host "
                                                           f"{self.headers.get('Host')!r}: open them by IP address "
                                                           f"or localhost, or start the sidecar with "
                                                           f"--http-allow-host NAME"})
            elif path in DATA_PAGES and not app.data_open and not self._token_given(app):
                self._refuse_data(app)
            elif path == "/metrics":
                self._metrics(app)
            elif path == "/healthz":
                self._healthz(app)
            elif path == "/readyz":
                self._readyz(app)
            elif path in ("/events", "/api/fleet") and not app.fleet_document_allowed():
                self._send(HTTPStatus.TOO_MANY_REQUESTS, _dumps({"error": f"at most {FLEET_DOCUMENTS_PER_SECOND:g} "
                                                                          "fleet documents a second"}),
                           "application/json", {"Retry-After": "1"})
            elif path == "/events":
                self._events(app)
            elif path == "/api/fleet":
                self._send(HTTPStatus.OK, app.fleet_text(), "application/json")
            elif path in app.web_assets:
                ext = path[path.rfind("."):] if "." in path else ".html"
                # opened with ?token=: the page's own requests (/events, /api/fleet) carry it as a cookie
                cookie = ({"Set-Cookie": f"{app.cookie_name}={app.token}; HttpOnly; SameSite=Strict; Path=/"}
                          if app.token is not None and path in DATA_PAGES else None)
                self._send(HTTPStatus.OK, app.web_assets[path], _CONTENT_TYPES[ext], cookie)
            else:
                self._json(HTTPStatus.NOT_FOUND, {"error": f"no such page: {path}",
                                                   "pages": ["/", "/metrics", "/healthz", "/readyz", "/events", "/api/fleet"]})
        except ServingLoopTimeout as exc:
            self._json(HTTPStatus.SERVICE_UNAVAILABLE, {"error": str(exc)})
        except (BrokenPipeError, ConnectionResetError):
            pass

    def _token_given(self, app: ObservabilityServer) -> bool:
        """The request carries the token: a bearer header, the page's cookie, or ``?token=``."""
        if app.token is None:
            return False
        given: list[str] = []
        auth = self.headers.get("Authorization") or ""
        if auth[:7].lower() == "bearer ":
            given.append(auth[7:].strip())
        for part in (self.headers.get("Cookie") or "").split(";"):
            name, _, value = part.strip().partition("=")
            if name == app.cookie_name:
                given.append(value)
        query = self.path.partition("?")[2]
        given += parse_qs(query).get("token", [])[:1]
        expected = app.token.encode()
        return any(hmac.compare_digest(value.encode(), expected) for value in given)

    def _refuse_data(self, app: ObservabilityServer) -> None:
        why = ("give the token (Authorization: Bearer, or open /?token=...)" if app.token is not None else
               "this sidecar serves them only on a loopback --http address, or with --http-token-file")
        self._send(HTTPStatus.UNAUTHORIZED, _dumps({"error": f"the fleet's data pages need a token: {why}"}),
                   "application/json", {"WWW-Authenticate": 'Bearer realm="actprobe fleet"'})

    def _send(self, status: HTTPStatus, body: bytes, content_type: str, headers: dict[str, str] | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        for name, value in (headers or {}).items():
            self.send_header(name, value)
        self.end_headers()
        if not self._head_only:
            self.wfile.write(body)

    def _json(self, status: HTTPStatus, doc: dict) -> None:
        self._send(status, _dumps(doc), "application/json")

    def _metrics(self, app: ObservabilityServer) -> None:
        self._send(HTTPStatus.OK, app.metrics_text(), CONTENT_TYPE_LATEST)

    def _healthz(self, app: ObservabilityServer) -> None:
        t0 = time.perf_counter()
        try:
            app.refresh()  # shared with every other request: one snapshot per interval at most
        except ServingLoopTimeout as exc:
            self._json(HTTPStatus.SERVICE_UNAVAILABLE, {"alive": False, "error": str(exc)})
            return
        self._json(HTTPStatus.OK, {"alive": True, "serving_loop_answered_s": round(time.perf_counter() - t0, 6)})

    def _readyz(self, app: ObservabilityServer) -> None:
        try:
            checks = app.refresh()["ready"]
        except ServingLoopTimeout as exc:
            checks = {"serving_loop": {"ok": False, "error": str(exc)}}
        failed = sorted(name for name, check in checks.items() if not check["ok"])
        self._json(HTTPStatus.SERVICE_UNAVAILABLE if failed else HTTPStatus.OK,
                   {"ready": not failed, "failed": failed, "checks": checks})

    def _events(self, app: ObservabilityServer) -> None:
        """Server-sent events: a whole state first, then every EVENT_INTERVAL what changed; at
        most MAX_EVENT_STREAMS at once (each holds its thread while it lasts)."""
        if not self.server.streams.acquire(blocking=False):
            self._json(HTTPStatus.SERVICE_UNAVAILABLE, {"error": f"at most {MAX_EVENT_STREAMS} event streams at once"})
            return
        try:
            self._stream_events(app)
        finally:
            self.server.streams.release()

    def _stream_events(self, app: ObservabilityServer) -> None:
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Accel-Buffering", "no")  # a reverse proxy must not hold the stream back
        self.end_headers()
        self.close_connection = True
        cursors: dict[int, tuple[int, int, int]] | None = None  # None until the whole state is sent
        self.wfile.write(b"retry: 2000\n\n")
        while not app.closing.is_set():
            try:
                snap = app.refresh(max_age=app.event_interval / 2)
                if cursors is None:  # the shared whole state (fleet_state), then changes against its traces
                    body, traces = app.fleet_state(snap)
                    cursors = {uid: (doc["gen"], len(doc["steps"]), doc["rev"]) for uid, doc in traces.items()}
                else:
                    body = _dumps(app.fleet_document(snap, app.traces(), cursors))
                payload = b"event: update\ndata: " + body + b"\n\n"
            except ServingLoopTimeout as exc:
                payload = b"event: stalled\ndata: " + json.dumps({"error": str(exc)}).encode() + b"\n\n"
            self.wfile.write(payload)
            self.wfile.flush()
            app.closing.wait(app.event_interval)
