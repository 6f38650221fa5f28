"""Wire helpers of the taps: websocket frames (RFC 6455) and msgpack maps, read on the side.

A tap relays the bytes of a connection as they come and reads them on the side:

- ``FrameScanner`` finds the frames of one direction of a websocket connection (after the
  HTTP handshake) and the data messages they make, as slices of the chunks that were read.
- ``top_level_fields`` returns a few top-level values of a msgpack map (an observation's
  ``prompt``, a response's ``actions``): it walks the map from its headers and skips every other
  value, so images are never unmasked, copied or decoded (``View``: a client's payload stays
  masked, in the pieces it arrived in, and only the bytes read are unmasked). The caller validates what it read: arrays go through the
  project's one array codec (``actprobe.clients.msgpack_numpy.decode_array``: float dtypes only,
  sizes checked, no pickle). msgpack carries no code; an extension type is an inert ``ExtType``.

Reading costs a few µs a step (a frame, a msgpack value) on the tap's one event loop, whoever
sends: a frame of millions of one-byte values would stall every connection for seconds. So each
read may be given a ``Budget`` of steps; past it, ``OverBudget`` is raised and the caller stops
reading that connection (it is still relayed).

``append_entry`` is the one path that changes a payload (``tap openpi --annotate``): the map's
header gets a count one higher and one key/value pair is appended after the last entry; every
original byte of every entry is kept (no decode, no re-encode). Decoders that build a dict keep
the last of equal keys, so the appended entry wins should the server send a key of that name.
"""

from __future__ import annotations

import bisect
import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Iterable, Iterator

import msgpack
import numpy as np

from ..protocol import MSGPACK_LAYOUT

_FIXMAP, _MAP16, _MAP32 = 0x80, 0xDE, 0xDF
OP_CONTINUATION, OP_TEXT, OP_BINARY, OP_CLOSE = 0x0, 0x1, 0x2, 0x8


class OverBudget(Exception):
    """Reading would take more steps than the ``Budget`` has left."""


class Budget:
    """Steps of reading (a frame, a msgpack value) one connection may take: ``burst`` at once,
    refilled at ``rate`` a second (a token bucket)."""

    __slots__ = ("burst", "rate", "left", "at")

    def __init__(self, burst: float, rate: float) -> None:
        self.burst, self.rate, self.left, self.at = burst, rate, burst, time.monotonic()

    def refill(self, now: float) -> None:
        self.left = min(self.burst, self.left + (now - self.at) * self.rate)
        self.at = now

    def spend(self, steps: int) -> None:
        self.left -= steps
        if self.left < 0:
            raise OverBudget(f"reading took more than its budget of {self.burst:g} steps, {self.rate:g} a second")


@dataclass(frozen=True)
class TooBig:
    """What ``top_level_fields`` gives for a value over its ``max_value``: its encoded size, the
    value itself not read (never unmasked, copied or decoded)."""

    size: int


class View:
    """Payload bytes spread over parts (a frame's slices of the chunks it arrived in, or several
    fragments), read as one buffer without joining them. Each part is ``(buffer, mask)`` where
    ``mask`` is the 4-byte key already rotated to the part's offset in the payload, or None;
    masked bytes are unmasked only where read."""

    __slots__ = ("parts", "starts", "size")

    def __init__(self, parts: list[tuple[bytes | memoryview, bytes | None]]) -> None:
        self.parts = [(buf, None if key is None else key * 16) for buf, key in parts]  # keys to 64 bytes
        self.starts = []
        size = 0
        for buf, _key in parts:
            self.starts.append(size)
            size += len(buf)
        self.size = size

    @classmethod
    def of(cls, data: bytes | memoryview) -> "View":
        return cls([(data, None)])

    def read(self, pos: int, n: int) -> bytes:
        if pos < 0 or n < 0 or pos + n > self.size:
            raise ValueError("a msgpack value runs past the end of the payload")
        # The part holding ``pos`` by bisection: a scan from the first part made each read cost
        # the number of parts, and a frame sent a byte at a time is thousands of parts (a
        # review's one small frame held the tap's loop, every robot's traffic, for 6-10 s).
        if n == 0:
            return b""
        i = bisect.bisect_right(self.starts, pos) - 1
        buf, key = self.parts[i]
        base = self.starts[i]
        if pos + n <= base + len(buf):  # the common case: within one part
            return _clear(buf, key, pos - base, n)
        out = []
        while pos + n > base:
            lo, hi = max(pos, base), min(pos + n, base + len(buf))
            if lo < hi:
                out.append(_clear(buf, key, lo - base, hi - lo))
            i += 1
            if i == len(self.parts):
                break
            (buf, key), base = self.parts[i], self.starts[i]
        return b"".join(out)

    def __len__(self) -> int:
        return self.size


def _clear(buf: bytes | memoryview, key: bytes | None, pos: int, n: int) -> bytes:
    """``buf[pos:pos + n]`` unmasked by ``key`` (64 bytes: the part's rotated key, repeated)."""
    raw = bytes(buf[pos : pos + n])
    if key is None:
        return raw
    r = pos & 3
    if n > 4096:  # a big value (a long prompt): numpy, 4 bytes at a time, is far faster than Python's ints
        out = np.frombuffer(raw, np.uint8).copy()
        words = n & ~3
        out[:words].view(np.uint32)[:] ^= np.frombuffer(key[r : r + 4], np.uint32)[0]
        out[words:] ^= np.frombuffer(key[r : r + n - words], np.uint8)
        return out.tobytes()
    k = key[r : r + n] if n <= 60 else (key[r:] + key[:r]) * (n // 64 + 1)
    return (int.from_bytes(raw, "little") ^ int.from_bytes(k[:n], "little")).to_bytes(n, "little")


_LAYOUT = MSGPACK_LAYOUT
_KEY_HEADS = frozenset([*range(0xA0, 0xC0), 0xC4, 0xC5, 0xD9, 0xDA])  # str and bin keys


def _skip(view: View, pos: int, budget: Budget | None = None) -> int:
    """The position after the msgpack value at ``pos``: only headers and lengths are read, one
    step a value (``OverBudget`` before ``budget`` runs out)."""
    pending, size, read = 1, view.size, view.read
    limit, steps = (math.inf if budget is None else budget.left), 0
    while pending:
        steps += 1
        if steps > limit:
            budget.spend(steps)  # raises
        pending -= 1
        head = read(pos, min(9, size - pos))
        layout = _LAYOUT[head[0]]
        if layout is None:
            raise ValueError("0xc1 is not a msgpack type")
        width, n, per = layout
        if width:
            if len(head) < 1 + width:
                raise ValueError("a msgpack header runs past the end of the payload")
            n += int.from_bytes(head[1 : 1 + width], "big")
        pos += 1 + width
        if per:
            pending += n * per
        else:
            pos += n
        if pos > size:
            raise ValueError("a msgpack value runs past the end of the payload")
    if budget is not None:
        budget.spend(steps)
    return pos


def _map_count(view: View) -> tuple[int, int]:
    head = view.read(0, min(5, view.size))
    if _FIXMAP <= head[0] <= _FIXMAP | 0x0F:
        return head[0] & 0x0F, 1
    if head[0] == _MAP16 and len(head) >= 3:
        return int.from_bytes(head[1:3], "big"), 3
    if head[0] == _MAP32 and len(head) >= 5:
        return int.from_bytes(head[1:5], "big"), 5
    raise ValueError("the payload is not a msgpack map")


def top_level_fields(payload: bytes | memoryview | View, names: Iterable[str], budget: Budget | None = None,
                     max_value: int | None = None) -> dict[str, Any]:
    """The values of the keys ``names`` (str or bytes keys) of the msgpack map ``payload``. The
    map's structure is walked from its headers: every other value is skipped, never unmasked,
    copied or decoded, and so is a named value over ``max_value`` bytes (``TooBig`` instead).
    ``ValueError`` if the payload is not a well-formed map; ``OverBudget`` if the walk would take
    more steps than ``budget`` has."""
    view = payload if isinstance(payload, View) else View.of(payload)
    if not view.size:
        raise ValueError("an empty payload is not a msgpack map")
    wanted = set(names)
    wanted |= {n.encode() for n in list(wanted)}
    count, pos = _map_count(view)
    out: dict[str, Any] = {}
    for _ in range(count):
        key_end = _skip(view, pos, budget)
        value_end = _skip(view, key_end, budget)
        if key_end - pos <= 256 and view.read(pos, 1)[0] in _KEY_HEADS:
            key = msgpack.unpackb(view.read(pos, key_end - pos), raw=False)
            if key in wanted:
                text = key.decode("utf-8", "replace") if isinstance(key, bytes) else key
                size = value_end - key_end
                out[text] = TooBig(size) if max_value is not None and size > max_value else \
                    msgpack.unpackb(view.read(key_end, size), raw=False, strict_map_key=False)
        pos = value_end
    return out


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
    count, head = _map_count(View.of(payload))
    if count >= 0xFFFFFFFF:
        raise ValueError("the map cannot take another entry")
    entry = msgpack.packb(key, use_bin_type=True) + msgpack.packb(value, use_bin_type=True)
    return b"".join((_map_header(count + 1), memoryview(payload)[head:], entry))


# ---- websocket frames -----------------------------------------------------------------------------

@dataclass
class Frame:
    """One frame: its header fields and its bytes as they arrived (slices of the chunks read)."""

    fin: bool
    rsv: int
    opcode: int
    parts: list[memoryview]  # the frame's bytes, header included
    header: int              # header length
    key: bytes | None

    @property
    def raw(self) -> bytes:
        """The frame as it was on the wire."""
        return self.parts[0].tobytes() if len(self.parts) == 1 else b"".join(self.parts)

    def view_parts(self) -> list[tuple[memoryview, bytes | None]]:
        out, skip, offset = [], self.header, 0
        for part in self.parts:
            if skip >= len(part):
                skip -= len(part)
                continue
            piece = part[skip:]
            skip = 0
            key = None if self.key is None else self.key[offset & 3 :] + self.key[: offset & 3]
            out.append((piece, key))
            offset += len(piece)
        return out


@dataclass
class Message:
    """A complete data message: its opcode and frames."""

    opcode: int
    frames: list[Frame]
    compressed: bool

    def view(self) -> View:
        """The message's payload (all its fragments), unmasked only where read."""
        return View([vp for f in self.frames for vp in f.view_parts()])

    def payload(self) -> bytes:
        """The whole payload in the clear (server frames: unmasked already)."""
        v = self.view()
        return v.read(0, v.size)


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


# The most fragments a message read may have: each held fragment costs a few hundred bytes of
# objects whatever its payload, so empty fragments (6 bytes each on the wire, 18,000 a second
# within the reading budget) grew a tap by 8 MB a second, never reaching a bytes limit.
MAX_FRAGMENTS = 4096


# Chunks of fewer bytes than this are joined to the one before while it is as small (at most a
# copy of twice this per chunk): what a frame holds then costs at most some 20 % more than its bytes.
SMALL_CHUNK = 1024


class FrameScanner:
    """Frames of one direction of a websocket connection, fed the chunks as they arrive; a frame
    is a list of slices of those chunks (nothing is joined or copied)."""

    def __init__(self, limit: int | None = None) -> None:
        self._chunks: deque[memoryview] = deque()
        self._size = 0
        self._fragments: list[Frame] = []
        self._fragment_bytes = 0  # payload bytes of ``_fragments``
        self.limit = limit  # payload bytes a message may have (None: any); over it, ``OverBudget``

    def feed(self, data: bytes, budget: Budget | None = None) -> Iterator[Frame]:
        """Take ``data``; the frames it completes, in order, one step of ``budget`` each
        (``OverBudget`` leaves the frames not yielded in ``rest()``)."""
        if data:
            last = self._chunks[-1] if self._chunks else None
            if len(data) < SMALL_CHUNK and last is not None and len(last) < SMALL_CHUNK:
                # joined to the last small one: a chunk held costs some 200 bytes of objects, so
                # a frame trickled a byte at a time took 60 times its size in memory
                self._chunks[-1] = memoryview(last.tobytes() + data)
            else:
                self._chunks.append(memoryview(data))
            self._size += len(data)
        return self._frames(budget)

    def _frames(self, budget: Budget | None) -> Iterator[Frame]:
        while self._size >= 2:
            if budget is not None:
                budget.spend(1)
            frame = self._next()
            if frame is None:
                return
            yield frame

    def rest(self) -> bytes:
        """The bytes fed and not yielded as frames, taken out of the scanner."""
        out = b"".join(self._chunks)
        self._chunks.clear()
        self._size = 0
        self._fragments, self._fragment_bytes = [], 0
        return out

    def _peek(self, n: int) -> bytes:
        out = b""
        for chunk in self._chunks:
            out += chunk[: n - len(out)].tobytes()
            if len(out) >= n:
                break
        return out

    def _take(self, n: int) -> list[memoryview]:
        parts = []
        self._size -= n
        while n:
            chunk = self._chunks[0]
            if len(chunk) <= n:
                parts.append(self._chunks.popleft())
                n -= len(chunk)
            else:
                parts.append(chunk[:n])
                self._chunks[0] = chunk[n:]
                n = 0
        return parts

    def _next(self) -> Frame | None:
        head = self._peek(14)
        if len(head) < 2:
            return None
        b0, b1 = head[0], head[1]
        n, at = b1 & 0x7F, 2
        if n == 126:
            if len(head) < 4:
                return None
            n, at = int.from_bytes(head[2:4], "big"), 4
        elif n == 127:
            if len(head) < 10:
                return None
            n, at = int.from_bytes(head[2:10], "big"), 10
        key = None
        if b1 & 0x80:
            if len(head) < at + 4:
                return None
            key, at = head[at : at + 4], at + 4
        held = self._fragment_bytes if b0 & 0x0F == OP_CONTINUATION else 0
        if self.limit is not None and held + n > self.limit:  # never hold more than a read may
            raise OverBudget(f"a websocket message of over {self.limit} bytes is not held for reading")
        if b0 & 0x0F == OP_CONTINUATION and len(self._fragments) >= MAX_FRAGMENTS:
            raise OverBudget(f"a websocket message of over {MAX_FRAGMENTS} fragments is not held for reading")
        if self._size < at + n:
            return None
        return Frame(bool(b0 & 0x80), (b0 >> 4) & 0x7, b0 & 0x0F, self._take(at + n), at, key)

    def message(self, frame: Frame) -> Message | None:
        """The data message ``frame`` completes (None: a control frame, or more fragments due)."""
        if frame.opcode >= OP_CLOSE:
            return None
        if frame.opcode != OP_CONTINUATION:
            self._fragments, self._fragment_bytes = [], 0
        self._fragments.append(frame)
        self._fragment_bytes += sum(map(len, frame.parts)) - frame.header
        if not frame.fin:
            return None
        frames, self._fragments, self._fragment_bytes = self._fragments, [], 0
        first = frames[0]
        if first.opcode == OP_CONTINUATION:
            return None  # a continuation with no start: not ours to judge, passed on as is
        return Message(first.opcode, frames, bool(first.rsv & 0x4))
