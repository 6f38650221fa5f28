"""A congested link stalls no one but its own end. A peer that stops reading (a frozen process, a
saturated Wi-Fi link; here a real SIGSTOP) fills the TCP link to it; a put with Zenoh's BLOCK
congestion control then waits for room, up to Zenoh's wait_before_close (5 s), in the thread
that puts. So the thin client's chunks and the sidecar's replies are put with DROP, and what
is dropped is recovered by the protocol (resend after retry_interval, resync on a gap).
Real sidecar processes, real Zenoh on loopback, real signals."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from actprobe.clients import ProbeClient
from actprobe.sidecar.launcher import SidecarProcess

from conftest import wait_until

TASK = "pick up the red block"
# 64 kB (the largest shape a sidecar takes by default): at 200 Hz a stopped sidecar's link is full well within a second
CHUNK = np.random.default_rng(0).standard_normal((128, 64))


@pytest.fixture
def sidecar_process(tiny_model):
    proc = SidecarProcess(model=tiny_model, extra=["--robot-rate", "1000000"]).start()
    yield proc
    try:
        proc.send_signal(signal.SIGCONT)
    except Exception:  # noqa: BLE001 - already gone
        pass
    proc.stop()


def episode_scored_once_then_sidecar_stopped(client: ProbeClient, sidecar_process):
    """An episode whose step 0 was scored, its sidecar then SIGSTOPped."""
    assert client.wait_for_sidecar(10)
    ep = client.episode("arm-1", "ep-1", task=TASK, stride=8)
    assert ep.score(CHUNK).step == 0
    sidecar_process.send_signal(signal.SIGSTOP)
    return ep


@pytest.mark.slow
def test_send_returns_at_once_while_the_sidecar_is_stopped_and_every_chunk_is_scored_after(sidecar_process):
    with ProbeClient(sidecar_process.endpoint, reply_timeout=60) as client:
        ep = episode_scored_once_then_sidecar_stopped(client, sidecar_process)
        futures, slowest = [], 0.0
        end = time.monotonic() + 3.0
        while time.monotonic() < end:  # a 200 Hz control loop
            t0 = time.perf_counter()
            futures.append(ep.send(CHUNK))
            slowest = max(slowest, time.perf_counter() - t0)
            time.sleep(0.005)
        sidecar_process.send_signal(signal.SIGCONT)
        assert slowest < 1.0, f"a send() waited {slowest:.2f} s on the stopped sidecar"
        scores = [f.result(60) for f in futures]
        assert [s.step for s in scores] == list(range(1, len(futures) + 1))


HOG = textwrap.dedent("""
    import os, signal, sys, time
    import zenoh
    from actprobe.clients import protocol as proto
    from actprobe.clients.msgpack_numpy import packb
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", '["%s"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    replies = session.declare_subscriber("actprobe/**", lambda _s: None)  # the sidecar's replies come here
    time.sleep(1.0)
    bad = packb({"v": 2, "step": 0, "actions": [[0.0]], "stride": 1, "t_ns": 1})  # each one answered bad_version
    keys = [proto.episode_key("actprobe", f"hog-{i}", "e", "chunk") for i in range(200)]
    print("ready", flush=True)
    for i in range(%d):
        session.put(keys[i %% 200], bad)
    os.kill(os.getpid(), signal.SIGSTOP)  # and never read a reply again
""")


@pytest.mark.slow
def test_a_peer_that_stops_reading_its_replies_does_not_stall_other_robots(sidecar_process):
    with ProbeClient(sidecar_process.endpoint, reply_timeout=60) as client:
        assert client.wait_for_sidecar(10)
        ep = client.episode("calm", "ep-1", task=TASK, stride=8)
        ep.score(CHUNK)
        hog = subprocess.Popen([sys.executable, "-c", HOG % (sidecar_process.endpoint, 40_000)], stdout=subprocess.PIPE,
                               text=True)
        try:
            assert hog.stdout.readline().strip() == "ready"
            slowest, end = 0.0, time.monotonic() + 8.0
            while time.monotonic() < end:
                t0 = time.perf_counter()
                ep.score(CHUNK, timeout=60)
                slowest = max(slowest, time.perf_counter() - t0)
            assert hog.poll() is None  # still there, stopped
        finally:
            hog.kill()
            hog.wait()
    assert slowest < 2.0, f"a calm robot's chunk waited {slowest:.2f} s behind a peer that stopped reading"


@pytest.mark.slow
def test_an_end_returns_at_once_on_a_link_the_stopped_sidecar_let_fill_and_is_acknowledged_after(sidecar_process):
    with ProbeClient(sidecar_process.endpoint, reply_timeout=60) as client:
        ep = episode_scored_once_then_sidecar_stopped(client, sidecar_process)
        for _ in range(3000):  # 190 MB of 64 kB chunks: the link's queue fills (the chunks are dropped, then resent)
            ep.send(CHUNK)
        t0 = time.perf_counter()
        ep.end("success")
        took = time.perf_counter() - t0
        sidecar_process.send_signal(signal.SIGCONT)
        assert took < 1.0, f"end() waited {took:.2f} s on the stopped sidecar"
        assert wait_until(lambda: not client._unacked_ends, 30)  # resent until the sidecar took it
    assert client.ends_unacknowledged == 0
