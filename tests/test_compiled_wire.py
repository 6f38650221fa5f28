"""The thin client's compiled codec (``clients/_wire.c``) against the Python path, which defines it.

- a chunk after step 0: ``encode_chunk`` gives the bytes ``packb(chunk_message(...))`` gives and
  ``encode_array``'s map, for every float32 / float64 layout; anything else it leaves (None);
- a status ``ok`` reply: ``decode_score`` gives the fields ``score_fields(decode_reply(...))``
  gives, with the same types; anything else it leaves, and so do mutated payloads it cannot read
  exactly as the Python path does;
- end to end, a compiled client and a pure-Python one get the same scores from one sidecar.
"""

from __future__ import annotations

import random

import msgpack
import numpy as np
import pytest

from actprobe.bench.synthetic import random_walk_episode
from actprobe.clients import ProbeClient, compiled_wire
from actprobe.clients import protocol as proto
from actprobe.clients.client import decode_reply, score_fields
from actprobe.clients.msgpack_numpy import encode_array, packb
from actprobe.sidecar import compiled_round

pytestmark = pytest.mark.skipif(not compiled_wire.available(), reason="actprobe.clients._wire was not built")
MAX = proto.MAX_ABS_VALUE
T_NS = 1_766_000_000_123_456_789


def encode(arr, step=5, stride=8, t_ns=T_NS, dim=-1):
    return compiled_wire.chunk_encoder()(arr, step, stride, t_ns, dim, MAX)


def python_chunk(arr, step=5, stride=8, t_ns=T_NS) -> bytes:
    return packb(proto.chunk_message(step, encode_array(proto.as_actions(arr)), stride, t_ns))


def decode(payload: bytes):
    return compiled_wire.score_decoder()(payload)


def python_fields(payload: bytes):
    """What the client's Python path reads from a reply: its fields, or None where it drops it."""
    msg = decode_reply(payload)
    if msg is None or msg.get("status") != "ok" or type(msg.get("step")) is not int:
        return None
    try:
        return score_fields(msg)
    except (TypeError, ValueError):
        return None


def same(a: tuple, b: tuple) -> bool:
    """Equal field for field, with the same types (1 == 1.0 == True would hide a wrong type)."""
    return len(a) == len(b) and all(type(x) is type(y) and (x == y or x != x and y != y) for x, y in zip(a, b))


def test_the_client_codec_is_built_by_the_install():
    assert compiled_wire.available()
    assert ProbeClient.__init__.__kwdefaults__["compiled"] is True


# ---- the chunk ------------------------------------------------------------------------------------

def layouts(rng):
    """float32 and float64 chunks in every layout a policy hands over."""
    for dtype in ("<f4", "<f8"):
        for h, d in ((1, 1), (16, 7), (50, 32), (3, 200), (300, 2)):
            base = rng.normal(0, 3, (h, d)).astype(dtype)
            yield base
            yield np.asfortranarray(base)                       # F order
            yield base[::-1]                                    # negative strides
            yield np.ascontiguousarray(base.T)                  # (d, h)
            wide = rng.normal(0, 1, (h, d + 5)).astype(dtype)
            yield wide[:, :d]                                   # a policy's first D of its action space
            yield wide[:, ::2] if d + 5 > 1 else wide
        edges = np.array([[MAX, -MAX, 0.0, -0.0], [5e-324 if dtype == "<f8" else 1e-45, -1e-300, 1.5, 999_999.9]],
                         dtype)
        yield edges
    yield np.zeros((4, 3), "=f4")


def test_a_chunk_after_step_0_is_the_python_chunk_byte_for_byte():
    rng = np.random.default_rng(3)
    n = 0
    for arr in layouts(rng):
        for step, stride, t_ns in ((1, 1, 0), (5, 8, T_NS), (127, 128, 255), (256, 65_535, 65_536),
                                   (2**32, 2**32 - 1, 2**63 - 1), (2**63 - 1, 2**63 - 1, 1)):
            got = encode(arr, step, stride, t_ns, dim=arr.shape[1])
            assert got is not None, (arr.dtype, arr.shape, arr.strides)
            payload, array_map = got
            assert payload == python_chunk(arr, step, stride, t_ns)
            assert array_map == encode_array(arr)
            n += 1
    assert n > 300


@pytest.mark.parametrize("what, arr", [
    ("NaN", np.array([[0.0, np.nan]], "f4")),
    ("Inf", np.array([[np.inf, 0.0]])),
    ("-Inf", np.array([[0.0], [-np.inf]], "f4")),
    ("beyond the limit", np.array([[MAX * (1 + 1e-15), 0.0]])),
    ("beyond the limit in float32", np.array([[np.nextafter(np.float32(MAX), np.float32(2 * MAX))]], "f4")),
    ("float16", np.zeros((2, 3), "f2")),
    ("integers", np.zeros((2, 3), "i8")),
    ("bools", np.zeros((2, 3), bool)),
    ("big-endian", np.zeros((2, 3), ">f4")),
    ("complex", np.zeros((2, 3), "c8")),
    ("1-D", np.zeros(3, "f4")),
    ("3-D", np.zeros((2, 3, 1), "f4")),
    ("no rows", np.zeros((0, 3), "f4")),
    ("no columns", np.zeros((3, 0), "f4")),
    ("a bytes object", b"\x00" * 16),
])
def test_the_encoder_leaves_to_python_what_it_does_not_take(what, arr):
    assert encode(arr) is None, what


def test_the_encoder_leaves_to_python_data_beyond_msgpack_bin32():
    """Over 4 GiB of data: msgpack has no bin length for it (packb refuses it); the encoder had
    written the length's low 32 bits, a corrupt message. A broadcast view: no memory is taken."""
    beyond = np.broadcast_to(np.zeros((1, 4), "f4"), ((1 << 28) + 1, 4))  # 2**32 + 16 bytes
    assert encode(beyond) is None


def test_the_encoder_leaves_to_python_a_chunk_of_another_dimension():
    assert encode(np.zeros((4, 7), "f4"), dim=6) is None
    assert encode(np.zeros((4, 7), "f4"), dim=7) is not None


# ---- the reply ------------------------------------------------------------------------------------

def score_payloads(rng: random.Random):
    """Status ok replies as a sidecar (this one, an older one, one in another language) may send."""
    pack = lambda m, **kw: msgpack.packb(m, use_bin_type=True, **kw)
    model = {"name": "actprobe-default", "version": "2026-12-01"}
    for i in range(400):
        step = rng.choice([0, 1, 127, 128, 255, 256, 65_535, 65_536, 2**32, 2**63 - 1, 2**64 - 1, -1, -33, -2**63])
        t_ns = rng.choice([None, 0, T_NS + i, 2**64 - 1, -5])
        p, p_max, tau = rng.random(), rng.random(), rng.choice([0.0, 0.5, 1.0, rng.random()])
        alert = rng.choice([True, False])
        sidecar = rng.choice(["sc-1", "", "ü" * 40, "x" * 300])
        msg = proto.score_message("robot-1", f"ep-{i}", step, p, p_max, alert, tau, model, t_ns, sidecar)
        yield pack(msg)
        yield pack(msg, use_single_float=True)  # float32 figures
        items = list(msg.items())
        rng.shuffle(items)
        yield pack(dict(items))  # another key order
        yield pack({**msg, "future_field": rng.choice([1, "x", None, 2.5, True])})  # a newer sidecar's extra field
        trimmed = {k: v for k, v in msg.items() if k not in rng.sample(["alert", "model", "t_ns", "sidecar", "v"], 2)}
        yield pack(trimmed)  # optional fields left out
        yield pack({**msg, "model": rng.choice([{}, None, 0, "", "m", 2, {"name": "m", "n": 3, "ok": True, "f": 0.5}])})
        if 0 <= step < 2**63 and t_ns is not None and t_ns >= 0:
            enc = compiled_round._round.encode_score
            yield enc("robot-1", f"ep-{i}", step, p, p_max, alert, tau, pack(model), t_ns, sidecar)
    # a repeated key: its last value counts, as in a dict
    body = pack({"status": "ok", "step": 3, "p": 0.1, "p_max": 0.2, "tau": 0.5})
    yield bytes([0x86]) + body[1:] + pack("p") + pack(0.75)


def test_a_status_ok_reply_decodes_to_the_python_fields():
    n = 0
    for payload in score_payloads(random.Random(5)):
        want = python_fields(payload)
        assert want is not None
        got = decode(payload)
        assert got is not None and same(got, want), (payload, got, want)
        n += 1
    assert n > 2500


@pytest.mark.parametrize("what, msg", [
    ("a resync", {"status": "resync", "step": 3, "t_ns": 1, "expected_step": 0, "tau": 0.5}),
    ("an error", {"status": "error", "step": 3, "error": {"code": "bad_step", "message": "x"}, "tau": 0.5}),
    ("an end's ack", {"status": "ended", "t_ns": 5}),
    ("no status", {"step": 3, "p": 0.1, "p_max": 0.2, "tau": 0.5}),
    ("a bool step", {"status": "ok", "step": True, "p": 0.1, "p_max": 0.2, "tau": 0.5}),
    ("a float step", {"status": "ok", "step": 3.0, "p": 0.1, "p_max": 0.2, "tau": 0.5}),
    ("an int figure", {"status": "ok", "step": 3, "p": 0, "p_max": 0.2, "tau": 0.5}),
    ("a str figure", {"status": "ok", "step": 3, "p": "0.1", "p_max": 0.2, "tau": 0.5}),
    ("a missing figure", {"status": "ok", "step": 3, "p": 0.1, "tau": 0.5}),
    ("an int alert", {"status": "ok", "step": 3, "p": 0.1, "p_max": 0.2, "tau": 0.5, "alert": 1}),
    ("a nested model", {"status": "ok", "step": 3, "p": 0.1, "p_max": 0.2, "tau": 0.5, "model": {"a": {"b": 1}}}),
    ("an int-keyed model", {"status": "ok", "step": 3, "p": 0.1, "p_max": 0.2, "tau": 0.5, "model": {1: "m"}}),
    ("a list field", {"status": "ok", "step": 3, "p": 0.1, "p_max": 0.2, "tau": 0.5, "extra": [1]}),
    ("a bytes field", {"status": "ok", "step": 3, "p": 0.1, "p_max": 0.2, "tau": 0.5, "sidecar": b"sc"}),
    ("bytes keys", {b"status": "ok", b"step": 3, b"p": 0.1, b"p_max": 0.2, b"tau": 0.5}),
    ("an int key", {"status": "ok", "step": 3, "p": 0.1, "p_max": 0.2, "tau": 0.5, 7: 1}),
])
def test_the_reply_decoder_leaves_to_python_what_it_does_not_take(what, msg):
    assert decode(msgpack.packb(msg, use_bin_type=True)) is None, what


def test_the_reply_decoder_leaves_to_python_what_is_not_one_whole_map():
    payload = msgpack.packb(proto.score_message("r", "e", 3, 0.1, 0.2, False, 0.5, {"name": "m"}, 7, "sc"))
    assert decode(payload) is not None
    assert decode(payload + b"\x00") is None  # trailing bytes (msgpack: ExtraData)
    assert decode(payload + payload) is None
    assert all(decode(payload[:i]) is None for i in range(len(payload)))  # every truncation
    assert decode(b"") is None and decode(msgpack.packb([1, 2])) is None and decode(msgpack.packb(3)) is None
    bad_utf8 = payload.replace(b"\xa2sc", b"\xa2\xff\xfe")
    assert decode_reply(bad_utf8) is None and decode(bad_utf8) is None


def test_a_mutated_reply_decodes_as_python_reads_it_or_not_at_all():
    """Random byte flips, insertions and cuts of real replies: whatever the compiled decoder
    takes, the Python path reads the same way."""
    rng = random.Random(11)
    bases = [p for p in score_payloads(random.Random(2))][:60]
    taken = 0
    for _ in range(30_000):
        b = bytearray(rng.choice(bases))
        for _ in range(rng.randint(1, 3)):
            i = rng.randrange(len(b))
            op = rng.random()
            if op < 0.6:
                b[i] = rng.randrange(256)
            elif op < 0.8:
                b.insert(i, rng.randrange(256))
            else:
                del b[i]
        got = decode(bytes(b))
        if got is not None:
            want = python_fields(bytes(b))
            assert want is not None and same(got, want), (bytes(b), got, want)
            taken += 1
    assert taken > 1000  # the mutations that still are an ok reply (a changed figure, say) are read


# ---- end to end -----------------------------------------------------------------------------------

def test_a_compiled_and_a_python_client_get_the_same_scores(inproc_sidecar):
    _sc, endpoint = inproc_sidecar(alpha=0.15)
    rng = np.random.default_rng(7)
    episodes = [random_walk_episode(rng, 25, fail=bool(i % 2)) for i in range(4)]
    got = {}
    for compiled in (True, False):
        with ProbeClient(endpoint, reply_timeout=10, compiled=compiled) as client:
            assert (client._encode_chunk is not None) is compiled and (client._decode_score is not None) is compiled
            assert client.wait_for_sidecar(10)
            scores = []
            for i, chunks in enumerate(episodes):
                ep = client.episode(f"robot-{i}", f"ep-{compiled}-{i}", task="pick up the red block", stride=8)
                scores += [ep.score(c if i % 2 else c.astype(np.float64)) for c in chunks]
                ep.end("failure" if i % 2 else "success")
            assert client.dropped == {}
        got[compiled] = [(s.step, s.p, s.p_max, s.alert, s.tau, s.model) for s in scores]
    assert got[True] == got[False]
    assert any(s[3] for s in got[True]), "no alert in the run: pick episodes that raise one"
