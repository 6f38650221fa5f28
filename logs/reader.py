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

A damaged or hostile file: a chunk that cannot be read (cut, shorter than its header, failing
to decompress, decompressing to more than its stated size, failing its CRC) ends the readable
data like a cut file (``truncated``, with the reason in ``error``); anything else a sidecar log
cannot hold is ``LogReadError``: a record that runs past its chunk or is shorter than its header,
a record inside a chunk that is not a schema, channel or message, an unreadable schema or channel
record, a JSON record that does not parse (or nests past the parser's depth), a chunk record
that is neither protobuf nor msgpack or lacks its fields, a compressed chunk stating
more than ``MAX_CHUNK_BYTES`` uncompressed or a ratio over ``MAX_CHUNK_RATIO``, a record (a chunk,
or a message outside one) larger than such a chunk. No size field is trusted for an allocation:
a record is read only within those bounds, a chunk decompressed into at most its stated size, and
the records the reader does not use (attachments, indexes, ...) are skipped unread.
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
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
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
CHUNK_DECODE_API = 2  # what this module reads of walk_groups (logs/_chunk_decode.c's CHUNK_DECODE_API)
if _chunk_decode is not None and getattr(_chunk_decode, "API", 1) != CHUNK_DECODE_API:
    # a build left from an older tree (an editable install not rebuilt): the Python walk, with a word
    import logging as _logging

    _logging.getLogger(__name__).warning(
        "logs/_chunk_decode was built from another version of the code (API %s, this code reads %s): "
        "reading logs without it; rebuild it (pip install -e ., or python setup.py build_ext --inplace)",
        getattr(_chunk_decode, "API", 1), CHUNK_DECODE_API)
    _chunk_decode = None

_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression length
# The largest chunk read (uncompressed). The sidecar closes its chunks at 256 KiB plus one message
# (at most max_payload, 1 MiB by default) and mcap tools write 1 to 4 MiB; a chunk stating more
# is refused (LogReadError) rather than allocated.
MAX_CHUNK_BYTES = 64 * 2**20
# The largest compression ratio read. A log's records hold times, counters and float actions: lz4
# cannot pass 255:1 and zstd keeps logs near 2-10:1, while a bomb of repeated records reaches
# 30,000:1 and would cost minutes of parsing per kilobyte of file.
MAX_CHUNK_RATIO = 1000
# Unread bytes past where reading stopped that a killed sidecar's cut tail cannot explain: the
# writer's chunks are 256 KiB uncompressed (mcap_writer.CHUNK_BYTES), so a cut tail is less.
SUSPECT_UNREAD_BYTES = 1 << 20
# The largest record read into memory: a chunk of MAX_CHUNK_BYTES that did not compress (lz4 and
# zstd add well under 1 % then), with its header.
_MAX_RECORD_BYTES = MAX_CHUNK_BYTES + MAX_CHUNK_BYTES // 64 + 4096


# What _walk yields: raw (channel, sequence, log time, publish time, payload) tuples, (topic,
# decoded record) pairs, Records, or pairs with the compiled walk's chunk records by episode.
_RAW, _PAIRS, _RECORDS, _GROUPS = 0, 1, 2, 3
# The compiled walk's kind of a channel id (logs/_chunk_decode.c): never defined, not wanted,
# wanted and decoded in Python, wanted and a protobuf chunk record.
_UNDEFINED, _SKIP, _PYTHON, _CHUNK = 0, 1, 2, 3


_READ = frozenset((Opcode.CHUNK, Opcode.MESSAGE, Opcode.CHANNEL, Opcode.SCHEMA))  # the top-level records read


def compiled_available() -> bool:
    """Whether the compiled walk (``logs/_chunk_decode.c``) was built on this install."""
    return _chunk_decode is not None


class _Truncated(Exception):
    """The readable data ends here; the message says how the file ends. ``whole``: a record that
    is all there failed its checks (a chunk's CRC or decompression), which a killed writer's cut
    tail cannot leave (it ends inside a record): damage, or a torn write at a power loss."""

    def __init__(self, message: str, whole: bool = False) -> None:
        super().__init__(message)
        self.whole = whole


def _opcode_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower()
    except ValueError:
        return f"unknown (opcode {opcode:#x})"


def _chunk_data(body: bytes) -> memoryview:
    """The records inside one chunk record, decompressed, after checking its CRC."""
    if len(body) < _CHUNK_HEAD.size:
        raise _Truncated("unreadable chunk (shorter than its header)", whole=True)
    start, end, uncompressed_size, crc, name_length = _CHUNK_HEAD.unpack_from(body)
    offset = _CHUNK_HEAD.size
    compression = bytes(body[offset : offset + name_length])
    offset += name_length + 8  # the u64 length of the records that follow
    data = body[offset:]
    if compression in (b"lz4", b"zstd"):
        data = _decompress(compression, data, uncompressed_size)
    elif compression:
        raise LogReadError(f"unsupported chunk compression {compression.decode('utf-8', 'replace')!r}")
    if crc and zlib.crc32(data) != crc:
        raise _Truncated("chunk CRC mismatch", whole=True)
    return memoryview(data)


def _decompress(compression: bytes, data: bytes, uncompressed_size: int) -> bytes:
    """A chunk's records, never more than its stated size: that size is checked against
    ``MAX_CHUNK_BYTES`` first, and the content size in an lz4 or zstd frame header is not trusted
    for an allocation, so a small hostile file cannot claim or expand to gigabytes (a zip bomb)."""
    if uncompressed_size > MAX_CHUNK_BYTES:
        raise LogReadError(f"a chunk of {uncompressed_size} bytes uncompressed: over the reader's limit of "
                           f"{MAX_CHUNK_BYTES} (reader.MAX_CHUNK_BYTES)")
    if uncompressed_size > MAX_CHUNK_RATIO * len(data) + 4096:
        raise LogReadError(f"a chunk of {len(data)} bytes that states {uncompressed_size} uncompressed: more than "
                           f"the reader's limit of {MAX_CHUNK_RATIO}:1 (reader.MAX_CHUNK_RATIO)")
    try:
        if compression == b"lz4":  # lz4 raises RuntimeError
            decompressor = lz4.frame.LZ4FrameDecompressor()
            out = decompressor.decompress(data, max_length=uncompressed_size + 1)
            complete = decompressor.eof
        else:
            size = zstandard.get_frame_parameters(data).content_size
            if size != zstandard.CONTENTSIZE_UNKNOWN and size > uncompressed_size:
                out, complete = b"", False  # more than the chunk may hold: not decompressed at all
            else:  # (a size the frame does not state: zstandard stops, with an error, at max_output_size)
                out = zstandard.ZstdDecompressor().decompress(data, max_output_size=uncompressed_size)
                complete = True
    except (RuntimeError, zstandard.ZstdError) as exc:
        raise _Truncated(f"unreadable chunk ({exc})", whole=True) from None
    if not complete or len(out) > uncompressed_size:
        raise _Truncated("unreadable chunk (its data is not the size its record states)", whole=True)
    return out


def _read_record(kind: type[Channel] | type[Schema], body: memoryview, path: Path) -> Any:
    """A channel or schema record through ``mcap``'s class, whose errors on a malformed record
    (its own EndOfFile, struct.error, UnicodeDecodeError) become ``LogReadError``."""
    try:
        return kind.read(ReadDataStream(BytesIO(body)))
    except (McapError, struct.error, ValueError) as exc:  # (UnicodeDecodeError is a ValueError)
        reason = str(exc)[:80] or type(exc).__name__
        raise LogReadError(f"{path}: an unreadable {kind.__name__.lower()} record ({reason})") from None


def _json(channel: Channel, data: bytes | memoryview) -> Any:
    """A JSON message; not JSON (or UTF-8), or nested past the parser's depth, is ``LogReadError``."""
    try:
        return json.loads(bytes(data))
    except (ValueError, RecursionError) as exc:  # (JSONDecodeError and UnicodeDecodeError are ValueErrors)
        raise LogReadError(f"topic {channel.topic}: a record that is not JSON ({type(exc).__name__}: "
                           f"{str(exc)[:80]})") from None


class Record(NamedTuple):  # a tuple: built once per message, so it must be cheap
    topic: str
    log_time: int  # sidecar wall clock, ns
    publish_time: int  # sender's t_ns when it sent one, else log_time
    data: dict


def decode_message(channel: Channel, data: bytes | memoryview) -> dict:
    """One message's record: JSON, a protobuf chunk, or msgpack whose arrays pass the array
    codec's checks (the chunks of older logs)."""
    if channel.topic == TOPIC_CHUNK and channel.message_encoding not in (CHUNK_MESSAGE_ENCODING,
                                                                          MessageEncoding.MessagePack):
        # (the readers of chunk records take the fields decode_chunk gives as checked)
        raise LogReadError(f"topic {TOPIC_CHUNK}: a chunk record in {channel.message_encoding!r}: chunks are "
                           f"protobuf ({CHUNK_MESSAGE_ENCODING!r}), or msgpack in logs written before it")
    if channel.message_encoding == MessageEncoding.JSON:
        return _json(channel, data)
    if channel.message_encoding == CHUNK_MESSAGE_ENCODING and channel.topic == TOPIC_CHUNK:
        return decode_chunk(data)
    if channel.message_encoding == MessageEncoding.MessagePack:
        try:
            record = unpackb(data)
        except DecodeError as exc:  # a CRC-checked record that is not ours: a foreign or corrupt file
            raise LogReadError(f"topic {channel.topic}: {exc.message}") from None
        if channel.topic == TOPIC_CHUNK:
            _check_msgpack_chunk(record)
        return record
    raise LogReadError(f"topic {channel.topic}: unsupported message encoding {channel.message_encoding!r}")


_CHUNK_FIELDS = {"robot": str, "episode": str, "step": int, "stride": int, "replay": bool, "actions": np.ndarray}


def _check_msgpack_chunk(record: Any) -> None:
    """A chunk record of the msgpack layout (older logs) has the fields and types that
    ``decode_chunk`` gives the protobuf one (so readers of chunk records need not check them);
    anything else is ``LogReadError``, as a protobuf record with bad fields is."""
    bad = not isinstance(record, dict) or any(type(record.get(k)) is not t for k, t in _CHUNK_FIELDS.items())
    if bad or record["step"] < 0 or record["stride"] < 0 or record["actions"].ndim != 2 \
            or not (record.get("t_ns") is None or type(record["t_ns"]) is int):
        raise LogReadError(f"topic {TOPIC_CHUNK}: a msgpack chunk record with missing or mistyped fields")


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
        self.size: int | None = None  # the file's size, and where reading stopped when truncated
        self.stopped_at: int | None = None
        self._whole_record_failed = False
        self._ends_finished = False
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
        ``(robot, episode, first step, steps, strides, replays, actions, zeros)`` per episode,
        ``steps`` and ``replays`` None when the steps run first, first + 1, ... with no replay,
        ``zeros`` the t_ns of its step-0 records (None when it has none); ``order``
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
            size = self.size = os.fstat(f.fileno()).st_size
            try:
                yield from self._walk(f, size, mode)
            except LogReadError as exc:  # every one names the file (a folder's reader must say which)
                if str(exc).startswith(f"{self.path}: "):
                    raise
                raise LogReadError(f"{self.path}: {exc}") from None
            except _Truncated as exc:
                self.truncated, self.error, self.stopped_at = True, str(exc), min(f.tell(), size)
                self._whole_record_failed = exc.whole
                f.seek(max(0, size - len(MCAP_MAGIC)))
                self._ends_finished = f.read() == MCAP_MAGIC  # a finished file's closing magic
            else:
                self.truncated = False

    def where_it_stopped(self) -> str:
        """After a truncated pass: what stopped it and where ("<reason> at byte N of M")."""
        return f"{self.error} at byte {self.stopped_at:,} of {self.size:,}"

    @property
    def damage_suspected(self) -> bool:
        """After a pass: reading stopped early where a killed writer's cut tail cannot explain it
        -- a whole record failed its checks, the file was finished (it ends with the closing
        magic), or more is left unread than the part-written chunk a killed sidecar leaves
        (``SUSPECT_UNREAD_BYTES``). The readers stop there; ``actprobe logs recover`` salvages
        what follows. Reads nothing: ``salvage.stopped_at_damage``, which the tools ask, adds
        the one test that must read (a chunk that checks after the stop)."""
        if not self.truncated or self.stopped_at is None or self.size is None:
            return False
        return self._whole_record_failed or self._ends_finished or self.size - self.stopped_at > SUSPECT_UNREAD_BYTES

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
            if opcode not in _READ:  # indexes, attachments, metadata, ...: skipped, never read into memory
                f.seek(length, os.SEEK_CUR)
                continue
            if length > _MAX_RECORD_BYTES:  # (a chunk this size holds more than MAX_CHUNK_BYTES: not read at all)
                raise LogReadError(f"{self.path}: a {_opcode_name(opcode)} record of {length} bytes: over the "
                                   f"reader's limit of {MAX_CHUNK_BYTES} bytes a chunk (reader.MAX_CHUNK_BYTES)")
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
                if total - pos < head_size:
                    raise LogReadError(f"{self.path}: a chunk ends inside a record header")
                opcode, length = unpack_head(view, pos)
                pos += head_size
                end = pos + length
                if end > total:
                    raise LogReadError(f"{self.path}: a record ({_opcode_name(opcode)}) runs past the end of its chunk")
                if opcode == MESSAGE:
                    if length < msg_size:
                        raise LogReadError(f"{self.path}: a message record shorter than a message header")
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
                    channel = _read_record(Channel, view[pos:end], self.path)
                    channels[channel.id] = channel
                    if self.topics is None or channel.topic in self.topics:
                        wanted[channel.id] = channel
                        chunk = channel.message_encoding == CHUNK_MESSAGE_ENCODING and channel.topic == TOPIC_CHUNK
                        kinds[channel.id] = _CHUNK if chunk else _PYTHON
                    elif kinds[channel.id] == _UNDEFINED:  # (a wanted channel redefined stays wanted)
                        kinds[channel.id] = _SKIP
                elif opcode == Opcode.SCHEMA:
                    schema = _read_record(Schema, view[pos:end], self.path)
                    self.schemas[schema.id] = schema
                else:  # (only inside a chunk: the loop above hands these three kinds alone to this one)
                    raise LogReadError(f"{self.path}: a chunk holds a record of kind {_opcode_name(opcode)}, "
                                       "which MCAP chunks cannot hold")
                pos = end


def iter_records(path: str | Path, topics: Iterable[str] | None = None, compiled: bool = True) -> Iterator[Record]:
    """Decoded records of a finished or truncated log, in file order (optionally some topics);
    ``compiled=False``: through the Python walk only (see ``LogStream``)."""
    return iter(LogStream(path, topics, compiled))