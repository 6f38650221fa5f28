"""`actprobe sim collect`: a tiny collection is a dataset that load_dataset reads like a sidecar log."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("robosuite")
pytest.importorskip("torch")

from actprobe.clients.sim.collect import collect  # noqa: E402
from actprobe.clients.sim.tasks import get_task  # noqa: E402
from actprobe.models.loaders import load_dataset  # noqa: E402
from actprobe.models.features import FeatureConfig, episode_features  # noqa: E402
from actprobe.logs.reader import iter_records  # noqa: E402
from actprobe.logs.schema import TOPIC_EPISODE, TOPIC_FEATURES  # noqa: E402


def test_collect_writes_mcap_that_load_dataset_reads(tmp_path):
    out = tmp_path / "sim"
    # 1 task x 2 short episodes (budget scaled to 36 env steps = 5 chunks), in-process.
    summary = collect(["lift"], 2, out, seed=5, workers=1, features=True, horizon_scale=0.3, progress=False)
    assert summary["episodes"] == 2
    assert json.loads((out / "collect.json").read_text())["episodes"] == 2

    ds = load_dataset(out)
    spec = get_task("lift")
    assert len(ds.episodes) == 2
    assert ds.task_ids == [spec.instruction]
    for e in ds.episodes:
        assert e.task == spec.instruction
        assert e.outcome in ("success", "failure")
        assert 1 <= e.length <= 5
        assert all(c.shape == (16, 7) and np.all(np.isfinite(c)) for c in e.chunks)
        # every stride is the policy's s, step 0 included (what a thin client sends)
        assert e.strides.tolist() == [8] * e.length
        assert e.timeout == 5
        assert e.meta["sim_task"] == "lift" and e.meta["perturbations"]["push"] == 0.0
        assert e.meta["env_steps"] >= 1
    outcomes = {f"{r['task']}-{r['seed']:06d}": "success" if r["success"] else "failure"
                for r in json.loads((out / "collect.json").read_text())["episodes_run"]}
    assert {e.episode_id.split("/")[1]: e.outcome for e in ds.episodes} == outcomes

    # the logged features are what the offline pipeline recomputes from the raw chunks
    files = sorted(out.glob("*.mcap"))
    logged = {}
    for f in files:
        for rec in iter_records(f, topics=(TOPIC_FEATURES, TOPIC_EPISODE)):
            if rec.topic == TOPIC_FEATURES:
                logged.setdefault(rec.data["episode"], []).append([rec.data["tce"], rec.data["acm"], rec.data["time"]])
    for e in ds.episodes:
        want = episode_features(e.chunks, e.strides, FeatureConfig(), e.timeout)
        np.testing.assert_allclose(np.array(logged[e.episode_id.split("/")[1]]), want, rtol=1e-9, atol=1e-12)


@pytest.mark.timeout(120)
def test_collect_through_a_running_sidecar_lands_in_its_log(tmp_path):
    import subprocess
    import sys

    from actprobe.sidecar.launcher import SidecarProcess

    logs = tmp_path / "sidecar-logs"
    sidecar = SidecarProcess(log_dir=logs).start()  # the pretrained default model
    try:
        cmd = [sys.executable, "-m", "actprobe.cli", "sim", "collect", "--connect", sidecar.endpoint, "--tasks", "lift",
               "--episodes", "2", "--workers", "1", "--max-steps", "24", "--seed", "7", "--out", str(tmp_path / "out")]
        res = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=100)
        assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    finally:
        sidecar.stop()  # SIGTERM: the log is finalised
    run = json.loads((tmp_path / "out" / "collect.json").read_text())
    assert run["episodes"] == 2 and run["sidecar"] == sidecar.endpoint
    assert sorted(r["seed"] for r in run["episodes_run"]) == [7, 8]

    ds = load_dataset(logs)
    assert len(ds.episodes) == 2
    want = {r["episode"]: r["outcome"] for r in run["episodes_run"]}
    assert {e.episode_id.split("/")[1]: e.outcome for e in ds.episodes} == want
    for e in ds.episodes:
        assert e.task == get_task("lift").instruction
        assert e.strides.tolist() == [8] * e.length and e.meta["sim_task"] == "lift"
