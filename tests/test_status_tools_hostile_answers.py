"""The operator's tools (``actprobe status``, ``actprobe watch``, ``ProbeClient.status``) read
status documents from whoever answers the status key. One peer answering garbage (not JSON, not
an object, fields of the wrong type, names with terminal escapes) must not hide the real
sidecars or crash the tool. Real sidecar, real Zenoh on loopback."""

from __future__ import annotations

import json
import time

import pytest
import zenoh

from actprobe.cli import main
from actprobe.clients import ProbeClient
from actprobe.clients import protocol as proto

GARBAGE = {
    "not-json": b"\xff{",
    "a-list": b"[1, 2]",
    "a-string": b'"hello"',
    "wrong-types": json.dumps({"id": "evil", "tau": "x", "alpha": [1], "uptime_s": {}, "latency_ms": 5, "model": 7,
                               "batch_size": "big", "log": "x", "episode_list": [5, {"robot": 1}, {}]}).encode(),
    "escapes": json.dumps({"id": "evil\x1b[2J", "tau": 0.5, "alpha": 0.15, "uptime_s": 1, "model": {"name": "m\x1b]0;pwn\x07"},
                           "episode_list": [{"robot": "r\x1b[31m", "episode": "e", "step": 1, "p": 0.1, "p_max": 0.2,
                                             "alert": False}]}).encode(),
}


@pytest.fixture(params=sorted(GARBAGE))
def fleet_with_a_hostile_answer(request, inproc_sidecar):
    sidecar, endpoint = inproc_sidecar(sidecar_id="real-1")
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    payload = GARBAGE[request.param]

    def answer(query) -> None:
        query.reply(proto.status_key("actprobe", "evil"), payload)

    queryable = session.declare_queryable(proto.status_key("actprobe", "evil"), answer)
    deadline = time.monotonic() + 10
    while len([r for r in session.get(proto.status_key("actprobe"), timeout=2) if r.ok is not None]) < 2:  # both answer
        assert time.monotonic() < deadline, "the sidecar and the hostile peer did not both answer"
    yield endpoint
    queryable.undeclare()
    session.close()


def test_status_prints_the_real_sidecar_beside_a_peer_answering_garbage(fleet_with_a_hostile_answer, capsys):
    assert main(["status", "--connect", fleet_with_a_hostile_answer]) == 0
    out = capsys.readouterr().out
    assert "sidecar real-1" in out and "\x1b" not in out and "\x07" not in out


def test_watch_shows_the_real_sidecar_beside_a_peer_answering_garbage(fleet_with_a_hostile_answer, capsys):
    assert main(["watch", "--once", "--connect", fleet_with_a_hostile_answer]) == 0
    out = capsys.readouterr().out
    assert "sidecar real-1" in out and "\x1b" not in out and "\x07" not in out


def test_the_clients_status_returns_only_status_objects(fleet_with_a_hostile_answer):
    with ProbeClient(fleet_with_a_hostile_answer) as client:
        assert client.wait_for_sidecar(10)
        docs = client.status()
    assert docs and all(isinstance(d, dict) for d in docs) and "real-1" in {d.get("id") for d in docs}
