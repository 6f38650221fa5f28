"""``SalvageStream``: the walk ``recover`` reads a log with, which goes on past damage in its
middle (bytes overwritten in a chunk, a disk error, a region written over) instead of ending the
readable data there.

``LogStream`` (``reader.py``) stops at the first record it cannot read: right for the readers of
the offline pipeline (a damaged file stays a clear ``LogReadError`` or a truncated read, at their
full speed) and for a cut tail. But MCAP records are self-delimiting and a log's chunks are
CRC-checked, so what follows damage is still there to read. This walk reads the file
(memory-mapped) record by record as ``LogStream`` does, with the same checks and limits
(``reader._chunk_data``: the zstd/lz4 size and ratio limits, the CRC); where a record cannot be
read it resynchronises on the next *target*:

- a chunk record. Candidates are found by one regular expression over the bytes, at C speed,
  for the fixed parts of a chunk record's header (opcode 0x06, a record length, an uncompressed
  size and a records length under 4 GiB, a compression the reader reads: "", lz4 or zstd), then
  checked as the reader checks a chunk, cheapest first: the lengths agree with each other and fit
  in the file, the record is within ``_MAX_RECORD_BYTES``, the size and ratio within
  ``MAX_CHUNK_BYTES`` / ``MAX_CHUNK_RATIO``, it decompresses to its stated size, and its CRC
  matches. A chunk whose CRC is 0 (MCAP's "not computed") is taken only if its records parse and
  its messages on the topics ``recover`` decodes decode. A candidate that fails is passed over
  (the search goes on one byte after it). Random bytes almost never match the expression (four
  zero bytes where each length's high half is), so the work is linear in the bytes searched
  (``recover`` past 100 MB of random bytes: 0.1 s; of 0x06 bytes: 5 s), and what candidates
  may cost in decompression is bounded in all (``_BUDGET``), so a hostile file of chunk headers
  cannot make it quadratic;
- the end of the data: the footer when the file ends with one, and the summary section's
  DataEnd record when the summary's CRC checks (damage in the last chunk leaves a finished file).

Before a target, the records that chain to it exactly are read too (the file's header, schemas,
channels and message indexes, each of which must parse to exactly its bytes, the last one ending
where the target starts; searched back at most ``CHAIN_WINDOW`` bytes): damage among the schema
and channel records at the start of a sidecar's file loses only the records it hit. The bytes
from where reading stopped to where it goes on are one ``Damage``. Where no target follows, the
file ends there as a cut file does (``truncated``, the reason in ``error``): a cut or torn tail
reads exactly as ``LogStream`` reads it. A failed record that is whole (the file's last record,
or one the records after it chain from) is a ``Damage`` as well: a killed writer leaves its last
record cut, never whole. A whole last record whose body is all zeros is not: a power loss leaves
that (the file's size written before its data).

Not damage, but what no reader reads, as in ``LogStream`` (``LogReadError``, which ``recover``
refuses): a chunk whose CRC checks holding a record that does not parse. A message on a channel
never defined is that too in a file with no damage before it; after damage, its channel is taken
from the file's summary section (a finished file repeats every schema and channel there) or,
failing that, the message is counted in ``no_channel`` and left out: a channel's topic and
encoding cannot be guessed safely. A schema or channel record outside the chunks (no CRC checks
it) that differs from the summary's copy, when the summary's CRC checks, is damage as well: the
summary's copy is read.
"""

from __future__ import annotations

import mmap
import os
import re
import struct
import zlib
from io import BytesIO
from pathlib import Path
from typing import Any, Iterable, Iterator, NamedTuple

from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Header, Message, Schema, Statistics

from .errors import LogReadError
from .reader import (LogStream, _CHUNK_HEAD, _MAX_RECORD_BYTES, _MESSAGE_HEAD, _RECORD_HEAD, _Truncated, _chunk_data,
                     _opcode_name, _read_record, decode_message)
from .schema import MCAP_MAGIC

# How far before a target the records chaining to it are looked for: the schemas and channels at
# the start of a sidecar's file take ~5 kB, a chunk's message indexes 16 bytes a message.
CHAIN_WINDOW = 1 << 20
# What candidate chunks may cost in decompression, in all, per byte of the file (plus one chunk):
# past it the rest of the file is read as a cut tail.
_BUDGET = 4

_U32 = rb"[\x00-\xff]{4}\x00{4}"  # a little-endian u64 under 4 GiB
_CHUNK_CANDIDATE = re.compile(
    rb"\x06" + _U32 + rb"[\x00-\xff]{16}" + _U32 + rb"[\x00-\xff]{4}"  # opcode, length, times, size, crc
    rb"(?:\x00{4}|\x03\x00{3}lz4|\x04\x00{3}zstd)" + _U32)  # the compression, the records' length
_CHAIN_CANDIDATE = re.compile(rb"[\x01\x03\x04\x07]" + _U32)  # header, schema, channel, message index
_FOOTER = struct.Struct("<BQQQI")  # opcode, length, summary start, summary offset start, summary crc
_DATA_END_HEAD = _RECORD_HEAD.pack(Opcode.DATA_END, 4)
_MESSAGE, _CHANNEL, _SCHEMA = Opcode.MESSAGE, Opcode.CHANNEL, Opcode.SCHEMA
_SKIPPED = frozenset((Opcode.CHUNK_INDEX, Opcode.ATTACHMENT, Opcode.ATTACHMENT_INDEX, Opcode.STATISTICS,
                      Opcode.METADATA, Opcode.METADATA_INDEX, Opcode.SUMMARY_OFFSET))


class Damage(NamedTuple):
    start: int  # file offset of the first byte skipped
    end: int  # offset of the record read next
    reason: str  # why the record at (or after) ``start`` could not be read
    messages: int | None  # messages lost in it, when the file says (the chunk's message indexes)


class _Damaged(Exception):
    """The record here cannot be read; the message says why."""


class _Cut(Exception):
    """A record that does not fit where it is: its header (``opcode`` None) or its body."""

    def __init__(self, opcode: int | None) -> None:
        super().__init__(opcode)
        self.opcode = opcode


def _spans(buf: Any, pos: int, end: int) -> Iterator[tuple[int, int, int]]:
    """(opcode, where its body starts, where it ends) of each record of ``buf[pos:end]``."""
    while pos < end:
        if end - pos < _RECORD_HEAD.size:
            raise _Cut(None)
        opcode, length = _RECORD_HEAD.unpack_from(buf, pos)
        pos += _RECORD_HEAD.size
        if length > end - pos:
            raise _Cut(opcode)
        yield opcode, pos, pos + length
        pos += length


class _Summary(NamedTuple):
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    message_count: int | None  # from its statistics record
    data_end: int | None  # where the data section's DataEnd record is
    checked: bool  # its CRC was computed, and matches


def _parse(kind: Any, body: bytes) -> Any:
    """A Header, Schema, Channel or Statistics record's fields through ``mcap``'s class, or None."""
    try:
        return kind.read(ReadDataStream(BytesIO(body)))
    except (McapError, struct.error, ValueError):
        return None


def _exact(record: Any, raw: bytes) -> bool:
    """Whether ``record`` written again is ``raw`` (opcode and length included), to the byte."""
    out = RecordBuilder()
    record.write(out)
    return out.end() == raw


def _index_entries(mm: Any, pos: int, end: int) -> int | None:
    """How many entries the message index record at ``pos`` (ending at ``end``) holds, or None
    when it is not one: a channel id and an array of (time, offset) pairs that fills it exactly."""
    if end - pos < 15:
        return None
    (size,) = struct.unpack_from("<I", mm, pos + 11)
    return size // 16 if size % 16 == 0 and end - pos == 15 + size else None


def stopped_at_damage(stream: LogStream) -> bool:
    """After a ``LogStream`` pass: whether reading stopped at damage, not at a killed writer's
    cut tail. ``LogStream.damage_suspected`` (a whole record failed, the file was finished, or
    more is unread than a cut tail leaves), or else a chunk that checks follows the stop: a cut
    tail is the end of the file's last record, so nothing whole comes after it. The second test
    finds what the first cannot: a chunk's length field hit in a small unfinished log."""
    if stream.damage_suspected:
        return True
    return bool(stream.truncated) and stream.stopped_at is not None and chunk_follows(stream.path, stream.stopped_at)


def chunk_follows(path: str | Path, offset: int) -> bool:
    """Whether a chunk record that checks as the salvage walk checks one (lengths, limits,
    decompression, CRC) starts at or after ``offset``, searched and bounded as the walk's own
    resynchronisation is."""
    stream = SalvageStream(path)
    with stream.path.open("rb") as f:
        size = os.fstat(f.fileno()).st_size
        if size - offset <= _RECORD_HEAD.size:
            return False
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            stream._size, stream._spent, stream._cache, stream._channels = size, 0, None, {}
            try:
                return stream._next_chunk(mm, offset, -1, size) is not None
            except LogReadError:  # a chunk whose CRC checks, holding a record no reader reads: a chunk all the same
                return True


class SalvageStream:
    """One front-to-back pass over a log that reads on past damage (see the module).

    ``raw()`` yields what ``LogStream.raw()`` yields, (schema, channel, message) in file order;
    ``at`` is the offset of the record holding the message last yielded. After the pass:
    ``truncated`` and ``error`` as in ``LogStream``, ``damaged`` (``Damage`` regions in file
    order), ``no_channel`` and ``messages_lost``. ``decoded``: the topics whose messages must
    decode for a chunk without a CRC to be taken (``recover`` decodes them)."""

    def __init__(self, path: str | Path, decoded: Iterable[str] = ()) -> None:
        self.path = Path(path)
        self.decoded = frozenset(decoded)
        self.truncated: bool | None = None
        self.error: str | None = None
        self.damaged: list[Damage] = []
        self.no_channel = 0  # messages read whose channel record was lost in damage: left out
        self.messages_lost: int | None = 0  # in damaged regions and no_channel; None: the file does not say
        self.schemas: dict[int, Schema] = {}
        self.at = 0
        self._yielded = 0

    def raw(self) -> Iterator[tuple[Schema | None, Channel, Message]]:
        """Undecoded (schema, channel, message) triples in file order."""
        with self.path.open("rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size == 0:
                self.truncated, self.error = True, "empty file"
                return
            with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
                yield from self._walk(mm, size)
        self.messages_lost = self._lost()

    # -- the walk ---------------------------------------------------------------------------

    def _walk(self, mm: Any, size: int) -> Iterator[tuple[Schema | None, Channel, Message]]:
        self.schemas, self._channels = {}, {}
        channels = self._channels
        self._size, self._spent, self._cache, self._data_ended = size, 0, None, False
        self._summary = self._read_summary(mm, size)
        self._ends = [t for t in (self._summary.data_end if self._summary else None, self._footer) if t is not None]
        self._gave_up = False
        pos = good = resumed = len(MCAP_MAGIC)  # good: where the last record checked to the byte ended
        if mm[:good] != MCAP_MAGIC:
            if MCAP_MAGIC.startswith(mm[:good]):  # (shorter than the magic: killed at once)
                self.truncated, self.error = True, "cut before the first record"
                return
            found = self._resync(mm, 0, -1)
            if found is None:
                raise LogReadError(f"{self.path}: not an MCAP file")
            self.damaged.append(Damage(0, found, "not an MCAP file's magic", None))
            pos = good = resumed = found
        while True:
            try:
                end, checked, records = self._record(mm, pos)
            except _Damaged as exc:
                found = self._resync(mm, good, pos)
                if found is not None and found <= resumed:  # (a guard: reading goes on further each time)
                    found = None
                if found is None:  # nothing readable follows: the file ends here, as a cut one does
                    self.truncated, self.error = True, str(exc)
                    failed_end = self._whole_record_end(mm, pos)
                    zeroed = failed_end == size and not mm[pos + _RECORD_HEAD.size:failed_end].strip(b"\0")
                    if failed_end is not None and not zeroed and \
                            (failed_end == size or self._chains(mm, failed_end, size, {})):
                        # not a cut: the record was whole (the file's last one, or what follows
                        # it, a chunk's message indexes, reads to the end of the file), so the
                        # record itself was damaged; a killed writer leaves its last record cut.
                        # (A whole last chunk refused had been reported as a cut tail: exit 0.) A
                        # last record whose body is all zeros is the tail of a power loss (the
                        # file's size written before its data): a cut tail, as before.
                        self.damaged.append(Damage(good, failed_end, str(exc), self._lost_in(mm, pos, failed_end)))
                    if self._gave_up:
                        self.error += (f"; past it, candidate chunks cost more than {_BUDGET} times the file "
                                       "in decompression and the rest was not searched")
                    return
                self.damaged.append(Damage(good, found, str(exc), self._lost_in(mm, pos, found)))
                pos = good = resumed = found
                continue
            if end < 0:  # the footer and the closing magic
                self.truncated = False
                return
            self.at = pos
            for record in records:
                if record[0] != _MESSAGE:
                    (channels if record[0] == _CHANNEL else self.schemas)[record[1].id] = record[1]
                    continue
                _, channel_id, sequence, log_time, publish_time, payload = record
                channel = channels.get(channel_id) or self._lost_channel(channel_id, channels)
                if channel is None:
                    self.no_channel += 1
                    continue
                self._yielded += 1
                yield (self.schemas.get(channel.schema_id), channel,
                       Message(channel_id, log_time, bytes(payload), publish_time, sequence))
            pos = end
            if checked:
                good = end

    def _record(self, mm: Any, pos: int) -> tuple[int, bool, list]:
        """The record at ``pos``: (where the next one starts, or -1 after the footer; whether it
        checked to the byte; what it holds: (MESSAGE, channel id, sequence, log time, publish
        time, payload), (CHANNEL, Channel) and (SCHEMA, Schema) tuples). ``_Damaged`` when it is
        not one; nothing is read from a record that is not whole."""
        size = self._size
        if self._cache is not None and self._cache[0] == pos:  # (checked while resynchronising)
            found, self._cache = self._cache[1], None
            return found
        if size - pos < _RECORD_HEAD.size:
            raise _Damaged("no footer" if pos == size else "cut inside a record header")
        opcode, length = _RECORD_HEAD.unpack_from(mm, pos)
        start, end = pos + _RECORD_HEAD.size, pos + _RECORD_HEAD.size + length
        if length > size - start:
            raise _Damaged(f"cut inside a {_opcode_name(opcode)} record")
        if opcode == Opcode.FOOTER:
            if mm[end : end + len(MCAP_MAGIC)] != MCAP_MAGIC:
                raise _Damaged("cut inside the closing magic")
            return -1, True, []
        if opcode in (Opcode.CHUNK, _MESSAGE, _CHANNEL, _SCHEMA) and length > _MAX_RECORD_BYTES:
            raise _Damaged(f"a {_opcode_name(opcode)} record of {length} bytes: over the reader's limit")
        if opcode == Opcode.CHUNK:
            self._spent += length
            return end, True, self._chunk(mm[start:end])
        if opcode == _MESSAGE:
            if length < _MESSAGE_HEAD.size:
                raise _Damaged("a message record shorter than a message header")
            return end, True, [(_MESSAGE, *_MESSAGE_HEAD.unpack_from(mm, start), mm[start + _MESSAGE_HEAD.size : end])]
        if opcode in (_CHANNEL, _SCHEMA, Opcode.HEADER):
            kind = {_CHANNEL: Channel, _SCHEMA: Schema, Opcode.HEADER: Header}[opcode]
            record = _parse(kind, mm[start:end])
            if record is None:
                raise _Damaged(f"an unreadable {kind.__name__.lower()} record")
            checked = _exact(record, mm[pos:end])  # (one that parses with bytes to spare is read, as LogStream does)
            if opcode == Opcode.HEADER:
                return end, checked, []
            summary = self._summary
            kept = (summary.channels if opcode == _CHANNEL else summary.schemas).get(record.id) \
                if summary is not None and summary.checked else None
            if kept is not None and kept != record:  # (outside any chunk, no CRC checks it; the summary's one does)
                self.damaged.append(Damage(pos, end, f"a {kind.__name__.lower()} record unlike the summary's copy, "
                                                     "whose CRC checks (that one is read)", 0))
                record = kept
            return end, checked, [(opcode, record)]
        if opcode == Opcode.MESSAGE_INDEX:
            if _index_entries(mm, pos, end) is None:
                raise _Damaged("an unreadable message_index record")
            return end, True, []
        if opcode == Opcode.DATA_END:
            self._data_ended = True
            return end, length == 4, []
        if opcode in _SKIPPED or opcode >= 0x80:  # (0x80 and up: MCAP's private records)
            return end, False, []
        raise _Damaged(f"a record of kind {_opcode_name(opcode)}")

    def _chunk(self, body: bytes) -> list:
        """A chunk's records, after every check of the module's list."""
        if len(body) < _CHUNK_HEAD.size:
            raise _Damaged("unreadable chunk (shorter than its header)")
        crc, name_length = _CHUNK_HEAD.unpack_from(body)[3:]
        at = _CHUNK_HEAD.size + name_length
        if at + 8 > len(body) or struct.unpack_from("<Q", body, at)[0] != len(body) - at - 8:
            raise _Damaged("unreadable chunk (its records' length is not its record's)")
        try:
            data = _chunk_data(body)
        except (_Truncated, LogReadError) as exc:  # (LogReadError: a size over the limits, a compression not read)
            raise _Damaged(str(exc)) from None
        try:
            records = self._chunk_records(data)
        except LogReadError as exc:
            if crc:  # CRC-checked: what was written, not damage; no reader reads it
                raise
            raise _Damaged(str(exc)) from None
        if not crc:
            self._check_decodes(records)
        return records

    def _chunk_records(self, data: memoryview) -> list:
        """The schema, channel and message records of one decompressed chunk (``LogReadError`` as
        ``LogStream`` raises it for anything else)."""
        out, msg_size = [], _MESSAGE_HEAD.size
        try:
            for opcode, start, end in _spans(data, 0, len(data)):
                if opcode == _MESSAGE:
                    if end - start < msg_size:
                        raise LogReadError(f"{self.path}: a message record shorter than a message header")
                    out.append((_MESSAGE, *_MESSAGE_HEAD.unpack_from(data, start), data[start + msg_size : end]))
                elif opcode in (_CHANNEL, _SCHEMA):
                    kind = Channel if opcode == _CHANNEL else Schema
                    out.append((opcode, _read_record(kind, data[start:end], self.path)))
                else:
                    raise LogReadError(f"{self.path}: a chunk holds a record of kind {_opcode_name(opcode)}, "
                                       "which MCAP chunks cannot hold")
        except _Cut as cut:
            raise LogReadError(f"{self.path}: a chunk ends inside a record header" if cut.opcode is None else
                               f"{self.path}: a record ({_opcode_name(cut.opcode)}) runs past the end of its chunk")
        return out

    def _check_decodes(self, records: list) -> None:
        """A chunk without a CRC is taken only if its messages on the decoded topics decode."""
        channels = dict(self._channels)
        for record in records:
            if record[0] == _CHANNEL:
                channels[record[1].id] = record[1]
            elif record[0] == _MESSAGE:
                channel = channels.get(record[1])
                if channel is not None and channel.topic in self.decoded:
                    try:
                        decode_message(channel, record[5])
                    except LogReadError as exc:
                        raise _Damaged(f"a chunk without a CRC whose records do not decode ({exc})") from None

    # -- resynchronising -----------------------------------------------------------------------

    def _whole_record_end(self, mm: Any, pos: int) -> int | None:
        """Where the record at ``pos`` ends, if its header is there and it fits in the file."""
        if self._size - pos < _RECORD_HEAD.size:
            return None
        _opcode, length = _RECORD_HEAD.unpack_from(mm, pos)
        end = pos + _RECORD_HEAD.size + length
        return end if end <= self._size else None

    def _resync(self, mm: Any, start: int, failed: int) -> int | None:
        """Where reading goes on after damage from ``start`` (the record at ``failed`` is not
        tried again): the start of the records chaining to the next target, or None."""
        ends = [t for t in self._ends if t >= start]
        limit = ends[0] if ends else self._size
        target = self._next_chunk(mm, start, failed, limit)
        if target is None:
            if not ends:
                return None
            target = ends[0]
        return self._chain_start(mm, max(start, target - CHAIN_WINDOW), target)

    def _next_chunk(self, mm: Any, pos: int, failed: int, limit: int) -> int | None:
        while True:
            if self._spent > _BUDGET * self._size + _MAX_RECORD_BYTES:
                self._gave_up = True
                return None
            match = _CHUNK_CANDIDATE.search(mm, pos, limit)
            if match is None:
                return None
            at = match.start()
            if at != failed:
                try:
                    self._cache = (at, self._record(mm, at))
                    if self._cache[1][0] <= limit:
                        return at
                except _Damaged:
                    pass
                self._cache = None
            pos = at + 1

    def _chain_start(self, mm: Any, pos: int, target: int) -> int:
        """The first offset from ``pos`` whose records chain to ``target`` exactly (else ``target``)."""
        known: dict[int, bool] = {}  # offset -> whether its records chain to the target
        while True:
            match = _CHAIN_CANDIDATE.search(mm, pos, target)
            if match is None:
                return target
            if self._chains(mm, match.start(), target, known):
                return match.start()
            pos = match.start() + 1

    def _chains(self, mm: Any, pos: int, target: int, known: dict[int, bool]) -> bool:
        visited, chains = [], False
        while pos != target:
            if pos in known:
                chains = known[pos]
                break
            visited.append(pos)
            if target - pos < _RECORD_HEAD.size:
                break
            opcode, length = _RECORD_HEAD.unpack_from(mm, pos)
            end = pos + _RECORD_HEAD.size + length
            if end > target or not self._checks(mm, opcode, pos, end):
                break
            pos = end
        else:
            chains = True
        for at in visited:
            known[at] = chains
        return chains

    @staticmethod
    def _checks(mm: Any, opcode: int, pos: int, end: int) -> bool:
        """Whether the record at ``pos`` is a header, schema, channel or message index to the byte."""
        if opcode == Opcode.MESSAGE_INDEX:
            return _index_entries(mm, pos, end) is not None
        kind = {_CHANNEL: Channel, _SCHEMA: Schema, Opcode.HEADER: Header}.get(opcode)
        if kind is None:
            return False
        record = _parse(kind, mm[pos + _RECORD_HEAD.size : end])
        return record is not None and _exact(record, mm[pos:end])

    # -- what the file says of itself ----------------------------------------------------------

    def _read_summary(self, mm: Any, size: int) -> _Summary | None:
        """The footer's offset (``_footer``) and the summary section, when its CRC checks (or is
        0 and it parses): its schemas, channels, message count and the DataEnd before it."""
        self._footer = None
        at = size - len(MCAP_MAGIC) - _FOOTER.size
        if at < len(MCAP_MAGIC) or mm[size - len(MCAP_MAGIC) :] != MCAP_MAGIC:
            return None
        opcode, length, start, _, crc = _FOOTER.unpack_from(mm, at)
        if opcode != Opcode.FOOTER or length != _FOOTER.size - _RECORD_HEAD.size:
            return None
        self._footer = at
        if not len(MCAP_MAGIC) < start < at or (crc and zlib.crc32(mm[start : at + _FOOTER.size - 4]) != crc):
            return None
        schemas, channels, count = {}, {}, None
        try:
            for opcode, body, end in _spans(mm, start, at):
                kind = {_SCHEMA: Schema, _CHANNEL: Channel, Opcode.STATISTICS: Statistics}.get(opcode)
                record = None if kind is None else _parse(kind, mm[body:end])
                if kind is not None and record is None:
                    return None
                if opcode == _SCHEMA:
                    schemas[record.id] = record
                elif opcode == _CHANNEL:
                    channels[record.id] = record
                elif opcode == Opcode.STATISTICS:
                    count = record.message_count
        except _Cut:
            return None
        at = start - len(_DATA_END_HEAD) - 4  # (DataEnd: its head and a u32 CRC)
        data_end = at if mm[at : at + len(_DATA_END_HEAD)] == _DATA_END_HEAD else None
        return _Summary(schemas, channels, count, data_end, crc != 0)

    def _lost_channel(self, channel_id: int, channels: dict[int, Channel]) -> Channel | None:
        """The channel of a message whose channel record was never read: a file with no damage
        before it holds what no reader reads; after damage, the summary's, or None (lost)."""
        if not self.damaged:
            raise LogReadError(f"{self.path}: message on channel {channel_id}, which was never defined")
        channel = self._summary.channels.get(channel_id) if self._summary else None
        if channel is not None:
            channels[channel_id] = channel
            if channel.schema_id not in self.schemas and channel.schema_id in self._summary.schemas:
                self.schemas[channel.schema_id] = self._summary.schemas[channel.schema_id]
        return channel

    def _lost_in(self, mm: Any, failed: int, resumed: int) -> int | None:
        """Messages lost in a region, when the file says: none after the data section's end; a
        single chunk's, when it is followed by its message indexes (the chunk's record length
        reaching exactly the first, and the records from it chaining on)."""
        if self._data_ended:
            return 0
        opcode, length = _RECORD_HEAD.unpack_from(mm, failed) if self._size - failed >= 9 else (None, 0)
        if opcode != Opcode.CHUNK or failed + _RECORD_HEAD.size + length != resumed:
            return None
        lost, pos = 0, resumed
        while self._size - pos >= _RECORD_HEAD.size and mm[pos] == Opcode.MESSAGE_INDEX:
            end = pos + _RECORD_HEAD.size + _RECORD_HEAD.unpack_from(mm, pos)[1]
            entries = _index_entries(mm, pos, end)
            if entries is None:
                break
            lost, pos = lost + entries, end
        return lost if pos > resumed else None

    def _lost(self) -> int | None:
        if not self.damaged:
            return 0
        count = self._summary.message_count if self._summary else None
        if count is not None and count >= self._yielded + self.no_channel:
            return count - self._yielded
        if any(d.messages is None for d in self.damaged):
            return None
        return sum(d.messages for d in self.damaged) + self.no_channel
