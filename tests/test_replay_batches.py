"""Replay batches (docs/protocol.md): several chunk messages framed as one msgpack array of bin.

- the framing: what ``chunk_batch`` makes, ``split_chunk_batch`` splits back; a payload that is no
  array is no batch; a malformed or oversized batch is refused, with nothing of it taken;
- a sidecar asks for them (``batch_max`` in a replay request) and serves a batch exactly as its
  chunks put one by one, over real Zenoh;
- end to end: an episode closed as idle is replayed in batches and scores as it would have.
"""

from __future__ import annotations

import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh

from actprobe.bench.synthetic import TASKS, random_walk_episode
from actprobe.clients import ProbeClient
from actprobe.clients import protocol as proto
from actprobe.clients.msgpack_numpy import encode_array, packb
from actprobe.clients.session import open_session
from actprobe.sidecar.engine import CHUNK

from conftest import make_engine, wait_until

TASK = TASKS["task_0"]


def chunk_payloads(n: int, seed: int = 0, stride: int = 8) -> list[bytes]:
    chunks = random_walk_episode(np.random.default_rng(seed), n, fail=True)
    return [packb(proto.chunk_message(k, encode_array(c), stride, 1_000 + k, task=TASK)) for k, c in enumerate(chunks)]


# ---- the framing ----------------------------------------------------------------------------------

def test_a_batch_splits_into_the_messages_it_frames():
    for sizes in ([1], [3, 0, 300], [70_000, 5], [10] * proto.MAX_BATCH_CHUNKS):  # bin8, bin16, bin32 lengths
        parts = [bytes([i % 251]) * n for i, n in enumerate(sizes)]
        assert proto.split_chunk_batch(proto.chunk_batch(parts)) == parts


def test_a_payload_that_is_no_array_is_no_batch():
    assert proto.split_chunk_batch(chunk_payloads(1)[0]) is None
    assert proto.split_chunk_batch(b"") is None
    assert proto.split_chunk_batch(msgpack.packb("text")) is None


@pytest.mark.parametrize("what, payload", [
    ("empty", msgpack.packb([])),
    ("one over the limit", msgpack.packb([b"x"] * (proto.MAX_BATCH_CHUNKS + 1))),
    ("a count far past the payload", b"\xdd\xff\xff\xff\xff" + b"\xc4\x01x"),
    ("a str element", msgpack.packb([b"x", "y"], use_bin_type=True)),
    ("a map element", msgpack.packb([{"v": 1}])),
    ("a truncated element", msgpack.packb([b"xyz"])[:-1]),
    ("bytes after it", msgpack.packb([b"xyz"]) + b"\x00"),
])
def test_a_malformed_batch_is_refused(what, payload):
    with pytest.raises(proto.ProtocolError) as err:
        proto.split_chunk_batch(payload)
    assert err.value.code == "not_a_map" and "replay batch" in err.value.message, what


def test_the_client_groups_a_replay_by_count_and_by_bytes():
    from actprobe.clients.client import _batches

    small, big = b"s" * 100, b"b" * (proto.MAX_BATCH_BYTES - 50)
    assert [len(g) for g in _batches([small] * 130, 64)] == [64, 64, 2]
    assert [len(g) for g in _batches([small] * 5, 1)] == [1] * 5
    assert [len(g) for g in _batches([small, big, small, small], 64)] == [1, 1, 2]  # a chunk past the bytes starts one
    assert [len(g) for g in _batches([big * 2, small], 64)] == [1, 1]  # one bigger than the bytes goes alone


# ---- the sidecar asks for them ----------------------------------------------------------------------

def test_a_resync_and_a_bad_step_ahead_say_how_many_chunks_a_batch_may_hold(model):
    engine = make_engine(model)
    key = proto.episode_key(proto.DEFAULT_PREFIX, "r", "e", "chunk")
    payloads = chunk_payloads(6)
    resync = msgpack.unpackb(engine.process([(CHUNK, key, payloads[3], 0)])[0][1])
    assert resync["status"] == "resync" and resync["batch_max"] == proto.MAX_BATCH_CHUNKS
    engine.process([(CHUNK, key, payloads[0], 0)])
    ahead = msgpack.unpackb(engine.process([(CHUNK, key, payloads[4], 0)])[0][1])
    assert ahead["error"]["code"] == "bad_step" and ahead["expected_step"] == 1
    assert ahead["batch_max"] == proto.MAX_BATCH_CHUNKS


# ---- served as its chunks put one by one (real Zenoh) -----------------------------------------------

class Peer:
    """A bare Zenoh session that puts chunk payloads and records the sidecar's replies per episode."""

    def __init__(self, endpoint: str) -> None:
        self.session = open_session(mode="peer", connect=[endpoint], listen=(), multicast_scouting=False)
        self.replies: dict[str, list[dict]] = {}
        self._lock = threading.Lock()
        self._sub = self.session.declare_subscriber(f"{proto.DEFAULT_PREFIX}/*/*/*/score", self._on_reply)

    def _on_reply(self, sample) -> None:
        msg = msgpack.unpackb(sample.payload.to_bytes())
        with self._lock:
            self.replies.setdefault(msg["episode"], []).append(msg)

    def put(self, episode: str, payload: bytes) -> None:
        # BLOCK: a burst put with DROP may lose chunks on a loaded machine (a CI run lost one of
        # 100); these tests are about what the sidecar makes of what arrives
        self.session.put(proto.episode_key(proto.DEFAULT_PREFIX, "robot-b", episode, "chunk"), payload,
                         congestion_control=zenoh.CongestionControl.BLOCK)

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


@pytest.fixture
def peer():
    made: list[Peer] = []
    yield lambda endpoint: made.append(Peer(endpoint)) or made[-1]
    for p in made:
        p.close()


def test_a_batch_is_served_as_its_chunks_put_one_by_one(inproc_sidecar, peer):
    sc, endpoint = inproc_sidecar()
    p = peer(endpoint)
    payloads = chunk_payloads(100)
    p.put("one-by-one", payloads[0])
    p.put("batched", payloads[0])
    assert wait_until(lambda: len(p.replies.get("one-by-one", [])) == 1 and len(p.replies.get("batched", [])) == 1)
    for payload in payloads[1:]:
        p.put("one-by-one", payload)
    for i in range(1, 100, 40):
        p.put("batched", proto.chunk_batch(payloads[i:i + 40]))
    assert wait_until(lambda: len(p.replies.get("one-by-one", [])) == 100 and len(p.replies.get("batched", [])) == 100)
    figures = lambda name: [(m["step"], m["status"], m["p"], m["p_max"], m["alert"]) for m in p.replies[name]]
    assert figures("batched") == figures("one-by-one")
    assert any(m["alert"] for m in p.replies["batched"])
    assert sc.stats.replay_batches == 3


def test_a_batch_over_the_limit_is_refused_whole_and_the_episode_goes_on(inproc_sidecar, peer):
    """Without the limit one message would make any number of chunks to handle; past it the whole
    batch is one refusal (step null) and none of its chunks is taken."""
    sc, endpoint = inproc_sidecar()
    p = peer(endpoint)
    payloads = chunk_payloads(proto.MAX_BATCH_CHUNKS + 2)
    p.put("e", payloads[0])
    p.put("e", msgpack.packb(payloads[1:proto.MAX_BATCH_CHUNKS + 2]))  # 65 chunks
    assert wait_until(lambda: len(p.replies.get("e", [])) == 2)
    refused = p.replies["e"][1]
    assert refused["status"] == "error" and refused["error"]["code"] == "not_a_map" and refused["step"] is None
    assert "replay batch" in refused["error"]["message"]
    p.put("e", proto.chunk_batch(payloads[1:proto.MAX_BATCH_CHUNKS + 1]))  # 64: taken, each answered
    assert wait_until(lambda: len(p.replies["e"]) == 2 + proto.MAX_BATCH_CHUNKS)
    assert [m["step"] for m in p.replies["e"][2:]] == list(range(1, proto.MAX_BATCH_CHUNKS + 1))
    assert sc.stats.replay_batches == 1


# ---- end to end -----------------------------------------------------------------------------------

def test_an_episode_closed_as_idle_is_replayed_in_batches_and_scores_as_it_would_have(inproc_sidecar):
    sc, endpoint = inproc_sidecar(idle_timeout=0.5)
    chunks = random_walk_episode(np.random.default_rng(3), 120, fail=True)
    with ProbeClient(endpoint, reply_timeout=10) as client:
        assert client.wait_for_sidecar(10)
        ep = client.episode("robot-i", "idle", task=TASK, stride=8)
        ref = client.episode("robot-r", "reference", task=TASK, stride=8)
        got = [ep.score(c) for c in chunks[:100]]
        want = [ref.score(c) for c in chunks]
        assert wait_until(lambda: sc.engine.table.get("robot-i", "idle") is None, 5)  # closed as idle
        got += [ep.score(c) for c in chunks[100:]]  # step 100: a resync, steps 0..100 replayed
        assert ep.resyncs == 1
    assert sc.stats.replay_batches == 2  # 101 chunks: 64 + 37
    assert [(s.step, s.p, s.p_max, s.alert) for s in got] == [(s.step, s.p, s.p_max, s.alert) for s in want]
