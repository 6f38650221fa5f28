"""The serving engine: what the sidecar does with a message, with no transport.

It takes events, ``(kind, key, payload, t_recv_ns)`` with ``kind`` in CHUNK / END / ROBOT_GONE,
and returns what to put back, ``(key, payload, t_recv_ns | None)``: score replies (with the
chunk's receive time, so the transport can measure its processing latency once the put is done),
alerts and error replies. It owns the episode table, validation, features, the batched LSTM step,
the alert rule and the MCAP log calls. ``sidecar/server.py`` is the Zenoh adapter around it
(sessions, subscriptions, liveliness, the status queryable, the puts); a test drives an
``Engine`` with plain bytes and no Zenoh at all.

Where a chunk goes (``process``, one drained batch at a time, each episode's messages in order):

0. ``_score_each``: a chunk of an open episode in the steady state is decoded, checked and scored
   alone in one compiled call (``_score_one``, ``CompiledRound.score_one``) and answered; what
   it declines, and its episode's later messages in the batch, take the steps below.
1. ``_take_chunk`` decodes and validates it (``clients/protocol.py``) against its episode's state
   in ``sidecar/episodes.py``; bad input is answered with an error reply and changes nothing.
2. It joins a ``Round``: a round holds at most one chunk per episode (an episode's second chunk
   of the batch goes into the next round), so every episode's steps are scored in order, each
   validated against the state its predecessors will leave (``_pending``). An end, a lost robot
   or a step-0 restart of an episode with chunks still in the rounds scores the rounds first.
3. ``_score_round`` computes the features of the whole round at once with
   ``models/features.tce_batch`` / ``acm_batch`` / ``time_feature``, runs one batched LSTM step
   (``ServingProbe.step``, the probe's numpy copy), and writes every state update through
   ``EpisodeTable.record_scores``. A common round of the default model takes these steps in
   ``sidecar/_round.c`` instead (``compiled_round.py``), with the Python path as its definition.
   The replies, the first alert and the log records are made in ``_publish``.
"""

from __future__ import annotations

import json
import logging
import time
from collections import Counter, OrderedDict, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable

import msgpack
import numpy as np

from ..clients import protocol as proto
from ..clients.protocol import ProtocolError
from ..clients.rate_limited_log import RateLimitedLog
from ..logs.schema import END_IDLE, END_LIVELINESS, END_MESSAGE, END_MOVED, END_RESTART
from ..models.features import acm_batch, tce_batch, time_feature
from . import compiled_round
from .config import ServeConfig
from .episodes import EpisodeInfo, EpisodeTable, TableFull
from .peer_settings import serving_settings
from .process import gc_state
from .quotas import RobotQuotas
from .status import Stats
from .task_cache import EmbeddingPending, TaskCache

if TYPE_CHECKING:
    from ..models.embedders import Embedder
    from ..models.serving_probe import ServingProbe

log = logging.getLogger("actprobe.sidecar")

# Event kinds. EMBEDDED carries nothing: the embedding worker finished a text (see ``wake``).
CHUNK, END, ROBOT_GONE, EMBEDDED = range(4)
# What the engine holds is bounded in messages and in bytes: a payload may be up to max_payload
# (1 MiB), so a count alone bounded nothing (65,536 held messages could be 64 GiB). A held
# message is counted as ``held_size``: its payload and key plus HELD_OVERHEAD (the event tuple and objects).
HELD_OVERHEAD = 256


def held_size(event: "Event") -> int:
    """What a held chunk/end event is counted as: its payload, its key (a key is as long as the
    sender makes it: 60 kB keys on 1-byte payloads held 3.6 GB counted as 15 MiB) and
    HELD_OVERHEAD."""
    return len(event[2]) + len(event[1]) + HELD_OVERHEAD


def _partition(events: Iterable["Event"], test: Callable[["Event"], bool]) -> tuple[list, list]:
    """(the events that pass ``test``, the others), each in order; ``test`` runs once an event."""
    yes: list = []
    no: list = []
    for event in events:
        (yes if test(event) else no).append(event)
    return yes, no


def resent_until_answered(event: "Event") -> bool:
    """Whether the sender of a chunk/end event sends it again until answered: every chunk (the
    client resends a late one), and an end that asks for an ack. What a replica must not take
    (back from a freeze) it can drop then without losing it."""
    return event[0] == CHUNK or (event[0] == END and proto.end_wants_ack(event[2]))


# Messages held while their episode's task text is embedded, at most: per episode, in all, and
# per robot an eighth of that (``_room_to_park``). Beyond, a new episode's step 0 is refused
# rate_limited, and a message behind a waiting step 0 is dropped unanswered (``_park_if_waiting``).
MAX_PARKED_PER_EPISODE = 256
MAX_PARKED = 8192
MAX_PARKED_BYTES = 64 << 20
# Messages held back by fair service (``_fair``), at most, per robot and in all (beyond: dropped
# unanswered, as if lost: ``_over_backlog``).
MAX_BACKLOG_PER_ROBOT = 16384
MAX_BACKLOG = 65536
# Episodes of gone robots closed per batch: a close with a log record costs ~30 µs, and closing
# 50,000 at once (50 robots' tokens gone together) held every robot for 1.4-1.7 s
CLOSES_PER_BATCH = 1000
MAX_BACKLOG_BYTES_PER_ROBOT = 16 << 20  # above 16,384 chunks of 16 x 7 (826 bytes each as held)
MAX_BACKLOG_BYTES = 64 << 20

# Acknowledged ends remembered, so that a resend (its ack lost) is acknowledged without a second
# log record: a client resends an end on a timer for its reply_timeout (10 s; past it, only when a
# sidecar appears), and 4,096 ends in 10 s is a fleet ending 400 episodes a second. About 300
# bytes each. An end older than the episode now held under its name is never taken for its end
# (``_take_end``).
ACKED_ENDS_KEPT = 4096
# Where the compiled round serves, a chunk it cannot take (a horizon that changed since the
# episode's last chunk, float16) is scored by the Python path, at 12 to 20 times the cost (in
# process, the default model: 19 µs a chunk compiled; 231 µs a chunk in batches of 25 chunks of
# random H; about 400 µs a call of the Python path, which such a flood makes once per chunk or
# two), and counts as this many messages against its robot's robot_rate. A robot sending valid
# chunks of a new H every step at 3,000 a second, within its 5,000, had a calm robot's p50 go
# from 1 to 8.5-10 ms (every robot's rounds waited for its chunks; a review found it). No
# robot's rate changes while its chunks take the compiled path, as a fleet's do.
PYTHON_PATH_COST = 20
# A robot whose chunk took that path in the last COSTLY_FOR_S seconds pays that cost when its chunk
# is admitted, not after it is scored. Charged after scoring only, a robot let in again after
# its mute (its bucket back at 100 tokens) had every chunk of a turn admitted at a token each,
# tens of them (0.7 ms each for H up to 128, py-spy), before the first charge landed: turns of
# 25-70 ms, a calm robot's p99 10-19x alone in `bench isolation`'s horizons flood. Its chunks of
# one shape in that second pay the cost too. A replay is charged after scoring still: a resync
# replays a whole episode, and a replay over burst / PYTHON_PATH_COST chunks (500 by default)
# could never be admitted whole at that cost. So a robot that marks its chunks as replays still
# gets the old charge (docs/architecture.md, "Isolation": not closed). A share of a batch for
# such replays (4) bounded the turn, but it batched the compiled engine's replays otherwise than
# the Python path's, whose replies then differed (tests/test_engine_fuzz.py).
COSTLY_FOR_S = 1.0
_ABSENT = object()  # no entry for that key (a dict get's default)
_CLOSED_BY_SIDECAR = object()  # in Engine._ended_here: closed by the sidecar itself (idle, a lost robot)

Event = tuple  # (kind, key or robot, payload bytes or None, t_recv perf_counter_ns)
Put = tuple  # (key, payload bytes, t_recv ns of the chunk a score answers, else None)


class SidecarError(RuntimeError):
    """The sidecar cannot start (bad model, bad config), with the reason."""


def load_model(path: str) -> tuple[ServingProbe, Embedder]:
    """(ServingProbe, embedder) from an artifact folder, or SidecarError with a clear message.
    The probe is the numpy one (``models/serving_probe.py``): serving imports no torch."""
    from ..models.artifact import ArtifactError, load_serving_probe

    if not Path(path).exists():
        raise SidecarError(
            f"model artifact not found: {path} (pass --model FOLDER with a trained model; "
            f"train one with `actprobe train`)"
        )
    try:
        return load_serving_probe(path)
    except ArtifactError as exc:
        raise SidecarError(f"cannot load model artifact: {exc}") from None


def _step_and_t_ns(raw: dict) -> tuple[int | None, int | None]:
    """The step and t_ns of a decoded chunk map, where they are integers (for an error reply
    that the client can match to its send)."""
    out = []
    for name in ("step", "t_ns"):
        v = raw.get(name, raw.get(name.encode()))
        out.append(v if isinstance(v, int) and not isinstance(v, bool) else None)
    return out[0], out[1]


def _actions_hash(actions: np.ndarray) -> int:
    """What tells a copy of a chunk from another chunk: its actions as float32, hashed (a resend
    in another float dtype with the same values is a copy, as ``_same_actions`` has it)."""
    return hash(np.ascontiguousarray(actions, np.float32).tobytes())


def _episode_of(key: str) -> tuple[str, str] | None:
    """(robot, episode) of a chunk/end key (``.../{robot}/{episode}/{kind}``), None for a key too
    short to name them (the parser refuses it later)."""
    parts = key.rsplit("/", 3)
    return (parts[1], parts[2]) if len(parts) == 4 else None


def _robot_of(key: str) -> str:
    """The robot of a chunk/end key as quotas count it ("" when the key names none)."""
    ekey = _episode_of(key)
    return ekey[0] if ekey is not None else ""


class _Dropped(Exception):
    """A message refused without an answer (its robot was told once this second)."""


@dataclass
class Round:
    """Chunks scored by one batched LSTM step: at most one per episode."""

    infos: list[EpisodeInfo] = field(default_factory=list)
    msgs: list[proto.ChunkMsg] = field(default_factory=list)
    t_recv: list[int] = field(default_factory=list)

    def add(self, info: EpisodeInfo, msg: proto.ChunkMsg, t_recv: int) -> None:
        self.infos.append(info)
        self.msgs.append(msg)
        self.t_recv.append(t_recv)

    def __len__(self) -> int:
        return len(self.infos)


def _same_actions(kept: np.ndarray | None, msg: proto.ChunkMsg, what: str) -> None:
    """``bad_step`` (no ``expected_step``) unless ``msg`` repeats ``kept``, the chunk its step was
    taken with, compared in ``kept``'s dtype: a resend repeats its chunk; other actions come
    from another sender using the same robot and episode name."""
    if kept is not None and not (kept.shape == msg.actions.shape and np.array_equal(kept, msg.actions.astype(kept.dtype))):
        raise ProtocolError("bad_step", f"step {msg.step} was {what} with other actions; a resend repeats its chunk "
                                        "(does another sender use this robot and episode name?)")


class Engine:
    """Episode table, validation, features, batched step, alert rule and log, for one sidecar.

    ``reply_key`` turns an episode's score key into what the transport puts on (the Zenoh
    adapter declares a ``zenoh.KeyExpr`` once per episode so a put skips re-parsing it); by
    default the key stays a string. ``wake``, when given, turns on embedding off the serving
    thread: the worker calls it (from its own thread) when a text is ready, and the transport
    must then hand the engine an ``EMBEDDED`` event. Without it, texts are embedded inline.
    """

    def __init__(self, config: ServeConfig, probe, embedder, sidecar_id: str,
                 reply_key: Callable[[str], Any] = str, wake: Callable[[], None] | None = None) -> None:
        self.config = config
        self.probe, self.embedder = probe, embedder
        try:
            self.tau = float(probe.threshold(config.alpha))  # the model's; an episode's own is table.tau
            for task in probe.tau_per_task:  # a task calibrated without this alpha: now, not mid-episode
                probe.threshold(config.alpha, task)
        except ValueError as exc:
            raise SidecarError(str(exc)) from None
        if probe.features.time_input == "timeout" and probe.default_timeout is None:
            log.info("model uses the 'timeout' time input: every episode must send 'timeout' at step 0")
        proto.check_key_chunk(sidecar_id, "sidecar id")
        self.id = sidecar_id
        self.prefix = config.prefix
        self.model_info = {"name": probe.name, "version": probe.version}
        # what the other replicas on this prefix must serve alike (sidecar/peer_settings.py)
        self.settings = serving_settings(config, probe, self.tau)
        # the compiled round when built and not turned off (--no-compiled); None: the Python path
        self._compiled = compiled_round.CompiledRound(probe, config.max_payload, config.max_horizon, config.max_dim) \
            if (config.compiled and compiled_round.available() and compiled_round.supports(probe)) else None
        self._fast_chunk = compiled_round.fast_chunk if self._compiled is not None else proto.fast_chunk
        # the reply encoder needs no model support, only the extension (and compiled not turned off)
        self._score_bytes = compiled_round.score_encoder(self.model_info, config.compiled)
        # a payload's msgpack objects are counted before it is decoded: a 1 MiB one can hold a
        # million, each a Python object the decoder would build on the serving thread
        self._count_objects = compiled_round.object_counter(config.compiled)
        self.max_objects = config.max_objects(probe.embed_dim)
        self._reply_key = reply_key
        self.table = EpisodeTable(probe.members, probe.hidden, config.max_episodes)
        self.stats = Stats()
        self.tasks = TaskCache(probe, embedder, config.task_cache_size, wake)
        self.quotas = RobotQuotas(config.robot_rate, config.max_new_tasks_per_minute, config.max_episodes_per_robot)
        limited = RateLimitedLog(log)
        self._warn = limited.warning
        self._bug = limited.exception  # an internal error, with its traceback, rate-limited per kind
        # episodes whose step 0 waits for its task's embedding: their messages, in order
        self._parked: dict[tuple[str, str], list[Event]] = {}
        self._parked_on: dict[str, list[tuple[str, str]]] = {}  # text -> those episodes
        self._parked_count = 0
        self._parked_bytes = 0
        self._parked_by_robot: dict[str, tuple[int, int]] = {}  # robot -> (messages, bytes) parked
        # fair service: what a robot sent beyond its share of a batch waits for the next ones
        self._backlog: dict[str, deque] = {}
        self._backlog_bytes: dict[str, int] = {}  # per robot, the held_size of its messages
        self.backlog = 0  # messages waiting there; the transport calls process() again while has_work
        # episodes of robots whose liveliness went, still to be closed: at most CLOSES_PER_BATCH a
        # batch (_close_gone), so a fleet's mass disconnect (a router restart) is not one long turn
        self._closing: deque[EpisodeInfo] = deque()
        self._closing_keys: dict[tuple[str, str], EpisodeInfo] = {}
        # the last ACKED_ENDS_KEPT acknowledged ends, (robot, episode) -> the end's t_ns: a resend
        # of one (its ack lost) is acknowledged again and not logged twice
        self._acked_ends: OrderedDict[tuple[str, str], int | None] = OrderedDict()
        # the last ACKED_ENDS_KEPT episodes this sidecar closed -> by their end, that end's t_ns:
        # another end for one of them with the same t_ns, or with none (a v1 end sent twice), is
        # a copy, not the end of an episode held elsewhere; logged, it was counted as one more
        # episode, with the copy's outcome (``logs ls``). Closed by the sidecar itself (idle, a
        # lost robot), _CLOSED_BY_SIDECAR: counted closed then, so its end, coming later, is logged
        # and not counted again
        self._ended_here: OrderedDict[tuple[str, str], object] = OrderedDict()
        # robots whose chunks took the Python path -> when (monotonic): for COSTLY_FOR_S after,
        # their chunks pay PYTHON_PATH_COST at admission (``_admitted``; how many of those are not
        # scored yet: _precharged)
        self._costly: dict[str, float] = {}
        self._precharged: Counter[str] = Counter()
        self.backlog_bytes = 0
        self._pack = msgpack.Packer(use_bin_type=True).pack
        self._out: list[Put] = []
        self._rounds: list[Round] = []
        self._pending: dict[tuple[str, str], tuple[EpisodeInfo, int, int, int]] = {}
        # per episode, the first step taken in this batch (steps from there on were taken in it, by
        # either path): a copy of one of them is ignored as queued (Engine._resent)
        self._first_taken: dict[tuple[str, str], int] = {}
        self.mcap = None
        if config.log_dir:
            from ..logs.writer import McapLog

            try:
                self.mcap = McapLog(config.log_dir, max_bytes=config.log_max_bytes, max_seconds=config.log_max_seconds,
                                    flush_seconds=config.log_flush_seconds, prefix=config.prefix.replace("/", "_"),
                                    keep_bytes=config.log_keep_bytes)
            except OSError as exc:  # a folder it cannot write: refuse to start (a full disk is not raised: McapLog)
                raise SidecarError(f"cannot write logs to {config.log_dir}: {exc.strerror or exc}") from None
        self._last_sweep = time.monotonic()
        # With --http, the fleet page's history (sidecar/fleet.py FleetHistory): told of every
        # scored round and closed episode, on the serving thread.
        self.observer = None
        # A batch goes chunk by chunk through the one-chunk path where it takes them (_score_each),
        # without a log or the fleet page; False: only a batch of one does (tests use it to give
        # the batched round many chunks)
        self.chunk_by_chunk = True

    @property
    def has_work(self) -> bool:
        """Whether ``process`` has work of its own left (a backlog, episodes to close): the
        transport calls it again at once, with or without new events."""
        return self.backlog > 0 or bool(self._closing)

    def close(self) -> None:
        """Close what gone robots left to close, and finish the log file (the table needs no cleanup)."""
        self._close_gone(len(self._closing))
        if self.mcap is not None:
            self.mcap.close()
            self.mcap = None

    # ---- events in, puts out --------------------------------------------------------------------
    def process(self, events: Iterable[Event]) -> list[Put]:
        """Handle one drained batch of events, in order; returns the puts it makes."""
        out = self._out = []
        self._rounds, self._pending, self._first_taken = [], {}, {}
        if self.tasks.pending:
            self._resume_parked()
        batch = self._fair(events)
        if self._compiled is not None and not self._parked and (
                len(batch) == 1 or (self.chunk_by_chunk and self.mcap is None and self.observer is None)):
            batch = self._score_each(batch)
        if batch or self._rounds:  # the rounds of messages resumed above are scored even when nothing else is left
            self._run(batch)
        if self._closing:  # after the batch's messages: one for a robot gone in it was handled in order
            self._close_gone(CLOSES_PER_BATCH)
        return out

    def _score_each(self, batch: list[Event]) -> list[Event]:
        """Score what the one-chunk path takes, chunk by chunk; returns the rest, in order, for the
        general path. Once an episode has a message held back, its later ones are held too (an
        episode's messages are handled in order); other episodes' chunks do not depend on it. A
        robot-gone or embedding event holds everything after it.

        Why chunk by chunk: in Python, a round's fixed cost (~25 µs hot) and its per-chunk cost
        (~7 µs: key, decode, checks, the round's lists) exceed the compiled one-chunk call's at
        every batch size measured, 2 to 512 (docs/performance.md). With a log or the fleet page a
        round of one costs more than its share of a batched round, so those keep the batches."""
        held: list[Event] = []
        held_episodes: set[tuple[str, str] | None] = set()
        for i, event in enumerate(batch):
            if event[0] > END:
                held.extend(batch[i:])
                break
            ekey = _episode_of(event[1])
            if ekey in held_episodes or not self._score_one(event, ekey):
                held.append(event)
                held_episodes.add(ekey)
        return held

    def _run(self, batch: list[Event]) -> None:
        """The general path: every event of the batch in order, then one scoring round per
        pending round (``_flush``)."""
        for event in batch:
            if self._parked and event[0] <= END and self._park_if_waiting(event):
                continue
            self._dispatch(event)
        self._flush()
        self.table.prev.batch_done()

    def _score_one(self, event: Event, ekey: tuple[str, str] | None) -> bool:
        """The common path: one chunk of an open episode, in the steady state, decoded,
        checked and scored in one compiled call (``CompiledRound.score_one``) and published as
        ``_take_chunk`` and a round of one would publish it. False when the chunk is anything else
        (nothing changed then): the general path takes it."""
        kind, key, payload, t_recv = event
        if kind != CHUNK or ekey is None:
            return False
        info = self.table.info.get(ekey)
        if info is None or info.base != key[: -len("chunk")] or ekey in self._closing_keys:
            return False  # a new episode, a key to check, or one to close first (the general path)
        mcap = self.mcap
        try:
            table = self.table
            scored = self._compiled.score_one(payload, info.slot, table, table.prev, self.tasks.h0, self.tasks.c0,
                                              time.monotonic())
        except Exception:  # a bug must never take the sidecar down: the general path answers the chunk
            self._bug("internal:compiled", "internal error in the compiled one-chunk path")
            return False
        if scored is None:
            return False
        row = scored[-1]
        self._first_taken.setdefault(ekey, scored[0])
        self.stats.compiled_batches += 1
        self.stats.one_chunk_path += 1
        if mcap is None and self.observer is None and row[3] <= 0.5:
            try:  # no log, no fleet page, no new alert: the reply is all _publish would make of it
                self._publish_one(info, scored[0], scored[2], row, t_recv)
            except Exception:  # scored, not published: answered as a round that failed
                self._round_failed(self._round_of_one(info, scored, payload, t_recv, False))
            return True
        rnd = self._round_of_one(info, scored, payload, t_recv, mcap is not None)
        try:
            self._scored(rnd, [row])
        except Exception:  # scored, not published: answered as a round that failed
            self._round_failed(rnd)
        return True

    def _publish_one(self, info: EpisodeInfo, step: int, t_ns: int | None, row: tuple, t_recv: int) -> None:
        """``_scored`` and ``_publish`` for a round of one chunk that is answered and raises no alert,
        with no log and no observer: its reply and its counts."""
        self._out.append(self._score_reply(info, step, t_ns, row, t_recv))
        stats = self.stats
        stats.chunks += 1
        stats.batches += 1
        stats.batch_sizes.add_one(1)
        stats.replies += 1

    def _round_of_one(self, info: EpisodeInfo, scored: tuple, payload: bytes, t_recv: int, actions: bool) -> Round:
        """The round of one chunk that ``score_one`` scored, for ``_publish`` (``actions``: with the
        chunk's array, a view of the payload, which only a log reads)."""
        rnd = Round()
        rnd.add(info, self._compiled.chunk_msg(payload, scored, actions), t_recv)
        return rnd

    def _fair(self, events: Iterable[Event]) -> list[Event]:
        """This batch's share of every robot's messages, in each robot's order.

        A robot gets at most ``fair_share`` chunks/ends and ``fair_share_bytes`` of payload per
        batch (its first message always goes); the rest wait (in order) in its backlog and go
        first in the next batches. So a robot that floods the sidecar delays itself, and every
        other robot's chunk is scored in the first batch that reads it, behind at most a share
        of the flood (DESIGN §9, isolation). The share counts bytes as well as messages because a
        message's cost grows with its size: a message of 21 kB of empty maps took 2.9-3.3 ms to
        decode (1.0 ms without msgpack's object hook), and 256 of them made one batch 0.75 s long
        for everyone."""
        backlog = self._backlog
        now = time.monotonic()
        if not backlog and type(events) is list and len(events) == 1:  # the latency path: one message, none held
            event = events[0]
            return events if event[0] > END or self._admitted(_robot_of(event[1]), event, now) else []
        share, share_bytes = self.config.fair_share, self.config.fair_share_bytes
        admitted = self._admitted
        taken: dict[str, list[int]] = {}  # robot -> [messages, payload bytes] in this batch
        batch: list[Event] = []
        for robot in list(backlog):  # the held-back messages first
            dq = backlog[robot]
            n = size = held = 0
            while dq and n < share and (n == 0 or size + len(dq[0][2]) <= share_bytes):
                event = dq.popleft()
                batch.append(event)
                n += 1
                size += len(event[2])
                held += held_size(event)
            self._unhold(robot, n, held)
            taken[robot] = [n, size]
            if not dq:
                del backlog[robot], self._backlog_bytes[robot]
        for event in events:
            if event[0] > END:  # robot gone, embedding done: no robot's share
                batch.append(event)
                continue
            robot = _robot_of(event[1])
            if not admitted(robot, event, now):
                continue
            size = len(event[2])
            dq = backlog.get(robot)
            if dq is None:
                t = taken.get(robot)
                if t is None:
                    taken[robot] = [1, size]
                    batch.append(event)
                    continue
                if t[0] < share and t[1] + size <= share_bytes:
                    t[0] += 1
                    t[1] += size
                    batch.append(event)
                    continue
            held = held_size(event)
            robot_bytes = self._backlog_bytes.get(robot, 0)
            if dq is not None and len(dq) >= MAX_BACKLOG_PER_ROBOT or self.backlog >= MAX_BACKLOG or (
                    robot_bytes + held > MAX_BACKLOG_BYTES_PER_ROBOT or self.backlog_bytes + held > MAX_BACKLOG_BYTES):
                self._over_backlog(robot, event)
                continue
            if dq is None:
                dq = backlog[robot] = deque()
            dq.append(event)
            self._backlog_bytes[robot] = robot_bytes + held
            self.backlog += 1
            self.backlog_bytes += held
        return batch

    def _unhold(self, robot: str, n: int, held: int) -> None:
        """``n`` messages of ``held`` bytes (``held_size``) left ``robot``'s backlog."""
        self._backlog_bytes[robot] -= held
        self.backlog -= n
        self.backlog_bytes -= held

    def _admitted(self, robot: str, event: Event, now: float) -> bool:
        """Whether ``robot``'s rate lets this chunk/end in. Over it, the message is dropped here,
        before it costs anything; the first one in a second is answered ``rate_limited``. A chunk
        (not a replay) of a robot whose chunks took the Python path lately costs
        ``PYTHON_PATH_COST`` here (``COSTLY_FOR_S``), and is not charged again when scored."""
        since = self._costly.get(robot)
        costly = (since is not None and now - since < COSTLY_FOR_S and event[0] == CHUNK
                  and proto.REPLAY_TRUE_BYTES not in event[2])
        try:
            if self.quotas.message(robot, now, PYTHON_PATH_COST if costly else 1.0):
                if costly:
                    self._precharged[robot] += 1
                return True
            self.stats.quota_drops += 1
        except ProtocolError as exc:
            self._refuse_event(event, exc)
        return False

    def drop_muted(self, key: str) -> bool:
        """Drop a chunk/end of a muted robot (``RobotQuotas.is_muted``) before its payload is
        read: what ``_fair`` would do with it, at the cost of a look-up. True when dropped. For
        the transport's drain loop, while ``quotas.muted`` is not empty."""
        if self.quotas.is_muted(_robot_of(key), time.monotonic()):
            self.stats.quota_drops += 1
            self.stats.dropped_unread += 1
            return True
        return False

    def _over_backlog(self, robot: str, event: Event) -> None:
        """Drop a message of a robot whose backlog is full, unanswered, like one lost in flight.
        It is back-pressure, not a fault of the message: the thin client resends a chunk whose
        reply is late. An error reply would do worse: a robot's burst of resends after a
        stall is mostly copies of steps already held, and a refused copy made the client give up a
        step that the sidecar then scored from the backlog."""
        self.stats.quota_drops += 1
        self.stats.backlog_drops += 1
        waiting = len(self._backlog.get(robot, ()))
        if waiting:
            self._warn("backlog_full", "robot %s has more waiting than the sidecar holds for one robot (%d messages, "
                       "%d bytes): its messages are dropped until it is served", proto.short(robot, 80),
                       waiting, self._backlog_bytes.get(robot, 0))
        else:  # one message over what is held for a robot (a max_payload raised past it)
            self._warn("backlog_full", "robot %s sent a message of %d bytes past its share of a turn, more than the "
                       "sidecar holds back for one robot (%d bytes): dropped", proto.short(robot, 80), held_size(event),
                       MAX_BACKLOG_BYTES_PER_ROBOT)

    def _dispatch(self, event: Event) -> None:
        kind, a, b, t = event
        try:
            if kind == CHUNK:
                self._take_chunk(a, b, t)
            elif kind == END:
                self._take_end(a, b)
            elif kind == ROBOT_GONE:
                self._flush()
                self._robot_gone(a)
            elif kind == EMBEDDED:
                self._resume_parked()
        except Exception:  # a bug must never take the sidecar down
            self._bug(f"internal:{kind}", "internal error on a %s event", kind)
            if kind in (CHUNK, END) and isinstance(a, str):
                self._refuse_event(event, ProtocolError("internal", "the sidecar failed on this message"))
            else:
                self.stats.errors["internal"] += 1

    def _refuse_event(self, event: Event, exc: ProtocolError) -> None:
        """An error reply to a chunk/end event, matched to its step and t_ns where readable."""
        _kind, key, payload, _t = event
        parts = key.split("/")
        try:  # a payload too big or with too many objects to decode: an unmatched error reply
            proto.check_object_count(payload, self.max_objects, self._count_objects)
            step, t_ns = _step_and_t_ns(proto.decode_map(payload, self.config.max_payload))
        except Exception:  # noqa: BLE001 - undecodable: an unmatched error reply
            step = t_ns = None
        self._reply_error(key.rsplit("/", 1)[0] + "/score", parts[-3] if len(parts) >= 3 else "",
                          parts[-2] if len(parts) >= 3 else "", step, t_ns, exc)

    # ---- episodes waiting for their task's embedding --------------------------------------------
    def _park_if_waiting(self, event: Event) -> bool:
        """Hold ``event`` behind its episode's parked step 0 (keeps the episode's order)."""
        parts = event[1].split("/")
        ekey = (parts[-3], parts[-2]) if len(parts) >= 3 else None
        waiting = self._parked.get(ekey)
        if waiting is None:
            return False
        if len(waiting) >= MAX_PARKED_PER_EPISODE or not self._room_to_park(ekey[0], event):
            # dropped unanswered, as if lost (the client resends): most of what comes while a
            # text is embedded is the client resending the waiting step 0, and a refused copy
            # made the client give up a step 0 the sidecar then scored (as ``_over_backlog``)
            self.stats.quota_drops += 1
            self.stats.parked_drops += 1
        else:
            waiting.append(event)
            self._hold_parked(ekey[0], [event], 1)
        return True

    def _park(self, ekey: tuple[str, str], event: Event, text: str) -> None:
        if not self._room_to_park(ekey[0], event):
            self._refuse_event(event, ProtocolError("rate_limited", "too many messages queued behind task embeddings"))
            if text not in self._parked_on:  # nothing else waits for it: the thread need not embed it
                self.tasks.cancel(text, ekey[0])
            return
        self._parked[ekey] = [event]
        self._parked_on.setdefault(text, []).append(ekey)
        self._hold_parked(ekey[0], [event], 1)

    def _room_to_park(self, robot: str, event: Event) -> bool:
        """Whether ``event`` fits in the parked messages: in all, and in ``robot``'s part, which is
        an eighth of the whole, so one robot's episodes cannot fill it and have every other
        robot's new task refused (a security test did, within its quotas: 60 episodes of new
        texts with 200 chunks behind each)."""
        held = held_size(event)
        mine = self._parked_by_robot.get(robot, (0, 0))
        return (self._parked_count < MAX_PARKED and self._parked_bytes + held <= MAX_PARKED_BYTES
                and mine[0] < MAX_PARKED // 8 and mine[1] + held <= MAX_PARKED_BYTES // 8)

    def _hold_parked(self, robot: str, events: list[Event], sign: int) -> None:
        """Count ``events`` of ``robot`` into (sign 1) or out of (sign -1) the parked messages."""
        n = sign * len(events)
        size = sign * sum(map(held_size, events))
        self._parked_count += n
        self._parked_bytes += size
        count, held = self._parked_by_robot.get(robot, (0, 0))
        if count + n:
            self._parked_by_robot[robot] = (count + n, held + size)
        else:
            self._parked_by_robot.pop(robot, None)

    def _unpark(self, robot: str, events: list[Event]) -> None:
        """``events`` of ``robot`` left the parked messages."""
        self._hold_parked(robot, events, -1)

    def _resume_parked(self) -> None:
        """Send the messages of episodes whose text is now embedded (or failed) on, in order."""
        for text in self.tasks.take_finished():
            for ekey in self._parked_on.pop(text, ()):
                events = self._parked.pop(ekey, [])
                self._unpark(ekey[0], events)
                for event in events:
                    if not (self._parked and self._park_if_waiting(event)):  # a restart may park it again
                        self._dispatch(event)

    def tick(self, now: float | None = None) -> None:
        """Idle work: flush the log and close idle episodes."""
        if self.mcap is not None:
            self.mcap.flush()
        self.sweep(time.monotonic() if now is None else now)

    def sweep_due(self, now: float) -> bool:
        return now - self._last_sweep > 1.0

    def sweep(self, now: float) -> None:
        """Close the episodes idle for longer than ``idle_timeout`` as aborted."""
        self._last_sweep = now
        for info in self.table.idle(now, self.config.idle_timeout):
            self._close_episode(info, "aborted", END_IDLE, {})
        self.quotas.sweep(now)
        for robot in [r for r, t in self._costly.items() if now - t >= COSTLY_FOR_S]:  # names come and go
            del self._costly[robot]
            self._precharged.pop(robot, None)
        self.table.prev.drop_empty_blocks()

    def _flush(self) -> None:
        """Score the pending rounds in order (one batched LSTM step each)."""
        rounds, self._rounds, self._pending = self._rounds, [], {}
        for rnd in rounds:
            try:
                self._score_round(rnd)
            except Exception:
                self._round_failed(rnd)
        self.tasks.rounds_scored()

    def _round_failed(self, rnd: Round) -> None:
        """A bug while scoring or publishing a round: logged, and each chunk answered ``internal``."""
        self._bug("internal:round", "internal error while scoring a round of %d chunks", len(rnd))
        for info, msg in zip(rnd.infos, rnd.msgs):
            self._reply_error(info.score_key, info.robot, info.episode, msg.step, msg.t_ns,
                              ProtocolError("internal", "the sidecar failed to score this chunk"))

    # ---- one chunk in ---------------------------------------------------------------------------
    def _take_chunk(self, key: str, payload: bytes, t_recv: int) -> None:
        base = key[: -len("chunk")]
        score_key = base + "score"
        parts = key.split("/")
        robot, episode = (parts[-3], parts[-2]) if len(parts) >= 3 else ("", "")
        step = t_ns = None
        ekey = (robot, episode)
        if self._closing_keys:
            self._close_now(ekey)
        known = self.table.info.get(ekey)
        if known is None:  # before decoding: a robot opening episodes in a loop costs a look-up each
            try:
                if self._at_episode_quota(robot):
                    self.stats.quota_drops += 1
                    return
            except ProtocolError as exc:  # the refusal answered this second, matched to its step
                self._refuse_event((CHUNK, key, payload, t_recv), exc)
                return
        try:
            if known is None or known.base != base:  # an open episode's key was checked when it opened
                proto.parse_episode_key(key, self.prefix)
            objects = proto.check_object_count(payload, self.max_objects, self._count_objects)
            msg = self._fast_chunk(payload, self.config.max_payload) \
                if objects is None or objects <= proto.FAST_CHUNK_OBJECTS else None  # the common case, or None
            if msg is None:
                raw = proto.decode_map(payload, self.config.max_payload)
                step, t_ns = _step_and_t_ns(raw)
                msg = proto.parse_chunk(raw, self.config.max_meta_bytes)
            else:  # a refusal below names its chunk, or the client cannot match it
                step, t_ns = msg.step, msg.t_ns
            hh, d = msg.actions.shape
            if hh > self.config.max_horizon or d > self.config.max_dim:
                raise ProtocolError("bad_shape", f"chunk of {hh}x{d} exceeds this sidecar's limit of "
                                                 f"{self.config.max_horizon}x{self.config.max_dim} (max_horizon x max_dim)")
        except ProtocolError as exc:
            self._refused(known, score_key, robot, episode, step, t_ns, exc)
            return
        pend = self._pending.get(ekey)
        if msg.replay:
            held = pend[0] if pend is not None else known
            if held is not None:
                next_step = pend[1] if pend is not None else int(self.table.step[held.slot]) + 1
                if (msg.step == 0 and msg.t_ns == held.start_t_ns) or 0 < msg.step < next_step:
                    # A replay of steps this sidecar already holds (the client replays to every
                    # sidecar when a new one appears): the originals were or will be answered.
                    self.stats.duplicate_replays += 1
                    return
        elif msg.step == 0 and (pend is not None or known is not None):
            held = pend[0] if pend is not None else known
            if msg.t_ns is not None and msg.t_ns == held.start_t_ns and msg.task == held.task \
                    and _actions_hash(msg.actions) == held.start_actions:
                # the step 0 that opened the episode held, sent again (its reply was late): a
                # resend, not a restart (a client's restart has a later t_ns, a sender that
                # reuses t_ns other actions). Taken for one, it closed the episode as "restart"
                # and opened it anew: one episode became two in the logs and its alert fired twice.
                try:
                    resent = self._resent(held, msg, self._first_taken.get(ekey) == 0, t_recv)
                except ProtocolError:  # other actions than the step 0 held: not a copy, a restart
                    resent = None
                if resent:
                    return
                if resent is False:  # the episode has gone past step 0: its score is gone
                    expected = pend[1] if pend is not None else self.table.step.item(held.slot) + 1
                    self._refused(known, score_key, robot, episode, msg.step, msg.t_ns, ProtocolError(
                        "bad_step", f"step 0 repeats the episode: expected step {expected}", {"expected_step": expected}))
                    return
        try:
            if msg.step == 0:
                if pend is not None:
                    self._flush()
                try:
                    info = self._start_episode(robot, episode, msg, self.table.get(robot, episode), score_key, base)
                except EmbeddingPending as wait:
                    self._park(ekey, (CHUNK, key, payload, t_recv), wait.text)
                    return
                except _Dropped:
                    self.stats.quota_drops += 1
                    return
                r = 0
            else:
                if pend is not None:
                    info, expected, dim, r = pend
                    r += 1
                else:
                    info = known
                    if info is None:
                        self._reply_resync(score_key, robot, episode, msg)
                        return
                    expected, dim, r = self.table.step.item(info.slot) + 1, self.table.dim.item(info.slot), 0
                if msg.step != expected:
                    # a copy of a step this batch took is queued; one below the first it took was
                    # superseded by a later step (bad_step), whether or not that one is scored yet
                    first = self._first_taken.get(ekey)
                    if msg.step < expected and not msg.replay and (first is None or msg.step >= first) \
                            and self._resent(info, msg, first is not None, t_recv):
                        return  # a client's resend of a step already taken (its reply may have been lost)
                    what = "repeats" if msg.step < expected else "skips ahead of"
                    raise ProtocolError("bad_step", f"step {msg.step} {what} the episode: expected step {expected}",
                                        proto.replay_fields(expected))  # one that skips ahead is replayed
                if d != dim:  # the parser has checked shape and values; D is the episode's to check
                    raise ProtocolError("dim_changed", f"action dimension changed mid-episode: expected D={dim}, got {d}")
                self._reserve(hh, d, info.slot)
        except ProtocolError as exc:
            self._refused(known, score_key, robot, episode, msg.step, msg.t_ns, exc)
            return
        while len(self._rounds) <= r:
            self._rounds.append(Round())
        self._rounds[r].add(info, msg, t_recv)
        self._pending[ekey] = (info, msg.step + 1, d, r)
        if msg.step == 0:  # a (re)start: what this batch took of the episode before is another episode's
            self._first_taken[ekey] = 0
        else:
            self._first_taken.setdefault(ekey, msg.step)

    def _start_episode(self, robot, episode, msg, info, score_key, base) -> EpisodeInfo:
        """Validate a step-0 header and open (or restart) the episode. Raises before any change."""
        cfg = self.config
        timeout = msg.timeout if msg.timeout is not None else self.probe.default_timeout
        if self.probe.features.time_input == "timeout" and timeout is None:
            raise ProtocolError("missing_field", "this model's time input is k/(T-1): step 0 must carry 'timeout' (T, in chunks)")
        if msg.task is not None and len(msg.task) > cfg.max_task_chars:
            raise ProtocolError("bad_field", f"task text of {len(msg.task)} characters is over this sidecar's "
                                             f"max_task_chars ({cfg.max_task_chars})")
        self._check_meta(msg.meta)
        if info is None and self._at_episode_quota(robot):
            raise _Dropped
        if not self.tasks.holds(msg.task, msg.task_embedding):
            self.quotas.new_task(robot, time.monotonic(), self.tasks.key_of(msg.task, msg.task_embedding))
        emb_idx = self.tasks.index(msg.task, msg.task_embedding, robot)
        tau = self.probe.threshold(cfg.alpha, msg.task)  # its task's own (k-shot calibrated), else the model's
        self._reserve(*msg.actions.shape, None)  # the last check: nothing has changed yet
        if info is not None:
            self._close_episode(info, "aborted", END_RESTART, {})
        try:
            info = self.table.open(robot, episode, msg.task, msg.task_embedding is not None, emb_idx,
                                   timeout, msg.meta, time.monotonic(), tau)
        except TableFull as exc:
            raise ProtocolError("too_many_episodes", str(exc)) from None
        info.base = base
        info.score_kx = self._reply_key(score_key)
        info.start_t_ns = msg.t_ns
        info.start_actions = _actions_hash(msg.actions)
        self.stats.episodes_opened += 1
        self._ended_here.pop((robot, episode), None)  # the name is an open episode's again
        log.info("episode open %s/%s task=%r", robot, episode, msg.task)
        if self.mcap is not None:
            self.mcap.episode_start(robot, episode, msg.task, msg.task_embedding is not None, msg.timeout,
                                    msg.stride, msg.meta, msg.t_ns, task_embedding=msg.task_embedding)
        return info

    def _at_episode_quota(self, robot: str) -> bool:
        """Whether ``robot`` holds ``max_episodes_per_robot`` open episodes: then a new one is
        refused, answered once a second (``too_many_episodes``, raised) and else dropped (True)."""
        limit = self.config.max_episodes_per_robot
        if len(self.table.by_robot.get(robot, ())) < limit:
            return False
        return not self.quotas.refuse(robot, time.monotonic(), lambda: ProtocolError(
            "too_many_episodes", f"robot {robot!r} holds {limit} open episodes (max_episodes_per_robot); "
                                 f"more refusals in the next second are not answered"))

    def _reserve(self, h: int, d: int, slot: int | None) -> None:
        """Room for this chunk as its episode's previous chunk, or too_large (so that running out
        of memory refuses this chunk only, before any state changes)."""
        try:
            self.table.prev.reserve(h, d, slot)
        except MemoryError:
            raise ProtocolError("too_large", f"no memory to keep a {h}x{d} chunk") from None

    def _check_meta(self, meta: dict) -> None:
        if meta:
            try:
                size = len(json.dumps(meta))
            except (TypeError, ValueError) as exc:  # a value JSON has no form for: msgpack's Timestamp
                # (extension -1, which msgpack decodes itself) had been answered "internal"
                raise ProtocolError("bad_field", f"field 'meta' holds a value that is not JSON ({exc})") from None
            if size > self.config.max_meta_bytes:
                raise ProtocolError("bad_field", f"field 'meta' is {size} bytes as JSON, over this sidecar's "
                                                 f"max_meta_bytes ({self.config.max_meta_bytes})")

    # ---- the batched step -----------------------------------------------------------------------
    def _score_round(self, rnd: Round) -> None:
        """One batched step for every chunk of the round: compiled (``sidecar/compiled_round.py``)
        when the round is the common one and the extension is built, else the Python path."""
        if len(rnd) == 0:
            return
        if self._compiled is None:
            self._scored(rnd, self._score_round_python(rnd))
            return
        rows = self._score_round_compiled(rnd)
        self._scored(rnd, rows if rows is not None else self._score_round_python_charged(rnd))

    def _score_round_python_charged(self, rnd: Round) -> list[list[float]]:
        """The Python path where the compiled one serves: each chunk's robot pays its cost (now,
        unless it paid at admission), and for ``COSTLY_FOR_S`` its chunks pay at admission
        (``_admitted``)."""
        charge, now, costly, precharged = self.quotas.charge, time.monotonic(), self._costly, self._precharged
        for info in rnd.infos:
            robot = info.robot
            costly[robot] = now
            if precharged.get(robot):
                precharged[robot] -= 1
            else:
                charge(robot, PYTHON_PATH_COST - 1)
        return self._score_round_python(rnd)

    def _score_round_compiled(self, rnd: Round) -> list[list[float]] | None:
        """The round's rows from the compiled round; a round of several chunk shapes or dtypes,
        which it does not take whole, is scored one group at a time (by shape, dtype, and whether
        the episode's last chunk had that shape; a group it does not take either, by the Python
        path). None: one group, not taken. Episodes are
        independent within a round, so groups score as the whole round would. A round went to
        the Python path whole before, so one robot sending chunks of a new H each step (valid,
        within its rate) had every other robot's chunks of its rounds scored there too: a calm
        robot's p50 1.35 ms went to 11-16 ms (a review)."""
        res = self._compiled.score(rnd.msgs, rnd.infos, self.table, self.tasks.h0, self.tasks.c0, time.monotonic())
        if res is not None:
            self.stats.compiled_batches += 1
            return res.tolist()
        # a chunk whose episode's previous chunk had another shape is a group of its own kind: the
        # compiled round refuses a group with one such chunk in it, and the whole group would
        # have been charged (a robot alternating H could send a calm robot's chunks of its H to
        # the Python path, charged, in every round it shared with them)
        prev = self.table.prev
        block, shapes = prev.block, prev.shapes
        groups: dict[tuple, list[int]] = {}
        for i, (info, msg) in enumerate(zip(rnd.infos, rnd.msgs)):
            shape = msg.actions.shape
            b = int(block[info.slot])
            same = msg.step == 0 or (b >= 0 and shapes[b] == shape)
            groups.setdefault((shape, msg.actions.dtype.str, same), []).append(i)
        if len(groups) == 1:
            return None
        rows: list = [None] * len(rnd)
        for members in groups.values():
            part = Round()
            for i in members:
                part.add(rnd.infos[i], rnd.msgs[i], rnd.t_recv[i])
            res = self._compiled.score(part.msgs, part.infos, self.table, self.tasks.h0, self.tasks.c0,
                                       time.monotonic())
            if res is not None:
                self.stats.compiled_batches += 1
                part_rows = res.tolist()
            else:
                part_rows = self._score_round_python_charged(part)
            for i, row in zip(members, part_rows):
                rows[i] = row
        return rows

    def _scored(self, rnd: Round, rows: list[list[float]]) -> None:
        """A scored round counted and published."""
        n = len(rnd)
        self.stats.chunks += n
        self.stats.batches += 1
        self.stats.batch_sizes.add_one(n)
        self._publish(rnd, rows)

    def _score_round_python(self, rnd: Round) -> list[list[float]]:
        """The definition of a round's scoring (B = 1 included: then the table is read and written
        through a slice, which costs a fraction of a gather); its results as ``compiled_round``'s
        rows: [p, p_max, alert, new_alert, tce, acm, time, tau] per chunk."""
        n = len(rnd)
        tb = self.table
        msgs = rnd.msgs
        idx = slice(rnd.infos[0].slot, rnd.infos[0].slot + 1) if n == 1 else np.array([i.slot for i in rnd.infos], np.int64)
        steps = np.array([m.step for m in msgs], np.int64)
        strides = np.array([m.stride for m in msgs], np.int64)
        shapes = np.array([m.actions.shape for m in msgs], np.int64).reshape(n, 2)
        hs, ds = shapes[:, 0], shapes[:, 1]
        first = steps == 0
        feats = self._features(msgs, idx, steps, strides, hs, ds, first)
        h, c = tb.h[:, idx], tb.c[:, idx]
        if first.any():
            h, c = h.copy(), c.copy()  # the table is written only after the step succeeded
            e = tb.emb_idx[idx][first]
            h[:, first] = self.tasks.h0[:, e]
            c[:, first] = self.tasks.c0[:, e]
        p, h1, c1 = self.probe.step(feats, h, c)
        p_max, alert, new_alert = tb.record_scores(idx, steps, first, p, h1, c1, ds, tb.tau[idx], time.monotonic())
        return np.column_stack([p, p_max, alert, new_alert, feats, tb.tau[idx]]).tolist()

    def _features(self, msgs, idx, steps, strides, hs, ds, first) -> np.ndarray:
        """(n, 3) features of a round, and each chunk kept as its episode's previous chunk.

        Chunks of one (H, D) -- the usual case -- are stacked as they are; otherwise they are
        grouped by D and zero-padded to the group's longest H (``tce_batch`` and ``acm_batch``
        take each chunk's real length)."""
        tb = self.table
        n = len(msgs)
        acm = self.probe.features.acm
        feats = np.empty((n, 3), np.float64)
        h_all, d_all = int(hs.max()), int(ds.max())
        if h_all == int(hs.min()) and d_all == int(ds.min()):
            groups = [(slice(None), idx, h_all, d_all, np.stack([m.actions for m in msgs]).astype(np.float64, copy=False))]
        else:
            groups = []
            for d in np.unique(ds).tolist():
                sel = np.flatnonzero(ds == d)
                h_max = int(hs[sel].max())
                cur = np.zeros((len(sel), h_max, d), np.float64)
                for j, i in enumerate(sel):
                    a = msgs[i].actions
                    cur[j, : a.shape[0]] = a
                groups.append((sel, idx[sel], h_max, d, cur))
        for sel, slots, h_max, d, cur in groups:
            prev, prev_len = tb.prev.gather(slots, d)
            tce = tce_batch(prev, prev_len, cur, hs[sel], strides[sel])
            feats[sel, 0] = np.where(first[sel], 0.0, tce)  # TCE = 0 at step 0
            feats[sel, 1] = acm_batch(cur, hs[sel], strides[sel], acm)
            tb.prev.store(slots, cur, hs[sel])
        ti = self.probe.features.time_input
        feats[:, 2] = time_feature(steps, ti, tb.timeout[idx] if ti == "timeout" else None)
        return feats

    def _publish(self, rnd: Round, rows: list[list[float]]) -> None:
        """Replies, the first alert and the log records of a scored round (``rows`` as
        ``compiled_round.RESULT_COLUMNS``)."""
        out = self._out
        pack = self._pack
        sid = self.id
        mcap = self.mcap
        replies = 0
        for info, msg, t_recv, row in zip(rnd.infos, rnd.msgs, rnd.t_recv, rows):
            pj, pm, al, new_alert, tce, acm, ti, tau = row
            al = al > 0.5
            answer = not msg.replay or msg.want_score
            if mcap is not None:
                mcap.chunk(info.robot, info.episode, msg.step, msg.actions, msg.stride, msg.t_ns, msg.replay)
                mcap.features(info.robot, info.episode, msg.step, tce, acm, ti)
                mcap.score(info.robot, info.episode, msg.step, pj, pm, al, tau, msg.t_ns, "ok")
            if msg.replay:
                self.stats.replays += 1
            if answer:
                out.append(self._score_reply(info, msg.step, msg.t_ns, row, t_recv))
                replies += 1
            if new_alert > 0.5 and answer and not msg.alerted:
                # A replay the client wants no answer to is history: its score, and the alert with
                # it, went out (and into a log) when the step was first scored, here or elsewhere.
                # So did the alert of one the client says it has had the alert for ("alerted"):
                # the replica that scored the step first alerted, and its score did not reach the
                # client before the episode moved (a second alert record in the logs otherwise).
                self.stats.alerts += 1
                log.info("ALERT %s/%s step %d p %.3f p_max %.3f tau %.3f", info.robot, info.episode, msg.step, pj, pm, tau)
                if mcap is not None:
                    mcap.alert(info.robot, info.episode, msg.step, pj, pm, tau, info.task, msg.t_ns)
                out.append((info.alert_key, pack(proto.alert_message(
                    info.robot, info.episode, msg.step, pj, pm, tau, info.task, msg.t_ns, sid)), None))
        self.stats.replies += replies
        if self.observer is not None:
            self.observer.scored(rnd.infos, rnd.msgs, [r[0] for r in rows], [r[1] for r in rows],
                                 [r[3] > 0.5 for r in rows])

    def _score_reply(self, info: EpisodeInfo, step: int, t_ns: int | None, row: tuple, t_recv: int) -> Put:
        """The score reply of a scored chunk (``row`` as ``compiled_round.RESULT_COLUMNS``)."""
        return (info.score_kx, self._score_bytes(info.robot, info.episode, step, row[0], row[1], row[2] > 0.5, row[7],
                                                 t_ns, self.id), t_recv)

    def _refused(self, known: EpisodeInfo | None, score_key, robot, episode, step, t_ns, exc: ProtocolError) -> None:
        """A refused chunk: the error reply; its open episode stays as it was, but is not idle
        (its robot is still sending)."""
        if known is not None and self.table.get(robot, episode) is known:
            self.table.last_seen[known.slot] = time.monotonic()
        self._reply_error(score_key, robot, episode, step, t_ns, exc)

    def _reply_error(self, score_key, robot, episode, step, t_ns, exc: ProtocolError) -> None:
        self.stats.errors[exc.code] += 1
        self._warn(exc.code, "bad input, answered on %s: [%s] %s", proto.short(score_key, 120), exc.code, exc.message)
        if self.mcap is not None and robot and episode and isinstance(step, int) and step >= 0:
            try:
                self.mcap.score(robot, episode, step, None, None, False, self.tau, t_ns, "error", exc.code)
            except Exception:
                log.exception("cannot log an error reply")
        if "*" in score_key:  # a put on a wildcard key (`**`, `*`, `$*`): counted, not answered, since
            return            # a reply there would reach every robot whose keys it matches
        self._out.append((score_key, self._pack(proto.error_message(
            robot, episode, step, t_ns, exc, self.tau, self.model_info, self.id)), None))

    def _reply_resync(self, score_key, robot, episode, msg: proto.ChunkMsg) -> None:
        self.stats.resyncs += 1
        if self.mcap is not None:
            self.mcap.score(robot, episode, msg.step, None, None, False, self.tau, msg.t_ns, "resync")
        self._out.append((score_key, self._pack(proto.resync_message(
            robot, episode, msg.step, msg.t_ns, 0, self.tau, self.model_info, self.id)), None))

    # ---- episode end, liveliness ----------------------------------------------------------------
    def _take_end(self, key: str, payload: bytes) -> None:
        score_key = key[: -len("end")] + "score"
        parts = key.split("/")
        robot, episode = (parts[-3], parts[-2]) if len(parts) >= 3 else ("", "")
        try:
            proto.parse_episode_key(key, self.prefix)
            proto.check_object_count(payload, self.max_objects, self._count_objects)
            end = proto.parse_end(proto.decode_map(payload, self.config.max_payload), self.config.max_meta_bytes)
            self._check_meta(end.meta)
        except ProtocolError as exc:
            self._reply_error(score_key, robot, episode, None, None, exc)
            return
        if end.want_ack and end.t_ns is not None:
            ekey = (robot, episode)
            if self._acked_ends.get(ekey, _ABSENT) == end.t_ns:  # a resend of an end taken here: its ack was lost
                self.stats.ends_resent += 1
                self._acked_ends.move_to_end(ekey)
                self._ack_end(score_key, robot, episode, end)
                return
        if (robot, episode) in self._pending:
            self._flush()
        info = self.table.get(robot, episode)
        if info is not None and end.t_ns is not None and info.start_t_ns is not None and end.t_ns < info.start_t_ns:
            # sent before the episode held under this name began: the resend of an earlier
            # episode's end (its first copy lost, the name reused since). Closing this one with
            # it cut the new episode in two and gave it the old outcome; logged, a reader would
            # take it for the new one's end. Acknowledged, so its sender stops, and not logged
            self.stats.stale_ends += 1
            log.info("end of an earlier episode %s/%s (t_ns %d before this one's start): acknowledged, not logged",
                     robot, episode, end.t_ns)
            if end.want_ack:
                self._ack_end(score_key, robot, episode, end)
            return  # (before the closing check below: the held episode is still to be closed if its robot went)
        if self._closing_keys:  # the robot's token went, its episodes not all closed yet: the end closes this one
            self._closing_keys.pop((robot, episode), None)
        ended = self._ended_here.get((robot, episode), _ABSENT) if info is None else _ABSENT
        if ended is not _ABSENT and ended is not _CLOSED_BY_SIDECAR and (
                ended is None or end.t_ns is None or end.t_ns == ended):
            self.stats.duplicate_ends += 1
            log.info("end for %s/%s, which ended here already: a copy, not logged", robot, episode)
        elif info is None:
            # Not held here, but it may have been elsewhere: an episode whose shard moved to this
            # replica (or whose replica died) since its last chunk. The end may come only here
            # (a v1 end is sent once), so the outcome is logged here: a reader merging the
            # replicas' logs ends the episode with it (the old owner logged a provisional end).
            # Steps and p_max are the old owner's to know. It is counted closed here (by the end's
            # own word on whether it alerted): the old owner counted it moved, not closed, so an
            # episode that moved between its last chunk and its end was closed in no metric.
            # One this sidecar closed itself (idle, a lost robot) was counted closed then: its end
            # is logged (a reader takes its outcome) and not counted twice.
            within = self.quotas.unheld_end(robot, time.monotonic())
            if not within and self.mcap is not None:  # more than a moved episode explains: not logged
                self.stats.unheld_ends_not_logged += 1  # (the disk is everyone's), counted, nor
                return  # acknowledged: a resend may be taken later
            if within and self.mcap is not None:
                log.info("end for an episode not held here %s/%s (%s): logged", robot, episode, end.outcome)
                self.mcap.episode_end(robot, episode, end.outcome, 0, None, False, None, END_MESSAGE, end.meta, None)
            counted = ended is _CLOSED_BY_SIDECAR
            if counted:
                del self._ended_here[(robot, episode)]
            if within and not counted:  # (with no log, one past the rate is acknowledged, as before, uncounted)
                self.stats.episodes_closed[END_MESSAGE] += 1
                if self.observer is not None:
                    self.observer.closed_elsewhere(robot, episode, end.outcome, end.alerted)
        else:
            self._close_episode(info, end.outcome, END_MESSAGE, end.meta)
            self._remember_ended((robot, episode), end.t_ns)
        if end.want_ack:
            self._ack_end(score_key, robot, episode, end)
            if end.t_ns is not None:
                self._acked_ends[(robot, episode)] = end.t_ns
                self._acked_ends.move_to_end((robot, episode))
                if len(self._acked_ends) > ACKED_ENDS_KEPT:
                    self._acked_ends.popitem(last=False)

    def _ack_end(self, score_key: str, robot: str, episode: str, end: proto.EndMsg) -> None:
        """Acknowledge a taken end (``want_ack``): its sender stops resending it. Put with the
        batch's replies, after the end's log record was written (DESIGN §10: what is acknowledged
        is in the log, within the writer's flush interval)."""
        self._out.append((score_key, self._pack(proto.end_ack_message(robot, episode, end.outcome, end.t_ns, self.id)),
                          None))

    def _remember_ended(self, key: tuple[str, str], how: object) -> None:
        """File how this sidecar closed ``key`` (``_ended_here``), the last ACKED_ENDS_KEPT kept."""
        self._ended_here[key] = how
        if len(self._ended_here) > ACKED_ENDS_KEPT:
            self._ended_here.popitem(last=False)

    def _close_episode(self, info: EpisodeInfo, outcome: str, reason: str, meta: dict) -> None:
        tb, s = self.table, info.slot
        steps, p_max, alerted = int(tb.chunks[s]), float(tb.p_max[s]), bool(tb.alerted[s])
        first = int(tb.first_alert[s])
        self.table.close(info.robot, info.episode)
        self.stats.episodes_closed[reason] += 1
        if reason not in (END_MESSAGE, END_MOVED):  # counted closed here: an end coming later is not counted again
            self._remember_ended((info.robot, info.episode), _CLOSED_BY_SIDECAR)
        if self.observer is not None:
            self.observer.closed(info, outcome, reason, steps, p_max, alerted)
        log.info("episode closed %s/%s outcome=%s reason=%s steps=%d p_max=%.3f alerted=%s",
                 info.robot, info.episode, outcome, reason, steps, p_max, alerted)
        if self.mcap is not None:
            self.mcap.episode_end(info.robot, info.episode, outcome, steps, p_max, alerted,
                                  first if first >= 0 else None, reason, {**(info.meta or {}), **(meta or {})}, info.task)

    def _robot_gone(self, robot: str) -> None:
        """A robot's liveliness token went: its episodes are closed as aborted (provisional),
        CLOSES_PER_BATCH a batch (``_close_gone``). One of them that a chunk comes for first is
        closed then, before the chunk is handled (``_close_now``), as if closed at once; one that
        an end comes for is closed by the end, with its outcome (``_take_end``)."""
        self.stats.robot_gone_events += 1
        for ekey in [k for k in self._parked if k[0] == robot]:  # never opened: nothing to close or log
            self._unpark(robot, self._parked.pop(ekey))
        for episode in sorted(self.table.by_robot.get(robot, ())):
            info = self.table.get(robot, episode)
            if info is not None and (robot, episode) not in self._closing_keys:
                self._closing.append(info)
                self._closing_keys[(robot, episode)] = info

    def _close_gone(self, limit: int) -> None:
        """Close up to ``limit`` of the gone robots' episodes (those not closed another way since)."""
        closing, keys, info_of = self._closing, self._closing_keys, self.table.info
        for _ in range(min(limit, len(closing))):
            info = closing.popleft()
            ekey = (info.robot, info.episode)
            if keys.get(ekey) is info:
                del keys[ekey]
                if info_of.get(ekey) is info:
                    self._close_episode(info, "aborted", END_LIVELINESS, {})

    def _close_now(self, ekey: tuple[str, str]) -> None:
        """A chunk for an episode of a gone robot still to be closed: close it first."""
        info = self._closing_keys.pop(ekey, None)
        if info is not None and self.table.info.get(ekey) is info:
            self._close_episode(info, "aborted", END_LIVELINESS, {})

    # ---- status ---------------------------------------------------------------------------------
    def status_document(self, episodes: int = 0) -> dict:
        """The status document (JSON-ready); with ``episodes`` > 0, also the open episodes with
        the highest running max (what an operator watches for)."""
        doc = self.stats.document(
            id=self.id, model={**self.model_info, "path": self.config.model}, alpha=self.config.alpha, tau=self.tau,
            prefix=self.prefix, shards=self.owned_shards(), resends_answered=self.resends_answered, open_episodes=len(self.table),
            task_embeddings_cached=len(self.tasks), task_embeddings_pending=self.tasks.pending,
            task_embeddings_evicted=self.tasks.evictions, parked_messages=self._parked_count, parked_bytes=self._parked_bytes,
            backlog_messages=self.backlog, backlog_bytes=self.backlog_bytes, table_bytes=self.table.nbytes(), protocol=proto.VERSION,
            log=self.mcap.health() if self.mcap is not None else None, gc=gc_state(), settings=self.settings,
        )
        if episodes:
            tb = self.table
            rows = []
            infos = list(tb.info.values())
            if len(infos) > episodes:
                pm = tb.p_max[[i.slot for i in infos]]
                top = np.argpartition(-pm, int(episodes) - 1)[: int(episodes)]
                infos = [infos[j] for j in top]
            for info in infos:
                s = info.slot
                rows.append({"robot": info.robot, "episode": info.episode, "step": int(tb.step[s]),
                             "p": float(tb.p_last[s]), "p_max": float(tb.p_max[s]), "alert": bool(tb.alerted[s])})
            rows.sort(key=lambda row: row["p_max"], reverse=True)  # highest running max first (argpartition does not sort)
            doc["episode_list"] = rows
        return doc

    # ---- replicas (DESIGN §10, issue 9; sidecar/shards.py, the adapter's membership) -----------
    # Written apart from the rest by the replicas work: ownership is decided by the Zenoh adapter
    # (sidecar/server.py), which tells the engine what it owns and which shards it gave away.
    shards: list[str] | None = None  # the owned shards, set by the adapter; None = the config's pins, else all
    resends_answered = 0  # resends of the last scored step answered again from the table's state

    def owned_shards(self) -> list[str]:
        """The sorted two-hex-digit shards this engine serves (the status document's ``shards``)."""
        if self.shards is not None:
            return list(self.shards)
        from .shards import ALL_SHARDS

        return sorted(self.config.shards) if self.config.shards else list(ALL_SHARDS)

    def release_shards(self, shards: Iterable[str]) -> int:
        """Drop the episodes of shards this replica no longer owns (another replica serves them
        now, rebuilding each episode from the client's replay). Not an end: the episode goes on
        elsewhere, so the log gets an episode record with reason ``moved`` (outcome ``unknown``)
        that readers merging replicas' logs skip as an end. Returns how many were dropped.
        Called between batches (no round pending)."""
        gone = set(shards)
        n = len(self.prefix) + 1
        moved = [info for info in list(self.table.info.values()) if info.base[n:n + 2] in gone]
        for info in moved:
            self._close_episode(info, "unknown", END_MOVED, {})
        # names ended here may live on elsewhere now (reused for a new episode on the shard's new
        # owner): their next end, should the shard come back, is that episode's, not a copy
        for robot, episode in [k for k in self._ended_here if proto.shard(k[0]) in gone]:
            del self._ended_here[(robot, episode)]
        return len(moved)

    def drop_waiting_chunks(self) -> int:
        """Forget the chunks waiting here, in the fair-share backlog and parked behind a task's
        embedding, and the ends their senders resend until acknowledged; other ends stay, in
        their order. For a replica back from a freeze past its lease (``sidecar/freeze.py``): the
        clients have sent those chunks again to the replica that took its shards, and scored
        here as well they were scored twice. Returns how many it dropped."""
        dropped = 0
        for robot in list(self._backlog):
            dq = self._backlog[robot]
            gone, rest = _partition(dq, resent_until_answered)
            if not gone:
                continue
            self._unhold(robot, len(gone), sum(map(held_size, gone)))
            dropped += len(gone)
            if rest:
                self._backlog[robot] = deque(rest)
            else:
                del self._backlog[robot], self._backlog_bytes[robot]
        for ekey, events in self._parked.items():
            gone, rest = _partition(events, resent_until_answered)
            if gone:
                self._unpark(ekey[0], gone)
                events[:] = rest
                dropped += len(gone)
        return dropped

    def _same_actions_as_scored(self, slot: int, msg: proto.ChunkMsg) -> None:
        """A copy of the last scored step must repeat its chunk (kept as the previous chunk, to
        float32 precision): other actions are not a resend but another sender on the same robot
        and episode name, who must not get the first one's score. ``bad_step`` without
        ``expected_step``, which the client would take for a resend whose reply was lost."""
        _same_actions(self.table.prev.chunk(slot), msg, "already scored")

    def _same_actions_as_queued(self, info: EpisodeInfo, msg: proto.ChunkMsg) -> bool:
        """The same for a copy of a step this batch has queued but not scored yet: it must repeat
        the queued chunk. The episode's steps sit in consecutive rounds (``_take_chunk``), so the
        step's round is counted back from the last one taken. False when the step is not queued
        (scored before a flush earlier in the batch)."""
        _i, next_step, _d, r = self._pending[(info.robot, info.episode)]
        r -= next_step - 1 - msg.step
        if 0 <= r < len(self._rounds):
            rnd = self._rounds[r]
            for j, queued in enumerate(rnd.infos):
                if queued is info and rnd.msgs[j].step == msg.step:
                    _same_actions(rnd.msgs[j].actions, msg, "queued")
                    return True
        return False

    def _resent(self, info: EpisodeInfo, msg: proto.ChunkMsg, queued: bool, t_recv: int) -> bool:
        """A non-replay chunk of a step this engine has already taken: a client resending a chunk
        whose reply is late (DESIGN §10). True when handled here:

        - already taken in this batch (queued, or scored by the one-chunk path): the original is
          or will be answered; the copy is ignored if it repeats the original's actions, and is
          ``bad_step`` if not (another sender);
        - the last scored step: answered again from the table's state (p, p_max, alert of that
          step, the resend's t_ns), since the first reply may be what was lost; nothing is
          logged or recomputed, so the state and the log are as if it had not come. Its actions
          must be the step's own (kept as the previous chunk, to float32 precision): other
          actions are ``bad_step``, not another sender's score;
        - an earlier step (its reply lost, and later steps scored since): False, the usual
          ``bad_step`` error with ``expected_step`` past it; the client then knows the score is
          gone (the sidecar keeps only the last step's figures) and fails that step's future
          with ``reply_lost``.
        """
        s = info.slot
        last_scored = msg.step == self.table.step.item(s) and self.table.chunks.item(s) > 0
        if queued:
            found = (info.robot, info.episode) in self._pending and self._same_actions_as_queued(info, msg)
            if not found and last_scored:  # scored already in this batch (the one-chunk path, or before a flush)
                self._same_actions_as_scored(s, msg)
            self.stats.duplicate_replays += 1
            return True
        if not last_scored:
            return False
        self._same_actions_as_scored(s, msg)
        self.resends_answered += 1
        pm, tau = float(self.table.p_max[s]), float(self.table.tau[s])
        self._out.append((info.score_kx, self._score_bytes(info.robot, info.episode, msg.step, float(self.table.p_last[s]),
                                                           pm, bool(proto.alerts(pm, tau)), tau, msg.t_ns, self.id), t_recv))
        self.stats.replies += 1
        return True
