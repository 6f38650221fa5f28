"""A ProbeClient forgets an episode left without ``end()`` once it has sent nothing for
``episode_idle_timeout`` seconds, and releases its robot: a soak test's long-lived client, whose
callers abandoned one episode in four, grew from 16 to 547 threads (two subscriptions a robot,
held until close). Real in-process sidecar, real Zenoh on loopback."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from actprobe.bench.synthetic import TASKS, random_walk_episode
from actprobe.clients import ProbeClient, ProbeError

from conftest import wait_until

CHUNKS = random_walk_episode(np.random.default_rng(0), 3)


def test_an_episode_left_without_end_is_forgotten_and_its_robot_released(inproc_sidecar):
    _, endpoint = inproc_sidecar()
    with ProbeClient(endpoint, episode_idle_timeout=1.0) as client:
        assert client.wait_for_sidecar(10)
        threads_before = threading.active_count()
        abandoned = [client.episode(f"gone-{i}", "e1", task=TASKS["task_0"], stride=8) for i in range(5)]
        for ep in abandoned:
            ep.score(CHUNKS[0], timeout=10)
        assert threading.active_count() > threads_before  # their subscriptions' threads
        assert wait_until(lambda: not any(f"gone-{i}" in client._robots for i in range(5)), timeout=10)
        assert not any(key[0].startswith("gone-") for key in client._episodes)
        assert wait_until(lambda: threading.active_count() <= threads_before, timeout=10)
        with pytest.raises(ProbeError, match="forgotten after 1 s without a chunk"):
            abandoned[0].send(CHUNKS[1])


def test_an_episode_that_keeps_sending_is_kept(inproc_sidecar):
    _, endpoint = inproc_sidecar()
    with ProbeClient(endpoint, episode_idle_timeout=1.0) as client:
        assert client.wait_for_sidecar(10)
        ep = client.episode("busy-robot", "e1", task=TASKS["task_0"], stride=8)
        for k in range(3):
            ep.score(CHUNKS[k], timeout=10)
            time.sleep(0.6)  # under the idle timeout between chunks, over it in all
        assert ("busy-robot", "e1") in client._episodes


def test_the_end_of_a_forgotten_episode_is_still_sent_and_acknowledged(inproc_sidecar):
    """Its outcome is worth logging: the sidecar logs an end of an episode it no longer holds."""
    sc, endpoint = inproc_sidecar()
    with ProbeClient(endpoint, episode_idle_timeout=1.0) as client:
        assert client.wait_for_sidecar(10)
        ep = client.episode("paused-robot", "e1", task=TASKS["task_0"], stride=8)
        ep.score(CHUNKS[0], timeout=10)
        assert wait_until(lambda: "paused-robot" not in client._robots, timeout=10)
        ep.end("failure")
        assert wait_until(lambda: not client._unacked_ends, timeout=10)
        assert client.ends_unacknowledged == 0


def test_an_idle_timeout_that_is_not_positive_is_refused():
    with pytest.raises(ValueError, match="episode_idle_timeout"):
        ProbeClient("tcp/127.0.0.1:9", episode_idle_timeout=0)
