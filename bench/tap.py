"""``actprobe bench tap``: what ``actprobe tap openpi`` adds to a robot's ``infer()`` (DESIGN §12).

Three processes beside this one, each as it runs in a deployment: an openpi-protocol policy
server (``python -m actprobe.bench.openpi_server``: answers at once with a π0-sized float32
chunk, so the figures are the transport's, not a model's), the tap (``actprobe tap openpi``,
sending every chunk to the sidecar), and the sidecar (the one launcher). This process drives the
real ``openpi_client`` ``WebsocketClientPolicy``, once connected to the server directly and once
through the tap, with LIBERO-like observations (``--images`` RGB images of ``--image-size``
squared, a state vector, a prompt); requests alternate between the two in blocks of ``--block``
so load changes on the machine hit both. ``--period-ms`` waits between requests as a control
loop does (0: back to back, the worst case for the tap's background sender).

Figures: p50 / p99 of ``infer()`` through the tap, each against the same run's direct
connection as reference; and the added p50 (tap - direct), against the issue's target of 1 ms.
Every response must have been counted by the tap, and every chunk its reporter sent must have
reached the sidecar (its status counts them), else the run fails. Chunks the reporter dropped
(its queue full: requests faster than it can send, e.g. ``--images 0`` back to back) are in the
figures' ``params["tap"]``, with the annotated responses that had their own score in time.
"""

from __future__ import annotations

import argparse
import http.client
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..clients.taps.cli import STOPPED
from ..sidecar.launcher import SidecarProcess
from .common import (BenchmarkError, add_common_args, figure, model_label, model_to_serve, non_negative_float,
                     non_negative_int, percentiles, positive_int, sidecar_status)

TARGET_ADDED_P50_MS = 1.0


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_healthy(port: int, proc: subprocess.Popen, what: str, log: Path, timeout: float = 60.0) -> None:
    """Until ``GET /healthz`` on ``port`` answers 200 (through a tap: the server behind it too)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise BenchmarkError(f"{what} exited with {proc.returncode}: {log.read_text()[-2000:]}")
        try:
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=2)
            conn.request("GET", "/healthz")
            if conn.getresponse().status == 200:
                conn.close()
                return
            conn.close()
        except OSError:
            pass
        time.sleep(0.05)
    raise BenchmarkError(f"{what} not healthy on port {port} within {timeout} s: {log.read_text()[-2000:]}")


def _start(cmd: list[str], log: Path) -> subprocess.Popen:
    with open(log, "w") as out:
        return subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def _final_stats(log: Path) -> dict:
    """The counters ``actprobe tap openpi`` prints when it stops."""
    for line in reversed(log.read_text().splitlines()):
        if line.startswith(STOPPED):
            return json.loads(line[len(STOPPED):])
    raise BenchmarkError(f"the tap printed no final counters: {log.read_text()[-2000:]}")


def observation(rng: np.random.Generator, images: int, size: int, step: int) -> dict:
    obs = {f"observation/image_{i}": rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for i in range(images)}
    obs.update({"observation/state": rng.normal(size=8).astype(np.float32), "prompt": "pick up the red block",
                "step": step})
    return obs


def run(argv: list[str]) -> list[dict]:
    ap = argparse.ArgumentParser(prog="actprobe bench tap")
    ap.add_argument("--requests", type=positive_int, default=2000, help="measured infer() calls per path")
    ap.add_argument("--warmup", type=non_negative_int, default=100, help="unmeasured calls per path first")
    ap.add_argument("--block", type=positive_int, default=100, help="direct and tapped calls alternate in blocks of this many")
    ap.add_argument("--images", type=non_negative_int, default=2, help="RGB images per observation")
    ap.add_argument("--image-size", dest="image_size", type=positive_int, default=224)
    ap.add_argument("--period-ms", dest="period_ms", type=non_negative_float, default=0.0,
                    help="pause between requests, as a control loop's (0: back to back)")
    ap.add_argument("--annotate", action="store_true", help="run the tap with --annotate")
    add_common_args(ap)
    ap.set_defaults(horizon=50)  # π0's action chunk
    a = ap.parse_args(argv)
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    tmp: list = []
    model = model_to_serve(a, tmp)
    work = tempfile.TemporaryDirectory()
    tmp.append(work)
    server_port, tap_port = _free_port(), _free_port()
    procs: list[subprocess.Popen] = []
    sidecar = SidecarProcess(model, extra=["--max-horizon", str(max(64, a.horizon))])
    direct_s: list[float] = []
    tapped_s: list[float] = []
    try:
        sidecar.start()
        server_log, tap_log = Path(work.name) / "server.log", Path(work.name) / "tap.log"
        procs.append(_start([sys.executable, "-m", "actprobe.bench.openpi_server", "--port", str(server_port),
                             "--horizon", str(a.horizon), "--dim", str(a.dim)], server_log))
        _wait_healthy(server_port, procs[-1], "the openpi-protocol server", server_log)
        procs.append(_start([sys.executable, "-m", "actprobe.cli", "tap", "openpi", "--upstream",
                             f"ws://127.0.0.1:{server_port}", "--listen", f"127.0.0.1:{tap_port}", "--connect",
                             sidecar.endpoint, "--robot", "bench-robot", "--stride", "8", "--idle-gap", "0",
                             *(["--annotate"] if a.annotate else [])], tap_log))
        _wait_healthy(tap_port, procs[-1], "the tap", tap_log)
        direct = WebsocketClientPolicy(f"ws://127.0.0.1:{server_port}")
        tapped = WebsocketClientPolicy(f"ws://127.0.0.1:{tap_port}")
        rng = np.random.default_rng(0)
        bank = [observation(rng, a.images, a.image_size, k) for k in range(16)]
        period = a.period_ms / 1e3
        perf = time.perf_counter
        step = {"direct": 0, "tapped": 0}

        def block(name: str, client, n: int, out: list | None) -> None:
            for _ in range(n):
                obs = bank[step[name] % len(bank)]
                obs["step"] = step[name]
                t0 = perf()
                response = client.infer(obs)
                t1 = perf()
                step[name] += 1
                if response["actions"].shape != (a.horizon, a.dim):
                    raise BenchmarkError(f"unexpected actions {response['actions'].shape} from the {name} path")
                if out is not None:
                    out.append(t1 - t0)
                if period:
                    time.sleep(period)

        block("direct", direct, a.warmup, None)
        block("tapped", tapped, a.warmup, None)
        done = 0
        while done < a.requests:
            n = min(a.block, a.requests - done)
            block("direct", direct, n, direct_s)
            block("tapped", tapped, n, tapped_s)
            done += n
        sent = a.warmup + a.requests
        obs_bytes = sum(v.nbytes for v in bank[0].values() if isinstance(v, np.ndarray))
        _stop(procs.pop())  # the tap: its reporter sends what it holds, ends the episode, reports
        tap_stats = _final_stats(tap_log)
        tap_text = tap_log.read_text()
        deadline = time.monotonic() + 30
        status = sidecar_status(sidecar.endpoint)
        while status.get("chunks", 0) < tap_stats.get("chunks_sent", 0) and time.monotonic() < deadline:
            time.sleep(0.2)
            status = sidecar_status(sidecar.endpoint)
    finally:
        for p in reversed(procs):
            _stop(p)
        sidecar.stop()
        for t in tmp:
            t.cleanup()
    if tap_stats.get("responses") != sent:
        raise BenchmarkError(f"the tap counted {tap_stats.get('responses')} responses, {sent} were made "
                             f"(its log: {tap_text[-1500:]})")
    if status.get("chunks", 0) != tap_stats.get("chunks_sent", 0) or not tap_stats.get("chunks_sent"):
        raise BenchmarkError(f"the sidecar counted {status.get('chunks')} chunks, the tap sent {tap_stats.get('chunks_sent')}")
    d, t = percentiles(np.asarray(direct_s) * 1e3), percentiles(np.asarray(tapped_s) * 1e3)
    params = {"requests": a.requests, "H": a.horizon, "D": a.dim, "images": a.images, "image_size": a.image_size,
              "observation_bytes": int(obs_bytes), "period_ms": a.period_ms, "annotate": a.annotate,
              "model": model_label(a), "sidecar_chunks": status.get("chunks"),
              "tap": {k: tap_stats.get(k, 0) for k in ("responses", "chunks_sent", "dropped", "scores", "annotated_fresh",
                                                        "annotated_latest")},
              "sidecar_processing_ms": status.get("latency_ms"), "direct_ms": d, "tap_ms": t,
              "transport": "websocket over tcp loopback; server, tap and sidecar in their own processes",
              "measured": "WebsocketClientPolicy.infer() wall time through actprobe tap openpi",
              "reference": "the same client connected to the same server directly, same run, alternating blocks"}
    added = {**params, "target": f"added p50 <= {TARGET_ADDED_P50_MS:g} ms (issue 11)",
             "target_value": TARGET_ADDED_P50_MS}
    return [figure("tap_infer_p50", t["p50"], "ms", d["p50"], params),
            figure("tap_infer_p99", t["p99"], "ms", d["p99"], params),
            figure("tap_added_p50", t["p50"] - d["p50"], "ms", float("nan"), added)]
