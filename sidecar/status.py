"""Counters and the status document of a running sidecar (DESIGN §5 status queryable).

The serving loop owns one ``Stats`` and updates it; the status queryable's callback only hands
the query to the serving loop, which answers it with ``status_document`` (JSON): model, alpha,
tau, open episodes, chunks, errors by code, alerts, batch sizes, processing-latency percentiles
(chunk received by the sidecar's session -> its score handed back to Zenoh) and uptime. With the
selector parameter ``episodes=N`` it also lists up to N open episodes (robot, episode, step, p,
p_max, alert) for ``actprobe watch``, highest running max first. An ``episodes`` that is not a
non-negative integer gets an error reply (``{"error": ...}``, Zenoh's reply_err); the list holds at
most ``MAX_STATUS_EPISODES``. The serving loop answers all the status queries waiting from one
document, taken at most once per ``STATUS_REUSE_SECONDS`` (always after the queries it answers
came), and at most ``MAX_PENDING_STATUS`` wait: a query beyond is answered "busy" at once, so a
flood of queries costs the robots a few documents a second, not one per query or per turn
(docs/security.md, "Hostile requests").

``fetch_status`` / ``format_status`` / ``watch`` are the operator side (``actprobe status`` and
``actprobe watch``); they need only zenoh, not torch.
"""

from __future__ import annotations

import time
from array import array
from bisect import bisect_left
from collections import Counter
from typing import IO, TYPE_CHECKING, Any, Sequence

import numpy as np

from ..clients import protocol as proto

if TYPE_CHECKING:
    import zenoh

RING = 20_000
MAX_PENDING_STATUS = 64  # status queries waiting for the serving loop, at most (beyond: a "busy" error reply)
# The most open episodes one status document lists (a larger episodes=N lists this many): with
# 10,240 open episodes a full list was 1.2 MB of JSON and 30 ms to write, per answer, on the
# serving thread (64 queries of distinct N stalled every robot for 2 s in one turn)
MAX_STATUS_EPISODES = 1000
# A status document taken by the serving loop is answered from for this long: a flood of status
# queries costs at most one document per this many seconds, not one per serving turn
STATUS_REUSE_SECONDS = 0.2


def episodes_parameter(value: str | None) -> int:
    """The status selector's ``episodes=N``: a non-negative decimal integer (absent or empty: 0),
    at most ``MAX_STATUS_EPISODES`` (a larger N lists that many). Raises ValueError with the
    reason for anything else (the query gets it as an error reply)."""
    if not value:
        return 0
    if not (value.isascii() and value.isdigit()) or len(value) > 18:
        raise ValueError(f"episodes must be a non-negative integer, got {value[:40]!r}")
    return min(int(value), MAX_STATUS_EPISODES)


class Ring:
    """The last RING values of a float series (fixed memory). Kept in an ``array.array``: one value
    is added per score on the serving thread, and a numpy element assignment there cost several
    microseconds when the process had been waiting for its next chunk (numpy's code cold in the
    caches); readers get a numpy view."""

    def __init__(self, size: int = RING) -> None:
        self.buf = array("d", bytes(8 * size))
        self.n = 0

    def add_many(self, values: "np.ndarray | Sequence[float]") -> None:
        values = np.asarray(values, np.float64).ravel()[-len(self.buf):].tolist()
        i = self.n % len(self.buf)
        k = len(values)
        first = min(k, len(self.buf) - i)
        self.buf[i : i + first] = array("d", values[:first])
        self.buf[: k - first] = array("d", values[first:])
        self.n += k

    def add_one(self, value: float) -> None:
        self.buf[self.n % len(self.buf)] = value
        self.n += 1

    def values(self) -> np.ndarray:
        return np.frombuffer(self.buf, np.float64)[: min(self.n, len(self.buf))].copy()

    def percentiles(self, qs: Sequence[float] = (50, 90, 99, 99.9)) -> dict[str, float | None]:
        v = self.values()
        if not len(v):
            return {f"p{q:g}": None for q in qs}
        return {f"p{q:g}": float(x) for q, x in zip(qs, np.percentile(v, qs))}


class Histogram:
    """Cumulative bucket counts of a series, as a Prometheus histogram keeps them: counts, not
    samples, so memory is fixed and nothing is forgotten (unlike ``Ring``, which holds the last
    values for percentiles). ``bounds`` are the buckets' inclusive upper bounds (``le``); a value
    above the last one counts only in the implicit ``+Inf`` bucket."""

    def __init__(self, bounds) -> None:
        self.bounds = np.asarray(bounds, np.float64)
        if self.bounds.ndim != 1 or not len(self.bounds) or np.any(np.diff(self.bounds) <= 0) \
                or not np.all(np.isfinite(self.bounds)):
            raise ValueError(f"histogram bounds must be finite and strictly increasing, got {bounds!r}")
        self._bounds = self.bounds.tolist()
        # per bucket, the last is (bounds[-1], +Inf): an array.array, as in Ring (a numpy element
        # increment per score costs several µs in a process woken for one chunk), seen by numpy
        # through a view for the batch path
        self._counts = array("q", bytes(8 * (len(self.bounds) + 1)))
        self._counts_view = np.frombuffer(self._counts, np.int64)
        self.sum = 0.0
        self.count = 0

    def add_many(self, values: "np.ndarray | Sequence[float]") -> None:
        """Count every value of ``values`` (NaN counts in ``+Inf`` only)."""
        if type(values) is not list:
            values = np.asarray(values, np.float64).ravel()
        n = len(values)
        if n <= 8:  # the serving loop's usual batch: bisect beats numpy's per-call overhead (~1 vs ~10 us)
            counts, bounds = self._counts, self._bounds
            for x in (values if type(values) is list else values.tolist()):
                if x == x:
                    counts[bisect_left(bounds, x)] += 1
                    self.sum += x
                else:
                    counts[-1] += 1
            self.count += n
            return
        v = np.asarray(values, np.float64)
        # side="left": the first bound >= value, i.e. value <= le (Prometheus's rule).
        self._counts_view += np.bincount(np.searchsorted(self.bounds, v, side="left"), minlength=len(self._counts))
        self.sum += float(np.nansum(v))
        self.count += n

    def cumulative(self) -> list[tuple[float, int]]:
        """``[(le, observations <= le), ...]`` ending with ``(inf, count)``."""
        cum = np.cumsum(self._counts_view)
        return [(float(b), int(c)) for b, c in zip(self.bounds, cum)] + [(float("inf"), int(cum[-1]))]


# Upper bounds (seconds) of the processing-time histogram: a score takes ~0.1-1 ms on one core; the
# upper buckets catch stalls (a new task text's embedding, a slow disk).
PROCESSING_BUCKETS_S = (25e-6, 50e-6, 100e-6, 250e-6, 500e-6, 1e-3, 2.5e-3, 5e-3, 10e-3, 25e-3, 50e-3,
                        100e-3, 250e-3, 1.0, 2.5)


class Stats:
    def __init__(self) -> None:
        self.started = time.time()
        self.started_mono = time.monotonic()
        self.chunks = 0  # chunks scored (including replays)
        self.replays = 0
        self.duplicate_replays = 0  # replayed chunks of steps already held, ignored
        self.replay_batches = 0  # replay batches split into their chunks (docs/protocol.md)
        self.freezes = 0  # times this replica left and joined again after a freeze past its lease (sidecar/freeze.py)
        self.freeze_drops = 0  # chunks (and ends wanting an ack) it dropped then: clients had sent them to another replica
        self.quota_drops = 0  # messages over a robot's rate dropped unanswered (one refusal a second is answered)
        self.dropped_unread = 0  # of those, dropped by the transport's drain loop before their payload was read
        self.backlog_drops = 0  # of those, dropped because the robot's fair-service backlog was full
        self.parked_drops = 0  # of those, dropped because its episode's (or robot's) messages waiting for an embedding were full
        self.long_keys_dropped = 0  # chunk/end keys longer than any valid one, dropped unread (sidecar/server.Intake)
        self.duplicate_ends = 0  # ends of episodes this sidecar had closed by their end already: copies, not logged
        self.unheld_ends_not_logged = 0  # ends of episodes not held here past a robot's rate for them (quotas)
        self.ends_resent = 0  # ends sent again (their ack lost or late): acknowledged again, not logged twice
        self.stale_ends = 0  # ends sent before the episode now held under their name began: acknowledged, not logged
        self.robot_gone_events = 0  # robots' token removals handled (a robot's merged while one waits: robot_removals)
        # chunks/ends a per-shard callback dropped because the serving loop had MAX_QUEUED_BYTES
        # or MAX_QUEUED_MESSAGES of them not yet taken (sidecar/server.Intake; written under its lock)
        self.intake_drops = 0
        self.replies = 0  # score messages put (ok)
        self.resyncs = 0
        self.errors: Counter[str] = Counter()
        self.alerts = 0
        self.episodes_opened = 0
        self.episodes_closed: Counter[str] = Counter()  # by reason
        self.batches = 0
        # rounds scored by the compiled path (sidecar/compiled_round.py); a round of several chunk
        # shapes or dtypes counts once per group it took
        self.compiled_batches = 0
        self.one_chunk_path = 0  # of those, single chunks taken from payload to row in one call (score_one)
        self.batch_sizes = Ring(4096)
        self.latency_ms = Ring()
        self.processing_s = Histogram(PROCESSING_BUCKETS_S)  # the same latencies, for /metrics

    def add_processing_ns(self, latencies_ns: list[int]) -> None:
        """Scores' processing times (chunk received -> score handed to the transport), in ns.
        A few (one robot's round: the latency path) are added one by one in Python: the numpy
        calls of the batch path would cost more than the score's own processing."""
        if len(latencies_ns) <= 8:
            ring = self.latency_ms
            for ns in latencies_ns:
                ring.add_one(ns / 1e6)
            self.processing_s.add_many([ns / 1e9 for ns in latencies_ns])
            return
        ns = np.asarray(latencies_ns, np.float64)
        self.latency_ms.add_many(ns / 1e6)
        self.processing_s.add_many(ns / 1e9)

    def document(self, **extra: Any) -> dict:
        sizes = self.batch_sizes.values()
        return {
            **extra,
            "chunks": self.chunks,
            "replays": self.replays,
            "duplicate_replays": self.duplicate_replays,
            "replay_batches": self.replay_batches,
            "freezes": self.freezes,
            "freeze_drops": self.freeze_drops,
            "quota_drops": self.quota_drops,
            "dropped_unread": self.dropped_unread,
            "backlog_drops": self.backlog_drops,
            "parked_drops": self.parked_drops,
            "long_keys_dropped": self.long_keys_dropped,
            "unheld_ends_not_logged": self.unheld_ends_not_logged,
            "duplicate_ends": self.duplicate_ends,
            "ends_resent": self.ends_resent,
            "stale_ends": self.stale_ends,
            "robot_gone_events": self.robot_gone_events,
            "intake_drops": self.intake_drops,
            "replies": self.replies,
            "resyncs": self.resyncs,
            "errors": dict(sorted(self.errors.items())),
            "errors_total": int(sum(self.errors.values())),
            "alerts": self.alerts,
            "episodes_opened": self.episodes_opened,
            "episodes_closed": dict(sorted(self.episodes_closed.items())),
            "batches": self.batches,
            "compiled_batches": self.compiled_batches,
            "one_chunk_path": self.one_chunk_path,
            "batch_size": {
                "mean": float(sizes.mean()) if len(sizes) else None,
                "max": int(sizes.max()) if len(sizes) else None,
                **self.batch_sizes.percentiles((50, 99)),
            },
            "latency_ms": self.latency_ms.percentiles(),
            "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(self.started)),
            "uptime_s": round(time.monotonic() - self.started_mono, 3),
        }


# ---- operator side ------------------------------------------------------------------------------

def fetch_status(session: "zenoh.Session", prefix: str = proto.DEFAULT_PREFIX, episodes: int = 0, timeout: float = 2.0) -> list[dict]:
    """The status documents of every sidecar reachable from ``session`` (JSON objects only:
    ``protocol.status_documents``)."""
    replies = session.get(proto.status_key(prefix) + (f"?episodes={int(episodes)}" if episodes else ""), timeout=timeout)
    return proto.status_documents(reply.ok.payload.to_bytes() for reply in replies if reply.ok is not None)


def _printable(value: Any) -> str:
    """``value`` as text for a terminal: what a peer put in a status document could otherwise
    carry escape sequences (clear the screen, retitle the window) into the operator's terminal;
    line breaks stay."""
    return "".join(c if c.isprintable() or c == "\n" else "?" for c in str(value))


def format_status(doc: dict) -> str:
    """A sidecar's summary lines; a document it cannot read (fields of the wrong type: not from a
    real sidecar) is one line saying so, so the other sidecars are still shown."""
    try:
        return _printable(_format_status(doc))
    except (AttributeError, KeyError, TypeError, ValueError) as exc:
        return f"sidecar {_printable(proto.short(doc.get('id')))}: status document not understood ({_printable(exc)})"


def _format_status(doc: dict) -> str:
    lat = doc.get("latency_ms", {})
    fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    lines = [
        f"sidecar {doc.get('id')}  model {doc.get('model', {}).get('name')} v{doc.get('model', {}).get('version')}"
        f"  alpha {doc.get('alpha')}  tau {doc.get('tau'):.4f}  uptime {doc.get('uptime_s', 0):.0f}s",
        f"  open episodes {doc.get('open_episodes')}  chunks {doc.get('chunks')}  replies {doc.get('replies')}"
        f"  resyncs {doc.get('resyncs')}  alerts {doc.get('alerts')}  errors {doc.get('errors_total')} {doc.get('errors') or ''}",
        f"  batch size mean {fmt(doc.get('batch_size', {}).get('mean'))} max {'-' if doc.get('batch_size', {}).get('max') is None else doc['batch_size']['max']}"
        f"  latency ms p50 {fmt(lat.get('p50'))} p99 {fmt(lat.get('p99'))} p99.9 {fmt(lat.get('p99.9'))}",
    ]
    lg = doc.get("log")
    if lg:
        lines.append(f"  log {lg.get('file') or '(no file open)'}"
                     + (f"  DISK ERRORS {lg['write_errors']}, {lg['dropped_records']} records dropped: {lg['last_error']}"
                        if lg.get("write_errors") else ""))
    differ = doc.get("replica_settings_differ")
    if differ:  # moved episodes would not be scored the same (sidecar/peer_settings.py)
        lines.append("  REPLICAS WITH OTHER SETTINGS: " + "; ".join(
            f"{str(rid)[:64]} ({', '.join(map(str, list(d)[:6]))})" for rid, d in list(differ.items())[:8]))
    return "\n".join(lines)


def _episode_row(e: Any) -> bool:
    """An episode-list entry the fleet table can show (a real sidecar's always is)."""
    return (isinstance(e, dict) and all(proto.is_key_chunk(e.get(k)) for k in ("robot", "episode"))
            and type(e.get("step")) is int and all(type(e.get(k)) in (int, float) for k in ("p", "p_max")))


def format_fleet(docs: list[dict], limit: int = 40) -> str:
    episode_lists = [d.get("episode_list") for d in docs]
    rows = [e for lst in episode_lists if isinstance(lst, list) for e in lst if _episode_row(e)]
    rows.sort(key=lambda e: (-e["p_max"], e["robot"], e["episode"]))
    out = [f"{'robot':<20} {'episode':<20} {'step':>6} {'p':>7} {'max p':>7}  alert"]
    for e in rows[:limit]:
        out.append(f"{e['robot']:<20.20} {e['episode']:<20.20} {e['step']:>6} {e['p']:>7.3f} {e['p_max']:>7.3f}  {'ALERT' if e.get('alert') is True else ''}")
    if len(rows) > limit:
        out.append(f"... {len(rows) - limit} more")
    return "\n".join(out)


def watch(session: "zenoh.Session", prefix: str = proto.DEFAULT_PREFIX, interval: float = 1.0, limit: int = 40,
          once: bool = False, out: IO[str] | None = None) -> None:
    """A live terminal view of the fleet: every sidecar's summary, then the open episodes with the
    highest max p first."""
    import sys

    out = out or sys.stdout
    while True:
        docs = fetch_status(session, prefix, episodes=max(limit, 1) * 4)
        screen = [time.strftime("%H:%M:%S") + f"  {len(docs)} sidecar(s)"]
        screen += [format_status(d) for d in docs]
        screen.append(format_fleet(docs, limit))
        text = "\n".join(screen)
        if once:
            out.write(text + "\n")
            return
        out.write("\x1b[2J\x1b[H" + text + "\n")
        out.flush()
        time.sleep(interval)
