"""``actprobe bench latency``: one robot, ``--chunks`` (10,000) chunks of H x D (16 x 7), each sent
with ``Episode.score`` (the thin client's blocking call: encode, put, wait for the score) to a
sidecar in another process over loopback; p50 / p99 / max.

Reference, same run: a bare Zenoh echo of the same payload between the same two processes (the
server process echoes ``bench/echo/ping`` to ``bench/echo/pong`` from a subscriber callback; this
process waits on a callback-set event, as the client does). Probe and echo alternate in blocks
of ``--block`` so load changes on the machine hit both.
"""

from __future__ import annotations

import argparse
import threading
import time

import numpy as np

from .common import (BenchmarkError, ECHO_PING, ECHO_PONG, add_common_args, chunk_payload, figure, model_label,
                     model_to_serve, non_negative_int, percentiles, positive_int, server_flags)
from .server import BenchServer


def run(argv: list[str]) -> list[dict]:
    ap = argparse.ArgumentParser(prog="actprobe bench latency")
    ap.add_argument("--chunks", type=positive_int, default=10_000)
    ap.add_argument("--steps", type=positive_int, default=200, help="chunks per episode (a new episode follows)")
    ap.add_argument("--block", type=positive_int, default=250, help="probe and echo alternate in blocks of this many")
    ap.add_argument("--warmup", type=non_negative_int, default=200)
    add_common_args(ap)
    a = ap.parse_args(argv)
    import zenoh

    from ..clients import ProbeClient
    from ..models.progress import progress_bar
    from .synthetic import random_walk_episode

    tmp: list = []
    model = model_to_serve(a, tmp)
    server = BenchServer(model, *server_flags(a))
    rng = np.random.default_rng(0)
    bank = [random_walk_episode(rng, a.steps, a.horizon, a.dim, fail=bool(i % 2)) for i in range(8)]
    payload = chunk_payload(bank[0][5], 5, None)
    probe_s: list[float] = []
    put_to_cb_s: list[float] = []
    echo_s: list[float] = []
    try:
        with ProbeClient(server.endpoint, reply_timeout=10, compiled=a.compiled) as client:
            if not client.wait_for_sidecar(15):
                raise BenchmarkError("the client saw no sidecar")
            got = threading.Event()
            sub = client.session.declare_subscriber(ECHO_PONG, lambda s: got.set())
            enc = zenoh.Encoding("application/msgpack")
            block = zenoh.CongestionControl.DROP  # as the client's chunks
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
                        raise BenchmarkError("an echo was lost")
                    t1 = perf()
                    if out is not None:
                        out.append(t1 - t0)

            probe_block(a.warmup, None)
            echo_block(a.warmup, None)
            done = 0
            with progress_bar(total=a.chunks, desc="bench latency", unit="chunk", quiet=a.quiet) as bar:
                while done < a.chunks:
                    n = min(a.block, a.chunks - done)
                    probe_block(n, probe_s)
                    echo_block(n, echo_s)
                    done += n
                    bar.update(n)  # between blocks: never inside a measured one
            if state["ep"] is not None:
                state["ep"].end("success")
            status = client.status()
            sub.undeclare()
    finally:
        server.close()
        for t in tmp:
            t.cleanup()
    p, e = percentiles(np.asarray(probe_s) * 1e3), percentiles(np.asarray(echo_s) * 1e3)
    cb = percentiles(np.asarray(put_to_cb_s) * 1e3)
    sidecar = status[0]["latency_ms"] if status else {}
    params = {"chunks": a.chunks, "H": a.horizon, "D": a.dim, "payload_bytes": len(payload), "robots": 1,
              "transport": "tcp loopback, two processes", "model": model_label(a), "compiled": a.compiled,
              "put_to_callback_ms": cb, "sidecar_processing_ms": sidecar,
              "measured": "Episode.score() wall time (encode, put, wait for the score)",
              "reference": "bare Zenoh echo of the same payload between the same two processes"}
    return [figure(f"latency_{q}", p[q], "ms", e[q], params) for q in ("p50", "p99", "max")]
