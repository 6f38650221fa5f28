"""A fleet of robots driven through the real thin client (``ProbeClient``): the load of the
failover benchmark and of the replica tests, run in its own process.

``bench/load.py`` is the raw load generator of the speed benchmarks: it bypasses the client on
purpose (no history, no resync, no resend). Failover is about exactly that client behaviour, so
this load goes through ``ProbeClient``: every robot runs one episode of deterministic chunks
(``fleet_episodes``: the same seed gives the same chunks in every process, so a test or the
benchmark recomputes the undisturbed scores itself), one chunk in flight per episode, a new
chunk every ``--period`` seconds; every score, error, alert callback and the client's dropped
and resend counters go to ``--out`` JSON.

``python -m actprobe.bench.fleet_load --connect EP [--connect EP2] --robots 0:20 --steps 60
--period 0.03 --out OUT.json`` (``--robots A:B`` = robots A..B-1 of the fleet).
numpy and the thin client only (no torch).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from ..clients import ProbeClient
from ..clients import protocol as proto
from ..clients.client import ProbeError
from .synthetic import TASKS, random_walk_episode

STRIDE = 8


def robot_name(i: int) -> str:
    return f"robot-{i:03d}"


def fleet_episodes(robots: range, steps: int, seed: int = 0) -> list[tuple[str, str, str, list[np.ndarray]]]:
    """(robot, episode, task, chunks) of each robot in ``robots``: the same in every process."""
    out = []
    for i in robots:
        rng = np.random.default_rng([seed, i])
        out.append((robot_name(i), f"ep-{seed}", TASKS[f"task_{i % 3}"], random_walk_episode(rng, steps, fail=bool(i % 2))))
    return out


def run(connect: list[str], robots: range, steps: int, period: float, seed: int = 0, reply_timeout: float = 10.0,
        retry_interval: float = 0.2, prefix: str = proto.DEFAULT_PREFIX) -> dict:
    """Drive the robots' episodes to the end; the record of every reply."""
    episodes = fleet_episodes(robots, steps, seed)
    alerts: dict[str, int] = {}
    lock = threading.Lock()
    client = ProbeClient(connect, prefix=prefix, reply_timeout=reply_timeout, retry_interval=retry_interval)
    try:
        if not client.wait_for_sidecar(30):
            raise RuntimeError("no sidecar seen within 30 s")

        def on_alert(alert) -> None:
            with lock:
                alerts[alert.robot] = alerts.get(alert.robot, 0) + 1

        eps = [client.episode(r, e, task=t, stride=STRIDE, on_alert=on_alert) for r, e, t, _ in episodes]
        scores: dict[str, list] = {r: [] for r, *_ in episodes}
        errors: list = []
        t_start = time.time()
        for k in range(steps):
            t0 = time.monotonic()
            futs = [(ep, ep.send(chunks[k]), time.time()) for ep, (_, _, _, chunks) in zip(eps, episodes)]
            for ep, fut, t_sent in futs:
                try:
                    s = fut.result(reply_timeout)
                    scores[ep.robot].append([k, s.p, s.p_max, bool(s.alert), s.sidecar, t_sent, t_sent + s.latency_s,
                                             s.latency_s])
                except (ProbeError, concurrent.futures.TimeoutError) as exc:
                    errors.append([ep.robot, k, type(exc).__name__, str(exc)])
            left = period - (time.monotonic() - t0)
            if left > 0:
                time.sleep(left)
        for ep in eps:
            ep.end("unknown")
        client.flush()
        resends = sum(ep.resends for ep in eps)
        resyncs = sum(ep.resyncs for ep in eps)
        return {"robots": [r for r, *_ in episodes], "steps": steps, "seed": seed, "t_start": t_start, "t_end": time.time(),
                "sent": len(eps) * steps, "answered": sum(len(v) for v in scores.values()), "errors": errors,
                "scores": scores, "alerts": alerts, "dropped": dict(client.dropped), "resends": resends,
                "resyncs": resyncs}
    finally:
        client.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m actprobe.bench.fleet_load")
    ap.add_argument("--connect", action="append", required=True)
    ap.add_argument("--robots", default="0:10", help="A:B = robots A..B-1")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--period", type=float, default=0.03, help="seconds between an episode's chunks")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--reply-timeout", type=float, default=10.0)
    ap.add_argument("--retry-interval", type=float, default=0.2)
    ap.add_argument("--prefix", default=proto.DEFAULT_PREFIX)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    lo, hi = (int(x) for x in a.robots.split(":"))
    res = run(a.connect, range(lo, hi), a.steps, a.period, a.seed, a.reply_timeout, a.retry_interval, a.prefix)
    Path(a.out).write_text(json.dumps(res))
    return 0


def start(connect: list[str], robots: range, steps: int, period: float, out: str, *extra: str,
          cwd: str | Path | None = None) -> subprocess.Popen:
    """The load in a subprocess (``subprocess.Popen``); it writes ``out`` when done."""
    argv = [sys.executable, "-m", "actprobe.bench.fleet_load", "--robots", f"{robots.start}:{robots.stop}",
            "--steps", str(steps), "--period", str(period), "--out", out, *extra]
    for ep in connect:
        argv += ["--connect", ep]
    return subprocess.Popen(argv, cwd=cwd, stdout=subprocess.DEVNULL)


if __name__ == "__main__":
    sys.exit(main())
