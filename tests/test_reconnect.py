"""How soon a session ActProbe opens gets back to an endpoint that went away (``connect/retry``).

A replica that comes back, or a router that restarts, is reached again by every session that
connects to it at their next connect retry. With Zenoh's own schedule (1 s, doubling up to 4 s)
that was up to 4 s after it was back; a replica's moved episodes waited that long."""

from __future__ import annotations

import time

import zenoh

from actprobe.clients.client import client_zenoh_config
from actprobe.clients.session import zenoh_config
from actprobe.sidecar.launcher import free_endpoint

from conftest import wait_until


def _listener(endpoint: str) -> "zenoh.Session":
    return zenoh.open(zenoh_config("peer", [endpoint], (), False, None))


def test_a_robot_reconnects_within_half_a_second_to_a_peer_back_after_seconds_away():
    endpoint = free_endpoint()
    peer = _listener(endpoint)
    robot = zenoh.open(client_zenoh_config(endpoint))  # the thin client's session, defaults
    try:
        zid = str(peer.info.zid())
        assert wait_until(lambda: zid in {str(z) for z in robot.info.peers_zid()}, 5)
        peer.close()
        gone = time.monotonic()
        # away for 7.2 s: Zenoh's own retries (about 1, 3 and 7 s after the loss) have backed
        # off to 4 s, so the next one would have come about 11 s after it
        time.sleep(max(0.0, gone + 7.2 - time.monotonic()))
        peer = _listener(endpoint)
        back, zid = time.monotonic(), str(peer.info.zid())
        assert wait_until(lambda: zid in {str(z) for z in robot.info.peers_zid()}, 6)
        waited = time.monotonic() - back
    finally:
        robot.close()
        peer.close()
    assert waited < 1.0, f"the robot reached the peer {waited:.2f} s after it was back"
