"""``actprobe bench throughput``: ``--episodes`` (1,000) concurrent episodes from the load
generator in another process (``bench/load.py``), every chunk answered (counted; the command
exits non-zero if one is missing or an error).

- saturation: closed loop, ``--window`` chunks in flight per episode, sustained chunks/s over
  ``--seconds``; latency sent -> score received in the load process.
- open loop at each ``--rate`` (default the 50,000/s target, then ``auto`` = 0.8 x the measured
  saturation): chunks/s answered and their latency p50 / p99.

Reference, same run: the bare Zenoh one-way delivery rate of the same payload from the same
load process to a counting subscriber in the server process. The open-loop latencies have no
same-run reference (their ``reference`` is NaN); the p99 figure carries DESIGN §9's target
(p99 <= 10 ms at 0.8 x saturation) as a target, in ``params``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from ..models.progress import progress_bar
from .common import add_common_args, cpu_seconds, figure, model_to_serve, sidecar_status
from .load import start_load
from .server import BenchServer

OPEN_LOOP_P99_TARGET_MS = 10.0  # DESIGN §9: open loop at 0.8 x saturation, p99 <= 10 ms


def run(argv: list[str]) -> list[dict]:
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
    add_common_args(ap)
    a = ap.parse_args(argv)
    tmp: list = []
    model = model_to_serve(a, tmp)
    server = BenchServer(model, log_dir=a.log_dir)
    endpoint = server.endpoint
    runs: list[tuple[str, dict, float]] = []
    shape = ["--horizon", str(a.horizon), "--dim", str(a.dim)]
    common = ["--episodes", str(a.episodes), "--robots", str(a.robots), "--steps", str(a.steps),
              "--seconds", str(a.seconds), "--drain", str(a.drain), *shape]

    def load(out: str, *args: str) -> tuple[dict, float]:
        """One load run: its result and the sidecar process's CPU cores over it."""
        cpu0, t0 = cpu_seconds(server.pid), time.perf_counter()
        start_load(endpoint, *args, "--out", out).wait()
        return json.loads(Path(out).read_text()), (cpu_seconds(server.pid) - cpu0) / (time.perf_counter() - t0)

    rates = [x.strip() for x in a.rate.split(",") if x.strip()]
    try:
        with tempfile.TemporaryDirectory() as d, \
                progress_bar(total=2 + len(rates), desc="bench throughput", unit="run", quiet=a.quiet) as bar:
            start_load(endpoint, "--mode", "sink", "--seconds", str(a.ref_seconds), "--out", f"{d}/ref.json", *shape).wait()
            ref = json.loads(Path(f"{d}/ref.json").read_text())
            bar.update(1)
            sat, sat_cpu = load(f"{d}/sat.json", "--mode", "closed", "--window", str(a.window), *common)
            runs.append(("saturation", sat, sat_cpu))
            bar.update(1)
            for j, r in enumerate(rates):
                rate = 0.8 * sat["chunks_per_s"] if r == "auto" else float(r)
                res, cpu = load(f"{d}/open{j}.json", "--mode", "open", "--rate", str(rate), *common)
                runs.append((r, res, cpu))
                bar.update(1)
        status = sidecar_status(endpoint)
    finally:
        server.close()
        for t in tmp:
            t.cleanup()
    return figures(a, runs, ref, status)


def figures(a: argparse.Namespace, runs: list[tuple[str, dict, float]], ref: dict, status: dict) -> list[dict]:
    """The figures of the runs (label "saturation", or the ``--rate`` entry of an open-loop run)."""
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
            figs.append(figure(f"throughput_open_{tag}_latency_{q}", run["latency_ms"][q], "ms", float("nan"),
                               _latency_params(q, run, a.episodes)))
        if unanswered or run["errors"]:
            print(f"NOT every chunk answered at {label}: {unanswered} unanswered, {run['errors']} errors "
                  f"{run['first_errors']}", file=sys.stderr)
    return figs


def _latency_params(q: str, run: dict, episodes: int) -> dict:
    params = {"reference": "none measured in this run (no same-run reference for open-loop latency)",
              "rate_offered": run["rate_offered"], "episodes": episodes}
    if q == "p99":
        params.update(target="p99 <= 10 ms in open loop at 0.8 x saturation (DESIGN §9)",
                      target_value=OPEN_LOOP_P99_TARGET_MS,
                      target_met=bool(run["latency_ms"]["p99"] <= OPEN_LOOP_P99_TARGET_MS))
    return params
