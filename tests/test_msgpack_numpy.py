"""The one array codec (``clients/msgpack_numpy.py``): its fast paths accept exactly what the
general checks accept and return the same arrays; everything else gets the general path's error."""

from __future__ import annotations

import itertools

import msgpack
import numpy as np
import pytest

from actprobe.clients import msgpack_numpy as mn


def _maps() -> list[dict]:
    """ndarray maps around every rule: dtypes, shapes, data lengths, key types, odd values."""
    out = []
    dtypes = ["<f2", "<f4", "<f8", ">f4", "<i4", "|b1", "O", b"<f4", ["<f4"], None]
    shapes = [[3, 2], [0, 2], [2], [1, 2, 3], [3, -2], [3, True], [3.0, 2], (3, 2), "32", None, [1] * 9]
    for dtype, shape in itertools.product(dtypes, shapes):
        for size in (0, 6, 12, 24, 48):
            out.append({"__ndarray__": True, "data": bytes(range(size)), "dtype": dtype, "shape": shape})
            out.append({b"__ndarray__": True, b"data": bytes(range(size)), b"dtype": dtype, b"shape": shape})  # openpi's
    good = {"__ndarray__": True, "data": bytes(24), "dtype": "<f4", "shape": [3, 2]}
    out.append({**good, "data": bytearray(24)})
    out.append({**good, "data": "not bytes"})
    out.append({b"__ndarray__": True, b"data": bytes(24), b"dtype": b"<f4", b"shape": [3, 2]})  # openpi's keys
    out.append({"__ndarray__": True, b"data": bytes(24), "dtype": "<f4", b"shape": [3, 2]})
    out.append({b"__ndarray__": True, b"data": bytes(24), b"dtype": "<f4", "shape": [3, 2]})
    out.append({b"dtype": "<f4", b"data": bytes(24), b"shape": [3, 2], "dtype": "<f8"})  # str and bytes: str counts
    out.append({k: v for k, v in good.items() if k != "shape"})
    return out


def _outcome(decode, d: dict):
    try:
        arr = decode(d)
    except mn.DecodeError as exc:
        return ("error", exc.code)
    return ("array", arr.dtype.str, arr.shape, arr.tobytes())


def test_decode_fast_path_agrees_with_the_general_checks_on_every_map():
    maps = _maps()
    for d in maps:
        assert _outcome(mn.decode_array, d) == _outcome(mn._decode_array_checked, d), d
    assert sum(_outcome(mn.decode_array, d)[0] == "array" for d in maps) >= 10  # both outcomes covered


def test_decode_refuses_an_unhashable_dtype_as_bad_dtype():
    with pytest.raises(mn.DecodeError) as exc:
        mn.unpackb(mn.msgpack.packb({"__ndarray__": True, "data": b"", "dtype": ["<f4"], "shape": [0]}))
    assert exc.value.code == "bad_dtype"


def test_object_hook_reads_str_and_bytes_keys_and_leaves_other_maps_alone():
    arr = np.arange(6, dtype="<f4").reshape(3, 2)
    openpi = {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": b"<f4", b"shape": [3, 2]}
    assert np.array_equal(mn._object_hook(openpi), arr)
    assert np.array_equal(mn._object_hook(mn.encode_array(arr)), arr)
    shadowed = {"__ndarray__": None, b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": b"<f4", b"shape": [3, 2]}
    assert mn._object_hook(shadowed) is shadowed  # the str key decides, as it always did
    plain = {"robot": "r", "step": 3}
    assert mn._object_hook(plain) is plain


@pytest.mark.parametrize(
    "array",
    [
        np.ones((4, 3), "<f4"),
        np.ones((4, 3), "<f2"),
        np.ones((2, 2), ">f8"),
        np.arange(12, dtype="<f8").reshape(3, 4).T,  # not C order
        np.arange(6, dtype=np.int32).reshape(2, 3),
        np.array([True, False]),
        np.ones((2, 2), np.longdouble),
        np.float32(2.5),
    ],
)
def test_encode_gives_little_endian_c_order_allowed_dtypes_and_round_trips(array):
    d = mn.encode_array(array)
    assert d[b"dtype"] in mn.ALLOWED_DTYPES and d[b"shape"] == list(np.shape(array))
    back = mn.decode_array(d)
    assert np.array_equal(back, np.asarray(array, np.float64))
    if np.asarray(array).dtype.str in mn.ALLOWED_DTYPES:
        assert back.dtype == np.asarray(array).dtype  # f2/f4/f8 travel as they are


def test_encode_refuses_non_numeric_arrays():
    with pytest.raises(TypeError):
        mn.encode_array(np.array(["a", "b"]))


def test_packb_after_a_refused_object_packs_correctly():
    with pytest.raises(TypeError):
        mn.packb({"a": 1, "b": object()})  # refused half-way through the map
    msg = {"v": 1, "actions": np.arange(6, dtype=np.float32).reshape(2, 3)}
    assert mn.packb(msg) == msgpack.packb(msg, default=mn._default, use_bin_type=True)


def test_packb_from_many_threads_at_once_gives_each_its_own_bytes():
    import threading

    msgs = [{"v": 1, "step": i, "actions": np.full((16, 7), i, np.float32)} for i in range(8)]
    expected = [msgpack.packb(m, default=mn._default, use_bin_type=True) for m in msgs]
    wrong: list = []

    def pack_many(i: int) -> None:
        for _ in range(2000):
            if mn.packb(msgs[i]) != expected[i]:
                wrong.append(i)
                return

    threads = [threading.Thread(target=pack_many, args=(i,)) for i in range(len(msgs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not wrong
