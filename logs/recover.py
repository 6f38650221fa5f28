"""``recover``: rewrite the readable part of a truncated log (a killed sidecar's) into a finished,
indexed MCAP file, for ``actprobe logs recover`` and for tools that need a summary section."""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from mcap.writer import CompressionType, Writer

from .errors import RecoverError
from .reader import LogStream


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
        raise RecoverError(f"{src}: recover writes a new file; give another destination")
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
