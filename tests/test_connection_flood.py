"""A listener's pending handshakes (docs/security.md, "Connection floods"): anyone who can reach
a sidecar's or router's port could hold Zenoh's 100 pending places with idle TCP connections,
reopened as they were dropped, and then every new session was refused (robots, replicas,
operators). ActProbe's sessions allow 1,024 pending handshakes of 2 s each."""

from __future__ import annotations

import selectors
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from actprobe.clients.session import ACCEPTING, zenoh_config
from actprobe.sidecar.launcher import free_endpoint

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
IDLE = 300  # idle connections the flood holds: 3 x Zenoh's own accept_pending
OPEN_TIMEOUT = 8.0  # seconds a robot's session may take to open (a process start included)


class IdleFlood:
    """``n`` TCP connections that never send a byte, each reopened when the listener drops it."""

    def __init__(self, port: int, n: int) -> None:
        self.port, self.n, self.stop = port, n, threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _connect(self, sel: selectors.BaseSelector) -> None:
        s = socket.socket()
        s.setblocking(False)
        s.connect_ex(("127.0.0.1", self.port))
        sel.register(s, selectors.EVENT_READ)

    def _run(self) -> None:
        with selectors.DefaultSelector() as sel:
            for _ in range(self.n):
                self._connect(sel)
            while not self.stop.is_set():
                for key, _ in sel.select(0.1):
                    try:
                        data = key.fileobj.recv(4096)
                    except OSError:
                        data = b""
                    if not data:  # dropped by the listener: take the place again
                        sel.unregister(key.fileobj)
                        key.fileobj.close()
                        self._connect(sel)
            for key in list(sel.get_map().values()):
                key.fileobj.close()

    def __enter__(self) -> "IdleFlood":
        self.thread.start()
        time.sleep(1.0)  # every connection is in
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join(10)


# a robot opening its session, in a process of its own: refused, zenoh.open may also hang
OPEN = ("import sys, zenoh; from actprobe.clients.session import zenoh_config; "
        "zenoh.open(zenoh_config('client', None, [sys.argv[1]], False, None)).close(); print('opened')")


def sessions_opened_during_flood(listener_config: "zenoh.Config", endpoint: str, tries: int = 3) -> int:
    router = zenoh.open(listener_config)
    opened = 0
    try:
        with IdleFlood(int(endpoint.rsplit(":", 1)[1]), IDLE):
            for _ in range(tries):
                try:
                    run = subprocess.run([sys.executable, "-c", OPEN, endpoint], capture_output=True, text=True,
                                         timeout=OPEN_TIMEOUT)
                    opened += run.stdout.strip() == "opened"
                except subprocess.TimeoutExpired:
                    pass
    finally:
        router.close()
    return opened


def test_on_zenohs_own_accept_settings_idle_connections_refuse_every_new_session():
    """The attack, without the protection: it must succeed here for the next test to mean anything."""
    endpoint = free_endpoint()
    config = zenoh_config("router", [endpoint], (), False, None)
    defaults = zenoh.Config()
    for path in ACCEPTING:
        config.insert_json5(path, defaults.get_json(path))
    assert sessions_opened_during_flood(config, endpoint) == 0


def test_a_new_session_opens_while_idle_connections_hold_the_listener():
    endpoint = free_endpoint()
    assert sessions_opened_during_flood(zenoh_config("router", [endpoint], (), False, None), endpoint) == 3


@pytest.mark.parametrize("name", ["zenoh-router.json5", "secure/router/zenoh.json5"])
def test_the_shipped_router_files_carry_the_accept_settings_for_zenohd(name):
    config = zenoh.Config.from_file(str(DEPLOY / name))
    assert {path: int(config.get_json(path)) for path in ACCEPTING} == ACCEPTING
