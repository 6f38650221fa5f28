"""The ``/actprobe/chunk`` record as protobuf (message ``actprobe.Chunk``): raw chunks that
Foxglove decodes and plots, written and read as fast as the msgpack records they replace.

Foxglove reads MCAP messages encoded as json, protobuf, flatbuffer, ros1 or cdr, not msgpack
(``parseChannel`` in foxglove/studio ``packages/mcap-support``), and a chunk as JSON text costs
~10x msgpack to write and to read (printing and parsing 112 floats). A protobuf packed
``repeated float`` field is the array's little-endian bytes behind a tag and a length, so both
directions stay a ``tobytes()`` / ``frombuffer()``. The schema is the binary
``FileDescriptorSet`` Foxglove expects (schema encoding ``protobuf``, schema name the message's
full name), built here by hand: the sidecar needs no protobuf library. The message::

    syntax = "proto2";
    package actprobe;
    // One raw action chunk, as the sidecar received it.
    message Chunk {
      optional string robot = 1;
      optional string episode = 2;
      optional fixed64 step = 3;
      repeated fixed32 shape = 4 [packed = true];           // [H, D]
      optional string dtype = 5;                             // "<f2", "<f4" or "<f8": as it came
      repeated float actions = 6 [packed = true];            // H*D values, C order (f16, f32 chunks)
      repeated double actions_f64 = 7 [packed = true];       // the same, for f64 chunks
      optional fixed64 stride = 8;
      optional sfixed64 t_ns = 9;                            // absent when the sender sent none
      optional bool replay = 10;
    }

The writer puts the fixed-size fields first (step, stride, replay, shape, dtype, then t_ns when
there is one) so that the reader takes them with one ``struct`` call, then the actions, robot and
episode; any other field order, and unpacked repeated fields, are read by a general protobuf
loop (protobuf lets a writer order fields as it likes).

proto2, so ``t_ns`` has presence (absent, not 0). float16 chunks are stored as float32 (exact)
and given back as float16. ``decode_chunk`` returns the same record as the msgpack layout
(``actions`` an (H, D) array of the chunk's dtype), and applies the array codec's rules
(``clients/msgpack_numpy``: a known dtype, a 2-D shape its data fills): a record that breaks
them is ``LogReadError``.
"""

from __future__ import annotations

import struct

import numpy as np

from .errors import LogReadError

SCHEMA_NAME = "actprobe.Chunk"
_F32, _F64 = np.dtype("<f4"), np.dtype("<f8")
_DTYPES = {"<f2": np.dtype("<f2"), "<f4": _F32, "<f8": _F64, b"<f2": np.dtype("<f2"), b"<f4": _F32, b"<f8": _F64}
_BYTE = [bytes((i,)) for i in range(128)]


# ---- wire format -----------------------------------------------------------------------------------

def _varint(n: int) -> bytes:
    if 0 <= n < 128:
        return _BYTE[n]
    if n < 0:
        n += 1 << 64  # int64: two's complement, ten bytes
    out = bytearray()
    while n > 0x7F:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _read_varint(buf, pos: int) -> tuple[int, int]:
    b = buf[pos]
    if b < 0x80:
        return b, pos + 1
    value, shift = b & 0x7F, 7
    while True:
        pos += 1
        b = buf[pos]
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, pos + 1
        shift += 7
        if shift > 63:
            raise LogReadError("chunk record: a varint longer than 10 bytes")


def _field(number: int, payload: bytes) -> bytes:
    """A length-delimited field (wire type 2)."""
    return _varint(number << 3 | 2) + _varint(len(payload)) + payload


def _int_field(number: int, value: int) -> bytes:
    return _varint(number << 3) + _varint(value)


# ---- the schema --------------------------------------------------------------------------------------

# descriptor.proto's enums: FieldDescriptorProto.Label and .Type
_OPTIONAL, _REPEATED = 1, 3
_DOUBLE, _FLOAT, _FIXED64, _FIXED32, _BOOL, _STRING, _SFIXED64 = 1, 2, 6, 7, 8, 9, 16
FIELDS = (  # (name, number, label, type, packed)
    ("robot", 1, _OPTIONAL, _STRING, False),
    ("episode", 2, _OPTIONAL, _STRING, False),
    ("step", 3, _OPTIONAL, _FIXED64, False),
    ("shape", 4, _REPEATED, _FIXED32, True),
    ("dtype", 5, _OPTIONAL, _STRING, False),
    ("actions", 6, _REPEATED, _FLOAT, True),
    ("actions_f64", 7, _REPEATED, _DOUBLE, True),
    ("stride", 8, _OPTIONAL, _FIXED64, False),
    ("t_ns", 9, _OPTIONAL, _SFIXED64, False),
    ("replay", 10, _OPTIONAL, _BOOL, False),
)


def descriptor_set() -> bytes:
    """The binary ``google.protobuf.FileDescriptorSet`` holding ``actprobe.Chunk``."""
    fields = b""
    for name, number, label, kind, packed in FIELDS:
        # FieldDescriptorProto: name 1, number 3, label 4, type 5, options 8 (FieldOptions.packed 2)
        proto = _field(1, name.encode()) + _int_field(3, number) + _int_field(4, label) + _int_field(5, kind)
        if packed:
            proto += _field(8, _int_field(2, 1))
        fields += _field(2, proto)
    message = _field(1, b"Chunk") + fields  # DescriptorProto: name 1, field 2
    # FileDescriptorProto: name 1, package 2, message_type 4, syntax 12
    file = _field(1, b"actprobe/chunk.proto") + _field(2, b"actprobe") + _field(4, message) + _field(12, b"proto2")
    return _field(1, file)  # FileDescriptorSet: file 1


# ---- records -----------------------------------------------------------------------------------------

# The fixed-size head: step (tag 0x19, fixed64), stride (0x41, fixed64), replay (0x50, bool),
# shape (0x22, 8 bytes: two fixed32), dtype (0x2a, 3 bytes); then t_ns (0x49, sfixed64) if any.
_HEAD = struct.Struct("<BQBQBBBBIIBB3s")
_HEAD_TAGS = (0x19, 0x41, 0x50, 0x22, 0x08, 0x2A, 0x03)
_T_NS = struct.Struct("<Bq")
_ACTIONS_TAG = {"<f2": b"\x32", "<f4": b"\x32", "<f8": b"\x3a"}


def encode_chunk(robot: str, episode: str, step: int, actions: np.ndarray, stride: int, t_ns: int | None,
                 replay: bool) -> bytes:
    """One chunk record (``actions``: an (H, D) float16/32/64 array, as the protocol admits)."""
    a = np.asarray(actions)
    h, d = a.shape
    dtype = a.dtype.newbyteorder("<").str
    tag = _ACTIONS_TAG[dtype]
    data = a.astype(_F64 if dtype == "<f8" else _F32, copy=False).tobytes()
    r, e = robot.encode(), episode.encode()
    head = _HEAD.pack(0x19, step, 0x41, stride, 0x50, 1 if replay else 0, 0x22, 0x08, h, d, 0x2A, 0x03, dtype.encode())
    return b"".join((head, b"" if t_ns is None else _T_NS.pack(0x49, t_ns), tag, _varint(len(data)), data,
                     b"\x0a", _varint(len(r)), r, b"\x12", _varint(len(e)), e))


def decode_chunk(data: bytes | memoryview) -> dict:
    """The record of one chunk message: robot, episode, step, actions ((H, D) array), stride,
    t_ns (None when absent), replay."""
    b = bytes(data)
    try:
        t19, step, t41, stride, t50, replay, t22, n8, h, d, t2a, n3, dtype = _HEAD.unpack_from(b)
        if (t19, t41, t50, t22, n8, t2a, n3) != _HEAD_TAGS:
            return _decode_any(b)
        pos = 35  # _HEAD.size
        t_ns = None
        if b[pos] == 0x49:
            t_ns = _T_NS.unpack_from(b, pos)[1]
            pos += 9
        tag = b[pos]
        length = b[pos + 1]
        if length < 0x80:
            pos += 2
        else:  # the usual case: a two-byte length (128 to 16383 bytes of actions)
            high = b[pos + 2]
            if high >= 0x80:
                return _decode_any(b)
            length = (length & 0x7F) | high << 7
            pos += 3
        raw = b[pos : pos + length]
        pos += length
        n = b[pos + 1]
        if b[pos] != 0x0A or n >= 0x80:
            return _decode_any(b)
        robot = b[pos + 2 : pos + 2 + n].decode()
        pos += 2 + n
        n = b[pos + 1]
        if b[pos] != 0x12 or n >= 0x80 or pos + 2 + n != len(b):
            return _decode_any(b)
        episode = b[pos + 2 : pos + 2 + n].decode()
        want = _DTYPES[dtype]
        stored = _F32 if tag == 0x32 else _F64
        if len(raw) != h * d * stored.itemsize or (tag != 0x32 and tag != 0x3A):
            return _decode_any(b)
    except (struct.error, IndexError, KeyError, UnicodeDecodeError):
        return _decode_any(b)  # raises the reason when it is not a record at all
    actions = np.frombuffer(raw, stored).reshape(h, d)
    if want is not stored:
        actions = actions.astype(want)
    return {"robot": robot, "episode": episode, "step": step, "actions": actions, "stride": stride, "t_ns": t_ns,
            "replay": replay != 0}


def _decode_any(b: bytes) -> dict:
    """Any field order (and unpacked repeated fields); unknown fields are skipped, as protobuf
    readers do."""
    n = len(b)
    pos = 0
    robot = episode = dtype = values = t_ns = None
    step = stride = 0
    replay = False
    shape: list[int] = []
    try:
        while pos < n:
            key, pos = _read_varint(b, pos)
            number, wire = key >> 3, key & 7
            if wire == 2:
                length, pos = _read_varint(b, pos)
                end = pos + length
                if end > n:
                    raise LogReadError("chunk record: a field runs past the message")
                if number == 6 or number == 7:
                    values = (b[pos:end], _F32 if number == 6 else _F64)
                elif number == 1:
                    robot = b[pos:end].decode()
                elif number == 2:
                    episode = b[pos:end].decode()
                elif number == 5:
                    dtype = b[pos:end].decode("ascii", "replace")
                elif number == 4:
                    shape += struct.unpack_from(f"<{length // 4}I", b, pos)
                pos = end
            elif wire == 0:
                value, pos = _read_varint(b, pos)
                if number == 10:
                    replay = bool(value)
            elif wire == 1:
                (value,) = struct.unpack_from("<Q", b, pos)
                pos += 8
                if number == 3:
                    step = value
                elif number == 8:
                    stride = value
                elif number == 9:
                    t_ns = value - (1 << 64) if value >= 1 << 63 else value
            elif wire == 5:
                if number == 4:
                    shape += struct.unpack_from("<I", b, pos)
                pos += 4
            else:
                raise LogReadError(f"chunk record: unsupported protobuf wire type {wire}")
    except (IndexError, struct.error):
        raise LogReadError("chunk record: cut inside a field") from None
    except UnicodeDecodeError as exc:
        raise LogReadError(f"chunk record: {exc}") from None
    return _record(robot, episode, step, shape, dtype, values, stride, t_ns, replay)


def _record(robot, episode, step, shape, dtype, values, stride, t_ns, replay) -> dict:
    """The record as the msgpack layout has it, after the array codec's checks."""
    want = _DTYPES.get(dtype)
    if want is None or values is None or len(shape) != 2 or robot is None or episode is None:
        raise LogReadError(f"chunk record: missing or bad fields (dtype {dtype!r}, shape {shape}, "
                           f"actions {'present' if values is not None else 'absent'})")
    raw, stored = values
    if len(raw) != shape[0] * shape[1] * stored.itemsize:
        raise LogReadError(f"chunk record: {len(raw)} bytes of actions do not fill the shape {shape}")
    actions = np.frombuffer(raw, stored).reshape(shape)
    if want != stored:
        actions = actions.astype(want)
    return {"robot": robot, "episode": episode, "step": step, "actions": actions, "stride": stride, "t_ns": t_ns,
            "replay": replay}


_STORED = (_F32, _F64)  # the compiled walk's codes of the stored dtypes (logs/_chunk_decode.c)


def chunk_views(blob: bytes, code: int, n: int, h: int, d: int) -> list[np.ndarray]:
    """The (h, d) action arrays of n chunk records stored back to back in ``blob`` (float32 for
    code 0, float64 for 1): what ``decode_chunk`` gives for each (read-only, over bytes), made in
    one numpy call for the compiled walk."""
    return list(np.frombuffer(blob, _STORED[code]).reshape(n, h, d))
