"""Smoke tests of the speed benchmarks (``actprobe bench latency|throughput|memory|offline``) with
tiny parameters: they run end to end and write well-formed JSON. No timed assertions: the
figures themselves are benchmarks, not tests."""

from __future__ import annotations

import json
import math

import pytest

from actprobe.sidecar import bench

KEYS = {"name", "value", "unit", "reference", "ratio", "params"}


def _figures(path) -> list[dict]:
    figs = json.loads(path.read_text())
    assert isinstance(figs, list) and figs
    for f in figs:
        assert set(f) == KEYS
        assert isinstance(f["name"], str) and isinstance(f["unit"], str) and isinstance(f["params"], dict)
        assert all(isinstance(f[k], float) for k in ("value", "reference", "ratio"))
    return figs


@pytest.mark.timeout(120)
def test_latency(tiny_model, tmp_path):
    out = tmp_path / "lat.json"
    assert bench.main(["latency", "--model", str(tiny_model), "--chunks", "200", "--warmup", "20", "--block", "50",
                       "--json", str(out)]) == 0
    figs = {f["name"]: f for f in _figures(out)}
    assert set(figs) == {"latency_p50", "latency_p99", "latency_max"}
    assert figs["latency_p50"]["value"] > 0 and figs["latency_p50"]["reference"] > 0
    assert figs["latency_p50"]["params"]["chunks"] == 200


@pytest.mark.timeout(180)
def test_throughput(tiny_model, tmp_path):
    out = tmp_path / "thr.json"
    assert bench.main(["throughput", "--model", str(tiny_model), "--episodes", "20", "--robots", "5", "--seconds", "2",
                       "--ref-seconds", "1", "--rate", "300", "--steps", "30", "--json", str(out)]) == 0
    figs = {f["name"]: f for f in _figures(out)}
    assert {"throughput_saturation", "throughput_open_target", "throughput_open_target_latency_p99"} <= set(figs)
    for name in ("throughput_saturation", "throughput_open_target"):
        p = figs[name]["params"]
        assert p["unanswered"] == 0 and p["errors"] == 0 and p["answered"] > 0
        assert figs[name]["reference"] > 0


@pytest.mark.timeout(120)
def test_memory(tiny_model, tmp_path):
    out = tmp_path / "mem.json"
    assert bench.main(["memory", "--model", str(tiny_model), "--episodes", "1000", "--robots", "10", "--json", str(out)]) == 0
    (fig,) = _figures(out)
    assert fig["name"] == "memory_rss" and fig["unit"] == "MB"
    assert fig["params"]["open_episodes"] == 1000 and fig["params"]["errors"] == 0
    assert fig["value"] > 0 and fig["reference"] > 0


@pytest.mark.timeout(120)
def test_offline(tiny_model, tmp_path):
    out = tmp_path / "off.json"
    assert bench.main(["offline", "--model", str(tiny_model), "--episodes", "20", "--steps", "15", "--repeat", "1",
                       "--no-protocol", "--json", str(out)]) == 0
    (fig,) = _figures(out)
    assert fig["name"] == "offline_scoring" and fig["params"]["chunks"] == 300
    assert math.isfinite(fig["ratio"])
