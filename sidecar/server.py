"""The sidecar process's Zenoh adapter: sessions, subscriptions, liveliness, the status queryable
and the puts, around the transport-free ``Engine`` (``sidecar/engine.py``).

Where a chunk enters (one serving thread does everything, in order):

- With all shards served, chunks and ends arrive in order on one Rust-side FIFO that the
  serving thread reads itself in ``_serve_fifo`` (no Python callback, no GIL hand-off per
  message). Events that still come by callback (a robot's liveliness token going away, status
  queries, stop) go on a queue and nudge the FIFO with a session-local put, so the serving
  thread wakes up and takes them in order.
- With a set of shards, per-shard callbacks copy each payload into the queue that
  ``serve_forever`` drains; callbacks never block.

Either way, a drained batch goes to ``Engine.process``, and the puts it returns go back on Zenoh
(``_put_all``), where the processing latency of each score is measured once it is handed over.
"""

from __future__ import annotations

import concurrent.futures
import itertools
import json
import logging
import os
import queue
import sys
import threading
import time
import uuid
from typing import TYPE_CHECKING, Callable, TypeVar

from ..clients import protocol as proto
from ..clients.msgpack_numpy import packb
from ..clients.protocol import BATCH_HEADS, ProtocolError
from ..clients.session import (ZenohConfigError, endpoints, mode_of, set_drop_wait, set_lease, set_max_message_size,
                               zenoh_config, zenoh_reason)
from .config import ServeConfig
from .engine import CHUNK, EMBEDDED, END, ROBOT_GONE, Engine, SidecarError, held_size, load_model, resent_until_answered
from .freeze import FreezeWatch
from .peer_settings import PeerSettings
from .quotas import TokenBucket
from .replier import QueryReplier
from .robot_removals import RobotRemovals
from .shards import ALL_SHARDS, owned_shards, parse_replica_token, pinned_token_key, subscription_units
from .status import MAX_PENDING_STATUS, STATUS_REUSE_SECONDS, episodes_parameter

if TYPE_CHECKING:
    from ..logs.writer import McapLog
    from ..models.serving_probe import ServingProbe
    from .episodes import EpisodeTable
    from .status import Stats

__all__ = ["Sidecar", "SidecarError"]

log = logging.getLogger("actprobe.sidecar")
T = TypeVar("T")  # what a function run on the serving thread returns

STATUS, WAKE = "status", "wake"  # queue events the adapter handles itself (the engine's are ints)
CALL = "call"  # run_on_serving_thread: (fn, future), run between two batches like a status query
MEMBER = "member"  # a replica's liveliness token came or went: (MEMBER, key, alive, t)
FIFO_CAPACITY = 1 << 13  # samples; when full, Zenoh holds the senders back instead of dropping (and a
# deeper FIFO only holds more memory: 65536 cost 50 MB of RSS in the 100k-episode benchmark)
TICK_SECONDS = 0.05
# Per-shard mode: the chunks and ends the callbacks handed over and the serving loop has not
# taken yet, at most (engine.held_size bytes, and messages); beyond, a callback drops the
# message. Callbacks cannot wait, and an unbounded queue grew 140 MB a second while one peer's
# costly messages kept the serving loop busy (2.2 GB in 15 s, docs/architecture.md).
MAX_QUEUED_BYTES = 64 << 20
MAX_QUEUED_MESSAGES = 65536
# Payload bytes the FIFO's serving loop reads in one turn, at most (its first message always
# goes): a turn of max_batch messages near the size limit held 512 x 2.25 MiB copies before the
# per-robot bounds applied (a reviewer's flood took a sidecar to 1.7 GB in seconds). 512 chunks
# of 16 x 7 float32 are 273 kB; a full replay batch is at most 1.25 MiB.
MAX_TURN_BYTES = 4 << 20
# after a freeze: how long a replica stays away before it joins again, so that what its sockets
# held (chunks clients sent it before they took it for gone) is read and dropped first
REJOIN_AFTER_FREEZE = 0.5
FREEZE_DRAIN_SECONDS = 0.1  # and how long it takes in the ends its sockets held before it unsubscribes
MEMBERSHIP_QUERY_SECONDS = 1.0  # at start: how long to wait for the live replicas' tokens
ID_IN_USE_WAIT = 3.0  # at start: how long a live token of this replica's own id may take to go
# A robot's flush queries handed to the serving loop, per second (1 s of burst); beyond, answered
# "busy" from the callback. A client flushes at its close and when asked; unlimited, one robot's
# 3,000 flush queries a second on its own key raised another robot's p99 from 5 to 50 ms.
FLUSHES_PER_SECOND = 50.0
FLUSHES_PER_SECOND_IN_ALL = 1000.0  # and of all robots together (many names, or wildcard keys)
FLUSH_RATES_KEPT = 4096  # robots' flush rates held; past it, the full (quiet) ones are dropped
FLUSH_HOLD_SECONDS = 5.0  # a flush or robot-gone event held behind its FIFO marker, at most


class Intake:
    """The chunks and ends the per-shard callbacks have queued for the serving loop and it has
    not taken, bounded by ``limit`` bytes (``held_size``) and ``max_messages``. Several Zenoh
    threads call ``admit``; the serving thread calls ``release``. A message refused here is lost
    like a dropped one: the client resends a chunk whose reply is late (``retry_interval``).
    Counted in ``stats.intake_drops``; keys longer than any valid one, refused before anything
    is read, in ``stats.long_keys_dropped`` (both written under the lock)."""

    def __init__(self, limit: int, max_messages: int, stats) -> None:
        self.limit, self.max_messages = limit, max_messages
        self.queued = 0  # bytes
        self.messages = 0
        self._stats = stats
        self._lock = threading.Lock()

    def admit(self, n: int) -> bool:
        with self._lock:
            if self.queued + n > self.limit or self.messages >= self.max_messages:
                self._stats.intake_drops += 1
                return False
            self.queued += n
            self.messages += 1
            return True

    def release(self, n: int) -> None:
        with self._lock:
            self.queued -= n
            self.messages -= 1

    def long_key(self) -> None:
        with self._lock:
            self._stats.long_keys_dropped += 1

    def replay_batch(self) -> None:
        with self._lock:
            self._stats.replay_batches += 1


def _key_expr(key: str):
    """A declared-once ``zenoh.KeyExpr`` for an episode's reply key (a put skips re-parsing it)."""
    import zenoh

    try:
        return zenoh.KeyExpr(key)
    except Exception:
        return key


def limit_threads(threads: int) -> None:
    """At most ``threads`` threads in each math library's pool (``torch_threads``, default 1):
    numpy's BLAS, which the MiniLM embedder's matmuls use on the embedding thread, and torch's
    intra-op pool where torch is loaded anyway (a ``sentence-transformers`` embedder, or a torch
    ``Probe`` handed in); this never imports torch. One thread: a new task's embedding then takes
    one core, not every core away from the serving thread."""
    threads = max(1, int(threads))
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # the limit is an optimisation: serve without it, and say so
        log.warning("threadpoolctl is not installed: numpy's BLAS uses its default thread count")
    else:
        threadpool_limits(threads, user_api="blas")
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(threads)


class Sidecar:
    """One sidecar: a Zenoh session feeding an ``Engine``. ``start()``, then ``serve_forever()``
    (or ``run_in_thread()``); ``stop()`` from any thread or a signal handler; ``close()``."""

    def __init__(self, config: ServeConfig, probe=None, embedder=None) -> None:
        self.config = config
        if probe is None:  # first: on an install without the server extra this is what says so
            probe, embedder = load_model(config.model)
        limit_threads(config.torch_threads)  # after the load: the embedder may have brought torch in
        self.engine = Engine(config, probe, embedder, config.sidecar_id or uuid.uuid4().hex[:12], reply_key=_key_expr,
                             wake=self._embedding_done)
        self.id, self.prefix = self.engine.id, config.prefix
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self._intake = Intake(MAX_QUEUED_BYTES, MAX_QUEUED_MESSAGES, self.engine.stats)  # the chunks and ends in it
        self._max_key = proto.max_episode_key_len(config.prefix)
        self._stop = threading.Event()
        self._session = None
        self._fifo = None  # the chunk/end FIFO subscriber (all-shards mode)
        # Shard ownership (DESIGN §10, sidecar/shards.py), changed only on the serving thread:
        self._members: set[str] = set()  # live replica ids (their @sidecar tokens), self included
        self._pinned: set[str] = set()  # of those, the --shard-pinned ones (not in the rendezvous)
        self._owned: list[str] = []  # the shards served now, sorted
        self._shard_decls: dict[str, list] = {}  # per-shard mode: shard -> its subscribers and flush queryable
        self._all_decls: list = []  # all-shards mode: the FIFO and the wildcard flush queryable
        self._pinned_token = None
        self.ownership_changes = 0
        self._nudge = None
        self._serving_thread: threading.Thread | None = None  # serve_forever's
        self._decls: list = []
        self._token = None
        self.listen: list[str] = []  # the listen endpoints of the session (start() resolves them)
        self.mode: str | None = None  # its Zenoh mode (--router, else the Zenoh config file's, else peer)
        self._http = None  # the observability server (sidecar/http.py), with --http
        self._peers: PeerSettings | None = None  # the other replicas' settings, once the session is open
        self._replier: QueryReplier | None = None  # puts the answers to status and flush queries
        # status queries handed to the serving loop and not answered yet: a flood is refused at
        # the callback ("busy") instead of queueing without bound in front of the robots' chunks
        self._status_slots = threading.BoundedSemaphore(MAX_PENDING_STATUS)
        # status queries waiting for the next document, and when the last one was taken: at most
        # one document per STATUS_REUSE_SECONDS, each taken after the queries it answers came
        self._status_waiting: list = []
        # FIFO mode: flush queries and robot-gone events held behind a marker (_behind_the_fifo)
        self._held_behind: dict[int, tuple[float, list]] = {}
        self._marker_ids = itertools.count(1)
        self._marker_secret = uuid.uuid4().hex.encode()
        self._markers: queue.SimpleQueue = queue.SimpleQueue()
        self._removals = RobotRemovals()  # robots' token removals: one of a robot's waits at a time
        self._status_taken_at = float("-inf")
        self._flush_rates: dict[str, TokenBucket] = {}  # robot -> its flush queries' rate
        self._flush_lock = threading.Lock()
        self._all_flushes = TokenBucket(FLUSHES_PER_SECOND_IN_ALL, FLUSHES_PER_SECOND_IN_ALL, time.monotonic())
        # a freeze longer than the lease (the others have taken this replica for gone) makes it leave
        # and join again (sidecar/freeze.py); a shorter one only made it late
        self._freezes = FreezeWatch(config.lease)
        self._leave_at = 0.0  # after a freeze: when its subscriptions go (monotonic; 0: not leaving)
        self._away_until = 0.0  # and when it joins again (0: not away)
        self.exit_reason: str | None = None  # why the serving loop stopped by itself (a twin of its id)

    # what tests and operators read of the serving state
    @property
    def stats(self) -> Stats:
        return self.engine.stats

    @property
    def table(self) -> EpisodeTable:
        return self.engine.table

    @property
    def tau(self) -> float:
        return self.engine.tau

    @property
    def probe(self) -> ServingProbe:
        return self.engine.probe

    @property
    def mcap(self) -> McapLog | None:
        return self.engine.mcap

    def linked(self) -> bool | None:
        """Whether the Zenoh session has a link to any peer or router now (None: not open)."""
        session = self._session
        if session is None:
            return None
        try:
            return any(True for _ in session.info.routers_zid()) or any(True for _ in session.info.peers_zid())
        except Exception:  # closed meanwhile
            return None

    def status_document(self, episodes: int = 0) -> dict:
        doc = self.engine.status_document(episodes)
        # this process (a launcher tells its own sidecar's answer from a twin's by it), and the
        # live replicas that serve other settings than this one (sidecar/peer_settings.py)
        doc["process"] = {"pid": os.getpid(), "parent_pid": os.getppid()}
        doc["replica_settings_differ"] = self._peers.differing() if self._peers is not None else {}
        return doc

    # ---- session --------------------------------------------------------------------------------
    def _discard_empty_log(self) -> None:
        """A start that fails leaves no empty MCAP file (systemd restarts it each second)."""
        if self.engine.mcap is not None and self.engine.mcap.discard_if_empty():
            self.engine.mcap = None

    def start(self) -> "Sidecar":
        import zenoh

        cfg = self.config
        mode = "router" if cfg.router else None  # else the Zenoh config file's mode, or peer
        try:  # the file as written; the settings override only what they name (clients/session.py)
            zconf = set_lease(set_drop_wait(zenoh_config(mode, cfg.listen, cfg.connect or None, cfg.multicast_scouting or None,
                                                         cfg.zenoh_config, default_mode="peer",
                                                         default_listen=[proto.DEFAULT_ENDPOINT]), cfg.reply_wait), cfg.lease)
            set_max_message_size(zconf, cfg.max_message_bytes())  # one message cannot cost gigabytes
            self.mode, self.listen = mode_of(zconf), endpoints(zconf, "listen")
            self._session = zenoh.open(zconf)
        except ZenohConfigError as exc:  # the file is missing or unreadable: it names it
            self._discard_empty_log()
            raise SidecarError(f"cannot open the Zenoh session: {exc}") from None
        except Exception as exc:  # zenoh raises ZError for bad endpoints / ports in use
            self._discard_empty_log()
            raise SidecarError(f"cannot open the Zenoh session (mode {self.mode or mode}, listen {self.listen or cfg.listen}, "
                               f"connect {cfg.connect}, zenoh config {cfg.zenoh_config}): {zenoh_reason(exc)}") from None
        self._encoding = zenoh.Encoding(proto.ENCODING)
        # DROP, not BLOCK: a peer that stops reading (frozen, or a saturated link) fills the link to
        # it, and a BLOCK put then waits up to Zenoh's wait_before_close (5 s) on the serving thread,
        # stalling every robot (measured: a calm robot's chunk waited 5.00 s). A reply waits at most
        # reply_wait for room (set_drop_wait); a dropped one is a lost one: the client resends the
        # chunk after its retry_interval (tests/test_congestion.py)
        self._congestion = zenoh.CongestionControl.DROP
        self._json_encoding = zenoh.Encoding(proto.STATUS_ENCODING)
        self._flush_reply = packb(proto.flush_reply(self.id))
        self._replier = QueryReplier()
        s = self._session
        self._peers = PeerSettings(self.id, self.prefix, self.engine.settings, s.get)
        try:
            self._refuse_an_id_in_use()
        except SidecarError:
            self._discard_empty_log()
            self.close()
            raise
        q = self.queue
        perf = time.perf_counter_ns
        enqueue = self._enqueue  # callbacks only enqueue: the serving thread does the work

        intake = self._intake
        max_key = self._max_key

        def on_chunk_or_end(sample) -> None:  # the per-shard subscriptions (the FIFO needs no callback)
            key = str(sample.key_expr)
            kind = CHUNK if key.endswith("/chunk") else END if key.endswith("/end") else None
            if kind is None:
                return
            if len(key) > max_key:  # no valid key is this long: dropped before anything is read
                intake.long_key()
                return
            item = (kind, key, sample.payload.to_bytes(), perf())
            batch = batch_events(key, item[2], item[3]) if kind == CHUNK and item[2][:1] in BATCH_HEADS else None
            if batch is not None:
                intake.replay_batch()
            for event in batch or (item,):
                if intake.admit(held_size(event)):
                    q.put(event)

        self._on_chunk_or_end = on_chunk_or_end
        # The nudge: a session-local put on a key the all-shards FIFO matches ("$*n$*" matches
        # the kinds "chunk" and "end" and "nudge", neither "score" nor "alert"), so that a
        # serving loop blocked on the FIFO wakes up and takes the queued callback events.
        self._nudge_key = f"{self.prefix}/_/_/{self.id}/nudge"
        local = zenoh.Locality.SESSION_LOCAL
        nudge_key = zenoh.KeyExpr(self._nudge_key)
        session_put = s.put

        def nudge() -> None:
            if self._fifo is None:  # per-shard mode: the loop waits on the queue itself
                return
            try:
                session_put(nudge_key, b"", allowed_destination=local)
            except Exception:  # the session is closing
                pass

        self._nudge = nudge

        beat = self._freezes.beat

        def tick() -> None:  # idle work (log flush, idle sweep) and signal handling need a beat
            while not self._stop.wait(TICK_SECONDS):
                beat()
                nudge()

        threading.Thread(target=tick, name="actprobe-tick", daemon=True).start()
        self._local = local
        threading.Thread(target=self._put_markers, name="actprobe-fifo-markers", daemon=True).start()

        removals = self._removals

        def on_robot(sample) -> None:
            if sample.kind == zenoh.SampleKind.DELETE:
                robot = str(sample.key_expr).rsplit("/", 1)[-1]
                if removals.came(robot):  # else merged into the one of the robot's that waits
                    enqueue((ROBOT_GONE, robot, None, perf()))

        def on_status(query) -> None:
            if _is_flush(query):
                if not self._flush_admitted(str(query.key_expr)):
                    _reply_error(query, f"busy: over {FLUSHES_PER_SECOND:g} flush queries a second for this robot, or "
                                        f"{FLUSHES_PER_SECOND_IN_ALL:g} in all; ask again later")
                    query.drop()
                    return
            elif not self._status_slots.acquire(blocking=False):
                _reply_error(query, f"busy: {MAX_PENDING_STATUS} status queries are waiting; ask again later")
                query.drop()
                return
            enqueue((STATUS, query, None, perf()))

        self._on_status = on_status
        self._decls.append(s.liveliness().declare_subscriber(f"{self.prefix}/@robot/*", on_robot))
        self._decls.append(s.declare_queryable(proto.status_key(self.prefix, self.id), on_status))
        if cfg.shards:  # pinned: these shards, whatever the other replicas are; others must not count it
            self._pinned_token = s.liveliness().declare_token(pinned_token_key(self.prefix, self.id))
            self._apply_ownership(sorted(set(cfg.shards)))
        else:  # automatic: rendezvous over the replicas live now, then follow their tokens
            self._members = self._live_replicas()
            self._apply_ownership(owned_shards(self.id, self._members - self._pinned))

            def on_replica(sample) -> None:
                enqueue((MEMBER, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, perf()))

            self._decls.append(s.liveliness().declare_subscriber(f"{self.prefix}/@sidecar/**", on_replica, history=True))
        self._declare_token()
        if cfg.http:  # /metrics, /healthz, /readyz and the fleet page (sidecar/http.py)
            try:
                self._http = _start_http(self, cfg.http, cfg.http_allow_hosts, cfg.http_token_file)
            except SidecarError:  # a busy port: undo what started, so the process exits (it had
                self._discard_empty_log()  # hung with its session and threads alive, serving nothing)
                self.close()
                raise
        log.info("sidecar %s serving %s (alpha %.4g, tau %.4f) on %s %s, listen %s, connect %s",
                 self.id, self.config.model, cfg.alpha, self.tau, self.mode, self.prefix, self.listen, cfg.connect)
        return self

    def _embedding_done(self) -> None:
        """The engine's embedding thread finished a task text: have the serving loop take it."""
        self.queue.put((EMBEDDED, None, None, 0))
        if self._nudge is not None:
            self._nudge()

    def stop(self) -> None:
        """Ask the serving loop to finish (safe from any thread or a signal handler). From the
        serving thread itself (a signal handler runs there) no nudge is put: the loop is not
        waiting then, and a put into its own full FIFO, which only it drains, never returned
        (a SIGTERM under a flood hung the sidecar until SIGKILL)."""
        self._stop.set()
        self.queue.put((WAKE, None, None, 0))
        if self._nudge is not None and threading.current_thread() is not self._serving_thread:
            self._nudge()

    def close(self) -> None:
        self._stop.set()  # ends the tick thread
        waiting, self._status_waiting = self._status_waiting, []
        for _taken, held in self._held_behind.values():
            waiting += [query for query in held if type(query) is not tuple]
        self._held_behind = {}
        self._markers.put(None)
        for query in waiting:  # not answered: the querier's get ends now, not at its timeout
            try:
                query.drop()
            except Exception:
                pass
        if self._replier is not None:
            self._replier.close()
            self._replier = None
        if self._http is not None:
            self._http.close()
            self._http = None
        for d in self._decls:
            try:
                d.undeclare()
            except Exception:
                pass
        self._decls = []
        self._undeclare_shards(list(self._shard_decls))
        _undeclare(self._all_decls)
        self._all_decls, self._fifo = [], None
        if self._pinned_token is not None:
            _undeclare([self._pinned_token])
            self._pinned_token = None
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception:
                pass
            self._token = None
        if self._session is not None:
            self._session.close()
            self._session = None
        self.engine.close()

    def __enter__(self) -> "Sidecar":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
        self.close()

    # ---- serving loop ---------------------------------------------------------------------------
    def serve_forever(self) -> None:
        """Serve until ``stop()``: on the all-shards FIFO while this replica owns every shard,
        else on the queue its per-shard callbacks fill; an ownership change switches loops."""
        self._serving_thread = threading.current_thread()
        while not self._stop.is_set():
            if self._fifo is not None:
                self._serve_fifo()
            else:
                self._serve_queue()

    def _serve_queue(self) -> None:
        q = self.queue
        max_batch = self.config.max_batch
        engine = self.engine
        freezes = self._freezes
        while not self._stop.is_set() and self._fifo is None:
            events: list = []
            queries: list = []
            if self._status_waiting:
                self._answer_due_statuses()
            try:
                item = q.get(timeout=0.0 if engine.has_work else 0.05)  # a backlog is worked off at once
            except queue.Empty:
                item = None
            if item is not None:
                self._sort(item, events, queries)
            self._take_queued(events, queries, max_batch)
            gap = freezes.take(time.monotonic())
            if gap or self._away_until:
                events = self._after_freeze(events, gap)
            if item is None and not events and not queries and not engine.has_work:
                engine.tick()
                continue
            self._handle(events, queries)
            now = time.monotonic()
            if engine.sweep_due(now):
                engine.sweep(now)

    def _serve_fifo(self) -> None:
        """The serving loop when chunks and ends come on the FIFO: block on it, then take what
        else is there (up to max_batch); a nudge brings in the queued callback events. Returns
        when this replica stops owning every shard (the FIFO is then undeclared)."""
        fifo = self._fifo
        recv, try_recv = fifo.recv, fifo.try_recv
        max_batch = self.config.max_batch
        max_key = self._max_key
        nudge_key = self._nudge_key
        perf = time.perf_counter_ns
        engine = self.engine
        freezes = self._freezes
        last_work = time.monotonic()
        while not self._stop.is_set() and self._fifo is fifo:
            try:
                # a backlog (fair service holding back a flooding robot) is worked off at once
                sample = try_recv() if engine.has_work else recv()
            except Exception:  # the subscriber was undeclared (close)
                break
            items: list = []
            queries: list = []
            released_items: list = []  # what markers read this turn let go (_behind_the_fifo)
            released_queries: list = []
            took_queued = False  # flushes and robot-gone events come only with the queue (a nudge read)
            taken = turn_bytes = 0
            # a robot over its rate and told so: its messages are dropped here, unread, so a
            # flood costs a look-up per message and the chunks behind it wait less (isolation)
            muted, drop_muted = engine.quotas.muted, engine.drop_muted
            while sample is not None:
                key = str(sample.key_expr)
                taken += 1
                if muted and drop_muted(key):
                    pass
                elif len(key) > max_key:  # no valid key is this long: dropped before its payload is read
                    self._intake.long_key()
                elif key.endswith("/chunk"):
                    payload = sample.payload.to_bytes()
                    turn_bytes += len(payload)
                    batch = batch_events(key, payload, perf()) if payload[:1] in BATCH_HEADS else None
                    if batch is None:
                        items.append((CHUNK, key, payload, perf()))
                    else:  # a replay batch: its chunks count toward the turn's max_batch
                        items += batch
                        taken += len(batch) - 1
                        engine.stats.replay_batches += 1
                elif key.endswith("/end"):
                    payload = sample.payload.to_bytes()
                    turn_bytes += len(payload)
                    items.append((END, key, payload, perf()))
                elif key == nudge_key:
                    marker = sample.payload.to_bytes()
                    if marker and self._held_behind:  # everything before it in the FIFO has been read
                        self._release_marker(marker, released_items, released_queries)
                    self._take_queued(items, queries, 1 << 62)
                    took_queued = True
                if taken >= max_batch or len(items) >= max_batch or turn_bytes >= MAX_TURN_BYTES:
                    break  # dropped ones count: a turn stays short, in messages and in bytes
                sample = try_recv()
            now = time.monotonic()
            gap = freezes.take(now)
            if gap or self._away_until:  # before this turn's chunks: clients may have sent them elsewhere again
                items = self._after_freeze(items, gap)
                if self._fifo is not fifo:  # it has left: nothing more comes from this FIFO
                    self._handle(items, queries)
                    return
            if took_queued or self._held_behind:  # not on a turn of FIFO samples only: the latency path
                queries = self._behind_the_fifo(items, queries, now)
            if released_items or released_queries:  # after this turn's items: what was read before them came first
                items += released_items
                queries += released_queries
            if items or queries or engine.has_work:
                self._handle(items, queries)
                last_work = now
            elif now - last_work > 0.05:
                engine.tick()
                last_work = now
            if self._status_waiting:  # the tick thread's nudge comes back here every TICK_SECONDS
                self._answer_due_statuses()
            if engine.sweep_due(now):
                engine.sweep(now)

    def _behind_the_fifo(self, items: list, queries: list, now: float) -> list:
        """Hold this turn's flush queries and robot-gone events until the FIFO has given what
        was in it when they were taken, and return the rest of ``queries``.

        They come through the queue, and the robot's chunks and ends before them through the
        FIFO: under load the queue overtook the FIFO. A flush was answered while thousands of
        the samples sent before it were still in the FIFO, and a robot's gone token closed its
        episodes before its ends were read (a fault-injection run: 77 of 77 barriers early under
        a flood; a client that ended 40 episodes and closed had 20 logged as aborted). So each
        batch of them is held behind a marker: a session-local put on the nudge key, made by the
        marker thread (a put into a full FIFO waits for the serving thread to drain it), that
        the FIFO gives after everything in it before. Held FLUSH_HOLD_SECONDS (a marker lost), a
        flush is answered "busy" and a robot-gone event is handled anyway."""
        held = [item for item in items if item[0] == ROBOT_GONE]
        if held:
            items[:] = [item for item in items if item[0] != ROBOT_GONE]
        rest = []
        for query in queries:
            if type(query) is not tuple and _is_flush(query):
                held.append(query)
            else:
                rest.append(query)
        if held:
            marker = next(self._marker_ids)
            self._held_behind[marker] = (now, held)
            self._markers.put(marker)
        while self._held_behind:  # a marker lost (the session closing, a FIFO switched): not held for ever
            marker, (taken, _held) = next(iter(self._held_behind.items()))
            if now - taken <= FLUSH_HOLD_SECONDS:
                break
            self._release_held(marker, items, rest, late=True)
        return rest

    def _release_held(self, marker: int, items: list, queries: list, late: bool = False) -> None:
        """The held events of markers up to ``marker`` join this turn (after its items)."""
        for m in [m for m in self._held_behind if m <= marker]:
            for held in self._held_behind.pop(m)[1]:
                if type(held) is tuple:  # a robot-gone event
                    items.append(held)
                elif late:
                    _reply_error(held, "busy: the sidecar is behind on this robot's messages; ask again later")
                    held.drop()
                else:
                    queries.append(held)

    def _release_marker(self, payload: bytes, items: list, queries: list) -> None:
        """A marker read from the FIFO: what it (and those before it) held joins this turn. Its
        payload is this process's secret and the marker's number: anyone can put on the nudge
        key, and a forged marker must not answer other robots' barriers early."""
        secret, _, number = payload.partition(b":")
        if secret == self._marker_secret and number.isdigit():
            self._release_held(int(number), items, queries)

    def _release_all_held(self) -> None:
        """The FIFO is being given up (ownership changed) and what it still held was scored: what
        waited behind its markers goes now."""
        if self._held_behind:
            items: list = []
            queries: list = []
            self._release_held(max(self._held_behind), items, queries)
            if items:
                self._process(items)
            for query in queries:
                self._answer_flush(query)

    def _put_markers(self) -> None:
        """The marker thread: each marker put into the FIFO (session-local), in order."""
        while (marker := self._markers.get()) is not None:
            try:
                self._session.put(self._nudge_key, self._marker_secret + b":" + str(marker).encode(),
                                  allowed_destination=self._local)
            except Exception:  # noqa: BLE001 - the session is closing
                return

    # ---- shard ownership (serving thread) -------------------------------------------------------
    def _enqueue(self, item: tuple) -> None:
        """How a callback hands an event to the serving loop: a queue put, and a nudge when the
        loop is blocked on the FIFO."""
        self.queue.put(item)
        self._nudge()

    def _refuse_an_id_in_use(self) -> None:
        """SidecarError when a live sidecar on this prefix already has this id. Two replicas of
        one id each counted themselves alone and served all 256 shards: every robot got two
        scores a chunk and the logs two episodes (what an orphaned ``--workers`` child and its
        restarted twin did). A token that outlives its process (its session not yet seen gone) is
        given ``ID_IN_USE_WAIT`` seconds to go before the id is refused."""
        key = f"{self.prefix}/@sidecar/{self.id}/**"  # the sidecar token and the pinned one
        deadline = time.monotonic() + ID_IN_USE_WAIT
        while True:
            try:
                live = [r for r in self._session.liveliness().get(key, timeout=MEMBERSHIP_QUERY_SECONDS) if r.ok is not None]
            except Exception as exc:  # noqa: BLE001 - no answer: the replicas' own checks go on
                log.warning("cannot query the live sidecar ids: %s", exc)
                return
            if not live:
                return
            if time.monotonic() >= deadline:
                raise SidecarError(f"sidecar id {self.id!r} is already in use on prefix {self.prefix!r} (a live "
                                   f"{str(live[0].ok.key_expr)!r} token): give each replica its own --id")
            time.sleep(0.25)

    def _live_replicas(self) -> set[str]:
        """The replica ids whose tokens are live now (a liveliness query, before this replica
        subscribes to anything: it starts with its share, not with every shard); fills
        ``_pinned`` with the pinned ones."""
        members = {self.id}
        try:
            for reply in self._session.liveliness().get(f"{self.prefix}/@sidecar/**", timeout=MEMBERSHIP_QUERY_SECONDS):
                if reply.ok is not None:
                    parsed = parse_replica_token(str(reply.ok.key_expr), self.prefix)
                    if parsed is not None:
                        (self._pinned if parsed[1] else members).add(parsed[0])
        except Exception as exc:  # noqa: BLE001 - no answer: start alone, the subscriber catches up
            log.warning("cannot query the live replicas: %s", exc)
        return members

    def _member_event(self, key: str, alive: bool) -> bool:
        """Apply one replica token event to the member sets; True when they changed."""
        parsed = parse_replica_token(key, self.prefix)
        if parsed is None or parsed[0] == self.id:
            return False
        rid, pinned = parsed
        if self._peers is not None:
            (self._peers.joined if alive else self._peers.left)(rid)
        target = self._pinned if pinned else self._members
        if alive == (rid in target):
            return False
        (target.add if alive else target.discard)(rid)
        return True

    def _apply_ownership(self, owned: list[str]) -> None:
        """Serve exactly ``owned``: declare what is gained, then undeclare what is lost (a moment
        of overlap, never of a gap), serve what the old subscriptions still hold, and drop the
        episodes of the shards given away (their new owner rebuilds them from the client)."""
        old = self._owned
        if owned == old:
            return
        s = self._session
        gone = sorted(set(old) - set(owned))
        if len(owned) == len(ALL_SHARDS):  # the one wildcard FIFO, for speed
            import zenoh

            self._fifo = s.declare_subscriber(proto.chunk_and_end_key(self.prefix), zenoh.handlers.FifoChannel(FIFO_CAPACITY))
            self._all_decls = [self._fifo] + [s.declare_queryable(k, self._on_status)
                                              for k in proto.flush_queryable_keys(self.prefix, None)]
            self._undeclare_shards(list(self._shard_decls))
            switched = bool(old)  # what the per-shard callbacks queued is older than the FIFO's samples
        else:
            switched = False
            units = subscription_units(owned)  # a whole group is one key expression ("a$*")
            for unit in sorted(set(units) - set(self._shard_decls)):
                # one subscription for both kinds: Zenoh's cost per message grows with the
                # number of subscriptions (docs/replicas.md)
                decls = [s.declare_subscriber(proto.chunk_and_end_key(self.prefix, unit), self._on_chunk_or_end)]
                decls += [s.declare_queryable(k, self._on_status) for k in proto.flush_queryable_keys(self.prefix, [unit])]
                self._shard_decls[unit] = decls
            self._undeclare_shards(sorted(set(self._shard_decls) - set(units)))
            if self._fifo is not None:
                fifo, self._fifo = self._fifo, None
                _undeclare(self._all_decls)
                self._all_decls = []
                self._serve_rest_of(fifo)
                self._release_all_held()
        self._owned = list(owned)
        self.engine.shards = self._owned
        if switched:
            events: list = []
            queries: list = []
            self._take_queued(events, queries, 1 << 62)
            self._handle(events, queries)
        if old:
            self.ownership_changes += 1
            dropped = self.engine.release_shards(gone) if gone else 0
            log.info("sidecar %s now serves %d shards (%d replicas; gave away %d, %d episodes moved)",
                     self.id, len(owned), len(self._members), len(gone), dropped)

    def _serve_rest_of(self, fifo) -> None:
        """Score what an undeclared FIFO still holds (it arrived while this replica owned it)."""
        items = _rest_of(fifo, self.engine.stats)
        if items:
            self._put_all(self.engine.process(items))

    def _undeclare_shards(self, shards: list[str]) -> None:
        for shard in shards:
            _undeclare(self._shard_decls.pop(shard, []))

    def _membership_changed(self) -> None:
        if self._away_until:  # away after a freeze: it takes its share when it joins again
            return
        owned = owned_shards(self.id, self._members - self._pinned)
        self._apply_ownership(owned)

    def _after_freeze(self, events: list, gap: float) -> list:
        """After a stop longer than the lease (``sidecar/freeze.py``) the others have taken this
        replica for gone and its shards, and the clients sent its unanswered chunks to them. So it
        leaves, in two steps, and joins again:

        - at once its token goes (the others keep its shards), and from then on every chunk that
          comes in, or waits here, is dropped unscored, and so is every end that asks for an ack
          (its client resends it to the owner); other ends are still taken (their client sends
          them once, and what its sockets held was sent while it still owned the episodes);
        - after FREEZE_DRAIN_SECONDS, when its sockets have been read and the replica tokens that
          came meanwhile taken in, it gives its episodes up as moved and unsubscribes; or, if no
          other replica is live (no one took its work), it declares its token again and goes on;
        - after REJOIN_AFTER_FREEZE it subscribes to its share and then declares its token, as a
          starting replica does (``_join_again``); the clients rebuild the episodes that move to it.

        Returns ``events`` without what it drops. A replica on pinned shards goes on as if nothing
        happened: no one else serves them."""
        now = time.monotonic()
        engine = self.engine
        if gap and not self._away_until:
            if self.config.shards:
                return events
            self._leave_at, self._away_until = now + FREEZE_DRAIN_SECONDS, now + REJOIN_AFTER_FREEZE
            engine.stats.freezes += 1
            if self._token is not None:
                _undeclare([self._token])
                self._token = None
            engine.stats.freeze_drops += engine.drop_waiting_chunks()
            log.warning("sidecar %s was stopped for %.2f s, longer than its lease: the other replicas have taken its "
                        "shards; it drops the chunks sent to it meanwhile, leaves and joins again in %.1f s",
                        self.id, gap, REJOIN_AFTER_FREEZE)
        events = self._drop_chunks(events)
        if self._leave_at and now >= self._leave_at:
            self._leave_at = 0.0
            # alone (and no replacement of its id started meanwhile): its work is still its own
            if not (self._members - {self.id}) and not self._id_taken():
                self._away_until = 0.0
                if events or engine.has_work:  # this turn's ends first: taking every shard handles what is queued
                    self._process(events)
                    events = []
                # the replicas that left meanwhile (their events came while it was away) leave it
                # their shards: taken now, subscribed before its token shows (a replica left
                # alone had served its old share only, for good)
                self._membership_changed()
                self._declare_token()
                log.info("sidecar %s goes on after a freeze: no other replica is live (%d shards)", self.id,
                         len(self._owned))
                return events
            if self._fifo is not None:
                fifo, self._fifo = self._fifo, None
                _undeclare(self._all_decls)
                self._all_decls = []
                events += self._drop_chunks(_rest_of(fifo, self.engine.stats))
            self._undeclare_shards(list(self._shard_decls))
            if events or engine.has_work:
                self._process(events)  # its ends, before the episodes go
                events = []
            self._release_all_held()
            gone, self._owned = self._owned, []
            engine.shards = self._owned
            moved = engine.release_shards(gone)
            log.info("sidecar %s left after a freeze: %d episodes released as moved, %d chunks dropped unscored",
                     self.id, moved, engine.stats.freeze_drops)
        elif self._away_until and not self._leave_at and now >= self._away_until:
            self._join_again()
        return events

    def _drop_chunks(self, events: list) -> list:
        kept = [event for event in events if not resent_until_answered(event)]
        self.engine.stats.freeze_drops += len(events) - len(kept)
        return kept

    def _join_again(self) -> None:
        """Back from a freeze: its token again, and its share of the shards (the clients rebuild
        the episodes that move to it, as after any join); unless a replica of its id started
        meanwhile (one id, one replica): it then stops, with ``exit_reason`` set."""
        self._away_until = 0.0
        if self._id_taken():
            self.exit_reason = (f"sidecar id {self.id!r} was taken on prefix {self.prefix!r} by a replica started "
                                "while this one was stopped: this one stops (one id, one replica)")
            log.error("%s", self.exit_reason)
            self._stop.set()
            return
        self._membership_changed()  # subscribed before the token shows: the others then give up its share
        self._declare_token()
        log.info("sidecar %s joined again after a freeze: %d shards", self.id, len(self._owned))

    def _id_taken(self) -> bool:
        """Whether another process holds this replica's id now, while this one's token is
        withdrawn (after a freeze): its token and membership events carry this id, which the
        member sets ignore as this replica's own. A replacement started during a freeze had
        passed the id check and served beside it: every chunk of their shards scored twice."""
        key = f"{self.prefix}/@sidecar/{self.id}/**"
        try:
            return any(r.ok is not None for r in self._session.liveliness().get(key, timeout=MEMBERSHIP_QUERY_SECONDS))
        except Exception as exc:  # noqa: BLE001 - no answer: as at start, the others' checks go on
            log.warning("cannot query the live sidecar ids: %s", exc)
            return False

    def _declare_token(self) -> None:
        self._token = self._session.liveliness().declare_token(proto.sidecar_token_key(self.prefix, self.id))

    def run_in_thread(self) -> threading.Thread:
        t = threading.Thread(target=self.serve_forever, name="actprobe-serve", daemon=True)
        t.start()
        return t

    def _take_queued(self, events: list, queries: list, limit: int) -> None:
        """Move the queued callback events into ``events`` (status queries into ``queries``;
        a WAKE only wakes the loop)."""
        get, sort = self.queue.get_nowait, self._sort
        try:
            while len(events) < limit:
                sort(get(), events, queries)
        except queue.Empty:
            pass

    def _sort(self, item: tuple, events: list, queries: list) -> None:
        kind = item[0]
        if kind == STATUS or kind == CALL:
            queries.append(item[1])
        elif kind == MEMBER:
            queries.append(item)
        elif kind != WAKE:
            if kind == CHUNK or kind == END:
                self._intake.release(held_size(item))
            events.append(item)

    def _process(self, events: list) -> None:
        """The engine's events in order, their replies put; robots whose token removal was
        handled here and has gone again since are queued again (``robot_removals``). Only
        queued, never nudged from here: a put into this replica's own full FIFO would wait
        for this thread. The tick's nudge brings them in (TICK_SECONDS)."""
        self._put_all(self.engine.process(events))
        if self._removals:
            removals = self._removals
            for event in events:
                if event[0] == ROBOT_GONE and removals.handled(event[1]):
                    self.queue.put((ROBOT_GONE, event[1], None, time.perf_counter_ns()))

    def _handle(self, events: list, queries: list) -> None:
        """One drained batch: the engine's events in order, then the status queries."""
        if events or self.engine.has_work:
            self._process(events)
        changed = False
        statuses = []
        for query in queries:
            if type(query) is tuple and query[0] == MEMBER:  # a replica came or went
                changed |= self._member_event(query[1], query[2])
            elif type(query) is tuple:  # (fn, future) from run_on_serving_thread
                _run_call(*query)
            elif _is_flush(query):
                self._answer_flush(query)
            else:
                statuses.append(query)
        if statuses:
            self._status_waiting += statuses
        if self._status_waiting:
            self._answer_due_statuses()
        if changed and not self.config.shards:
            self._membership_changed()

    def _put_all(self, puts: list) -> None:
        """Put the engine's replies; a score's processing latency is taken once it is handed over."""
        if not puts:
            return
        session_put = self._session.put
        enc, congestion = self._encoding, self._congestion
        perf = time.perf_counter_ns
        lat = []
        for key, payload, t_recv in puts:
            try:
                session_put(key, payload, encoding=enc, congestion_control=congestion)
            except Exception as exc:  # e.g. an error reply on a key that is not a valid key expression
                log.warning("cannot reply on %r: %s", key, exc)
                continue
            if t_recv is not None:
                lat.append(perf() - t_recv)
        if lat:
            self.engine.stats.add_processing_ns(lat)

    def _flush_admitted(self, key: str) -> bool:
        """Whether this robot's flush query (``{prefix}/{shard}/{robot}/@flush``) is within its
        rate. Zenoh threads: under a lock."""
        parts = key.rsplit("/", 2)
        robot = parts[-2] if len(parts) == 3 else ""
        now = time.monotonic()
        with self._flush_lock:
            bucket = self._flush_rates.get(robot)
            if bucket is None:
                if len(self._flush_rates) >= FLUSH_RATES_KEPT:
                    self._flush_rates = {r: b for r, b in self._flush_rates.items() if not b.full(now)}
                bucket = self._flush_rates[robot] = TokenBucket(FLUSHES_PER_SECOND, FLUSHES_PER_SECOND, now)
            return bucket.take(now) and self._all_flushes.take(now)

    def _answer_flush(self, query) -> None:
        """A robot's flush barrier: answered now, after everything before it (put by the replier
        thread, in order); no data in the answer."""
        self._replier.reply(query, query.key_expr, self._flush_reply, self._encoding)

    def _answer_due_statuses(self) -> None:
        """Answer the waiting status queries from a new document, unless one was taken less than
        ``STATUS_REUSE_SECONDS`` ago (they wait for a later turn then): a flood of status queries
        costs the robots at most one document per that many seconds."""
        now = time.monotonic()
        if now - self._status_taken_at < STATUS_REUSE_SECONDS:
            return
        waiting, self._status_waiting = self._status_waiting, []
        self._status_taken_at = now
        self._answer_statuses(waiting)

    def _answer_statuses(self, queries: list) -> None:
        """Status queries, answered from one status document (its episode list as long as the
        longest ``episodes=N`` asked, highest running max first, cut per query). The document and
        each listed episode are written as JSON once, and each answer is joined from them. A bad
        ``episodes`` gets an error reply naming it. The answers are put by the replier thread
        (``sidecar/replier.py``): a querier that stops reading had held the serving thread for
        5 s per answer."""
        asked = []
        for query in queries:
            try:
                asked.append((query, episodes_parameter(query.parameters.get("episodes"))))
            except ValueError as exc:
                asked.append((query, exc))
        try:
            doc = self.status_document(max((n for _, n in asked if type(n) is int), default=0))
            rows = [json.dumps(row) for row in doc.pop("episode_list", [])]
            head = json.dumps(doc)
        except Exception:
            log.exception("cannot take the status document")
            head = None
        texts: dict[int, str] = {}  # episodes listed -> the JSON answer
        key = proto.status_key(self.prefix, self.id)
        for query, n in asked:
            try:
                if type(n) is not int:
                    _reply_error(query, str(n))
                elif head is None:
                    _reply_error(query, "internal: the sidecar failed to take its status")
                else:
                    n = min(n, len(rows))
                    if n not in texts:
                        texts[n] = head if n == 0 else f'{head[:-1]}, "episode_list": [{", ".join(rows[:n])}]}}'
                    self._replier.reply(query, key, texts[n], self._json_encoding, self._status_slots.release)
                    continue  # the replier drops the query and frees its slot
            except Exception:
                log.exception("cannot answer a status query")
            query.drop()
            self._status_slots.release()

    # ---- observability (sidecar/http.py) --------------------------------------------------------
    @property
    def subscribed(self) -> bool:
        """The chunk/end subscriptions, the status queryable and the liveliness token are declared."""
        return self._session is not None and bool(self._decls) and self._token is not None

    @property
    def http_address(self) -> tuple[str, int] | None:
        """(host, port) the observability server listens on (with --http), else None."""
        return self._http.address if self._http is not None else None

    @property
    def http_data_open(self) -> bool:
        """Whether the observability server serves the fleet's data pages with no token."""
        return self._http is not None and self._http.data_open

    def run_on_serving_thread(self, fn: Callable[[], T], timeout: float = 2.0) -> T:
        """``fn()`` run by the serving thread between two batches, its result returned here (the
        HTTP threads' consistent snapshots: they never touch the serving state themselves).
        Raises ``TimeoutError`` when the serving loop does not get to it within ``timeout``."""
        future: concurrent.futures.Future = concurrent.futures.Future()
        self.queue.put((CALL, (fn, future), None, 0))
        if self._nudge is not None:
            self._nudge()
        return future.result(timeout)


def _rest_of(fifo, stats) -> list:
    """The chunks and ends an undeclared FIFO still holds, as events (its replay batches split,
    and counted in ``stats``)."""
    perf = time.perf_counter_ns
    items = []
    while True:
        try:
            sample = fifo.try_recv()
        except Exception:  # noqa: BLE001 - closed and empty
            break
        if sample is None:
            break
        key = str(sample.key_expr)
        if key.endswith("/chunk"):
            payload = sample.payload.to_bytes()
            batch = batch_events(key, payload, perf())
            items += batch or [(CHUNK, key, payload, perf())]
            stats.replay_batches += batch is not None
        elif key.endswith("/end"):
            items.append((END, key, sample.payload.to_bytes(), perf()))
    return items


def batch_events(key: str, payload: bytes, t_recv: int) -> list | None:
    """A replay batch's chunks as CHUNK events, in order, each then handled as if it had been put
    alone on ``key`` (``protocol.split_chunk_batch``); None when ``payload`` is no well-formed
    batch: one message, or a malformed batch, which the engine refuses with its error."""
    try:
        parts = proto.split_chunk_batch(payload)
    except ProtocolError:
        return None
    return None if parts is None else [(CHUNK, key, part, t_recv) for part in parts]


def _undeclare(decls: list) -> None:
    for d in decls:
        try:
            d.undeclare()
        except Exception:  # noqa: BLE001 - the session is closing
            pass


def _is_flush(query) -> bool:
    return str(query.key_expr).endswith("/@flush")


def _reply_error(query, message: str) -> None:
    """An error reply to a query: JSON ``{"error": message}``."""
    try:
        query.reply_err(json.dumps({"error": message}), encoding=proto.STATUS_ENCODING)
    except Exception:  # noqa: BLE001 - the querier is gone, or the session is closing
        pass


def _run_call(fn, future: concurrent.futures.Future) -> None:
    try:
        future.set_result(fn())
    except Exception as exc:  # handed to the caller, never into the serving loop
        future.set_exception(exc)


def _start_http(sidecar: Sidecar, address: str, allowed_hosts: list[str] | tuple[str, ...] = (),
                token_file: str | None = None):
    try:
        from .http import HttpTokenError, ObservabilityServer, read_token
    except ModuleNotFoundError as exc:
        raise SidecarError(f"--http needs {exc.name} (pip install 'actprobe[server]')") from None
    try:
        token = read_token(token_file) if token_file else None
        return ObservabilityServer(sidecar, address, allowed_hosts=allowed_hosts, token=token).start()
    except HttpTokenError as exc:
        raise SidecarError(str(exc)) from None
    except OSError as exc:
        raise SidecarError(f"cannot serve HTTP on {address}: {exc}") from None
