"""Arrays travel both ways between our codec and openpi-client's own ``msgpack_numpy`` (the real
package): openpi's decoder reads what we write, ours reads what openpi writes, and our reader
still reads the str-keyed maps older ActProbe clients wrote."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from actprobe.clients import msgpack_numpy as mn
from actprobe.clients import protocol as proto

openpi_msgpack = pytest.importorskip("openpi_client.msgpack_numpy")

ARRAYS = [np.arange(50 * 7, dtype=np.float32).reshape(50, 7) / 7, np.linspace(-1, 1, 16, dtype=np.float64).reshape(16, 1),
          np.ones((100, 14), np.float16), np.arange(6, dtype=np.float32)]


@pytest.mark.parametrize("array", ARRAYS, ids=lambda a: f"{a.dtype}{list(a.shape)}")
def test_openpi_unpackb_reads_our_packb(array):
    back = openpi_msgpack.unpackb(mn.packb({"actions": array}))["actions"]
    assert isinstance(back, np.ndarray) and back.dtype == array.dtype and back.shape == array.shape
    assert np.array_equal(back, array)


@pytest.mark.parametrize("array", ARRAYS, ids=lambda a: f"{a.dtype}{list(a.shape)}")
def test_our_unpackb_reads_openpi_packb(array):
    back = mn.unpackb(openpi_msgpack.packb({"actions": array}))["actions"]
    assert isinstance(back, np.ndarray) and back.dtype == array.dtype and np.array_equal(back, array)


def test_openpi_reads_a_chunk_message_the_client_sends():
    chunk = np.random.default_rng(0).normal(size=(50, 7)).astype(np.float32)
    payload = mn.packb(proto.chunk_message(3, mn.encode_array(chunk), 5, 123))
    msg = openpi_msgpack.unpackb(payload)
    assert msg["step"] == 3 and np.array_equal(msg["actions"], chunk)


def test_openpi_packed_chunk_takes_the_sidecar_fast_path():
    chunk = np.random.default_rng(1).normal(size=(16, 7)).astype(np.float32)
    payload = openpi_msgpack.packb({"v": 1, "step": 4, "actions": chunk, "stride": 2, "t_ns": 9})
    fast = proto.fast_chunk(payload)
    assert fast is not None and fast.step == 4 and np.array_equal(fast.actions, chunk)


def test_str_keyed_arrays_of_older_writers_still_decode():
    array = np.arange(12, dtype="<f4").reshape(4, 3)
    old = msgpack.packb({"actions": {"__ndarray__": True, "data": array.tobytes(), "dtype": "<f4", "shape": [4, 3]}},
                        use_bin_type=True)
    assert np.array_equal(mn.unpackb(old)["actions"], array)
    assert np.array_equal(proto.parse_chunk(proto.decode_map(msgpack.packb(
        {"v": 1, "step": 0, "task": "t", "stride": 1,
         "actions": {"__ndarray__": True, "data": array.tobytes(), "dtype": "<f4", "shape": [4, 3]}}))).actions, array)
