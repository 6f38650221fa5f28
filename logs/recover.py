"""``recover``: rewrite the readable part of a truncated or damaged log (a killed sidecar's, a
disk's) into a finished, indexed MCAP file, for ``actprobe logs recover`` and for tools that need
a summary section.

A killed sidecar also leaves episodes open: their end record never came. ``recover`` closes each
with an end record of outcome ``aborted`` and reason ``log_ended`` (steps, running max and first
alert from the scores and alerts it logged), so no episode stays open forever in the file. If
the episode went on elsewhere (a restarted sidecar rebuilt it from the client's replay, or
another replica took its shard), that later record supersedes this one when logs are read as a
dataset (``logs/episodes.py``).

Damage in the middle of the file (a chunk whose CRC or decompression fails, a length that runs
past the file, bytes that are no record) does not end what is copied: the source is read with
``salvage.SalvageStream``, which skips to the next record that checks and reads on, and every
region skipped is reported (``Recovered.damaged``, its offsets and reason; ``bytes_skipped``;
``messages_lost`` when the file says how many). A message whose channel record was lost in the
damage takes its channel from the file's summary section when it has one, else it is left out
and counted (``no_channel``). An episode whose end may have been in a damaged region (it was
open, its last record came before the last region) is closed like one a killed sidecar left
open, with reason ``log_ended`` (the reason every reader, older ones included, takes as
provisional: if the episode went on in another file, that supersedes it); ``closed_after_damage``
counts them. An episode whose start was lost keeps its later records as they are: the loaders
leave its chunks out and count them, since its task and stride are not known.

What it copies must be readable: a source holding a record the readers refuse (``LogReadError``:
a record cut inside a chunk whose CRC checks, a record of the sidecar's topics that does not
decode, a message on a channel never defined with no damage before it, ...) is a ``RecoverError``
and nothing is written, rather than a "finished" file that no reader reads (a cut or torn tail
is not that: it ends the readable data; nor is damage: it is skipped). A record that decodes but
has mistyped fields (one ``schema.episode_record_problem`` or ``score_record_problem`` refuses)
is copied as it is and says nothing of the end records.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from .errors import LogReadError, RecoverError
from .reader import decode_message
from .salvage import Damage, SalvageStream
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
    damaged: list[Damage] = field(default_factory=list)  # regions skipped, in file order (empty: none)
    messages_lost: int | None = 0  # source messages not copied, in damaged regions or no_channel; None: not known
    no_channel: int = 0  # messages read whose channel record was lost in the damage (left out)
    closed_after_damage: int = 0  # of ``closed``: the episodes last seen before a damaged region

    @property
    def bytes_skipped(self) -> int:
        return sum(d.end - d.start for d in self.damaged)


def recover(src: str | Path, dst: str | Path) -> Recovered:
    """Rewrite every readable message of ``src`` into a finished, indexed MCAP at ``dst``.

    Messages keep their channel, schema, times, sequence numbers and bytes. ``dst`` appears only
    once complete (written beside it, then renamed).
    """
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise RecoverError(f"{src}: recover writes a new file; give another destination")
    stream = SalvageStream(src, _SIDECAR_TOPICS)
    per_topic: Counter[str] = Counter()
    tmp = dst.with_name(dst.name + ".tmp")
    try:
        closed, after_damage = _copy_messages(stream, tmp, per_topic)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, LogReadError):  # the source holds what no reader reads: copying it would not help
            raise RecoverError(f"{src}: cannot be recovered, nothing was written: {exc}") from exc
        raise
    os.replace(tmp, dst)
    return Recovered(dst, sum(per_topic.values()), dict(per_topic), bool(stream.truncated), stream.error, closed,
                     stream.damaged, stream.messages_lost, stream.no_channel, after_damage)


class _OpenEpisodes:
    """What the log says of each episode still open: enough for its end record."""

    def __init__(self) -> None:
        self.open: dict[tuple[str, str], dict] = {}

    def see(self, topic: str, rec: Any, at: int) -> None:
        """One decoded record, read at file offset ``at``. One with mistyped fields is copied as
        it is and says nothing of the episode's end record."""
        if topic == TOPIC_EPISODE:
            if episode_record_problem(rec) is not None:
                return
            key = (rec["robot"], rec["episode"])
            if rec["event"] == "start":
                self.open[key] = {"task": rec.get("task"), "meta": rec.get("meta") or {}, "steps": 0, "p_max": None,
                                  "first_alert": None, "at": at}
            else:
                self.open.pop(key, None)
            return
        if topic == TOPIC_CHUNK:  # (decode_chunk gave robot and episode strings)
            ep = self.open.get((rec["robot"], rec["episode"]))
            if ep is not None:
                ep["at"] = at
            return
        if topic not in (TOPIC_SCORE, TOPIC_ALERT) or score_record_problem(rec) is not None:
            return
        ep = self.open.get((rec["robot"], rec["episode"]))
        if ep is None:
            return
        ep["at"] = at
        step = rec["step"]
        if topic == TOPIC_SCORE and rec.get("status") == "ok":
            ep["steps"] = max(ep["steps"], step + 1)
            if rec.get("p_max") is not None:
                ep["p_max"] = rec["p_max"]
        elif topic == TOPIC_ALERT and ep["first_alert"] is None:
            ep["first_alert"] = step

    def end_records(self, every: bool, before: int | None) -> tuple[list[bytes], int]:
        """End records for the episodes still open: ``every`` one (the log was cut), or those
        last seen before offset ``before`` (the start of the last damaged region: their end may
        have been in it; the others were open when the file was closed, and go on in the next
        file); and how many were last seen before ``before``."""
        chosen = [(key, ep) for key, ep in sorted(self.open.items())
                  if every or (before is not None and ep["at"] < before)]
        return [json.dumps(episode_end_record(
            robot, episode, "aborted", ep["steps"], ep["p_max"], ep["first_alert"] is not None, ep["first_alert"],
            END_LOG_ENDED, ep["meta"], ep["task"])).encode() for (robot, episode), ep in chosen], \
            sum(1 for _, ep in chosen if before is not None and ep["at"] < before)


def _copy_messages(stream: SalvageStream, dst: Path, per_topic: Counter[str]) -> tuple[int, int]:
    """Copy every readable message; close the episodes left open. Returns how many were, and
    how many of them were last seen before a damaged region."""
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
                episodes.see(channel.topic, decode_message(channel, message.data), stream.at)
            last_time = max(last_time, message.log_time)
        # A finished file closed its episodes itself, but for those whose end was in damage.
        ends, after_damage = episodes.end_records(bool(stream.truncated), stream.damaged[-1].start
                                                  if stream.damaged else None)
        for data in ends:
            last_time += 1
            writer.add_message(episode_channel, log_time=last_time, data=data, publish_time=last_time)
            per_topic[TOPIC_EPISODE] += 1
        writer.finish()
        f.flush()
        os.fsync(f.fileno())
    return len(ends), after_damage
