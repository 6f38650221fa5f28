"""Reading the sidecar's MCAP logs, finished or not.

A sidecar that was killed (or is still running) leaves a file with no summary and possibly a
half-written chunk at the end. ``mcap.reader.make_reader`` wants the summary, so everything here
streams the file front to back with ``NonSeekingReader(...).iter_messages(log_time_order=False)``
and treats the first unreadable record as the end of the data: what came before it is kept, the
rest is reported as truncated. Chunk CRCs are checked so a torn or garbage tail is never decoded
as data.

- ``iter_records(path)``: decoded messages (JSON objects; msgpack with openpi-style arrays turned
  back into numpy arrays);
- ``recover(src, dst)``: rewrite the readable part of a truncated file into a finished MCAP;
- ``summarize(path)``: episodes, outcomes and alerts of one file, for ``actprobe logs ls``.
"""

from __future__ import annotations

import json
import os
import struct
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import msgpack
import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import CRCValidationError
from mcap.well_known import MessageEncoding
from mcap.writer import CompressionType, Writer

from .mcap_log import TOPIC_ALERT, TOPIC_EPISODE

MCAP_MAGIC = b"\x89MCAP0\r\n"
# What a torn tail makes the stream reader raise: short reads (EndOfFile, struct.error), a bad
# chunk CRC, or a decompressor choking on a partial chunk (lz4 raises RuntimeError).
_TRUNCATION_ERRORS = (McapError, struct.error, CRCValidationError, zstandard.ZstdError, RuntimeError)
# Only plain numeric arrays come back from a log; anything else is a corrupt or foreign file.
_ARRAY_KINDS = "biuf"


class LogReadError(ValueError):
    """The file is not an MCAP log at all (as opposed to a truncated one)."""


@dataclass(frozen=True)
class Record:
    topic: str
    log_time: int  # sidecar wall clock, ns
    publish_time: int  # sender's t_ns when it sent one, else log_time
    data: dict


def decode_ndarray(obj: dict) -> Any:
    """msgpack ``object_hook``: openpi-style ``{"__ndarray__": True, ...}`` maps to arrays."""
    if obj.get("__ndarray__") is not True:
        return obj
    dtype = np.dtype(obj["dtype"])
    if dtype.kind not in _ARRAY_KINDS:
        raise LogReadError(f"array of dtype {dtype} in log")
    return np.frombuffer(obj["data"], dtype=dtype).reshape(obj["shape"])


def decode_message(channel: Channel, data: bytes) -> dict:
    if channel.message_encoding == MessageEncoding.JSON:
        return json.loads(data)
    if channel.message_encoding == MessageEncoding.MessagePack:
        return msgpack.unpackb(data, raw=False, object_hook=decode_ndarray)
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

    def raw(self) -> Iterator[tuple[Schema | None, Channel, Message]]:
        """Undecoded (schema, channel, message) triples in file order."""
        with self.path.open("rb") as f:
            if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise LogReadError(f"{self.path}: not an MCAP file")
            f.seek(0)
            reader = NonSeekingReader(f, validate_crcs=True)
            try:
                for schema, channel, message in reader.iter_messages(log_time_order=False):
                    if self.topics is None or channel.topic in self.topics:
                        yield schema, channel, message
            except _TRUNCATION_ERRORS as exc:
                self.truncated = True
                self.error = str(exc) or type(exc).__name__
            else:
                self.truncated = False

    def __iter__(self) -> Iterator[Record]:
        for _, channel, message in self.raw():
            yield Record(channel.topic, message.log_time, message.publish_time, decode_message(channel, message.data))


def iter_records(path: str | Path, topics: Iterable[str] | None = None) -> Iterator[Record]:
    """Decoded records of a finished or truncated log, in file order (optionally some topics)."""
    return iter(LogStream(path, topics))


def log_files(paths: Iterable[str | Path]) -> list[Path]:
    """The .mcap files named, with folders searched recursively, in name order per folder
    (rotation names sort by time)."""
    files: list[Path] = []
    for path in map(Path, paths):
        if path.is_dir():
            files.extend(sorted(path.rglob("*.mcap")))
        elif path.exists():
            files.append(path)
        else:
            raise FileNotFoundError(f"{path}: no such file or folder")
    return files


@dataclass
class Recovered:
    dst: Path
    messages: int
    per_topic: dict[str, int]
    truncated: bool  # the source had no footer (False: it was already a finished file)
    error: str | None  # what ended the readable data, when truncated


def recover(src: str | Path, dst: str | Path) -> Recovered:
    """Rewrite every readable message of ``src`` into a finished, indexed MCAP at ``dst``.

    Messages keep their channel, schema, times, sequence numbers and bytes. ``dst`` appears only
    once complete (written beside it, then renamed).
    """
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise ValueError(f"{src}: recover writes a new file; give another destination")
    stream = LogStream(src)
    per_topic: Counter[str] = Counter()
    tmp = dst.with_name(dst.name + ".tmp")
    try:
        _copy_messages(stream, tmp, per_topic)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, dst)
    return Recovered(dst, sum(per_topic.values()), dict(per_topic), bool(stream.truncated), stream.error)


def _copy_messages(stream: LogStream, dst: Path, per_topic: Counter[str]) -> None:
    with dst.open("wb") as f:
        writer = Writer(f, compression=CompressionType.LZ4)
        writer.start(profile="", library="actprobe recover")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for schema, channel, message in stream.raw():
            if channel.id not in channel_ids:
                if schema is not None and schema.id not in schema_ids:
                    schema_ids[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
                channel_ids[channel.id] = writer.register_channel(
                    channel.topic,
                    channel.message_encoding,
                    0 if schema is None else schema_ids[schema.id],
                    dict(channel.metadata),
                )
            writer.add_message(
                channel_ids[channel.id],
                log_time=message.log_time,
                data=message.data,
                publish_time=message.publish_time,
                sequence=message.sequence,
            )
            per_topic[channel.topic] += 1
        writer.finish()
        f.flush()
        os.fsync(f.fileno())


@dataclass
class FileSummary:
    path: Path
    bytes: int
    finished: bool
    messages: dict[str, int]  # per topic
    episodes: int  # started in this file, or ended in it having started in an earlier one
    outcomes: dict[str, int] = field(default_factory=dict)  # of the episodes that ended here
    open: int = 0  # started here and not ended (still running, or the log was cut)
    alerts: int = 0
    robots: int = 0
    start_ns: int | None = None
    end_ns: int | None = None

    def to_json(self) -> dict:
        return {**self.__dict__, "path": str(self.path)}


def summarize(path: str | Path) -> FileSummary:
    """Counts for ``actprobe logs ls``; decodes only the episode and alert records."""
    path = Path(path)
    stream = LogStream(path)
    messages: Counter[str] = Counter()
    outcomes: Counter[str] = Counter()
    open_eps: set[tuple[str, str]] = set()
    robots: set[str] = set()
    episodes = alerts = 0
    start_ns = end_ns = None
    for _, channel, message in stream.raw():
        messages[channel.topic] += 1
        start_ns = message.log_time if start_ns is None else min(start_ns, message.log_time)
        end_ns = message.log_time if end_ns is None else max(end_ns, message.log_time)
        if channel.topic == TOPIC_ALERT:
            alerts += 1
        elif channel.topic == TOPIC_EPISODE:
            record = decode_message(channel, message.data)
            key = (record["robot"], record["episode"])
            robots.add(key[0])
            if record["event"] == "start":
                episodes += 1
                open_eps.add(key)
            elif key in open_eps:
                open_eps.discard(key)
                outcomes[record["outcome"]] += 1
            else:
                episodes += 1
                outcomes[record["outcome"]] += 1
    return FileSummary(
        path=path,
        bytes=path.stat().st_size,
        finished=not stream.truncated,
        messages=dict(messages),
        episodes=episodes,
        outcomes=dict(outcomes),
        open=len(open_eps),
        alerts=alerts,
        robots=len(robots),
        start_ns=start_ns,
        end_ns=end_ns,
    )
