"""The thin ActProbe client for policy processes (zenoh, msgpack, numpy; no torch).

Stable API::

    from actprobe.clients import ProbeClient

    with ProbeClient(connect="tcp/127.0.0.1:7447") as client:       # the sidecar's endpoint
        ep = client.episode("robot-1", "ep-0001", task="put the bowl on the plate",
                            stride=5, timeout=60,                   # T: episode budget in chunks
                            on_alert=lambda alert: print("stop!", alert))
        for chunk in policy:                                        # (H, D) arrays
            ep.send(chunk)                                          # never waits: a concurrent.futures.Future
            # or: score = ep.score(chunk, timeout=0.05)              # waits: Score(step, p, p_max, alert, ...)
            # or: score = await ep.ascore(chunk)                     # asyncio
        ep.end("success")                                           # success / failure / unknown / aborted

- ``ProbeClient(connect=ENDPOINT | [ENDPOINTS], prefix="actprobe", mode="peer", session=None,
  zenoh_config_file=None, reply_timeout=10.0, retry_interval=0.2, retry_max_interval=1.0,
  sidecar_grace=2.0, ack_ends=True, compiled=True)``: one Zenoh session per process (or pass
  your own ``session``). ``compiled``: the common chunk and score reply go through the compiled
  codec (``compiled_wire``, built on install where a C compiler is) instead of Python, the same
  bytes and fields, tens of µs less per round trip; without it the client is pure Python. A
  Zenoh config file (TLS, credentials, endpoints, mode: what ``actprobe secure init`` writes for
  each robot) is used as written; ``connect`` and ``mode`` override it only when given (without a
  file: ``tcp/127.0.0.1:7447``, peer). ``wait_for_sidecar(timeout)`` waits until
  a sidecar's liveliness token is visible; ``flush(timeout)`` waits until the sidecars have handled
  everything this client sent (per robot: it reads nothing of other robots); ``end_resends`` and
  ``ends_unacknowledged`` count ends sent again and ends no sidecar acknowledged; ``status()``
  returns every sidecar's status document (an operator's call: a fleet's access control refuses
  it to robots).
- ``client.episode(robot, episode, task=None, task_embedding=None, stride=1, timeout=None,
  meta=None, on_alert=None, reply_timeout=None) -> Episode``. ``timeout`` is the protocol's
  episode budget T in chunks (needed by models with the ``timeout`` time input); how long to wait
  for a reply is ``reply_timeout`` (seconds). A robot's first episode declares its reply
  subscriptions and liveliness token; ``client.release_robot(robot)`` undeclares them once none
  of its episodes is open (a tap does, when a robot's last connection closes).
- ``Episode.send(chunk, stride=None) -> Future[Score]``; ``Episode.score(chunk, stride=None,
  timeout=None) -> Score``; ``await Episode.ascore(...)``; ``Episode.end(outcome, meta=None)``;
  ``Episode.on_alert`` (callable taking an ``Alert``, called once per episode from the client's
  worker thread, never from a Zenoh thread); ``Episode.step`` (steps sent), ``Episode.p_max``,
  ``Episode.alerted``, ``Episode.last_score``.
- Errors: a chunk the sidecar refuses fails its future with ``ProbeError`` (``.code`` from
  ``protocol.ERRORS``, ``.message``, ``.step``); no reply in time raises ``ProbeTimeout``
  (a ``TimeoutError``), at once when no sidecar is reachable (no liveliness token visible within
  ``sidecar_grace`` s of the client's start or of the last sidecar vanishing: an outage costs one
  grace, not ``reply_timeout`` per chunk; the chunk is kept and resynced when a sidecar comes);
  input the client can check itself raises ``ProtocolError`` (a ``ValueError``, with the code the
  sidecar would answer) before anything is sent or changed, so the episode's next good chunk is
  still the same step: from ``episode``, a ``stride`` or ``timeout`` that is not an integer in
  range (no bool, no 1.5 taken as 1), a ``task`` that is not a ``str``, a ``meta`` that is not a
  dict msgpack can pack within the protocol's depth; from ``send``, actions of the wrong shape,
  not real numbers, NaN/Inf, D changing, a bad ``stride``; from ``end``, a bad ``meta`` (the
  episode stays open).

The client declares ``{prefix}/@robot/{robot}`` (liveliness) for every robot it has opened an
episode for, keeps each episode's chunk history, and answers a ``resync`` reply (the sidecar
restarted or dropped the episode) by replaying the history with ``replay: true`` without the
caller noticing (in replay batches of up to the resync's ``batch_max`` chunks a put, when it has
one: ``docs/protocol.md``); when a new sidecar appears while scores are outstanding it replays at
once, chunk by chunk.
Replies are handled on Zenoh's threads without blocking; resync replays and ``on_alert`` run on
one worker thread per client.

Late replies (DESIGN §10, ``docs/replicas.md``): a chunk whose score has not come within
``retry_interval`` seconds is sent again, unchanged (same step, same ``t_ns``), then after twice
that, and so on up to ``retry_max_interval`` between resends, until ``reply_timeout``: a chunk
or a reply lost in flight (a router restarting, a replica dying, shards moving) costs a retry
interval, not the reply timeout. While a replay is in flight, of the pending steps it covers
only the highest due one is resent (their scores come from the replay; that one's answer shows
its progress). Past ``reply_timeout`` a ``send()`` future fails with
``ProbeTimeout`` (it had stayed pending for good) and the chunk is no longer resent on a timer,
but it stays pending: a score that still comes updates the episode. When a sidecar this episode
sent to shows its liveliness token again (its link or lease ran out and came back, a router
restarted), the pending chunks are sent again at once, not at their next backoff (up to
``retry_max_interval`` later; a chunk past ``reply_timeout`` had never been sent again, and a
sidecar frozen 12 s never scored it). So chunks are put with Zenoh's DROP congestion control: on a
congested link (a stalled sidecar, a saturated Wi-Fi link) ``send`` drops instead of waiting
(BLOCK waited up to Zenoh's 5 s ``wait_before_close`` in the control loop), and the dropped chunk
is one more lost chunk. Ends asking for an ack are put with DROP too, and sent again (from the
retry thread, on the same schedule as a chunk) until a sidecar acknowledges them (an ``ended`` reply
with the end's ``t_ns``) or for ``reply_timeout``; a sidecar that appears again gets every end
still unacknowledged at once, before any chunk. The sidecar logs an end once however often it
comes (it remembers the ends it acknowledged), and never takes an end sent before the episode it
holds under that name began for that episode's end; so an end put while the link to the sidecar
is down, or while a frozen replica leaves, is not lost nor logged twice. A resend that reaches
another replica (the ack lost or late while the shard moved) is logged there too
(``docs/replicas.md``, Known limits). Past
``reply_timeout`` an end counts in ``ProbeClient.ends_unacknowledged`` and is still sent to a
sidecar that appears, until ``close``. With ``ack_ends=False`` (a sidecar older than this
client, which would log every resend) an end is sent once, as in v1, with BLOCK (a dropped one
would be lost: ``end()`` may then wait up to 5 s for a congested link). Replays keep BLOCK
too (``_put_all``), on the worker thread: a replay that fills the link waits for the sidecar to
take it instead of losing its tail, so ``send()`` of an episode being replayed waits for the
replay's last chunk to be handed over (at most the sidecar's lease if the sidecar stops reading).
A replay is taken as lost only when the sidecar makes no progress through it (its
``expected_step`` does not grow) for ``REPLAY_WAIT_PER_CHUNK`` s a chunk (at least the replay
wait). The sidecar treats a resend idempotently (the last scored step is answered again from its state; a copy of a step it
has not reached is scored once; an episode it does not hold is resynced). A score that comes
twice is delivered once. When the reply of an earlier step was lost and later steps have been
scored since, the sidecar no longer has that step's figures: its future fails with
``ProbeError("reply_lost")`` (the episode goes on).

Defence in depth (DESIGN §11; it holds without access control too): what cannot be right is
dropped and counted in ``ProbeClient.dropped`` (a ``Counter`` by reason, see ``DROP_REASONS``):
a score or an alert for a step this client never sent (or whose ``t_ns`` is not the one it sent),
a score whose figures are not numbers (the step stays pending for the real reply), a resync
whose ``t_ns`` or ``expected_step`` does not fit the step sent, an alert for an episode it does
not hold, a second alert of an episode, a message over ``MAX_REPLY_BYTES`` (not decoded). The
warnings about them are rate-limited (10 per reason per 10 s). ``on_alert`` fires only for a step the client sent, with
the ``t_ns`` it sent (an alert without one is dropped). A sidecar that asks for resyncs again and
again, under any id, costs at most one full replay per retry wait (doubling up to
``retry_max_interval``), and resyncs still queued at ``close()`` send nothing. What this cannot
stop, without the ACL of a secure deployment (``docs/security.md``): a peer that reads the
chunks can forge replies that match them, and anyone can put chunks and ends on a robot's keys.
"""

from __future__ import annotations

import asyncio
import atexit
import concurrent.futures
import logging
import queue
import threading
import time
import weakref
from collections import Counter, OrderedDict
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import msgpack
import numpy as np
import zenoh

from . import compiled_wire
from . import protocol as proto
from .jobs import STOP, start_worker
from .msgpack_numpy import encode_array, packb
from .protocol import DEFAULT_ENDPOINT, DEFAULT_PREFIX, ProtocolError, get_field
from .rate_limited_log import RateLimitedLog
from .session import endpoints, mode_of, set_max_message_size, zenoh_config, zenoh_reason

log = logging.getLogger("actprobe.client")

# Why the client dropped a reply (keys of ``ProbeClient.dropped``). The first five cannot come
# from a sidecar answering this client: a forgery, or a sidecar serving someone else's episode.
# The largest score, resync, error or alert message decoded. A sidecar's are a few hundred bytes
# (an alert carries the task text: at most 4,096 characters by default; over this, its score's
# alert flag still fires on_alert). A forger's 1 MB of empty maps took 156 ms of the callback
# thread each to decode; 20 of them a second held a robot's scores for 2.7 s.
MAX_REPLY_BYTES = 32 << 10

DROP_REASONS = {
    "score_unsent_step": "a score for a step this client never sent",
    "score_t_ns_mismatch": "a score whose t_ns is not the one this client sent for that step",
    "alert_unsent_step": "an alert for a step this client never sent (or with another t_ns)",
    "alert_unknown_episode": "an alert for an episode this client does not hold",
    "second_alert": "a second alert message for an episode (a sidecar sends one, on the first crossing; after a "
                    "failover the new sidecar's is counted here too, on_alert having fired already)",
    "duplicate_score": "a second score for a step already answered (a replay answered twice)",
    "reply_unknown_episode": "a reply for an episode this client does not hold (e.g. one it has ended)",
    "error_unmatched": "an error reply that matches no chunk this client is waiting for",
    "resync_unsent_step": "a resync request for a step this client never sent",
    "undecodable": "a reply that is not a msgpack map, or whose p, p_max or tau is not a number",
    "resync_unmatched": "a resync request whose t_ns or expected_step does not fit the step this client sent",
    "oversized": f"a reply or alert over {MAX_REPLY_BYTES // 1024} KiB (a sidecar's are a few hundred bytes), "
                 f"dropped before it is decoded",
    "end_ack_unmatched": "an end acknowledgement, while ends await theirs, that matches none of them (its t_ns is "
                         "not the one sent, or a second ack of a resent end; with no end awaited it counts as "
                         "reply_unknown_episode)",
}

# Ends awaiting an acknowledgement, at most: past it the oldest is given up (counted in
# ends_unacknowledged). Each holds its ~100-byte payload; a client ends a few episodes a second.
MAX_UNACKED_ENDS = 4096


@dataclass
class _UnackedEnd:
    """An end sent, not yet acknowledged (``ProbeClient._unacked_ends``)."""
    key: str
    payload: bytes
    first_sent: float  # monotonic s
    due: float  # next timed resend, monotonic s (inf once past reply_timeout)
    interval: float
    reply_timeout: float

    @property
    def timed_out(self) -> bool:
        """Past its reply_timeout: no more timed resends, and counted in ends_unacknowledged."""
        return self.due == float("inf")


ENDED_KEPT = 256  # ended episodes a late alert is still delivered to (each holds 3 numbers a step)
# An episode left without end() (a caller that crashed half-way, a tap whose robot went quiet) is
# forgotten after this many seconds without a chunk: three times the sidecar's default
# idle_timeout, by which it has long closed it as idle. Each such episode had been held until
# close(), with its chunks and its robot's two subscriptions (a thread each) and token: a
# long-lived client of a soak test grew from 16 to 547 threads.
EPISODE_IDLE_TIMEOUT = 900.0


class ProbeError(RuntimeError):
    """The sidecar refused a chunk (or the episode): ``code`` is one of ``protocol.ERRORS``."""

    def __init__(self, code: str, message: str, step: int | None = None) -> None:
        super().__init__(f"[{code}] {message}" + (f" (step {step})" if step is not None else ""))
        self.code, self.message, self.step = code, message, step

    def __reduce__(self):  # rebuilt from its fields: raised in a worker process, it reaches the parent
        return type(self), (self.code, self.message, self.step)


# How long after a replica's token goes its pending chunks are sent again: the survivors take its
# shards when they see the token go, and subscribe to them within milliseconds.
SHARDS_MOVED_S = 0.1

# Clients not closed yet, closed when the interpreter exits. Zenoh runs each subscriber's Python
# callback on a thread of its own that is not a daemon, so a process that never called close()
# (a script that crashed outside a ``with``, a doc example without it) hung at exit for good:
# Python joins every such thread first, and atexit's hooks run only after. threading's own exit
# hooks run before that join, but also before the program's other threads are done, so the hook
# only starts a watcher that closes the clients once every thread but the main one, Zenoh's and
# its own has ended. Closed at once, a client had failed under a worker thread still using it.
# The watcher is no daemon, so Python joins it too: a daemon still inside a Zenoh call when the
# interpreter finalised aborted the process ("FATAL: exception not rethrown").
_open_clients: "weakref.WeakSet[ProbeClient]" = weakref.WeakSet()
EXIT_POLL_S = 0.02


def _zenoh_callback_thread(thread: threading.Thread) -> bool:
    """A thread zenoh-python runs a subscriber's Python callback on (it ends with the subscriber)."""
    return getattr(getattr(thread, "_target", None), "__name__", "") == "pyo3-closure"


def _close_when_the_program_is_done() -> None:
    main, me = threading.main_thread(), threading.current_thread()
    while any(t is not main and t is not me and not t.daemon and not _zenoh_callback_thread(t)
              for t in threading.enumerate()):
        time.sleep(EXIT_POLL_S)
    for client in list(_open_clients):
        try:
            client.close()
        except Exception:  # the interpreter is exiting: nothing to tell, everything else to close
            log.debug("closing a client at exit failed", exc_info=True)


def _at_exit() -> None:
    if len(_open_clients):
        threading.Thread(target=_close_when_the_program_is_done, name="actprobe-client-exit").start()


try:
    getattr(threading, "_register_atexit", atexit.register)(_at_exit)
except RuntimeError:  # imported by a thread after the main one returned: nothing is left to hang
    pass

# A replay of n chunks is taken as lost only after n times this with no progress (and at least
# the replay wait): a new owner rebuilds every moved episode at once, and 44 replays of 600
# steps took it over a second, while a 0.2 s wait had each one sent again.
REPLAY_WAIT_PER_CHUNK = 0.002


class ProbeConnectError(zenoh.ZError, ConnectionError):
    """The client's Zenoh session could not be opened: in ``mode="client"`` no router answered
    at ``connect`` (a client session needs one at once; a peer retries in the background), the
    router refused this session's certificate or credentials, or an endpoint cannot be used.
    The message is Zenoh's, without its Rust source locations. A ``zenoh.ZError`` still, for
    callers that caught that."""


class ProbeTimeout(TimeoutError):
    """No score arrived in time (no sidecar reachable, or it is overloaded)."""


@dataclass(frozen=True)
class Score:
    step: int
    p: float
    p_max: float
    alert: bool
    tau: float
    model: dict
    t_ns: int | None
    sidecar: str | None
    latency_s: float | None = None


def _new_score(**fields: Any) -> Score:
    """``Score(**fields)`` for the reply path, all fields given: a frozen dataclass's ``__init__``
    sets each field through ``object.__setattr__``, so it took 3.8 µs where this takes 1.2 µs
    (timeit); the object made here is the same (equal, same repr)."""
    score = object.__new__(Score)
    score.__dict__.update(fields)
    return score


@dataclass(frozen=True)
class Alert:
    robot: str
    episode: str
    step: int
    p: float
    p_max: float
    tau: float
    task: str | None


class _Waiter:
    """What ``score()`` waits on: the subset of ``concurrent.futures.Future`` the client uses
    (``done``, ``set_result``, ``set_exception``, ``result``) on one plain lock, held until the
    reply comes. A Future makes a Condition per chunk and notifies through it; this costs a few
    µs less per chunk on the blocking path. ``send()`` still returns a real Future."""

    __slots__ = ("_lock", "_value", "_exc", "_done")
    _set_guard = threading.Lock()  # set_result / set_exception race (a reply and end()): one wins

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._lock.acquire()
        self._value: Any = None
        self._exc: BaseException | None = None
        self._done = False

    def done(self) -> bool:
        return self._done

    def _set(self, value: Any, exc: BaseException | None) -> None:
        with self._set_guard:
            if self._done:
                raise concurrent.futures.InvalidStateError("already resolved")
            self._value, self._exc, self._done = value, exc, True
        self._lock.release()

    def set_result(self, value: Any) -> None:
        self._set(value, None)

    def set_exception(self, exc: BaseException) -> None:
        self._set(None, exc)

    def result(self, timeout: float | None = None) -> Any:
        if not self._lock.acquire(timeout=-1 if timeout is None else timeout):
            raise concurrent.futures.TimeoutError()
        self._lock.release()  # resolved for good: a later result() returns at once
        if self._exc is not None:
            raise self._exc
        return self._value


def _fail_unanswered(unanswered: list, code: str, why: str) -> None:
    """Fail the futures of ``unanswered`` (step -> (future, t_ns, perf_ns) items) still not done
    with ``ProbeError(code)``: "``why`` before step N was scored"."""
    for step, (fut, _t, _perf) in unanswered:
        if not fut.done():
            fut.set_exception(ProbeError(code, f"{why} before step {step} was scored", step))


class Episode:
    """One episode of one robot. Create with ``ProbeClient.episode``."""

    def __init__(self, client: "ProbeClient", robot: str, episode: str, task: str | None,
                 task_embedding: np.ndarray | None, stride: int, timeout: int | None, meta: dict | None,
                 on_alert: Callable[[Alert], Any] | None, reply_timeout: float) -> None:
        self.client, self.robot, self.episode = client, robot, episode
        self.task, self.stride, self.timeout, self.meta = task, stride, timeout, meta  # checked by ProbeClient.episode
        self.task_embedding = None if task_embedding is None else np.asarray(task_embedding, np.float32).reshape(-1)
        self.on_alert = on_alert
        self.reply_timeout = reply_timeout
        self._chunk_key = proto.episode_key(client.prefix, robot, episode, "chunk")
        self._end_key = proto.episode_key(client.prefix, robot, episode, "end")
        # _lock guards the episode's state and is held only briefly (Zenoh's receive threads take
        # it in _on_reply); _send_lock keeps this episode's puts in step order and is held across
        # a put, which can block under back-pressure: a receive thread must never wait for it.
        # Order: _send_lock, then _lock.
        self._lock = threading.RLock()
        self._send_lock = threading.Lock()
        self._history: list[tuple[dict, int, int]] = []  # (encoded actions, stride, t_ns) per step
        self._pending: dict[int, tuple[concurrent.futures.Future | _Waiter, int, int]] = {}  # step -> (future, t_ns, perf_ns)
        self._resend_at: dict[int, tuple[float, float]] = {}  # pending step -> (next resend, monotonic s; interval)
        self.resends = 0  # chunks sent again because their reply was late
        self._dim: int | None = None
        self._sync_sidecar: str | None = None
        # the appearance (ProbeClient._sidecar_seen: id -> how many times its token came) of each
        # sidecar this episode has sent to: the ones visible at its first chunk, and the ones it
        # was replayed to. The same appearance handled late by the worker is no reason to send
        # anything; a later one (the sidecar back after its link or lease went) means what was in
        # flight may be lost, and the pending chunks go again at once, not at their next backoff
        self._known_appearance: dict[str, int] = {}
        self._replayed_through = -1
        self._replayed_at = 0.0  # monotonic time of the last replay
        # how long a replay has before resyncs for steps it covers mean it was lost: the retry
        # interval, doubled (up to retry_max_interval) each time one is taken as lost, so a
        # sidecar that keeps asking costs a full replay per interval at most
        self._replay_wait = client.retry_interval
        self._replay_taken = -1  # the highest expected_step the replay's sidecar has answered since it was sent
        self._replay_chunks = 0  # how many chunks the last replay sent
        self._last_t = 0
        self._alert_fired = False
        self._alert_messages = 0  # alert messages taken (the sidecar sends one per episode)
        self._ended = False
        self._ended_why: str | None = None  # why a send after the end fails, if not end() (idle)
        self._last_sent = time.monotonic()  # when its last chunk was sent (or it was opened)
        self.last_score: Score | None = None
        self.p_max = 0.0
        self.alerted = False
        self.resyncs = 0

    @property
    def step(self) -> int:
        """Number of chunks sent so far (the next chunk's step)."""
        return len(self._history)

    # ---- sending --------------------------------------------------------------------------------
    def _payload(self, step: int, replay: bool = False, want_score: bool = False, sent: tuple | None = None) -> bytes:
        """Step ``step``'s chunk message, from its history entry (or ``sent``, the entry to be)."""
        enc, stride, t_ns = self._history[step] if sent is None else sent
        # a replay after the episode's alert says so: the sidecar it goes to (a new owner) sends none again
        return packb(proto.chunk_message(step, enc, stride, t_ns, replay=replay, want_score=want_score, task=self.task,
                                         task_embedding=self.task_embedding, timeout=self.timeout, meta=self.meta,
                                         alerted=replay and self._alert_fired))

    def send(self, chunk: np.ndarray | Sequence[Sequence[float]], stride: int | None = None) -> concurrent.futures.Future:
        """Send the next chunk; the returned future resolves to its ``Score`` (or ProbeError)."""
        fut: concurrent.futures.Future = concurrent.futures.Future()
        self._send(chunk, stride, fut)
        return fut

    def _send(self, chunk, stride: int | None, fut) -> None:
        """``send`` resolving ``fut`` (a Future, or score()'s ``_Waiter``)."""
        if self._ended:
            raise ProbeError("episode_ended", f"episode {self.robot}/{self.episode} has ended" +
                             (f": {self._ended_why}" if self._ended_why else ""))
        if self.client._closed:  # no reply, resend or timeout would ever resolve its future
            raise ProbeError("client_closed", f"the client of {self.robot}/{self.episode} is closed")
        encode = self.client._encode_chunk
        if encode is not None and type(chunk) is np.ndarray and self._history and self._send_compiled(
                encode, chunk, stride, fut):
            return
        arr = proto.as_actions(np.asarray(chunk) if not isinstance(chunk, (list, tuple)) else chunk)
        if self._dim is not None and arr.shape[1] != self._dim:
            raise ProtocolError("dim_changed", f"action dimension changed mid-episode: expected D={self._dim}, got {arr.shape[1]}")
        enc = encode_array(arr)
        s = self.stride if stride is None else proto.int_arg(stride, "stride", 1)
        with self._send_lock:
            with self._lock:
                t_ns = max(time.time_ns(), self._last_t + 1)
                step = len(self._history)
                payload = self._payload(step, sent=(enc, s, t_ns))  # before any state changes: it may raise
                if step == 0:
                    self._known_appearance = self.client._visible_appearances()
                self._dim = arr.shape[1]
                self._record_sent(step, enc, s, t_ns, fut)
            self.client._put(self._chunk_key, payload)

    def _send_compiled(self, encode: Callable, chunk: np.ndarray, stride: int | None, fut) -> bool:
        """``_send`` for a chunk after step 0, checked, encoded and packed in one compiled call
        (``compiled_wire``); False, with nothing changed, for a chunk it does not take (the
        Python path then does, and says what is wrong with it)."""
        try:
            s = self.stride if stride is None else proto.int_arg(stride, "stride", 1)
        except ProtocolError:  # raised by the Python path, after the chunk's own checks
            return False
        with self._send_lock:
            with self._lock:
                step = len(self._history)
                if not step:  # step 0 was refused since the caller looked: its header goes again
                    return False
                t_ns = max(time.time_ns(), self._last_t + 1)
                sent = encode(chunk, step, s, t_ns, -1 if self._dim is None else self._dim, proto.MAX_ABS_VALUE)
                if sent is None:
                    return False
                self._record_sent(step, sent[1], s, t_ns, fut)
            self.client._put(self._chunk_key, sent[0])
        return True

    def _record_sent(self, step: int, enc: dict, stride: int, t_ns: int, fut) -> None:
        """A chunk about to be put: its history entry, its pending reply, its first resend time
        (``_lock`` held)."""
        self._last_t = t_ns
        self._history.append((enc, stride, t_ns))
        self._pending[step] = (fut, t_ns, time.perf_counter_ns())
        self._last_sent = now = time.monotonic()
        self._resend_at[step] = (now + self.client.retry_interval, self.client.retry_interval)

    def _forget_if_idle(self, now: float, idle: float) -> bool:
        """Forget this episode if it sent no chunk for ``idle`` s and awaits no score (its caller
        left it without ``end()``: the sidecar closed it long before, as idle). It holds its sent
        chunks, and its robot's subscriptions and token, until then; a later send fails
        ``episode_ended``. Whether it was forgotten."""
        with self._lock:
            if self._ended or self._pending or now - self._last_sent < idle:
                return False
            self._ended = True
            self._ended_why = f"forgotten after {idle:g} s without a chunk (ProbeClient(episode_idle_timeout=...))"
            self._drop_sent_actions()
        self.client._forget(self)
        return True

    def _drop_sent_actions(self) -> None:
        """Nothing is sent again after the end: keep only what late replies are checked with, the
        steps' strides and t_ns (``_lock`` held)."""
        self._history = [(None, s, t_ns) for _enc, s, t_ns in self._history]

    def score(self, chunk: np.ndarray | Sequence[Sequence[float]], stride: int | None = None, timeout: float | None = None) -> Score:
        """Send the next chunk and wait for its score, at most ``timeout`` s (``reply_timeout``).

        Fails fast when no sidecar is reachable: if no sidecar's liveliness token is visible and
        none appears within the client's ``sidecar_grace`` (counted from the client's start or
        from the last sidecar vanishing, so an outage costs it once, not once per chunk), this
        raises ``ProbeTimeout`` at once. The chunk stays in the episode's history either way: a
        sidecar that comes (back) later is resynced with it, so the episode goes on."""
        wait = self.reply_timeout if timeout is None else timeout
        deadline = time.monotonic() + wait
        fut = _Waiter()
        self._send(chunk, stride, fut)
        grace = self.client._grace_left(wait)
        if grace is not None and not self.client._sidecar_event.wait(grace) and not fut.done():
            raise ProbeTimeout(self._no_sidecar_message(grace))
        try:
            return fut.result(max(0.0, deadline - time.monotonic()))
        except concurrent.futures.TimeoutError:
            raise ProbeTimeout(f"no score for {self.robot}/{self.episode} step {self.step - 1} within "
                               f"{wait} s (the sidecar is overloaded or unreachable, or an access list denies this robot's keys)") from None

    async def ascore(self, chunk: np.ndarray | Sequence[Sequence[float]], stride: int | None = None, timeout: float | None = None) -> Score:
        """asyncio form of ``score`` (failing fast the same way when no sidecar is reachable)."""
        wait = self.reply_timeout if timeout is None else timeout
        deadline = time.monotonic() + wait
        fut = asyncio.wrap_future(self.send(chunk, stride))
        grace = self.client._grace_left(wait)
        if grace is not None:  # rare: no sidecar visible; look again every 20 ms within the grace
            until = time.monotonic() + grace
            while not self.client._sidecar_event.is_set() and not fut.done() and time.monotonic() < until:
                await asyncio.wait({fut}, timeout=0.02)
            if not self.client._sidecar_event.is_set() and not fut.done():
                raise ProbeTimeout(self._no_sidecar_message(grace))
        try:
            return await asyncio.wait_for(fut, max(0.0, deadline - time.monotonic()))
        except asyncio.TimeoutError:
            raise ProbeTimeout(f"no score for {self.robot}/{self.episode} within {wait} s") from None

    def _no_sidecar_message(self, waited: float) -> str:
        """``waited``: how long this call looked (the grace left, capped by its timeout): a
        0.05 s timeout right after start had said "within 2.0 s"."""
        return (f"no sidecar reachable: no liveliness token on {self.client.prefix}/@sidecar/* "
                f"(looked {waited:.3g} s; sidecar_grace {self.client.sidecar_grace:g} s from the client's start or the "
                f"last sidecar going; is `actprobe serve` running, and is `connect` its endpoint?); "
                f"step {self.step - 1} of {self.robot}/{self.episode} is kept and resynced when a sidecar appears. "
                f"In a control loop, use send() and on_alert, which never wait")

    def end(self, outcome: str = "unknown", meta: dict | None = None) -> None:
        """Tell the sidecar the episode is over (it logs the summary and frees the state). An
        episode that holds no chunk (none sent, or its step 0 refused) is no sidecar's: nothing
        is sent, since a sidecar logs an end it gets for an episode it does not hold (the
        episode may have moved to it since its last chunk)."""
        if outcome not in proto.OUTCOMES:
            raise ValueError(f"outcome must be one of {proto.OUTCOMES}, got {outcome!r}")
        meta = proto.meta_arg(meta)  # a bad meta raises here, the episode still open
        ack = self.client.ack_ends
        with self._send_lock:
            with self._lock:
                if self._ended and self._ended_why is None:
                    return
                if self._ended_why is not None:  # forgotten as idle: its outcome is still worth logging
                    self._ended_why = None
                    with self.client._lock:  # its robot may have been released: the ack comes on its key
                        self.client._declare_robot(self.robot)
                self._ended = True
                unanswered, self._pending = list(self._pending.items()), {}
                sent = bool(self._history)  # no chunk held (none sent, or step 0 refused): no sidecar has it
                self._drop_sent_actions()
                # the end's own t_ns (after its chunks'): a resend carries it, a later episode of this name another
                t_ns = self._last_t = max(time.time_ns(), self._last_t + 1)
            if sent:  # (a sidecar logs an end of an episode it does not hold: it may have moved to it)
                payload = packb(proto.end_message(outcome, meta, t_ns=t_ns if ack else None, want_ack=ack,
                                                  alerted=self.alerted))
                if ack:  # registered first: the ack can come before the put returns
                    self.client._await_end_ack(self.robot, self.episode, t_ns, self._end_key, payload, self.reply_timeout)
                else:
                    self.client._unflushed_ends = True
                # DROP when it is resent until acknowledged: with BLOCK, end() on a link a stopped
                # sidecar had let fill with large chunks waited Zenoh's 5 s wait_before_close
                self.client._put(self._end_key, payload,
                                 zenoh.CongestionControl.DROP if ack else zenoh.CongestionControl.BLOCK)
        self.client._forget(self)  # replies still on the way are not routed here any more
        _fail_unanswered(unanswered, "episode_ended", "the episode ended")

    def _fail_pending(self, code: str, why: str) -> None:
        """Fail every chunk still waiting for its score (at the client's close)."""
        with self._lock:
            unanswered, self._pending = list(self._pending.items()), {}
        _fail_unanswered(unanswered, code, why)

    def __enter__(self) -> "Episode":
        return self

    def __exit__(self, exc_type, *_: object) -> None:
        if not self._ended:
            self.end("unknown" if exc_type is None else "aborted")

    # ---- replies (Zenoh threads: never block) ---------------------------------------------------
    def _on_reply(self, msg: dict) -> None:
        """A decoded score reply (str keys: ``ProbeClient._dispatch`` makes them so)."""
        get = msg.get
        status = get("status")
        step = get("step")
        if status == "ok":
            if type(step) is not int:  # no step this client sent (nor a bool or a float one)
                self.client._drop("score_unsent_step", self, step)
                return
            try:  # before the pending entry is taken: a malformed reply must leave it for the real one
                fields = score_fields(msg)
            except (TypeError, ValueError):
                self.client._drop("undecodable", self, step)
                return
            self._on_score(*fields)
        elif status == "resync":
            self.client._jobs.put((self._resync, (msg,)))
        elif status == "error":
            err = get_field(msg, "error") or {}
            exc = ProbeError(str(get_field(err, "code", "unknown")), str(get_field(err, "message", "")), step)
            orphans = []
            with self._lock:
                entry = self._pending.get(step) if type(step) is int else None
                unmatched = entry is None or entry[1] != get_field(msg, "t_ns")
                if not unmatched:
                    expected = get_field(msg, "expected_step")
                    if exc.code == "bad_step" and isinstance(expected, int) and 0 <= expected < step < len(self._history):
                        # the sidecar lacks steps this client holds (a chunk sent while a resync was
                        # still being replayed): replay them like a resync, the future stays pending
                        self.client._jobs.put((self._resync, (msg,)))
                        return
                    if exc.code == "bad_step" and isinstance(expected, int) and step < expected <= len(self._history):
                        # a resend of a step the sidecar scored before later ones: its reply was
                        # lost and its figures are gone; the episode itself is intact
                        del self._pending[step]
                        lost = ProbeError("reply_lost", f"the score of step {step} was lost in flight and the sidecar "
                                                        f"has scored later steps since", step)
                        if not entry[0].done():
                            entry[0].set_exception(lost)
                        return
                    del self._pending[step]
                    if step < len(self._history):
                        del self._history[step:]  # the sidecar dropped it: the next chunk reuses this step
                        if step == 0:
                            self._dim = None
                        # chunks sent after it can never be scored as sent (their step numbers now
                        # skip one, or the episode was never opened): fail them now, not never
                        orphans = [(k, self._pending.pop(k)[0]) for k in sorted(self._pending) if k > step]
            if unmatched:
                self.client._warn_error("sidecar error for %s/%s: %s", self.robot, self.episode, exc)
                self.client._drop("error_unmatched", self, step)
                return
            if not entry[0].done():
                entry[0].set_exception(exc)
            for k, fut in orphans:
                if not fut.done():
                    fut.set_exception(ProbeError(exc.code, f"not scored: step {step} before it was refused ({exc})", k))

    def _on_score(self, step: int, t_ns: Any, sidecar: Any, p: float, p_max: float, tau: float, model: Any,
                  alert: bool) -> None:
        """A status ``ok`` reply's fields (``score_fields``): its pending step resolved, or the
        reply dropped when it matches no chunk sent."""
        with self._lock:
            entry = self._pending.get(step)
            reason = self._unmatched_score(step, t_ns) if entry is None or entry[1] != t_ns else None
            if reason is None:
                del self._pending[step]
                if step > self._replayed_through >= 0 and sidecar == self._sync_sidecar:
                    # the sidecar has gone past the last replay: a later resync is a new loss of
                    # state (idle close, liveliness blip), to be replayed from its expected step
                    self._replayed_through = -1
                    self._replay_wait = self.client.retry_interval
        if reason is not None:  # a forgery, a duplicate (replay) or a reply to an older send
            self.client._drop(reason, self, step)
            return
        fut, _t, perf = entry
        score = _new_score(step=step, p=p, p_max=p_max, alert=alert, tau=tau, model=model, t_ns=t_ns,
                           sidecar=sidecar, latency_s=(time.perf_counter_ns() - perf) / 1e9)
        if self.last_score is None or step >= self.last_score.step:
            self.last_score, self.p_max = score, score.p_max
        if score.alert:
            self.alerted = True
            self._fire_alert(Alert(self.robot, self.episode, step, score.p, score.p_max, score.tau, self.task))
        if not fut.done():
            fut.set_result(score)

    def _unmatched_score(self, step: Any, t_ns: Any) -> str:
        """Why a score matches no pending send (``_lock`` held)."""
        if not self._sent(step):
            return "score_unsent_step"
        return "duplicate_score" if self._history[step][2] == t_ns else "score_t_ns_mismatch"

    def _sent(self, step: Any) -> bool:
        """Whether this client sent ``step`` (``_lock`` held)."""
        return type(step) is int and 0 <= step < len(self._history)

    def _sent_with(self, step: Any, t_ns: Any) -> bool:
        """Whether this client sent ``step`` with this ``t_ns`` (``_lock`` held): what a reply that
        acts on a step (an alert, a resync) must echo."""
        return self._sent(step) and self._history[step][2] == t_ns

    def _on_alert_msg(self, msg: dict) -> None:
        step = get_field(msg, "step")
        try:
            p, p_max, tau = float(get_field(msg, "p")), float(get_field(msg, "p_max")), float(get_field(msg, "tau"))
        except (TypeError, ValueError):
            self.client._drop("undecodable", self, step)
            return
        with self._lock:
            if not self._sent_with(step, get_field(msg, "t_ns")):  # the t_ns is required: a step is easy to guess
                reason = "alert_unsent_step"
            elif self._alert_messages:
                reason = "second_alert"
            else:
                reason = None
                self._alert_messages += 1
        if reason is not None:
            self.client._drop(reason, self, step)
            return
        alert = Alert(self.robot, self.episode, step, p, p_max, tau, get_field(msg, "task"))
        self.alerted = True
        self._fire_alert(alert)

    def _fire_alert(self, alert: Alert) -> None:
        with self._lock:
            if self._alert_fired:
                return
            self._alert_fired = True
        if self.on_alert is not None:
            self.client._jobs.put((self.on_alert, (alert,)))

    # ---- resync (worker thread) -----------------------------------------------------------------
    def _resync(self, msg: dict) -> None:
        """Replay the history a sidecar lacks (the worker thread). A resync must echo the step and
        t_ns this client sent, with an expected_step in 0..step. Steps the last replay covered are
        replayed again only once it is taken as lost (no score past it within ``_replay_wait``,
        which doubles up to retry_max_interval while that goes on) or when a visible sidecar other
        than the last one asks (a failover): a sidecar that asks again and again, under any id,
        costs at most one full replay per wait, not one per message."""
        if self.client._closed:
            return
        sid, step, expected = get_field(msg, "sidecar"), get_field(msg, "step"), get_field(msg, "expected_step", 0)
        expected = 0 if expected is None else expected
        batch_max = get_field(msg, "batch_max")  # the sidecar takes replay batches of up to this many chunks
        batch = min(batch_max, proto.MAX_BATCH_CHUNKS) if type(batch_max) is int and batch_max > 1 else 1
        with self._send_lock:
            with self._lock:
                if self._ended:
                    return
                if not self._sent(step):
                    self.client._drop("resync_unsent_step", self, step)
                    return
                if not self._sent_with(step, get_field(msg, "t_ns")) or type(expected) is not int or not 0 <= expected <= step:
                    self.client._drop("resync_unmatched", self, step)
                    return
                now = time.monotonic()
                if sid == self._sync_sidecar and expected > self._replay_taken:
                    # the sidecar is taking the replay in (it expects a later step than before): not
                    # lost, however long it takes. A new owner rebuilding 44 episodes of 600 steps
                    # took over a second, and each one it had not finished was replayed again
                    self._replay_taken, self._replayed_at = expected, now
                # a replay older than its wait, with no progress since, that still gets resyncs was lost in flight
                lost = now - self._replayed_at >= max(self._replay_wait, self._replay_chunks * REPLAY_WAIT_PER_CHUNK)
                failover = sid != self._sync_sidecar and sid in self.client._sidecars
                if not (lost or failover) and step <= self._replayed_through:
                    return  # an earlier replay already covers it
                start = expected if lost or failover else max(expected, self._replayed_through + 1)
                if lost and self._replayed_through >= 0:  # asked again for what the last replay covered
                    self._replay_wait = min(2 * self._replay_wait, self.client.retry_max_interval)
                payloads = self._replay_payloads(start, step)
                self._sync_sidecar = sid
                self._known_appearance[sid] = self.client._sidecar_seen.get(sid, 0)
            self._put_all(payloads, replay=True, batch=batch)

    def _replay_payloads(self, start: int, stop: int) -> list[bytes]:
        """Steps start..stop as replays (both locks held; the caller puts them)."""
        self.resyncs += 1
        log.info("resync %s/%s: replaying steps %d..%d", self.robot, self.episode, start, stop)
        self._replayed_through = stop
        self._replayed_at = now = time.monotonic()
        self._replay_taken = start
        self._replay_chunks = stop - start + 1
        for k in self._pending:  # their replies will come from the replay: resend only if it is lost
            self._resend_at[k] = (now + self.client.retry_interval, self.client.retry_interval)
        return [self._payload(k, replay=True, want_score=k in self._pending or k == stop) for k in range(start, stop + 1)]

    def _put_all(self, payloads: list[bytes], replay: bool = False, batch: int = 1) -> None:
        """Put chunk messages in order, up to ``batch`` of them in one replay batch
        (``protocol.chunk_batch``: a sidecar whose replay request said it takes them; a batch
        also ends before MAX_BATCH_BYTES). A replay's are put with BLOCK: they wait for room on the
        link at the rate the sidecar takes them, where DROP lost the ones past the queue (a new
        owner rebuilding 44 episodes of 600 steps got gaps, each gap cost a replay more, and the
        last episode was served again after 3.7-4.0 s instead of 2.0 s). The wait is bounded by
        the sidecar's lease: a sidecar that stops reading loses its link within it."""
        congestion = zenoh.CongestionControl.BLOCK if replay else zenoh.CongestionControl.DROP
        for group in _batches(payloads, batch):
            self.client._put(self._chunk_key, group[0] if len(group) == 1 else proto.chunk_batch(group), congestion)

    def _resend_by(self, at: float) -> None:
        """Send every pending chunk again by ``at`` (the retry thread does), its backoff from the
        start again: a sidecar vanished, and its shards' new owners take them from now."""
        with self._lock:
            interval = self.client.retry_interval
            for step, (due, _interval) in list(self._resend_at.items()):
                self._resend_at[step] = (min(due, at), interval)

    def _resend_late(self, now: float, retry_max: float) -> None:
        """Send again, unchanged, the pending chunks whose resend time has come (the retry
        thread), doubling each one's interval up to ``retry_max``; give up on a chunk once it is
        older than ``reply_timeout``: its future gets ``ProbeTimeout`` then (``score()``'s caller
        has had one already; a ``send()`` future had stayed pending for good). It stays pending
        here: a score that still comes (the sidecar back) updates the episode, and a sidecar
        that appears again sends it once more (``_sidecar_appeared``)."""
        if not self._resend_at:
            return
        with self._send_lock:
            with self._lock:
                payloads = []
                perf = time.perf_counter_ns()
                # While a replay is in flight, the pending steps it covers get their scores from it
                # (want_score): only the highest due one is resent, as the probe whose answer (a
                # resync or bad_step with the sidecar's expected_step) shows the replay's progress,
                # or its loss. Resending all of them flooded the robot's backlog at the sidecar with
                # copies of the replay's own chunks: 540 pending chunks of 64 kB a second beside a
                # replay of the same, which lost replay chunks and was replayed again, for up to
                # reply_timeout (docs/replicas.md, Known limits)
                covered = self._replayed_through
                probe = max((k for k, (due, _i) in self._resend_at.items() if due <= now and k <= covered),
                            default=-1)
                for step in sorted(self._resend_at):
                    due, interval = self._resend_at[step]
                    entry = self._pending.get(step)
                    if entry is None or self._ended or (perf - entry[2]) / 1e9 > self.reply_timeout:
                        del self._resend_at[step]
                        if entry is not None and not entry[0].done():
                            entry[0].set_exception(ProbeTimeout(
                                f"no score for {self.robot}/{self.episode} step {step} within {self.reply_timeout} s "
                                f"(the sidecar is overloaded or unreachable, or an access list denies this robot's keys)"))
                        continue
                    if due > now:
                        continue
                    interval = min(interval * 2, retry_max)
                    self._resend_at[step] = (now + interval, interval)
                    if step <= covered and step != probe:
                        continue  # its score comes from the replay
                    payloads.append(self._payload(step))
                self.resends += len(payloads)
            self._put_all(payloads)

    def _sidecar_appeared(self, sid: str, appearance: int) -> None:
        if self.client._closed:  # queued before close(): nothing is sent any more
            return
        with self._send_lock:
            with self._lock:
                if self._ended or not self._pending:
                    return
                known = self._known_appearance.get(sid)
                if known is not None and appearance <= known:
                    return  # the appearance it already sent to, its event handled late: nothing was lost
                self._known_appearance[sid] = appearance
                if known is not None or sid == self._sync_sidecar:
                    # the same sidecar back (its link or lease went and came back, a router restarted):
                    # it holds the episode, but what was in flight may be lost. Before, nothing was sent
                    # until each chunk's next backoff resend (up to retry_max_interval later), and a
                    # chunk past reply_timeout was never sent again
                    now = time.monotonic()
                    steps = sorted(self._pending)
                    for k in steps:
                        self._resend_at[k] = (now + self.client.retry_interval, self.client.retry_interval)
                    self.resends += len(steps)
                    payloads, replay = [self._payload(k) for k in steps], False
                else:  # a new sidecar (a failover): it may not hold the episode
                    payloads, replay = self._replay_payloads(0, max(self._pending)), True
                    self._sync_sidecar = sid
            self._put_all(payloads, replay)


def _batches(payloads: list[bytes], most: int) -> list[list[bytes]]:
    """``payloads`` in order, in groups of at most ``most`` and, past the first, of at most
    MAX_BATCH_BYTES in all."""
    groups: list[list[bytes]] = []
    size = 0
    for payload in payloads:
        if not groups or len(groups[-1]) >= most or size + len(payload) > proto.MAX_BATCH_BYTES:
            groups.append([])
            size = 0
        groups[-1].append(payload)
        size += len(payload)
    return groups


def _open_session(connect, zenoh_config_file: str | None, mode: str | None) -> "zenoh.Session":
    config = client_zenoh_config(connect, zenoh_config_file, mode)  # EndpointError, ZenohConfigError: named
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        chosen = mode_of(config)
        raise ProbeConnectError(f"cannot open the Zenoh session (mode {chosen}, connect "
                                f"{endpoints(config, 'connect')}): {zenoh_reason(exc)}"
                                + ("; is the router running there, and does it accept this session's certificate and "
                                   "credentials?" if chosen == "client" else "")
                                ) from None


def client_zenoh_config(connect: str | Sequence[str] | None = None, zenoh_config_file: str | None = None,
                        mode: str | None = None) -> "zenoh.Config":
    """The Zenoh config of a ``ProbeClient``'s session: the file as written (TLS, credentials,
    mode, endpoints), ``connect`` and ``mode`` over it when given, a peer to the default endpoint
    otherwise. Raises zenoh's error for a malformed endpoint or a file that cannot be read, so a
    process that starts clients later (a tap's reporter) can check its settings first; an endpoint
    that is not PROTOCOL/ADDRESS raises ``session.EndpointError``."""
    endpoints = [connect] if isinstance(connect, str) else (None if connect is None else list(connect))
    config = zenoh_config(mode, None, endpoints, None, zenoh_config_file, default_mode="peer",
                          default_connect=[DEFAULT_ENDPOINT])
    # what it receives (replies, status documents) is far smaller than what a sidecar reads: one
    # message put on its reply keys through a router cannot cost the robot's process gigabytes
    return set_max_message_size(config, proto.max_message_bytes())


def decode_reply(payload: bytes) -> dict | None:
    """A reply or alert message as the client reads it: a map with str keys (bytes keys, from a
    peer in another language, read as str; a str key wins), or None when it is not one."""
    try:
        msg = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:
        return None
    if not isinstance(msg, dict):
        return None
    if bytes in set(map(type, msg)):
        msg = {**{k.decode("utf-8", "replace"): v for k, v in msg.items() if type(k) is bytes},
               **{k: v for k, v in msg.items() if type(k) is not bytes}}
    return msg


def score_fields(msg: dict) -> tuple:
    """A status ``ok`` reply's fields as ``Episode._on_score`` takes them: (step, t_ns, sidecar,
    p, p_max, tau, model, alert). TypeError or ValueError when its figures are not numbers. The
    definition of ``_wire.decode_score`` (``compiled_wire``), which also requires ``step`` an int."""
    get = msg.get
    return (get("step"), get("t_ns"), get("sidecar"), float(get("p")), float(get("p_max")), float(get("tau")),
            get("model") or {}, bool(get("alert")))


class ProbeClient:
    """A Zenoh session to the ActProbe sidecar(s) and the episodes of this process."""

    def __init__(self, connect: str | Sequence[str] | None = None, *, prefix: str = DEFAULT_PREFIX,
                 mode: str | None = None, session: "zenoh.Session | None" = None, zenoh_config_file: str | None = None,
                 reply_timeout: float = 10.0, retry_interval: float = 0.2, retry_max_interval: float = 1.0,
                 sidecar_grace: float = 2.0, ack_ends: bool = True, compiled: bool = True,
                 episode_idle_timeout: float | None = EPISODE_IDLE_TIMEOUT) -> None:
        self.prefix = proto.check_prefix(prefix)
        if episode_idle_timeout is not None and not episode_idle_timeout > 0:
            raise ValueError(f"episode_idle_timeout must be > 0 seconds or None, got {episode_idle_timeout!r}")
        self.episode_idle_timeout = episode_idle_timeout  # None: an episode is held until end() or close()
        # the compiled chunk and reply codec (compiled_wire) where built; False: pure Python
        self._encode_chunk, self._decode_score = compiled_wire.chunk_encoder(compiled), compiled_wire.score_decoder(compiled)
        self.reply_timeout = reply_timeout
        self.sidecar_grace = float(sidecar_grace)  # how long score() looks for a sidecar before failing fast
        if not 0 < retry_interval <= retry_max_interval:
            raise ValueError(f"need 0 < retry_interval <= retry_max_interval, got {retry_interval}, {retry_max_interval}")
        self.retry_interval, self.retry_max_interval = float(retry_interval), float(retry_max_interval)
        self._own_session = session is None
        self._encoding = zenoh.Encoding(proto.ENCODING)
        self.session = session if session is not None else _open_session(connect, zenoh_config_file, mode)
        self.dropped: Counter = Counter()  # replies dropped, by reason (DROP_REASONS)
        self._dropped_lock = threading.Lock()  # also keeps the rate-limited warnings' counts
        self._warn = RateLimitedLog(log).warning
        self._episodes: dict[tuple[str, str], Episode] = {}
        # the last ENDED_KEPT ended episodes: an alert for a chunk sent before end() can arrive
        # after it (a tap ends an episode right after its last chunk), and is still a real alert
        self._ended_episodes: OrderedDict[tuple[str, str], Episode] = OrderedDict()
        self._robots: dict[str, list] = {}
        self._lock = threading.Lock()
        self._sidecars: set[str] = set()
        self._sidecar_seen: dict[str, int] = {}  # id -> how many times its token has appeared
        self._sidecar_event = threading.Event()  # set while a sidecar is visible
        self._sidecars_lock = threading.Lock()  # keeps _sidecars and _sidecar_event consistent
        self._absent_since = time.monotonic()  # since when no sidecar has been visible
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._closed = False
        self._unflushed_ends = False  # an end without an ack was put since the last flush (see close)
        # ends sent and not yet acknowledged, (robot, episode, the end's t_ns) -> _UnackedEnd, oldest
        # first; _ends_changed (on its own lock: Zenoh's threads take it for an ack) wakes close()
        self.ack_ends = bool(ack_ends)
        self._unacked_ends: OrderedDict[tuple[str, str, int], _UnackedEnd] = OrderedDict()
        self._ends_changed = threading.Condition(threading.Lock())
        self.end_resends = 0  # ends sent again because their ack was late
        self._releasing: set[str] = set()  # robots release_robot left to the retry thread (their ends awaited)
        self.ends_unacknowledged = 0  # ends no sidecar acknowledged within reply_timeout (or given up past MAX_UNACKED_ENDS)
        self._worker = start_worker(self._jobs, "actprobe-client", log)
        self._retrier = threading.Thread(target=self._retry_loop, name="actprobe-client-retry", daemon=True)
        self._retrier.start()
        self._live_sub = self.session.liveliness().declare_subscriber(
            f"{prefix}/@sidecar/*", self._on_sidecar, history=True)
        _open_clients.add(self)

    # ---- zenoh plumbing -------------------------------------------------------------------------
    def _put(self, key: str, payload: bytes, congestion: "zenoh.CongestionControl" = zenoh.CongestionControl.DROP) -> None:
        # DROP for chunks: when the link to the sidecar is congested (a stalled or stopped sidecar,
        # a saturated Wi-Fi link) a BLOCK put waited up to Zenoh's wait_before_close (5 s) in the
        # caller's control loop; a dropped chunk is resent like a lost one (retry_interval) and a
        # gap it leaves is replayed on the sidecar's bad_step. An end sent once (no ack) keeps BLOCK.
        self.session.put(key, payload, encoding=self._encoding, congestion_control=congestion)

    def _on_sidecar(self, sample) -> None:
        sid = str(sample.key_expr).rsplit("/", 1)[-1]
        others = False  # sidecars still visible after this one went
        with self._sidecars_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._sidecars.add(sid)
                appearance = self._sidecar_seen[sid] = self._sidecar_seen.get(sid, 0) + 1
                self._sidecar_event.set()
            else:
                self._sidecars.discard(sid)
                others = bool(self._sidecars)
                if not self._sidecars and self._sidecar_event.is_set():
                    self._sidecar_event.clear()
                    self._absent_since = time.monotonic()
        if sample.kind == zenoh.SampleKind.PUT:
            self._jobs.put((self._sidecar_up, (sid, appearance)))
        elif others:
            self._jobs.put((self._sidecar_gone, ()))

    def _sidecar_gone(self) -> None:
        """A replica vanished and others serve on: its shards move to them now, so the chunks
        waiting for a score, and the ends waiting for an acknowledgment, are sent again in
        ``SHARDS_MOVED_S``, not at their backoff (all of them: which were the vanished replica's
        is not known here; a copy of one another replica holds is ignored there). A chunk
        sent as a replica froze was sent again at 0.2, 0.6, 1.4 and 2.4 s: the 1.4 s one went
        before the frozen replica's 1.5 s lease ran out, and the survivor saw it only at 2.4 s
        (a review's runs: 2.5-2.6 s, against the failover target of 2 s)."""
        at = time.monotonic() + SHARDS_MOVED_S
        with self._ends_changed:  # the ends waiting for their acknowledgment, the same
            for end in self._unacked_ends.values():
                if end.due != float("inf"):
                    end.due, end.interval = min(end.due, at), self.retry_interval
        for ep in list(self._episodes.values()):
            ep._resend_by(at)

    def _grace_left(self, wait: float) -> float | None:
        """None while a sidecar is visible; else how long score() may still look for one (at
        most ``wait``): what is left of ``sidecar_grace`` since no sidecar has been visible."""
        if self._sidecar_event.is_set():
            return None
        return max(0.0, min(wait, self._absent_since + self.sidecar_grace - time.monotonic()))

    def _visible_appearances(self) -> dict[str, int]:
        """The sidecars visible now, each with its appearance count (``Episode._known_appearance``)."""
        with self._sidecars_lock:
            return {sid: self._sidecar_seen.get(sid, 0) for sid in self._sidecars}

    def _sidecar_up(self, sid: str, appearance: int) -> None:
        # ends first: an earlier episode's end goes before the replay of one reusing its name
        self._resend_ends(time.monotonic(), all_of_them=True)
        for ep in list(self._episodes.values()):
            ep._sidecar_appeared(sid, appearance)

    def _dispatch(self, sample, alert: bool) -> None:
        parts = str(sample.key_expr).rsplit("/", 3)
        ekey = (parts[-3], parts[-2])
        ep = self._episodes.get(ekey)
        if ep is None and alert:  # an episode ended since its chunk went out (its checks still hold)
            ep = self._ended_episodes.get(ekey)
        if ep is None and (alert or not self._unacked_ends):  # (an end's ack comes after its episode went)
            self._drop("alert_unknown_episode" if alert else "reply_unknown_episode", None, None, str(sample.key_expr))
            return
        payload = sample.payload.to_bytes()
        if len(payload) > MAX_REPLY_BYTES:
            self._drop("oversized", ep, None, str(sample.key_expr))
            return
        if ep is not None and not alert and self._decode_score is not None:
            fields = self._decode_score(payload)  # a status ok reply, decoded in one call; else None
            if fields is not None:
                ep._on_score(*fields)
                return
        msg = decode_reply(payload)
        if msg is None:
            self._drop("undecodable", ep, None)
            return
        if alert:
            ep._on_alert_msg(msg)
        elif msg.get("status") == "ended":
            self._on_end_ack(ekey, msg, str(sample.key_expr))
        elif ep is None:
            self._drop("reply_unknown_episode", None, None, str(sample.key_expr))
        else:
            ep._on_reply(msg)

    # ---- acknowledged ends ----------------------------------------------------------------------
    def _await_end_ack(self, robot: str, episode: str, t_ns: int, key: str, payload: bytes, reply_timeout: float) -> None:
        """Keep an end to send again until a sidecar acknowledges it (``Episode.end``)."""
        now = time.monotonic()
        with self._ends_changed:
            self._unacked_ends[(robot, episode, t_ns)] = _UnackedEnd(key, payload, now, now + self.retry_interval,
                                                                     self.retry_interval, reply_timeout)
            given_up = []
            while len(self._unacked_ends) > MAX_UNACKED_ENDS:
                oldest, end = self._unacked_ends.popitem(last=False)
                if not end.timed_out:  # (one past its reply_timeout was counted then)
                    given_up.append(oldest)
            self.ends_unacknowledged += len(given_up)
        for r, e, _t in given_up:
            with self._dropped_lock:
                self._warn("end_given_up", "gave up the end of %s/%s: %d more recent ends await an ack",
                           proto.short(r), proto.short(e), MAX_UNACKED_ENDS)

    def _on_end_ack(self, ekey: tuple[str, str], msg: dict, key: str) -> None:
        """An ``ended`` reply (Zenoh threads: never blocks): the end it names is taken."""
        t_ns = msg.get("t_ns")
        with self._ends_changed:
            end = self._unacked_ends.pop((*ekey, t_ns), None) if type(t_ns) is int else None
            if end is not None:
                self._ends_changed.notify_all()
        if end is None:
            self._drop("end_ack_unmatched", None, None, key)

    def _resend_ends(self, now: float, all_of_them: bool = False) -> None:
        """Send again the ends whose resend time has come (the retry thread; doubling each one's
        interval up to retry_max_interval, no timed resend past its reply_timeout), or every end
        still unacknowledged (``all_of_them``: a sidecar appeared, the worker thread). DROP: a
        resend lost on a congested link is sent again, and the retry thread must not wait."""
        if not self._unacked_ends:
            return
        due, late = [], []
        with self._ends_changed:
            for (robot, episode, _t), end in self._unacked_ends.items():
                if not (all_of_them or end.due <= now):
                    continue
                if now - end.first_sent > end.reply_timeout:
                    if not end.timed_out:
                        end.due = float("inf")
                        late.append((robot, episode, end.reply_timeout))
                    if not all_of_them:
                        continue
                elif all_of_them:  # sent now: the next timed resend a retry interval from now
                    end.interval, end.due = self.retry_interval, now + self.retry_interval
                else:
                    end.interval = min(2 * end.interval, self.retry_max_interval)
                    end.due = now + end.interval
                due.append((end.key, end.payload))
            self.end_resends += len(due)
            self.ends_unacknowledged += len(late)
        # the likely cause: no sidecar was ever reachable (a wrong endpoint), else an old sidecar
        why = ("no sidecar was ever reachable: check the endpoint or the router" if not self._sidecar_seen
               else "is the sidecar older than this client? ack_ends=False")
        for robot, episode, wait in late:
            with self._dropped_lock:
                self._warn("end_unacknowledged", "no sidecar acknowledged the end of %s/%s within %s s: it is sent "
                           "again when a sidecar appears (%s)", proto.short(robot), proto.short(episode), wait, why)
        for key, payload in due:
            self._put(key, payload)

    def _wait_ends_acked(self, timeout: float) -> bool:
        """Wait until no end awaits its ack within its reply_timeout (True), at most ``timeout`` s."""
        with self._ends_changed:
            return self._ends_changed.wait_for(lambda: not self._awaited(None), timeout)

    def _ends_awaited(self, robot: str | None = None) -> bool:
        """Whether an end (of ``robot``, if given) awaits its ack within its reply_timeout."""
        with self._ends_changed:
            return self._awaited(robot)

    def _awaited(self, robot: str | None) -> bool:
        """``_ends_awaited`` with ``_ends_changed`` held."""
        return any(not end.timed_out and (robot is None or k[0] == robot) for k, end in self._unacked_ends.items())

    def _release_waiting_robots(self) -> None:
        """The releases ``release_robot`` left to the retry thread, once their ends are answered
        (or no sidecar is visible any more)."""
        for robot in list(self._releasing):
            if not (self._sidecars and self._ends_awaited(robot)):
                self.release_robot(robot)

    def _warn_error(self, fmt: str, robot: str, episode: str, exc: ProbeError) -> None:
        """An error reply that matches no chunk: a warning, rate-limited, its message cut."""
        text = str(exc)
        with self._dropped_lock:
            self._warn("error_unmatched", fmt, robot, episode, text if len(text) <= 300 else f"{text[:300]}... ({len(text)} chars)")

    def _drop(self, reason: str, ep: Episode | None, step: Any, key: str | None = None) -> None:
        """Count a dropped reply (Zenoh threads: never blocks for long). What only a forgery or a
        misrouted sidecar can send is logged as a warning, at most 10 lines per reason per 10 s
        (a forger's 3,000 replies a second had made 33,000 lines in 15 s)."""
        where = f"{ep.robot}/{ep.episode}" if ep is not None else proto.short(key)
        with self._dropped_lock:
            self.dropped[reason] += 1
            if reason in ("duplicate_score", "reply_unknown_episode", "end_ack_unmatched"):
                log.debug("dropped a reply for %s step %s: %s", where, proto.short(step), DROP_REASONS[reason])
            else:
                self._warn(reason, "dropped a reply for %s step %s: %s", where, proto.short(step), DROP_REASONS[reason])

    def _retry_loop(self) -> None:
        """Resend late chunks (``Episode._resend_late``), checking a few times per interval."""
        period = max(0.01, self.retry_interval / 4)
        idle_check_at = time.monotonic() + 1.0
        while not self._closed:
            time.sleep(period)
            now = time.monotonic()
            try:  # ends first: an earlier episode's end before the chunks of one reusing its name
                self._resend_ends(now)
                if self._releasing:
                    self._release_waiting_robots()
            except Exception:  # noqa: BLE001 - a closed session: nothing more to resend
                if self._closed:
                    return
                log.exception("cannot resend the unacknowledged ends")
            for ep in list(self._episodes.values()):
                try:
                    ep._resend_late(now, self.retry_max_interval)
                except Exception:  # noqa: BLE001 - a closed session: nothing more to resend
                    if self._closed:
                        return
                    log.exception("cannot resend the late chunks of %s/%s", ep.robot, ep.episode)
            if self.episode_idle_timeout is not None and now >= idle_check_at:
                idle_check_at = now + 1.0
                self._forget_idle_episodes(now)

    def _forget_idle_episodes(self, now: float) -> None:
        """Forget the episodes idle past ``episode_idle_timeout`` (``Episode._forget_if_idle``), and
        release each of their robots that has no other episode open (as ``release_robot``)."""
        robots = {ep.robot for ep in list(self._episodes.values()) if ep._forget_if_idle(now, self.episode_idle_timeout)}
        for robot in sorted(robots):
            try:
                if self.release_robot(robot):
                    log.info("robot %s released: its episodes were left without end() for %g s", robot,
                             self.episode_idle_timeout)
            except Exception:  # noqa: BLE001 - a closed session: nothing left to release
                if self._closed:
                    return
                log.exception("cannot release robot %s", robot)

    def _declare_robot(self, robot: str) -> None:
        """Declare ``robot``'s reply subscriptions and token unless they are (``_lock`` held)."""
        if robot in self._robots:
            return
        base = f"{self.prefix}/{proto.shard(robot)}/{robot}/*"
        s = self.session
        self._robots[robot] = [
            s.declare_subscriber(base + "/score", lambda sample: self._dispatch(sample, False)),
            s.declare_subscriber(base + "/alert", lambda sample: self._dispatch(sample, True)),
            s.liveliness().declare_token(proto.robot_token_key(self.prefix, robot)),
        ]

    def _forget(self, ep: Episode) -> None:
        key = (ep.robot, ep.episode)
        with self._lock:
            if self._episodes.get(key) is ep:
                del self._episodes[key]
            self._ended_episodes[key] = ep
            self._ended_episodes.move_to_end(key)
            while len(self._ended_episodes) > ENDED_KEPT:
                self._ended_episodes.popitem(last=False)

    # ---- public ---------------------------------------------------------------------------------
    def episode(self, robot: str, episode: str, *, task: str | None = None,
                task_embedding: np.ndarray | Sequence[float] | None = None, stride: int = 1,
                timeout: int | None = None, meta: dict | None = None, on_alert: Callable[[Alert], Any] | None = None,
                reply_timeout: float | None = None) -> Episode:
        """Open an episode (sent with its first chunk). Reusing a live (robot, episode) restarts it."""
        proto.check_key_chunk(robot, "robot")
        proto.check_key_chunk(episode, "episode")
        if task is not None and not isinstance(task, str):
            raise ProtocolError("bad_field", f"task must be text (str), got {type(task).__name__}")
        if not task and task_embedding is None:
            raise ValueError("an episode needs task= (instruction text) or task_embedding=")
        stride = proto.int_arg(stride, "stride", 1)
        timeout = None if timeout is None else proto.int_arg(timeout, "timeout", proto.MIN_TIMEOUT)
        meta = proto.meta_arg(meta)
        ep = Episode(self, robot, episode, task, task_embedding, stride, timeout, meta, on_alert,
                     self.reply_timeout if reply_timeout is None else reply_timeout)
        with self._lock:  # one step: a release on the retry thread sees the episode, or has undeclared
            self._releasing.discard(robot)
            self._declare_robot(robot)
            self._episodes[(robot, episode)] = ep
        return ep

    def release_robot(self, robot: str) -> bool:
        """Undeclare ``robot``'s reply subscriptions and liveliness token, if none of its episodes
        is open (False otherwise): for callers whose robots come and go, such as a tap's
        connections; without it each robot name seen stays declared until ``close``. A later
        ``episode`` of that robot declares them again. Never waits: while a sidecar is visible and
        one of the robot's ends awaits its ack (within its reply_timeout), the release is left to
        the retry thread, which makes it once none does. With no sidecar visible it is made at
        once: the robot's ends are still resent (a sidecar that appears may log them), but their
        acks cannot come, and they count as unacknowledged after their reply_timeout."""
        with self._lock:
            if any(r == robot for r, _e in self._episodes):
                return False
            if self._sidecars and self._ends_awaited(robot):
                self._releasing.add(robot)
                return True
            self._releasing.discard(robot)
            decls = self._robots.pop(robot, [])
        for d in decls:
            try:
                d.undeclare()
            except Exception:  # noqa: BLE001 - a closed session: nothing left to undeclare
                pass
        return True

    @property
    def sidecars(self) -> list[str]:
        """Ids of the sidecars whose liveliness tokens this client sees."""
        return sorted(self._sidecars)

    def wait_for_sidecar(self, timeout: float = 10.0) -> bool:
        """Wait until a sidecar's liveliness token is visible (True), or ``timeout`` s (False)."""
        return self._sidecar_event.wait(timeout)

    def status(self, timeout: float = 2.0) -> list[dict]:
        """Every reachable sidecar's status document: the whole fleet's episodes, an operator's
        view (a secure fleet's access control refuses this query to robots; ``flush`` needs none)."""
        replies = self.session.get(proto.status_key(self.prefix), timeout=timeout)
        return proto.status_documents(reply.ok.payload.to_bytes() for reply in replies if reply.ok is not None)

    def flush(self, timeout: float = 3.0) -> bool:
        """Wait until the sidecars have handled everything this client sent before the call, its
        ends included (so closing cannot make them close an episode as aborted). Per robot of this
        client: its flush query (``protocol.flush_key``) is answered by each sidecar serving the
        robot's shard from the serving loop, after the messages put before it; the answer holds no
        data, and the client reads nothing of other robots (DESIGN §11). Returns False if a robot's
        query got no answer within ``timeout``; True when there is nothing to flush."""
        with self._lock:
            robots = list(self._robots)
        try:  # every query goes out first, then the answers are awaited together
            handlers = [self.session.get(proto.flush_key(self.prefix, robot), target=zenoh.QueryTarget.ALL,
                                         consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout)
                        for robot in robots]
            answered = [[reply.ok is not None for reply in handler] for handler in handlers]
        except Exception:  # noqa: BLE001 - a closed or broken session: nothing more to wait for
            return False
        flushed = all(any(replies) for replies in answered)
        if flushed:
            self._unflushed_ends = False
        return flushed

    def close(self) -> None:
        """Close the client. When a sidecar is visible, first wait (up to 3 s) for the ends sent
        to be acknowledged, and flush (up to 3 s) if an end went without an ack: otherwise the
        robots' liveliness tokens can vanish before the last ``end`` is handled and the sidecar
        closes that episode as ``aborted``. Ends still unacknowledged after that are not sent
        again."""
        if self._closed:
            return
        if self._unacked_ends and self._sidecars:
            self._wait_ends_acked(3.0)
        if self._unflushed_ends and self._sidecars:
            self.flush()
        with self._ends_changed:  # not sent again: counted as unacknowledged (those past their timeout were)
            self.ends_unacknowledged += sum(not end.timed_out for end in self._unacked_ends.values())
        self._closed = True
        self._jobs.put(STOP)
        # The background threads end before the session does: a daemon thread still inside a
        # Zenoh call when the interpreter exits is unwound through Rust frames and aborts the
        # process ("FATAL: exception not rethrown", seen once in CI at a load process's exit).
        # The worker may be in a put blocked by back-pressure: it gets a bounded wait.
        for thread in (self._retrier, self._worker):
            if thread is not threading.current_thread():
                thread.join(2.0)
        for ep in list(self._episodes.values()):  # what no reply and no timeout will resolve now
            ep._fail_pending("client_closed", "the client was closed")
        _open_clients.discard(self)
        decls = [self._live_sub] + [d for ds in self._robots.values() for d in ds]
        for d in decls:
            try:
                d.undeclare()
            except Exception:
                pass
        self._robots.clear()
        if self._own_session:
            self.session.close()

    def __enter__(self) -> "ProbeClient":
        return self

    def __exit__(self, *_: object) -> None:
        self.close()
