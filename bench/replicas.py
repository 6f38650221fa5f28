"""``actprobe bench throughput --replicas N``: one replica against N replicas, same run, same load.

The raw closed-loop load of ``bench/load.py`` (``--episodes`` episodes over ``--robots`` robots,
``--window`` chunks in flight each) runs against one ``actprobe serve`` replica, then again once
N - 1 more replicas have taken their share of the shards (rendezvous hashing,
``sidecar/shards.py``). Both runs have the topology of ``serve --workers N``: the load and the
replicas connect to one Zenoh router process (``sidecar/router.py``), so the runs differ only in
the number of replicas (the raw load does not resend, so it must not depend on peers finding
each other by gossip). Reported: sustained chunks/s of N replicas against
one (the reference, measured first in the same run), the latency p50 / p99, and each replica's
CPU seconds per chunk it scored (CPU from /proc, chunks from its status document), so that the
scaling can be read apart from the machine: on a machine with fewer free cores than replicas
the total cannot grow, while the CPU per chunk shows what each replica costs.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ..sidecar.launcher import SidecarProcess, free_endpoint
from .common import add_common_args, cpu_seconds, figure, model_label, model_to_serve, positive_float, positive_int
from .failover import replica_shards, wait_split
from .load import start_load


def run(argv: list[str]) -> list[dict]:
    ap = argparse.ArgumentParser(prog="actprobe bench throughput --replicas N")
    ap.add_argument("--replicas", type=positive_int, default=2, help="replicas of the second run (the first has one)")
    ap.add_argument("--episodes", type=positive_int, default=1000)
    ap.add_argument("--robots", type=positive_int, default=100)
    ap.add_argument("--window", type=positive_int, default=2, help="chunks in flight per episode")
    ap.add_argument("--steps", type=positive_int, default=200)
    ap.add_argument("--seconds", type=positive_float, default=10.0)
    ap.add_argument("--drain", type=positive_float, default=60.0)
    add_common_args(ap)
    a = ap.parse_args(argv)
    if a.replicas < 2:
        ap.error("--replicas must be at least 2 (it is compared with one replica)")
    tmp: list = []
    model = model_to_serve(a, tmp)
    ids = [f"replica-{i}" for i in range(a.replicas)]
    endpoint = free_endpoint()
    router = subprocess.Popen([sys.executable, "-m", "actprobe.sidecar.router", "--listen", endpoint],
                              stdout=subprocess.DEVNULL)
    procs = [SidecarProcess(model, sidecar_id=ids[0], extra=["--connect", endpoint]).start()]
    load_args = ["--mode", "closed", "--episodes", str(a.episodes), "--robots", str(a.robots), "--window", str(a.window),
                 "--steps", str(a.steps), "--seconds", str(a.seconds), "--drain", str(a.drain),
                 "--horizon", str(a.horizon), "--dim", str(a.dim)]
    runs = []
    try:
        with tempfile.TemporaryDirectory() as d:
            runs.append(_measure(endpoint, procs, ids[:1], load_args, f"{d}/one.json"))
            procs += [SidecarProcess(model, sidecar_id=rid, extra=["--connect", endpoint]).start() for rid in ids[1:]]
            wait_split(endpoint, ids)
            runs.append(_measure(endpoint, procs, ids, load_args, f"{d}/many.json"))
    finally:
        for p in procs:
            p.stop()
        router.terminate()
        router.wait(10)
        for t in tmp:
            t.cleanup()
    one, many = runs
    figs = []
    for label, r in (("1", one), (str(a.replicas), many)):
        params = {"replicas": int(label), "model": model_label(a), "episodes": a.episodes, "robots": a.robots,
                  "window": a.window, "H": a.horizon,
                  "D": a.dim, "seconds": round(r["load"]["seconds"], 2), "sent": r["load"]["sent"],
                  "answered": r["load"]["answered"], "unanswered": r["load"]["sent"] - r["load"]["answered"],
                  "errors": r["load"]["errors"], "first_errors": r["load"]["first_errors"],
                  "latency_ms": r["load"]["latency_ms"], "per_replica": r["per_replica"],
                  "machine_cpus": os.cpu_count(), "machine_load_avg": os.getloadavg()[0],
                  "reference": "one replica, same load, same run"}
        figs.append(figure(f"throughput_replicas_{label}", r["load"]["chunks_per_s"], "chunks/s",
                           one["load"]["chunks_per_s"], params))
    for rid, rep in many["per_replica"].items():
        figs.append(figure(f"throughput_replicas_{a.replicas}_cpu_per_chunk_{rid}", rep["cpu_us_per_chunk"], "us",
                           one["per_replica"][ids[0]]["cpu_us_per_chunk"],
                           {"reference": "CPU per chunk of the single replica, same run", **rep}))
    return figs


def _measure(endpoint: str, procs: list[SidecarProcess], ids: list[str], load_args: list[str], out: str) -> dict:
    """One closed-loop load run; each replica's CPU seconds and chunks scored over it."""
    before = {rid: (cpu_seconds(p.pid), _chunks(endpoint, rid)) for rid, p in zip(ids, procs)}
    start_load(endpoint, *load_args, "--out", out).wait()
    per = {}
    for rid, p in zip(ids, procs):
        if p.poll() is not None:
            raise RuntimeError(f"replica {rid} exited with code {p.returncode} during the load: {p.stderr_text()[-2000:]}")
    shards = replica_shards(endpoint, ids)
    for rid, p in zip(ids, procs):
        cpu = cpu_seconds(p.pid) - before[rid][0]
        chunks = _chunks(endpoint, rid) - before[rid][1]
        per[rid] = {"cpu_seconds": round(cpu, 3), "chunks": chunks, "shards": len(shards.get(rid, [])),
                    "cpu_us_per_chunk": cpu / chunks * 1e6 if chunks else float("nan")}
    return {"load": json.loads(Path(out).read_text()), "per_replica": per}


def _chunks(endpoint: str, rid: str, timeout: float = 10.0) -> int:
    """Chunks scored so far by replica ``rid`` (its status document), asked until it answers (a
    fresh session may ask before the router has told it where the queryable is)."""
    from ..clients import protocol as proto
    from .common import peer_session

    s = peer_session(endpoint)
    end = time.monotonic() + timeout
    try:
        while time.monotonic() < end:
            for reply in s.get(proto.status_key(proto.DEFAULT_PREFIX, rid), timeout=2.0):
                if reply.ok is not None:
                    return int(json.loads(reply.ok.payload.to_bytes())["chunks"])
            time.sleep(0.1)
    finally:
        s.close()
    raise RuntimeError(f"replica {rid} did not answer its status within {timeout} s")
