"""Wire helpers of the taps: websocket frames (RFC 6455) and msgpack maps, read on the side.

A tap relays the bytes of a connection as they come and reads them on the side:

- ``FrameScanner`` finds the frames of one direction of a websocket connection (after the
  HTTP handshake) and the data messages they make; ``unmask`` takes a client's mask off.
- ``top_level_fields`` returns a few top-level values of a msgpack map (an observation's
  ``prompt``, a response's ``actions``) and skips every other value in msgpack's C unpacker
  (images are never built or decoded). The caller validates what it read: arrays go through the
  project's one array codec (``actprobe.clients.msgpack_numpy.decode_array``: float dtypes only,
  sizes checked, no pickle). msgpack carries no code; an extension type is an inert ``ExtType``.

``append_entry`` is the one path that changes a payload (``tap openpi --annotate``): the map's
header gets a count one higher and one key/value pair is appended after the last entry; every
original byte of every entry is kept (no decode, no re-encode). Decoders that build a dict keep
the last of equal keys, so the appended entry wins should the server send a key of that name.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable

import msgpack
import numpy as np

_FIXMAP, _MAP16, _MAP32 = 0x80, 0xDE, 0xDF
OP_CONTINUATION, OP_TEXT, OP_BINARY, OP_CLOSE = 0x0, 0x1, 0x2, 0x8


def unmask(data: bytes | memoryview, key: bytes | None) -> bytes:
    """A websocket payload in the clear (RFC 6455 5.3: XOR with the 4-byte key, repeated)."""
    if key is None:
        return bytes(data)
    n = len(data)
    n4 = n // 4
    head = (np.frombuffer(data, np.uint32, n4) ^ np.frombuffer(key, np.uint32)[0]).tobytes()
    return head + bytes(b ^ key[i & 3] for i, b in enumerate(bytes(data[n4 * 4 :])))


def top_level_fields(payload: bytes, names: Iterable[str]) -> dict[str, Any]:
    """The values of the keys ``names`` (str or bytes keys) of the msgpack map ``payload``,
    decoding nothing else: the other values are skipped by msgpack's C unpacker, never built.
    Raises ``ValueError`` (or a msgpack error) if it is not a map."""
    wanted = set(names)
    wanted |= {n.encode() for n in list(wanted)}
    up = msgpack.Unpacker(raw=False, strict_map_key=False, max_buffer_size=max(len(payload), 1))
    up.feed(payload)
    count = up.read_map_header()  # ValueError if the payload is not a map
    out: dict[str, Any] = {}
    for _ in range(count):
        key = up.unpack()
        if isinstance(key, (str, bytes)) and key in wanted:
            out[key.decode("utf-8", "replace") if isinstance(key, bytes) else key] = up.unpack()
        else:
            up.skip()
    return out


def _map_count(payload: bytes) -> tuple[int, int]:
    head = payload[0]
    if _FIXMAP <= head <= _FIXMAP | 0x0F:
        return head & 0x0F, 1
    if head == _MAP16 and len(payload) >= 3:
        return int.from_bytes(payload[1:3], "big"), 3
    if head == _MAP32 and len(payload) >= 5:
        return int.from_bytes(payload[1:5], "big"), 5
    raise ValueError("the payload is not a msgpack map")


def _map_header(count: int) -> bytes:
    if count <= 15:
        return bytes((_FIXMAP | count,))
    if count <= 0xFFFF:
        return bytes((_MAP16,)) + count.to_bytes(2, "big")
    return bytes((_MAP32,)) + count.to_bytes(4, "big")


def append_entry(payload: bytes, key: str, value: Any) -> bytes:
    """``payload`` (a msgpack map) with ``key: value`` appended; ``ValueError`` if not a map."""
    if not payload:
        raise ValueError("an empty payload is not a msgpack map")
    count, head = _map_count(payload)
    if count >= 0xFFFFFFFF:
        raise ValueError("the map cannot take another entry")
    entry = msgpack.packb(key, use_bin_type=True) + msgpack.packb(value, use_bin_type=True)
    return b"".join((_map_header(count + 1), memoryview(payload)[head:], entry))


# ---- websocket frames -----------------------------------------------------------------------------

@dataclass
class Frame:
    """One frame as it was on the wire (``raw``) and where its payload lies in it."""

    fin: bool
    rsv: int
    opcode: int
    raw: bytes
    payload_at: int
    key: bytes | None

    def payload(self) -> bytes:
        """The frame's payload in the clear."""
        return unmask(memoryview(self.raw)[self.payload_at :], self.key)


@dataclass
class Message:
    """A complete data message: its opcode, its frames, and a view of its payload."""

    opcode: int
    frames: list[Frame]
    compressed: bool

    def payload(self) -> bytes:
        """The message's payload (all its fragments) in the clear."""
        if len(self.frames) == 1:
            return self.frames[0].payload()
        return b"".join(f.payload() for f in self.frames)


def encode_frame(opcode: int, payload: bytes, fin: bool = True) -> bytes:
    """An unmasked frame (what a server sends)."""
    n = len(payload)
    first = (0x80 if fin else 0) | opcode
    if n < 126:
        head = bytes((first, n))
    elif n < 1 << 16:
        head = bytes((first, 126)) + n.to_bytes(2, "big")
    else:
        head = bytes((first, 127)) + n.to_bytes(8, "big")
    return head + payload


class FrameScanner:
    """Frames of one direction of a websocket connection, fed as the bytes arrive."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self._fragments: list[Frame] = []

    def feed(self, data: bytes) -> list[Frame]:
        """The frames completed by ``data``, in order."""
        self._buf += data
        out = []
        pos = 0
        buf = self._buf
        while True:
            frame = self._frame_at(buf, pos)
            if frame is None:
                break
            out.append(frame)
            pos += len(frame.raw)
        if pos:
            del buf[:pos]
        return out

    @staticmethod
    def _frame_at(buf: bytearray, pos: int) -> Frame | None:
        if len(buf) - pos < 2:
            return None
        b0, b1 = buf[pos], buf[pos + 1]
        n = b1 & 0x7F
        at = pos + 2
        if n == 126:
            if len(buf) - at < 2:
                return None
            n, at = int.from_bytes(buf[at : at + 2], "big"), at + 2
        elif n == 127:
            if len(buf) - at < 8:
                return None
            n, at = int.from_bytes(buf[at : at + 8], "big"), at + 8
        key = None
        if b1 & 0x80:
            if len(buf) - at < 4:
                return None
            key, at = bytes(buf[at : at + 4]), at + 4
        if len(buf) - at < n:
            return None
        raw = bytes(buf[pos : at + n])
        return Frame(bool(b0 & 0x80), (b0 >> 4) & 0x7, b0 & 0x0F, raw, at - pos, key)

    def message(self, frame: Frame) -> Message | None:
        """The data message ``frame`` completes (None: a control frame, or more fragments due)."""
        if frame.opcode >= OP_CLOSE:
            return None
        if frame.opcode != OP_CONTINUATION:
            self._fragments = []
        self._fragments.append(frame)
        if not frame.fin:
            return None
        frames, self._fragments = self._fragments, []
        first = frames[0]
        if first.opcode == OP_CONTINUATION:
            return None  # a continuation with no start: not ours to judge, passed on as is
        return Message(first.opcode, frames, bool(first.rsv & 0x4))
