"""msgpack with numpy arrays, encoded the way openpi-client's ``msgpack_numpy`` does it (DESIGN §5).

An array travels as a map ``{b"__ndarray__": true, b"data": <bytes>, b"dtype": "<f4", b"shape": [H, D]}``
(little-endian, C order), byte for byte openpi-client's layout: its keys are msgpack bin (bytes),
so openpi's own ``msgpack_numpy.unpackb`` reads what this module writes, and this module reads
what openpi writes. Maps with str keys (what this module wrote before, and what clients in other
languages may write) are read as well.

Safety: no pickle, no msgpack ext types, only the float dtypes ``<f2``, ``<f4``, ``<f8`` (object,
void, structured, big-endian and every other dtype are refused), and the data length must match
the shape exactly. Every refusal is a ``DecodeError`` with a ``code`` from ``protocol.ERRORS``.
"""

from __future__ import annotations

import math
import threading
from typing import Any

import msgpack
import numpy as np

ALLOWED_DTYPES = ("<f2", "<f4", "<f8")
MAX_NDIM = 8
# The largest extent of one dimension: a shape with a zero in it holds no data whatever its other
# extents, so [0, 2**63] passed the size check and numpy's reshape raised (a sidecar bug reply,
# and a traceback per message). 2**40 is far past any array that fits in memory.
MAX_EXTENT = 1 << 40
_FAST_DTYPES = {name: np.dtype(name) for name in ALLOWED_DTYPES}
_frombuffer = np.frombuffer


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
    """The openpi map of an array (bytes keys, as openpi writes them); integer/bool arrays go as
    float64, f2/f4/f8 as they are.

    The one array encoder of the project: the wire and the MCAP log's chunk records use it."""
    arr = np.asarray(arr)
    name = arr.dtype.str
    if name in _FAST_DTYPES and arr.flags.c_contiguous:  # what policies send: no conversion
        return {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": name, b"shape": list(arr.shape)}
    if arr.dtype.kind in "biu":
        arr = arr.astype("<f8")
    if arr.dtype.kind != "f":
        raise TypeError(f"refusing to encode an array of dtype {arr.dtype}")
    arr = np.ascontiguousarray(arr, dtype=arr.dtype.newbyteorder("<"))
    if arr.dtype.str not in ALLOWED_DTYPES:
        arr = arr.astype("<f8")
    return {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": arr.dtype.str, b"shape": list(arr.shape)}


# A Packer is not thread-safe, and making one per call costs more than packing a chunk: each
# thread keeps one, taken out of its slot while it packs, so a nested call (a signal handler, a
# hook) makes its own instead of writing into a half-packed buffer.
_idle_packer = threading.local()


def packb(obj: Any) -> bytes:
    packer = getattr(_idle_packer, "packer", None) or msgpack.Packer(default=_default, use_bin_type=True)
    _idle_packer.packer = None
    try:
        return packer.pack(obj)  # on an error the Packer resets its buffer itself
    finally:
        _idle_packer.packer = packer


def _key(d: dict, name: str) -> Any:
    if name in d:
        return d[name]
    return d.get(name.encode())


def decode_array(d: dict) -> np.ndarray:
    """The array of an openpi ndarray map, refusing anything unsafe or inconsistent.

    The one array decoder of the project (the sidecar's wire path and the MCAP log reader). A
    2-D array in openpi's layout (the four bytes keys: what this module, openpi and the sidecar
    write) or with str keys takes a fast path that checks exactly the rules below in a few
    operations; anything else takes the general path, which also says which rule was broken
    (where a map has a key both as str and as bytes, the str key's value counts)."""
    if len(d) == 4 and b"__ndarray__" in d:
        dtype, shape, data = d.get(b"dtype"), d.get(b"shape"), d.get(b"data")
    else:
        dtype, shape, data = d.get("dtype"), d.get("shape"), d.get("data")
    fast = _FAST_DTYPES.get(dtype) if type(dtype) is str else None
    if fast is not None:
        if type(shape) is list and len(shape) == 2 and type(data) is bytes:
            h, w = shape
            if (type(h) is int and type(w) is int and 0 <= h <= MAX_EXTENT and 0 <= w <= MAX_EXTENT
                    and h * w * fast.itemsize == len(data)):
                return _frombuffer(data, fast).reshape(h, w)
    return _decode_array_checked(d)


def _decode_array_checked(d: dict) -> np.ndarray:
    dtype, shape, data = _key(d, "dtype"), _key(d, "shape"), _key(d, "data")
    if isinstance(dtype, bytes):
        dtype = dtype.decode("ascii", "replace")
    if not isinstance(dtype, str) or dtype not in ALLOWED_DTYPES:
        raise DecodeError("bad_dtype", f"array dtype {dtype!r} is not allowed (allowed: {', '.join(ALLOWED_DTYPES)})")
    if not isinstance(shape, (list, tuple)) or len(shape) > MAX_NDIM or not all(
        isinstance(n, int) and not isinstance(n, bool) and 0 <= n <= MAX_EXTENT for n in shape
    ) or math.prod(max(n, 1) for n in shape) > MAX_EXTENT:
        raise DecodeError("bad_shape", f"array shape {shape!r:.80} is not a list of non-negative integers "
                                       f"of at most {MAX_EXTENT} elements")
    if not isinstance(data, (bytes, bytearray)):
        raise DecodeError("bad_field", "array data must be bytes")
    itemsize = np.dtype(dtype).itemsize
    count = math.prod(shape)
    if count * itemsize != len(data):
        raise DecodeError("bad_shape", f"array data has {len(data)} bytes, shape {list(shape)} x {dtype} needs {count * itemsize}")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def is_array_map(d: dict) -> bool:
    """Whether ``d`` is an ndarray map (openpi's bytes keys or str keys); a str ``"__ndarray__"``
    key, when present, decides."""
    if "__ndarray__" in d:
        return d["__ndarray__"] is True
    return d.get(b"__ndarray__") is True


def _object_hook(d: dict) -> Any:
    """msgpack ``object_hook``: ndarray maps become arrays."""
    return decode_array(d) if is_array_map(d) else d


def _ext_hook(code: int, data: bytes) -> Any:
    raise DecodeError("not_msgpack", f"msgpack extension type {code} is not accepted")


def unpackb(data: bytes, max_bytes: int | None = None, arrays: bool = True) -> Any:
    """Decode a payload; ``DecodeError`` (code ``too_large``/``not_msgpack``/``bad_dtype``/...)
    if it is too big, not msgpack, or carries an array that is not acceptable.

    ``arrays=False`` leaves ndarray maps as maps, for a reader that decodes the arrays of the
    fields it reads (``decode_array``): the object hook is a Python call per map, which made a
    chunk message of 21,000 empty maps cost the sidecar 3.3 ms instead of 1.0 ms."""
    if max_bytes is not None and len(data) > max_bytes:
        raise DecodeError("too_large", f"payload of {len(data)} bytes is over the limit of {max_bytes}")
    try:
        return msgpack.unpackb(
            data, object_hook=_object_hook if arrays else None, ext_hook=_ext_hook, raw=False, strict_map_key=False,
            use_list=True,
        )
    except DecodeError:
        raise
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError, UnicodeDecodeError) as exc:
        raise DecodeError("not_msgpack", f"payload is not valid msgpack ({type(exc).__name__}: {exc})") from None
    except Exception as exc:  # msgpack raises a few other types on garbage
        raise DecodeError("not_msgpack", f"payload is not valid msgpack ({type(exc).__name__})") from None
