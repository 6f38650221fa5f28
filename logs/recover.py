"""``recover``: rewrite the readable part of a truncated log (a killed sidecar's) into a finished,
indexed MCAP file, for ``actprobe logs recover`` and for tools that need a summary section.

A killed sidecar also leaves episodes open: their end record never came. ``recover`` closes each
with an end record of outcome ``aborted`` and reason ``log_ended`` (steps, running max and first
alert from the scores and alerts it logged), so no episode stays open forever in the file. If
the episode went on elsewhere (a restarted sidecar rebuilt it from the client's replay, or
another replica took its shard), that later record supersedes this one when logs are read as a
dataset (``logs/episodes.py``).

What it copies must be readable: a source holding a record the readers refuse (``LogReadError``:
a record cut inside a CRC-checked chunk, a record of the sidecar's topics that does not decode,
an unreadable channel record, ...) is a ``RecoverError`` and nothing is written, rather than a
"finished" file that no reader reads (a cut or torn tail is not that: it ends the readable data).
A record that decodes but has mistyped fields (one ``schema.episode_record_problem`` or
``score_record_problem`` refuses) is copied as it is and says nothing of the end records.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from .errors import LogReadError, RecoverError
from .reader import LogStream, decode_message
from .schema import (END_LOG_ENDED, SCHEMAS, TOPIC_ALERT, TOPIC_CHUNK, TOPIC_EPISODE, TOPIC_SCORE,
                     episode_record_problem, score_record_problem)
from .writer import episode_end_record


_SIDECAR_TOPICS = frozenset((TOPIC_CHUNK, *SCHEMAS))  # decoded while copied; any other topic is copied unread


@dataclass
class Recovered:
    dst: Path
    messages: int
    per_topic: dict[str, int]
    truncated: bool  # the source had no footer (False: it was already a finished file)
    error: str | None  # what ended the readable data, when truncated
    closed: int = 0  # episodes left open in the source, closed here as aborted (reason log_ended)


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
        closed = _copy_messages(stream, tmp, per_topic)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, LogReadError):  # the source holds what no reader reads: copying it would not help
            raise RecoverError(f"{src}: cannot be recovered, nothing was written: {exc}") from exc
        raise
    os.replace(tmp, dst)
    return Recovered(dst, sum(per_topic.values()), dict(per_topic), bool(stream.truncated), stream.error, closed)


class _OpenEpisodes:
    """What the log says of each episode still open: enough for its end record."""

    def __init__(self) -> None:
        self.open: dict[tuple[str, str], dict] = {}

    def see(self, topic: str, rec: Any) -> None:
        """One decoded record. One with mistyped fields is copied as it is and says nothing of
        the episode's end record."""
        if topic == TOPIC_EPISODE:
            if episode_record_problem(rec) is not None:
                return
            key = (rec["robot"], rec["episode"])
            if rec["event"] == "start":
                self.open[key] = {"task": rec.get("task"), "meta": rec.get("meta") or {}, "steps": 0, "p_max": None,
                                  "first_alert": None}
            else:
                self.open.pop(key, None)
            return
        if topic not in (TOPIC_SCORE, TOPIC_ALERT) or score_record_problem(rec) is not None:
            return
        ep = self.open.get((rec["robot"], rec["episode"]))
        if ep is None:
            return
        step = rec["step"]
        if topic == TOPIC_SCORE and rec.get("status") == "ok":
            ep["steps"] = max(ep["steps"], step + 1)
            if rec.get("p_max") is not None:
                ep["p_max"] = rec["p_max"]
        elif topic == TOPIC_ALERT and ep["first_alert"] is None:
            ep["first_alert"] = step

    def end_records(self) -> list[bytes]:
        return [json.dumps(episode_end_record(
            robot, episode, "aborted", ep["steps"], ep["p_max"], ep["first_alert"] is not None, ep["first_alert"],
            END_LOG_ENDED, ep["meta"], ep["task"])).encode() for (robot, episode), ep in sorted(self.open.items())]


def _copy_messages(stream: LogStream, dst: Path, per_topic: Counter[str]) -> int:
    """Copy every readable message; close the episodes left open. Returns how many were."""
    episodes = _OpenEpisodes()
    last_time = 0
    with dst.open("wb") as f:
        writer = Writer(f, compression=CompressionType.LZ4)
        writer.start(profile="", library="actprobe recover")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        episode_channel = None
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
                if channel.topic == TOPIC_EPISODE:
                    episode_channel = channel_ids[channel.id]
            writer.add_message(
                channel_ids[channel.id],
                log_time=message.log_time,
                data=message.data,
                publish_time=message.publish_time,
                sequence=message.sequence,
            )
            per_topic[channel.topic] += 1
            if channel.topic in _SIDECAR_TOPICS:  # read as the readers will (LogReadError if they cannot)
                episodes.see(channel.topic, decode_message(channel, message.data))
            last_time = max(last_time, message.log_time)
        ends = episodes.end_records() if stream.truncated else []  # a finished file closed its episodes itself
        for data in ends:
            last_time += 1
            writer.add_message(episode_channel, log_time=last_time, data=data, publish_time=last_time)
            per_topic[TOPIC_EPISODE] += 1
        writer.finish()
        f.flush()
        os.fsync(f.fileno())
    return len(ends)
