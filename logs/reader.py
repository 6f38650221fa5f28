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
from .chunk_proto import decode_chunk
from .errors import LogReadError
from .schema import CHUNK_MESSAGE_ENCODING, MCAP_MAGIC, TOPIC_CHUNK

_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression length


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
    what stopped it.
    """

    def __init__(self, path: str | Path, topics: Iterable[str] | None = None) -> None:
        self.path = Path(path)
        self.topics = None if topics is None else set(topics)
        self.truncated: bool | None = None
        self.error: str | None = None
        self.schemas: dict[int, Schema] = {}  # filled while reading

    def raw(self) -> Iterator[tuple[Schema | None, Channel, Message]]:
        """Undecoded (schema, channel, message) triples in file order."""
        for channel, sequence, log_time, publish_time, payload in self._messages():
            message = Message(channel.id, log_time, bytes(payload), publish_time, sequence)
            yield self.schemas.get(channel.schema_id), channel, message

    def __iter__(self) -> Iterator[Record]:
        for channel, _seq, log_time, publish_time, payload in self._messages():
            yield Record(channel.topic, log_time, publish_time, decode_message(channel, payload))

    def decoded(self) -> Iterator[tuple[str, dict]]:
        """(topic, decoded record) of every message on a wanted topic, without the times: the
        cheapest pass over a log (no ``Record`` per message), for the episode loader."""
        decode = decode_message
        for channel, _seq, _log_time, _publish_time, payload in self._messages():
            yield channel.topic, decode(channel, payload)

    def _messages(self) -> Iterator[tuple[Channel, int, int, int, memoryview]]:
        """(channel, sequence, log time, publish time, payload) of every message on a wanted topic."""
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
                yield from self._walk(f, size)
            except _Truncated as exc:
                self.truncated, self.error = True, str(exc)
            else:
                self.truncated = False

    def _walk(self, f: Any, size: int) -> Iterator[tuple[Channel, int, int, int, memoryview]]:
        # One flat loop (the records inside a chunk inlined): this is the offline pipeline's
        # reading speed, so no generator per chunk and no Message object per message.
        channels: dict[int, Channel] = {}
        wanted: dict[int, Channel] = {}  # channel id -> channel, only for the topics asked for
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
                opcode, length = unpack_head(view, pos)
                pos += head_size
                end = pos + length
                if opcode == MESSAGE:
                    channel_id, sequence, log_time, publish_time = unpack_msg(view, pos)
                    channel = wanted.get(channel_id)
                    if channel is not None:
                        yield channel, sequence, log_time, publish_time, view[pos + msg_size : end]
                    elif channel_id not in channels:
                        raise LogReadError(f"{self.path}: message on channel {channel_id}, which was never defined")
                elif opcode == Opcode.CHANNEL:
                    channel = Channel.read(ReadDataStream(BytesIO(view[pos:end])))
                    channels[channel.id] = channel
                    if self.topics is None or channel.topic in self.topics:
                        wanted[channel.id] = channel
                elif opcode == Opcode.SCHEMA:
                    schema = Schema.read(ReadDataStream(BytesIO(view[pos:end])))
                    self.schemas[schema.id] = schema
                pos = end


def iter_records(path: str | Path, topics: Iterable[str] | None = None) -> Iterator[Record]:
    """Decoded records of a finished or truncated log, in file order (optionally some topics)."""
    return iter(LogStream(path, topics))
