"""The episode loader taking each episode's chunk records in one piece from the compiled walk
(``LogStream.grouped`` -> ``_Loader.chunk_groups``) against its definition, record by record
(``_Loader.chunk``, over the compiled walk's records and over the Python walk's): the same
episodes, chunks, strides, order, outcomes, tasks, counts of what was left out, and errors, on
real sidecar logs full of odd cases (restarts, rebuilds, replays, gaps, repeats, provisional ends,
no end, no start, mixed shapes and dtypes in one episode), on cuts of them, on corrupt records
behind a valid CRC, and across files."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from actprobe.logs import episodes as episodes_module
from actprobe.logs import reader
from actprobe.logs.chunk_proto import encode_chunk
from actprobe.logs.episodes import _Loader, read_episodes
from actprobe.logs.reader import LogStream
from actprobe.logs.schema import END_LOG_ENDED, END_MOVED, TOPIC_CHUNK, TOPIC_EPISODE
from actprobe.logs.writer import McapLog
from actprobe.models.loaders import load_mcap_dataset

from test_chunk_decode import _PREFIX, _chunk_record, _message, _mutate

# A corrupted float16 record can hold float32 values beyond float16's range: numpy warns on the cast.
pytestmark = [pytest.mark.filterwarnings("ignore:overflow encountered in cast:RuntimeWarning"),
              pytest.mark.skipif(not reader.compiled_available(),
                                 reason="actprobe.logs._chunk_decode was not built (no C compiler)")]
TOPICS = (TOPIC_CHUNK, TOPIC_EPISODE)
RNG = np.random.default_rng(5)
SHAPES = [(16, 7, np.float32), (8, 3, np.float64), (4, 2, np.float16), (16, 7, np.float64), (1, 1, np.float32)]


def _value(v):
    if isinstance(v, np.ndarray):
        return ("array", v.dtype.str, v.shape, v.tobytes(), v.flags.writeable)
    if isinstance(v, dict):
        return ("dict", tuple((k, _value(x)) for k, x in v.items()))
    if isinstance(v, (list, tuple)):
        return (type(v).__name__, tuple(_value(x) for x in v))
    return (type(v).__name__, v)


def _episodes_value(logged) -> tuple:
    return (logged.name, tuple(sorted(logged.left_out.items())),
            tuple(_value(list(vars(e).items())) for e in logged.episodes))


def _outcome(fn):
    try:
        return _episodes_value(fn())
    except Exception as exc:  # noqa: BLE001 - the error itself is what is compared
        return (type(exc).__name__, str(exc))


def _record_by_record(path: Path):
    """The loader before it took episodes in one piece: each record of the compiled walk
    through ``_Loader.chunk``."""
    loader, source = _Loader(), str(path)
    for topic, data in LogStream(path, topics=TOPICS).decoded():
        if topic == TOPIC_CHUNK:
            loader.chunk(data)
        else:
            loader.episode(data, source)
    loader.close()
    return episodes_module.LoggedEpisodes(path.stem, loader.episodes, dict(loader.dropped))


def _same(path: Path, single_file: bool = True):
    """The three readings agree; returns the outcome."""
    grouped = _outcome(lambda: read_episodes(path))
    assert grouped == _outcome(lambda: read_episodes(path, compiled=False))
    if single_file:
        assert grouped == _outcome(lambda: _record_by_record(path))
    return grouped


def _chunk(log, robot, episode, k, replay=False, shape=0, stride=4):
    h, d, dtype = SHAPES[shape]
    log.chunk(robot, episode, k, RNG.standard_normal((h, d)).astype(dtype), stride + k % 3, None if k % 2 else 10 + k,
              replay)
    log.score(robot, episode, k, 0.5, 0.5, False, 0.5, 10 + k, "ok")


def _start(log, robot, episode, task="pick", meta=None):
    log.episode_start(robot, episode, task, False, 50, 4, meta or {"site": "lab"}, 10)


def _end(log, robot, episode, outcome="success", reason="end", meta=None):
    log.episode_end(robot, episode, outcome, 0, 0.5, False, None, reason, meta, None)


def _odd_log(folder: Path) -> Path:
    with McapLog(folder, max_bytes=1 << 40, max_seconds=1e9, flush_seconds=1e9) as log:
        # a fleet: 6 episodes whose chunks interleave round by round, one of them non-ASCII, one
        # with a name the compiled walk leaves to Python (over 127 bytes)
        fleet = [(f"robot-{i}", f"ep-{i}") for i in range(4)] + [("röbot-ü", "é"), ("r" * 130, "long")]
        for i, (r, e) in enumerate(fleet):
            _start(log, r, e, task=f"task {i % 3}")
        for k in range(12):
            for r, e in fleet:
                _chunk(log, r, e, k)
        for i, (r, e) in enumerate(fleet[:-1]):
            _end(log, r, e, "failure" if i % 2 else "success", meta={"n": i})
        # two restarts in one walk call (no episode record between), in the other order than
        # the episodes' first records: the finished episodes' order follows the restarts
        for r in ("x", "y"):
            _start(log, r, "e")
        for k in range(3):
            _chunk(log, "x", "e", k)
            _chunk(log, "y", "e", k)
        _chunk(log, "y", "e", 0)
        _chunk(log, "x", "e", 0)
        _chunk(log, "x", "e", 1)
        # a restart announced by a start record, with a new task
        _start(log, "y", "e", task="place")
        _chunk(log, "y", "e", 0)
        _end(log, "y", "e", "failure")
        # a rebuild (start, then replays from step 0), then new steps
        _start(log, "rb", "e")
        for k in range(5):
            _chunk(log, "rb", "e", k)
        _start(log, "rb", "e")
        for k in range(5):
            _chunk(log, "rb", "e", k, replay=True)
        for k in range(5, 8):
            _chunk(log, "rb", "e", k)
        _end(log, "rb", "e")
        # a gap, a replay that fills it, a repeated step, chunks after a missing step
        _start(log, "gap", "e")
        for k in (0, 1, 2, 4, 5, 3, 3, 4, 4, 5, 9, 6):
            _chunk(log, "gap", "e", k, replay=k == 3)
        _end(log, "gap", "e")
        # a provisional end continued by a rebuild, and one nothing continues
        _start(log, "mv", "e")
        for k in range(4):
            _chunk(log, "mv", "e", k)
        _end(log, "mv", "e", "unknown", END_MOVED)
        _start(log, "mv", "e")
        for k in range(6):
            _chunk(log, "mv", "e", k, replay=k < 4)
        _end(log, "mv", "e", "failure")
        _start(log, "le", "e")
        for k in range(3):
            _chunk(log, "le", "e", k)
        _end(log, "le", "e", "aborted", END_LOG_ENDED)
        # mixed shapes and dtypes in one episode (float16 is read by the Python walk)
        _start(log, "mix", "e")
        for k in range(15):
            _chunk(log, "mix", "e", k, shape=(k // 3) % len(SHAPES))
        _end(log, "mix", "e")
        # chunks and an end of an episode whose start is not in the log; an episode without
        # chunks; an episode with no end
        for k in range(3):
            _chunk(log, "nostart", "e", k)
        _end(log, "nostart", "e")
        _start(log, "empty", "e")
        _end(log, "empty", "e")
        _start(log, "open", "e")
        for k in range(7):
            _chunk(log, "open", "e", k)
        _chunk(log, fleet[-1][0], fleet[-1][1], 12)  # the fleet's last episode goes on, never ends
    (path,) = sorted(folder.glob("*.mcap"))
    return path


def test_an_odd_sidecar_log_loads_the_same_in_one_piece_as_record_by_record(tmp_path):
    path = _odd_log(tmp_path)
    outcome = _same(path)
    logged = read_episodes(path)
    ids = [e.episode_id for e in logged.episodes]
    # the odd cases are really there: restarts in the order of the restarts, a rebuild, no end
    assert ids.index("y/e") < ids.index("x/e") and "x/e#2" in ids and "y/e#3" in ids
    assert {"rb/e", "mv/e", "open/e", "mix/e"} <= set(ids) and "rb/e#2" not in ids
    assert set(logged.left_out) == {"chunks of episodes whose start is not in the log", "chunks after a missing step",
                                    "end records of episodes whose start is not in the log", "episodes without chunks"}
    mix = logged.episodes[ids.index("mix/e")]
    assert len({(c.shape, c.dtype.str) for c in mix.chunks}) == len(SHAPES)
    assert outcome[2]  # episodes were compared, not two errors


def test_the_dataset_of_an_odd_log_is_the_same_in_one_piece_as_through_the_python_walk(tmp_path, monkeypatch):
    path = _odd_log(tmp_path)
    grouped = load_mcap_dataset(path)
    original = episodes_module.read_episodes
    monkeypatch.setattr(episodes_module, "read_episodes", lambda p: original(p, compiled=False))
    python = load_mcap_dataset(path)
    assert _value([list(vars(e).items()) for e in grouped.episodes]) == _value(
        [list(vars(e).items()) for e in python.episodes])
    assert (grouped.name, grouped.instructions) == (python.name, python.instructions)


def test_cuts_of_an_odd_log_load_the_same_in_one_piece_as_record_by_record(tmp_path):
    data = _odd_log(tmp_path).read_bytes()
    cut = tmp_path / "cut" / "cut.mcap"
    cut.parent.mkdir()
    for n in range(0, len(data), max(1, len(data) // 61)):
        cut.write_bytes(data[:n])
        _same(cut)


def test_corrupt_chunk_records_load_the_same_in_one_piece_as_record_by_record(tmp_path):
    rng = np.random.default_rng(2)
    a = rng.standard_normal((16, 7)).astype(np.float32)
    start = json.dumps({"event": "start", "robot": "r", "episode": "e", "task": "pick"}).encode()
    good = [encode_chunk("r", "e", k, a, 4, None, False) for k in range(6)]
    path = tmp_path / "corrupt.mcap"
    outcomes = set()
    for i in range(600):
        records = [_message(2, start)] + [_message(1, g) for g in good]
        bad = int(rng.integers(1, len(records)))
        records[bad] = _message(1, _mutate(rng, good[bad - 1]))
        if i % 4 == 0:  # a corrupt record header inside the chunk
            b = bytearray(b"".join(records))
            b[rng.integers(0, len(b))] = rng.integers(0, 256)
            body = bytes(b)
        else:
            body = b"".join(records)
        path.write_bytes(_PREFIX + _chunk_record(body))
        outcomes.add(_same(path)[0])
    assert "LogReadError" in outcomes and path.stem in outcomes  # errors and episodes both compared


def test_logs_of_several_files_load_the_same_through_both_walks(tmp_path):
    a, b = McapLog(tmp_path / "a", prefix="replica_a"), McapLog(tmp_path / "b", prefix="replica_b")
    for log in (a, b):
        _start(log, "other", log.prefix)
        for k in range(4):
            _chunk(log, "other", log.prefix, k)
    _start(a, "mv", "e")
    for k in range(4):
        _chunk(a, "mv", "e", k)
    _end(a, "mv", "e", "unknown", END_MOVED)
    _start(b, "mv", "e")
    for k in range(7):
        _chunk(b, "mv", "e", k, replay=k < 4)
    _end(b, "mv", "e", "failure")
    a.close()
    b.close()
    outcome = _same(tmp_path, single_file=False)
    assert outcome[2]


def test_the_grouped_walk_gives_back_every_chunk_record_in_file_order(tmp_path):
    path = _odd_log(tmp_path)
    fields = ("robot", "episode", "step", "actions", "stride", "replay")
    # t_ns of step-0 records only: what the loader reads of it (a copy of step 0 is not a restart)
    want = [{**{k: d[k] for k in fields}, "t_ns": d["t_ns"] if d["step"] == 0 else None}
            for t, d in LogStream(path, topics=TOPICS).decoded() if t == TOPIC_CHUNK]
    got, groups_seen = [], 0
    for topic, data in LogStream(path, topics=TOPICS).grouped():
        if topic is None:
            groups, order = data
            groups_seen += len(groups)
            records = [episodes_module._records(g) for g in groups]
            got += [next(records[g]) for g in np.frombuffer(order, np.int32)]
            assert all(next(r, None) is None for r in records)
        elif topic == TOPIC_CHUNK:
            got.append({**{k: data[k] for k in fields}, "t_ns": data["t_ns"] if data["step"] == 0 else None})
    assert _value(got) == _value(want)
    assert any(r["t_ns"] is not None for r in want)
    assert 0 < groups_seen < len(want)


def test_a_step_at_the_top_of_uint64_does_not_run_on_to_step_zero(tmp_path):
    a = np.ones((2, 2), np.float32)
    start = json.dumps({"event": "start", "robot": "r", "episode": "e", "task": "pick"}).encode()
    records = [_message(2, start)] + [_message(1, encode_chunk("r", "e", s, a, 1, None, False))
                                      for s in ((1 << 64) - 2, (1 << 64) - 1, 0, 1)]
    path = tmp_path / "top.mcap"
    path.write_bytes(_PREFIX + _chunk_record(b"".join(records)))
    outcome = _same(path)
    (episode,) = read_episodes(path).episodes
    assert len(episode.chunks) == 2 and outcome[2]
