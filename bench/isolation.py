"""``actprobe bench isolation``: a well-behaved robot's latency alone, and while another robot
floods the same sidecar (DESIGN §9: p99 <= 3 x its unloaded p99).

The calm robot sends closed loop with ``Episode.score`` from this process (as ``bench latency``
does); the flooding robot is the load generator in its own process (``bench/load.py --mode
flood``): ``--flood-count`` (100,000) step-0 chunks of new episodes as fast as it can put them,
then new task texts at ``--task-rate`` per second (each one an embedding for the sidecar), then
``--costly`` messages at ``--costly-rate`` per second, each as costly to decode as the sidecar's
object limit allows (what fair service must weigh by size, not count), then ``--horizons``
valid chunks at ``--horizon-rate`` per second whose horizon changes at every step (each one
scored by the Python path, at 12 to 20 times a common chunk's cost: what the rate must weigh by cost).
The reference of each flood figure is the calm robot's own p99 alone, measured in the same run.
It serves the shipped default model, as every benchmark does (``--model`` for another): its sentence
embedder is what makes a new task text cost something.

Beside every calm chunk the calm process also times one bare Zenoh echo of the same payload
through the sidecar's process (``bench/server.py`` echoes it from a subscriber callback, as in
``bench latency``): the echo's p99 alone and during each flood say how much of a slow-down is the
machine and the transport under the flood (2 shared cores: the flooding process alone takes one),
not the sidecar's serving path.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from .common import (BenchmarkError, ECHO_PING, ECHO_PONG, add_common_args, chunk_payload, figure, model_label,
                     model_to_serve, percentiles, positive_float, positive_int, server_flags, sidecar_status)
from .load import start_load
from .server import BenchServer


def run(argv: list[str]) -> list[dict]:
    ap = argparse.ArgumentParser(prog="actprobe bench isolation")
    ap.add_argument("--chunks", type=positive_int, default=3000, help="calm robot: chunks measured alone")
    ap.add_argument("--flood-count", type=positive_int, default=100_000, help="step-0 chunks the flooding robot puts")
    ap.add_argument("--tasks", type=positive_int, default=300, help="new task texts the flooding robot sends")
    ap.add_argument("--task-rate", type=positive_float, default=50.0, help="new task texts per second")
    ap.add_argument("--costly", type=positive_int, default=20_000, help="costly messages the flooding robot sends")
    ap.add_argument("--costly-rate", type=positive_float, default=2000.0,
                    help="costly messages per second (the robot's rate limit is 5,000/s)")
    ap.add_argument("--horizons", type=positive_int, default=20_000,
                    help="chunks of a new horizon at every step the flooding robot sends")
    ap.add_argument("--horizon-rate", dest="horizon_rate", type=positive_float, default=3000.0,
                    help="chunks of a new horizon per second (within the robot's 5,000 messages/s)")
    ap.add_argument("--steps", type=positive_int, default=200, help="calm robot: chunks per episode")
    add_common_args(ap)
    a = ap.parse_args(argv)
    import zenoh

    from ..clients import ProbeClient
    from .synthetic import random_walk_episode

    tmp: list = []
    model = model_to_serve(a, tmp)
    server = BenchServer(model, *server_flags(a))
    chunks = random_walk_episode(np.random.default_rng(0), a.steps, a.horizon, a.dim)
    phases: dict[str, dict] = {}
    try:
        with ProbeClient(server.endpoint, reply_timeout=30, compiled=a.compiled) as client:
            if not client.wait_for_sidecar(15):
                raise BenchmarkError("the client saw no sidecar")
            state = {"ep": None, "k": 0, "n": 0}
            got = threading.Event()
            pong = client.session.declare_subscriber(ECHO_PONG, lambda _s: got.set())
            ping, payload = zenoh.KeyExpr(ECHO_PING), chunk_payload(chunks[5], 5, None)
            enc, block = zenoh.Encoding("application/msgpack"), zenoh.CongestionControl.DROP  # as the client's chunks
            echo_s: list[float] = []

            def echo() -> None:
                got.clear()
                t0 = time.perf_counter()
                client.session.put(ping, payload, encoding=enc, congestion_control=block)
                if not got.wait(30):
                    raise BenchmarkError("an echo was lost")
                echo_s.append(time.perf_counter() - t0)

            def calm_chunk() -> float:
                if state["ep"] is None or state["k"] >= a.steps:
                    if state["ep"] is not None:
                        state["ep"].end("success")
                    state["n"] += 1
                    state["ep"] = client.episode("calm-robot", f"calm-{state['n']}", task="pick up the red block", stride=8)
                    state["k"] = 0
                t0 = time.perf_counter()
                state["ep"].score(chunks[state["k"]])
                dt = time.perf_counter() - t0
                state["k"] += 1
                echo()  # the transport's own figure, under the same load, right after
                return dt

            for _ in range(200):  # warm-up (the task's embedding, the first episodes)
                calm_chunk()
            echo_s.clear()
            phases["alone"] = {"latency_s": [calm_chunk() for _ in range(a.chunks)], "echo_s": echo_s}
            floods = {
                "step0": ["--flood", "step0", "--count", str(a.flood_count)],
                "tasks": ["--flood", "tasks", "--count", str(a.tasks), "--rate", str(a.task_rate)],
                "costly": ["--flood", "costly", "--count", str(a.costly), "--rate", str(a.costly_rate)],
                "horizons": ["--flood", "horizons", "--count", str(a.horizons), "--rate", str(a.horizon_rate)],
            }
            for name, args in floods.items():
                with tempfile.TemporaryDirectory() as d:
                    out = Path(d) / "flood.json"
                    load = start_load(server.endpoint, "--mode", "flood", *args, "--out", str(out))
                    lat, echo_s = [], []
                    while load.poll() is None:
                        lat.append(calm_chunk())
                    if load.returncode != 0 or not out.exists():
                        raise BenchmarkError(f"the flood process failed (exit {load.returncode})")
                    phases[name] = {"latency_s": lat, "echo_s": echo_s, "flood": json.loads(out.read_text())}
            status = sidecar_status(server.endpoint)
            pong.undeclare()
    finally:
        server.close()
        for t in tmp:
            t.cleanup()
    alone = percentiles(np.asarray(phases["alone"]["latency_s"]) * 1e3, (50, 99))
    echo_alone = percentiles(np.asarray(phases["alone"]["echo_s"]) * 1e3, (50, 99))
    params = {"model": model_label(a), "H": a.horizon, "D": a.dim, "target_ratio": 3.0,
              "sidecar": {k: status.get(k) for k in ("errors", "quota_drops", "episodes_opened", "task_embeddings_cached",
                                                     "task_embeddings_evicted", "backlog_bytes")}}
    figs = [figure("isolation alone p50", alone["p50"], "ms", float("nan"), {**params, "chunks": a.chunks}),
            figure("isolation alone p99", alone["p99"], "ms", float("nan"), {**params, "chunks": a.chunks}),
            figure("isolation alone echo p99", echo_alone["p99"], "ms", float("nan"),
                   {**params, "measured": "bare Zenoh echo beside each calm chunk"})]
    for name in floods:
        ph = phases[name]
        q = percentiles(np.asarray(ph["latency_s"]) * 1e3, (50, 99))
        extra = {**params, "calm_chunks": len(ph["latency_s"]), "flood": ph["flood"]}
        figs.append(figure(f"isolation {name} flood p50", q["p50"], "ms", alone["p50"], extra))
        figs.append(figure(f"isolation {name} flood p99", q["p99"], "ms", alone["p99"], extra))
        e = percentiles(np.asarray(ph["echo_s"]) * 1e3, (50, 99))
        figs.append(figure(f"isolation {name} flood echo p99", e["p99"], "ms", echo_alone["p99"],
                           {**extra, "measured": "bare Zenoh echo beside each calm chunk, during the flood"}))
    return figs
