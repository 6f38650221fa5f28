"""A congested link stalls no one but its own end. A peer that stops reading (a frozen process, a
saturated Wi-Fi link; here a real SIGSTOP) fills the TCP link to it; a put with Zenoh's BLOCK
congestion control then waits for room, up to Zenoh's wait_before_close (5 s), in the thread
that puts. So the thin client's chunks and the sidecar's replies are put with DROP, and what
is dropped is recovered by the protocol (resend after retry_interval, resync on a gap).
Real sidecar processes, real Zenoh on loopback, real signals."""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest

from actprobe.clients import ProbeClient
from actprobe.sidecar.launcher import SidecarProcess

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


@pytest.mark.slow
def test_send_returns_at_once_while_the_sidecar_is_stopped_and_every_chunk_is_scored_after(sidecar_process):
    with ProbeClient(sidecar_process.endpoint, reply_timeout=60) as client:
        assert client.wait_for_sidecar(10)
        ep = client.episode("arm-1", "ep-1", task=TASK, stride=8)
        assert ep.score(CHUNK).step == 0
        sidecar_process.send_signal(signal.SIGSTOP)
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
