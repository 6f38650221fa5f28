"""Reading the sidecar's MCAP logs, finished or not.

A sidecar that was killed (or is still running) leaves a file with no summary and possibly a
half-written chunk at the end. ``mcap.reader.make_reader`` wants the summary, so everything here
streams the file front to back and treats the first unreadable record as the end of the data:
what came before it is kept, the rest is reported as truncated. Chunk CRCs are checked so a torn
or garbage tail is never decoded as data.

``mcap``'s ``NonSeekingReader(...).iter_messages(log_time_order=False)`` streams such files too,
but parses every field with a Python call (message indexes included) and reads about 60,000
chunks/s of a sidecar log. ``LogStream`` walks the records itself with ``struct`` (skipping the
indexes it does not need) and still uses the ``mcap`` record classes for schemas and channels, so
training from logs is not held back by the reader.

- ``iter_records(path)``: decoded messages (JSON objects; chunk records as one dict whatever their
  layout: protobuf ``actprobe.Chunk`` (``chunk_proto.py``), or msgpack in logs written before it,
  its arrays decoded by the project's one array codec, ``actprobe.clients.msgpack_numpy``; both
  refuse any dtype but float16/32/64 and any data whose length does not match its shape);
- ``LogStream(path).raw()``: undecoded (schema, channel, message) triples, for ``recover`` and
  ``summarize``.

Chunks are lz4 (what the sidecar writes) or zstd (what ``mcap`` tools such as ``mcap compress``
write by default), so a log rewritten by those tools stays readable.
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from io import BytesIO
from pathlib import Path
from typing import Any, Iterable, Iterator, NamedTuple

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Message, Schema
from mcap.well_known import MessageEncoding

from ..clients.msgpack_numpy import DecodeError, unpackb
from .chunk_proto import chunk_views, decode_chunk
from .errors import LogReadError
from .schema import CHUNK_MESSAGE_ENCODING, MCAP_MAGIC, TOPIC_CHUNK

try:
    from . import _chunk_decode
except ImportError:  # installed without a C compiler: the Python walk reads every record
    _chunk_decode = None

_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression length


# What _walk yields: raw (channel, sequence, log time, publish time, payload) tuples, (topic,
# decoded record) pairs, Records, or pairs with the compiled walk's chunk records by episode.
_RAW, _PAIRS, _RECORDS, _GROUPS = 0, 1, 2, 3
# The compiled walk's kind of a channel id (logs/_chunk_decode.c): never defined, not wanted,
# wanted and decoded in Python, wanted and a protobuf chunk record.
_UNDEFINED, _SKIP, _PYTHON, _CHUNK = 0, 1, 2, 3


def compiled_available() -> bool:
    """Whether the compiled walk (``logs/_chunk_decode.c``) was built on this install."""
    return _chunk_decode is not None


class _Truncated(Exception):
    """The readable data ends here; the message says how the file ends."""


def _opcode_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower()
    except ValueError:
        return f"unknown (opcode {opcode:#x})"


def _chunk_data(body: bytes) -> memoryview:
    """The records inside one chunk record, decompressed, after checking its CRC."""
    start, end, uncompressed_size, crc, name_length = _CHUNK_HEAD.unpack_from(body)
    offset = _CHUNK_HEAD.size
    compression = bytes(body[offset : offset + name_length]).decode()
    offset += name_length + 8  # the u64 length of the records that follow
    data = body[offset:]
    try:
        if compression == "lz4":
            data = lz4.frame.decompress(data)
        elif compression == "zstd":
            data = zstandard.decompress(data, uncompressed_size)
        elif compression:
            raise LogReadError(f"unsupported chunk compression {compression!r}")
    except (RuntimeError, zstandard.ZstdError) as exc:  # lz4 raises RuntimeError
        raise _Truncated(f"unreadable chunk ({exc})") from None
    if crc and zlib.crc32(data) != crc:
        raise _Truncated("chunk CRC mismatch")
    return memoryview(data)


class Record(NamedTuple):  # a tuple: built once per message, so it must be cheap
    topic: str
    log_time: int  # sidecar wall clock, ns
    publish_time: int  # sender's t_ns when it sent one, else log_time
    data: dict


def decode_message(channel: Channel, data: bytes | memoryview) -> dict:
    """One message's record: JSON, a protobuf chunk, or msgpack whose arrays pass the array
    codec's checks (the chunks of older logs)."""
    if channel.message_encoding == MessageEncoding.JSON:
        return json.loads(bytes(data))
    if channel.message_encoding == CHUNK_MESSAGE_ENCODING and channel.topic == TOPIC_CHUNK:
        return decode_chunk(data)
    if channel.message_encoding == MessageEncoding.MessagePack:
        try:
            return unpackb(data)
        except DecodeError as exc:  # a CRC-checked record that is not ours: a foreign or corrupt file
            raise LogReadError(f"topic {channel.topic}: {exc.message}") from None
    raise LogReadError(f"topic {channel.topic}: unsupported message encoding {channel.message_encoding!r}")


class LogStream:
    """One front-to-back pass over a log file that ends cleanly where the readable data ends.

    After the pass, ``truncated`` says whether the file ended early (no footer) and ``error``
    what stopped it. ``compiled=False`` reads every record through the Python walk (the
    definition of every result and error; the compiled walk, when built, takes the common
    records of a chunk and hands the rest to it).
    """

    def __init__(self, path: str | Path, topics: Iterable[str] | None = None, compiled: bool = True) -> None:
        self.path = Path(path)
        self.topics = None if topics is None else set(topics)
        self.compiled = compiled and _chunk_decode is not None
        self.truncated: bool | None = None
        self.error: str | None = None
        self.schemas: dict[int, Schema] = {}  # filled while reading

    def raw(self) -> Iterator[tuple[Schema | None, Channel, Message]]:
        """Undecoded (schema, channel, message) triples in file order."""
        for channel, sequence, log_time, publish_time, payload in self._messages(_RAW):
            message = Message(channel.id, log_time, bytes(payload), publish_time, sequence)
            yield self.schemas.get(channel.schema_id), channel, message

    def __iter__(self) -> Iterator[Record]:
        return self._messages(_RECORDS)

    def decoded(self) -> Iterator[tuple[str, dict]]:
        """(topic, decoded record) of every message on a wanted topic, without the times: the
        cheapest pass over a log (no ``Record`` per message), for the episode loader."""
        return self._messages(_PAIRS)

    def grouped(self) -> Iterator[tuple[str | None, Any]]:
        """``decoded()``, except that the chunk records the compiled walk takes arrive grouped by
        episode, as ``(None, (groups, order))`` (``_chunk_decode.walk_groups``: one tuple
        ``(robot, episode, first step, steps, strides, replays, actions)`` per episode, ``steps``
        and ``replays`` None when the steps run first, first + 1, ... with no replay; ``order``
        the int32 group of each record in file order), so the episode loader takes an episode's
        chunks in one piece. Records the Python walk reads (all of them with ``compiled=False``)
        come as ``decoded()`` gives them, in file order with the groups."""
        return self._messages(_GROUPS)

    def _messages(self, mode: int) -> Iterator[Any]:
        """What ``mode`` asks for (see ``_RAW``) of every message on a wanted topic."""
        self.schemas = {}
        with self.path.open("rb") as f:
            magic = f.read(len(MCAP_MAGIC))
            if magic != MCAP_MAGIC:
                if MCAP_MAGIC.startswith(magic):  # empty, or cut inside the magic: killed at once
                    self.truncated, self.error = True, "cut before the first record" if magic else "empty file"
                    return
                raise LogReadError(f"{self.path}: not an MCAP file")
            size = os.fstat(f.fileno()).st_size
            try:
                yield from self._walk(f, size, mode)
            except _Truncated as exc:
                self.truncated, self.error = True, str(exc)
            else:
                self.truncated = False

    def _walk(self, f: Any, size: int, mode: int) -> Iterator[Any]:
        # One flat loop (the records inside a chunk inlined): this is the offline pipeline's
        # reading speed, so no generator per chunk and no Message object per message. When the
        # compiled walk is there, it takes a chunk's common records (messages on unwanted
        # channels, protobuf chunk records as the sidecar lays them out) in one call and stops
        # at the first other record, which this loop handles before calling it again.
        channels: dict[int, Channel] = {}
        wanted: dict[int, Channel] = {}  # channel id -> channel, only for the topics asked for
        walk = _chunk_decode.walk if self.compiled and mode != _RAW else None
        grouped = mode == _GROUPS
        walk_groups = _chunk_decode.walk_groups if walk is not None else None
        pairs = mode == _PAIRS or grouped
        kinds = bytearray(65536)  # channel id -> _UNDEFINED, ... (for the compiled walk)
        record_type = Record if mode == _RECORDS else None
        decode = decode_message
        head_size, unpack_head = _RECORD_HEAD.size, _RECORD_HEAD.unpack_from
        msg_size, unpack_msg = _MESSAGE_HEAD.size, _MESSAGE_HEAD.unpack_from
        MESSAGE, CHUNK = Opcode.MESSAGE, Opcode.CHUNK
        while True:
            head = f.read(head_size)
            if len(head) < head_size:
                raise _Truncated("no footer" if not head else "cut inside a record header")
            opcode, length = unpack_head(head)
            if length > size - f.tell():
                raise _Truncated(f"cut inside a {_opcode_name(opcode)} record")
            if opcode == Opcode.FOOTER:
                f.seek(length, os.SEEK_CUR)
                if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                    raise _Truncated("cut inside the closing magic")
                return
            if opcode in (Opcode.MESSAGE_INDEX, Opcode.CHUNK_INDEX):
                f.seek(length, os.SEEK_CUR)
                continue
            body = f.read(length)
            if opcode == CHUNK:
                view = _chunk_data(body)
                pos, total = 0, len(view)
            else:  # a record outside any chunk: the same loop over one record
                view = memoryview(head + body)
                pos, total = 0, len(view)
            while pos < total:
                if walk is not None:
                    if grouped:
                        groups, order, pos = walk_groups(view, pos, kinds, chunk_views)
                        if groups:
                            yield None, (groups, order)
                    else:
                        items, pos = walk(view, pos, kinds, TOPIC_CHUNK, record_type, chunk_views)
                        if items:
                            yield from items
                    if pos >= total:
                        break
                opcode, length = unpack_head(view, pos)
                pos += head_size
                end = pos + length
                if opcode == MESSAGE:
                    channel_id, sequence, log_time, publish_time = unpack_msg(view, pos)
                    channel = wanted.get(channel_id)
                    if channel is not None:
                        payload = view[pos + msg_size : end]
                        if pairs:
                            yield channel.topic, decode(channel, payload)
                        elif mode == _RECORDS:
                            yield Record(channel.topic, log_time, publish_time, decode(channel, payload))
                        else:
                            yield channel, sequence, log_time, publish_time, payload
                    elif channel_id not in channels:
                        raise LogReadError(f"{self.path}: message on channel {channel_id}, which was never defined")
                elif opcode == Opcode.CHANNEL:
                    channel = Channel.read(ReadDataStream(BytesIO(view[pos:end])))
                    channels[channel.id] = channel
                    if self.topics is None or channel.topic in self.topics:
                        wanted[channel.id] = channel
                        chunk = channel.message_encoding == CHUNK_MESSAGE_ENCODING and channel.topic == TOPIC_CHUNK
                        kinds[channel.id] = _CHUNK if chunk else _PYTHON
                    elif kinds[channel.id] == _UNDEFINED:  # (a wanted channel redefined stays wanted)
                        kinds[channel.id] = _SKIP
                elif opcode == Opcode.SCHEMA:
                    schema = Schema.read(ReadDataStream(BytesIO(view[pos:end])))
                    self.schemas[schema.id] = schema
                pos = end


def iter_records(path: str | Path, topics: Iterable[str] | None = None, compiled: bool = True) -> Iterator[Record]:
    """Decoded records of a finished or truncated log, in file order (optionally some topics);
    ``compiled=False``: through the Python walk only (see ``LogStream``)."""
    return iter(LogStream(path, topics, compiled))