"""The sidecar's MCAP log: every chunk, feature row, score, alert and episode start/end.

Layout (DESIGN §7). Topics are fixed; robot and episode live inside each message, so one channel
per topic serves a whole fleet and Foxglove can filter by field:

- ``/actprobe/chunk``: the raw action chunk, ``msgpack`` (an MCAP well-known encoding), with the
  array encoded the way openpi's ``msgpack_numpy`` does it, exactly as it came over the wire;
- ``/actprobe/features``, ``/actprobe/score``, ``/actprobe/alert``, ``/actprobe/episode``: ``json``
  with ``jsonschema`` schemas (``SCHEMAS``) so Foxglove can list and plot their fields.

Every record's MCAP ``log_time`` is the sidecar's wall clock when it logged it; ``publish_time``
is the sender's ``t_ns`` when the message carries one.

Writing. ``mcap.writer.Writer`` costs about 10 us per message in Python, which a sidecar serving
50,000 chunks/s (three records each) cannot afford; ``ChunkWriter`` below packs each message
record with a single ``struct`` call into the chunk being built and uses the ``mcap`` record
classes only for the rare records (chunks, indexes, summary). Its files are ordinary chunked,
indexed MCAP (lz4 chunks with message indexes, summary with statistics and chunk indexes).

Durability. The serving loop is single-threaded and latency-bound, so nothing here fsyncs per
record. The chunk being built lives in memory; ``flush()`` closes it and hands the bytes to the
OS. Every record call checks a monotonic deadline and flushes when ``flush_seconds`` have passed,
and the serving loop calls ``flush()`` when it goes idle, so a process killed with SIGKILL loses
at most about ``flush_seconds`` of records (the OS still holds what was handed to it). ``close()`` (on SIGTERM/SIGINT) writes the summary and index and fsyncs
once. A killed writer leaves a file without a summary; ``actprobe logs recover`` rewrites it.

Rotation. A new file is started when the current one reaches ``max_bytes`` or is older than
``max_seconds``; names sort in time order: ``{prefix}-{UTC YYYYmmddTHHMMSSZ}-{seq:04d}.mcap``.
Episodes may span files; the loaders read a folder's files in name order.
"""

from __future__ import annotations

import json
import logging
import os
import struct
import time
import zlib
from datetime import datetime, timezone
from json.encoder import encode_basestring_ascii as _json_str
from pathlib import Path
from typing import Any, BinaryIO

import lz4.frame
import msgpack
import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Schema, Statistics, SummaryOffset
from mcap.well_known import MessageEncoding, SchemaEncoding

TOPIC_CHUNK = "/actprobe/chunk"
TOPIC_FEATURES = "/actprobe/features"
TOPIC_SCORE = "/actprobe/score"
TOPIC_ALERT = "/actprobe/alert"
TOPIC_EPISODE = "/actprobe/episode"

# A chunk is also closed when it grows past this many bytes. Small enough that compressing one
# costs well under a millisecond of the serving loop; large enough to compress.
CHUNK_BYTES = 256 * 1024
REOPEN_SECONDS = 5.0  # after a disk error, how long McapLog waits before trying a new file
log = logging.getLogger("actprobe.sidecar.log")
MCAP_MAGIC = b"\x89MCAP0\r\n"
# Message record: opcode, record length, channel id, sequence, log time, publish time.
_MESSAGE_HEADER = struct.Struct("<BQHIQQ")
_MESSAGE_FIELDS = 2 + 4 + 8 + 8

_NUMBER = {"type": "number"}
_OPT_NUMBER = {"type": ["number", "null"]}  # null: absent, or not finite
_INT = {"type": "integer"}
_OPT_INT = {"type": ["integer", "null"]}
_OPT_STR = {"type": ["string", "null"]}
_KEY = {"type": "string", "minLength": 1}
_EPISODE_KEYS = {"robot": _KEY, "episode": _KEY, "step": {"type": "integer", "minimum": 0}}


def _object(title: str, properties: dict, required: list[str], **extra: Any) -> dict:
    return {
        "$schema": "http://json-schema.org/draft-07/schema#",
        "title": title,
        "type": "object",
        "properties": properties,
        "required": required,
        **extra,
    }


# Schema name -> JSON schema, per JSON topic.
SCHEMAS: dict[str, tuple[str, dict]] = {
    TOPIC_FEATURES: (
        "actprobe.Features",
        _object(
            "Un-normalised probe inputs of one decision step",
            {**_EPISODE_KEYS, "tce": _OPT_NUMBER, "acm": _OPT_NUMBER, "time": _OPT_NUMBER},
            ["robot", "episode", "step", "tce", "acm", "time"],
        ),
    ),
    TOPIC_SCORE: (
        "actprobe.Score",
        _object(
            "The sidecar's reply to one chunk",
            {
                **_EPISODE_KEYS,
                "p": _OPT_NUMBER,
                "p_max": _OPT_NUMBER,
                "alert": {"type": "boolean"},
                "tau": _OPT_NUMBER,
                "t_ns": _OPT_INT,
                "status": {"enum": ["ok", "resync", "error"]},
                "error_code": _OPT_STR,
            },
            ["robot", "episode", "step", "p", "p_max", "alert", "tau", "t_ns", "status"],
        ),
    ),
    TOPIC_ALERT: (
        "actprobe.Alert",
        _object(
            "An episode's first alert",
            {**_EPISODE_KEYS, "p": _NUMBER, "p_max": _NUMBER, "tau": _NUMBER, "task": _OPT_STR, "t_ns": _OPT_INT},
            ["robot", "episode", "step", "p", "p_max", "tau", "task", "t_ns"],
        ),
    ),
    TOPIC_EPISODE: (
        "actprobe.Episode",
        _object(
            "An episode's start (header) or end (summary)",
            {
                "event": {"enum": ["start", "end"]},
                "robot": _KEY,
                "episode": _KEY,
                "task": _OPT_STR,
                "meta": {"type": "object"},
                # start
                "task_embedding_given": {"type": "boolean"},
                "task_embedding": {"type": ["array", "null"], "items": _NUMBER},
                "timeout": _OPT_INT,
                "stride": _INT,
                "t_ns": _OPT_INT,
                # end
                "outcome": {"enum": ["success", "failure", "unknown", "aborted"]},
                "steps": {"type": "integer", "minimum": 0},
                "p_max": {"type": ["number", "null"]},
                "alerted": {"type": "boolean"},
                "first_alert_step": _OPT_INT,
                "reason": {"type": "string"},
            },
            ["event", "robot", "episode", "task", "meta"],
            allOf=[
                {
                    "if": {"properties": {"event": {"const": "start"}}},
                    "then": {"required": ["task_embedding_given", "timeout", "stride", "t_ns"]},
                },
                {
                    "if": {"properties": {"event": {"const": "end"}}},
                    "then": {"required": ["outcome", "steps", "p_max", "alerted", "first_alert_step", "reason"]},
                },
            ],
        ),
    ),
}


def encode_ndarray(array: np.ndarray) -> dict:
    """The openpi ``msgpack_numpy`` form of an array: little-endian, C order."""
    array = np.asarray(array)
    if array.dtype.byteorder == ">":
        array = array.astype(array.dtype.newbyteorder("<"))
    return {"__ndarray__": True, "data": array.tobytes(), "dtype": array.dtype.str, "shape": list(array.shape)}


def _json_default(value: Any) -> Any:
    """Client ``meta`` is logged as is; make what msgpack can carry but JSON cannot printable."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, bytes):
        return value.hex()
    return str(value)


# The two records logged with every chunk are formatted from templates: json.dumps of a small
# dict costs ~5 us, which at 50,000 chunks/s is a quarter of the serving loop's budget.
_FEATURES_JSON = '{"robot":%s,"episode":%s,"step":%d,"tce":%s,"acm":%s,"time":%s}'
_SCORE_JSON = (
    '{"robot":%s,"episode":%s,"step":%d,"p":%s,"p_max":%s,"alert":%s,"tau":%s,"t_ns":%s,"status":%s,"error_code":%s}'
)


def _json_num(value: Any) -> str:
    """A JSON number; null for None and for NaN/Inf, which JSON cannot carry."""
    if value is None:
        return "null"
    value = float(value)
    return repr(value) if value - value == 0.0 else "null"


def _json_opt_str(value: str | None) -> str:
    return "null" if value is None else _json_str(value)


def _opt_int(value: Any) -> int | None:
    return None if value is None else int(value)


def _opt_float(value: Any) -> float | None:
    return None if value is None else float(value)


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
        offsets = {}
        for channel_id, entries in enumerate(self._chunk_index_entries, start=1):
            if entries:
                offsets[channel_id] = chunk_start + out.count
                out.start_record(Opcode.MESSAGE_INDEX)
                out.write2(channel_id)
                out.write4(16 * len(entries))
                out.write(np.asarray(entries, dtype="<u8").tobytes())
                out.finish_record()
        self._stream.write(out.end())
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=self._chunk_start,
                message_end_time=self._chunk_end,
                chunk_start_offset=chunk_start,
                chunk_length=chunk_length,
                message_index_offsets=offsets,
                message_index_length=self._stream.tell() - chunk_start - chunk_length,
                compression="lz4",
                compressed_size=len(compressed),
                uncompressed_size=len(raw),
            )
        )
        first = self._chunk_start if self._message_count == 0 else min(self._first_time, self._chunk_start)
        self._first_time, self._last_time = first, max(self._last_time, self._chunk_end)
        self._message_count += sum(len(e) for e in self._chunk_index_entries)
        self._reset_chunk()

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


class McapLog:
    """Rotating, periodically flushed MCAP writer for one sidecar process.

    All methods are meant to be called from the one serving thread; none of them blocks on the
    disk beyond handing a buffered chunk to the OS every ``flush_seconds``.
    """

    def __init__(
        self,
        log_dir: str | Path,
        max_bytes: int = 256 * 2**20,
        max_seconds: float = 3600.0,
        flush_seconds: float = 0.5,
        prefix: str = "actprobe",
    ) -> None:
        self.log_dir = Path(log_dir)
        self.max_bytes = int(max_bytes)
        self.max_seconds = float(max_seconds)
        self.flush_seconds = float(flush_seconds)
        self.prefix = prefix
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._json = json.JSONEncoder(separators=(",", ":"), default=_json_default).encode
        self._pack = msgpack.Packer(use_bin_type=True).pack
        self._seq = 0
        self._file: BinaryIO | None = None
        self._writer: ChunkWriter | None = None
        self._channels: dict[str, int] = {}
        self._path: Path | None = None
        self._closed = False
        # Disk trouble (full, removed, read-only) must not stop scoring: a failed write abandons
        # the file (what was flushed stays readable), counts the records it could not keep, and
        # a new file is tried at most every REOPEN_SECONDS.
        self.write_errors = 0
        self.dropped_records = 0
        self.last_error: str | None = None
        self._retry_at = 0.0
        self._open()

    # -- public API ---------------------------------------------------------------------------

    @property
    def path(self) -> Path:
        """The file currently written to."""
        assert self._path is not None
        return self._path

    def episode_start(
        self,
        robot: str,
        episode: str,
        task: str | None,
        task_embedding_given: bool,
        timeout: int | None,
        stride: int,
        meta: dict | None,
        t_ns: int | None,
        task_embedding: np.ndarray | None = None,
    ) -> None:
        """The episode header from its step-0 chunk; log it before that chunk.

        ``task_embedding`` (the vector a client sent instead of, or beside, the task text) is
        logged as a list when given, so the offline pipeline can train on such episodes.
        """
        self._write_json(
            TOPIC_EPISODE,
            {
                "event": "start",
                "robot": robot,
                "episode": episode,
                "task": task,
                "task_embedding_given": bool(task_embedding_given),
                "task_embedding": None if task_embedding is None else np.asarray(task_embedding, np.float64).tolist(),
                "timeout": _opt_int(timeout),
                "stride": int(stride),
                "meta": meta or {},
                "t_ns": _opt_int(t_ns),
            },
            t_ns,
        )

    def chunk(
        self,
        robot: str,
        episode: str,
        step: int,
        actions: np.ndarray,
        stride: int,
        t_ns: int | None,
        replay: bool,
    ) -> None:
        """One raw (H, D) action chunk, msgpack-encoded."""
        record = {
            "robot": robot,
            "episode": episode,
            "step": int(step),
            "actions": encode_ndarray(actions),
            "stride": int(stride),
            "t_ns": _opt_int(t_ns),
            "replay": bool(replay),
        }
        self._write(TOPIC_CHUNK, self._pack(record), t_ns)

    def features(self, robot: str, episode: str, step: int, tce: float, acm: float, time: float) -> None:
        """The un-normalised [TCE, ACM, time] the probe was fed at this step."""
        text = _FEATURES_JSON % (
            _json_str(robot), _json_str(episode), int(step), _json_num(tce), _json_num(acm), _json_num(time)
        )
        self._write(TOPIC_FEATURES, text.encode(), None)

    def score(
        self,
        robot: str,
        episode: str,
        step: int,
        p: float | None,
        p_max: float | None,
        alert: bool,
        tau: float,
        t_ns: int | None,
        status: str,
        error_code: str | None = None,
    ) -> None:
        """The reply sent for one chunk (``p`` is None for resync and error replies)."""
        text = _SCORE_JSON % (
            _json_str(robot),
            _json_str(episode),
            int(step),
            _json_num(p),
            _json_num(p_max),
            "true" if alert else "false",
            _json_num(tau),
            "null" if t_ns is None else int(t_ns),
            _json_str(status),
            _json_opt_str(error_code),
        )
        self._write(TOPIC_SCORE, text.encode(), t_ns)

    def alert(
        self, robot: str, episode: str, step: int, p: float, p_max: float, tau: float, task: str | None, t_ns: int | None
    ) -> None:
        """An episode's first alert, as published."""
        self._write_json(
            TOPIC_ALERT,
            {
                "robot": robot,
                "episode": episode,
                "step": int(step),
                "p": float(p),
                "p_max": float(p_max),
                "tau": float(tau),
                "task": task,
                "t_ns": _opt_int(t_ns),
            },
            t_ns,
        )

    def episode_end(
        self,
        robot: str,
        episode: str,
        outcome: str,
        steps: int,
        p_max: float | None,
        alerted: bool,
        first_alert_step: int | None,
        reason: str,
        meta: dict | None,
        task: str | None,
    ) -> None:
        """The episode summary when its state is freed: ``reason`` says why ("end" from the
        policy, "liveliness", "idle", "restart", ...); ``outcome`` is the label training uses."""
        self._write_json(
            TOPIC_EPISODE,
            {
                "event": "end",
                "robot": robot,
                "episode": episode,
                "task": task,
                "outcome": outcome,
                "steps": int(steps),
                "p_max": _opt_float(p_max),
                "alerted": bool(alerted),
                "first_alert_step": _opt_int(first_alert_step),
                "reason": reason,
                "meta": meta or {},
            },
            None,
        )

    def flush(self) -> None:
        """Hand everything logged so far to the OS (the serving loop calls this when idle)."""
        if self._dirty and self._writer is not None:
            try:
                self._flush(time.monotonic())
            except OSError as exc:
                self._failed(exc)

    def close(self) -> None:
        """Finish the current file (summary, indexes) and fsync it. Idempotent."""
        self._closed = True
        if self._writer is not None:
            try:
                self._finish_file(sync=True)
            except OSError as exc:
                self._failed(exc)

    def health(self) -> dict:
        """For the status document: the current file and the disk errors so far."""
        return {"file": str(self._path) if self._writer is not None else None, "write_errors": self.write_errors,
                "dropped_records": self.dropped_records, "last_error": self.last_error}

    def __enter__(self) -> "McapLog":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals ----------------------------------------------------------------------------

    def _open(self) -> None:
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        while True:  # a restarted sidecar may reuse this second's name: take the next number
            self._seq += 1
            path = self.log_dir / f"{self.prefix}-{stamp}-{self._seq:04d}.mcap"
            try:
                self._file = open(path, "xb")
                break
            except FileExistsError:
                continue
        self._path = path
        self._writer = ChunkWriter(self._file)
        self._channels = {TOPIC_CHUNK: self._writer.register_channel(TOPIC_CHUNK, MessageEncoding.MessagePack, 0)}
        for topic, (name, schema) in SCHEMAS.items():
            schema_id = self._writer.register_schema(name, SchemaEncoding.JSONSchema, json.dumps(schema).encode())
            self._channels[topic] = self._writer.register_channel(topic, MessageEncoding.JSON, schema_id)
        # Magic, header, schemas and channels go to the OS now: a sidecar killed before its first
        # flush leaves a readable (empty) log, not a file the readers cannot recognise.
        self._file.flush()
        now = time.monotonic()
        self._opened_at = now
        self._flush_due = now + self.flush_seconds
        self._dirty = False

    def _finish_file(self, sync: bool) -> None:
        assert self._writer is not None and self._file is not None
        self._writer.finish()
        self._file.flush()
        if sync:
            os.fsync(self._file.fileno())
        self._file.close()
        self._writer = None
        self._file = None
        self._dirty = False

    def _write_json(self, topic: str, record: dict, t_ns: int | None) -> None:
        self._write(topic, self._json(record).encode(), t_ns)

    def _write(self, topic: str, data: bytes, t_ns: int | None) -> None:
        if self._writer is None:
            if self._closed:
                raise RuntimeError("McapLog is closed")
            if not self._reopen():
                self.dropped_records += 1
                return
        try:
            self._append(topic, data, t_ns)
        except OSError as exc:  # the record is in the chunk buffer that _failed counts as lost
            self._failed(exc)

    def _failed(self, exc: OSError) -> None:
        """Abandon the file after a disk error; the records still buffered are counted as lost."""
        self.write_errors += 1
        self.last_error = f"{type(exc).__name__}: {exc}"
        if self._writer is not None:
            self.dropped_records += self._writer.buffered_messages
        log.error("MCAP log %s: %s; records are dropped until a new file can be written", self._path, self.last_error)
        try:
            if self._file is not None:
                self._file.close()
        except OSError:
            pass
        self._writer = self._file = None
        self._dirty = False
        self._retry_at = time.monotonic() + REOPEN_SECONDS

    def _reopen(self) -> bool:
        if time.monotonic() < self._retry_at:
            return False
        try:
            self._open()
            return True
        except OSError as exc:
            self._failed(exc)
            return False

    def _append(self, topic: str, data: bytes, t_ns: int | None) -> None:
        log_time = time.time_ns()
        # publish_time is a u64: a sender clock that is absent (or nonsense) falls back to ours.
        publish_time = int(t_ns) if t_ns is not None and 0 <= t_ns < 1 << 64 else log_time
        wrote_chunk = self._writer.add_message(self._channels[topic], log_time, publish_time, data)
        self._dirty = True
        now = time.monotonic()
        if now >= self._flush_due:
            self._flush(now)
            wrote_chunk = True
        if wrote_chunk and (self._file.tell() >= self.max_bytes or now - self._opened_at >= self.max_seconds):
            self._rotate()

    def _flush(self, now: float) -> None:
        self._writer.flush_chunk()
        self._file.flush()
        self._dirty = False
        self._flush_due = now + self.flush_seconds

    def _rotate(self) -> None:
        # No fsync here: on a busy sidecar that could stall the serving loop for as long as the
        # disk takes to write back a whole file. The OS writes it back on its own.
        self._finish_file(sync=False)
        self._open()
