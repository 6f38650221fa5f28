"""A minimal MCAP writer that is fast on the per-message path (``ChunkWriter``).

``mcap.writer.Writer`` costs about 10 us per message in Python, which a sidecar serving 50,000
chunks/s (three records each) cannot afford. ``ChunkWriter`` packs each message record with a
single ``struct`` call into the chunk being built and uses the ``mcap`` record classes only for
the rare records (chunks, indexes, summary). Its files are ordinary chunked, indexed MCAP (lz4
chunks with message indexes, summary with statistics and chunk indexes).
"""

from __future__ import annotations

import struct
import zlib
from typing import BinaryIO

import lz4.frame
import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Schema, Statistics, SummaryOffset

from .schema import MCAP_MAGIC

# A chunk is also closed when it grows past this many bytes. Small enough that compressing one
# costs well under a millisecond of the serving loop; large enough to compress.
CHUNK_BYTES = 256 * 1024
# Message record: opcode, record length, channel id, sequence, log time, publish time.
_MESSAGE_HEADER = struct.Struct("<BQHIQQ")
_MESSAGE_FIELDS = 2 + 4 + 8 + 8


class ChunkWriter:
    """A minimal MCAP writer for a fixed set of channels, fast on the per-message path.

    Schemas and channels go to the data section as they are registered; messages are packed
    into an in-memory chunk that ``flush_chunk`` compresses (lz4) and writes with its message
    indexes; ``finish`` writes the summary (schemas, channels, statistics, chunk indexes), the
    summary offsets and the footer, as ``mcap.writer.Writer`` does.
    """

    def __init__(self, stream: BinaryIO, chunk_bytes: int = CHUNK_BYTES, library: str = "actprobe") -> None:
        self._stream = stream
        self._chunk_bytes = chunk_bytes
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._channel_counts: list[int] = [0]  # by channel id (ids start at 1)
        self._chunk_indexes: list[ChunkIndex] = []
        self._message_count = 0
        self._first_time = 0
        self._last_time = 0
        self._reset_chunk()
        self._write_records([Header(profile="", library=library)], prefix=MCAP_MAGIC)

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._write_records([schema])
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        channel = Channel(
            id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding, schema_id=schema_id, metadata={}
        )
        self._channels.append(channel)
        self._channel_counts.append(0)
        self._chunk_index_entries.append([])
        self._write_records([channel])
        return channel.id

    def add_message(self, channel_id: int, log_time: int, publish_time: int, data: bytes) -> bool:
        """Add one message; True when that filled the chunk and it was written."""
        buf = self._buf
        self._chunk_index_entries[channel_id - 1].append((log_time, len(buf)))
        buf += _MESSAGE_HEADER.pack(Opcode.MESSAGE, _MESSAGE_FIELDS + len(data), channel_id, 0, log_time, publish_time)
        buf += data
        if log_time < self._chunk_start:
            self._chunk_start = log_time
        if log_time > self._chunk_end:
            self._chunk_end = log_time
        self._channel_counts[channel_id] += 1
        if len(buf) < self._chunk_bytes:
            return False
        self.flush_chunk()
        return True

    def flush_chunk(self) -> None:
        """Write the chunk being built, if it holds any message, to the stream."""
        if not self._buf:
            return
        raw = bytes(self._buf)
        compressed = lz4.frame.compress(raw)
        out = RecordBuilder()
        Chunk(
            compression="lz4",
            data=compressed,
            message_start_time=self._chunk_start,
            message_end_time=self._chunk_end,
            uncompressed_crc=zlib.crc32(raw),
            uncompressed_size=len(raw),
        ).write(out)
        chunk_length = out.count
        chunk_start = self._stream.tell()
        # The chunk goes to the OS on its own, before its indexes: once it is there its messages
        # are readable (the streaming reader needs no index), so a disk error on the indexes
        # must not count them as lost (``buffered_messages`` is 0 from here on).
        self._stream.write(out.end())
        self._stream.flush()
        entries_by_channel = self._chunk_index_entries
        start, end = self._chunk_start, self._chunk_end
        first = start if self._message_count == 0 else min(self._first_time, start)
        self._first_time, self._last_time = first, max(self._last_time, end)
        self._message_count += sum(len(e) for e in entries_by_channel)
        self._reset_chunk()
        out = RecordBuilder()
        offsets = {}
        for channel_id, entries in enumerate(entries_by_channel, start=1):
            if entries:
                offsets[channel_id] = chunk_start + chunk_length + out.count
                out.start_record(Opcode.MESSAGE_INDEX)
                out.write2(channel_id)
                out.write4(16 * len(entries))
                out.write(np.asarray(entries, dtype="<u8").tobytes())
                out.finish_record()
        self._stream.write(out.end())
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=start,
                message_end_time=end,
                chunk_start_offset=chunk_start,
                chunk_length=chunk_length,
                message_index_offsets=offsets,
                message_index_length=self._stream.tell() - chunk_start - chunk_length,
                compression="lz4",
                compressed_size=len(compressed),
                uncompressed_size=len(raw),
            )
        )

    def finish(self) -> None:
        """Write the last chunk, the summary and the footer (the stream stays open)."""
        self.flush_chunk()
        self._write_records([DataEnd(data_section_crc=0)])
        summary_start = self._stream.tell()
        summary = RecordBuilder()
        groups: list[SummaryOffset] = []
        statistics = Statistics(
            attachment_count=0,
            channel_count=len(self._channels),
            channel_message_counts={c.id: self._channel_counts[c.id] for c in self._channels},
            chunk_count=len(self._chunk_indexes),
            message_count=self._message_count,
            message_end_time=self._last_time,
            message_start_time=self._first_time,
            metadata_count=0,
            schema_count=len(self._schemas),
        )
        for opcode, records in (
            (Opcode.SCHEMA, self._schemas),
            (Opcode.CHANNEL, self._channels),
            (Opcode.STATISTICS, [statistics]),
            (Opcode.CHUNK_INDEX, self._chunk_indexes),
        ):
            start = summary.count
            for record in records:
                record.write(summary)
            groups.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start, group_length=summary.count - start))
        summary_offset_start = summary_start + summary.count
        for group in groups:
            group.write(summary)
        summary_data = summary.end()
        footer_head = struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(summary_data))
        self._stream.write(summary_data)
        self._write_records(
            [Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc)],
            suffix=MCAP_MAGIC,
        )

    @property
    def buffered_messages(self) -> int:
        """Messages added since the last chunk was written (lost if the stream fails now)."""
        return sum(len(e) for e in self._chunk_index_entries)

    def _reset_chunk(self) -> None:
        self._buf = bytearray()
        self._chunk_start = 2**64 - 1
        self._chunk_end = 0
        self._chunk_index_entries = [[] for _ in self._channels]

    def _write_records(self, records: list, prefix: bytes = b"", suffix: bytes = b"") -> None:
        out = RecordBuilder()
        for record in records:
            record.write(out)
        self._stream.write(prefix + out.end() + suffix)
