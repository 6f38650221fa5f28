"""``actprobe bench isolation``: a well-behaved robot's latency alone, and while another robot
floods the same sidecar (DESIGN §9: p99 <= 3 x its unloaded p99).

The calm robot sends closed loop with ``Episode.score`` from this process (as ``bench latency``
does); the flooding robot is the load generator in its own process (``bench/load.py --mode
flood``): ``--flood-count`` (100,000) step-0 chunks of new episodes as fast as it can put them,
then new task texts at ``--task-rate`` per second (each one an embedding for the sidecar).
The reference of each flood figure is the calm robot's own p99 alone, measured in the same run.
It serves the shipped default model, as every benchmark does (``--model`` for another): its sentence
embedder is what makes a new task text cost something.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from .common import server_flags, BenchmarkError, add_common_args, figure, model_label, model_to_serve, percentiles, sidecar_status
from .load import start_load
from .server import BenchServer


def run(argv: list[str]) -> list[dict]:
    ap = argparse.ArgumentParser(prog="actprobe bench isolation")
    ap.add_argument("--chunks", type=int, default=3000, help="calm robot: chunks measured alone")
    ap.add_argument("--flood-count", type=int, default=100_000, help="step-0 chunks the flooding robot puts")
    ap.add_argument("--tasks", type=int, default=300, help="new task texts the flooding robot sends")
    ap.add_argument("--task-rate", type=float, default=50.0, help="new task texts per second")
    ap.add_argument("--steps", type=int, default=200, help="calm robot: chunks per episode")
    add_common_args(ap)
    a = ap.parse_args(argv)
    from ..clients import ProbeClient
    from .synthetic import random_walk_episode

    tmp: list = []
    model = model_to_serve(a, tmp)
    server = BenchServer(model, *server_flags(a))
    chunks = random_walk_episode(np.random.default_rng(0), a.steps, a.horizon, a.dim)
    phases: dict[str, dict] = {}
    try:
        with ProbeClient(server.endpoint, reply_timeout=30) as client:
            if not client.wait_for_sidecar(15):
                raise BenchmarkError("the client saw no sidecar")
            state = {"ep": None, "k": 0, "n": 0}

            def calm_chunk() -> float:
                if state["ep"] is None or state["k"] >= a.steps:
                    if state["ep"] is not None:
                        state["ep"].end("success")
                    state["n"] += 1
                    state["ep"] = client.episode("calm-robot", f"calm-{state['n']}", task="pick up the red block", stride=8)
                    state["k"] = 0
                t0 = time.perf_counter()
                state["ep"].score(chunks[state["k"]])
                state["k"] += 1
                return time.perf_counter() - t0

            for _ in range(200):  # warm-up (the task's embedding, the first episodes)
                calm_chunk()
            phases["alone"] = {"latency_s": [calm_chunk() for _ in range(a.chunks)]}
            floods = {
                "step0": ["--flood", "step0", "--count", str(a.flood_count)],
                "tasks": ["--flood", "tasks", "--count", str(a.tasks), "--rate", str(a.task_rate)],
            }
            for name, args in floods.items():
                with tempfile.TemporaryDirectory() as d:
                    out = Path(d) / "flood.json"
                    load = start_load(server.endpoint, "--mode", "flood", *args, "--out", str(out))
                    lat = []
                    while load.poll() is None:
                        lat.append(calm_chunk())
                    if load.returncode != 0 or not out.exists():
                        raise BenchmarkError(f"the flood process failed (exit {load.returncode})")
                    phases[name] = {"latency_s": lat, "flood": json.loads(out.read_text())}
            status = sidecar_status(server.endpoint)
    finally:
        server.close()
        for t in tmp:
            t.cleanup()
    alone = percentiles(np.asarray(phases["alone"]["latency_s"]) * 1e3, (50, 99))
    params = {"model": model_label(a), "H": a.horizon, "D": a.dim, "target_ratio": 3.0,
              "sidecar": {k: status.get(k) for k in ("errors", "quota_drops", "episodes_opened", "task_embeddings_cached",
                                                     "task_embeddings_evicted")}}
    figs = [figure("isolation alone p50", alone["p50"], "ms", float("nan"), {**params, "chunks": a.chunks}),
            figure("isolation alone p99", alone["p99"], "ms", float("nan"), {**params, "chunks": a.chunks})]
    for name in ("step0", "tasks"):
        ph = phases[name]
        q = percentiles(np.asarray(ph["latency_s"]) * 1e3, (50, 99))
        extra = {**params, "calm_chunks": len(ph["latency_s"]), "flood": ph["flood"]}
        figs.append(figure(f"isolation {name} flood p50", q["p50"], "ms", alone["p50"], extra))
        figs.append(figure(f"isolation {name} flood p99", q["p99"], "ms", alone["p99"], extra))
    return figs
