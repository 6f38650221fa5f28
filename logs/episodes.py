"""Episodes rebuilt from the sidecar's MCAP logs, as plain records (``LoggedEpisode``).

An episode is its ``/actprobe/episode`` start record (task text, timeout, meta, and the task
embedding when the client sent one), its raw chunks from ``/actprobe/chunk`` in step order, and
the outcome of its end record. The logged feature and score records are not read: a reader
recomputes features from the raw chunks. ``actprobe.models`` turns these records into its
``Episode``/``Dataset`` (``models/loaders.py``); this module knows nothing of models.

What the log can contain besides a clean episode, and what becomes of it:

- replayed chunks (``replay: true``, resent after a sidecar restart) and repeats of a step
  already held are skipped: each step is kept once, the first time it was logged; a replay that
  fills steps the log is missing (the last second before a SIGKILL) is used;
- a start record while the episode is open, followed by a fresh (not replayed) step-0 chunk, is a
  restart: the open episode is closed as ``unknown`` and a new one begins, with id
  ``robot/episode#2`` (``#3``, ...); a start followed by replayed chunks is the same episode
  being rebuilt in a new sidecar and continues it, and so does a step-0 chunk with the ``t_ns``
  and the actions of the episode's own step 0 (the client's resend of it, which a sidecar that
  had closed the episode took for a start: a restart has a later ``t_ns``);
- an episode with no end record (the log was cut, or the sidecar stopped) gets ``unknown``;
- an end record with a provisional reason (``moved``: a replica gave the shard away;
  ``log_ended``: ``recover`` closed what a killed sidecar left open) does not end the episode:
  if later records continue it (a rebuild elsewhere), they do, and the real end wins; if
  nothing does, the provisional outcome stands;
- chunks after a missing step are left out (features need consecutive chunks), as are chunks of
  episodes whose start is not in the files read, and episodes without chunks. Each kind left
  out is counted in ``LoggedEpisodes.left_out`` and warned about once;
- so are records the sidecar cannot have written (a hand-made or damaged log's): an episode
  record with missing or mistyped fields (``schema.episode_record_problem``: a robot that is not
  a string, an unknown outcome, meta that is not an object, ...) is left out as if absent, and an
  episode with a stride outside the protocol's 1 to 2^63 - 1 is left out whole.

Several files are read as one stream, their records merged by log time: rotated files of one
sidecar, and the files of several replicas (an episode that moved between replicas is merged in
step order, each step once); a record two files hold alike (a copy of a file) is read once. An
episode left without a real end whose steps are the first steps of one read to its real end
before it, from the same step 0 (its ``t_ns``), is that episode's old owner's part, read late
because the new owner's clock is behind: it is left out, not made an episode of its own. A
file whose ``recover`` output (``X.recovered.mcap``) sits beside it is skipped in favour of that
output, so nothing is counted twice.
"""

from __future__ import annotations

import heapq
import logging
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..clients.protocol import INT64_MAX
from .files import log_files
from .reader import LogStream, Record
from .salvage import stopped_at_damage
from .schema import PROVISIONAL_END_REASONS, TOPIC_CHUNK, TOPIC_EPISODE, episode_record_problem

log = logging.getLogger(__name__)


@dataclass
class LoggedEpisode:
    """One episode as the log holds it."""

    episode_id: str  # "robot/episode", with "#2", "#3", ... for restarts under the same name
    robot: str
    episode: str
    task: str | None  # the task text the client sent, if any
    task_embedding: np.ndarray | None  # (E,) float32, when the client sent a vector
    outcome: str  # from the end record; "unknown" when there is none
    source: str  # the file holding its start record
    chunks: list[np.ndarray]  # raw (H, D) chunks, steps 0..K-1
    strides: np.ndarray  # (K,) int64, the stride of each chunk
    timeout: int | None  # the episode budget in chunks, if the client gave one
    meta: dict  # the start record's meta, updated with the end record's


@dataclass
class LoggedEpisodes:
    """The episodes of a set of log files, and what was left out of them (reason -> count)."""

    name: str  # the file's stem or the folder's name
    episodes: list[LoggedEpisode]
    left_out: dict[str, int] = field(default_factory=dict)
    # files whose reading stopped where a cut tail cannot explain it (``salvage.stopped_at_damage``):
    # (file, what stopped it and how much is left unread); the episodes after that point are missing
    unread: list[tuple[str, str]] = field(default_factory=list)


@dataclass
class _Builder:
    """An episode being put together from its records."""

    episode_id: str
    key: tuple[str, str]  # (robot, episode)
    header: dict  # the start record
    source: str
    chunks: list[np.ndarray] = field(default_factory=list)
    strides: list[int] = field(default_factory=list)
    t0: int | None = None  # t_ns of its step-0 chunk: a chunk of step 0 with it again is a copy, not a restart
    pending_start: dict | None = None  # a start record seen while this episode was open
    provisional: tuple[str, dict] | None = None  # (outcome, meta) of a provisional end record
    pending_source: str = ""
    instance: int = 1  # the n of "#n": which use of the (robot, episode) name


class _Loader:
    def __init__(self) -> None:
        self.open: dict[tuple[str, str], _Builder] = {}
        self.instances: Counter[tuple[str, str]] = Counter()
        self.episodes: list[LoggedEpisode] = []
        self.dropped: Counter[str] = Counter()
        # per (robot, episode): (step-0 t_ns, episode) of those ended for good (``_finish``)
        self.ended: dict[tuple[str, str], list[tuple[int, LoggedEpisode]]] = {}

    def episode(self, record: dict, source: str) -> None:
        """An ``/actprobe/episode`` record: a start or an end."""
        if episode_record_problem(record) is not None:
            self.dropped["episode records with missing or mistyped fields"] += 1
            return
        if record["event"] == "start":
            self.start(record, source)
        else:
            self.end(record)

    def start(self, record: dict, source: str) -> None:
        key = (record["robot"], record["episode"])
        builder = self.open.get(key)
        if builder is None:
            self.open[key] = self._new(key, record, source)
        elif not builder.chunks:
            builder.header, builder.source = record, source
        else:  # restart or rebuild: the next step-0 chunk tells which
            builder.pending_start, builder.pending_source = record, source

    def chunk(self, record: dict) -> None:
        key = (record["robot"], record["episode"])
        builder = self.open.get(key)
        if builder is None:
            self.dropped["chunks of episodes whose start is not in the log"] += 1
            return
        step = record["step"]
        if step == 0 and builder.chunks and not record["replay"]:
            if builder.t0 is not None and record.get("t_ns") == builder.t0 \
                    and np.array_equal(record["actions"], builder.chunks[0]):
                # the episode's own step 0 again: a sidecar that had closed the episode (its
                # robot's liveliness lost) took the client's resend of it for a start
                builder.pending_start = None
                builder.provisional = None
                return
            self._finish(builder, *(builder.provisional or ("unknown", {})), final=False)
            header = builder.pending_start or builder.header
            builder = self.open[key] = self._new(key, header, builder.pending_source or builder.source)
        elif step == 0 and record["replay"]:
            builder.pending_start = None
            builder.provisional = None  # rebuilt elsewhere: the episode goes on
        if step == len(builder.chunks):
            if step == 0:
                builder.t0 = record.get("t_ns")
            builder.chunks.append(record["actions"])
            builder.strides.append(record["stride"])
        elif step > len(builder.chunks):
            self.dropped["chunks after a missing step"] += 1

    def chunk_groups(self, groups: list[tuple], order: bytes) -> None:
        """The chunk records of one compiled walk call, by episode (``LogStream.grouped``). An
        episode whose records just continue it (its next steps in order, no replay, its start
        read) takes them in one piece, which is what ``chunk`` would do with each; any other
        goes through ``chunk`` record by record, the definition. Taking the groups out of file
        order changes nothing: ``chunk`` on one episode's records touches only that episode's
        builder, except for restarts (``_finish`` adds to ``episodes``) and counts, so the
        records of every episode not taken in one piece go through ``chunk`` in file order."""
        slow = None
        get = self.open.get
        for i, (robot, episode, first, steps, strides, _, actions, zeros) in enumerate(groups):
            builder = get((robot, episode))
            if steps is None and builder is not None and first == len(builder.chunks):
                if first == 0:
                    builder.t0 = zeros[0]
                builder.chunks += actions
                builder.strides += strides
            elif slow is None:
                slow = [i]
            else:
                slow.append(i)
        if slow is not None:
            records = {i: _records(groups[i]) for i in slow}
            if len(slow) == 1:
                sequence = [slow[0]] * len(groups[slow[0]][6])
            else:
                sequence = [g for g in np.frombuffer(order, np.int32).tolist() if g in records]
            chunk = self.chunk
            for g in sequence:
                chunk(next(records[g]))

    def end(self, record: dict) -> None:
        key = (record["robot"], record["episode"])
        if record.get("reason") in PROVISIONAL_END_REASONS:
            builder = self.open.get(key)
            if builder is not None:
                builder.provisional = (record["outcome"], record.get("meta") or {})
            return  # (one for an episode already ended elsewhere says nothing new)
        builder = self.open.pop(key, None)
        if builder is None:
            self.dropped["end records of episodes whose start is not in the log"] += 1
            return
        self._finish(builder, record["outcome"], record.get("meta") or {})

    def close(self) -> None:
        for builder in self.open.values():
            self._finish(builder, *(builder.provisional or ("unknown", {})), final=False)
        self.open.clear()
        for what, n in self.dropped.items():
            log.warning("MCAP logs: left out %d %s", n, what)

    def _new(self, key: tuple[str, str], header: dict, source: str) -> _Builder:
        self.instances[key] += 1
        n = self.instances[key]
        episode_id = f"{key[0]}/{key[1]}" + (f"#{n}" if n > 1 else "")
        return _Builder(episode_id, key, header, source, instance=n)

    def _finish(self, builder: _Builder, outcome: str, end_meta: dict, final: bool = True) -> None:
        """Add the episode ``builder`` holds (``final``: it has its real end record)."""
        if not builder.chunks:
            self.dropped["episodes without chunks"] += 1
            return
        if not final and self._part_of_an_ended_one(builder):
            if self.instances[builder.key] == builder.instance:  # its "#n" is free again
                self.instances[builder.key] -= 1
            return
        if not (1 <= min(builder.strides) and max(builder.strides) <= INT64_MAX):  # the protocol's range
            self.dropped["episodes with a stride out of range"] += 1
            return
        header = builder.header
        embedding = header.get("task_embedding")
        self.episodes.append(
            LoggedEpisode(
                episode_id=builder.episode_id,
                robot=builder.key[0],
                episode=builder.key[1],
                task=header.get("task"),
                task_embedding=None if embedding is None else np.asarray(embedding, dtype=np.float32),
                outcome=outcome,
                source=builder.source,
                chunks=builder.chunks,
                strides=np.asarray(builder.strides, dtype=np.int64),
                timeout=header.get("timeout"),
                meta={**(header.get("meta") or {}), **end_meta},
            )
        )
        if final and builder.t0 is not None:
            self.ended.setdefault(builder.key, []).append((builder.t0, self.episodes[-1]))

    def _part_of_an_ended_one(self, builder: _Builder) -> bool:
        """Whether ``builder``, left without a real end, holds the first steps of an episode read
        before it to its real end: the same step 0 (``t_ns``) and the same chunks. That is the
        old owner's part of an episode that moved to a replica whose clock is behind: the new
        owner's records, replays of those steps included, came first in log-time order."""
        for t0, ended in self.ended.get(builder.key, ()):
            if t0 == builder.t0 and len(ended.chunks) >= len(builder.chunks) and all(
                    np.array_equal(a, b) for a, b in zip(builder.chunks, ended.chunks)):
                return True
        return False


def _records(group: tuple):
    """The chunk records (what ``_Loader.chunk`` reads of them) of one group of
    ``LogStream.grouped``, in file order."""
    robot, episode, first, steps, strides, replays, actions, zeros = group
    if steps is None:  # plain: the steps follow each other, no replay
        steps, replays = range(first, first + len(actions)), [False] * len(actions)
    zero_t_ns = iter(zeros or ())  # the group's step-0 records' t_ns, in order (the others' are not read)
    for step, stride, replay, a in zip(steps, strides, replays, actions):
        yield {"robot": robot, "episode": episode, "step": step, "actions": a, "stride": stride, "replay": replay,
               "t_ns": next(zero_t_ns, None) if step == 0 else None}


def read_episodes(path: str | Path, compiled: bool = True) -> LoggedEpisodes:
    """The episodes of a .mcap file, or of all .mcap files under a folder (recursively).

    One file is read through ``LogStream.grouped``: the compiled walk hands over each episode's
    chunk records in one piece (``_Loader.chunk_groups``). ``compiled=False`` reads every record
    through the Python walk and ``_Loader.chunk``, the definitions (the same episodes)."""
    path = Path(path)
    files = log_files([path], prefer_recovered=True)
    if not files:
        raise FileNotFoundError(f"{path}: no .mcap files")
    loader = _Loader()
    if len(files) == 1:  # the common case, and the offline pipeline's reading speed: no merge, no Record
        source, chunk, chunk_groups = str(files[0]), loader.chunk, loader.chunk_groups
        stream = LogStream(files[0], topics=(TOPIC_CHUNK, TOPIC_EPISODE), compiled=compiled)
        streams = [stream]
        for topic, data in stream.grouped():
            if topic is None:
                chunk_groups(*data)
            elif topic == TOPIC_CHUNK:
                chunk(data)
            else:
                loader.episode(data, source)
    else:
        streams = [LogStream(f, topics=(TOPIC_CHUNK, TOPIC_EPISODE), compiled=compiled) for f in files]
        for source, record in merged_records(streams):
            if record.topic == TOPIC_CHUNK:
                loader.chunk(record.data)
            else:
                loader.episode(record.data, source)
    loader.close()
    name = path.stem if path.is_file() else path.name
    unread = [(str(st.path), f"{st.where_it_stopped()}: {st.size - st.stopped_at:,} bytes not read "
                             f"(`actprobe logs recover` salvages what follows)") for st in streams if stopped_at_damage(st)]
    return LoggedEpisodes(name, loader.episodes, dict(loader.dropped), unread)


def merged_records(streams: list[LogStream]):
    """(file, record) of every chunk and episode record, in log-time order across the files.

    A record that another file already gave (same log time, topic and content) is given once: a
    copy of a file beside it (a backup, ``recover -o`` to another name) is then read as the one
    file, not as every episode restarted at each record. Copies meet in the merge because their
    log times are equal."""
    at, seen = None, []  # the records given at log time `at`, with their files
    for source, record in _merge_by_log_time(streams):
        if record.log_time != at:
            at, seen = record.log_time, []
        elif any(source != s and _same_record(record, r) for s, r in seen):
            continue
        seen.append((source, record))
        yield source, record


def _merge_by_log_time(streams: list[LogStream]):
    """(file, record) of the streams merged by log time, ties in the streams' order (what
    ``heapq.merge`` gives), with only the files that overlap in time open at once: a file is
    opened when the merge reaches the log time of its first record (read first, the file then
    closed again). ``heapq.merge`` opened every file at the start, and a folder of 1,100 files
    (45 days of hourly rotation) failed with "Too many open files" under ``ulimit -n 1024``."""
    waiting = []  # (first log time, stream index): not opened yet
    for i, stream in enumerate(streams):
        records = iter(stream)
        first = next(records, None)
        records.close()  # the file is closed again
        if first is not None:
            waiting.append((first.log_time, i))
    waiting.sort(reverse=True)  # popped from the end: the earliest first
    heap: list = []  # (log time, stream index, record, the stream's open iterator)
    while heap or waiting:
        while waiting and (not heap or waiting[-1][0] <= heap[0][0]):
            _first_time, i = waiting.pop()
            records = iter(streams[i])
            record = next(records, None)
            if record is not None:
                heapq.heappush(heap, (record.log_time, i, record, records))
        log_time, i, record, records = heapq.heappop(heap)
        yield str(streams[i].path), record
        following = next(records, None)
        if following is not None:
            heapq.heappush(heap, (following.log_time, i, following, records))


def _same_record(a: Record, b: Record) -> bool:
    if a.topic != b.topic:
        return False
    if a.topic != TOPIC_CHUNK:
        return a.data == b.data
    x, y = a.data, b.data
    return all(x[k] == y[k] for k in ("robot", "episode", "step", "stride", "replay", "t_ns")) \
        and x["actions"].dtype == y["actions"].dtype and np.array_equal(x["actions"], y["actions"])
