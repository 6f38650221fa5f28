"""End to end: ``actprobe serve`` and the thin client in two processes over real Zenoh (loopback).

- streamed probabilities equal the offline model's (Probe.score on the same chunks' features)
  to 1e-5, and alerts fire at the same step as offline;
- SIGKILL the sidecar mid-episode and start it again: the client resyncs by itself and every
  score equals an uninterrupted run.
"""

from __future__ import annotations

import asyncio
import os
import signal
import threading

import numpy as np

from actprobe.clients import ProbeClient
from actprobe.models.artifact import load_probe
from actprobe.models.calibrate import first_alert_step
from actprobe.models.features import episode_features
from actprobe.bench.synthetic import TASKS, random_walk_episode

from conftest import wait_until

STRIDE = 8


def offline(model, chunks, task):
    probe, emb = load_probe(model)
    return probe.score([episode_features(chunks, STRIDE, probe.features)], emb.embed(task)[None])[0], probe


def recorded(seed=11, n=6, steps=30):
    rng = np.random.default_rng(seed)
    return [(f"ep{i}", TASKS[f"task_{i % 3}"], random_walk_episode(rng, steps, fail=bool(i % 2))) for i in range(n)]


def test_streamed_equals_offline_and_alerts_match(start_sidecar_process, tiny_model):
    proc, endpoint = start_sidecar_process(None, "--alpha", "0.15")
    episodes = recorded()
    results: dict[str, list] = {}
    alerts: dict[str, list] = {}
    with ProbeClient(endpoint, reply_timeout=10) as client:
        assert client.wait_for_sidecar(10)

        def run(name, task, chunks, robot):
            ep = client.episode(robot, name, task=task, stride=STRIDE,
                                on_alert=lambda a: alerts.setdefault(name, []).append(a))
            results[name] = [ep.score(c) for c in chunks]
            ep.end("failure" if int(name[2:]) % 2 else "success")

        threads = [threading.Thread(target=run, args=(*e, f"robot-{i % 2}")) for i, e in enumerate(episodes[:4])]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)

        async def run_async(name, task, chunks):  # the same from asyncio, pipelined
            ep = client.episode("robot-async", name, task=task, stride=STRIDE,
                                on_alert=lambda a: alerts.setdefault(name, []).append(a))
            futs = [asyncio.wrap_future(ep.send(c)) for c in chunks[:5]]
            out = list(await asyncio.gather(*futs))
            for c in chunks[5:]:
                out.append(await ep.ascore(c))
            ep.end("unknown")
            results[name] = out

        async def both():
            await asyncio.gather(*(run_async(*e) for e in episodes[4:]))

        asyncio.run(both())
        assert wait_until(lambda: sum(len(v) for v in alerts.values()) >= sum(
            1 for n, _, _ in episodes if any(s.alert for s in results[n])), 5)
        status = client.status()[0]

    n_alerting = 0
    for name, task, chunks in episodes:
        p_off, probe = offline(tiny_model, chunks, task)
        got = results[name]
        assert [s.step for s in got] == list(range(len(chunks)))
        np.testing.assert_allclose([s.p for s in got], p_off, atol=1e-5)
        np.testing.assert_allclose([s.p_max for s in got], np.maximum.accumulate(p_off), atol=1e-5)
        tau = probe.threshold(0.15)
        first = first_alert_step(p_off, tau)
        got_first = next((s.step for s in got if s.alert), None)
        assert got_first == first, name
        if first is not None:
            n_alerting += 1
            assert [a.step for a in alerts[name]] == [first]  # on_alert exactly once, at that step
        else:
            assert name not in alerts
    assert n_alerting >= 1, "the test data should make at least one episode alert"
    assert status["chunks"] == sum(len(c) for _, _, c in episodes)
    assert status["errors_total"] == 0 and status["alerts"] == n_alerting


def test_sigkill_and_restart_resyncs_transparently(start_sidecar_process, tiny_model):
    proc, endpoint = start_sidecar_process()
    episodes = recorded(seed=5, n=3, steps=24)
    kill_at = 10
    with ProbeClient(endpoint, reply_timeout=30) as client:
        assert client.wait_for_sidecar(10)
        eps = [client.episode("robot-k", name, task=task, stride=STRIDE) for name, task, _ in episodes]
        futures = [[] for _ in eps]
        for k in range(kill_at):
            for i, ep in enumerate(eps):
                futures[i].append(ep.send(episodes[i][2][k]))
        for fs in futures:
            for f in fs:
                f.result(10)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(5)
        # chunks sent while no sidecar runs are lost on the wire; the client replays them
        for i, ep in enumerate(eps):
            futures[i].append(ep.send(episodes[i][2][kill_at]))
        proc2, _ = start_sidecar_process(endpoint)
        for k in range(kill_at + 1, 24):
            for i, ep in enumerate(eps):
                futures[i].append(ep.send(episodes[i][2][k]))
        scores = [[f.result(30) for f in fs] for fs in futures]
        for ep in eps:
            ep.end("success")
        assert sum(ep.resyncs for ep in eps) >= len(eps)
        sidecars = {s.sidecar for ss in scores for s in ss}
        assert len(sidecars) == 2
    for (name, task, chunks), ss in zip(episodes, scores):
        p_off, _ = offline(tiny_model, chunks, task)
        assert [s.step for s in ss] == list(range(len(chunks)))
        np.testing.assert_allclose([s.p for s in ss], p_off, atol=1e-5)
        np.testing.assert_allclose([s.p_max for s in ss], np.maximum.accumulate(p_off), atol=1e-5)


def test_serve_refuses_missing_or_bad_artifact(start_sidecar_process, tmp_path):
    import subprocess
    import sys

    for model in (tmp_path / "nope", tmp_path):
        r = subprocess.run([sys.executable, "-m", "actprobe.cli", "serve", "--model", str(model), "--listen",
                            "tcp/127.0.0.1:1"], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2
        assert "model artifact" in r.stderr and str(model) in r.stderr
