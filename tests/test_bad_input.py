"""Every bad input of DESIGN §5, over real Zenoh: the reply carries the right error code, the
sidecar keeps serving other episodes, and the offending episode's state does not change."""

from __future__ import annotations

import queue

import msgpack
import numpy as np
import pytest

from actprobe.clients import protocol as proto
from actprobe.clients.msgpack_numpy import packb
from actprobe.clients.session import open_session
from actprobe.models.artifact import load_probe
from actprobe.models.features import episode_features
from actprobe.bench.synthetic import TASKS, random_walk_episode

PREFIX = "actprobe"


class Raw:
    """A bare Zenoh session that puts raw payloads and reads the replies."""

    def __init__(self, endpoint: str) -> None:
        self.session = open_session(mode="client", connect=[endpoint])
        self.replies: queue.SimpleQueue = queue.SimpleQueue()
        self.sub = self.session.declare_subscriber(
            f"{PREFIX}/**/score", lambda s: self.replies.put((str(s.key_expr), msgpack.unpackb(s.payload.to_bytes(), raw=False))))

    def send(self, key: str, payload: bytes, timeout: float = 5.0) -> dict:
        self.session.put(key, payload)
        k, msg = self.replies.get(timeout=timeout)
        assert k == key.rsplit("/", 1)[0] + "/score"
        return msg

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def chunk_msg(step, actions, stride=8, **extra):
    msg = {"v": 1, "step": step, "actions": actions, "stride": stride, "t_ns": 1000 + step if isinstance(step, int) else 1000}
    if step == 0:
        msg.setdefault("task", TASKS["task_0"])
    msg.update(extra)
    return msg


def snapshot(sc, robot, episode):
    info = sc.table.get(robot, episode)
    s = info.slot
    tb = sc.table
    return (int(tb.step[s]), float(tb.p_max[s]), bool(tb.alerted[s]), tb.h[:, s].copy(), tb.c[:, s].copy(),
            tb.prev.chunk(s), int(tb.dim[s]), int(tb.chunks[s]))


def same(a, b):
    return all(np.array_equal(x, y) for x, y in zip(a, b))


@pytest.fixture
def setup(inproc_sidecar, tiny_model):
    sc, endpoint = inproc_sidecar()
    raw = Raw(endpoint)
    yield sc, raw
    raw.close()


def with_empty_maps(payload: bytes, n: int) -> bytes:
    """``payload`` (a msgpack map of fewer than 15 entries) with one more field: an array of ``n`` empty maps."""
    assert 0x80 <= payload[0] < 0x8f
    return bytes([payload[0] + 1]) + payload[1:] + packb("junk") + b"\xdd" + n.to_bytes(4, "big") + b"\x80" * n


def ndarray(data: bytes, dtype: str, shape) -> dict:
    return {"__ndarray__": True, "data": data, "dtype": dtype, "shape": list(shape)}


def test_every_bad_input_is_refused_and_changes_nothing(setup, tiny_model):
    sc, raw = setup
    robot, episode, other = "robot-1", "ep-1", "ep-other"
    key = proto.episode_key(PREFIX, robot, episode, "chunk")
    okey = proto.episode_key(PREFIX, robot, other, "chunk")
    rng = np.random.default_rng(3)
    chunks = random_walk_episode(rng, 8)
    others = random_walk_episode(rng, 60)
    ps = []
    for k in range(3):
        r = raw.send(key, packb(chunk_msg(k, chunks[k])))
        assert r["status"] == "ok", r
        ps.append(r["p"])
    assert raw.send(okey, packb(chunk_msg(0, others[0])))["status"] == "ok"
    other_step = [1]

    good = chunks[3]
    f8 = good.astype("<f8")
    cases = [
        ("not_msgpack", b"\xc1\xc1 definitely not msgpack"),
        ("not_msgpack", b"\x92\x01"),  # truncated array
        ("not_a_map", packb([1, 2, 3])),
        ("not_a_map", packb("a string")),
        ("missing_field", packb({"step": 3, "actions": good, "stride": 8})),  # no v
        ("bad_version", packb({**chunk_msg(3, good), "v": 2})),
        # a version that only compares equal to 1 (an array's == is elementwise) is still refused
        ("bad_version", packb({**chunk_msg(3, good), "v": np.array([1.0, 1.0])})),
        ("bad_version", packb({**chunk_msg(3, good), "v": np.array([[1.0]])})),
        ("bad_version", packb({**chunk_msg(3, good), "v": np.zeros(0)})),
        ("bad_version", packb({**chunk_msg(3, good), "v": 1.0})),
        ("missing_field", packb({k: v for k, v in chunk_msg(3, good).items() if k != "actions"})),
        ("missing_field", packb({k: v for k, v in chunk_msg(3, good).items() if k != "stride"})),
        ("missing_field", packb({k: v for k, v in chunk_msg(3, good).items() if k != "step"})),
        ("bad_field", packb(chunk_msg("3", good))),
        ("bad_field", packb(chunk_msg(3.0, good))),
        ("bad_field", packb(chunk_msg(3, good, stride=0))),
        ("bad_field", packb(chunk_msg(3, good, stride="8"))),
        ("bad_field", packb(chunk_msg(3, "not an array"))),
        ("bad_field", packb(chunk_msg(3, good, replay="yes"))),
        ("bad_dtype", packb(chunk_msg(3, ndarray(good.astype("<i8").tobytes(), "<i8", good.shape)))),
        ("bad_dtype", packb(chunk_msg(3, ndarray(b"\0" * 8 * good.size, "|O", good.shape)))),
        ("bad_dtype", packb(chunk_msg(3, ndarray(b"\0" * 8 * good.size, "|V8", good.shape)))),
        ("bad_dtype", packb(chunk_msg(3, ndarray(f8.astype(">f8").tobytes(), ">f8", good.shape)))),
        ("bad_shape", packb(chunk_msg(3, ndarray(f8.tobytes(), "<f8", [good.size])))),
        ("bad_shape", packb(chunk_msg(3, ndarray(f8.tobytes(), "<f8", [1, *good.shape])))),
        ("bad_shape", packb(chunk_msg(3, ndarray(f8.tobytes()[:-8], "<f8", good.shape)))),
        ("bad_shape", packb(chunk_msg(3, ndarray(b"", "<f8", [0, 7])))),
        ("bad_shape", packb(chunk_msg(3, [[1.0, 2.0], [3.0]]))),
        ("dim_changed", packb(chunk_msg(3, good[:, :6].copy()))),
        ("not_finite", packb(chunk_msg(3, np.where(np.arange(good.size).reshape(good.shape) == 5, np.nan, good)))),
        ("not_finite", packb(chunk_msg(3, np.where(np.arange(good.size).reshape(good.shape) == 5, np.inf, good)))),
        # finite but absurd: its squared differences would overflow and leave the state NaN
        ("bad_field", packb(chunk_msg(3, np.full(good.shape, 1e200)))),
        ("bad_field", packb(chunk_msg(3, np.where(np.arange(good.size).reshape(good.shape) == 5, -2e6, good)))),
        ("too_large", packb(chunk_msg(3, np.zeros((20_000, 7))))),
        # within the bytes limit, but 200,000 msgpack objects (empty maps) to build: refused unread
        ("too_large", with_empty_maps(packb(chunk_msg(3, good)), 200_000)),
        # within the payload limit but longer than max_horizon
        ("bad_shape", packb(chunk_msg(3, np.zeros((4096, 7))))),
        ("bad_step", packb(chunk_msg(1, good))),  # repeats (a resend of the last step, 2, is answered again)
        ("bad_step", packb(chunk_msg(5, good))),  # skips
        # a step-0 restart with a bad header must not touch the running episode either
        ("bad_embedding", packb(chunk_msg(0, good, task=None, task_embedding=np.zeros(5, np.float32)))),
        ("not_finite", packb(chunk_msg(0, good, task=None, task_embedding=np.full(8, np.nan, np.float32)))),
        ("bad_field", packb(chunk_msg(0, good, task=None, task_embedding=np.full(8, 1e30, np.float32)))),
        ("unknown_task", packb(chunk_msg(0, good, task="a task the table does not know"))),
        ("missing_field", packb(chunk_msg(0, good, task=None))),
        ("bad_field", packb(chunk_msg(0, good, task=12))),
        ("bad_field", packb(chunk_msg(0, good, meta=[1, 2]))),
        # a value JSON has no form for (msgpack decodes its Timestamp extension itself): was "internal"
        ("bad_field", packb(chunk_msg(0, good, meta={"t": msgpack.Timestamp(1, 2)}))),
        ("bad_field", packb(chunk_msg(0, good, timeout=1))),
    ]
    before = snapshot(sc, robot, episode)
    for code, payload in cases:
        r = raw.send(key, payload)
        assert r["status"] == "error", (code, r)
        assert r["error"]["code"] == code, (code, r["error"])
        assert r["error"]["message"]
        assert same(snapshot(sc, robot, episode), before), code
        # the sidecar keeps serving everyone else
        s = other_step[0]
        r2 = raw.send(okey, packb(chunk_msg(s, others[s])))
        assert r2["status"] == "ok", r2
        other_step[0] += 1

    assert sc.table.prev.shapes == [(16, 7)]  # a refused chunk reserved no room for its shape

    # invalid key chunks: the reply says bad_key and nothing is opened
    for bad in (f"{PREFIX}/{proto.shard('robot-1')}/robot~1/ep/chunk", f"{PREFIX}/00/robot-1/ep/chunk"
                if proto.shard("robot-1") != "00" else f"{PREFIX}/01/robot-1/ep/chunk",
                f"{PREFIX}/{proto.shard('r' * 65)}/{'r' * 65}/ep/chunk"):
        r = raw.send(bad, packb(chunk_msg(0, good)))
        assert r["error"]["code"] == "bad_key", r
    assert len(sc.table) == 2

    # the end message is checked too, and a bad one frees nothing
    end_key = proto.episode_key(PREFIX, robot, episode, "end")
    r = raw.send(end_key, packb({"v": 1, "outcome": "exploded"}))
    assert r["error"]["code"] == "bad_field"
    r = raw.send(end_key, packb({"v": 1, "outcome": np.array([1.0, 2.0])}))
    assert r["error"]["code"] == "bad_field", r
    r = raw.send(end_key, packb({"v": np.array([1.0, 1.0]), "outcome": "success"}))
    assert r["error"]["code"] == "bad_version", r
    r = raw.send(end_key, with_empty_maps(packb({"v": 1, "outcome": "success"}), 200_000))
    assert r["error"]["code"] == "too_large", r
    r = raw.send(end_key, packb({"v": 1, "outcome": "success", "meta": {"t": msgpack.Timestamp(1, 2)}}))
    assert r["error"]["code"] == "bad_field", r
    assert same(snapshot(sc, robot, episode), before)

    # the episode continues exactly as if nothing had happened: same p as offline
    for k in range(3, 8):
        r = raw.send(key, packb(chunk_msg(k, chunks[k])))
        assert r["status"] == "ok", r
        ps.append(r["p"])
    probe, emb = load_probe(tiny_model)
    off = probe.score([episode_features(chunks, 8, probe.features)], emb.embed(TASKS["task_0"])[None])[0]
    np.testing.assert_allclose(ps, off, atol=1e-5)
    assert sum(sc.stats.errors.values()) == len(cases) + 8


def test_unknown_episode_gets_resync_and_step0_restarts(setup):
    sc, raw = setup
    key = proto.episode_key(PREFIX, "robot-2", "ep-9", "chunk")
    chunks = random_walk_episode(np.random.default_rng(0), 4)
    r = raw.send(key, packb(chunk_msg(2, chunks[2])))
    assert r["status"] == "resync" and r["expected_step"] == 0 and r["step"] == 2
    # replayed chunks are silent unless want_score: only the last one is answered
    raw.session.put(key, packb(chunk_msg(0, chunks[0], replay=True)))
    raw.session.put(key, packb(chunk_msg(1, chunks[1], replay=True)))
    r = raw.send(key, packb(chunk_msg(2, chunks[2], replay=True, want_score=True)))
    assert r["status"] == "ok" and r["step"] == 2
    assert raw.replies.empty()
    # a step-0 chunk for a known episode restarts it (a later t_ns: the same one is a resend)
    r = raw.send(key, packb(chunk_msg(0, chunks[0], t_ns=5000)))
    assert r["status"] == "ok" and r["step"] == 0
    assert int(sc.table.step[sc.table.get("robot-2", "ep-9").slot]) == 0
    assert sc.stats.episodes_closed["restart"] == 1



def test_a_put_on_a_wildcard_key_is_not_answered_on_other_robots_keys(inproc_sidecar):
    sc, endpoint = inproc_sidecar()
    victim, attacker = open_session(mode="client", connect=[endpoint]), Raw(endpoint)
    got: queue.SimpleQueue = queue.SimpleQueue()
    # the victim's replies (the attacker's puts themselves match its keys too: Zenoh delivers those)
    sub = victim.declare_subscriber(f"{PREFIX}/{proto.shard('victim')}/victim/*/score", lambda s: got.put(str(s.key_expr)))
    try:
        chunk = packb(chunk_msg(0, random_walk_episode(np.random.default_rng(0), 1)[0]))
        wildcards = [f"{PREFIX}/**/chunk", f"{PREFIX}/*/*/*/chunk", f"{PREFIX}/{proto.shard('victim')}/victim/*/chunk",
                     f"{PREFIX}/**/end"]
        for key in wildcards:
            attacker.session.put(key, chunk)
        # a bad key without a wildcard is still answered, on its own key: once that reply is back,
        # the puts before it have been handled
        bad = f"{PREFIX}/00/robot~1/ep/chunk"
        attacker.session.put(bad, chunk)
        k, r = attacker.replies.get(timeout=5)
        while k != bad.rsplit("/", 1)[0] + "/score":  # before the fix: the wildcard replies came first
            k, r = attacker.replies.get(timeout=5)
        assert r["error"]["code"] == "bad_key"
        assert got.empty(), f"the victim received a reply meant for nobody: {got.get()}"
        assert sc.stats.errors["bad_key"] >= len(wildcards) + 1  # each was read and refused, none answered
    finally:
        sub.undeclare()
        victim.close()
        attacker.close()
