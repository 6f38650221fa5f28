"""A robot that asks ``actprobe tap openpi`` as fast as the policy answers (a simulated policy
in a fast loop: hundreds to a thousand requests a second on one connection) is read in full."""

from __future__ import annotations

import time

import numpy as np
import pytest

pytest.importorskip("websockets")
pytest.importorskip("openpi_client")

from openpi_client.websocket_client_policy import WebsocketClientPolicy  # noqa: E402

from actprobe.bench.openpi_server import OpenpiProtocolServer  # noqa: E402

from conftest import wait_until  # noqa: E402
from test_tap_openpi import make_tap, wire  # noqa: E402,F401 - the fixtures, shared

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

CHUNK = np.random.default_rng(3).normal(size=(50, 7)).astype(np.float32)


def libero_observation(step: int) -> dict:
    """Shaped like LIBERO's: two images, a state vector, a prompt (images small, to go fast)."""
    return {"observation/image": np.zeros((32, 32, 3), np.uint8), "observation/wrist_image": np.zeros((32, 32, 3), np.uint8),
            "observation/state": np.zeros(8, np.float32), "prompt": "put the bowl on the plate", "step": step}


def test_a_robot_asking_a_thousand_times_a_second_is_read_in_full(make_tap):
    with OpenpiProtocolServer(lambda obs: {"actions": CHUNK}, metadata={"action_horizon": 50}) as server:
        tap = make_tap(server.url, robot="fast", idle_gap=0)
        client = WebsocketClientPolicy(tap.url)
        n, t0 = 2000, time.perf_counter()
        for k in range(n):  # paced at 1,000 a second at most
            client.infer(libero_observation(k))
            time.sleep(max(0.0, t0 + (k + 1) / 1000 - time.perf_counter()))
        rate = n / (time.perf_counter() - t0)
        assert rate > 500, f"the loop reached only {rate:.0f} requests a second: too slow to tell"
        wait_until(lambda: tap.stats().get("responses") == n, 5)
        stats = tap.stats()
    assert stats.get("connections_unread", 0) == 0, f"cut unread at {rate:.0f} requests a second: {stats}"
    assert stats["observations"] == stats["responses"] == n, stats
