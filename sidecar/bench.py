"""Speed benchmarks of DESIGN §9: ``actprobe bench latency | throughput | memory | offline``.

Every benchmark measures its reference in the same run (the machine may be busy: only ratios
and medians taken side by side mean anything) and prints one line per figure; ``--json OUT``
writes the figures as a list of ``{"name", "value", "unit", "reference", "ratio", "params"}``.

- ``latency``: one robot, ``--chunks`` (10,000) chunks of H x D (16 x 7), each sent with
  ``Episode.score`` (the thin client's blocking call: encode, put, wait for the score) to a
  sidecar in another process over loopback; p50 / p99 / max. Reference: a bare Zenoh echo of the
  same payload between the same two processes (the sidecar process echoes ``bench/echo/ping``
  to ``bench/echo/pong`` from a subscriber callback; this process waits on a callback-set event,
  as the client does). Probe and echo alternate in blocks so load changes hit both.
- ``throughput``: ``--episodes`` (1,000) concurrent closed-loop episodes (``--window`` chunks in
  flight each) from a separate load process (a lean raw-Zenoh sender, so the sidecar and not the
  sender is measured); sustained chunks/s over ``--seconds`` with every chunk answered
  (counted; the run fails if one is missing or an error), p50 / p99 latency (sent -> score
  received in the load process). Reference: the bare Zenoh one-way delivery rate of the same
  payload from the same load process to a counting subscriber in the sidecar process.
- ``memory``: resident memory (VmRSS) of the sidecar process holding ``--episodes`` (100,000)
  open episodes (H = 16, D = 7, each opened with a step-0 chunk over Zenoh), against the same
  process before any episode was opened (after a warm-up episode was scored and closed).
- ``offline``: scoring a large MCAP log (``--episodes`` x ``--steps`` chunks written by the
  sidecar's ``McapLog``): load the episodes, compute the features and run ``Probe.score``
  (chunks/s). Reference: reading the same log's chunk records only (``log_reader``). With
  ``--protocol DATA`` (default: ``../shared/data/actprobe-ref/pi0_libero`` when present;
  ``--no-protocol`` skips it) also the wall time of the π0+LIBERO protocol (2 protocols x 3
  seeds, ActProbe and STAC-Single, ``--workers`` processes), against the sum of its jobs' own
  times (what one core would take).

The model is ``--model FOLDER`` or, by default, a tiny probe trained on synthetic episodes in a
few seconds (the same network size as a real probe; only the embedding width differs, and the
embedding is computed once per task, never per chunk).

Internal roles (started as subprocesses): ``_server`` (a sidecar plus the echo / sink
references in the same Zenoh session) and ``_load`` (the throughput / memory sender).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

PREFIX = "actprobe"
ECHO_PING, ECHO_PONG = "bench/echo/ping", "bench/echo/pong"
SINK, SINK_DONE, SINK_COUNT = "bench/sink/data", "bench/sink/done", "bench/sink/count"
STOP_KEY = f"{PREFIX}/zz/bench-stop/x/score"  # a local wake-up for the load loop (never sent out)
DEFAULT_PROTOCOL_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "actprobe-ref" / "pi0_libero"


# ---- helpers --------------------------------------------------------------------------------------

def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _pct(values, qs=(50, 99)) -> dict:
    v = np.asarray(values, np.float64)
    if not len(v):
        return {f"p{q}": float("nan") for q in qs} | {"max": float("nan")}
    return {f"p{q}": float(np.percentile(v, q)) for q in qs} | {"max": float(v.max())}


def figure(name: str, value: float, unit: str, reference: float, params: dict) -> dict:
    ratio = float(value) / float(reference) if reference else float("nan")
    return {"name": name, "value": float(value), "unit": unit, "reference": float(reference), "ratio": ratio,
            "params": params}


def _print_figures(figs: list[dict]) -> None:
    print(f"{'figure':<34} {'value':>12} {'reference':>12} {'ratio':>8}  unit")
    for f in figs:
        print(f"{f['name']:<34} {f['value']:>12.4g} {f['reference']:>12.4g} {f['ratio']:>8.3g}  {f['unit']}")


def _write_json(figs: list[dict], path: str | None) -> None:
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(figs, indent=1) + "\n")
        print(f"wrote {path}")


def _model(args, tmp: list) -> str:
    if args.model:
        return str(args.model)
    from .synthetic import train_tiny_model

    d = tempfile.TemporaryDirectory()
    tmp.append(d)
    return str(train_tiny_model(f"{d.name}/tiny"))


def _cpu_seconds(pid: int) -> float:
    """user + system CPU seconds of a process so far."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _rss_bytes(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS")


def _chunk_payload(chunk: np.ndarray, step: int, task: str | None = "pick up the red block") -> bytes:
    from ..clients.msgpack_numpy import encode_array, packb

    msg = {"v": 1, "step": step, "actions": encode_array(chunk), "stride": 8, "t_ns": time.time_ns()}
    if step == 0 and task:
        msg["task"] = task
    return packb(msg)


class Server:
    """The ``_server`` role in a subprocess: a sidecar (plus echo and sink) on ``endpoint``."""

    def __init__(self, model: str, endpoint: str, *extra: str) -> None:
        self.endpoint = endpoint
        cmd = [sys.executable, "-m", "actprobe.sidecar.bench", "_server", "--model", model, "--listen", endpoint, *extra]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env)
        line = self.proc.stdout.readline()
        if "ready" not in line:
            self.proc.kill()
            raise RuntimeError(f"benchmark sidecar did not start: {line!r}")
        self.spy = None
        spy = os.environ.get("ACTPROBE_BENCH_PYSPY")  # profile the sidecar: py-spy collapsed stacks to this file
        if spy:
            self.spy = subprocess.Popen([str(Path(sys.executable).with_name("py-spy")), "record", "--format", "raw",
                                         "--threads", "--rate", "200", "--nonblocking", "-o", spy, "--pid", str(self.pid)],
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def close(self) -> None:
        if self.spy is not None:
            self.spy.send_signal(signal.SIGINT)
            self.spy.wait(30)
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.proc.stdout.close()


def _session(endpoint: str):
    import zenoh

    from ..clients.session import zenoh_config

    return zenoh.open(zenoh_config("peer", (), [endpoint], False, None))


# ---- the _server role -----------------------------------------------------------------------------

def run_server(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench _server")
    ap.add_argument("--model", required=True)
    ap.add_argument("--listen", required=True)
    ap.add_argument("--max-episodes", type=int, default=100_000)
    ap.add_argument("--log-dir")
    a = ap.parse_args(argv)
    import zenoh

    from .config import ServeConfig
    from .server import Sidecar

    sys.setswitchinterval(0.0002)  # as `actprobe serve` does
    cfg = ServeConfig(model=a.model, listen=[a.listen], idle_timeout=3600.0, max_episodes=a.max_episodes,
                      log_dir=a.log_dir)
    sc = Sidecar(cfg).start()
    s = sc._session
    block = zenoh.CongestionControl.BLOCK
    enc = zenoh.Encoding("application/msgpack")
    pong = zenoh.KeyExpr(ECHO_PONG)
    put = s.put

    def on_ping(sample) -> None:  # the bare echo: what the sidecar's reply path cannot beat
        put(pong, sample.payload.to_bytes(), encoding=enc, congestion_control=block)

    sink = {"n": 0, "first": 0, "last": 0}
    perf = time.perf_counter_ns

    def on_sink(sample) -> None:
        sample.payload.to_bytes()
        t = perf()
        if sink["n"] == 0:
            sink["first"] = t
        sink["n"] += 1
        sink["last"] = t

    def on_done(sample) -> None:
        n, dt = sink["n"], (sink["last"] - sink["first"]) / 1e9
        sink.update(n=0, first=0, last=0)
        put(SINK_COUNT, json.dumps({"n": n, "seconds": dt}).encode())

    decls = [s.declare_subscriber(ECHO_PING, on_ping), s.declare_subscriber(SINK, on_sink),
             s.declare_subscriber(SINK_DONE, on_done)]
    signal.signal(signal.SIGTERM, lambda *_: sc.stop())
    signal.signal(signal.SIGINT, lambda *_: sc.stop())
    print(f"ready {sc.id} pid {os.getpid()}", flush=True)
    try:
        sc.serve_forever()
    finally:
        for d in decls:
            d.undeclare()
        sc.close()
    return 0


# ---- latency --------------------------------------------------------------------------------------

def _common_args(ap: argparse.ArgumentParser) -> None:
    """Flags every speed benchmark takes: the chunk shape, the model served, the JSON output."""
    ap.add_argument("--horizon", type=int, default=16, help="chunk length H")
    ap.add_argument("--dim", type=int, default=7, help="action dimension D")
    ap.add_argument("--model", help="model artifact to serve (default: a tiny synthetic probe trained here)")
    ap.add_argument("--json", help="write the figures here as JSON")


def bench_latency(argv: list[str]) -> list[dict]:
    ap = argparse.ArgumentParser(prog="actprobe bench latency")
    ap.add_argument("--chunks", type=int, default=10_000)
    ap.add_argument("--steps", type=int, default=200, help="chunks per episode (a new episode follows)")
    ap.add_argument("--block", type=int, default=250, help="probe and echo alternate in blocks of this many")
    ap.add_argument("--warmup", type=int, default=200)
    _common_args(ap)
    a = ap.parse_args(argv)
    import zenoh

    from ..clients import ProbeClient
    from .synthetic import random_walk_episode

    tmp: list = []
    model = _model(a, tmp)
    server = Server(model, _free_endpoint())
    rng = np.random.default_rng(0)
    bank = [random_walk_episode(rng, a.steps, a.horizon, a.dim, fail=bool(i % 2)) for i in range(8)]
    payload = _chunk_payload(bank[0][5], 5, None)
    probe_s: list[float] = []
    put_to_cb_s: list[float] = []
    echo_s: list[float] = []
    try:
        with ProbeClient(server.endpoint, reply_timeout=10) as client:
            if not client.wait_for_sidecar(15):
                raise RuntimeError("no sidecar")
            got = threading.Event()
            sub = client.session.declare_subscriber(ECHO_PONG, lambda s: got.set())
            enc = zenoh.Encoding("application/msgpack")
            block = zenoh.CongestionControl.BLOCK
            ping = zenoh.KeyExpr(ECHO_PING)
            session_put = client.session.put
            perf = time.perf_counter
            state = {"ep": None, "k": 0, "n": 0}

            def probe_block(n: int, out: list | None) -> None:
                for _ in range(n):
                    if state["ep"] is None or state["k"] >= a.steps:
                        if state["ep"] is not None:
                            state["ep"].end("success")
                        state["n"] += 1
                        state["ep"] = client.episode("bench-robot", f"lat-{state['n']}", task="pick up the red block",
                                                     stride=8)
                        state["k"] = 0
                    chunk = bank[state["n"] % len(bank)][state["k"]]
                    t0 = perf()
                    score = state["ep"].score(chunk)
                    t1 = perf()
                    state["k"] += 1
                    if out is not None:
                        out.append(t1 - t0)
                        put_to_cb_s.append(score.latency_s)

            def echo_block(n: int, out: list | None) -> None:
                for _ in range(n):
                    got.clear()
                    t0 = perf()
                    session_put(ping, payload, encoding=enc, congestion_control=block)
                    if not got.wait(10):
                        raise RuntimeError("echo lost")
                    t1 = perf()
                    if out is not None:
                        out.append(t1 - t0)

            probe_block(a.warmup, None)
            echo_block(a.warmup, None)
            done = 0
            while done < a.chunks:
                n = min(a.block, a.chunks - done)
                probe_block(n, probe_s)
                echo_block(n, echo_s)
                done += n
            if state["ep"] is not None:
                state["ep"].end("success")
            status = client.status()
            sub.undeclare()
    finally:
        server.close()
        for t in tmp:
            t.cleanup()
    p, e, cb = _pct(np.asarray(probe_s) * 1e3), _pct(np.asarray(echo_s) * 1e3), _pct(np.asarray(put_to_cb_s) * 1e3)
    sidecar = status[0]["latency_ms"] if status else {}
    params = {"chunks": a.chunks, "H": a.horizon, "D": a.dim, "payload_bytes": len(payload), "robots": 1,
              "transport": "tcp loopback, two processes", "model": "tiny synthetic" if not a.model else a.model,
              "put_to_callback_ms": cb, "sidecar_processing_ms": sidecar,
              "measured": "Episode.score() wall time (encode, put, wait for the score)",
              "reference": "bare Zenoh echo of the same payload between the same two processes"}
    figs = [figure(f"latency_{q}", p[q], "ms", e[q], params) for q in ("p50", "p99", "max")]
    return figs


# ---- the _load role (throughput and memory sender) ------------------------------------------------

def run_load(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench _load")
    ap.add_argument("--connect", required=True)
    ap.add_argument("--mode", choices=("closed", "open", "open-only", "sink"), default="closed")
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
    a = ap.parse_args(argv)
    import msgpack
    import zenoh

    from ..clients import protocol as proto
    from ..clients.msgpack_numpy import encode_array
    from .synthetic import TASKS, random_walk_episode

    session = _session(a.connect)
    enc = zenoh.Encoding(proto.ENCODING)
    block = zenoh.CongestionControl.BLOCK
    put = session.put
    rng = np.random.default_rng(1)
    bank = [[encode_array(c) for c in random_walk_episode(rng, a.steps, a.horizon, a.dim, fail=bool(i % 2))]
            for i in range(16)]
    tasks = list(TASKS.values())
    pack = msgpack.Packer(use_bin_type=True).pack
    perf = time.perf_counter_ns
    result: dict = {}

    if a.mode == "sink":
        payload = pack({"v": 1, "step": 5, "actions": bank[0][5], "stride": 8, "t_ns": perf()})
        got: list = []
        ev = threading.Event()
        sub = session.declare_subscriber(SINK_COUNT, lambda s: (got.append(json.loads(s.payload.to_bytes())), ev.set()))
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
        result = {"sent": n, "send_seconds": t1 - t0, "received": recv["n"], "recv_seconds": recv["seconds"],
                  "payload_bytes": len(payload)}
        sub.undeclare()
        session.close()
        Path(a.out).write_text(json.dumps(result))
        return 0

    if a.mode == "open":
        return _open_loop(a, session, put, enc, block, bank, tasks, pack)

    # closed loop (throughput) or open-only (memory): replies arrive on one FIFO channel and this
    # one thread sends, receives and counts (no GIL hand-offs in the sender)
    sub = session.declare_subscriber(f"{PREFIX}/*/*/*/score", zenoh.handlers.FifoChannel(1 << 17))
    gen = [0] * a.episodes
    nxt = [0] * a.episodes
    inflight = [0] * a.episodes
    chunk_key: list = [None] * a.episodes
    end_key: list = [None] * a.episodes
    by_score: dict[str, int] = {}
    counters = {"sent": 0, "answered": 0, "errors": 0, "episodes": 0}
    lat: list[int] = []
    errors: list = []
    unpack = msgpack.unpackb

    def open_ep(i: int) -> None:
        gen[i] += 1
        counters["episodes"] += 1
        robot = f"load-{i % a.robots}"
        base = f"{PREFIX}/{proto.shard(robot)}/{robot}/e{i}-{gen[i]}/"
        if chunk_key[i] is not None:
            by_score.pop(str(chunk_key[i])[: -len("chunk")] + "score", None)
        chunk_key[i], end_key[i] = zenoh.KeyExpr(base + "chunk"), base + "end"
        by_score[base + "score"] = i
        nxt[i] = 0

    def send(i: int) -> None:
        k = nxt[i]
        ch = bank[(i + gen[i]) % len(bank)][k]
        msg = {"v": 1, "step": k, "actions": ch, "stride": 8, "t_ns": perf()}
        if k == 0:
            msg["task"] = tasks[i % len(tasks)]
        put(chunk_key[i], pack(msg), encoding=enc, congestion_control=block)
        nxt[i] = k + 1
        inflight[i] += 1
        counters["sent"] += 1

    recv = sub.recv
    stop_put = lambda: put(STOP_KEY, b"", allowed_destination=zenoh.Locality.SESSION_LOCAL)  # noqa: E731

    def handle(sample) -> int | None:
        key = str(sample.key_expr)
        if key == STOP_KEY:
            return -1
        i = by_score.get(key)
        msg = unpack(sample.payload.to_bytes(), raw=False)
        if msg.get("status") != "ok":
            errors.append(msg.get("error") or msg.get("status"))
            counters["errors"] += 1
        else:
            lat.append(perf() - msg["t_ns"])
        counters["answered"] += 1
        if i is not None:
            inflight[i] -= 1
        return i

    for i in range(a.episodes):
        open_ep(i)
    time.sleep(0.5)
    t_start = time.perf_counter()
    time.process_time()
    if a.mode == "open-only":
        t0 = time.perf_counter()
        i_next = 0
        timer = threading.Timer(a.drain + a.episodes / 1000.0, stop_put)
        timer.start()
        while counters["answered"] < a.episodes:
            while i_next < a.episodes and counters["sent"] - counters["answered"] < a.inflight:
                send(i_next)
                i_next += 1
            if handle(recv()) == -1:
                break
        timer.cancel()
        result = {"opened": counters["sent"], "answered": counters["answered"], "errors": counters["errors"],
                  "first_errors": errors[:5], "seconds": time.perf_counter() - t0}
        Path(a.out).write_text(json.dumps(result))
        print("opened", flush=True)
        sys.stdin.readline()  # the benchmark reads the sidecar's memory, then lets us go
        session.close()
        return 0

    for i in range(a.episodes):
        for _ in range(a.window):
            send(i)
    t0 = time.perf_counter()
    deadline = t0 + a.seconds
    timer = threading.Timer(a.seconds, stop_put)
    timer.start()
    sent_at_stop = None
    lat_start = 0
    warm_until = t0 + min(2.0, a.seconds / 5)
    warm_sent = None
    while True:
        i = handle(recv())
        now = time.perf_counter()
        if warm_sent is None and now >= warm_until:  # the first seconds (episode opening) are not measured
            warm_sent, t_warm, lat_start = counters["sent"], now, len(lat)
        if i == -1 or (sent_at_stop is None and now >= deadline):
            if sent_at_stop is None:
                sent_at_stop, t_stop = counters["sent"], now
                drain = threading.Timer(a.drain, stop_put)
                drain.start()
            if i == -1 and counters["answered"] < counters["sent"] and now < t_stop + a.drain - 0.05:
                continue  # the end-of-run wake-up: keep draining
        if sent_at_stop is not None:
            if counters["answered"] >= counters["sent"] or i == -1:
                break
            continue
        if i is None:
            continue
        if nxt[i] >= a.steps:
            if inflight[i] == 0:
                put(end_key[i], pack({"v": 1, "outcome": "success"}), encoding=enc, congestion_control=block)
                open_ep(i)
                for _ in range(a.window):
                    send(i)
            continue
        send(i)
    drain.cancel()
    timer.cancel()
    if warm_sent is None:
        warm_sent, t_warm, lat_start = 0, t0, 0
    lat_ms = np.asarray(lat[lat_start:], np.float64) / 1e6
    result = {"episodes": a.episodes, "window": a.window, "seconds": t_stop - t_warm, "sent": counters["sent"],
              "answered": counters["answered"], "errors": counters["errors"], "first_errors": errors[:5],
              "chunks_per_s": (sent_at_stop - warm_sent) / max(t_stop - t_warm, 1e-9),
              "latency_ms": _pct(lat_ms, (50, 90, 99)), "episodes_opened": counters["episodes"],
              "cpu_cores": time.process_time() / max(time.perf_counter() - t_start, 1e-9)}
    sub.undeclare()
    session.close()
    Path(a.out).write_text(json.dumps(result))
    return 0


def _open_loop(a, session, put, enc, block, bank, tasks, pack) -> int:
    """Open-loop load: ``--rate`` chunks/s in total, round-robin over ``--episodes`` episodes (each
    a robot sending at rate / episodes Hz whatever the replies do, as a fleet does). Replies are
    time-stamped on arrival by a callback and decoded after the run."""
    import msgpack
    import zenoh

    from ..clients import protocol as proto

    perf = time.perf_counter_ns
    replies: list = []
    add = replies.append
    sub = session.declare_subscriber(f"{PREFIX}/*/*/*/score", lambda s: add((perf(), s.payload.to_bytes())))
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
                put(end_key[i], pack({"v": 1, "outcome": "success"}), encoding=enc, congestion_control=block)
                open_ep(i)
                k = 0
            msg = {"v": 1, "step": k, "actions": bank[(i + gen[i]) % len(bank)][k], "stride": 8, "t_ns": perf()}
            if k == 0:
                msg["task"] = tasks[i % len(tasks)]
            put(chunk_key[i], pack(msg), encoding=enc, congestion_control=block)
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
    session.close()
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
    result = {"episodes": n_ep, "rate_offered": a.rate, "seconds": window, "sent": sent, "answered": ok + errors,
              "errors": errors, "first_errors": first_errors, "sent_per_s": sent_window / window,
              "chunks_per_s": in_window / window, "latency_ms": _pct(np.asarray(lat, np.float64) / 1e6, (50, 90, 99)),
              "episodes_opened": opened, "cpu_cores": cpu / max(time.perf_counter() - t_start, 1e-9)}
    Path(a.out).write_text(json.dumps(result))
    return 0


def _run_load(endpoint: str, *args: str, stdin=None) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "actprobe.sidecar.bench", "_load", "--connect", endpoint, *args]
    return subprocess.Popen(cmd, stdin=stdin, stdout=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))


def _status(endpoint: str) -> dict:
    from .status import fetch_status

    s = _session(endpoint)
    try:
        docs = fetch_status(s, PREFIX, timeout=3.0)
    finally:
        s.close()
    return docs[0] if docs else {}


# ---- throughput -----------------------------------------------------------------------------------

def bench_throughput(argv: list[str]) -> list[dict]:
    ap = argparse.ArgumentParser(prog="actprobe bench throughput")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--robots", type=int, default=100)
    ap.add_argument("--rate", default="50000,auto",
                    help="open-loop offered rates in chunks/s, comma-separated; 'auto' = 0.8 x the measured "
                         "saturation rate (default: the 50,000 target, then auto)")
    ap.add_argument("--window", type=int, default=2, help="saturation run: chunks in flight per episode")
    ap.add_argument("--steps", type=int, default=200, help="chunks per episode before it ends and a new one opens")
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each run")
    ap.add_argument("--ref-seconds", type=float, default=5.0)
    ap.add_argument("--drain", type=float, default=60.0)
    ap.add_argument("--log-dir", help="let the sidecar write MCAP logs here (default: no logs)")
    _common_args(ap)
    a = ap.parse_args(argv)
    tmp: list = []
    model = _model(a, tmp)
    endpoint = _free_endpoint()
    extra = ["--log-dir", a.log_dir] if a.log_dir else []
    server = Server(model, endpoint, *extra)
    runs: list[tuple[str, dict, float]] = []
    shape = ["--horizon", str(a.horizon), "--dim", str(a.dim)]
    common = ["--episodes", str(a.episodes), "--robots", str(a.robots), "--steps", str(a.steps),
              "--seconds", str(a.seconds), "--drain", str(a.drain), *shape]

    def load(out: str, *args: str) -> tuple[dict, float]:
        cpu0, t0 = _cpu_seconds(server.pid), time.perf_counter()
        _run_load(endpoint, *args, "--out", out).wait()
        return json.loads(Path(out).read_text()), (_cpu_seconds(server.pid) - cpu0) / (time.perf_counter() - t0)

    try:
        with tempfile.TemporaryDirectory() as d:
            p = _run_load(endpoint, "--mode", "sink", "--seconds", str(a.ref_seconds), "--out", f"{d}/ref.json", *shape)
            p.wait()
            ref = json.loads(Path(f"{d}/ref.json").read_text())
            sat, sat_cpu = load(f"{d}/sat.json", "--mode", "closed", "--window", str(a.window), *common)
            runs.append(("saturation", sat, sat_cpu))
            for j, r in enumerate(x.strip() for x in a.rate.split(",") if x.strip()):
                rate = 0.8 * sat["chunks_per_s"] if r == "auto" else float(r)
                res, cpu = load(f"{d}/open{j}.json", "--mode", "open", "--rate", str(rate), *common)
                runs.append((r, res, cpu))
        status = _status(endpoint)
    finally:
        server.close()
        for t in tmp:
            t.cleanup()
    ref_rate = ref["received"] / ref["recv_seconds"] if ref["recv_seconds"] else float("nan")
    ref_params = {"reference": "bare Zenoh one-way delivery rate of the same payload, load process -> sidecar process",
                  "reference_sent": ref["sent"], "reference_received": ref["received"],
                  "reference_payload_bytes": ref["payload_bytes"]}
    figs = []
    for label, run, cpu in runs:
        unanswered = run["sent"] - run["answered"]
        params = {"episodes": a.episodes, "robots": a.robots, "H": a.horizon, "D": a.dim, "seconds": round(run["seconds"], 2),
                  "sent": run["sent"], "answered": run["answered"], "unanswered": unanswered, "errors": run["errors"],
                  "first_errors": run["first_errors"], "latency_ms": run["latency_ms"], "mcap_log": bool(a.log_dir),
                  "sidecar_cpu_cores": round(cpu, 3), "load_cpu_cores": round(run.get("cpu_cores", float("nan")), 3),
                  "machine_load_avg": os.getloadavg()[0], **ref_params}
        if label == "saturation":
            params.update(mode=f"closed loop, {a.window} chunks in flight per episode", window=a.window,
                          sidecar_processing_ms=status.get("latency_ms"), sidecar_batch_size=status.get("batch_size"))
            figs.append(figure("throughput_saturation", run["chunks_per_s"], "chunks/s", ref_rate, params))
            continue
        tag = "target" if label != "auto" else "auto"
        params.update(mode="open loop", rate_offered=run["rate_offered"], sent_per_s=run["sent_per_s"])
        figs.append(figure(f"throughput_open_{tag}", run["chunks_per_s"], "chunks/s", ref_rate, params))
        for q in ("p50", "p99"):
            figs.append(figure(f"throughput_open_{tag}_latency_{q}", run["latency_ms"][q], "ms", 10.0,
                               {"reference": "the p99 target (10 ms)", "rate_offered": run["rate_offered"],
                                "episodes": a.episodes}))
        if unanswered or run["errors"]:
            print(f"NOT every chunk answered at {label}: {unanswered} unanswered, {run['errors']} errors "
                  f"{run['first_errors']}", file=sys.stderr)
    return figs


# ---- memory ---------------------------------------------------------------------------------------

def bench_memory(argv: list[str]) -> list[dict]:
    ap = argparse.ArgumentParser(prog="actprobe bench memory")
    ap.add_argument("--episodes", type=int, default=100_000)
    ap.add_argument("--robots", type=int, default=1000)
    _common_args(ap)
    a = ap.parse_args(argv)
    import subprocess as sp

    tmp: list = []
    model = _model(a, tmp)
    endpoint = _free_endpoint()
    server = Server(model, endpoint, "--max-episodes", str(a.episodes + 1000))
    shape = ["--horizon", str(a.horizon), "--dim", str(a.dim)]
    try:
        with tempfile.TemporaryDirectory() as d:
            # warm-up: one episode scored and closed, so every lazy initialisation has happened
            p = _run_load(endpoint, "--mode", "open-only", "--episodes", "1", "--out", f"{d}/w.json", *shape, stdin=sp.PIPE)
            p.stdout.readline()
            p.communicate("\n", timeout=30)
            time.sleep(1.0)
            rss0 = _rss_bytes(server.pid)
            table0 = _status(endpoint).get("table_bytes")
            p = _run_load(endpoint, "--mode", "open-only", "--episodes", str(a.episodes), "--robots", str(a.robots),
                          "--out", f"{d}/m.json", *shape, stdin=sp.PIPE)
            line = p.stdout.readline()
            res = json.loads(Path(f"{d}/m.json").read_text()) if "opened" in line else {}
            time.sleep(1.0)
            rss1 = _rss_bytes(server.pid)
            status = _status(endpoint)
            p.communicate("\n", timeout=60)
    finally:
        server.close()
        for t in tmp:
            t.cleanup()
    mb = 2**20
    params = {"episodes": a.episodes, "H": a.horizon, "D": a.dim, "open_episodes": status.get("open_episodes"),
              "opened": res.get("opened"), "errors": res.get("errors"), "first_errors": res.get("first_errors"),
              "open_seconds": res.get("seconds"), "bytes_per_episode": (rss1 - rss0) / max(a.episodes, 1),
              "table_bytes": status.get("table_bytes"), "table_bytes_empty": table0,
              "reference": "VmRSS of the same sidecar process with no open episode"}
    return [figure("memory_rss", rss1 / mb, "MB", rss0 / mb, params)]


# ---- offline --------------------------------------------------------------------------------------

def write_log(folder: str | Path, episodes: int, steps: int, horizon: int = 16, dim: int = 7, seed: int = 0) -> int:
    """A sidecar-style MCAP log of synthetic episodes (chunk, features, score and episode records)."""
    from ..logs.writer import McapLog
    from .synthetic import TASKS, random_walk_episode

    rng = np.random.default_rng(seed)
    bank = [random_walk_episode(rng, steps, horizon, dim, fail=bool(i % 2)) for i in range(16)]
    tasks = list(TASKS.values())
    n = 0
    with McapLog(folder, max_bytes=1 << 40, max_seconds=1e9, flush_seconds=1e9) as log:
        for e in range(episodes):
            robot, name = f"robot-{e % 50}", f"ep-{e}"
            chunks = bank[e % len(bank)]
            t = time.time_ns()
            log.episode_start(robot, name, tasks[e % len(tasks)], False, None, 8, {}, t)
            for k, c in enumerate(chunks):
                log.chunk(robot, name, k, c, 8, t + k, False)
                log.features(robot, name, k, 0.0, 0.0, k / 100)
                log.score(robot, name, k, 0.5, 0.5, False, 0.5, t + k, "ok")
                n += 1
            log.episode_end(robot, name, "failure" if e % 2 else "success", len(chunks), 0.5, False, None, "end", {},
                            tasks[e % len(tasks)])
    return n


def score_log(model: str, folder: str | Path) -> tuple[int, dict]:
    """Score every episode of a log folder offline: (chunks, seconds per stage)."""
    from ..models.artifact import load_probe
    from ..models.loaders import load_mcap_dataset

    probe, embedder = load_probe(model)
    t0 = time.perf_counter()
    ds = load_mcap_dataset(folder)
    t1 = time.perf_counter()
    feats = [e.features(probe.features, probe.default_timeout) for e in ds.episodes]
    t2 = time.perf_counter()
    cache: dict = {}
    for e in ds.episodes:
        if e.task not in cache:
            cache[e.task] = embedder.embed(e.task)
    emb = np.stack([cache[e.task] for e in ds.episodes])
    scores = probe.score(feats, emb)
    t3 = time.perf_counter()
    n = sum(len(s) for s in scores)
    return n, {"load": t1 - t0, "features": t2 - t1, "score": t3 - t2, "total": t3 - t0}


def bench_offline(argv: list[str]) -> list[dict]:
    ap = argparse.ArgumentParser(prog="actprobe bench offline")
    ap.add_argument("--episodes", type=int, default=2000)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=3, help="runs of each measurement (the median is reported)")
    ap.add_argument("--protocol", default=str(DEFAULT_PROTOCOL_DATA), help="π0+LIBERO data folder")
    ap.add_argument("--no-protocol", action="store_true", help="skip the π0+LIBERO protocol wall time")
    ap.add_argument("--workers", type=int, default=2)
    _common_args(ap)
    a = ap.parse_args(argv)
    from ..logs.reader import iter_records
    from ..logs.schema import TOPIC_CHUNK

    tmp: list = []
    model = _model(a, tmp)
    figs = []
    try:
        with tempfile.TemporaryDirectory() as d:
            t = time.perf_counter()
            n = write_log(d, a.episodes, a.steps, a.horizon, a.dim)
            write_s = time.perf_counter() - t
            files = sorted(Path(d).glob("*.mcap"))
            size = sum(f.stat().st_size for f in files)
            reads, totals, stages = [], [], []
            for _ in range(a.repeat):  # alternate reference and measurement
                t = time.perf_counter()
                m = sum(1 for f in files for _ in iter_records(f, topics=(TOPIC_CHUNK,)))
                reads.append(time.perf_counter() - t)
                scored, st = score_log(model, d)
                totals.append(st["total"])
                stages.append(st)
            assert m == n and scored == n, (m, scored, n)
        med = stages[int(np.argsort(totals)[len(totals) // 2])]
        params = {"episodes": a.episodes, "steps": a.steps, "chunks": n, "H": a.horizon, "D": a.dim,
                  "log_bytes": size, "log_write_s": write_s, "seconds_by_stage": med,
                  "reference": "reading the same log's chunk records only (actprobe.sidecar.log_reader)"}
        figs.append(figure("offline_scoring", n / float(np.median(totals)), "chunks/s", n / float(np.median(reads)), params))
        if not a.no_protocol and Path(a.protocol).exists():
            from ..models.bench import run_benchmark
            from ..models.train import TrainConfig

            t = time.perf_counter()
            res = run_benchmark(a.protocol, (0, 1, 2), ("seen", "unseen"), ("actprobe", "stac_single"), TrainConfig(),
                                name="pi0_libero", workers=a.workers, progress=False)
            wall = time.perf_counter() - t
            serial = sum(j["seconds"] for j in res["jobs"])
            q25 = {p: {m: r["q25_auc"]["mean"] for m, r in ms.items()} for p, ms in res["results"].items()}
            figs.append(figure("pi0_libero_protocol_wall", wall, "s", serial,
                               {"jobs": len(res["jobs"]), "workers": a.workers, "methods": ["actprobe", "stac_single"],
                                "q25_auc": q25, "reference": "sum of the jobs' own times (one core, serial)",
                                "target": "a few minutes on 2 cores"}))
    finally:
        for t in tmp:
            t.cleanup()
    return figs


BENCHMARKS = {"latency": bench_latency, "throughput": bench_throughput, "memory": bench_memory,
              "offline": bench_offline}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv:
        print("usage: actprobe bench latency|throughput|memory|offline [--json OUT] ...", file=sys.stderr)
        return 2
    name, rest = argv[0], argv[1:]
    if name == "_server":
        return run_server(rest)
    if name == "_load":
        return run_load(rest)
    if name not in BENCHMARKS:
        print(f"unknown benchmark {name!r}; expected one of {', '.join(BENCHMARKS)}", file=sys.stderr)
        return 2
    out = None
    if "--json" in rest:
        out = rest[rest.index("--json") + 1]
    figs = BENCHMARKS[name](rest)
    _print_figures(figs)
    _write_json(figs, out)
    bad = [f for f in figs if f["name"].startswith("throughput") and (f["params"].get("unanswered") or f["params"].get("errors"))]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
