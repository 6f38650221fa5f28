"""``actprobe bench throughput``: ``--episodes`` (1,000) concurrent episodes from the load
generator in another process (``bench/load.py``), every chunk answered (counted; the command
exits non-zero if one is missing or an error).

- saturation: closed loop, ``--window`` chunks in flight per episode, sustained chunks/s over
  ``--seconds``; latency sent -> score received in the load process.
- open loop at each ``--rate`` (default the 50,000/s target, then ``auto`` = 0.8 x the measured
  saturation): chunks/s answered and their latency p50 / p99, the sidecar's and then the echo
  server's at the same offered rate.

Reference, same run: the bare Python echo server (``bench/echo_server.py``, its own process: one
Zenoh subscription, each chunk's key parsed and message decoded, a fixed v1 score put back; no
model, no state), driven by the same load process with the same arguments and payloads, closed
loop, right after the sidecar (``--pairs`` sidecar/echo pairs alternate; medians reported). It is
the ceiling of a Python server of the protocol on this machine, so ``throughput_saturation``'s
ratio is the sidecar's share of it (issue 14's goal: >= 0.5, in ``params``), and
``throughput_cpu_us_per_chunk`` is the sidecar process's CPU (user + system, /proc)
per chunk answered over its runs, against the echo server's over its own. The open-loop
chunks/s figures have the echo server's saturation as their reference too. An open-loop
latency's reference is the echo server's at the same offered rate, driven the same way right
after the sidecar's run (how much of the tail the machine and the load process make with a
server that does nothing); the p99 figure carries DESIGN §9's target (p99 <= 10 ms at 0.8 x
saturation) as a target, in ``params``. The former reference, the
bare Zenoh one-way delivery rate of the same payload to a counting subscriber in the sidecar's
process (``--ref-seconds``; 0 skips it), is kept in the params (``one_way_sink_msgs_per_s``): it
is not a server, so it is no figure's reference.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..models.progress import progress_bar
from ..sidecar.launcher import SidecarProcess
from .common import (BenchmarkError, add_common_args, cpu_seconds, figure, model_label, model_to_serve,
                     non_negative_float, positive_float, positive_int, server_flags, sidecar_status)
from .echo_server import COMMAND as ECHO_COMMAND
from .load import start_load
from .server import BenchServer

OPEN_LOOP_P99_TARGET_MS = 10.0  # DESIGN §9: open loop at 0.8 x saturation, p99 <= 10 ms
ECHO_SHARE_TARGET = 0.5  # issue 14: saturation >= 50 % of the bare Python echo server's
ECHO_ID = "bench-echo"


def run(argv: list[str]) -> list[dict]:
    ap = argparse.ArgumentParser(prog="actprobe bench throughput")
    ap.add_argument("--episodes", type=positive_int, default=1000)
    ap.add_argument("--robots", type=positive_int, default=100)
    ap.add_argument("--replicas", metavar="N", help="instead: one replica against N in the same run, with each "
                    "one's CPU per chunk (bench/replicas.py runs it; `bench throughput --replicas 2 --help` lists its flags)")
    ap.add_argument("--rate", default="50000,auto",
                    help="open-loop offered rates in chunks/s, comma-separated; 'auto' = 0.8 x the measured "
                         "saturation rate (default: the 50,000 target, then auto)")
    ap.add_argument("--window", type=positive_int, default=2, help="saturation run: chunks in flight per episode")
    ap.add_argument("--steps", type=positive_int, default=200, help="chunks per episode before it ends and a new one opens")
    ap.add_argument("--seconds", type=positive_float, default=10.0, help="length of each run")
    ap.add_argument("--pairs", type=positive_int, default=1,
                    help="saturation runs: sidecar then echo server, this many times (medians reported)")
    ap.add_argument("--ref-seconds", type=non_negative_float, default=5.0,
                    help="the one-way sink rate's run (a param, not a reference; 0: skipped)")
    ap.add_argument("--drain", type=positive_float, default=60.0)
    ap.add_argument("--log-dir", help="let the sidecar write MCAP logs here (default: no logs)")
    add_common_args(ap)
    a = ap.parse_args(argv)
    if a.replicas is not None:  # only an abbreviation (--replica) reaches here: bench/cli.py routes --replicas
        ap.error("write --replicas in full: it runs the 1 vs N replicas benchmark (bench/replicas.py)")
    if a.pairs < 1:
        ap.error("--pairs must be at least 1")
    rates = [x.strip() for x in a.rate.split(",") if x.strip()]
    for r in rates:  # checked before anything starts (an error here leaves no server behind)
        if r != "auto":
            try:
                positive_float(r)
            except argparse.ArgumentTypeError as exc:
                ap.error(f"argument --rate: {r!r}: {exc} (a rate in chunks/s, or 'auto')")
    tmp: list = []
    model = model_to_serve(a, tmp)
    server = BenchServer(model, *server_flags(a), log_dir=a.log_dir)
    echo = None
    runs: list[tuple[str, dict, float]] = []
    sat: dict[str, list] = {"sidecar": [], "echo": []}
    shape = ["--horizon", str(a.horizon), "--dim", str(a.dim)]
    common = ["--episodes", str(a.episodes), "--robots", str(a.robots), "--steps", str(a.steps),
              "--seconds", str(a.seconds), "--drain", str(a.drain), *shape]
    closed = ["--mode", "closed", "--window", str(a.window), *common]
    load_avg = [os.getloadavg()]

    def load(endpoint: str, pid: int, out: str, *args: str) -> dict:
        """One load run: its result, with the server process's CPU over it (seconds and cores)."""
        cpu0, t0 = cpu_seconds(pid), time.perf_counter()
        start_load(endpoint, *args, "--out", out).wait()
        cpu, wall = cpu_seconds(pid) - cpu0, time.perf_counter() - t0
        return {**json.loads(Path(out).read_text()), "server_cpu_s": cpu, "server_cpu_cores": cpu / wall}

    def echo_counts() -> dict:
        st = sidecar_status(echo.endpoint, ECHO_ID)
        if not st:
            raise BenchmarkError("the echo server's status did not answer")
        return st

    ref = None
    try:
        echo = SidecarProcess(None, sidecar_id=ECHO_ID, command=ECHO_COMMAND).start()
        with tempfile.TemporaryDirectory() as d, \
                progress_bar(total=(a.ref_seconds > 0) + 2 * a.pairs + 2 * len(rates), desc="bench throughput", unit="run",
                             quiet=a.quiet) as bar:
            if a.ref_seconds > 0:
                start_load(server.endpoint, "--mode", "sink", "--seconds", str(a.ref_seconds), "--out", f"{d}/ref.json",
                           *shape).wait()
                ref = json.loads(Path(f"{d}/ref.json").read_text())
                bar.update(1)

            def sidecar_then_echo(name: str, *args: str) -> tuple[dict, dict]:
                """One load run against the sidecar, then the same against the echo server, with the
                echo's own counts over its run and what it saw of the sidecar's (none, or it raises
                later: ``check_echo_answered_every_chunk``)."""
                before = echo_counts()
                res = load(server.endpoint, server.pid, f"{d}/{name}.json", *args)
                mid = echo_counts()
                bar.update(1)
                eres = load(echo.endpoint, echo.pid, f"{d}/echo_{name}.json", *args)
                after = echo_counts()
                eres["echo_status"] = {k: after[k] - mid[k] for k in ("chunks", "replies", "ends", "errors_total")}
                eres["echo_chunks_during_sidecar_run"] = mid["chunks"] - before["chunks"]
                bar.update(1)
                return res, eres

            for j in range(a.pairs):
                res, eres = sidecar_then_echo(f"sat{j}", *closed)
                sat["sidecar"].append(res)
                sat["echo"].append(eres)
            auto = 0.8 * _median([r["chunks_per_s"] for r in sat["sidecar"]])
            for j, r in enumerate(rates):
                rate = auto if r == "auto" else float(r)
                runs.append((r, *sidecar_then_echo(f"open{j}", "--mode", "open", "--rate", str(rate), *common)))
        status = sidecar_status(server.endpoint, server.process.sidecar_id)
        load_avg.append(os.getloadavg())
    finally:
        server.close()
        if echo is not None:
            echo.cleanup()
        for t in tmp:
            t.cleanup()
    return figures(a, sat, runs, ref, status, load_avg)


def _median(values: list[float]) -> float:
    return float(np.median(values)) if values else float("nan")


def _cpu_us_per_chunk(runs: list[dict]) -> float:
    """The server process's CPU over its runs per chunk answered in them."""
    answered = sum(r["answered"] for r in runs)
    return sum(r["server_cpu_s"] for r in runs) / answered * 1e6 if answered else float("nan")


def check_echo_answered_every_chunk(echo_runs: list[dict]) -> None:
    """The echo reference means nothing unless it answered every chunk the load sent it, without
    error, and saw none of the sidecar's runs (a real check: it must hold under ``python -O``)."""
    for r in echo_runs:
        st = r["echo_status"]
        if not (r["answered"] == r["sent"] == st["chunks"] == st["replies"]) or r["errors"] or st["errors_total"]:
            raise BenchmarkError(f"the echo server did not answer every chunk: the load sent {r['sent']}, got "
                                 f"{r['answered']} answers ({r['errors']} errors); the echo saw {st['chunks']} chunks, "
                                 f"put {st['replies']} replies, {st['errors_total']} undecodable")
        if r["echo_chunks_during_sidecar_run"]:
            raise BenchmarkError(f"the echo server saw {r['echo_chunks_during_sidecar_run']} chunks of the sidecar's run")


def figures(a: argparse.Namespace, sat: dict[str, list], runs: list[tuple[str, dict, dict]], ref: dict | None,
            status: dict, load_avg: list) -> list[dict]:
    """The figures: saturation against the echo server's (chunks/s and CPU per chunk), then the
    open-loop runs (label, the sidecar's run, the echo server's at the same rate), each named
    after its ``--rate`` entry (``throughput_open_50000``, ``throughput_open_auto``)."""
    check_echo_answered_every_chunk(sat["echo"] + [echo_run for _label, _run, echo_run in runs])
    echo_rate = _median([r["chunks_per_s"] for r in sat["echo"]])
    sink = {}
    if ref is not None:
        sink = {"one_way_sink_msgs_per_s": ref["received"] / ref["recv_seconds"] if ref["recv_seconds"] else float("nan"),
                "one_way_sink": "bare Zenoh one-way delivery rate of the same payload, load process -> sidecar process "
                                "(not a server: no figure's reference)",
                "one_way_sink_sent": ref["sent"], "one_way_sink_received": ref["received"],
                "one_way_sink_payload_bytes": ref["payload_bytes"]}
    base = {"model": model_label(a), "compiled": a.compiled, "episodes": a.episodes, "robots": a.robots, "H": a.horizon, "D": a.dim,
            "mcap_log": bool(a.log_dir), "machine_cpus": os.cpu_count(),
            "machine_load_avg": [round(x, 2) for x in load_avg[0]],
            "machine_load_avg_end": [round(x, 2) for x in load_avg[-1]]}
    echo_ref = {"reference": "the bare Python echo server (bench/echo_server.py): same load process, same load "
                             "arguments and payloads, closed loop, same run"}

    def run_params(run: dict) -> dict:
        return {"seconds": round(run["seconds"], 2), "sent": run["sent"], "answered": run["answered"],
                "unanswered": run["sent"] - run["answered"], "errors": run["errors"], "first_errors": run["first_errors"],
                "latency_ms": run["latency_ms"], "server_cpu_cores": round(run["server_cpu_cores"], 3),
                "load_cpu_cores": round(run.get("cpu_cores", float("nan")), 3)}

    sc_runs, echo_runs = sat["sidecar"], sat["echo"]
    sc_rate = _median([r["chunks_per_s"] for r in sc_runs])
    worst = max(sc_runs, key=lambda r: (r["sent"] - r["answered"]) + r["errors"])  # the exit code looks at it
    sat_params = {**base, **run_params(worst), **echo_ref, **sink,
                  "mode": f"closed loop, {a.window} chunks in flight per episode", "window": a.window, "pairs": a.pairs,
                  "sidecar_chunks_per_s_runs": [round(r["chunks_per_s"]) for r in sc_runs],
                  "echo_chunks_per_s_runs": [round(r["chunks_per_s"]) for r in echo_runs],
                  "echo_latency_ms": [r["latency_ms"] for r in echo_runs],
                  "echo_answered": [r["answered"] for r in echo_runs], "echo_sent": [r["sent"] for r in echo_runs],
                  "echo_status": [r["echo_status"] for r in echo_runs],
                  "echo_cpu_cores": [round(r["server_cpu_cores"], 3) for r in echo_runs],
                  "sidecar_processing_ms": status.get("latency_ms"), "sidecar_batch_size": status.get("batch_size"),
                  "target": f"saturation >= {ECHO_SHARE_TARGET:g} x the bare Python echo server's (issue 14)",
                  "target_ratio": ECHO_SHARE_TARGET,
                  "target_met": bool(sc_rate >= ECHO_SHARE_TARGET * echo_rate)}
    figs = [figure("throughput_saturation", sc_rate, "chunks/s", echo_rate, sat_params)]
    cpu_params = {**base, **echo_ref, "measured": "server process CPU (user + system, /proc) over its saturation runs "
                                                  "per chunk answered in them",
                  "sidecar_cpu_s": round(sum(r["server_cpu_s"] for r in sc_runs), 3),
                  "sidecar_answered": sum(r["answered"] for r in sc_runs),
                  "echo_cpu_s": round(sum(r["server_cpu_s"] for r in echo_runs), 3),
                  "echo_answered": sum(r["answered"] for r in echo_runs)}
    figs.append(figure("throughput_cpu_us_per_chunk", _cpu_us_per_chunk(sc_runs), "us",
                       _cpu_us_per_chunk(echo_runs), cpu_params))
    for label, run, echo_run in runs:
        tag = label if label == "auto" else f"{float(label):.0f}"  # one name per offered rate
        params = {**base, **run_params(run), **echo_ref, **sink, "mode": "open loop", "rate_offered": run["rate_offered"],
                  "sent_per_s": run["sent_per_s"], "echo_open_loop": run_params(echo_run)}
        params["reference"] = "the bare Python echo server's saturation (closed loop), same run"
        figs.append(figure(f"throughput_open_{tag}", run["chunks_per_s"], "chunks/s", echo_rate, params))
        for q in ("p50", "p99"):
            figs.append(figure(f"throughput_open_{tag}_latency_{q}", run["latency_ms"][q], "ms",
                               echo_run["latency_ms"][q], _latency_params(q, run, echo_run, a.episodes)))
        unanswered = run["sent"] - run["answered"]
        if unanswered or run["errors"]:
            print(f"NOT every chunk answered at {label}: {unanswered} unanswered, {run['errors']} errors "
                  f"{run['first_errors']}", file=sys.stderr)
    for run in sc_runs:
        unanswered = run["sent"] - run["answered"]
        if unanswered or run["errors"]:
            print(f"NOT every chunk answered at saturation: {unanswered} unanswered, {run['errors']} errors "
                  f"{run['first_errors']}", file=sys.stderr)
    return figs


def _latency_params(q: str, run: dict, echo_run: dict, episodes: int) -> dict:
    params = {"reference": "the bare Python echo server's latency at the same offered rate, open loop, driven the "
                           "same way right after the sidecar's run",
              "rate_offered": run["rate_offered"], "episodes": episodes,
              "echo_rate_offered": echo_run["rate_offered"], "echo_answered": echo_run["answered"],
              "echo_server_cpu_cores": round(echo_run["server_cpu_cores"], 3)}
    if q == "p99":
        params.update(target="p99 <= 10 ms in open loop at 0.8 x saturation (DESIGN §9)",
                      target_value=OPEN_LOOP_P99_TARGET_MS,
                      target_met=bool(run["latency_ms"]["p99"] <= OPEN_LOOP_P99_TARGET_MS))
    return params
