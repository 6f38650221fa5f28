"""The load generator of the throughput and memory benchmarks: a lean raw-Zenoh sender in its
own process (so the sidecar, not the sender, is measured).

``python -m actprobe.bench.load --connect EP --mode MODE --out RESULT.json [...]``

- ``closed``: ``--episodes`` concurrent closed-loop episodes, ``--window`` chunks in flight each
  (a chunk is sent when an earlier one of the same episode is answered); an episode that reaches
  ``--steps`` ends ("success") and a new one takes its place. Runs ``--seconds``, then waits up to
  ``--drain`` s for every reply. Chunks/s and latency (sent -> score received here) are measured
  after a warm-up (the first seconds open the episodes).
- ``open``: ``--rate`` chunks/s in total whatever the replies do, round-robin over the episodes
  (each a robot sending at rate / episodes Hz, as a fleet does).
- ``open-only``: open ``--episodes`` episodes with one step-0 chunk each (``--inflight`` at a
  time), write the result, print ``opened`` and hold them until a line arrives on stdin (the
  memory benchmark reads the sidecar's memory meanwhile).
- ``sink``: the reference of ``closed``: the same payload put as fast as possible to the
  server's counting subscriber (bare one-way Zenoh delivery).
- ``flood``: one robot (``flood-robot``; ``flood-robot-horizons`` for ``--flood horizons``) misbehaving, for the isolation benchmark: ``--count``
  step-0 chunks of new episodes put as fast as possible (``--flood step0``), or at ``--rate``
  per second each with a task text never seen before (``--flood tasks``, ``--task-chars`` long),
  or at ``--rate`` per second each as costly to decode as the sidecar's object limit allows
  (``--flood costly``: a chunk carrying ``--costly-objects`` empty arrays in a field the
  protocol ignores, the costliest object to decode), or at ``--rate`` per second valid chunks of
  10-step episodes whose horizon changes at every step (``--flood horizons``: each one a chunk the
  compiled round cannot take); replies are not awaited.

Replies of ``closed`` / ``open-only`` arrive on one FIFO channel and one thread sends, receives
and counts (no GIL hand-offs in the sender); ``open`` time-stamps replies in a callback and
decodes them after the run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Callable

import numpy as np

from ..clients import protocol as proto
from .common import PREFIX, SINK, SINK_COUNT, SINK_DONE, peer_session, percentiles

if TYPE_CHECKING:
    import zenoh

STOP_KEY = f"{PREFIX}/zz/bench-stop/x/score"  # a local wake-up for the receive loop (never sent out)
SCORE_KEYS = f"{PREFIX}/*/*/*/score"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m actprobe.bench.load")
    ap.add_argument("--connect", required=True)
    ap.add_argument("--mode", choices=("closed", "open", "open-only", "sink", "flood"), default="closed")
    ap.add_argument("--flood", choices=("step0", "tasks", "costly", "horizons"), default="step0", help="flood: what the robot floods with")
    ap.add_argument("--costly-objects", type=int, default=20_000,
                    help="flood costly: empty msgpack arrays in each message (the sidecar's default limit: 22,016)")
    ap.add_argument("--count", type=int, default=100_000, help="flood: messages to put")
    ap.add_argument("--task-chars", type=int, default=200, help="flood tasks: length of each new task text")
    ap.add_argument("--rate", type=float, default=50_000.0, help="open: chunks/s offered, spread over the episodes")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--robots", type=int, default=100)
    ap.add_argument("--window", type=int, default=2)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--drain", type=float, default=30.0)
    ap.add_argument("--horizon", type=int, default=16)
    ap.add_argument("--dim", type=int, default=7)
    ap.add_argument("--inflight", type=int, default=2000, help="open-only: step-0 chunks in flight")
    ap.add_argument("--out", required=True)
    return ap.parse_args(argv)


@dataclass
class Sender:
    """The load process's session and what every mode sends: 16 episodes of pre-encoded chunks."""

    args: argparse.Namespace
    session: Any
    put: Callable
    enc: Any
    block: Any
    bank: list[list[dict]]
    tasks: list[str]
    pack: Callable[[dict], bytes]

    @classmethod
    def open(cls, args: argparse.Namespace) -> "Sender":
        import msgpack
        import zenoh

        from ..clients.msgpack_numpy import encode_array
        from .synthetic import TASKS, random_walk_episode

        session = peer_session(args.connect)
        rng = np.random.default_rng(1)
        bank = [[encode_array(c) for c in random_walk_episode(rng, args.steps, args.horizon, args.dim, fail=bool(i % 2))]
                for i in range(16)]
        # BLOCK, unlike the thin client's DROP: the load never resends, so a chunk dropped on a
        # congested moment would be counted unanswered; BLOCK makes that moment back-pressure
        return cls(args, session, session.put, zenoh.Encoding(proto.ENCODING), zenoh.CongestionControl.BLOCK, bank,
                   list(TASKS.values()), msgpack.Packer(use_bin_type=True).pack)

    def chunk(self, i: int, gen: int, step: int) -> bytes:
        """Episode ``i`` (generation ``gen``)'s chunk ``step``, time-stamped now."""
        task = self.tasks[i % len(self.tasks)] if step == 0 else None
        return self.pack(proto.chunk_message(step, self.bank[(i + gen) % len(self.bank)][step], 8,
                                             time.perf_counter_ns(), task=task))

    def end(self, key: str) -> None:
        self.put(key, self.pack(proto.end_message("success")), encoding=self.enc, congestion_control=self.block)


# ---- sink: the bare one-way delivery reference ----------------------------------------------------

def run_sink(s: Sender) -> dict:
    import zenoh

    a, put, enc, block = s.args, s.put, s.enc, s.block
    payload = s.pack(proto.chunk_message(5, s.bank[0][5], 8, time.perf_counter_ns()))
    got: list = []
    ev = threading.Event()
    sub = s.session.declare_subscriber(SINK_COUNT, lambda x: (got.append(json.loads(x.payload.to_bytes())), ev.set()))
    time.sleep(0.5)
    key = zenoh.KeyExpr(SINK)
    for _ in range(1000):  # warm-up
        put(key, payload, encoding=enc, congestion_control=block)
    time.sleep(1.0)
    put(SINK_DONE, b"")
    ev.wait(10)
    ev.clear()
    got.clear()
    n = 0
    t0 = time.perf_counter()
    deadline = t0 + a.seconds
    while True:
        for _ in range(1000):
            put(key, payload, encoding=enc, congestion_control=block)
        n += 1000
        if time.perf_counter() >= deadline:
            break
    t1 = time.perf_counter()
    time.sleep(0.2)
    put(SINK_DONE, b"")
    ev.wait(a.drain)
    recv = got[0] if got else {"n": 0, "seconds": float("nan")}
    sub.undeclare()
    return {"sent": n, "send_seconds": t1 - t0, "received": recv["n"], "recv_seconds": recv["seconds"],
            "payload_bytes": len(payload)}


# ---- closed loop and open-only: one thread sends and receives -------------------------------------

class Episodes:
    """``--episodes`` episode slots sending on their chunk keys, with their replies counted.

    The hot path is bound methods and plain lists (no per-chunk allocation beyond the message)."""

    def __init__(self, s: Sender) -> None:
        import msgpack
        import zenoh

        self.s, n = s, s.args.episodes
        self.gen, self.nxt, self.inflight = [0] * n, [0] * n, [0] * n
        self.chunk_key: list = [None] * n
        self.end_key: list = [None] * n
        self.by_score: dict[str, int] = {}
        self.counters = {"sent": 0, "answered": 0, "errors": 0, "episodes": 0}
        self.lat: list[int] = []
        self.errors: list = []
        self._unpack = msgpack.unpackb
        self._key = zenoh.KeyExpr
        self.sub = s.session.declare_subscriber(SCORE_KEYS, zenoh.handlers.FifoChannel(1 << 17))
        self.recv = self.sub.recv
        self._local = zenoh.Locality.SESSION_LOCAL
        for i in range(n):
            self.open_episode(i)

    def open_episode(self, i: int) -> None:
        self.gen[i] += 1
        self.counters["episodes"] += 1
        robot = f"load-{i % self.s.args.robots}"
        base = f"{PREFIX}/{proto.shard(robot)}/{robot}/e{i}-{self.gen[i]}/"
        if self.chunk_key[i] is not None:
            self.by_score.pop(str(self.chunk_key[i])[: -len("chunk")] + "score", None)
        self.chunk_key[i], self.end_key[i] = self._key(base + "chunk"), base + "end"
        self.by_score[base + "score"] = i
        self.nxt[i] = 0

    def send(self, i: int) -> None:
        k = self.nxt[i]
        self.s.put(self.chunk_key[i], self.s.chunk(i, self.gen[i], k), encoding=self.s.enc,
                   congestion_control=self.s.block)
        self.nxt[i] = k + 1
        self.inflight[i] += 1
        self.counters["sent"] += 1

    def wake(self) -> None:
        """Make a blocked ``recv`` return (a session-local put on a score key)."""
        self.s.put(STOP_KEY, b"", allowed_destination=self._local)

    def handle(self, sample: zenoh.Sample) -> int | None:
        """Count one reply; returns its episode slot, None if unknown, -1 for the wake-up."""
        key = str(sample.key_expr)
        if key == STOP_KEY:
            return -1
        i = self.by_score.get(key)
        msg = self._unpack(sample.payload.to_bytes(), raw=False)
        if msg.get("status") != "ok":
            self.errors.append(msg.get("error") or msg.get("status"))
            self.counters["errors"] += 1
        else:
            self.lat.append(time.perf_counter_ns() - msg["t_ns"])
        self.counters["answered"] += 1
        if i is not None:
            self.inflight[i] -= 1
        return i


def run_open_only(s: Sender) -> dict:
    a = s.args
    eps = Episodes(s)
    c = eps.counters
    time.sleep(0.5)
    t0 = time.perf_counter()
    i_next = 0
    timer = threading.Timer(a.drain + a.episodes / 1000.0, eps.wake)
    timer.start()
    while c["answered"] < a.episodes:
        while i_next < a.episodes and c["sent"] - c["answered"] < a.inflight:
            eps.send(i_next)
            i_next += 1
        if eps.handle(eps.recv()) == -1:
            break
    timer.cancel()
    result = {"opened": c["sent"], "answered": c["answered"], "errors": c["errors"], "first_errors": eps.errors[:5],
              "seconds": time.perf_counter() - t0}
    Path(a.out).write_text(json.dumps(result))
    print("opened", flush=True)
    sys.stdin.readline()  # the benchmark reads the sidecar's memory, then lets us go
    eps.sub.undeclare()
    return result


def run_closed(s: Sender) -> dict:
    a = s.args
    eps = Episodes(s)
    c, nxt, inflight, send, handle, recv = eps.counters, eps.nxt, eps.inflight, eps.send, eps.handle, eps.recv
    time.sleep(0.5)
    t_start = time.perf_counter()
    time.process_time()
    for i in range(a.episodes):
        for _ in range(a.window):
            send(i)
    t0 = time.perf_counter()
    deadline = t0 + a.seconds
    timer = threading.Timer(a.seconds, eps.wake)
    timer.start()
    sent_at_stop = None
    lat_start = 0
    warm_until = t0 + min(2.0, a.seconds / 5)
    warm_sent = None
    while True:
        i = handle(recv())
        now = time.perf_counter()
        if warm_sent is None and now >= warm_until:  # the first seconds (episode opening) are not measured
            warm_sent, t_warm, lat_start = c["sent"], now, len(eps.lat)
        if i == -1 or (sent_at_stop is None and now >= deadline):
            if sent_at_stop is None:
                sent_at_stop, t_stop = c["sent"], now
                drain = threading.Timer(a.drain, eps.wake)
                drain.start()
            if i == -1 and c["answered"] < c["sent"] and now < t_stop + a.drain - 0.05:
                continue  # the end-of-run wake-up: keep draining
        if sent_at_stop is not None:
            if c["answered"] >= c["sent"] or i == -1:
                break
            continue
        if i is None:
            continue
        if nxt[i] >= a.steps:
            if inflight[i] == 0:
                s.end(eps.end_key[i])
                eps.open_episode(i)
                for _ in range(a.window):
                    send(i)
            continue
        send(i)
    drain.cancel()
    timer.cancel()
    if warm_sent is None:
        warm_sent, t_warm, lat_start = 0, t0, 0
    lat_ms = np.asarray(eps.lat[lat_start:], np.float64) / 1e6
    eps.sub.undeclare()
    return {"episodes": a.episodes, "window": a.window, "seconds": t_stop - t_warm, "sent": c["sent"],
            "answered": c["answered"], "errors": c["errors"], "first_errors": eps.errors[:5],
            "chunks_per_s": (sent_at_stop - warm_sent) / max(t_stop - t_warm, 1e-9),
            "latency_ms": percentiles(lat_ms, (50, 90, 99)), "episodes_opened": c["episodes"],
            "cpu_cores": time.process_time() / max(time.perf_counter() - t_start, 1e-9)}


# ---- open loop: a fixed offered rate --------------------------------------------------------------

def run_open(s: Sender) -> dict:
    import msgpack
    import zenoh

    a, put, enc, block = s.args, s.put, s.enc, s.block
    perf = time.perf_counter_ns
    replies: list = []
    add = replies.append
    sub = s.session.declare_subscriber(SCORE_KEYS, lambda x: add((perf(), x.payload.to_bytes())))
    n_ep = a.episodes
    gen, nxt = [0] * n_ep, [0] * n_ep
    chunk_key: list = [None] * n_ep
    end_key: list = [None] * n_ep
    opened = 0

    def open_ep(i: int) -> None:
        nonlocal opened
        gen[i] += 1
        opened += 1
        robot = f"load-{i % a.robots}"
        base = f"{PREFIX}/{proto.shard(robot)}/{robot}/o{i}-{gen[i]}/"
        chunk_key[i], end_key[i] = zenoh.KeyExpr(base + "chunk"), base + "end"
        nxt[i] = 0

    for i in range(n_ep):
        open_ep(i)
    time.sleep(0.5)
    t_start = time.perf_counter()
    cpu0 = time.process_time()
    sent = 0
    i = 0
    t0 = time.perf_counter()
    deadline = t0 + a.seconds
    warm_until = t0 + min(2.0, a.seconds / 5)
    warm_sent, t_warm, t_warm_ns = None, t0, perf()
    while True:
        now = time.perf_counter()
        if now >= deadline:
            break
        if warm_sent is None and now >= warm_until:
            warm_sent, t_warm, t_warm_ns = sent, now, perf()
        target = int((now - t0) * a.rate)
        while sent < target:
            k = nxt[i]
            if k >= a.steps:
                s.end(end_key[i])
                open_ep(i)
                k = 0
            put(chunk_key[i], s.chunk(i, gen[i], k), encoding=enc, congestion_control=block)
            nxt[i] = k + 1
            sent += 1
            i = i + 1 if i + 1 < n_ep else 0
        time.sleep(0.0002)
    t_stop = time.perf_counter()
    t_stop_ns = perf()
    if warm_sent is None:
        warm_sent = 0
    sent_window = sent - warm_sent
    drain_deadline = time.perf_counter() + a.drain
    while len(replies) < sent and time.perf_counter() < drain_deadline:
        time.sleep(0.01)
    cpu = time.process_time() - cpu0
    got = list(replies)
    sub.undeclare()
    ok = errors = 0
    first_errors = []
    lat, in_window = [], 0
    for t_recv, payload in got:
        m = msgpack.unpackb(payload, raw=False)
        if m.get("status") == "ok":
            ok += 1
            if m["t_ns"] >= t_warm_ns and m["t_ns"] < t_stop_ns:
                lat.append(t_recv - m["t_ns"])
            if t_warm_ns <= t_recv < t_stop_ns:
                in_window += 1
        else:
            errors += 1
            if len(first_errors) < 5:
                first_errors.append(m.get("error") or m.get("status"))
    window = max(t_stop - t_warm, 1e-9)
    return {"episodes": n_ep, "rate_offered": a.rate, "seconds": window, "sent": sent, "answered": ok + errors,
            "errors": errors, "first_errors": first_errors, "sent_per_s": sent_window / window,
            "chunks_per_s": in_window / window, "latency_ms": percentiles(np.asarray(lat, np.float64) / 1e6, (50, 90, 99)),
            "episodes_opened": opened, "cpu_cores": cpu / max(time.perf_counter() - t_start, 1e-9)}


# ---- flood: one misbehaving robot -------------------------------------------------------------------

def run_flood(s: Sender) -> dict:
    a, put, enc, block = s.args, s.put, s.enc, s.block
    # the horizons flood is a robot of its own: after the step-0 flood "flood-robot" holds its
    # 1,024 open episodes and is over its rate, so its chunks would be refused before any scoring
    robot = "flood-robot-horizons" if a.flood == "horizons" else "flood-robot"
    base = f"{PREFIX}/{proto.shard(robot)}/{robot}/"
    chunk = s.bank[0][0]
    rng = np.random.default_rng(2)
    words = np.array("pick place open close push pull the a red blue green drawer cup bowl plate block".split())
    t0 = time.perf_counter()
    if a.flood == "costly":
        return _flood_costly(s, base, chunk, t0)
    if a.flood == "horizons":
        return _flood_horizons(s, base, t0)
    for i in range(a.count):
        if a.flood == "tasks":
            text = f"task {i}: " + " ".join(rng.choice(words, max(1, a.task_chars // 6)))
            due = t0 + i / a.rate
            wait = due - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
        else:
            text = s.tasks[0]
        put(base + f"f{i}/chunk", s.pack(proto.chunk_message(0, chunk, 8, time.perf_counter_ns(), task=text[: a.task_chars])),
            encoding=enc, congestion_control=block)
    seconds = time.perf_counter() - t0
    return {"sent": a.count, "seconds": seconds, "rate": a.count / max(seconds, 1e-9)}


def _flood_costly(s: Sender, base: str, chunk, t0: float) -> dict:
    """``--count`` messages at ``--rate``: step 1 of episodes the sidecar does not hold, each with
    a field of empty arrays that it must decode before it can refuse the message."""
    a = s.args
    junk = [[]] * a.costly_objects
    for i in range(a.count):
        wait = t0 + i / a.rate - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        msg = {**proto.chunk_message(1, chunk, 8, time.perf_counter_ns()), "junk": junk}
        s.put(base + f"c{i}/chunk", s.pack(msg), encoding=s.enc, congestion_control=s.block)
    seconds = time.perf_counter() - t0
    return {"sent": a.count, "seconds": seconds, "rate": a.count / max(seconds, 1e-9), "objects": a.costly_objects}


def _flood_horizons(s: Sender, base: str, t0: float) -> dict:
    """``--count`` valid chunks at ``--rate``: episodes of 10 steps whose horizon is drawn anew
    (1 to 128) at every step, so no chunk has its episode's last shape (the Python path)."""
    a = s.args
    rng = np.random.default_rng(4)
    horizons = rng.integers(1, 129, a.count)
    for i in range(a.count):
        wait = t0 + i / a.rate - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        step = i % 10
        actions = rng.normal(0.0, 0.1, (int(horizons[i]), a.dim)).astype(np.float32)
        msg = proto.chunk_message(step, actions, 8, time.perf_counter_ns(), task=s.tasks[0] if step == 0 else None)
        s.put(base + f"h{i // 10}/chunk", s.pack(msg), encoding=s.enc, congestion_control=s.block)
    seconds = time.perf_counter() - t0
    return {"sent": a.count, "seconds": seconds, "rate": a.count / max(seconds, 1e-9)}


MODES = {"sink": run_sink, "closed": run_closed, "open": run_open, "open-only": run_open_only, "flood": run_flood}


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    s = Sender.open(a)
    try:
        result = MODES[a.mode](s)
    finally:
        s.session.close()
    if a.mode != "open-only":  # open-only writes its result before it holds the episodes
        Path(a.out).write_text(json.dumps(result))
    return 0


# ---- the benchmarks' side -------------------------------------------------------------------------

def start_load(endpoint: str, *args: str, stdin: int | IO | None = None) -> subprocess.Popen:
    """Start the load generator against ``endpoint`` (a Popen with a text stdout pipe)."""
    cmd = [sys.executable, "-m", "actprobe.bench.load", "--connect", endpoint, *args]
    return subprocess.Popen(cmd, stdin=stdin, stdout=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))


if __name__ == "__main__":
    sys.exit(main())
