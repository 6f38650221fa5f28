"""A serving process is tuned once what it serves is loaded (``sidecar/process.py``): a short GIL
switch interval, and the start-up heap frozen, so that a full garbage collection on the serving
thread does not walk the imports and the model again (11-23 ms a collection in the throughput
benchmark, 0.6-0.8 ms frozen: docs/performance.md). ``actprobe serve`` does it and says so in its
status document and its metrics."""

from __future__ import annotations

import json
import subprocess
import sys
import urllib.request

from actprobe.bench.common import sidecar_status
from actprobe.sidecar.launcher import SidecarProcess, free_endpoint

from conftest import ROOT

_COUNT_TRACKED = """
import gc, json, sys
import actprobe.sidecar.server  # what a serving process has imported
from actprobe.sidecar.process import SWITCH_INTERVAL_S, tune_serving_process
before = len(gc.get_objects())  # what a full collection walks
tune_serving_process()
print(json.dumps({"before": before, "after": len(gc.get_objects()), "frozen": gc.get_freeze_count(),
                  "switch": sys.getswitchinterval(), "expected_switch": SWITCH_INTERVAL_S}))
"""


def test_tuning_takes_the_start_up_heap_out_of_full_collections():
    out = subprocess.run([sys.executable, "-c", _COUNT_TRACKED], capture_output=True, text=True, timeout=120,
                         check=True, cwd=ROOT)
    r = json.loads(out.stdout)
    assert r["before"] > 10_000  # untuned, every full collection walks the whole start-up heap
    assert r["after"] < r["before"] / 20
    assert r["frozen"] > 10_000  # the collection before the freeze took what was already garbage
    assert abs(r["switch"] - r["expected_switch"]) < 1e-9  # stored in microseconds


def test_actprobe_serve_reports_its_frozen_heap_in_status_and_metrics(tiny_model):
    address = "127.0.0.1:" + free_endpoint().rsplit(":", 1)[1]
    sc = SidecarProcess(tiny_model, extra=["--http", address], cwd=ROOT)
    try:
        sc.start(timeout=60)
        gc_doc = sidecar_status(sc.endpoint)["gc"]
        assert gc_doc["frozen_objects"] > 10_000
        assert len(gc_doc["collections"]) == 3
        with urllib.request.urlopen(f"http://{address}/metrics", timeout=10) as r:
            text = r.read().decode()
        assert 'python_gc_collections_total{generation="2"}' in text
    finally:
        sc.stop(grace=10)
        sc.cleanup()
