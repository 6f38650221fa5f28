"""Wire-protocol helpers: codec (openpi compatible, no pickle), shards, key chunks, and the thin
client importing without torch."""

from __future__ import annotations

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


def test_shard_and_keys():
    assert proto.shard("robot-1") == f"{zlib.crc32(b'robot-1') % 256:02x}"
    assert len(proto.shard("x")) == 2
    key = proto.episode_key("actprobe", "robot-1", "ep.7", "chunk")
    assert proto.parse_episode_key(key, "actprobe") == (proto.shard("robot-1"), "robot-1", "ep.7", "chunk")
    for bad in ("", "@robot", "a/b", "a b", "x" * 65, "é", "a*"):
        with pytest.raises(proto.ProtocolError):
            proto.check_key_chunk(bad)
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
