"""The episode rules and the background sender shared by every tap and by ``ProbedPolicy``.

A *stream* is one source of action chunks: one websocket connection through a tap, or one
wrapped policy object. Each inference call becomes a ``Turn`` (the observation's prompt and
episode marker, the response's actions) handed to ``ChunkReporter.submit``, which only puts it
on a queue: the decoding, the episode bookkeeping and every ``ProbeClient`` call run on the
reporter's one worker thread, so a slow, stopped or absent sidecar never delays (or fails) the
policy's own traffic. Scores come back through the client's futures.

Episode rules (one copy, here), checked in this order for each turn:

1. a turn dropped because the queue was full ends the stream's episode as ``aborted`` at
   that point of the sequence: the sidecar must not score an episode with a chunk missing from
   the middle (the next chunk taken opens a new episode);
2. the observation key ``actprobe/episode_end`` (``OBS_EPISODE_END``), with an outcome of
   ``protocol.OUTCOMES`` as its value, ends the open episode with that outcome *before* this
   turn's chunk, which opens the next episode (the outcome of an episode is known only after
   its last chunk ran, so the robot says it with its next observation);
3. a ``prompt`` different from the open episode's ends it (``unknown``);
4. more than ``idle_gap`` seconds since the stream's previous turn ends it (``unknown``);
5. a new stream (connection) starts with no episode; closing the stream ends it (``unknown``);
   ``end_episode`` ends it explicitly (``ProbedPolicy.reset`` does).

A new episode opens at the next chunk, with ``task`` = the turn's prompt, else the stream's last
prompt, else ``EpisodeRules.task``; with no task at all the chunk is not sent (counted in
``no_task``). Episode names are ``{reporter id}-{n}``, unique per reporter.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import uuid
from collections import Counter
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from .. import protocol as proto
from ..client import Episode, ProbeClient, ProbeError, Score
from ..jobs import STOP, start_worker
from ..protocol import ProtocolError

log = logging.getLogger("actprobe.tap")

OBS_EPISODE_END = "actprobe/episode_end"
PROMPT_KEY = "prompt"
ACTIONS_KEY = "actions"

OnScore = Callable[["Score | None"], None]
# how long a robot whose last stream closed stays declared: the sidecar's alert for a chunk sent
# just before the close comes after it (a connection that sends its last request and hangs up)
RELEASE_AFTER_S = 2.0  # released by a timer then, or sooner by the next turn once due


@dataclass
class EpisodeRules:
    """How chunks are grouped into episodes and what each episode's header says."""

    stride: int = 5                    # actions executed per chunk (openpi: replan_steps / the broker's action_horizon)
    idle_gap: float = 10.0             # seconds between turns that start a new episode (0: never)
    task: str | None = None            # task text when the observation carries no prompt
    episode_timeout: int | None = None  # the protocol's episode budget T in chunks (models with a timeout input)
    # chunks an episode holds at most before it is ended (``unknown``, ``max_chunks``) and the next
    # opens (0: no limit). The client keeps an open episode's every chunk for a resync (about 3.2
    # kB a 50 x 7 float32 chunk): a robot on one prompt that never paused past the idle gap grew
    # the tap by about 100 MB an hour (a review). 10,000 chunks is over 16 min at 10 chunks a second.
    max_chunks: int = 10_000

    def __post_init__(self) -> None:
        if type(self.stride) is not int or self.stride < 1:
            raise ValueError(f"stride must be an integer >= 1, got {self.stride!r}")
        if not (isinstance(self.idle_gap, (int, float)) and self.idle_gap >= 0):  # also refuses NaN
            raise ValueError(f"idle_gap must be a number of seconds >= 0, got {self.idle_gap!r}")
        if self.episode_timeout is not None and (type(self.episode_timeout) is not int
                                                 or self.episode_timeout < proto.MIN_TIMEOUT):
            raise ValueError(f"episode_timeout must be an integer >= {proto.MIN_TIMEOUT} (chunks), got {self.episode_timeout!r}")
        if type(self.max_chunks) is not int or self.max_chunks < 0:
            raise ValueError(f"max_chunks must be an integer >= 0 (0: no limit), got {self.max_chunks!r}")

    def ends_episode(self, last_prompt: str | None, last_turn: float | None, prompt: str | None, at: float,
                     asked: float | None = None) -> str | None:
        """Why a turn ends the open episode before its chunk (an episode marker aside, which the
        caller reads first): ``new_prompt``, a prompt other than the last one seen; ``idle_gap``,
        a pause over ``idle_gap`` from the last turn (``last_turn``: its response's arrival) to
        this request (``asked`` when its time is known, as in a tap, so a slow server's inference
        is no gap; else this turn's ``at``). None if it does not."""
        if prompt is not None and prompt != last_prompt:
            return "new_prompt"
        since = asked if asked is not None else at
        if self.idle_gap and last_turn is not None and since - last_turn > self.idle_gap:
            return "idle_gap"
        return None


@dataclass(frozen=True)
class Turn:
    """What one inference call tells the reporter: any of the three may be missing."""

    actions: np.ndarray | None
    prompt: str | None = None
    episode_end: str | None = None  # an outcome; checked by the worker
    stride: int | None = None       # actions executed since the previous chunk, when it varies (else the rules')
    asked: float | None = None      # when the request arrived (time.monotonic), if known: see the idle gap


def turn_from_values(prompt: Any, episode_end: Any, actions: Any) -> Turn:
    """A ``Turn`` from the raw values of an observation's ``prompt`` / ``actprobe/episode_end`` and a
    response's ``actions`` (an ndarray, nested lists, or None). Values of the wrong type count as
    absent; the actions' shape and values are checked later, by ``Episode.send``."""
    if isinstance(prompt, bytes):
        prompt = prompt.decode("utf-8", "replace")
    if isinstance(episode_end, bytes):
        episode_end = episode_end.decode("utf-8", "replace")
    if isinstance(actions, np.ndarray):
        arr = actions
    elif isinstance(actions, (list, tuple)):
        arr = np.asarray(actions, dtype=np.float64) if actions else None
    else:
        arr = None
    return Turn(actions=arr, prompt=prompt if isinstance(prompt, str) and prompt else None,
                episode_end=episode_end if isinstance(episode_end, str) else None)


class Stream:
    """One source of chunks and its open episode. Every field is written by the worker thread
    only, except ``latest`` (also written by the client's reply threads) and ``gap_queued``."""

    def __init__(self, robot: str, meta: dict) -> None:
        self.robot = robot
        self.meta = meta
        self.episode: Episode | None = None
        self.prompt: str | None = None
        self.last_turn: float | None = None
        self.latest: Score | None = None   # the newest score of the open episode
        self.gap_queued = False            # the last job queued for it is a gap mark (reporter's lock)
        self.closed = False


class ChunkReporter:
    """Groups the turns of many streams into episodes and sends their chunks to the sidecar from
    one worker thread. ``submit`` never blocks; see the module docstring for the rules."""

    def __init__(self, client: ProbeClient, rules: EpisodeRules | None = None, *, max_pending: int = 256,
                 on_alert: Callable[[Any], Any] | None = None, on_episode: Callable[[Stream, str], Any] | None = None,
                 name: str | None = None) -> None:
        if max_pending < 1:
            raise ValueError(f"max_pending must be >= 1, got {max_pending}")
        self.client = client
        self.rules = rules or EpisodeRules()
        self.max_pending = max_pending
        self.on_alert = on_alert
        self.on_episode = on_episode  # called on the worker with (stream, episode name) when one opens
        self.id = name or uuid.uuid4().hex[:8]
        proto.check_key_chunk(f"{self.id}-0", "episode")
        self._stats: Counter[str] = Counter()
        self._stats_lock = threading.Lock()  # counted from the worker, callers and Zenoh threads
        self._episodes = 0
        self._pending = 0
        self._pending_lock = threading.Lock()
        self._warned: set[str] = set()
        self._robot_streams: Counter[str] = Counter()  # open streams per robot name (worker only)
        # robots whose last stream closed -> when to release them (worker only): until then their
        # reply subscriptions stay, so an alert for a chunk sent just before the close still arrives
        self._releases: dict[str, float] = {}
        self._release_timer: threading.Timer | None = None  # one at a time, for the earliest (worker only)
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._closed = False
        self._worker = start_worker(self._jobs, "actprobe-tap-reporter", log)

    # ---- called from any thread (never blocks) --------------------------------------------------
    def open_stream(self, robot: str, meta: dict | None = None) -> Stream:
        proto.check_key_chunk(robot, "robot")
        self._jobs.put((self._robot_streams.update, ([robot],)))  # counted on the worker, before its turns
        return Stream(robot, dict(meta or {}))

    def submit(self, stream: Stream, turn: Callable[[], Turn] | Turn, at: float | None = None,
               on_score: OnScore | None = None) -> bool:
        """Queue one inference call of ``stream``. ``turn`` may be a callable that builds the
        ``Turn`` (run on the worker: decoding stays off the caller's path). ``on_score`` is called
        at most once, with the chunk's ``Score`` or None when it will not be scored, from the
        worker or a Zenoh thread: it must not block. Returns False if the turn was dropped."""
        at = time.monotonic() if at is None else at
        with self._pending_lock:  # queue order = submit order, also for the gap marks
            taken = not self._closed and self._pending < self.max_pending
            if taken:
                self._pending += 1
                stream.gap_queued = False
                self._jobs.put((self._take_turn, (stream, turn, at, on_score)))
            elif not self._closed and not stream.gap_queued:
                stream.gap_queued = True  # consecutive drops make one gap
                self._jobs.put((self._end, (stream, "aborted", "dropped_chunk")))
        if not taken:
            self._count("dropped")
            _call(on_score, None)
        return taken

    def end_episode(self, stream: Stream, outcome: str = "unknown", reason: str = "marked") -> None:
        """End the stream's open episode (if any) with ``outcome``, after the turns queued before."""
        if outcome not in proto.OUTCOMES:
            raise ValueError(f"outcome must be one of {proto.OUTCOMES}, got {outcome!r}")
        self._jobs.put((self._end, (stream, outcome, reason)))

    def close_stream(self, stream: Stream, outcome: str = "unknown") -> None:
        """The source is gone (the connection closed): end its episode after its queued turns."""
        self._jobs.put((self._close_stream, (stream, outcome)))

    def stats(self) -> dict[str, int]:
        """Counters: chunks_sent, scores, episodes_opened, episodes_ended_{reason}, refused_{code},
        dropped, undecodable, no_actions, no_task, bad_episode_end, ended_before_score."""
        with self._stats_lock:
            return dict(self._stats)

    def _count(self, what: str) -> None:
        with self._stats_lock:
            self._stats[what] += 1

    @property
    def pending(self) -> int:
        return self._pending

    def drain(self, timeout: float = 5.0) -> bool:
        """Wait until every job queued before the call has run (tests, shutdown)."""
        done = threading.Event()
        self._jobs.put((done.set, ()))
        return done.wait(timeout)

    def close(self, timeout: float = 5.0) -> None:
        """Stop accepting turns, run the queued jobs, stop the worker (the client stays open)."""
        with self._pending_lock:
            if self._closed:
                return
            self._closed = True
        self._jobs.put((self._release_due, (float("inf"),)))  # after the queued jobs: nothing waits for a timer
        self._jobs.put(STOP)
        self._worker.join(timeout)
        timer = self._release_timer
        if timer is not None:
            timer.cancel()

    # ---- worker thread --------------------------------------------------------------------------
    def _warn_once(self, what: str, message: str, *args: Any) -> None:
        if what not in self._warned:
            self._warned.add(what)
            text = message % args
            if len(text) > 200:  # it quotes what was sent, which can be a megabyte
                text = f"{text[:160]}... ({len(text)} chars)"
            log.warning("%s (further cases are only counted)", text)

    def _take_turn(self, stream: Stream, make: Callable[[], Turn] | Turn, at: float, on_score: OnScore | None) -> None:
        with self._pending_lock:
            self._pending -= 1
        if self._releases:
            self._release_due(time.monotonic())
        try:
            turn = make() if callable(make) else make
        except Exception as exc:  # noqa: BLE001 - a frame the decoder refuses: traffic is unaffected
            self._count("undecodable")
            self._warn_once("undecodable", "tap: cannot decode an observation/response pair: %s", exc)
            _call(on_score, None)
            return
        if stream.closed:
            _call(on_score, None)
            return
        if turn.episode_end is not None:
            if turn.episode_end in proto.OUTCOMES:
                self._end(stream, turn.episode_end, "marked")
            else:
                self._count("bad_episode_end")
                self._warn_once("bad_episode_end", "tap: %s must be one of %s, got %r", OBS_EPISODE_END,
                                proto.OUTCOMES, turn.episode_end)
        if stream.episode is not None:
            reason = self.rules.ends_episode(stream.prompt, stream.last_turn, turn.prompt, at, turn.asked)
            if reason is not None:
                self._end(stream, "unknown", reason)
        stream.last_turn = at
        if turn.prompt is not None:
            stream.prompt = turn.prompt
        if turn.actions is None:
            self._count("no_actions")
            _call(on_score, None)
            return
        if stream.episode is not None and self.rules.max_chunks and stream.episode.step >= self.rules.max_chunks:
            self._end(stream, "unknown", "max_chunks")
        ep = stream.episode or self._open(stream)
        if ep is None:
            _call(on_score, None)
            return
        try:
            fut = ep.send(turn.actions, turn.stride)
        except (ProtocolError, ProbeError) as exc:
            self._refused(exc.code, exc)
            self._end(stream, "aborted", "refused_chunk")  # the robot ran it: the episode misses it
            _call(on_score, None)
            return
        self._count("chunks_sent")
        fut.add_done_callback(lambda f: self._scored(stream, ep, f, on_score))

    def _open(self, stream: Stream) -> Episode | None:
        task = stream.prompt or self.rules.task
        if not task:
            self._count("no_task")
            self._warn_once("no_task", "tap: robot %s sent no prompt and no default task is configured: "
                            "its chunks are not scored (set --task)", stream.robot)
            return None
        name = f"{self.id}-{self._episodes}"
        self._episodes += 1
        stream.episode = self.client.episode(
            stream.robot, name, task=task, stride=self.rules.stride, timeout=self.rules.episode_timeout,
            meta=stream.meta, on_alert=self.on_alert)
        stream.latest = None
        self._count("episodes_opened")
        if self.on_episode is not None:
            self.on_episode(stream, name)
        return stream.episode

    def _end(self, stream: Stream, outcome: str, reason: str) -> None:
        ep, stream.episode = stream.episode, None
        stream.latest = None
        if ep is None:
            return
        self._count(f"episodes_ended_{reason}")
        ep.end(outcome, meta={"ended_by": reason})

    def _end_if_open(self, stream: Stream, ep: Episode, outcome: str, reason: str) -> None:
        """``_end`` if ``ep`` is still the stream's open episode (its later chunks' refusals, or
        a new prompt, may have ended it already)."""
        if stream.episode is ep:
            self._end(stream, outcome, reason)

    def _close_stream(self, stream: Stream, outcome: str) -> None:
        if stream.closed:
            return
        self._end(stream, outcome, "closed")
        stream.closed = True
        self._robot_streams[stream.robot] -= 1
        now = time.monotonic()
        if self._robot_streams[stream.robot] <= 0:  # its last stream: the client need not keep it declared
            del self._robot_streams[stream.robot]
            self._releases[stream.robot] = now + RELEASE_AFTER_S
        self._release_due(now)

    def _release_due(self, now: float) -> None:
        """Release the robots whose last stream closed RELEASE_AFTER_S ago and that have none
        open again (the worker: on each turn and close, from a timer while some wait, and at the
        reporter's close, with ``now`` infinite)."""
        for robot, at in list(self._releases.items()):
            if self._robot_streams.get(robot, 0) > 0:
                del self._releases[robot]  # a new stream of it: it stays declared
            elif at <= now:
                del self._releases[robot]
                self.client.release_robot(robot)
        if self._releases and self._release_timer is None and now != float("inf"):
            # an idle tap has no turn to release on: a timer puts the next look on the worker's queue
            self._release_timer = threading.Timer(max(0.0, min(self._releases.values()) - now), self._jobs.put,
                                                  args=((self._release_timer_fired, ()),))
            self._release_timer.daemon = True
            self._release_timer.start()

    def _release_timer_fired(self) -> None:
        self._release_timer = None
        self._release_due(time.monotonic())

    def _refused(self, code: str, exc: Exception) -> None:
        self._count(f"refused_{code}")
        self._warn_once(f"refused_{code}", "tap: a chunk was refused: %s", exc)

    def _scored(self, stream: Stream, ep: Episode, fut, on_score: OnScore | None) -> None:
        # a Zenoh receive thread (or the worker): attribute writes only, never block
        exc = fut.exception()
        if isinstance(exc, ProbeError) and exc.code == "episode_ended":
            self._count("ended_before_score")  # the episode ended (new prompt, marker) first
            _call(on_score, None)
            return
        if isinstance(exc, ProbeError) and exc.code == "client_closed":  # the client closed first: no refusal,
            self._count("unscored_at_close")  # and nothing is left to end the episode with
            _call(on_score, None)
            return
        if exc is not None:
            self._refused(getattr(exc, "code", type(exc).__name__), exc)
            # The robot ran the chunk, so the episode misses it, as with a dropped one: it ends
            # as aborted and the next chunk opens a new one. Before, the next chunks took the
            # refused one's step, and the sidecar scored an episode with a hole that looked whole.
            if isinstance(exc, ProbeError) and exc.code != "reply_lost":  # a lost reply: the episode is whole
                self._jobs.put((self._end_if_open, (stream, ep, "aborted", "refused_chunk")))
            _call(on_score, None)
            return
        score = fut.result()
        self._count("scores")
        latest = stream.latest
        if stream.episode is ep and (latest is None or score.step >= latest.step):
            stream.latest = score
        _call(on_score, score)


def _call(fn: OnScore | None, value: "Score | None") -> None:
    if fn is None:
        return
    try:
        fn(value)
    except Exception:  # noqa: BLE001 - a caller's hook must not break the reporter
        log.exception("tap on_score hook failed")
