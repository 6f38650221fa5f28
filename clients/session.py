"""Opening a Zenoh session the way ActProbe parts expect (shared by the client and the sidecar).

Defaults follow DESIGN §6: multicast scouting off, explicit endpoints. The sidecar listens in
``peer`` mode, or in ``router`` mode when it should join machines that have no zenohd. The thin
client connects to the sidecar's (or a router's) endpoint as a ``peer`` with no listen endpoint
of its own: unlike ``client`` mode, a peer does not fail when nothing answers yet (a robot may
start before its sidecar) and keeps retrying in the background; ``client`` mode is available.
"""

from __future__ import annotations

import json
from typing import Sequence

import zenoh


def zenoh_config(
    mode: str = "client",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    multicast_scouting: bool = False,
    config_file: str | None = None,
) -> "zenoh.Config":
    """A zenoh.Config: the file (if any), then these settings on top of it."""
    if mode not in ("client", "peer", "router"):
        raise ValueError(f"zenoh mode must be client, peer or router, got {mode!r}")
    config = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    if listen or mode == "peer":
        # a peer without listen endpoints opens no port at all (a policy process needs none)
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return config


def open_session(**kwargs) -> "zenoh.Session":
    return zenoh.open(zenoh_config(**kwargs))
