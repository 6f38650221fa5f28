"""Load run: N concurrent episodes from one load process against a sidecar, every chunk counted.

    python -m actprobe.sidecar.loadgen --episodes 1000 --seconds 30            # starts its own sidecar
    python -m actprobe.sidecar.loadgen --connect tcp/127.0.0.1:7447 ...        # an already running one

Each episode is closed-loop with a window of ``--window`` chunks in flight: a chunk is sent when
an earlier one of the same episode is answered. Episodes that reach their last chunk end
("success") and a new episode takes their place, so the number of concurrent episodes stays N.
At the end every sent chunk must have been answered (it waits up to ``--drain`` s), with no
error. Prints chunks/s and the client-side latency (send -> score received) percentiles, plus
the sidecar's own processing-latency percentiles from its status document; ``--json`` writes
them to a file. Needs only the thin client (and the server extras when it starts the sidecar).
"""

from __future__ import annotations

import argparse
import json
import queue
import subprocess
import sys
import tempfile
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", help="endpoint of a running sidecar (default: start one)")
    ap.add_argument("--model", help="model for the sidecar this script starts (default: train a tiny synthetic one)")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--window", type=int, default=2, help="chunks in flight per episode")
    ap.add_argument("--steps", type=int, default=200, help="chunks per episode before it ends and a new one opens")
    ap.add_argument("--robots", type=int, default=100)
    ap.add_argument("--horizon", type=int, default=16)
    ap.add_argument("--dim", type=int, default=7)
    ap.add_argument("--drain", type=float, default=30.0)
    ap.add_argument("--log-dir", help="sidecar MCAP log folder (for the sidecar this script starts)")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)

    from ..clients import ProbeClient

    sys.setswitchinterval(0.0002)  # let Zenoh's reply callbacks in between the sending loop
    from .synthetic import TASKS, random_walk_episode

    proc = None
    tmp = None
    endpoint = args.connect
    if endpoint is None:
        import socket

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        endpoint = f"tcp/127.0.0.1:{port}"
        model = args.model
        if model is None:
            from .synthetic import train_tiny_model

            tmp = tempfile.TemporaryDirectory()
            model = train_tiny_model(f"{tmp.name}/tiny")
        cmd = [sys.executable, "-m", "actprobe.cli", "serve", "--model", str(model), "--listen", endpoint,
               "--idle-timeout", "600"]
        if args.log_dir:
            cmd += ["--log-dir", args.log_dir]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
        print(proc.stdout.readline().strip(), flush=True)

    rng = np.random.default_rng(0)
    pool = [random_walk_episode(rng, args.steps, args.horizon, args.dim, fail=bool(i % 2)) for i in range(32)]
    tasks = list(TASKS.values())
    ready: queue.SimpleQueue = queue.SimpleQueue()
    lat: list[float] = []
    errors: list[str] = []
    counters = {"sent": 0, "answered": 0, "episodes": 0}

    client = ProbeClient(endpoint, reply_timeout=args.drain)
    try:
        if not client.wait_for_sidecar(15):
            print("no sidecar", file=sys.stderr)
            return 2
        slots = []

        def open_episode(i: int):
            counters["episodes"] += 1
            ep = client.episode(f"load-{i % args.robots}", f"e{i}-{counters['episodes']}", task=tasks[i % len(tasks)], stride=8)
            return {"ep": ep, "chunks": pool[counters["episodes"] % len(pool)], "next": 0, "inflight": 0}

        def on_done(i, fut):
            ready.put((i, fut))

        def send(i: int) -> None:
            s = slots[i]
            fut = s["ep"].send(s["chunks"][s["next"]])
            s["next"] += 1
            s["inflight"] += 1
            counters["sent"] += 1
            fut.add_done_callback(lambda f, i=i: on_done(i, f))

        for i in range(args.episodes):
            slots.append(open_episode(i))
        t0 = time.perf_counter()
        deadline = t0 + args.seconds
        for i in range(args.episodes):
            for _ in range(args.window):
                send(i)
        stopping = False
        while True:
            now = time.perf_counter()
            if not stopping and now >= deadline:
                stopping = True
                t_stop = now
                sent_at_stop = counters["sent"]
                drain_deadline = now + args.drain
            if stopping and (counters["answered"] == counters["sent"] or now > drain_deadline):
                break
            try:
                i, fut = ready.get(timeout=0.5)
            except queue.Empty:
                continue
            s = slots[i]
            s["inflight"] -= 1
            try:
                score = fut.result()
                lat.append(score.latency_s)
            except Exception as exc:
                errors.append(repr(exc))
            counters["answered"] += 1
            if stopping:
                continue
            if s["next"] >= len(s["chunks"]):
                if s["inflight"] == 0:
                    s["ep"].end("success")
                    slots[i] = open_episode(i)
                    for _ in range(args.window):
                        send(i)
                continue
            send(i)
        elapsed = t_stop - t0
        status = client.status()
    finally:
        client.close()
        if proc is not None:
            proc.terminate()
            proc.wait(10)
        if tmp is not None:
            tmp.cleanup()

    lat_ms = np.asarray(lat) * 1e3
    sidecar_lat = status[0]["latency_ms"] if status else {}
    result = {
        "episodes_concurrent": args.episodes,
        "window": args.window,
        "seconds": round(elapsed, 2),
        "chunks_sent": counters["sent"],
        "chunks_answered": counters["answered"],
        "unanswered": counters["sent"] - counters["answered"],
        "errors": len(errors),
        "chunks_per_s": round(sent_at_stop / elapsed, 1),
        "latency_ms": {q: round(float(np.percentile(lat_ms, float(q[1:]))), 3) for q in ("p50", "p90", "p99")} if len(lat_ms) else {},
        "sidecar_processing_ms": sidecar_lat,
        "sidecar_batch_size": status[0]["batch_size"] if status else {},
        "episodes_opened": counters["episodes"],
    }
    print(json.dumps(result, indent=2))
    if errors:
        print("first errors:", errors[:5], file=sys.stderr)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return 0 if (not errors and result["unanswered"] == 0) else 1


if __name__ == "__main__":
    sys.exit(main())
