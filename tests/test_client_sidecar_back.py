"""A sidecar that stops answering and comes back (a real SIGSTOP past its lease, then SIGCONT):
what the thin client's futures and resends do. Real sidecar processes, real Zenoh on loopback."""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest

from actprobe.bench.synthetic import TASKS, random_walk_episode
from actprobe.clients import ProbeClient, ProbeTimeout
from actprobe.sidecar.launcher import SidecarProcess


@pytest.fixture
def sidecar_process(tiny_model):
    proc = SidecarProcess(model=tiny_model).start()
    yield proc
    proc.send_signal(signal.SIGCONT)
    proc.stop()


def _wait(condition, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def test_a_send_future_fails_with_probe_timeout_once_reply_timeout_has_passed(sidecar_process):
    chunks = random_walk_episode(np.random.default_rng(1), 2)
    with ProbeClient(sidecar_process.endpoint, reply_timeout=1.0) as client:
        ep = client.episode("robot-frozen", "e1", task=TASKS["task_0"], stride=8)
        ep.score(chunks[0])
        sidecar_process.send_signal(signal.SIGSTOP)
        fut = ep.send(chunks[1])
        assert isinstance(fut.exception(timeout=5), ProbeTimeout)  # it had stayed pending for good


@pytest.mark.slow
def test_a_sidecar_back_after_its_lease_ran_out_gets_the_pending_chunk_at_once(sidecar_process):
    chunks = random_walk_episode(np.random.default_rng(2), 2)
    # a long backoff between resends, so the next scheduled resend is seconds after the sidecar is back
    with ProbeClient(sidecar_process.endpoint, reply_timeout=60, retry_max_interval=20.0) as client:
        ep = client.episode("robot-back", "e1", task=TASKS["task_0"], stride=8)
        ep.score(chunks[0])
        sidecar_process.send_signal(signal.SIGSTOP)
        fut = ep.send(chunks[1])
        assert _wait(lambda: not client.sidecars, 10)  # its lease (1.5 s) ran out: the token went
        time.sleep(5.0)  # the client's resends so far went nowhere; the next is due about 12.6 s after the send
        sidecar_process.send_signal(signal.SIGCONT)
        assert _wait(lambda: bool(client.sidecars), 15)
        back = time.monotonic()
        score = fut.result(timeout=15)
        assert score.step == 1 and time.monotonic() - back < 3.0  # not the next resend, about 4.5 s later
