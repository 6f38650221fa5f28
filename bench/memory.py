"""``actprobe bench memory``: resident memory (VmRSS) of the sidecar process holding
``--episodes`` (100,000) open episodes (H = 16, D = 7, each opened with a step-0 chunk over Zenoh
by the load generator in ``open-only`` mode).

Reference, same run: the same process before any episode was opened (after a warm-up episode
was scored and closed, so every lazy initialisation has happened). ``params`` says which native
libraries the process had loaded (``torch_loaded``: the default model is served without torch,
``models/serving_probe.py``), since they are most of that reference.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
import time
from pathlib import Path

from ..models.progress import progress_bar
from .common import (add_common_args, figure, model_label, model_to_serve, positive_int, rss_bytes, server_flags,
                     sidecar_status)
from .load import start_load
from .server import BenchServer


def run(argv: list[str]) -> list[dict]:
    ap = argparse.ArgumentParser(prog="actprobe bench memory")
    ap.add_argument("--episodes", type=positive_int, default=100_000)
    ap.add_argument("--robots", type=positive_int, default=1000)
    add_common_args(ap)
    a = ap.parse_args(argv)
    tmp: list = []
    model = model_to_serve(a, tmp)
    server = BenchServer(model, "--max-episodes", str(a.episodes + 1000), *server_flags(a))
    endpoint = server.endpoint
    shape = ["--horizon", str(a.horizon), "--dim", str(a.dim)]
    try:
        with tempfile.TemporaryDirectory() as d, \
                progress_bar(total=2, desc="bench memory", unit="phase", quiet=a.quiet) as bar:
            p = start_load(endpoint, "--mode", "open-only", "--episodes", "1", "--out", f"{d}/w.json", *shape,
                           stdin=subprocess.PIPE)
            p.stdout.readline()
            p.communicate("\n", timeout=30)
            time.sleep(1.0)
            rss0 = rss_bytes(server.pid)
            table0 = sidecar_status(endpoint).get("table_bytes")
            bar.update(1)  # the reference: the process with no open episode
            p = start_load(endpoint, "--mode", "open-only", "--episodes", str(a.episodes), "--robots", str(a.robots),
                           "--out", f"{d}/m.json", *shape, stdin=subprocess.PIPE)
            line = p.stdout.readline()
            res = json.loads(Path(f"{d}/m.json").read_text()) if "opened" in line else {}
            time.sleep(1.0)
            rss1 = rss_bytes(server.pid)
            torch_loaded = _maps_library(server.pid, "libtorch")
            status = sidecar_status(endpoint)
            p.communicate("\n", timeout=60)
            bar.update(1)
    finally:
        server.close()
        for t in tmp:
            t.cleanup()
    mb = 2**20
    params = {"episodes": a.episodes, "model": model_label(a), "compiled": a.compiled, "H": a.horizon, "D": a.dim,
              "open_episodes": status.get("open_episodes"),
              "opened": res.get("opened"), "errors": res.get("errors"), "first_errors": res.get("first_errors"),
              "open_seconds": res.get("seconds"), "bytes_per_episode": (rss1 - rss0) / max(a.episodes, 1),
              "table_bytes": status.get("table_bytes"), "table_bytes_empty": table0, "torch_loaded": torch_loaded,
              "reference": "VmRSS of the same sidecar process with no open episode"}
    return [figure("memory_rss", rss1 / mb, "MB", rss0 / mb, params)]


def _maps_library(pid: int, name: str) -> bool | None:
    """Whether process ``pid`` has a native library whose path contains ``name`` mapped (None:
    /proc cannot say)."""
    try:
        with open(f"/proc/{pid}/maps") as f:
            return any(name in line for line in f)
    except OSError:
        return None
