"""msgpack with numpy arrays, encoded the way openpi-client's ``msgpack_numpy`` does it (DESIGN §5).

An array travels as a map ``{"__ndarray__": true, "data": <bytes>, "dtype": "<f4", "shape": [H, D]}``
(little-endian, C order). openpi packs those keys as bytes (``b"__ndarray__"``); this module
writes str keys and reads both, so a π0/openpi user can reuse their packer unchanged.

Safety: no pickle, no msgpack ext types, only the float dtypes ``<f2``, ``<f4``, ``<f8`` (object,
void, structured, big-endian and every other dtype are refused), and the data length must match
the shape exactly. Every refusal is a ``DecodeError`` with a ``code`` from ``protocol.ERRORS``.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

ALLOWED_DTYPES = ("<f2", "<f4", "<f8")
MAX_NDIM = 8


class DecodeError(ValueError):
    """A payload that is not acceptable msgpack; ``code`` says which rule it broke."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return encode_array(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot msgpack an object of type {type(obj).__name__}")


def encode_array(arr: np.ndarray) -> dict:
    """The openpi map of an array; integer/bool arrays go as float64, f2/f4/f8 as they are."""
    arr = np.asarray(arr)
    if arr.dtype.kind in "biu":
        arr = arr.astype("<f8")
    if arr.dtype.kind != "f":
        raise TypeError(f"refusing to encode an array of dtype {arr.dtype}")
    arr = np.ascontiguousarray(arr, dtype=arr.dtype.newbyteorder("<"))
    if arr.dtype.str not in ALLOWED_DTYPES:
        arr = arr.astype("<f8")
    return {"__ndarray__": True, "data": arr.tobytes(), "dtype": arr.dtype.str, "shape": list(arr.shape)}


def packb(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def _key(d: dict, name: str) -> Any:
    if name in d:
        return d[name]
    return d.get(name.encode())


def decode_array(d: dict) -> np.ndarray:
    """The array of an openpi ndarray map, refusing anything unsafe or inconsistent."""
    dtype, shape, data = _key(d, "dtype"), _key(d, "shape"), _key(d, "data")
    if isinstance(dtype, bytes):
        dtype = dtype.decode("ascii", "replace")
    if not isinstance(dtype, str) or dtype not in ALLOWED_DTYPES:
        raise DecodeError("bad_dtype", f"array dtype {dtype!r} is not allowed (allowed: {', '.join(ALLOWED_DTYPES)})")
    if not isinstance(shape, (list, tuple)) or len(shape) > MAX_NDIM or not all(
        isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape
    ):
        raise DecodeError("bad_shape", f"array shape {shape!r} is not a list of non-negative integers")
    if not isinstance(data, (bytes, bytearray)):
        raise DecodeError("bad_field", "array data must be bytes")
    itemsize = np.dtype(dtype).itemsize
    count = math.prod(shape)
    if count * itemsize != len(data):
        raise DecodeError("bad_shape", f"array data has {len(data)} bytes, shape {list(shape)} x {dtype} needs {count * itemsize}")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _object_hook(d: dict) -> Any:
    if _key(d, "__ndarray__") is True:
        return decode_array(d)
    return d


def _ext_hook(code: int, data: bytes) -> Any:
    raise DecodeError("not_msgpack", f"msgpack extension type {code} is not accepted")


def unpackb(data: bytes, max_bytes: int | None = None) -> Any:
    """Decode a payload; ``DecodeError`` (code ``too_large``/``not_msgpack``/``bad_dtype``/...)
    if it is too big, not msgpack, or carries an array that is not acceptable."""
    if max_bytes is not None and len(data) > max_bytes:
        raise DecodeError("too_large", f"payload of {len(data)} bytes is over the limit of {max_bytes}")
    try:
        return msgpack.unpackb(
            data, object_hook=_object_hook, ext_hook=_ext_hook, raw=False, strict_map_key=False,
            use_list=True,
        )
    except DecodeError:
        raise
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError, UnicodeDecodeError) as exc:
        raise DecodeError("not_msgpack", f"payload is not valid msgpack ({type(exc).__name__}: {exc})") from None
    except Exception as exc:  # msgpack raises a few other types on garbage
        raise DecodeError("not_msgpack", f"payload is not valid msgpack ({type(exc).__name__})") from None
