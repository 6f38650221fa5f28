"""``recover``: rewrite the readable part of a truncated or damaged log (a killed sidecar's, a
disk's) into a finished, indexed MCAP file, for ``actprobe logs recover`` and for tools that need
a summary section.

A killed sidecar also leaves episodes open: their end record never came. ``recover`` closes each
with an end record of outcome ``aborted`` and reason ``log_ended`` (steps, running max and first
alert from the scores and alerts it logged), so no episode stays open forever in the file. If
the episode went on elsewhere (a restarted sidecar rebuilt it from the client's replay, or
another replica took its shard), that later record supersedes this one when logs are read as a
dataset (``logs/episodes.py``).

The log rotates (``writer.py``), so an episode open at the kill may have started in an earlier
file: the cut file holds only its later records, or none at all when it sent nothing since the
last rotation. Its end record needs what the earlier files say (task and meta from the start,
steps, running max, first alert), so ``recover`` of a cut (or damaged) file reads, after
copying it, the files the same process wrote before it (``earlier_files``: same folder, same
prefix, back to the process's first file, number 0001) and carries in the episodes still open at
the end of the last of them. A finished file needs none of that, and reads none. A cut earlier
file, or one that cannot be read, ends what is carried: what it left open is for
its own recovery to close. Replicas writing one folder with one prefix cannot be told apart by
name (``--workers`` gives each its own folder): an episode of another replica's may then be
closed too, as provisionally as any ``log_ended`` end.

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
from typing import Any, Callable, Sequence

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from .errors import LogError, LogReadError, RecoverError
from .files import LOG_FILE_NAME, being_written, create_log_file
from .reader import decode_message
from .salvage import Damage, SalvageStream
from .schema import (END_LOG_ENDED, SCHEMAS, TOPIC_ALERT, TOPIC_CHUNK, TOPIC_EPISODE, TOPIC_SCORE,
                     episode_record_problem, score_record_problem)
from .writer import episode_end_record


_SIDECAR_TOPICS = frozenset((TOPIC_CHUNK, *SCHEMAS))  # decoded while copied; any other topic is copied unread
_EPISODE_STATE_TOPICS = (TOPIC_EPISODE, TOPIC_SCORE, TOPIC_ALERT)  # what an earlier file is read for

Key = tuple[str, str]  # (robot, episode)
# How much of a rotated log ``recover`` reads back for the episodes a cut file left open (at
# about 20 ms a MB: under a minute); they started within that much of the cut, or stay open.
EARLIER_BYTES = 2 << 30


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
    carried: int = 0  # of ``closed``: the episodes whose start was in an earlier file of the log (it rotated)
    earlier: list[Path] = field(default_factory=list)  # the earlier files read for them, oldest first

    @property
    def bytes_skipped(self) -> int:
        return sum(d.end - d.start for d in self.damaged)


def recover(src: str | Path, dst: str | Path, earlier: Sequence[str | Path] | None = None) -> Recovered:
    """Rewrite every readable message of ``src`` into a finished, indexed MCAP at ``dst``.

    Messages keep their channel, schema, times, sequence numbers and bytes. ``dst`` appears only
    once complete (written beside it, then renamed). ``earlier``: the files the same process
    wrote before ``src``, oldest first, read only when ``src`` needs end records (cut or
    damaged); default ``earlier_files(src)``.
    """
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise RecoverError(f"{src}: recover writes a new file; give another destination")
    if dst.is_dir():  # the rename at the end would fail, after the whole copy
        raise RecoverError(f"{dst}: is a folder; give the recovered file's name")
    if being_written(src):
        raise RecoverError(f"{src}: a running sidecar is writing it (it is not cut; stop that sidecar first, "
                           f"or read it as it is: the readers take an unfinished file)")
    stream = SalvageStream(src, _SIDECAR_TOPICS)
    per_topic: Counter[str] = Counter()
    tmp = dst.with_name(dst.name + ".tmp")
    tmp.unlink(missing_ok=True)  # what an interrupted recover left
    try:
        closed, after_damage, carried, read = _copy_messages(
            stream, tmp, per_topic, lambda: earlier_files(src) if earlier is None else [Path(p) for p in earlier])
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, LogReadError):  # the source holds what no reader reads: copying it would not help
            raise RecoverError(f"{src}: cannot be recovered, nothing was written: {exc}") from exc
        raise
    try:
        os.replace(tmp, dst)
    except OSError:
        tmp.unlink(missing_ok=True)  # nothing left beside it
        raise
    return Recovered(dst, sum(per_topic.values()), dict(per_topic), bool(stream.truncated), stream.error, closed,
                     stream.damaged, stream.messages_lost, stream.no_channel, after_damage, carried, read)


def earlier_files(src: str | Path, max_bytes: int = EARLIER_BYTES) -> list[Path]:
    """The files the process that wrote ``src`` wrote before it, oldest first: those of its
    folder with its prefix and an earlier (time stamp, number), back to the process's first
    (number 0001: each ``McapLog`` numbers its files from 1) or to a number that does not go
    down (another process's file), and no further back than ``max_bytes`` of files (the newest
    one always): a process that ran a month of hourly files would otherwise have all of them
    read. An episode that started before the files read is not closed (the loaders say
    ``unknown``). A file ``recover`` already copied stands for its original when only the copy
    is left. Empty for a name the writer does not give (a renamed copy)."""
    src = Path(src)
    named = LOG_FILE_NAME.fullmatch(src.name)
    if named is None:
        return []
    here = (named["stamp"], int(named["seq"]))
    found: dict[tuple[str, int], tuple[int, Path]] = {}  # (stamp, number) -> (copies, file)
    for path in src.parent.iterdir():
        m = LOG_FILE_NAME.fullmatch(path.name)
        if m is None or m["prefix"] != named["prefix"] or not path.is_file():
            continue
        key, copies = (m["stamp"], int(m["seq"])), m["copies"].count(".recovered")
        if key < here and (key not in found or copies < found[key][0]):
            found[key] = (copies, path)
    chain: list[Path] = []
    seq, total = here[1], 0
    for (_, number), (_, path) in sorted(found.items(), reverse=True):
        if number >= seq:
            break
        total += path.stat().st_size
        if chain and total > max_bytes:  # a long-running process: the newest files only
            break
        chain.append(path)
        seq = number
        if number == 1:
            break
    return chain[::-1]


class _OpenEpisodes:
    """What one file says of each episode still open at its end: enough for its end record.

    An episode whose start is in an earlier file (the log rotated while it ran) is known here
    only by its later records (``later``); ``carry`` joins them to what the earlier files say.
    """

    def __init__(self) -> None:
        self.open: dict[Key, dict] = {}  # started here (or carried in) and not ended
        self.later: dict[Key, dict] = {}  # records of episodes with no start or end here before them
        self.decided: set[Key] = set()  # a start or an end here: what earlier files say is superseded

    def see(self, topic: str, rec: Any, at: int) -> None:
        """One decoded record, read at file offset ``at``. One with mistyped fields is copied as
        it is and says nothing of the episode's end record."""
        if topic == TOPIC_EPISODE:
            if episode_record_problem(rec) is not None:
                return
            key = (rec["robot"], rec["episode"])
            self.decided.add(key)
            self.later.pop(key, None)
            if rec["event"] == "start":
                self.open[key] = _episode(rec.get("task"), rec.get("meta") or {}, at)
            else:
                self.open.pop(key, None)
            return
        if topic == TOPIC_CHUNK:  # (decode_chunk gave robot and episode strings)
            ep = self._of((rec["robot"], rec["episode"]), at)
            if ep is not None:
                ep["at"] = at
            return
        if topic not in (TOPIC_SCORE, TOPIC_ALERT) or score_record_problem(rec) is not None:
            return
        ep = self._of((rec["robot"], rec["episode"]), at)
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

    def _of(self, key: Key, at: int) -> dict | None:
        """The state a chunk, score or alert record of ``key`` adds to: its open episode's, or,
        before any start or end of it here, that of an episode that may have started earlier;
        None after its end here (what follows an end says nothing of it)."""
        ep = self.open.get(key)
        if ep is None and key not in self.decided:
            ep = self.later.setdefault(key, _episode(None, {}, at))
        return ep

    def carry(self, before: dict[Key, dict]) -> set[Key]:
        """Take in the episodes open at the end of the file before (``before``: its ``open``)
        that this file neither ended nor started again: each stays open, with what this file
        added to it (steps and running max go on; the first alert is the earliest). One this
        file holds no record of is open still (last seen: before the file's first record).
        Returns those taken in. What ``later`` holds of an episode whose start is in no
        file read is dropped: the loaders leave such an episode out, so no end is made for it."""
        for key, ep in before.items():
            if key in self.decided:
                continue
            mine = self.later.get(key)
            self.open[key] = {**ep, "at": -1} if mine is None else {
                **ep, "steps": max(ep["steps"], mine["steps"]), "at": mine["at"],
                "p_max": ep["p_max"] if mine["p_max"] is None else mine["p_max"],
                "first_alert": mine["first_alert"] if ep["first_alert"] is None else ep["first_alert"]}
        self.later.clear()
        return {key for key in before if key not in self.decided}

    def end_records(self, every: bool, before: int | None) -> tuple[list[bytes], int, list[Key]]:
        """End records for the episodes still open: ``every`` one (the log was cut), or those
        last seen before offset ``before`` (the start of the last damaged region: their end may
        have been in it; the others were open when the file was closed, and go on in the next
        file); how many were last seen before ``before``; and the episodes closed."""
        chosen = [(key, ep) for key, ep in sorted(self.open.items())
                  if every or (before is not None and ep["at"] < before)]
        return [json.dumps(episode_end_record(
            robot, episode, "aborted", ep["steps"], ep["p_max"], ep["first_alert"] is not None, ep["first_alert"],
            END_LOG_ENDED, ep["meta"], ep["task"])).encode() for (robot, episode), ep in chosen], \
            sum(1 for _, ep in chosen if before is not None and ep["at"] < before), [key for key, _ in chosen]


def _episode(task: str | None, meta: dict, at: int) -> dict:
    """The state ``_OpenEpisodes`` keeps of one episode: from its start record (task, meta), and
    from its scores and alerts (steps, running max, first alert step); ``at``: the offset of its
    last record in the file being read."""
    return {"task": task, "meta": meta, "steps": 0, "p_max": None, "first_alert": None, "at": at}


def _open_at_end(files: Sequence[Path]) -> tuple[dict[Key, dict], int]:
    """The episodes open at the end of the last of ``files`` (one process's log, oldest first),
    each file's records read as ``recover`` reads them (on past damage) and carried into the next;
    and the last log time read (the end records must come after it: the loaders merge files by
    log time, and an end before its episode's start is no end of it).
    A file that is cut, or that cannot be read (a record no reader reads, not an MCAP file, an
    OS error), ends what is carried: its writer died there (or what it says is not known), and
    what it left open is its own recovery's to close."""
    state: dict[Key, dict] = {}
    last_time = 0
    for path in files:
        episodes, stream = _OpenEpisodes(), SalvageStream(path, _SIDECAR_TOPICS)
        try:
            for _, channel, message in stream.raw():
                last_time = max(last_time, message.log_time)
                if channel.topic in _EPISODE_STATE_TOPICS:
                    episodes.see(channel.topic, decode_message(channel, message.data), stream.at)
        except (LogError, OSError):  # not to be read (or gone since listed): src is still recovered
            state = {}
            continue
        episodes.carry(state)
        state = {} if stream.truncated else episodes.open
    return state, last_time


def _copy_messages(stream: SalvageStream, dst: Path, per_topic: Counter[str],
                   earlier: Callable[[], list[Path]]) -> tuple[int, int, int, list[Path]]:
    """Copy every readable message; close the episodes left open, those carried in from the
    ``earlier`` files too (asked for only when the source needs end records). Returns how many
    were closed, how many of them were last seen before a damaged region, how many had started
    in an earlier file, and the earlier files read."""
    episodes = _OpenEpisodes()
    last_time = 0
    with create_log_file(dst) as f:  # a log's copy, as private as the log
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
        read: list[Path] = []
        carried: set[Key] = set()
        if stream.truncated or stream.damaged:
            read = earlier()
            before, earlier_time = _open_at_end(read)
            carried = episodes.carry(before)
            if carried:  # (a kill just after a rotation leaves a file without a message)
                last_time = max(last_time, earlier_time)
        ends, after_damage, keys = episodes.end_records(bool(stream.truncated), stream.damaged[-1].start
                                                        if stream.damaged else None)
        if ends and episode_channel is None:  # only carried episodes, and the file's episode channel lost
            name, schema = SCHEMAS[TOPIC_EPISODE]
            episode_channel = writer.register_channel(TOPIC_EPISODE, MessageEncoding.JSON, writer.register_schema(
                name, SchemaEncoding.JSONSchema, json.dumps(schema).encode()))
        for data in ends:
            last_time += 1
            writer.add_message(episode_channel, log_time=last_time, data=data, publish_time=last_time)
            per_topic[TOPIC_EPISODE] += 1
        writer.finish()
        f.flush()
        os.fsync(f.fileno())
    return len(ends), after_damage, sum(1 for key in keys if key in carried), read
