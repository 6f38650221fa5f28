"""The fleet page's memory: each recent episode's p over steps, and the fleet's outcome counts.

The engine (``sidecar/engine.py``) tells a ``FleetHistory`` of every scored round and every
closed episode, on the serving thread (``Engine.observer``, set only with ``serve --http``);
the HTTP threads read it only through ``Sidecar.run_on_serving_thread`` (``changes``), so
nothing here is locked and nothing races the serving loop.

Memory is bounded whatever the fleet does:

- at most ``max_episodes`` traces (default 1,024) across the fleet, evicted fairly (below);
- at most ``max_points`` (step, p) points per trace (default 512): a longer episode is decimated
  (every other point dropped, then every second score recorded, and so on), so its whole length
  stays on the chart; the last score, the maximum and the first alert are kept exactly.

That is at most about 1,024 x 512 x 8 bytes = 4 MB of points plus ~1 kB per trace. The outcome
counters (``summary``) count every episode since the sidecar started, not just the traces kept.

Which trace goes when a new one needs room: one from a robot holding the most traces; of its
traces, a closed one first, then an open one, and an open episode that has alerted last (each
class least recently updated first); between robots holding as many, one whose lowest class is
the lowest, the least recently active of them. Not simply the fleet's least recently updated
trace: then one robot opening and ending short episodes, within its own quotas, evicted every
other robot's traces in under a second, even a live alerting episode whose robot had stopped on
the alert (DESIGN §9, §13). So a robot never loses a trace to another robot's churn while it
holds no more than its share (``max_episodes`` / robots on the page), and when there are more
robots than traces (10,000 robots with one episode each), the page keeps the open alerting
episodes first, then the open ones, then the most recently finished. The order between robots
counts before the classes: a robot that alerts on purpose must not hold the whole page with
open alerting episodes (``max_episodes_per_robot`` lets it open 1,024).

Each update is O(1): every robot's traces are kept in three LRU lists (one per class), and the
robots in buckets by (traces held, lowest class), each least recently active first
(``_levels``), with the highest count held in ``_top``. A robot leaves them with its last trace,
so they hold at most ``max_episodes`` robots whatever the size of the fleet (~0.6 kB each,
measured).
"""

from __future__ import annotations

import copy
import logging
import time
from array import array
from collections import Counter, OrderedDict
from typing import TYPE_CHECKING, Sequence

import numpy as np

from ..logs.schema import END_MESSAGE, END_MOVED, END_RESTART

if TYPE_CHECKING:
    from ..clients.protocol import ChunkMsg
    from .episodes import EpisodeInfo

log = logging.getLogger("actprobe.sidecar")

MAX_EPISODES = 1024
MAX_POINTS = 512

# A trace's eviction class: within a robot, a lower class is evicted first.
CLOSED, OPEN, ALERTING = 0, 1, 2  # finished; open; open and alerted (its robot may have stopped on it)


def _plain(values) -> list:
    """Python scalars of a list or an array (the page stores and serves plain values)."""
    return values.tolist() if isinstance(values, np.ndarray) else list(values)


class Trace:
    """One episode's scores as the page draws them."""

    __slots__ = ("uid", "robot", "episode", "task", "started", "ended", "steps", "ps", "every", "seen", "gen",
                 "step", "p", "p_max", "alert_step", "alert_p", "outcome", "reason", "updated", "cls")

    def __init__(self, uid: int, robot: str, episode: str, task: str | None) -> None:
        self.uid, self.robot, self.episode, self.task = uid, robot, episode, task
        self.started, self.ended = time.time(), None
        self.steps, self.ps = array("l"), array("f")
        self.every = 1  # record every `every`-th score (doubles at each decimation)
        self.seen = 0  # scores received
        self.gen = 0  # decimations so far: a reader holding an older gen must take the whole series
        self.step, self.p, self.p_max = -1, float("nan"), float("nan")
        self.alert_step, self.alert_p = -1, float("nan")
        self.outcome: str | None = None
        self.reason: str | None = None
        self.updated = 0  # FleetHistory.seq of the last change
        self.cls = OPEN  # CLOSED, OPEN or ALERTING: FleetHistory's eviction order

    def add(self, step: int, p: float, p_max: float, new_alert: bool, max_points: int) -> None:
        if self.seen % self.every == 0:
            if len(self.steps) >= max_points:
                self.steps, self.ps = self.steps[::2], self.ps[::2]
                self.every *= 2
                self.gen += 1
            if self.seen % self.every == 0:
                self.steps.append(step)
                self.ps.append(p)
        self.seen += 1
        self.step, self.p, self.p_max = step, p, p_max
        if new_alert:
            self.alert_step, self.alert_p = step, p

    def copy(self) -> "Trace":
        """A copy another thread may read while this one goes on growing (its own point arrays):
        what the serving loop hands out, so that the documents are made off the serving loop."""
        tr = copy.copy(self)  # every slot; the point arrays are the only mutable ones
        tr.steps, tr.ps = self.steps[:], self.ps[:]
        return tr

    def document(self) -> dict:
        """JSON-ready (NaN -> None); the points as two lists."""
        def num(v: float) -> float | None:
            return None if v != v else round(float(v), 6)

        return {"uid": self.uid, "robot": self.robot, "episode": self.episode, "task": self.task,
                "started": self.started, "ended": self.ended, "gen": self.gen,
                "steps": self.steps.tolist(), "p": [round(v, 6) for v in self.ps.tolist()],
                "step": self.step, "p_last": num(self.p), "p_max": num(self.p_max),
                "alert_step": self.alert_step if self.alert_step >= 0 else None, "alert_p": num(self.alert_p),
                "outcome": self.outcome, "reason": self.reason, "rev": self.updated}


def documents(snapshot: dict) -> dict:
    """A ``FleetHistory.snapshot`` with each changed trace as its document (any thread)."""
    return {**snapshot, "changed": [tr.document() for tr in snapshot["changed"]]}


class _Robot:
    """One robot's kept traces, by eviction class, each least recently updated first; and the
    bucket of ``FleetHistory._levels`` it is filed in, ``(level, worst)``, which are its count and
    its lowest class when it was last filed (``FleetHistory._file``)."""

    __slots__ = ("name", "by_class", "count", "level", "worst")

    def __init__(self, name: str) -> None:
        self.name = name
        self.by_class: tuple[OrderedDict[int, Trace], ...] = (OrderedDict(), OrderedDict(), OrderedDict())
        self.count = 0
        self.level, self.worst = 0, -1  # level 0: in no bucket


class FleetHistory:
    """Recent episodes' traces and outcome counters (see the module docstring)."""

    def __init__(self, max_episodes: int = MAX_EPISODES, max_points: int = MAX_POINTS) -> None:
        if max_episodes < 1 or max_points < 2:
            raise ValueError("max_episodes must be >= 1 and max_points >= 2")
        self.max_episodes, self.max_points = int(max_episodes), int(max_points)
        self.traces: OrderedDict[int, Trace] = OrderedDict()  # uid -> trace, least recently updated first
        self._open: dict[tuple[str, str], Trace] = {}
        # Fair eviction (module docstring): the robots holding traces; and, for each count of
        # traces held, the robots holding that many by their lowest class, least recently active
        # first; _top is the highest count held.
        self._robots: dict[str, _Robot] = {}
        self._levels: dict[int, tuple[OrderedDict[str, _Robot], ...]] = {}
        self._top = 0
        self._next_uid = 0
        self.seq = 0  # bumped by every change
        # Every episode closed since start: (outcome, reason) -> count, and how many had alerted.
        # An episode handed to another replica (its shard moved) is not closed, and is counted
        # apart: its new owner goes on with it and counts its end, so counted as closed here it
        # was counted twice, with outcome unknown, at every rebalance.
        self.closed_count: Counter[tuple[str, str]] = Counter()
        self.alerted_count: Counter[str] = Counter()  # by outcome
        self.moved_count = 0
        self._failed = False

    # ---- the engine's hooks (serving thread) ----------------------------------------------------
    def scored(self, infos: Sequence[EpisodeInfo], msgs: Sequence[ChunkMsg], p: Sequence[float], p_max: Sequence[float], new_alert: Sequence[bool]) -> None:
        """One scored round: ``infos[j]``'s chunk ``msgs[j]`` got ``p[j]`` (lists or arrays)."""
        try:
            self.seq += 1
            seq, traces, open_, max_points = self.seq, self.traces, self._open, self.max_points
            robots, levels = self._robots, self._levels
            for info, msg, pj, pm, al in zip(infos, msgs, _plain(p), _plain(p_max), _plain(new_alert)):
                key = (info.robot, info.episode)
                tr = open_.get(key)
                if tr is None or msg.step == 0:  # a new episode, or one that was evicted meanwhile
                    tr = self._new_trace(key, info.task)
                tr.add(msg.step, pj, pm, al, max_points)
                tr.updated = seq
                traces.move_to_end(tr.uid)
                r = robots[tr.robot]
                if tr.cls == OPEN and tr.alert_step >= 0:
                    self._reclass(r, tr, ALERTING)
                else:
                    r.by_class[tr.cls].move_to_end(tr.uid)
                levels[r.level][r.worst].move_to_end(r.name)
                if len(traces) > self.max_episodes:  # only after a new trace, now that its class is known
                    self._evict()
        except Exception:  # the page must never cost a score
            self._log_failure()

    def closed(self, info: EpisodeInfo, outcome: str, reason: str, steps: int, p_max: float, alerted: bool) -> None:
        """An episode ended (its end message, a lost robot, idle, a restart), or moved to another
        replica (reason ``moved``: its trace here ends, and it is not counted as closed)."""
        try:
            self.seq += 1
            if reason == END_MOVED:
                self.moved_count += 1
            else:
                self.closed_count[(outcome, reason)] += 1
                if alerted:
                    self.alerted_count[outcome] += 1
            tr = self._open.pop((info.robot, info.episode), None)
            if tr is not None:
                tr.outcome, tr.reason, tr.ended, tr.updated = outcome, reason, time.time(), self.seq
                self.traces.move_to_end(tr.uid)
                r = self._robots[tr.robot]
                self._reclass(r, tr, CLOSED)
                self._levels[r.level][r.worst].move_to_end(r.name)
        except Exception:
            self._log_failure()

    def closed_elsewhere(self, robot: str, episode: str, outcome: str, alerted: bool) -> None:
        """The end of an episode this replica never held: it moved here after its last chunk.
        The replica that held it counted it moved; it is counted closed here, with its end's
        ``alerted``, so the fleet's closed and alerted counts hold it once."""
        try:
            self.seq += 1
            self.closed_count[(outcome, END_MESSAGE)] += 1
            if alerted:
                self.alerted_count[outcome] += 1
        except Exception:
            self._log_failure()

    def _new_trace(self, key: tuple[str, str], task: str | None) -> Trace:
        """A new open trace for ``key`` (its robot filed; eviction, if over the cap, is the
        caller's once the trace has its first score and so its class)."""
        old = self._open.pop(key, None)
        if old is not None:  # restarted without a close we saw
            old.outcome, old.reason, old.ended, old.updated = "aborted", END_RESTART, time.time(), self.seq
            self.traces.move_to_end(old.uid)
            self._reclass(self._robots[old.robot], old, CLOSED)
        tr = Trace(self._next_uid, key[0], key[1], task)
        self._next_uid += 1
        self.traces[tr.uid] = tr
        self._open[key] = tr
        r = self._robots.get(key[0])
        if r is None:
            r = self._robots[key[0]] = _Robot(key[0])
        r.by_class[OPEN][tr.uid] = tr
        r.count += 1
        self._file(r)
        return tr

    def _reclass(self, r: _Robot, tr: Trace, cls: int) -> None:
        """Move ``tr`` to class ``cls`` (as its robot's most recently updated trace of it)."""
        del r.by_class[tr.cls][tr.uid]
        tr.cls = cls
        r.by_class[cls][tr.uid] = tr
        self._file(r)

    def _file(self, r: _Robot) -> None:
        """File ``r`` in the bucket of its count and lowest class, after either changed (as the
        most recently active robot of it); forget it once it holds no trace."""
        worst = CLOSED if r.by_class[CLOSED] else OPEN if r.by_class[OPEN] else ALERTING if r.by_class[ALERTING] else -1
        if r.count == r.level and worst == r.worst:
            return
        levels = self._levels
        if r.level:
            buckets = levels[r.level]
            del buckets[r.worst][r.name]
            if not (buckets[CLOSED] or buckets[OPEN] or buckets[ALERTING]):
                del levels[r.level]
        r.level, r.worst = r.count, worst
        if r.count:
            buckets = levels.get(r.count)
            if buckets is None:
                buckets = levels[r.count] = (OrderedDict(), OrderedDict(), OrderedDict())
            buckets[worst][r.name] = r
            if r.count > self._top:
                self._top = r.count
        else:
            del self._robots[r.name]
        while self._top and self._top not in levels:  # counts move by one: amortised O(1)
            self._top -= 1

    def _evict(self) -> None:
        """Drop one trace: of a robot holding the most, its lowest class, least recently updated
        (the module docstring says why)."""
        buckets = self._levels[self._top]
        cls = CLOSED if buckets[CLOSED] else OPEN if buckets[OPEN] else ALERTING
        r = next(iter(buckets[cls].values()))  # the least recently active such robot
        uid, gone = r.by_class[cls].popitem(last=False)
        r.count -= 1
        self._file(r)
        del self.traces[uid]
        key = (gone.robot, gone.episode)
        if self._open.get(key) is gone:
            del self._open[key]

    def _log_failure(self) -> None:
        if not self._failed:
            self._failed = True
            log.exception("the fleet page's history failed (scoring goes on; the page may be incomplete)")

    # ---- readers (serving thread, through run_on_serving_thread) --------------------------------
    def snapshot(self, since: int) -> dict:
        """The traces changed after ``seq == since`` (copies, ``Trace.copy``), and the uids still
        kept. Cheap (a copy is two array slices), so a snapshot costs the serving loop little
        even when a whole fleet of long traces changed: making their documents took 0.6 s for
        1,024 traces of 512 points, and the reader makes them now (``documents``)."""
        changed = [tr.copy() for tr in self.traces.values() if tr.updated > since]
        return {"seq": self.seq, "changed": changed, "kept": list(self.traces)}

    def summary(self) -> dict:
        """Fleet totals since start: episodes by outcome, alert rate, false alerts on successes."""
        by_outcome: Counter[str] = Counter()
        for (outcome, _), n in self.closed_count.items():
            by_outcome[outcome] += n
        finished = sum(by_outcome.values())
        alerted = sum(self.alerted_count.values())

        def rate(num: int, den: int) -> float | None:
            return num / den if den else None

        return {
            "episodes_finished": finished,
            "by_outcome": dict(sorted(by_outcome.items())),
            "alerted_by_outcome": dict(sorted(self.alerted_count.items())),
            "alert_rate": rate(alerted, finished),
            "false_alerts_on_successes": self.alerted_count["success"],
            "false_alert_rate": rate(self.alerted_count["success"], by_outcome["success"]),
            "failures_caught": self.alerted_count["failure"],
            "failure_detection_rate": rate(self.alerted_count["failure"], by_outcome["failure"]),
        }
