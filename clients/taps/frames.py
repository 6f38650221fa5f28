"""Reading and extending msgpack frames without re-encoding them (the taps' wire helpers).

A tap forwards every frame as it came. What it needs from a frame is a few top-level values of
a map (an observation's ``prompt``, a response's ``actions``); ``top_level_fields`` reads those
and *skips* every other value (images are never built, copied or checked), and the caller
validates what it read: arrays go through the project's one array codec
(``actprobe.clients.msgpack_numpy.decode_array``: float dtypes only, sizes checked, no pickle).
msgpack itself carries no code, and an extension type is returned as an inert ``ExtType``.

``append_entry`` is the one path that changes a frame (``tap openpi --annotate``): the map's
header gets a count one higher and one key/value pair is appended after the last entry; every
original byte of every entry is kept as it was (no decode, no re-encode of the response).
Decoders that build a dict keep the last of equal keys, so the appended entry wins should the
server already send a key of that name.
"""

from __future__ import annotations

from typing import Any, Iterable

import msgpack

_FIXMAP, _MAP16, _MAP32 = 0x80, 0xDE, 0xDF


def top_level_fields(frame: bytes, names: Iterable[str]) -> dict[str, Any]:
    """The values of the keys ``names`` (str or bytes keys) of the msgpack map ``frame``,
    decoding nothing else. Raises ``ValueError`` (or a msgpack error) if it is not a map."""
    wanted = set(names)
    wanted |= {n.encode() for n in list(wanted)}
    up = msgpack.Unpacker(raw=False, strict_map_key=False, max_buffer_size=max(len(frame), 1))
    up.feed(frame)
    count = up.read_map_header()  # ValueError if the frame is not a map
    out: dict[str, Any] = {}
    for _ in range(count):
        key = up.unpack()
        if isinstance(key, (str, bytes)) and key in wanted:
            out[key.decode("utf-8", "replace") if isinstance(key, bytes) else key] = up.unpack()
        else:
            up.skip()
    return out


def _map_header(count: int) -> bytes:
    if count <= 15:
        return bytes((_FIXMAP | count,))
    if count <= 0xFFFF:
        return bytes((_MAP16,)) + count.to_bytes(2, "big")
    return bytes((_MAP32,)) + count.to_bytes(4, "big")


def append_entry(frame: bytes, key: str, value: Any) -> bytes:
    """``frame`` (a msgpack map) with ``key: value`` appended; ``ValueError`` if not a map."""
    if not frame:
        raise ValueError("an empty frame is not a msgpack map")
    head = frame[0]
    if _FIXMAP <= head <= _FIXMAP | 0x0F:
        count, body = head & 0x0F, memoryview(frame)[1:]
    elif head == _MAP16 and len(frame) >= 3:
        count, body = int.from_bytes(frame[1:3], "big"), memoryview(frame)[3:]
    elif head == _MAP32 and len(frame) >= 5:
        count, body = int.from_bytes(frame[1:5], "big"), memoryview(frame)[5:]
    else:
        raise ValueError("the frame is not a msgpack map")
    if count >= 0xFFFFFFFF:
        raise ValueError("the map cannot take another entry")
    entry = msgpack.packb(key, use_bin_type=True) + msgpack.packb(value, use_bin_type=True)
    return b"".join((_map_header(count + 1), body, entry))
