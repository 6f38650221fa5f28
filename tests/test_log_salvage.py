"""``recover`` salvages what follows damage in the middle of a log (``logs/salvage.py``): bytes
overwritten inside a chunk, garbage written over or between records, a damaged file that is also
cut. Every readable record after the damage is copied, every region skipped is reported (offsets,
bytes, messages lost when the file says), episodes come out consistent, and the normal readers
still stop at the damage.

Real logs written by the sidecar's writer (``McapLog``, one chunk per episode: each is flushed
after it) or by ``recover`` itself, then damaged by writing bytes into a copy.
"""

from __future__ import annotations

import struct
from pathlib import Path

import lz4.frame
import numpy as np

from actprobe.cli import main
from actprobe.logs.episodes import read_episodes
from actprobe.logs.reader import LogStream, iter_records
from actprobe.logs.recover import recover
from actprobe.logs.schema import TOPIC_EPISODE, TOPIC_SCORE
from actprobe.logs.writer import McapLog
from test_log_hostile_files import GOOD, PREFIX, SCORE, START, chunk_record, episode_record, message, write
from test_mcap_log import log_episode, make_chunks

STEPS = 4
PER_EPISODE = 2 + 3 * STEPS  # start, chunk + features + score per step, end


def _log(folder: Path, episodes: int = 6, close: bool = False, steps: int = STEPS, horizon: int = 8) -> Path:
    """A sidecar's log of episodes r/e0, r/e1, ..., each in a chunk of its own: killed (no summary,
    no footer) unless ``close``."""
    log = McapLog(folder, flush_seconds=1e9)
    for i in range(episodes):
        log_episode(log, "r", f"e{i}", make_chunks(steps, i, horizon), "success")
        log.flush()
    if close:
        log.close()
    return log.path


def _chunks(path: Path) -> list[tuple[int, int, int, int]]:
    """(offset, end, first log time, last log time) of each chunk record of a log, in file order."""
    data, pos, out = path.read_bytes(), 8, []
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode == 0x02:  # the footer
            break
        if opcode == 0x06:
            out.append((pos, pos + 9 + length, *struct.unpack_from("<QQ", data, pos + 9)))
        pos += 9 + length
    return out


def _messages(path: Path) -> list[tuple]:
    """Every message of a log as the normal reader reads it: topic, times, sequence, bytes."""
    return [(c.topic, m.log_time, m.publish_time, m.sequence, m.data) for _, c, m in LogStream(path).raw()]


def _without(messages: list[tuple], *chunks: tuple) -> list[tuple]:
    """``messages`` but those of ``chunks`` (a log's log times increase: a chunk's are its range)."""
    return [m for m in messages if not any(first <= m[1] <= last for _, _, first, last in chunks)]


def _overwrite(tmp_path: Path, src: Path, at: int, data: bytes, name: str = "damaged.mcap") -> Path:
    damaged = bytearray(src.read_bytes())
    damaged[at : at + len(data)] = data
    return write(tmp_path, bytes(damaged), name)


def _noise(n: int, seed: int = 0) -> bytes:
    return np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes()


def _copied(result) -> list[tuple]:
    """What ``recover`` wrote, without the end records it added."""
    return _messages(result.dst)[: result.messages - result.closed]


def test_a_chunk_overwritten_in_the_middle_loses_only_its_own_messages_and_recover_says_so(tmp_path, capsys):
    src = _log(tmp_path / "logs")
    chunks = _chunks(src)
    at, end = chunks[2][:2]
    damaged = _overwrite(tmp_path, src, at + 60, b"\xaa" * 10)
    out = tmp_path / "out.mcap"
    assert main(["logs", "recover", str(damaged), "-o", str(out)]) == 3  # written, with damage skipped
    printed = capsys.readouterr()
    assert f"damaged: skipped 1 region(s), {end - at} bytes, at offsets {at}-{end} (unreadable chunk" in printed.out
    assert f"{PER_EPISODE} message(s) lost" in printed.out and "is damaged" in printed.err
    assert _messages(out) == _without(_messages(src), chunks[2])  # every other chunk's
    stream = LogStream(damaged)  # the normal readers still stop at the damage
    assert len(list(stream.raw())) == 2 * PER_EPISODE and stream.truncated and "unreadable chunk" in stream.error


def test_damage_in_a_killed_logs_last_whole_chunk_is_damage_not_a_cut_tail(tmp_path, capsys):
    """The last chunk of a killed log, whole and followed by its message indexes, with one byte
    flipped: recover said only "truncated", exit 0, and lost its messages without a word."""
    src = _log(tmp_path / "logs")
    chunks = _chunks(src)
    at, end = chunks[-1][:2]
    assert end < src.stat().st_size  # its message indexes follow it
    damaged = _overwrite(tmp_path, src, at + 60, b"\xaa")
    out = tmp_path / "out.mcap"
    assert main(["logs", "recover", str(damaged), "-o", str(out)]) == 3
    printed = capsys.readouterr()
    assert f"at offsets {at}-{end} (unreadable chunk" in printed.out and f"{PER_EPISODE} message(s) lost" in printed.out
    assert _messages(out)[: len(_without(_messages(src), chunks[-1]))] == _without(_messages(src), chunks[-1])


def test_two_damaged_regions_are_each_skipped_and_reported(tmp_path):
    src = _log(tmp_path / "logs")
    chunks = _chunks(src)
    once = _overwrite(tmp_path, src, chunks[1][0] + 100, _noise(30), "once.mcap")
    twice = _overwrite(tmp_path, once, chunks[4][0] + 200, _noise(30, 1), "twice.mcap")
    result = recover(twice, tmp_path / "out.mcap")
    assert _copied(result) == _without(_messages(src), chunks[1], chunks[4])
    assert [(d.start, d.end, d.messages) for d in result.damaged] == \
        [(chunks[1][0], chunks[1][1], PER_EPISODE), (chunks[4][0], chunks[4][1], PER_EPISODE)]
    assert result.messages_lost == 2 * PER_EPISODE and result.bytes_skipped == sum(e - s for s, e, *_ in
                                                                                   (chunks[1], chunks[4]))


def test_damage_to_the_chunk_holding_the_channel_records_takes_them_from_the_summary(tmp_path):
    big = _log(tmp_path / "logs", episodes=10, steps=80, horizon=64)  # ~2 MB: recover writes 1 MiB chunks
    src = recover(big, tmp_path / "recovered.mcap").dst  # its first chunk holds every schema and channel
    chunks = _chunks(src)
    assert len(chunks) >= 2
    damaged = _overwrite(tmp_path, src, chunks[0][0] + 5000, _noise(100))
    result = recover(damaged, tmp_path / "out.mcap")
    expected = _without(_messages(src), chunks[0])
    assert _copied(result) == expected and not result.truncated
    assert [(d.start, d.end) for d in result.damaged] == [chunks[0][:2]] and result.no_channel == 0
    assert result.messages_lost == len(_messages(src)) - len(expected)  # from the summary's statistics


def test_messages_whose_channel_record_was_lost_in_a_killed_log_are_counted_as_lost(tmp_path):
    src = _log(tmp_path / "logs")
    data = src.read_bytes()
    at = data.index(TOPIC_SCORE.encode()) - 17  # the score channel's record: opcode, length, ids, topic length
    assert data[at] == 0x04
    length = 9 + struct.unpack_from("<Q", data, at + 1)[0]
    result = recover(_overwrite(tmp_path, src, at, _noise(length)), tmp_path / "out.mcap")
    assert _copied(result) == [m for m in _messages(src) if m[0] != TOPIC_SCORE]
    assert [(d.start, d.end) for d in result.damaged] == [(at, at + length)]
    scores = [m for m in _messages(src) if m[0] == TOPIC_SCORE]
    assert result.no_channel == len(scores) == 6 * STEPS and TOPIC_SCORE not in result.per_topic
    assert result.messages_lost is None  # (the region's own messages, if any, are not known)


def test_damage_to_the_header_of_a_killed_log_loses_no_schema_or_channel(tmp_path):
    src = _log(tmp_path / "logs")
    result = recover(_overwrite(tmp_path, src, 8, b"\xff" * 20), tmp_path / "out.mcap")
    assert _copied(result) == _messages(src)
    assert [d.start for d in result.damaged] == [8] and result.no_channel == 0


def test_garbage_inserted_between_records_is_skipped_and_every_message_kept(tmp_path):
    src = _log(tmp_path / "logs")
    at = _chunks(src)[3][0]
    data = src.read_bytes()
    result = recover(write(tmp_path, data[:at] + _noise(1000) + data[at:]), tmp_path / "out.mcap")
    assert _copied(result) == _messages(src)
    assert [(d.start, d.end) for d in result.damaged] == [(at, at + 1000)]


def test_a_damaged_and_truncated_log_keeps_what_lies_between_the_damage_and_the_cut(tmp_path):
    src = _log(tmp_path / "logs")
    chunks = _chunks(src)
    damaged = _overwrite(tmp_path, src, chunks[1][0] + 100, _noise(50))
    cut = write(tmp_path, damaged.read_bytes()[: chunks[5][0] + 300], "cut.mcap")
    result = recover(cut, tmp_path / "out.mcap")
    assert result.truncated and result.error == "cut inside a chunk record"
    assert [(d.start, d.end) for d in result.damaged] == [chunks[1][:2]]
    assert _copied(result) == _without(_messages(src), chunks[1], chunks[5])


def test_resync_takes_no_false_chunk_from_random_bytes_full_of_chunk_opcodes(tmp_path):
    src = _log(tmp_path / "logs")
    chunks = _chunks(src)
    start, end = chunks[2][0], chunks[5][0]
    region = bytearray(_noise(end - start, 3))
    region[::5] = b"\x06" * len(region[::5])  # the chunk opcode every 5 bytes
    real = bytearray(src.read_bytes()[chunks[0][0] : chunks[0][1]])
    real[len(real) // 2] ^= 0xFF  # a real chunk record, one byte of its data changed
    fakes = [bytes(real),
             chunk_record(bytes(90), crc=0),  # no CRC, records that do not parse (opcode 0)
             chunk_record(message(SCORE, b"{not json"), crc=0),  # no CRC, a score record that is not JSON
             chunk_record(GOOD, b"lz4", data=lz4.frame.compress(GOOD)[:-9], crc=0)]  # no CRC, a cut lz4 frame
    at = 7
    for fake in fakes:
        region[at : at + len(fake)] = fake
        at += len(fake) + 11
    assert at < len(region)
    result = recover(_overwrite(tmp_path, src, start, bytes(region)), tmp_path / "out.mcap")
    assert _copied(result) == _without(_messages(src), *chunks[2:5])
    assert [(d.start, d.end) for d in result.damaged] == [(start, end)]


def test_a_chunk_without_a_crc_after_damage_is_read_when_its_records_decode(tmp_path):
    later = episode_record({**START, "episode": "later"})
    head = PREFIX + chunk_record(GOOD)
    src = write(tmp_path, head + _noise(300) + chunk_record(later, crc=0))
    result = recover(src, tmp_path / "out.mcap")
    episodes = [r.data["episode"] for r in iter_records(result.dst, (TOPIC_EPISODE,)) if r.data["event"] == "start"]
    assert episodes == ["e", "later"]
    assert [(d.start, d.end) for d in result.damaged] == [(len(head), len(head) + 300)]


def test_an_episode_whose_end_was_in_a_damaged_region_is_closed_and_one_going_on_in_the_next_file_is_not(tmp_path):
    log = McapLog(tmp_path / "logs", flush_seconds=1e9)
    log_episode(log, "r", "e0", make_chunks(STEPS, 0), "success")
    log.flush()
    log_episode(log, "r", "e1", make_chunks(STEPS, 1), None)
    log.flush()
    log.episode_end("r", "e1", "success", STEPS, 0.1, False, None, "end", {}, "pick up the cup")  # in the next chunk
    log_episode(log, "r", "e2", make_chunks(STEPS, 2), "failure")
    log.flush()
    log_episode(log, "r", "e3", make_chunks(STEPS, 3), None)  # open when the file is closed: goes on in the next
    log.close()
    chunks = _chunks(log.path)
    result = recover(_overwrite(tmp_path, log.path, chunks[2][0] + 100, _noise(40)), tmp_path / "out.mcap")
    assert not result.truncated and (result.closed, result.closed_after_damage) == (1, 1)
    ends = [r.data for r in iter_records(result.dst, (TOPIC_EPISODE,)) if r.data["event"] == "end"]
    assert [(e["episode"], e["outcome"], e["reason"]) for e in ends] == [("e0", "success", "end"),
                                                                          ("e1", "aborted", "log_ended")]
    outcomes = {e.episode: (e.outcome, len(e.chunks)) for e in read_episodes(result.dst).episodes}
    assert outcomes == {"e0": ("success", STEPS), "e1": ("aborted", STEPS), "e3": ("unknown", STEPS)}


def test_an_undamaged_log_recovers_exactly_as_before(tmp_path, capsys):
    for close in (False, True):
        src = _log(tmp_path / f"logs-{close}", close=close)
        out = tmp_path / f"out-{close}.mcap"
        assert main(["logs", "recover", str(src), "-o", str(out)]) == 0
        assert "damaged:" not in capsys.readouterr().out
        result = recover(src, tmp_path / f"again-{close}.mcap")
        assert (result.damaged, result.messages_lost, result.no_channel, result.truncated) == ([], 0, 0, not close)
        assert _messages(out) == _messages(result.dst) == _messages(src)  # byte for byte, in file order


def test_recovering_a_salvaged_log_again_changes_nothing(tmp_path):
    src = _log(tmp_path / "logs")
    chunks = _chunks(src)
    first = recover(_overwrite(tmp_path, src, chunks[3][0] + 80, _noise(20)), tmp_path / "once.mcap")
    assert first.messages == 5 * PER_EPISODE
    second = recover(first.dst, tmp_path / "twice.mcap")
    assert (second.damaged, second.truncated, second.closed, second.messages_lost) == ([], False, 0, 0)
    assert _messages(second.dst) == _messages(first.dst)
