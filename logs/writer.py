"""``McapLog``: the sidecar's rotating MCAP log of every chunk, feature row, score, alert and
episode start/end (the layout is ``schema.py``; the bytes are written by ``mcap_writer.py``).

Durability. The serving loop is single-threaded and latency-bound, so nothing here fsyncs per
record. The chunk being built lives in memory; ``flush()`` closes it and hands the bytes to the
OS. Every record call checks a monotonic deadline and flushes when ``flush_seconds`` have passed,
and the serving loop calls ``flush()`` when it goes idle, so a process killed with SIGKILL loses
at most about ``flush_seconds`` of records (the OS still holds what was handed to it). ``close()``
(on SIGTERM/SIGINT) writes the summary and index and fsyncs once. A killed writer leaves a file
without a summary; ``actprobe logs recover`` rewrites it.

Rotation. A new file is started when the current one reaches ``max_bytes`` or is older than
``max_seconds``; names sort in time order: ``{prefix}-{UTC YYYYmmddTHHMMSSZ}-{seq:04d}.mcap``.
Retention (``keep_bytes``, 0 = keep everything): each time a file is opened, the folder's oldest
log files are deleted until the folder's log files take at most ``keep_bytes`` (``files.
prune_log_folder``: never the file being written, never another live writer's). Without it a
fleet's logs grow until the disk is full, and then new records are what is lost.
Episodes may span files; the loaders read a folder's files in name order and merge their records
by log time, so a process's log times only increase: when the wall clock steps back (an NTP
correction), records are stamped 1 ns after the last one until the clock catches up. Before,
a step back just after a rotation merged the next file's records ahead of the last ones of the
file before, and the episodes spanning the two lost every chunk after the step.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import time
from datetime import datetime, timezone
from json.encoder import encode_basestring_ascii as _json_str
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from mcap.well_known import MessageEncoding, SchemaEncoding

from .chunk_proto import descriptor_set, encode_chunk
from .errors import LogClosedError
from .files import (DEFAULT_FLUSH_SECONDS, DEFAULT_MAX_BYTES, DEFAULT_MAX_SECONDS, STAMP_FORMAT, create_log_file,
                    hold_while_writing, log_file_name, prune_log_folder)
from .mcap_writer import ChunkWriter
from .schema import (CHUNK_MESSAGE_ENCODING, CHUNK_SCHEMA_ENCODING, CHUNK_SCHEMA_NAME, SCHEMAS, TOPIC_ALERT,
                     TOPIC_CHUNK, TOPIC_EPISODE, TOPIC_FEATURES, TOPIC_SCORE)

_CHUNK_SCHEMA = descriptor_set()
# After a disk error McapLog tries a new file after FIRST_REOPEN_SECONDS, then after twice as
# long each time up to REOPEN_SECONDS, until a flush succeeds (a 1 s outage had cost 5 s of records).
FIRST_REOPEN_SECONDS = 0.5
REOPEN_SECONDS = 5.0
# Errors that say the disk is full (or a size limit is reached), not that the folder is wrong: a
# sidecar starts with them and logs once there is room, as a running one goes on scoring.
DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})
# Records not yet handed to the OS when a write fails, and those that come until a new file can
# be written, are held in memory up to this many bytes and written to the new file first (in log
# time order): a short outage loses nothing. Beyond it they are dropped and counted. At a fleet's
# 1,000 chunks a second (about 1 MB of records) that is a minute of outage.
MAX_HELD_BYTES = 64 << 20
# Every file registers its channels in this order, so a record's channel id is the same in all.
CHANNEL_IDS = {TOPIC_CHUNK: 1, **{topic: i + 2 for i, topic in enumerate(SCHEMAS)}}
# Under the sidecar's logger: a disk error here is the serving process's (``serve -v`` sets its level).
log = logging.getLogger("actprobe.sidecar.log")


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
# dict costs ~5 us, which at 50,000 chunks/s is a quarter of the serving loop's budget. A value
# the record does not have is left out (``_opt``), never written as null (schema.py).
_FEATURES_JSON = '{"robot":%s,"episode":%s,"step":%d%s%s%s}'
_SCORE_JSON = '{"robot":%s,"episode":%s,"step":%d%s%s,"alert":%s,"tau":%s%s,"status":%s%s}'


def _json_num(value: Any) -> str:
    """A JSON number (``value`` finite)."""
    return repr(float(value))


def _opt(prefix: str, value: Any) -> str:
    """``,"name":number`` for a finite number, else nothing (None, NaN and Inf are left out)."""
    if value is None:
        return ""
    value = float(value)
    return prefix + repr(value) if value - value == 0.0 else ""


def _present(record: dict) -> dict:
    """The record without its None fields: an absent value is an absent field (schema.py)."""
    return {k: v for k, v in record.items() if v is not None}


def _opt_int(value: Any) -> int | None:
    return None if value is None else int(value)


def _opt_float(value: Any) -> float | None:
    return None if value is None else float(value)



class McapLog:
    """Rotating, periodically flushed MCAP writer for one sidecar process.

    All methods are meant to be called from the one serving thread; none of them blocks on the
    disk beyond handing a buffered chunk to the OS every ``flush_seconds``.
    """

    def __init__(
        self,
        log_dir: str | Path,
        max_bytes: int = DEFAULT_MAX_BYTES,
        max_seconds: float = DEFAULT_MAX_SECONDS,
        flush_seconds: float = DEFAULT_FLUSH_SECONDS,
        prefix: str = "actprobe",
        keep_bytes: int = 0,
    ) -> None:
        self.log_dir = Path(log_dir)
        self.keep_bytes = int(keep_bytes)
        self.pruned_files = 0  # deleted for retention (keep_bytes)
        self.max_bytes = int(max_bytes)
        self.max_seconds = float(max_seconds)
        self.flush_seconds = float(flush_seconds)
        self.prefix = prefix
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._json = json.JSONEncoder(separators=(",", ":"), default=_json_default).encode
        self._seq = 0
        self._file: BinaryIO | None = None
        self._unlocked_warned = False
        self._writer: ChunkWriter | None = None
        self._path: Path | None = None
        self._closed = False
        # Disk trouble (full, removed, read-only) must not stop scoring: a failed write abandons
        # the file (what was flushed stays readable), holds the records not yet written for the
        # next file (MAX_HELD_BYTES; beyond, they are counted as dropped), and a new file is
        # tried after FIRST_REOPEN_SECONDS, then twice as long each time up to REOPEN_SECONDS.
        self.write_errors = 0
        self.dropped_records = 0
        self.last_error: str | None = None
        self._retry_at = 0.0
        self._reopen_delay = FIRST_REOPEN_SECONDS
        self._records_in_file = 0  # lost with the file if it is deleted while written
        # (channel id, log time, publish time, data): those added since the last flush, and those
        # held while no file can be written (MAX_HELD_BYTES)
        self._unflushed: list[tuple[int, int, int, bytes]] = []
        self._held: list[tuple[int, int, int, bytes]] = []
        self._held_bytes = 0
        self._last_log_time = 0  # log times only increase, across rotations too (readers merge files by them)
        try:
            self._open()
        except OSError as exc:
            if exc.errno not in DISK_FULL_ERRNOS:  # a folder that cannot be written: refuse to start
                raise
            self._failed(exc)  # full: serve, and log once there is room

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
        """One raw (H, D) action chunk (protobuf ``actprobe.Chunk``, ``chunk_proto.py``)."""
        self._write(TOPIC_CHUNK, encode_chunk(robot, episode, int(step), actions, int(stride), _opt_int(t_ns),
                                              bool(replay)), t_ns)

    def features(self, robot: str, episode: str, step: int, tce: float, acm: float, time: float) -> None:
        """The un-normalised [TCE, ACM, time] the probe was fed at this step."""
        text = _FEATURES_JSON % (
            _json_str(robot), _json_str(episode), int(step), _opt(',"tce":', tce), _opt(',"acm":', acm),
            _opt(',"time":', time)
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
            _opt(',"p":', p),
            _opt(',"p_max":', p_max),
            "true" if alert else "false",
            _json_num(tau),
            "" if t_ns is None else ',"t_ns":%d' % int(t_ns),
            _json_str(status),
            "" if error_code is None else ',"error_code":' + _json_str(error_code),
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
            episode_end_record(robot, episode, outcome, steps, p_max, alerted, first_alert_step, reason, meta, task),
            None,
        )

    def flush(self) -> None:
        """Hand everything logged so far to the OS (the serving loop calls this when idle); after a
        disk error, try a new file when the retry is due. Not only on the record path: a quiet
        fleet's sidecar had stayed unready (``/readyz`` 503) and kept its held records in memory
        long after the disk was freed, until the next record came."""
        if self._writer is None and not self._closed:
            self._reopen(count_failure=False)
        if self._dirty and self._writer is not None:
            now = time.monotonic()
            try:
                self._flush(now)
            except OSError as exc:
                self._failed(exc)
                return
            self._check_still_linked()
            # Here too, not only on the record path: an idle loop's flushes push the record path's
            # flush back, and a file given --log-max-bytes 20000 had grown to 81 kB (and one given
            # --log-max-seconds 2 stayed open 7 s), which retention then counted against the rest.
            if self._writer is not None and self._rotation_due(now):
                try:
                    self._rotate()
                except OSError as exc:
                    self._failed(exc)

    def close(self) -> None:
        """Finish the current file (summary, indexes) and fsync it; records still held after a
        disk error get a last try; what no file took then is counted as dropped. Idempotent."""
        self._closed = True
        if self._writer is None and self._held:
            self._retry_at = 0.0
            self._reopen()
        if self._writer is not None:
            try:
                self._finish_file(sync=True)
            except OSError as exc:  # the last chunk's records are held by _failed: nothing takes them now
                self._failed(exc)
        if self._held:  # before, records held by a failed last file were in no file and not counted
            self.dropped_records += len(self._held)  # (14 of 7,320 in tests/test_mcap_log.py, 1 run in 12)
            self._held, self._held_bytes = [], 0

    def discard_if_empty(self) -> bool:
        """Delete the file being written if no record ever went into it, and close the log: a
        sidecar that could not start leaves no log behind (a unit restarting one whose Zenoh
        session could not open had left an empty file at each attempt). Whether it deleted one."""
        if self._writer is None or self._records_in_file or self._unflushed or self._held:
            return False
        self._closed = True
        self._delete_open_file(self._path)
        return True

    def _delete_open_file(self, path: Path) -> None:
        """Close the file being written without finishing it, and delete it."""
        self._writer = None
        try:
            self._file.close()
        except OSError:
            pass
        self._file = None
        path.unlink(missing_ok=True)

    def health(self) -> dict:
        """For the status document: the current file and the disk errors so far (a file deleted
        since the last flush is found here too)."""
        if self._writer is not None:
            self._check_still_linked()
        return {"file": str(self._path) if self._writer is not None else None, "write_errors": self.write_errors,
                "held_records": len(self._held), "pruned_files": self.pruned_files,
                "dropped_records": self.dropped_records, "last_error": self.last_error}

    def __enter__(self) -> "McapLog":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals ----------------------------------------------------------------------------

    def _open(self) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)  # again: it may have been removed meanwhile
        stamp = datetime.now(timezone.utc).strftime(STAMP_FORMAT)
        while True:  # a restarted sidecar may reuse this second's name: take the next number
            self._seq += 1
            path = self.log_dir / log_file_name(self.prefix, stamp, self._seq)
            try:
                self._file = create_log_file(path)
                break
            except FileExistsError:
                continue
        if not hold_while_writing(self._file) and not self._unlocked_warned:  # `logs recover` leaves a locked one alone
            self._unlocked_warned = True
            log.warning("MCAP log %s: the filesystem takes no file locks; `actprobe logs recover` cannot tell this "
                        "sidecar's open file from a killed one's", path)
        self._path = path
        try:
            self._writer = ChunkWriter(self._file)
            chunk_schema = self._writer.register_schema(CHUNK_SCHEMA_NAME, CHUNK_SCHEMA_ENCODING, _CHUNK_SCHEMA)
            channels = {TOPIC_CHUNK: self._writer.register_channel(TOPIC_CHUNK, CHUNK_MESSAGE_ENCODING, chunk_schema)}
            for topic, (name, schema) in SCHEMAS.items():
                schema_id = self._writer.register_schema(name, SchemaEncoding.JSONSchema, json.dumps(schema).encode())
                channels[topic] = self._writer.register_channel(topic, MessageEncoding.JSON, schema_id)
            # Magic, header, schemas and channels go to the OS now: a sidecar killed before its first
            # flush leaves a readable (empty) log, not a file the readers cannot recognise.
            self._file.flush()
        except OSError:  # a full disk: no empty file left behind for each attempt
            self._delete_open_file(path)
            raise
        assert channels == CHANNEL_IDS, channels  # what records held across files rely on
        if self.keep_bytes > 0:  # at each open only: a listing of the folder an hour (or 256 MB)
            pruned = prune_log_folder(self.log_dir, self.keep_bytes, spare=[path])
            if pruned:
                self.pruned_files += len(pruned)
                log.info("MCAP log: deleted %d old file(s) to keep %s under %d bytes (oldest %s)", len(pruned),
                         self.log_dir, self.keep_bytes, pruned[0].name)
        self._records_in_file = 0
        self._unflushed = []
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
        self._unflushed = []

    def _write_json(self, topic: str, record: dict, t_ns: int | None) -> None:
        self._write(topic, self._json(_present(record)).encode(), t_ns)

    def _write(self, topic: str, data: bytes, t_ns: int | None) -> None:
        now = time.monotonic()
        if self._writer is not None and now >= self._flush_due:
            self._check_still_linked()  # before this record: it goes to a new file if this one is gone
        if self._writer is None:
            if self._closed:
                raise LogClosedError("McapLog is closed")
            if not self._reopen():
                self._hold([(CHANNEL_IDS[topic], *self._stamp(t_ns), data)])
                return
        try:
            self._append(topic, data, t_ns, now)
        except OSError as exc:  # the record is among the unflushed ones that _failed holds
            self._failed(exc)

    def _buffered_records(self) -> list[tuple[int, int, int, bytes]]:
        """The records of the chunk being built (not yet written to the file): the last ones
        added. A chunk's records are in the file once it was written (``ChunkWriter.flush_chunk``
        hands it to the OS before its indexes), so only these are lost if the file fails now."""
        n = self._writer.buffered_messages if self._writer is not None else 0
        return self._unflushed[len(self._unflushed) - n:] if n else []

    def _hold(self, records: list[tuple[int, int, int, bytes]]) -> None:
        """Keep ``records`` for the next file, up to MAX_HELD_BYTES; count the rest as dropped."""
        for record in records:
            size = len(record[3])
            if self._held_bytes + size > MAX_HELD_BYTES:
                self.dropped_records += 1
                continue
            self._held.append(record)
            self._held_bytes += size

    def _failed(self, exc: OSError) -> None:
        """Abandon the file after a disk error; the records not yet handed to the OS are held for
        the next file (``_hold``)."""
        self.write_errors += 1
        self.last_error = f"{type(exc).__name__}: {exc}"
        if self._writer is not None:
            self._hold(self._buffered_records())
            self._unflushed = []
        log.error("MCAP log %s: %s; records are held in memory until a new file can be written (at most %d MiB)",
                  self._path, self.last_error, MAX_HELD_BYTES >> 20)
        self._abandon()
        self._back_off()

    def _back_off(self) -> None:
        """The next try at a new file after the current delay, which then doubles (to REOPEN_SECONDS)."""
        self._retry_at = time.monotonic() + min(self._reopen_delay, REOPEN_SECONDS)
        self._reopen_delay = min(2 * self._reopen_delay, REOPEN_SECONDS)

    def _abandon(self) -> None:
        try:
            if self._file is not None:
                self._file.close()
        except OSError:
            pass
        self._writer = self._file = None
        self._dirty = False

    def _check_still_linked(self) -> None:
        """A file deleted while it is written (its folder removed, a clean-up job) takes every
        record written to it since it opened, and its writes still succeed: without this check
        nothing said so until the next rotation (a fault-injection run: 1,380 of 1,380 scores
        after the deletion lost, every health signal green). It counts as a disk error, its
        records as dropped, and a new file is opened at the next record or idle flush."""
        try:
            linked = os.fstat(self._file.fileno()).st_nlink > 0
        except OSError:
            return
        if linked:
            return
        self.write_errors += 1
        buffered = self._buffered_records()  # not written to the deleted file: they go to the new one
        lost = self._records_in_file - len(buffered)
        self.dropped_records += lost
        self._hold(buffered)
        self._unflushed = []
        self.last_error = f"the log file {self._path} was deleted while being written ({lost} records in it lost)"
        log.error("MCAP log: %s; logging goes on in a new file", self.last_error)
        self._abandon()
        self._retry_at = 0.0

    def _reopen(self, count_failure: bool = True) -> bool:
        """A new file, if the retry is due; the held records go into it first. ``count_failure``
        False (the idle flush's tries): a failure to open is not one more write error, nor a log
        line, only the next try later; a disk full for an hour would otherwise have counted one
        error every 5 s with no record written."""
        if time.monotonic() < self._retry_at:
            return False
        try:
            self._open()
        except OSError as exc:
            if count_failure:
                self._failed(exc)
            else:
                self.last_error = f"{type(exc).__name__}: {exc}"
                self._back_off()
            return False
        held, self._held, self._held_bytes = self._held, [], 0
        for i, record in enumerate(held):
            self._unflushed.append(record)
            try:
                wrote_chunk = self._writer.add_message(*record)
            except OSError as exc:  # full again: what is not in the file is held again, then the rest
                self._failed(exc)
                self._hold(held[i + 1:])
                return False
            if wrote_chunk:
                self._unflushed = []
            self._records_in_file += 1
            self._dirty = True
        return True

    def _stamp(self, t_ns: int | None) -> tuple[int, int]:
        """(log time, publish time) of a record logged now."""
        log_time = time.time_ns()
        if log_time <= self._last_log_time:  # the wall clock stepped back (NTP): keep the records in order
            log_time = self._last_log_time + 1
        self._last_log_time = log_time
        # publish_time is a u64: a sender clock that is absent (or nonsense) falls back to ours.
        return log_time, int(t_ns) if t_ns is not None and 0 <= t_ns < 1 << 64 else log_time

    def _append(self, topic: str, data: bytes, t_ns: int | None, now: float) -> None:
        log_time, publish_time = self._stamp(t_ns)
        channel = CHANNEL_IDS[topic]
        self._unflushed.append((channel, log_time, publish_time, data))
        wrote_chunk = self._writer.add_message(channel, log_time, publish_time, data)
        if wrote_chunk:  # in the file: only the chunk being built is kept here
            self._unflushed = []
        self._records_in_file += 1
        self._dirty = True
        if now >= self._flush_due:  # the file was checked to be still linked just before (_write)
            self._flush(now)
            wrote_chunk = True
        if wrote_chunk and self._rotation_due(now):
            self._rotate()

    def _rotation_due(self, now: float) -> bool:
        return self._file.tell() >= self.max_bytes or now - self._opened_at >= self.max_seconds

    def _flush(self, now: float) -> None:
        self._writer.flush_chunk()
        self._file.flush()
        self._dirty = False
        self._flush_due = now + self.flush_seconds
        self._reopen_delay = FIRST_REOPEN_SECONDS  # the disk takes records again
        self._unflushed = []  # with the OS now

    def _rotate(self) -> None:
        # No fsync here: on a busy sidecar that could stall the serving loop for as long as the
        # disk takes to write back a whole file. The OS writes it back on its own.
        self._finish_file(sync=False)
        self._open()


def episode_end_record(robot: str, episode: str, outcome: str, steps: int, p_max: float | None, alerted: bool,
                       first_alert_step: int | None, reason: str, meta: dict | None, task: str | None) -> dict:
    """The ``/actprobe/episode`` end record (written by ``McapLog.episode_end``, and by
    ``recover`` for the episodes a killed sidecar left open)."""
    return _present({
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
    })
