"""The sidecar's MCAP log: writer, robust reader, recovery, ``logs`` CLI and the dataset loader.

Every test writes real MCAP files under tmp_path and reads them back with the ``mcap`` package.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from actprobe.cli import main
from actprobe.logs.episodes import read_episodes
from actprobe.logs.errors import LogError, LogReadError
from actprobe.logs.reader import LogStream, iter_records
from actprobe.logs.recover import recover
from actprobe.logs.schema import SCHEMAS, TOPIC_CHUNK, TOPIC_EPISODE, TOPIC_SCORE
from actprobe.logs.summary import summarize
from actprobe.logs.writer import McapLog
from actprobe.models.loaders import load_dataset, load_mcap_dataset
from conftest import chunk_offsets

H, D, STRIDE = 8, 7, 4


def make_chunks(n: int, seed: int, horizon: int = H) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.standard_normal((horizon, D)).astype(np.float32) for _ in range(n)]


def log_episode(
    log: McapLog,
    robot: str,
    episode: str,
    chunks: list[np.ndarray],
    outcome: str | None,
    task: str | None = "pick up the cup",
    embedding: np.ndarray | None = None,
    first_step: int = 0,
    replay: bool = False,
    header: bool = True,
) -> None:
    """Log what the sidecar logs for an episode: start, per chunk chunk/features/score, end."""
    if header:
        log.episode_start(robot, episode, task, embedding is not None, 50, STRIDE, {"seed": 1}, 10, task_embedding=embedding)
    for k, chunk in enumerate(chunks, start=first_step):
        log.chunk(robot, episode, k, chunk, STRIDE, 1000 + k, replay)
        log.features(robot, episode, k, 0.01 * k, 0.5, k / 100)
        log.score(robot, episode, k, 0.1, 0.1, False, 0.7, 1000 + k, "ok")
    if outcome is not None:
        log.episode_end(robot, episode, outcome, first_step + len(chunks), 0.1, False, None, "end", {"took_s": 3}, task)


def write_log(folder: Path, episodes: dict[tuple[str, str], tuple[list[np.ndarray], str | None]], **kw) -> Path:
    with McapLog(folder, **kw) as log:
        for (robot, episode), (chunks, outcome) in episodes.items():
            log_episode(log, robot, episode, chunks, outcome)
        return log.path


def message_count(path: Path) -> int:
    with path.open("rb") as f:
        return make_reader(f, validate_crcs=True).get_summary().statistics.message_count


def test_json_records_validate_against_their_jsonschema(tmp_path):
    jsonschema = pytest.importorskip("jsonschema")
    with McapLog(tmp_path) as log:
        log_episode(log, "r1", "e1", make_chunks(3, 0), "failure")
        log.score("r1", "e2", 0, None, None, False, 0.7, None, "error", "bad_dtype")
        log.alert("r1", "e1", 2, 0.9, 0.9, 0.7, "pick up the cup", 1002)
        path = log.path
    for name, schema in SCHEMAS.values():
        jsonschema.Draft7Validator.check_schema(schema)
    stream = LogStream(path)
    seen = set()
    for schema, channel, message in stream.raw():
        if channel.message_encoding == "json":
            assert schema.encoding == "jsonschema"
            jsonschema.validate(json.loads(message.data), json.loads(schema.data))
            seen.add(channel.topic)
    assert seen == set(SCHEMAS)


def test_round_trip_gives_back_chunks_outcomes_and_headers(tmp_path):
    a, b = make_chunks(5, 1), make_chunks(3, 2, horizon=4)
    embedding = np.linspace(-1, 1, 16, dtype=np.float32)
    with McapLog(tmp_path) as log:
        log_episode(log, "r1", "e1", a, "success")
        log_episode(log, "r2", "e1", b, "failure", task=None, embedding=embedding)
    dataset = load_dataset(tmp_path)
    by_id = {e.episode_id: e for e in dataset.episodes}
    assert set(by_id) == {"r1/e1", "r2/e1"}
    first, second = by_id["r1/e1"], by_id["r2/e1"]
    assert [c.tolist() for c in first.chunks] == [c.tolist() for c in a]
    assert [c.tolist() for c in second.chunks] == [c.tolist() for c in b]
    assert first.strides.tolist() == [STRIDE] * 5
    assert (first.outcome, second.outcome) == ("success", "failure")
    assert first.task == first.task_id == "pick up the cup"
    assert first.timeout == 50 and first.meta == {"seed": 1, "took_s": 3}
    np.testing.assert_array_equal(second.embedding, embedding)
    assert second.task is None and second.task_id.startswith("embedding:")
    assert dataset.embeddings == {}


def test_finished_file_has_summary_that_make_reader_reads(tmp_path):
    path = write_log(tmp_path, {("r1", "e1"): (make_chunks(4, 0), "success")})
    with path.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        scores = list(reader.iter_messages(topics=[TOPIC_SCORE]))
    assert summary.statistics.message_count == 2 + 3 * 4
    assert len(scores) == 4 and summary.chunk_indexes
    assert {c.topic: c.message_encoding for c in summary.channels.values()}[TOPIC_CHUNK] == "protobuf"


def test_flush_hands_records_to_the_file_before_close(tmp_path):
    log = McapLog(tmp_path, flush_seconds=3600)
    log_episode(log, "r1", "e1", make_chunks(3, 0), None)
    log.flush()
    stream = LogStream(log.path)
    assert len(list(stream)) == 1 + 3 * 3 and stream.truncated
    log.close()


def test_rotation_by_size_gives_several_files_that_all_load(tmp_path):
    episodes = {("r1", f"e{i}"): (make_chunks(20, i), "failure" if i % 2 else "success") for i in range(6)}
    write_log(tmp_path, episodes, max_bytes=8_000, flush_seconds=0.0)
    files = sorted(tmp_path.glob("actprobe-*.mcap"))
    assert len(files) >= 3
    assert all(message_count(f) > 0 for f in files)
    dataset = load_mcap_dataset(tmp_path)
    assert sorted(e.episode_id for e in dataset.episodes) == [f"r1/e{i}" for i in range(6)]
    assert all(e.length == 20 for e in dataset.episodes)


def _slow_robot(log: McapLog, chunks: int, pause: float = 0.0) -> None:
    """A robot whose chunks come one at a time, the idle loop flushing after each."""
    log_episode(log, "r1", "e0", [], None)
    for k, chunk in enumerate(make_chunks(chunks, 1)):
        log.chunk("r1", "e0", k, chunk, STRIDE, 1000 + k, False)
        log.flush()
        time.sleep(pause)


def test_rotation_by_size_holds_when_the_serving_loop_flushes_between_records(tmp_path):
    """The idle loop's flush after each chunk (a slow robot) must not put rotation off."""
    with McapLog(tmp_path, max_bytes=20_000) as log:
        _slow_robot(log, 300)
    sizes = [f.stat().st_size for f in sorted(tmp_path.glob("actprobe-*.mcap"))]
    # over by the summary written at the end, whose index has an entry per flush (one per record here)
    assert len(sizes) >= 3 and max(sizes[:-1]) <= 1.5 * 20_000


def test_rotation_by_time_holds_when_the_serving_loop_flushes_between_records(tmp_path):
    with McapLog(tmp_path, max_seconds=0.2) as log:
        _slow_robot(log, 30, pause=0.05)
    assert len(list(tmp_path.glob("actprobe-*.mcap"))) >= 5  # 1.5 s at one file per 0.2 s


def test_rotation_by_time_gives_several_files_that_all_load(tmp_path):
    with McapLog(tmp_path, max_seconds=0.1, flush_seconds=0.02) as log:
        log.episode_start("r1", "e1", "stack", False, None, STRIDE, None, None)
        chunks = make_chunks(12, 0)
        for k, chunk in enumerate(chunks):
            log.chunk("r1", "e1", k, chunk, STRIDE, None, False)
            time.sleep(0.03)
        log.episode_end("r1", "e1", "success", 12, 0.2, False, None, "end", None, "stack")
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) >= 3
    (episode,) = load_mcap_dataset(tmp_path).episodes
    assert episode.length == 12 and episode.outcome == "success"


def test_cut_file_streams_its_records_and_recovers_to_a_valid_file(tmp_path):
    path = write_log(tmp_path, {("r1", f"e{i}"): (make_chunks(30, i), "success") for i in range(3)}, flush_seconds=0.0)
    full = [(r.topic, r.log_time) for r in iter_records(path)]
    data = path.read_bytes()
    for cut, expected in ((len(data) - 1, len(full)), (len(data) // 2, None)):
        cut_path = tmp_path / f"cut{cut}.mcap"
        cut_path.write_bytes(data[:cut])
        stream = LogStream(cut_path)
        streamed = [(r.topic, r.log_time) for r in stream]
        assert stream.truncated and streamed == full[: len(streamed)]
        assert len(streamed) == expected if expected else 0 < len(streamed) < len(full)
        result = recover(cut_path, tmp_path / f"cut{cut}.recovered.mcap")
        # every readable record, and an end record for each episode the cut left open
        assert result.truncated and result.messages == len(streamed) + result.closed == message_count(result.dst)


def _write_until_killed(folder: str, written) -> None:
    """Child process: log steadily, publishing how many records went to the log."""
    log = McapLog(folder, flush_seconds=0.5)
    log.episode_start("r1", "e1", "wipe", False, None, STRIDE, None, None)
    chunk = np.ones((H, D), np.float32)
    k = 0
    while True:
        log.chunk("r1", "e1", k, chunk, STRIDE, time.time_ns(), False)
        log.score("r1", "e1", k, 0.1, 0.1, False, 0.7, None, "ok")
        k += 1
        written.value = 1 + 2 * k
        time.sleep(0.001)


def test_sigkill_loses_at_most_about_a_second_and_recovers(tmp_path):
    ctx = multiprocessing.get_context("fork")
    written = ctx.Value("q", 0, lock=False)
    child = ctx.Process(target=_write_until_killed, args=(str(tmp_path), written))
    child.start()
    time.sleep(1.8)
    killed_ns = time.time_ns()
    os.kill(child.pid, signal.SIGKILL)
    child.join()
    total = written.value
    (path,) = tmp_path.glob("*.mcap")
    records = list(iter_records(path))
    rate = total / 1.8
    assert total - len(records) <= rate * 1.0, (total, len(records))
    assert records[-1].log_time >= killed_ns - 1_000_000_000
    result = recover(path, tmp_path / "recovered.mcap")
    assert result.truncated and result.closed == 1 and message_count(result.dst) == len(records) + 1


def test_recover_closes_the_episodes_a_killed_sidecar_left_open_as_aborted(tmp_path):
    log = McapLog(str(tmp_path), flush_seconds=0.0)
    log.episode_start("r1", "done", "wipe", False, None, STRIDE, None, None)
    log.episode_start("r1", "open", "wipe", False, None, STRIDE, {"site": "lab"}, None)
    for k, chunk in enumerate(make_chunks(5, 0)):
        for episode in ("done", "open"):
            log.chunk("r1", episode, k, chunk, STRIDE, k, False)
            log.score("r1", episode, k, 0.1 * k, 0.1 * k, k >= 3, 0.25, k, "ok")
    log.alert("r1", "open", 3, 0.3, 0.3, 0.25, "wipe", 3)
    log.episode_end("r1", "done", "success", 5, 0.4, True, 3, "end", None, "wipe")
    log.flush()
    data = log.path.read_bytes()  # the file as a SIGKILL leaves it: no summary, no footer
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(data)
    log.close()
    (tmp_path / "out").mkdir()
    result = recover(cut, tmp_path / "out" / "killed.recovered.mcap")
    assert result.closed == 1
    ends = [r.data for r in iter_records(result.dst) if r.topic == TOPIC_EPISODE and r.data["event"] == "end"]
    assert [(e["episode"], e["outcome"], e["reason"]) for e in ends] == [("done", "success", "end"), ("open", "aborted", "log_ended")]
    closed = ends[1]
    assert closed["steps"] == 5 and closed["p_max"] == pytest.approx(0.4) and closed["first_alert_step"] == 3
    assert closed["meta"] == {"site": "lab"} and closed["task"] == "wipe"


def _write_past_a_file_size_limit(folder: str, limit: int, out, held_bytes: int | None = None) -> None:
    """Child process: a real OS error (EFBIG from RLIMIT_FSIZE) in the middle of logging."""
    import resource

    import actprobe.logs.writer as mcap_log

    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the write fails with EFBIG instead of killing us
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    mcap_log.REOPEN_SECONDS = 0.2
    if held_bytes is not None:
        mcap_log.MAX_HELD_BYTES = held_bytes
    log = McapLog(folder, flush_seconds=0.05)
    written = 0
    chunks = make_chunks(40, 9)
    for e in range(60):
        log_episode(log, "r", f"e{e}", chunks, "success")  # 1 + 3 x 40 + 1 records
        written += 122
        time.sleep(0.01)
    log.close()
    out.put((written, log.health()))


def test_a_disk_error_loses_no_record_the_next_file_takes_those_not_yet_written(tmp_path):
    """The records of the chunk being built when a write fails, and those that come until a new
    file opens, are held and written there first. Before, they were dropped: a 1 s outage lost
    8,161 records (43 of 125 episodes missing, 6 short ones marked aborted)."""
    ctx = multiprocessing.get_context("fork")
    out = ctx.Queue()
    child = ctx.Process(target=_write_past_a_file_size_limit, args=(str(tmp_path), 150_000, out))
    child.start()
    written, health = out.get(timeout=60)
    child.join(10)
    assert child.exitcode == 0  # no exception escaped the writer
    assert health["write_errors"] >= 1 and "File too large" in health["last_error"]
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) >= 2  # a new file was opened after the error
    assert (sum(1 for f in files for _ in iter_records(f)), health["dropped_records"]) == (written, 0)
    assert len(load_dataset(tmp_path).episodes) == 60


def test_records_held_past_their_memory_bound_are_dropped_and_counted(tmp_path):
    ctx = multiprocessing.get_context("fork")
    out = ctx.Queue()
    child = ctx.Process(target=_write_past_a_file_size_limit, args=(str(tmp_path), 150_000, out, 2_000))
    child.start()
    written, health = out.get(timeout=60)
    child.join(10)
    assert child.exitcode == 0
    assert health["dropped_records"] >= 1
    read = sum(1 for f in tmp_path.glob("*.mcap") for _ in iter_records(f))
    assert read + health["dropped_records"] == written  # every record is either in a file or counted


def test_episode_without_end_record_loads_as_unknown(tmp_path):
    path = write_log(tmp_path, {("r1", "e1"): (make_chunks(6, 0), None)}, flush_seconds=0.0)
    data = path.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) - 100])
    path.unlink()
    (episode,) = load_mcap_dataset(tmp_path / "cut.mcap").episodes
    assert episode.outcome == "unknown" and episode.length == 6


def test_replayed_chunks_fill_gaps_without_duplicating_steps(tmp_path):
    chunks = make_chunks(8, 3)
    with McapLog(tmp_path) as log:
        log_episode(log, "r1", "e1", chunks[:5], None)  # the old sidecar logged steps 0..4, then died
        log_episode(log, "r1", "e1", chunks[:7], None, replay=True)  # a new one is sent 0..6 again
        log_episode(log, "r1", "e1", chunks[7:], "failure", first_step=7, header=False)
    (episode,) = load_mcap_dataset(tmp_path).episodes
    assert episode.episode_id == "r1/e1" and episode.outcome == "failure"
    assert [c.tolist() for c in episode.chunks] == [c.tolist() for c in chunks]


def test_repeated_step_is_kept_once(tmp_path):
    chunks = make_chunks(4, 4)
    with McapLog(tmp_path) as log:
        log_episode(log, "r1", "e1", chunks[:3], None)
        log_episode(log, "r1", "e1", [chunks[0] + 1], None, first_step=2, header=False)  # step 2 again
        log_episode(log, "r1", "e1", chunks[3:], "success", first_step=3, header=False)
    (episode,) = load_mcap_dataset(tmp_path).episodes
    assert [c.tolist() for c in episode.chunks] == [c.tolist() for c in chunks]


def test_step0_restart_starts_a_new_episode_record(tmp_path):
    first, second = make_chunks(5, 5), make_chunks(3, 6)
    with McapLog(tmp_path) as log:
        log_episode(log, "r1", "e1", first, None)
        log_episode(log, "r1", "e1", second, "success", task="open the drawer")
    a, b = load_mcap_dataset(tmp_path).episodes
    assert (a.episode_id, a.outcome, a.length, a.task) == ("r1/e1", "unknown", 5, "pick up the cup")
    assert (b.episode_id, b.outcome, b.length, b.task) == ("r1/e1#2", "success", 3, "open the drawer")


def test_recovered_copy_is_loaded_instead_of_its_original(tmp_path):
    path = write_log(tmp_path, {("r1", "e1"): (make_chunks(3, 0), "success")})
    recover(path, path.with_name(path.stem + ".recovered.mcap"))
    assert len(load_mcap_dataset(tmp_path).episodes) == 1


def test_not_an_mcap_file_is_a_clear_error(tmp_path):
    bogus = tmp_path / "bogus.mcap"
    bogus.write_bytes(b"not an mcap file at all")
    with pytest.raises(LogReadError, match="not an MCAP file"):
        list(iter_records(bogus))


def test_summarize_counts_episodes_outcomes_and_alerts(tmp_path):
    with McapLog(tmp_path) as log:
        log_episode(log, "r1", "e1", make_chunks(2, 0), "success")
        log_episode(log, "r2", "e1", make_chunks(2, 1), "failure")
        log.alert("r2", "e1", 1, 0.9, 0.9, 0.7, "pick up the cup", None)
        log_episode(log, "r3", "e1", make_chunks(2, 2), None)
        path = log.path
    s = summarize(path)
    assert (s.episodes, s.outcomes, s.open, s.alerts, s.robots, s.finished) == (
        3, {"success": 1, "failure": 1}, 1, 1, 3, True
    )


def test_logs_ls_prints_a_table_and_json(tmp_path, capsys):
    write_log(tmp_path, {("r1", "e1"): (make_chunks(2, 0), "success"), ("r1", "e2"): (make_chunks(2, 1), "aborted")})
    assert main(["logs", "ls", str(tmp_path)]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].split()[:5] == ["FILE", "SIZE", "STATE", "ROBOTS", "EPISODES"]
    assert "finished" in table[1]
    assert main(["logs", "ls", "--json", str(tmp_path)]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert row["episodes"] == 2 and row["outcomes"] == {"success": 1, "aborted": 1}


def test_logs_ls_says_a_log_damaged_midway_is_damaged_not_finished_or_truncated(tmp_path, capsys):
    """A finished log overwritten midway was listed as "truncated", with the episodes after the
    damage missing from its counts and nothing pointing at ``logs recover``."""
    path = write_log(tmp_path, {("r1", f"e{i}"): (make_chunks(10, i), "success") for i in range(6)}, flush_seconds=0.0)
    data = bytearray(path.read_bytes())
    data[len(data) // 2:len(data) // 2 + 64] = b"\xaa" * 64
    path.write_bytes(bytes(data))
    assert main(["logs", "ls", str(tmp_path)]) == 0
    out, err = capsys.readouterr()
    assert out.splitlines()[1].split()[3] == "damaged" and "logs recover" in err and str(path) in err
    assert main(["logs", "ls", "--json", str(tmp_path)]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert row["state"] == "damaged" and " at byte " in row["damaged"]


def test_logs_ls_says_a_small_killed_log_with_a_hit_chunk_length_is_damaged(tmp_path, capsys):
    """A chunk length overwritten in an unfinished log under 1 MiB read as the kill's cut tail:
    "truncated", with the chunks after it uncounted."""
    path = write_log(tmp_path, {("r1", f"e{i}"): (make_chunks(10, i), "success") for i in range(6)}, flush_seconds=0.0)
    data = bytearray(path.read_bytes()[: int(path.stat().st_size * 0.9)])  # killed: no summary, no footer
    hit = chunk_offsets(bytes(data))[1]
    data[hit + 1:hit + 9] = (len(data) * 2).to_bytes(8, "little")
    path.write_bytes(bytes(data))
    assert main(["logs", "ls", str(tmp_path)]) == 0
    out, err = capsys.readouterr()
    assert out.splitlines()[1].split()[3] == "damaged" and "logs recover" in err


def test_logs_recover_writes_a_valid_file_beside_the_source(tmp_path, capsys):
    path = write_log(tmp_path, {("r1", "e1"): (make_chunks(10, 0), "success")}, flush_seconds=0.0)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) - 50])
    assert main(["logs", "recover", str(cut)]) == 0
    assert "truncated" in capsys.readouterr().out
    assert message_count(tmp_path / "cut.recovered.mcap") == 2 + 3 * 10
    assert main(["logs", "recover", str(cut)]) == 1  # will not overwrite without --force


# ---- the log format in one package: old files, other tools' files, the one array codec ---------

OLD_LOG = Path(__file__).parent / "data" / "log_v0_1.mcap"


def test_a_log_written_before_the_logs_package_reads_back_chunk_for_chunk():
    # tests/data/log_v0_1.mcap was written by sidecar/mcap_log.py (its own array encoder) before
    # the move: r1/a has 5 float32 (8, 7) chunks, r2/b 3 float64 (4, 3) chunks, from one rng.
    rng = np.random.default_rng(7)
    a = [rng.standard_normal((8, 7)).astype(np.float32) for _ in range(5)]
    b = [rng.standard_normal((4, 3)) for _ in range(3)]
    logged = read_episodes(OLD_LOG)
    first, second = logged.episodes
    assert (first.episode_id, first.outcome, first.task, first.timeout) == ("r1/a", "failure", "pick up the cup", 40)
    assert all(x.dtype == np.float32 and np.array_equal(x, y) for x, y in zip(first.chunks, a)) and len(first.chunks) == 5
    assert all(x.dtype == np.float64 and np.array_equal(x, y) for x, y in zip(second.chunks, b)) and len(second.chunks) == 3
    assert first.meta == {"seed": 1, "took_s": 2} and first.strides.tolist() == [4] * 5
    np.testing.assert_array_equal(second.task_embedding, np.linspace(-1, 1, 16).astype(np.float32))
    assert logged.left_out == {}
    assert summarize(OLD_LOG).alerts == 1


def test_a_log_rewritten_with_zstd_chunks_reads_like_the_original(tmp_path):
    from mcap.writer import CompressionType, Writer

    zstd = tmp_path / "zstd.mcap"
    with zstd.open("wb") as f:  # what `mcap compress` does to a log: the same messages, zstd chunks
        writer = Writer(f, compression=CompressionType.ZSTD)
        writer.start()
        ids: dict[int, int] = {}
        for schema, channel, message in LogStream(OLD_LOG).raw():
            if channel.id not in ids:
                sid = 0 if schema is None else writer.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.id] = writer.register_channel(channel.topic, channel.message_encoding, sid)
            writer.add_message(ids[channel.id], message.log_time, message.data, message.publish_time)
        writer.finish()
    with zstd.open("rb") as f:
        assert {c.compression for c in make_reader(f).get_summary().chunk_indexes} == {"zstd"}
    original = [(r.topic, r.log_time, repr(r.data)) for r in iter_records(OLD_LOG)]
    assert [(r.topic, r.log_time, repr(r.data)) for r in iter_records(zstd)] == original


def test_chunk_records_carry_the_array_little_endian_in_c_order(tmp_path):
    from actprobe.logs.chunk_proto import decode_chunk

    chunk = np.arange(12, dtype=">f8").reshape(4, 3)[:, ::2]  # big-endian and not C order
    with McapLog(tmp_path) as log:
        log.chunk("r1", "e1", 0, chunk, STRIDE, None, False)
        path = log.path
    (_, _, message), = [m for m in LogStream(path).raw() if m[1].topic == TOPIC_CHUNK]
    actions = decode_chunk(message.data)["actions"]
    assert actions.dtype == np.dtype("<f8") and np.array_equal(actions, chunk)


def test_a_chunk_whose_array_the_codec_refuses_is_a_log_read_error(tmp_path):
    import msgpack
    from mcap.writer import Writer

    bad = tmp_path / "bad.mcap"
    record = {"robot": "r1", "episode": "e1", "step": 0, "stride": 4, "t_ns": None, "replay": False,
              "actions": {"__ndarray__": True, "data": bytes(8), "dtype": "|O", "shape": [1, 1]}}
    with bad.open("wb") as f:
        writer = Writer(f)
        writer.start()
        channel = writer.register_channel(TOPIC_CHUNK, "msgpack", 0)
        writer.add_message(channel, 1, msgpack.packb(record, use_bin_type=True), 1)
        writer.finish()
    with pytest.raises(LogReadError, match="dtype"):
        list(iter_records(bad))


def test_read_episodes_gives_plain_records_and_counts_what_it_left_out(tmp_path):
    with McapLog(tmp_path) as log:
        log_episode(log, "r1", "e1", make_chunks(3, 0), "success")
        log_episode(log, "r1", "e2", [], "failure")  # no chunks
        log.chunk("r9", "nostart", 0, make_chunks(1, 1)[0], STRIDE, None, False)
    logged = read_episodes(tmp_path)
    (episode,) = logged.episodes
    assert (episode.robot, episode.episode, episode.outcome) == ("r1", "e1", "success")
    assert logged.name == tmp_path.name
    assert logged.left_out == {"episodes without chunks": 1, "chunks of episodes whose start is not in the log": 1}


def test_an_episode_with_neither_task_nor_embedding_is_read_but_not_trained_on(tmp_path):
    with McapLog(tmp_path) as log:
        log_episode(log, "r1", "e1", make_chunks(3, 0), "success", task=None)
        log_episode(log, "r1", "e2", make_chunks(3, 1), "failure")
    assert [e.episode for e in read_episodes(tmp_path).episodes] == ["e1", "e2"]
    assert [e.episode_id for e in load_mcap_dataset(tmp_path).episodes] == ["r1/e2"]


def test_recover_refuses_to_overwrite_its_source_with_a_log_error(tmp_path):
    path = write_log(tmp_path, {("r1", "e1"): (make_chunks(2, 0), "success")})
    with pytest.raises(LogError, match="another destination"):
        recover(path, path)


def test_recover_to_a_folder_is_a_log_error_and_leaves_nothing_beside_it(tmp_path):
    path = write_log(tmp_path / "logs", {("r1", "e1"): (make_chunks(2, 0), "success")})
    (tmp_path / "out").mkdir()
    with pytest.raises(LogError, match="is a folder"):
        recover(path, tmp_path / "out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["logs", "out"]


def test_a_log_file_and_its_recovered_copy_are_not_readable_by_other_users(tmp_path):
    """A log holds robots' task texts, actions and meta; it was written 0644, readable by every
    user of the machine."""
    log = McapLog(tmp_path, flush_seconds=0.0)
    log.episode_start("r1", "e1", "pick up the cup", False, None, 8, None, 1000)
    log.flush()
    path = log.path
    assert path.stat().st_mode & 0o777 & ~0o640 == 0 and path.stat().st_mode & 0o600 == 0o600
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes())
    log.close()
    copy = recover(cut, tmp_path / "cut.recovered.mcap").dst
    assert copy.stat().st_mode & 0o007 == 0


def _records_in(folder: Path) -> int:
    return sum(1 for f in folder.glob("*.mcap") for _ in iter_records(f))


def test_a_log_file_deleted_while_written_is_a_write_error_and_logging_goes_on_in_a_new_file(tmp_path):
    """Its writes still succeed, so nothing had said so until the next rotation (up to an hour):
    every record after the deletion was lost with every health signal green."""
    folder = tmp_path / "logs"
    log = McapLog(folder, flush_seconds=0.01)
    chunks = make_chunks(5, 1)
    log_episode(log, "r", "before", chunks, "success")
    deleted = log.path
    deleted.unlink()
    time.sleep(0.02)
    log_episode(log, "r", "after", chunks, "success")
    log.close()
    health = log.health()
    assert health["write_errors"] == 1 and "deleted" in health["last_error"]
    assert health["file"] is None or Path(health["file"]) != deleted
    written = 2 * (1 + 3 * 5 + 1)
    assert _records_in(folder) + health["dropped_records"] == written  # every record in a file or counted
    assert [e.episode_id for e in load_dataset(folder).episodes][-1] == "r/after"


def test_a_log_folder_removed_while_written_is_made_again(tmp_path):
    import shutil

    folder = tmp_path / "logs"
    log = McapLog(folder, flush_seconds=0.01)
    chunks = make_chunks(5, 2)
    log_episode(log, "r", "before", chunks, "success")
    shutil.rmtree(folder)
    time.sleep(0.02)
    for e in range(3):
        log_episode(log, "r", f"after-{e}", chunks, "success")
        time.sleep(0.02)
    log.close()
    assert log.health()["write_errors"] == 1
    assert [e.episode_id for e in load_dataset(folder).episodes][-1] == "r/after-2"


def _start_on_a_full_disk(folder: str, out) -> None:
    """Child process: the file size limit at 10 bytes (a disk with no room: EFBIG), then room."""
    import resource

    import actprobe.logs.writer as mcap_log

    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    hard = resource.getrlimit(resource.RLIMIT_FSIZE)[1]
    resource.setrlimit(resource.RLIMIT_FSIZE, (10, hard))
    mcap_log.FIRST_REOPEN_SECONDS = 0.05
    log = McapLog(folder, flush_seconds=0.01)  # must not raise: a sidecar serves on a full disk
    full = (log.health(), sorted(p.name for p in Path(folder).iterdir()))
    resource.setrlimit(resource.RLIMIT_FSIZE, (hard, hard))
    time.sleep(0.1)
    log_episode(log, "r", "e", make_chunks(5, 3), "success")
    log.close()
    out.put((full, log.health()))


def test_a_log_opened_on_a_full_disk_leaves_no_empty_file_and_logs_once_there_is_room(tmp_path):
    """A sidecar started on a full log disk had exited 2 (a running one scores on), so killed
    `--workers` replicas could not come back; each attempt had left an empty .mcap file."""
    ctx = multiprocessing.get_context("fork")
    out = ctx.Queue()
    child = ctx.Process(target=_start_on_a_full_disk, args=(str(tmp_path), out))
    child.start()
    (full_health, files_while_full), health = out.get(timeout=60)
    child.join(10)
    assert child.exitcode == 0
    assert full_health["file"] is None and full_health["write_errors"] == 1 and "too large" in full_health["last_error"]
    assert files_while_full == []
    assert [e.episode_id for e in load_dataset(tmp_path).episodes] == ["r/e"]


def _log_until_a_write_fails(folder: str) -> tuple[McapLog, int, int]:
    """In a child process: episodes logged until the file size limit (RLIMIT_FSIZE, 20 kB) fails
    a write; (the log, the episodes begun, the hard limit to give room back with)."""
    import resource

    import actprobe.logs.writer as mcap_log

    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    hard = resource.getrlimit(resource.RLIMIT_FSIZE)[1]
    resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, hard))
    mcap_log.FIRST_REOPEN_SECONDS = 0.05
    log = McapLog(folder, flush_seconds=0.01)
    e = 0
    while log.health()["file"] is not None:
        log_episode(log, "r", f"e{e}", make_chunks(5, 3), "success")
        e += 1
    return log, e, hard


def _idle_after_a_disk_error(folder: str, out) -> None:
    """Child process: a write fails, then room again and only the serving loop's idle flushes."""
    import resource

    log, e, hard = _log_until_a_write_fails(folder)
    resource.setrlimit(resource.RLIMIT_FSIZE, (10, hard))  # still full: this episode's records are held
    log_episode(log, "r", f"e{e}", make_chunks(5, 3), "success")
    failed = log.health()
    resource.setrlimit(resource.RLIMIT_FSIZE, (hard, hard))
    deadline = time.monotonic() + 10
    while log.health()["file"] is None and time.monotonic() < deadline:
        log.flush()  # what Engine.tick does while no chunk comes
        time.sleep(0.01)
    idle = log.health()
    log.close()
    out.put((failed, idle, e + 1))


def test_an_idle_log_opens_a_new_file_once_the_disk_has_room_without_waiting_for_a_record(tmp_path):
    """A quiet fleet's sidecar had stayed unready (/readyz 503), its held records in memory only,
    after the disk was freed: the retry was on the record path alone."""
    ctx = multiprocessing.get_context("fork")
    out = ctx.Queue()
    child = ctx.Process(target=_idle_after_a_disk_error, args=(str(tmp_path), out))
    child.start()
    failed, idle, episodes = out.get(timeout=60)
    child.join(10)
    assert child.exitcode == 0
    assert failed["file"] is None and failed["held_records"] > 0
    assert idle["file"] is not None and idle["held_records"] == 0
    assert len(load_dataset(tmp_path).episodes) == episodes


def _idle_on_a_disk_that_stays_full(folder: str, out) -> None:
    """Child process: a write fails, then only idle flushes for 1 s while the disk stays full."""
    import resource

    log, _e, hard = _log_until_a_write_fails(folder)
    failed = log.health()
    resource.setrlimit(resource.RLIMIT_FSIZE, (10, hard))  # not even a new file's header fits now
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline:
        log.flush()
        time.sleep(0.01)
    out.put((failed, log.health()))
    resource.setrlimit(resource.RLIMIT_FSIZE, (hard, hard))
    log.close()


def test_an_idle_log_on_a_disk_that_stays_full_counts_no_error_per_retry(tmp_path):
    """The idle flush tries a new file at each retry; a try that fails is not one more write
    error (nor a log line): a disk full for an hour would have counted one every 5 s."""
    ctx = multiprocessing.get_context("fork")
    out = ctx.Queue()
    child = ctx.Process(target=_idle_on_a_disk_that_stays_full, args=(str(tmp_path), out))
    child.start()
    failed, after = out.get(timeout=60)
    child.join(10)
    assert after["file"] is None and after["write_errors"] == failed["write_errors"] >= 1


def test_logs_ls_calls_a_file_a_live_sidecar_is_writing_writing_not_truncated(tmp_path):
    from actprobe.logs.summary import summarize
    from actprobe.logs.writer import McapLog

    log = McapLog(tmp_path)
    log.episode_start("r1", "e1", "wipe", False, None, 4, None, 1)
    log.flush()
    (path,) = tmp_path.glob("*.mcap")
    assert summarize(path).state == "writing"
    log.close()
    assert summarize(path).state == "finished"
