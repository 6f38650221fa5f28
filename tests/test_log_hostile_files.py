"""Damaged, foreign and hostile MCAP files against every reader of the logs (``logs/reader.py``,
``episodes.py``, ``summary.py``, ``recover.py``, the offline pipeline's loaders): a clear
``LogError`` or a documented partial read, never a bare struct/Unicode/Key/Type error, an
allocation the file's size fields ask for, or silently wrong episodes.

Real logs come from the sidecar's writer (``McapLog``); hostile ones are built record by record
here (an MCAP header, channels, and chunk records whose fields are set by hand).
"""

from __future__ import annotations

import io
import os
import json
import struct
import tracemalloc
import zlib
from pathlib import Path

import lz4.frame
import numpy as np
import pytest
import zstandard

from actprobe.logs.chunk_proto import SCHEMA_NAME, descriptor_set, encode_chunk
from actprobe.logs.errors import LogReadError
from actprobe.logs.mcap_writer import ChunkWriter
from actprobe.logs.reader import LogStream, iter_records
from actprobe.logs.schema import (CHUNK_MESSAGE_ENCODING, CHUNK_SCHEMA_ENCODING, TOPIC_ALERT, TOPIC_CHUNK,
                                  TOPIC_EPISODE, TOPIC_SCORE)

# ---- building files record by record ---------------------------------------------------------------

CHUNK, EPISODE, SCORE, ALERT = 1, 2, 3, 4  # the channel ids of _prefix()


def _prefix() -> bytes:
    """An MCAP file's magic, header, the chunk schema and the channels, as the writer starts one."""
    buf = io.BytesIO()
    w = ChunkWriter(buf)
    schema = w.register_schema(SCHEMA_NAME, CHUNK_SCHEMA_ENCODING, descriptor_set())
    w.register_channel(TOPIC_CHUNK, CHUNK_MESSAGE_ENCODING, schema)
    for topic in (TOPIC_EPISODE, TOPIC_SCORE, TOPIC_ALERT):
        w.register_channel(topic, "json", 0)
    return buf.getvalue()


PREFIX = _prefix()
ACTIONS = np.arange(24, dtype=np.float32).reshape(8, 3)
START = {"event": "start", "robot": "r", "episode": "e", "task": "wipe", "meta": {}, "stride": 4}
END = {"event": "end", "robot": "r", "episode": "e", "outcome": "success", "reason": "end", "steps": 3}


def message(channel: int, payload: bytes, t: int = 7) -> bytes:
    return struct.pack("<BQHIQQ", 0x05, 22 + len(payload), channel, 0, t, t) + payload


def episode_record(record) -> bytes:
    return message(EPISODE, json.dumps(record).encode())


def chunk_message(step: int, robot: str = "r", episode: str = "e", stride: int = 4) -> bytes:
    return message(CHUNK, encode_chunk(robot, episode, step, ACTIONS, stride, None, False))


def chunk_record(records: bytes, compression: bytes = b"", data: bytes | None = None, size: int | None = None,
                 crc: int | None = None) -> bytes:
    """A chunk record holding ``records`` (compressed as ``data`` when given), its stated
    uncompressed size and CRC those of ``records`` unless given."""
    data = records if data is None else data
    size = len(records) if size is None else size
    crc = zlib.crc32(records) if crc is None else crc
    body = struct.pack("<QQQII", 0, 0, size, crc, len(compression)) + compression + struct.pack("<Q", len(data)) + data
    return struct.pack("<BQ", 0x06, len(body)) + body


GOOD = episode_record(START) + chunk_message(0) + chunk_message(1) + chunk_message(2) + episode_record(END)


def write(tmp_path: Path, data: bytes, name: str = "hostile.mcap") -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


def read_all(path: Path, compiled: bool = True) -> LogStream:
    stream = LogStream(path, compiled=compiled)
    for _ in stream:
        pass
    return stream


both_walks = pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "python"])


# ---- the MCAP structure ------------------------------------------------------------------------------

@both_walks
def test_a_chunk_record_shorter_than_a_chunk_header_ends_the_readable_data(tmp_path, compiled):
    path = write(tmp_path, PREFIX + chunk_record(GOOD) + struct.pack("<BQ", 0x06, 5) + bytes(5))
    stream = read_all(path, compiled)
    assert stream.truncated and "unreadable chunk" in stream.error
    assert sum(1 for r in iter_records(path, compiled=compiled) if r.topic == TOPIC_CHUNK) == 3  # what came before


def test_a_chunk_compression_name_that_is_not_utf8_is_a_log_read_error(tmp_path):
    path = write(tmp_path, PREFIX + chunk_record(GOOD, compression=b"\xff\xfe"))
    with pytest.raises(LogReadError, match="unsupported chunk compression"):
        read_all(path)


@both_walks
@pytest.mark.parametrize("tail", [
    b"\x05\x01\x02",  # a record header cut by the chunk's end
    struct.pack("<BQ", 0x05, 4) + b"\x01\x00\x00\x00",  # a message shorter than a message header
    message(EPISODE, json.dumps(END).encode())[:-5],  # a message whose length runs past the chunk
], ids=["header-cut", "message-shorter-than-its-header", "message-past-the-chunk"])
def test_a_record_cut_inside_a_crc_checked_chunk_is_a_log_read_error(tmp_path, compiled, tail):
    path = write(tmp_path, PREFIX + chunk_record(GOOD + tail))
    with pytest.raises(LogReadError):
        read_all(path, compiled)


def test_a_message_shorter_than_its_header_is_not_read_from_the_next_records_bytes(tmp_path):
    short = struct.pack("<BQ", 0x05, 4) + b"\x01\x00\x00\x00"
    path = write(tmp_path, PREFIX + chunk_record(episode_record(START) + short + GOOD))
    with pytest.raises(LogReadError, match="shorter than a message header"):
        read_all(path, compiled=False)


@pytest.mark.parametrize("opcode", [0x03, 0x04], ids=["schema", "channel"])
def test_an_unreadable_schema_or_channel_record_is_a_log_read_error(tmp_path, opcode):
    garbage = struct.pack("<BQ", opcode, 6) + b"\x09\x00\x00\x00\xff\xff"
    path = write(tmp_path, PREFIX + chunk_record(garbage + GOOD))
    with pytest.raises(LogReadError, match="unreadable"):
        read_all(path)


def test_a_channel_record_of_a_real_log_with_a_bad_utf8_topic_is_a_log_read_error(tmp_path):
    from actprobe.logs.writer import McapLog

    with McapLog(tmp_path / "log") as log:
        log.episode_start("r", "e", "wipe", False, None, 4, {}, 1)
        path = log.path
    data = bytearray(path.read_bytes())
    at = data.index(TOPIC_EPISODE.encode())  # the episode channel's topic, outside any chunk (no CRC)
    data[at + 1] = 0xFF
    with pytest.raises(LogReadError, match="unreadable channel record"):
        read_all(write(tmp_path, bytes(data)))


@pytest.mark.parametrize("payload", [b"{not json", b'{"task":"\xff"}', b"[" * 100_000 + b"]" * 100_000],
                         ids=["not-json", "not-utf8", "nested-100000-deep"])
def test_a_json_record_that_cannot_be_parsed_is_a_log_read_error(tmp_path, payload):
    path = write(tmp_path, PREFIX + chunk_record(episode_record(START) + message(EPISODE, payload)))
    with pytest.raises(LogReadError, match="not JSON"):
        read_all(path)


# ---- decompression: sizes are never trusted for an allocation ---------------------------------------

@pytest.mark.parametrize("compression", [b"lz4", b"zstd"])
def test_a_chunk_stating_an_exabyte_uncompressed_is_a_log_read_error_not_an_allocation(tmp_path, compression):
    if compression == b"lz4":
        frame = lz4.frame.compress(GOOD, store_size=False)
    else:
        frame = zstandard.ZstdCompressor(write_content_size=False).compress(GOOD)  # no size in the frame
    path = write(tmp_path, PREFIX + chunk_record(GOOD, compression, data=frame, size=1 << 60))
    with pytest.raises(LogReadError, match="over the reader's limit"):
        read_all(path)


def _lz4_frame_claiming(records: bytes, content_size: int) -> bytes:
    """An lz4 frame of ``records`` whose header states ``content_size`` (header checksum fixed)."""
    frame = bytearray(lz4.frame.compress(records, store_size=True))
    assert frame[4] & 0x08  # FLG: content size present, 8 bytes after FLG and BD
    frame[6:14] = struct.pack("<Q", content_size)
    frame[14] = (_xxh32(bytes(frame[4:14])) >> 8) & 0xFF
    return bytes(frame)


def _xxh32(data: bytes) -> int:
    """xxHash32 (seed 0) of fewer than 16 bytes: the lz4 frame header checksum."""
    p1, p2, p3, p4, p5, m = 2654435761, 2246822519, 3266489917, 668265263, 374761393, 0xFFFFFFFF
    rotl = lambda x, r: ((x << r) | (x >> (32 - r))) & m  # noqa: E731
    h, i = (p5 + len(data)) & m, 0
    while i + 4 <= len(data):
        h = rotl((h + struct.unpack_from("<I", data, i)[0] * p3) & m, 17) * p4 & m
        i += 4
    for b in data[i:]:
        h = rotl((h + b * p5) & m, 11) * p1 & m
    h = ((h ^ h >> 15) * p2) & m
    h = ((h ^ h >> 13) * p3) & m
    return h ^ h >> 16


def test_an_lz4_frame_whose_header_claims_a_petabyte_is_not_allocated(tmp_path):
    path = write(tmp_path, PREFIX + chunk_record(GOOD, b"lz4", data=_lz4_frame_claiming(GOOD, 1 << 50)))
    stream = read_all(path)  # (before: MemoryError, lz4 allocating what the frame header states)
    assert stream.truncated and "unreadable chunk" in stream.error


def test_an_lz4_chunk_that_expands_past_its_stated_size_is_unreadable_and_never_expanded(tmp_path):
    bomb = lz4.frame.compress(bytes(32 << 20), store_size=False)  # 32 MiB of zeros in ~130 kB
    path = write(tmp_path, PREFIX + chunk_record(GOOD) + chunk_record(b"", b"lz4", data=bomb, size=1000, crc=0))
    tracemalloc.start()
    try:
        stream = read_all(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert stream.truncated and "unreadable chunk" in stream.error
    assert peak < 4 << 20


def test_a_zstd_frame_stating_more_than_its_chunk_is_unreadable(tmp_path):
    frame = zstandard.ZstdCompressor().compress(GOOD + bytes(1000))
    path = write(tmp_path, PREFIX + chunk_record(GOOD) + chunk_record(GOOD, b"zstd", data=frame, size=len(GOOD), crc=0))
    stream = read_all(path)
    assert stream.truncated and "not the size its record states" in stream.error


# ---- records whose fields have the wrong types (hand-written logs) -----------------------------------

MISTYPED = {  # an episode record the sidecar cannot have written -> what it replaces in a clean episode
    "not-an-object": (START, [1, 2]),
    "no-event": (START, {"robot": "r", "episode": "e"}),
    "no-robot": (START, {"event": "start", "episode": "e", "task": "wipe"}),
    "robot-a-list": (START, {**START, "robot": ["r"]}),
    "robot-an-int": (START, {**START, "robot": 3}),
    "meta-a-list": (START, {**START, "meta": [1, 2]}),
    "task-an-int": (START, {**START, "task": 5}),
    "timeout-a-string": (START, {**START, "timeout": "40"}),
    "timeout-negative": (START, {**START, "timeout": -5}),
    "embedding-of-strings": (START, {**START, "task_embedding": ["a"]}),
    "embedding-nested": (START, {**START, "task_embedding": [[1.0], [2.0, 3.0]]}),
    "no-outcome": (END, {"event": "end", "robot": "r", "episode": "e", "reason": "end"}),
    "outcome-unknown": (END, {**END, "outcome": "exploded"}),
    "outcome-an-object": (END, {**END, "outcome": {"a": 1}}),
    "end-meta-a-string": (END, {**END, "meta": "x"}),
}


def _log_with(tmp_path: Path, bad: dict | list, replaces: dict) -> Path:
    """A clean episode r/e of 3 chunks and a clean r/ok, with one record of r/e replaced by ``bad``."""
    ok = [{**START, "episode": "ok"}, {**END, "episode": "ok"}]
    records = [bad if r is replaces else r for r in (START, END)]
    body = (episode_record(records[0]) + chunk_message(0) + chunk_message(1) + chunk_message(2)
            + episode_record(records[1]) + episode_record(ok[0]) + chunk_message(0, episode="ok")
            + episode_record(ok[1]))
    return write(tmp_path, PREFIX + chunk_record(body))


@pytest.mark.parametrize("replaces,bad", MISTYPED.values(), ids=MISTYPED.keys())
def test_an_episode_record_with_missing_or_mistyped_fields_is_left_out_and_counted(tmp_path, replaces, bad):
    from actprobe.logs.episodes import read_episodes

    logged = read_episodes(_log_with(tmp_path, bad, replaces))
    assert logged.left_out.get("episode records with missing or mistyped fields") == 1
    episodes = {e.episode_id: e for e in logged.episodes}
    assert episodes["r/ok"].outcome == "success"  # the other episode is untouched
    if replaces is END:  # the end is as if absent: the episode ends unknown
        assert episodes["r/e"].outcome == "unknown" and len(episodes["r/e"].chunks) == 3
    else:  # the start is as if absent: its chunks belong to no episode
        assert "r/e" not in episodes


def _some(*names: str) -> pytest.MarkDecorator:
    return pytest.mark.parametrize("replaces,bad", [MISTYPED[n] for n in names], ids=names)


@_some(*(n for n in MISTYPED if n != "robot-an-int"))  # (that one only orphans r/e's chunks)
def test_the_dataset_of_a_log_with_a_mistyped_episode_record_loads_with_well_typed_episodes(tmp_path, replaces, bad):
    from actprobe.models.loaders import load_mcap_dataset

    dataset = load_mcap_dataset(_log_with(tmp_path, bad, replaces))
    assert "r/ok" in {e.episode_id for e in dataset.episodes}
    for e in dataset.episodes:
        assert isinstance(e.task_id, str) and (e.timeout is None or e.timeout >= 2) and isinstance(e.meta, dict)


@_some("not-an-object", "no-event", "no-robot", "robot-a-list", "robot-an-int", "no-outcome", "outcome-unknown",
       "outcome-an-object")  # (the fields summarize reads)
def test_logs_ls_counts_a_mistyped_episode_record_as_a_message_only(tmp_path, replaces, bad):
    from actprobe.logs.summary import summarize

    summary = summarize(_log_with(tmp_path, bad, replaces))
    assert summary.messages[TOPIC_EPISODE] == 4 and summary.robots == 1
    assert summary.episodes == 2 and set(summary.outcomes) <= {"success"}


def test_an_episode_with_a_stride_beyond_int64_is_left_out(tmp_path):
    from actprobe.logs.episodes import read_episodes

    body = episode_record(START) + chunk_message(0, stride=(1 << 64) - 1) + episode_record(END)
    logged = read_episodes(write(tmp_path, PREFIX + chunk_record(body)))
    assert logged.episodes == [] and logged.left_out == {"episodes with a stride out of range": 1}


def test_a_msgpack_chunk_record_with_mistyped_fields_is_a_log_read_error(tmp_path):
    import msgpack
    from mcap.writer import Writer

    from actprobe.clients.msgpack_numpy import encode_array

    path = tmp_path / "old-layout.mcap"
    with path.open("wb") as f:  # the chunk layout of logs written before the protobuf one
        writer = Writer(f)
        writer.start()
        chunk = writer.register_channel(TOPIC_CHUNK, "msgpack", 0)
        record = {"robot": "r", "episode": "e", "step": "0", "stride": 4, "t_ns": None, "replay": False,
                  "actions": encode_array(ACTIONS)}
        writer.add_message(chunk, 1, msgpack.packb(record, use_bin_type=True), 1)
        writer.finish()
    with pytest.raises(LogReadError, match="mistyped"):
        list(iter_records(path))


@pytest.mark.parametrize("payload", [b"[]", b'{"robot": "r", "episode": "e"}'], ids=["a-list", "no-step"])
@both_walks
def test_a_chunk_record_in_json_is_a_log_read_error_naming_the_file(tmp_path, payload, compiled):
    """Readers of chunk records take decode_chunk's checked fields: a JSON chunk channel had
    reached them unchecked (a TypeError or KeyError out of ``train``, ``score`` and ``recover``)."""
    from mcap.writer import Writer

    path = tmp_path / "json-chunks.mcap"
    with path.open("wb") as f:
        writer = Writer(f)
        writer.start()
        episode = writer.register_channel(TOPIC_EPISODE, "json", 0)
        chunk = writer.register_channel(TOPIC_CHUNK, "json", 0)
        writer.add_message(episode, 1, json.dumps(START).encode(), 1)
        writer.add_message(chunk, 2, payload, 2)
        writer.finish()
    with pytest.raises(LogReadError, match=f"^{path}: topic {TOPIC_CHUNK}: a chunk record in 'json'"):
        read_all(path, compiled)


@pytest.mark.parametrize("bad", ["over-the-size-limit", "crc-mismatch"])
def test_recover_reports_a_whole_last_chunk_it_could_not_read_as_damage(tmp_path, bad):
    """A killed writer leaves its last record cut, never whole: a whole one that fails its checks
    lost what it held. As the file's last record it had been reported as a cut tail (exit 0)."""
    from actprobe.cli import main

    last = chunk_record(GOOD, b"lz4", data=lz4.frame.compress(GOOD), size=1 << 40) if bad == "over-the-size-limit" \
        else chunk_record(GOOD, crc=1)
    src = write(tmp_path, PREFIX + chunk_record(GOOD) + last)
    assert main(["logs", "recover", str(src), "-o", str(tmp_path / "out.mcap")]) == 3


def test_recover_reads_a_last_chunk_whose_body_a_power_loss_zeroed_as_a_cut_tail(tmp_path):
    """A host that lost power can leave the file's size written and its last data not: a whole
    last record of zeros, which is no damage (exit 0, as a cut tail)."""
    from actprobe.cli import main

    src = write(tmp_path, PREFIX + chunk_record(GOOD) + struct.pack("<BQ", 0x06, 4096) + bytes(4096))
    assert main(["logs", "recover", str(src), "-o", str(tmp_path / "out.mcap")]) == 0


def test_a_chunk_over_the_size_limit_in_a_folder_names_its_file(tmp_path):
    from actprobe.logs.episodes import read_episodes

    write(tmp_path, PREFIX + chunk_record(GOOD), "good.mcap")
    bad = write(tmp_path, PREFIX + chunk_record(GOOD, b"lz4", data=lz4.frame.compress(GOOD), size=1 << 40), "bad.mcap")
    with pytest.raises(LogReadError, match=f"^{bad}: a chunk of {1 << 40} bytes uncompressed"):
        read_episodes(tmp_path)


# ---- recover ---------------------------------------------------------------------------------------

def _score(step, p_max=0.5, robot="r") -> bytes:
    return message(SCORE, json.dumps({"robot": robot, "episode": "e", "step": step, "status": "ok", "p": 0.5,
                                      "p_max": p_max, "alert": False, "tau": 0.7}).encode())


ODD_SCORES = {
    "p_max-a-string": _score(1, p_max="x"),
    "alert-step-a-string": message(ALERT, json.dumps({"robot": "r", "episode": "e", "step": "x"}).encode()),
    "score-robot-a-list": _score(1, robot=["r"]),
    "start-robot-a-list": episode_record({**START, "robot": ["r"]}),
    "start-robot-an-int": episode_record({**START, "robot": 5}),
}


@pytest.mark.parametrize("odd", ODD_SCORES.values(), ids=ODD_SCORES.keys())
def test_recover_closes_an_open_episode_whatever_odd_records_it_copies(tmp_path, odd):
    from actprobe.logs.recover import recover

    body = episode_record(START) + chunk_message(0) + _score(0, p_max=0.25) + chunk_message(1) + _score(1, 0.5) + odd
    src = write(tmp_path, PREFIX + chunk_record(body))  # a killed sidecar's file: no footer
    result = recover(src, tmp_path / "recovered.mcap")
    assert result.closed == 1
    (end,) = [r.data for r in iter_records(result.dst, (TOPIC_EPISODE,)) if r.data.get("event") == "end"]
    assert (end["robot"], end["episode"], end["outcome"], end["steps"], end["p_max"]) == ("r", "e", "aborted", 2, 0.5)


UNREADABLE = {
    "score-nested-100000-deep": message(SCORE, b"[" * 100_000 + b"]" * 100_000),
    "episode-not-utf8": message(EPISODE, b'{"event":"\xff"}'),
    "chunk-record-cut": message(CHUNK, encode_chunk("r", "e", 1, ACTIONS, 4, None, False)[:-3]),
    "record-cut-inside-the-chunk": b"\x05\x01\x02",
}


@pytest.mark.parametrize("bad", UNREADABLE.values(), ids=UNREADABLE.keys())
def test_recover_of_a_file_holding_a_record_no_reader_reads_is_a_recover_error_and_writes_nothing(tmp_path, bad):
    from actprobe.logs.errors import RecoverError
    from actprobe.logs.recover import recover

    src = write(tmp_path, PREFIX + chunk_record(episode_record(START) + chunk_message(0) + _score(0) + bad))
    with pytest.raises(RecoverError, match="cannot be recovered"):
        recover(src, tmp_path / "recovered.mcap")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hostile.mcap"]


def test_recover_of_a_real_log_whose_episode_channel_encoding_flipped_is_a_recover_error(tmp_path):
    from actprobe.logs.errors import RecoverError
    from actprobe.logs.recover import recover

    src = _killed_sidecar_log(tmp_path / "logs")
    data = bytearray(src.read_bytes())
    at = data.index(TOPIC_EPISODE.encode()) + len(TOPIC_EPISODE) + 4  # the channel's encoding: "json"
    assert data[at : at + 4] == b"json"
    data[at + 2] ^= 0x08  # one bit: "jskn", outside any chunk (no CRC)
    with pytest.raises(RecoverError, match="unsupported message encoding"):
        recover(write(tmp_path, bytes(data)), tmp_path / "recovered.mcap")


def _killed_sidecar_log(folder: Path) -> Path:
    """A real log a killed sidecar leaves: flushed, never closed (no summary, no footer)."""
    from actprobe.logs.writer import McapLog

    log = McapLog(folder, flush_seconds=1e9)
    for name, outcome in (("e1", "success"), ("e2", None)):
        log.episode_start("r", name, "wipe", False, None, 4, {}, 1)
        for k in range(6):
            log.chunk("r", name, k, ACTIONS + k, 4, 1 + k, False)
            log.score("r", name, k, 0.1, 0.1 * k, False, 0.7, 1 + k, "ok")
        if outcome:
            log.episode_end("r", name, outcome, 6, 0.5, False, None, "end", {}, "wipe")
    log.flush()
    return log.path


def test_a_recovered_file_recovered_again_adds_no_episode_to_its_folder(tmp_path):
    from actprobe.cli import main
    from actprobe.logs.episodes import read_episodes

    src = _killed_sidecar_log(tmp_path / "logs")
    assert main(["logs", "recover", str(src)]) == 0
    once = read_episodes(tmp_path / "logs")
    recovered = src.with_name(src.stem + ".recovered.mcap")
    assert main(["logs", "recover", str(recovered)]) == 0  # the default output: X.recovered.recovered.mcap
    twice = read_episodes(tmp_path / "logs")
    def summary(logged):
        return [(e.episode_id, e.outcome, len(e.chunks)) for e in logged.episodes]

    assert summary(twice) == summary(once) == [("r/e1", "success", 6), ("r/e2", "aborted", 6)]
    assert twice.left_out == {}


@pytest.mark.parametrize("command", [
    ["train", "{data}", "--out", "{tmp}/model"],
    ["calibrate", "--model", "{model}", "--data", "{data}", "--out", "{tmp}/model"],
    ["eval", "--model", "{model}", "--data", "{data}", "--out", "{tmp}/eval"],
], ids=lambda c: c[0])  # (score already caught it)
def test_a_command_given_a_damaged_log_says_so_in_one_line(tmp_path, capsys, command):
    from actprobe.cli import main
    from actprobe.models.default_model import default_model_dir

    data = write(tmp_path, PREFIX + chunk_record(GOOD + b"\x05\x01\x02"))  # a record cut inside its chunk
    argv = [a.format(data=data, tmp=tmp_path, model=default_model_dir()) for a in command]
    assert main(argv) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line == f"actprobe {command[0]}: {data}: a chunk ends inside a record header"


def test_an_episode_spanning_a_rotation_keeps_every_step_when_the_wall_clock_steps_back(tmp_path, monkeypatch):
    import time as real_time

    from actprobe.logs import writer
    from actprobe.logs.episodes import read_episodes

    offset = [0]
    monkeypatch.setattr(writer.time, "time_ns", lambda: real_time.monotonic_ns() + 10**18 + offset[0])
    log = writer.McapLog(tmp_path, max_bytes=3000, flush_seconds=0)  # a rotation every few chunks
    log.episode_start("r", "e", "wipe", False, None, 4, {}, 1)
    first = log.path
    for k in range(40):
        log.chunk("r", "e", k, ACTIONS + k, 4, 1 + k, False)
        if log.path != first and offset[0] == 0:
            offset[0] = -10**9  # an NTP step of the sidecar's wall clock, one second back, after a rotation
    log.episode_end("r", "e", "success", 40, 0.1, False, None, "end", {}, "wipe")
    log.close()
    assert len(list(tmp_path.glob("*.mcap"))) > 3
    logged = read_episodes(tmp_path)
    (episode,) = logged.episodes
    assert episode.outcome == "success" and [int(c[0, 0]) for c in episode.chunks] == list(range(40))
    assert logged.left_out == {}


def test_scoring_a_log_whose_action_dimension_changes_mid_episode_names_the_episode_and_the_step(tmp_path, capsys):
    from actprobe.cli import main
    from actprobe.logs.writer import McapLog

    with McapLog(tmp_path / "logs") as log:  # (a hand-made log: the sidecar refuses such a chunk, dim_changed)
        log.episode_start("r", "odd", "wipe the table", False, None, 4, {}, 1)
        for k, d in enumerate((3, 3, 4)):
            log.chunk("r", "odd", k, np.zeros((8, d), np.float32), 4, 1 + k, False)
        log.episode_end("r", "odd", "failure", 3, 0.5, False, None, "end", {}, "wipe the table")
    assert main(["score", str(tmp_path / "logs"), "--quiet", "--out", str(tmp_path / "scores.jsonl")]) == 2
    head, line = capsys.readouterr().err.strip().splitlines()  # its only episode: nothing is left to score
    assert head.startswith("actprobe score: ") and head.endswith("none usable: 1 of 1 episodes, whose data cannot be used:")
    assert line.startswith("  r/odd (") and \
        line.endswith("): the action dimension changes within the episode: D=3 at step 0, D=4 at step 2")


def test_a_large_attachment_in_a_foreign_mcap_file_is_skipped_not_read_into_memory(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "foreign.mcap"
    with path.open("wb") as f:  # what other MCAP tools write beside messages: an attachment (a video, a map)
        writer = Writer(f)
        writer.start()
        channel = writer.register_channel(TOPIC_EPISODE, "json", 0)
        writer.add_message(channel, 1, json.dumps(START).encode(), 1)
        writer.add_attachment(2, 2, "map.bin", "application/octet-stream", bytes(32 << 20))
        writer.finish()
    tracemalloc.start()
    try:
        records = list(iter_records(path))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert [r.data for r in records] == [START] and peak < 4 << 20


def test_logs_recover_to_an_output_it_cannot_write_says_so_in_one_line(tmp_path, capsys):
    from actprobe.cli import main

    src = _killed_sidecar_log(tmp_path / "logs")
    out = tmp_path / "no-such-folder" / "x.mcap"
    assert main(["logs", "recover", str(src), "-o", str(out)]) == 1
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("actprobe logs recover: ") and "No such file or directory" in line


ODD_PLOTTED = {
    "p-a-string": {"step": 1, "status": "ok", "p": "x", "p_max": 0.5, "tau": 0.7},
    "tau-a-string": {"step": 1, "status": "ok", "p": 0.5, "tau": "x"},
    "step-a-string": {"step": "1", "status": "ok", "p": 0.5},
    "robot-a-list": {"robot": ["r"], "step": 1, "status": "ok", "p": 0.5},
    "not-an-object": [1],
}


@pytest.mark.parametrize("odd", ODD_PLOTTED.values(), ids=ODD_PLOTTED.keys())
def test_plot_draws_an_episode_beside_a_mistyped_score_record(tmp_path, odd):
    from actprobe.cli import main

    bad = odd if isinstance(odd, list) else {"robot": "r", "episode": "e", **odd}
    body = (episode_record(START) + chunk_message(0) + _score(0) + message(SCORE, json.dumps(bad).encode())
            + episode_record(END))
    src = write(tmp_path, PREFIX + chunk_record(body))
    assert main(["plot", str(src), "--episode", "r/e", "--out", str(tmp_path / "e.png")]) == 0
    assert (tmp_path / "e.png").stat().st_size > 0



def test_a_chunk_holding_a_record_chunks_cannot_hold_is_a_log_read_error(tmp_path):
    path = write(tmp_path, PREFIX + chunk_record(GOOD + bytes(9 * 1000)))  # 1,000 records of opcode 0, length 0
    with pytest.raises(LogReadError, match="which MCAP chunks cannot hold"):
        read_all(path)


def test_a_zstd_chunk_of_a_million_repeated_records_is_refused_not_parsed(tmp_path):
    records = message(SCORE, b"{}") * (1 << 20)  # 25 MiB of records in ~1 kB: minutes of parsing per kB of file
    frame = zstandard.ZstdCompressor().compress(records)
    path = write(tmp_path, PREFIX + chunk_record(records, b"zstd", data=frame))
    with pytest.raises(LogReadError, match="MAX_CHUNK_RATIO"):
        list(iter_records(path, (TOPIC_EPISODE,)))


def test_each_episode_read_from_several_files_names_the_file_holding_its_start(tmp_path):
    from actprobe.logs.episodes import read_episodes
    from actprobe.logs.writer import McapLog

    paths = {}
    for replica in ("a", "b", "c"):
        with McapLog(tmp_path / replica, prefix=f"replica_{replica}") as log:
            log.episode_start("r", replica, "wipe", False, None, 4, {}, 1)
            log.chunk("r", replica, 0, ACTIONS, 4, 1, False)
            log.episode_end("r", replica, "success", 1, 0.1, False, None, "end", {}, "wipe")
            paths[replica] = str(log.path)
    assert {e.episode: e.source for e in read_episodes(tmp_path).episodes} == paths


def _episodes(logged) -> list:
    return [(e.episode_id, e.outcome, [c.tobytes() for c in e.chunks], e.strides.tolist()) for e in logged.episodes]


@pytest.mark.parametrize("copy", ["backup", "recovered-under-another-name"])
def test_a_copy_of_a_log_in_the_same_folder_tree_adds_no_episode(tmp_path, copy):
    from actprobe.logs.episodes import read_episodes
    from actprobe.logs.recover import recover

    src = _killed_sidecar_log(tmp_path / "logs")
    if copy == "backup":
        (tmp_path / "logs" / "backup").mkdir()
        (tmp_path / "logs" / "backup" / src.name).write_bytes(src.read_bytes())
        alone = read_episodes(src)
    else:  # `actprobe logs recover SRC -o fixed.mcap`: not the default name, so both are read
        alone = read_episodes(recover(src, tmp_path / "logs" / "fixed.mcap").dst)
    for compiled in (True, False):
        together = read_episodes(tmp_path / "logs", compiled=compiled)
        assert _episodes(together) == _episodes(alone) and together.left_out == {}


# ---- recover's contract on cut and bit-flipped real logs (seeded) ----------------------------------

def _recovered_contract(src: Path, dst: Path, again: Path) -> None:
    """``recover`` gave a readable, finished file whose episodes are all closed, and recovering it
    again changes no message; or it refused with a RecoverError."""
    from mcap.reader import make_reader

    from actprobe.logs.errors import RecoverError
    from actprobe.logs.recover import recover

    try:
        result = recover(src, dst)
    except RecoverError:
        return
    with dst.open("rb") as f:
        make_reader(f, validate_crcs=True).get_summary()
    open_: set = set()
    for r in iter_records(dst, (TOPIC_EPISODE,)):
        (open_.add if r.data["event"] == "start" else open_.discard)((r.data["robot"], r.data["episode"]))
    assert not open_, f"{sorted(open_)} left open"
    second = recover(dst, again)
    assert not second.truncated and second.closed == 0 and result.dst == dst

    def messages(path):
        return [(c.topic, m.log_time, m.sequence, m.data) for _, c, m in LogStream(path).raw()]
    assert messages(again) == messages(dst)


@pytest.mark.slow
def test_recover_of_a_log_cut_anywhere_in_its_last_2_kb_keeps_every_score_before_the_cut(tmp_path):
    from mcap.reader import NonSeekingReader

    data = _killed_sidecar_log(tmp_path / "logs").read_bytes()
    cut = tmp_path / "cut.mcap"
    for n in range(max(0, len(data) - 2048), len(data) + 1, 3):
        cut.write_bytes(data[:n])
        intact = set()  # what mcap's own reader reads of the cut file: every score in a whole chunk
        try:
            for _, channel, m in NonSeekingReader(io.BytesIO(data[:n]), validate_crcs=True).iter_messages():
                if channel.topic == TOPIC_SCORE:
                    record = json.loads(m.data)
                    intact.add((record["episode"], record["step"]))
        except Exception:  # noqa: BLE001 - where the cut file ends for mcap's reader
            pass
        _recovered_contract(cut, tmp_path / "r.mcap", tmp_path / "r2.mcap")
        kept = {(r.data["episode"], r.data["step"]) for r in iter_records(tmp_path / "r.mcap", (TOPIC_SCORE,))}
        assert intact <= kept, f"cut at {n}: lost scores {sorted(intact - kept)}"


@pytest.mark.slow
def test_recover_of_a_bit_flipped_log_gives_a_readable_file_or_a_recover_error(tmp_path):
    rng = np.random.default_rng(0)
    data = _killed_sidecar_log(tmp_path / "logs").read_bytes()
    flipped = tmp_path / "flipped.mcap"
    for _ in range(400):
        b = bytearray(data)
        at = int(rng.integers(0, len(b)))
        b[at] ^= 1 << int(rng.integers(0, 8))
        flipped.write_bytes(bytes(b))
        _recovered_contract(flipped, tmp_path / "r.mcap", tmp_path / "r2.mcap")


def test_a_chunk_record_of_100_mib_is_refused_before_it_is_read_into_memory(tmp_path):
    path = write(tmp_path, PREFIX + chunk_record(GOOD) + struct.pack("<BQ", 0x06, 100 << 20))
    with path.open("r+b") as f:
        f.truncate(path.stat().st_size + (100 << 20))  # the record's 100 MiB body (a sparse file: zeros)
    tracemalloc.start()
    try:
        with pytest.raises(LogReadError) as error:
            read_all(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 4 << 20 and "over the reader's limit" in str(error.value)


def _folder_with_entries_that_are_no_logs(tmp_path):
    from actprobe.logs.writer import McapLog

    logs = tmp_path / "logs"
    with McapLog(logs) as log:
        log.episode_start("r1", "e1", "wipe", False, None, 4, None, 1)
        log.score("r1", "e1", 0, 0.1, 0.1, False, 0.7, 1, "ok")
        log.episode_end("r1", "e1", "success", 1, 0.1, False, None, "end", None, "wipe")
    (logs / "zz.mcap").mkdir()
    (logs / "gone.mcap").symlink_to(tmp_path / "nowhere.mcap")
    os.mkfifo(logs / "pipe.mcap")  # a reader that opens it waits for a writer for good
    return logs


@pytest.mark.parametrize("command", [["logs", "ls"], ["plot", "--latest", "1", "--out", "PNG"]])
def test_a_folder_holding_a_folder_a_dangling_link_and_a_fifo_named_mcap_reads_its_logs(tmp_path, command):
    import subprocess
    import sys

    logs = _folder_with_entries_that_are_no_logs(tmp_path)
    argv = [str(tmp_path / "p.png") if a == "PNG" else a for a in command] + [str(logs)]
    run = subprocess.run([sys.executable, "-m", "actprobe.cli", *argv], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0 and "Traceback" not in run.stderr, run.stderr[-2000:]
    if command[0] == "logs":  # the real log's row: finished, 1 robot, 1 episode, 1 success
        (row,) = [line.split() for line in run.stdout.splitlines() if line.endswith(("0", "1")) and ".mcap" in line]
        assert row[3:8] == ["finished", "1", "1", "1", "0"], run.stdout
    else:  # its one episode drawn
        assert "r1/e1" in run.stdout and (tmp_path / "p.png").stat().st_size > 1000, run.stdout


def test_a_fifo_given_as_a_log_is_one_line_not_a_hang(tmp_path):
    import subprocess
    import sys

    os.mkfifo(tmp_path / "pipe.mcap")
    run = subprocess.run([sys.executable, "-m", "actprobe.cli", "logs", "ls", str(tmp_path / "pipe.mcap")],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode != 0 and "not a regular file" in run.stderr and "Traceback" not in run.stderr
