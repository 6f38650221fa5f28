"""Wire-protocol helpers: codec (openpi compatible, no pickle), shards, key chunks, and the thin
client importing without torch."""

from __future__ import annotations

import json
import subprocess
import sys
import zlib

import msgpack
import numpy as np
import pytest

from actprobe.clients import protocol as proto
from actprobe.clients.msgpack_numpy import DecodeError, packb, unpackb


def test_codec_roundtrip_and_openpi_bytes_keys():
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    out = unpackb(packb({"v": 1, "actions": a}))
    np.testing.assert_array_equal(out["actions"], a)
    assert out["actions"].dtype == np.float32
    # openpi-client packs the array map with bytes keys
    openpi = msgpack.packb({b"__ndarray__": True, b"data": a.tobytes(), b"dtype": a.dtype.str, b"shape": a.shape},
                           use_bin_type=True)
    np.testing.assert_array_equal(unpackb(openpi), a)
    for dt in ("<f2", "<f8"):
        b = a.astype(dt)
        assert unpackb(packb(b)).dtype == np.dtype(dt)


@pytest.mark.parametrize("dtype", ["|O", "|V4", "<i4", ">f4", "<c8", "U3"])
def test_codec_refuses_dtypes(dtype):
    m = {"__ndarray__": True, "data": b"\0" * 12, "dtype": dtype, "shape": [3]}
    with pytest.raises(DecodeError) as e:
        unpackb(msgpack.packb(m))
    assert e.value.code == "bad_dtype"


def test_codec_refuses_ext_garbage_and_oversize():
    with pytest.raises(DecodeError) as e:
        unpackb(msgpack.packb(msgpack.ExtType(1, b"x")))
    assert e.value.code == "not_msgpack"
    with pytest.raises(DecodeError) as e:
        unpackb(b"\xc1")
    assert e.value.code == "not_msgpack"
    with pytest.raises(DecodeError) as e:
        unpackb(b"\x00" * 100, max_bytes=10)
    assert e.value.code == "too_large"


def test_a_robots_shard_is_two_hex_digits_of_the_crc32_of_its_name():
    assert proto.shard("robot-1") == f"{zlib.crc32(b'robot-1') % 256:02x}"
    assert len(proto.shard("x")) == 2


def test_an_episode_key_parses_back_to_its_shard_robot_episode_and_kind():
    key = proto.episode_key("actprobe", "robot-1", "ep.7", "chunk")
    assert proto.parse_episode_key(key, "actprobe") == (proto.shard("robot-1"), "robot-1", "ep.7", "chunk")


@pytest.mark.parametrize("bad", ["", "@robot", "a/b", "a b", "x" * 65, "é", "a*"])
def test_a_name_that_cannot_be_one_key_chunk_is_refused(bad):
    with pytest.raises(proto.ProtocolError):
        proto.check_key_chunk(bad)


def test_the_chunk_and_end_subscription_covers_every_shard_or_one():
    assert proto.chunk_and_end_key("actprobe") == "actprobe/*/*/*/$*n$*"
    assert proto.chunk_and_end_key("p", "0a") == "p/0a/*/*/$*n$*"


def test_the_chunk_and_end_subscription_matches_chunks_and_ends_only():
    import zenoh

    sub = zenoh.KeyExpr(proto.chunk_and_end_key("p", "0a"))
    assert sub.includes(zenoh.KeyExpr("p/0a/r/e/chunk")) and sub.includes(zenoh.KeyExpr("p/0a/r/e/end"))
    for other in ("p/0a/r/e/score", "p/0a/r/e/alert", "p/0b/r/e/chunk"):
        assert not sub.intersects(zenoh.KeyExpr(other)), other


def test_nested_lists_are_accepted():
    msg = proto.parse_chunk({"v": 1, "step": 1, "actions": [[0.0, 1.0], [2, 3]], "stride": 1})
    assert msg.actions.shape == (2, 2)


def test_thin_client_imports_without_torch():
    code = (
        "import sys; sys.modules['torch'] = None\n"
        "import actprobe.clients as c\n"
        "cl = c.ProbeClient('tcp/127.0.0.1:9')\n"
        "ep = cl.episode('r', 'e', task='t')\n"
        "cl.close()\n"
        "assert 'torch' not in [m for m in sys.modules if sys.modules[m] is not None]\n"
        "print('ok')\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().endswith("ok")


def test_a_dtype_that_is_not_a_string_is_bad_dtype_not_a_crash():
    """An unhashable dtype (a list) in the fast path raised TypeError: an internal error reply."""
    import msgpack

    a = np.zeros((2, 3), np.float32)
    payload = msgpack.packb({"v": 1, "step": 3, "stride": 1, "actions": {"__ndarray__": True, "data": a.tobytes(),
                                                                           "dtype": ["<f4"], "shape": [2, 3]}})
    assert proto.fast_chunk(payload) is None  # the general path decides
    with pytest.raises(proto.ProtocolError) as err:
        proto.parse_chunk(proto.decode_map(payload))
    assert err.value.code == "bad_dtype"


def _objects(o) -> int:
    """The msgpack objects of a decoded value, counted the slow way."""
    if isinstance(o, dict):
        return 1 + sum(_objects(k) + _objects(v) for k, v in o.items())
    if isinstance(o, (list, tuple)):
        return 1 + sum(_objects(x) for x in o)
    return 1


def _random_value(rng, depth=0):
    r = rng.random()
    if depth < 4 and r < 0.2:
        return {f"k{i}": _random_value(rng, depth + 1) for i in range(int(rng.integers(0, 20)))}
    if depth < 4 and r < 0.4:
        return [_random_value(rng, depth + 1) for _ in range(int(rng.integers(0, 40)))]
    return [None, True, False, 0, -1, 127, 128, -33, 70_000, 2**40, -2**40, 2**64 - 1, 1.5, np.float32(2.5).item(),
            "s", "x" * 40, "y" * 300, "z" * 70_000, b"b", b"q" * 300, b"w" * 70_000][int(rng.integers(21))]


def test_count_objects_counts_every_key_value_item_and_scalar():
    rng = np.random.default_rng(0)
    for _ in range(300):
        value = _random_value(rng)
        payload = msgpack.packb(value, use_bin_type=True)
        n = _objects(value)
        assert proto.count_objects(payload, 10**9) == n
        assert proto.count_objects(payload, n) == n
        assert proto.count_objects(payload, n - 1) == n  # over the limit: limit + 1, read no further
    ext = msgpack.packb(msgpack.ExtType(5, b"abc")) + msgpack.packb(msgpack.ExtType(7, b"x" * 300))
    assert proto.count_objects(b"\x92" + ext, 10) == 3  # an array of two ext types: objects too (decoding refuses them)


def test_count_objects_says_minus_one_for_what_is_not_one_whole_msgpack_object():
    payload = msgpack.packb({"a": [1, 2, "three"], "b": b"\x00" * 300})
    for cut in range(len(payload)):
        assert proto.count_objects(payload[:cut], 10**9) == -1
    assert proto.count_objects(payload + b"\x00", 10**9) == -1  # trailing bytes
    assert proto.count_objects(b"\xc1", 10) == -1  # a byte msgpack never uses


def test_a_million_empty_maps_within_the_bytes_limit_are_too_large_before_decoding():
    n = proto.MAX_PAYLOAD - 600
    bomb = msgpack.packb({"v": 1, "step": 1, "junk": None})[:-1] + b"\xdd" + n.to_bytes(4, "big") + b"\x80" * n
    assert len(bomb) <= proto.MAX_PAYLOAD
    with pytest.raises(proto.ProtocolError) as err:
        proto.check_object_count(bomb, 20_000)
    assert err.value.code == "too_large" and "20000 msgpack objects" in err.value.message


@pytest.mark.parametrize("meta_kind", ["numbers", "empty 3-d arrays"])
def test_the_largest_valid_message_is_within_the_sidecar_s_object_limit(meta_kind):
    from actprobe.sidecar.config import ServeConfig

    config = ServeConfig()
    embed_dim = 1024
    if meta_kind == "numbers":  # "[0, 0, ...]" as the sidecar measures it: three bytes an item
        meta = {"ids": [0] * ((config.max_meta_bytes - 20) // 3)}
    else:  # each a map of 12 msgpack objects, "[], " as JSON
        meta = {"a": [np.zeros((0, 1, 1), "<f2")] * ((config.max_meta_bytes - 20) // 4)}
    msg = {"v": 1, "step": 0, "stride": 1, "t_ns": 1, "task": "t" * config.max_task_chars,
           "actions": np.zeros((config.max_horizon, config.max_dim)).tolist(),
           "task_embedding": np.zeros(embed_dim).tolist(), "timeout": 400, "meta": meta, "replay": False,
           "want_score": False}
    largest = packb(msg)
    parsed = proto.parse_chunk(proto.decode_map(largest), config.max_meta_bytes)  # valid: every check passes
    assert len(json.dumps(parsed.meta)) <= config.max_meta_bytes  # as the sidecar measures meta
    proto.check_object_count(largest, config.max_objects(embed_dim))  # does not raise


def test_a_meta_array_of_more_items_than_the_meta_limit_in_bytes_is_refused_before_it_becomes_a_list():
    msg = {"v": 1, "outcome": "success", "meta": {"a": np.zeros(520_000, "<f2")}}  # 1 MiB, 18 msgpack objects
    with pytest.raises(proto.ProtocolError) as err:
        proto.parse_end(proto.decode_map(packb(msg)), max_meta_values=4096)
    assert err.value.code == "bad_field" and "holds more values" in err.value.message
    ok = proto.parse_end(proto.decode_map(packb({**msg, "meta": {"a": np.zeros(100, "<f2")}})), max_meta_values=4096)
    assert ok.meta == {"a": [0.0] * 100}


def test_an_error_message_quotes_a_long_bad_value_shortly():
    with pytest.raises(proto.ProtocolError) as err:
        proto.parse_end({"v": 1, "outcome": "x" * 900_000})
    assert len(err.value.message) < 200
    with pytest.raises(proto.ProtocolError) as err:
        proto.decode_map(packb({"v": "9" * 900_000}))
    assert err.value.code == "bad_version" and len(err.value.message) < 200


def test_the_largest_message_fast_chunk_takes_holds_fast_chunk_objects():
    msg = proto.chunk_message(5, np.zeros((16, 7), np.float32), 8, 123, replay=True, want_score=True, alerted=True)
    assert set(msg) == set(proto._FAST_FIELDS)
    payload = packb(msg)
    assert proto.fast_chunk(payload) is not None
    assert proto.count_objects(payload, 10**6) == proto.FAST_CHUNK_OBJECTS


def test_arrays_are_decoded_in_the_fields_that_hold_them_not_in_fields_the_protocol_ignores():
    """decode_map leaves ndarray maps as maps (an object hook is a Python call per map:
    21,000 empty maps cost 3.3 ms to decode with it, 1.0 ms without); parse_chunk decodes
    actions, task_embedding and meta's arrays, with the array decoder's error codes."""
    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    bad_array = {"__ndarray__": True, "data": b"\0" * 8, "dtype": "|O", "shape": [1]}
    msg = {"v": 1, "step": 0, "stride": 1, "actions": a, "task_embedding": np.ones(4, np.float32),
           "meta": {"cam": {"gain": np.array([1.5, 2.0])}}, "ignored": bad_array}
    chunk = proto.parse_chunk(proto.decode_map(packb(msg)))
    assert np.array_equal(chunk.actions, a) and np.array_equal(chunk.task_embedding, np.ones(4))
    assert chunk.meta == {"cam": {"gain": [1.5, 2.0]}}
    for field in ("actions", "task_embedding"):
        with pytest.raises(proto.ProtocolError) as err:
            proto.parse_chunk(proto.decode_map(packb({**msg, field: bad_array})))
        assert err.value.code == "bad_dtype"
    with pytest.raises(proto.ProtocolError) as err:
        proto.parse_chunk(proto.decode_map(packb({**msg, "meta": {"x": bad_array}})))
    assert err.value.code == "bad_dtype"


def test_a_meta_that_is_an_array_is_bad_field_not_a_list():
    for parse, msg in ((proto.parse_chunk, {"v": 1, "step": 0, "stride": 1, "actions": np.zeros((2, 3), np.float32),
                                            "task": "t"}),
                       (proto.parse_end, {"v": 1, "outcome": "success"})):
        with pytest.raises(proto.ProtocolError) as err:
            parse(proto.decode_map(packb({**msg, "meta": np.zeros(3, np.float32)})))
        assert err.value.code == "bad_field" and "must be a map" in err.value.message


@pytest.mark.parametrize("dtype", ["<f2", "<f4", "<f8", "<i8"])
def test_the_bounds_check_agrees_with_the_exact_rule_at_and_beyond_its_edges(dtype):
    """within_bounds tries a float array's sum of squares first: it must say what the exact rule
    (every value finite and within ±MAX_ABS_VALUE) says, on both sides of the quick bound, for
    NaN and Inf, and for integers whose squares would wrap around."""
    m = proto.MAX_ABS_VALUE
    rng = np.random.default_rng(0)
    info = np.finfo(dtype) if dtype[1] == "f" else np.iinfo(dtype)
    values = [0.0, 1.0, 0.49 * m, 0.51 * m, m, m * (1 + 1e-6), 2 * m, -m, 2.0 ** 32, float(info.max),
              float(info.min)]
    if dtype[1] == "f":
        values += [np.nan, np.inf, -np.inf]
    cases = [np.zeros((0, 3), dtype)]
    for v in values:
        for n in (1, 16 * 7, 4096):
            a = rng.uniform(-1, 1, n)
            a[n // 2] = v
            with np.errstate(all="ignore"):
                arr = a.astype(dtype).reshape(-1, 1 if n == 1 else 7 if n == 112 else 64)
            cases += [arr, arr[:, ::2]]  # contiguous and not
    cases.append(np.full((64, 64), 0.49 * m, dtype))  # every value in range, the sum of squares far beyond the quick bound
    for arr in cases:
        exact = not arr.size or bool(np.isfinite(arr.astype(np.float64)).all() and np.abs(arr.astype(np.float64)).max() <= m)
        assert proto.within_bounds(arr) is exact, (arr.dtype, arr.shape, arr.flat[arr.size // 2] if arr.size else None)


def test_a_replayed_chunk_holds_the_bytes_the_sidecar_looks_for_and_another_does_not():
    from actprobe.clients.msgpack_numpy import packb

    chunk = np.zeros((4, 2), np.float32)
    assert proto.REPLAY_TRUE_BYTES in packb(proto.chunk_message(3, chunk, 2, 7, replay=True))
    assert proto.REPLAY_TRUE_BYTES not in packb(proto.chunk_message(3, chunk, 2, 7))
