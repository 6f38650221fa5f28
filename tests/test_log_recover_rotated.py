"""``recover`` of the cut file of a log that rotated: the episodes a killed sidecar left open are
closed as aborted (reason ``log_ended``) even when their start record is in an earlier, rotated
file of the same log (fault-injection run E6: 45 files, 64 starts, no end written by recover, the
dataset loader's outcome ``unknown``). Real MCAP files written by the sidecar's own writer, and a
real ``actprobe serve`` rotating its log, killed with SIGKILL."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from actprobe.bench.synthetic import TASKS, random_walk_episode
from actprobe.clients import ProbeClient
from actprobe.logs.episodes import read_episodes
from actprobe.logs.files import recovered_path
from actprobe.logs.reader import iter_records
from actprobe.logs.recover import recover
from actprobe.logs.schema import END_LOG_ENDED, TOPIC_EPISODE, TOPIC_SCORE
from actprobe.logs.writer import McapLog
from actprobe.sidecar.launcher import SidecarProcess

STRIDE = 4
CHUNKS = [np.random.default_rng(0).standard_normal((8, 3)).astype(np.float32) for _ in range(40)]


def _steps(log: McapLog, episode: str, ks, p=lambda k: 0.01 * k, robot: str = "r1") -> None:
    for k in ks:
        log.chunk(robot, episode, k, CHUNKS[k], STRIDE, 1000 + k, False)
        log.score(robot, episode, k, p(k), p(k), False, 0.5, 1000 + k, "ok")


def _killed(log: McapLog) -> Path:
    """What a SIGKILL leaves of ``log``'s current file, at its own name: what was flushed, no
    summary, no footer (the earlier, rotated files are finished)."""
    log.flush()
    path, data = log.path, log.path.read_bytes()
    log.close()
    path.write_bytes(data)
    return path


def _rotate(log: McapLog) -> None:
    """Start the log's next file, as reaching ``max_bytes`` does."""
    before = log.path
    log._rotate()
    assert log.path != before


def _ends(path: Path) -> list[dict]:
    return [r.data for r in iter_records(path) if r.topic == TOPIC_EPISODE and r.data["event"] == "end"]


def test_an_episode_started_in_a_rotated_file_and_open_at_the_kill_is_closed_as_aborted(tmp_path):
    log = McapLog(tmp_path, prefix="replica", flush_seconds=0.0)
    log.episode_start("r1", "long", "wipe", False, None, STRIDE, {"site": "lab"}, 1000)
    log.episode_start("r1", "quiet", "stack", False, None, STRIDE, None, 1000)
    log.episode_start("r1", "done", "wipe", False, None, STRIDE, None, 1000)
    _steps(log, "long", range(0, 5))
    _steps(log, "quiet", range(0, 3))
    _steps(log, "done", range(0, 2))
    log.alert("r1", "long", 3, 0.6, 0.6, 0.5, "wipe", 1003)
    _rotate(log)  # file 2: "long" goes on, "quiet" sends nothing, "done" ends
    _steps(log, "long", range(5, 9), p=lambda k: 0.02 * k)
    log.episode_end("r1", "done", "success", 2, 0.01, False, None, "end", None, "wipe")
    _rotate(log)  # file 3, the one the kill cuts: "long" goes on, a new episode starts
    _steps(log, "long", range(9, 12), p=lambda k: 0.03 * k)
    log.episode_start("r1", "new", "wipe", False, None, STRIDE, None, 1000)
    _steps(log, "new", range(0, 2))
    cut = _killed(log)
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) == 3 and cut == files[-1]

    result = recover(cut, recovered_path(cut))

    ends = {e["episode"]: e for e in _ends(result.dst)}
    assert sorted(ends) == ["long", "new", "quiet"], ends  # "done" ended in file 2, not here
    assert {(e["outcome"], e["reason"]) for e in ends.values()} == {("aborted", END_LOG_ENDED)}
    long = ends["long"]  # the end record is made from every file of the episode, not only the last
    assert long["steps"] == 12 and long["p_max"] == pytest.approx(0.03 * 11)
    assert long["alerted"] is True and long["first_alert_step"] == 3
    assert long["task"] == "wipe" and long["meta"] == {"site": "lab"}
    quiet = ends["quiet"]  # open across a whole file without a record: still open at the kill
    assert quiet["steps"] == 3 and quiet["task"] == "stack" and quiet["alerted"] is False
    assert ends["new"]["steps"] == 2
    assert result.closed == 3 and result.carried == 2 and result.earlier == files[:-1]

    outcomes = {e.episode: e.outcome for e in read_episodes(tmp_path).episodes}
    assert outcomes == {"long": "aborted", "quiet": "aborted", "done": "success", "new": "aborted"}
    (long_episode,) = [e for e in read_episodes(tmp_path).episodes if e.episode == "long"]
    assert len(long_episode.chunks) == 12


def test_a_restarted_sidecar_in_the_same_folder_does_not_inherit_the_killed_ones_episodes(tmp_path):
    """Each process's log starts at file number 1: the episodes the first (killed) process left
    open are closed by the recovery of its own cut file, not by the second one's."""
    first = McapLog(tmp_path, prefix="replica", flush_seconds=0.0)
    first.episode_start("r1", "a", "wipe", False, None, STRIDE, None, 1000)
    _steps(first, "a", range(0, 3))
    _rotate(first)
    _steps(first, "a", range(3, 5))
    first_cut = _killed(first)
    time.sleep(1.1)  # a new second: the second process's names sort after the first's
    second = McapLog(tmp_path, prefix="replica", flush_seconds=0.0)
    second.episode_start("r1", "b", "wipe", False, None, STRIDE, None, 1000)
    _steps(second, "b", range(0, 2))
    _rotate(second)
    _steps(second, "b", range(2, 4))
    second_cut = _killed(second)

    r2 = recover(second_cut, recovered_path(second_cut))
    assert [(e["episode"], e["steps"]) for e in _ends(r2.dst)] == [("b", 4)]
    assert len(r2.earlier) == 1 and r2.earlier[0].name.endswith("-0001.mcap") and r2.earlier[0] != first_cut
    r1 = recover(first_cut, recovered_path(first_cut))
    assert [(e["episode"], e["steps"]) for e in _ends(r1.dst)] == [("a", 5)]
    assert {e.episode: e.outcome for e in read_episodes(tmp_path).episodes} == {"a": "aborted", "b": "aborted"}


def test_replicas_folders_are_separate_logs(tmp_path):
    """A replica's cut file takes nothing from another replica's folder (``--workers`` writes
    ``{log_dir}/{worker id}``), nor from a file of another prefix beside it."""
    a = McapLog(tmp_path / "a", prefix="actprobe", flush_seconds=0.0)
    b = McapLog(tmp_path / "b", prefix="actprobe", flush_seconds=0.0)
    other = McapLog(tmp_path / "a", prefix="other", flush_seconds=0.0)
    for log, episode in ((a, "ea"), (b, "eb"), (other, "eo")):
        log.episode_start("r1", episode, "wipe", False, None, STRIDE, None, 1000)
        _steps(log, episode, range(0, 2))
    _rotate(a)
    _steps(a, "ea", range(2, 4))
    other.close()
    cut_a, cut_b = _killed(a), _killed(b)
    ra = recover(cut_a, recovered_path(cut_a))
    assert [e["episode"] for e in _ends(ra.dst)] == ["ea"] and ra.carried == 1 and len(ra.earlier) == 1
    rb = recover(cut_b, recovered_path(cut_b))
    assert [e["episode"] for e in _ends(rb.dst)] == ["eb"] and rb.carried == 0 and rb.earlier == []


def test_a_finished_rotated_file_still_recovers_to_an_exact_copy(tmp_path):
    """Only a cut (or damaged) file gets end records: a rotated file's episodes go on in the next."""
    log = McapLog(tmp_path, prefix="replica", flush_seconds=0.0)
    log.episode_start("r1", "e", "wipe", False, None, STRIDE, None, 1000)
    _steps(log, "e", range(0, 3))
    rotated = log.path
    _rotate(log)
    _steps(log, "e", range(3, 5))
    log.close()
    result = recover(rotated, recovered_path(rotated))
    assert not result.truncated and result.closed == 0 and result.earlier == [] and _ends(result.dst) == []


@pytest.mark.slow
def test_a_sigkilled_sidecar_whose_log_rotated_leaves_no_episode_open_after_recover(tiny_model, tmp_path):
    """E6 with rotation: a real ``actprobe serve --log-max-bytes`` killed with SIGKILL while its
    episodes run; after ``recover`` of every file, each episode is aborted, none unknown."""
    log_dir = tmp_path / "logs"
    episodes = 20
    chunks = random_walk_episode(np.random.default_rng(0), 400)
    with SidecarProcess(model=str(tiny_model), log_dir=str(log_dir), extra=["--log-max-bytes", "60000"]) as sidecar:
        with ProbeClient(sidecar.endpoint, reply_timeout=5) as client:
            eps = [client.episode("robot-r", f"e{i}", task=TASKS[f"task_{i % 3}"], stride=8) for i in range(episodes)]
            k, began = 0, time.monotonic()
            while time.monotonic() - began < 3.0:
                for fut in [ep.send(chunks[k % len(chunks)]) for ep in eps]:
                    fut.result(5)
                k += 1
            sidecar.kill()
    files = sorted(log_dir.glob("*.mcap"))
    assert len(files) >= 3, "the log did not rotate"
    starts = [r.data["episode"] for r in iter_records(files[0]) if r.topic == TOPIC_EPISODE]
    assert len(starts) == episodes  # every episode started in the first file
    closed = 0
    for path in files:
        closed += recover(path, recovered_path(path)).closed
    assert closed == episodes
    ends = [e for path in files for e in _ends(recovered_path(path))]
    assert {(e["outcome"], e["reason"]) for e in ends} == {("aborted", END_LOG_ENDED)} and len(ends) == episodes
    logged = {}  # the steps every file logged a score of, per episode
    for path in files:
        for r in iter_records(path):
            if r.topic == TOPIC_SCORE and r.data["status"] == "ok":
                logged[r.data["episode"]] = max(logged.get(r.data["episode"], 0), r.data["step"] + 1)
    assert {e["episode"]: e["steps"] for e in ends} == logged  # of every file, not only the last one's
    loaded = read_episodes(log_dir)
    assert len(loaded.episodes) == episodes and {e.outcome for e in loaded.episodes} == {"aborted"}


def test_logs_recover_says_how_many_closed_episodes_started_in_an_earlier_file(tmp_path, capsys):
    from actprobe.cli import main

    log = McapLog(tmp_path, prefix="replica", flush_seconds=0.0)
    log.episode_start("r1", "e", "wipe", False, None, STRIDE, None, 1000)
    _steps(log, "e", range(0, 3))
    _rotate(log)
    _steps(log, "e", range(3, 5))
    cut = _killed(log)
    assert main(["logs", "recover", str(cut)]) == 0
    out = capsys.readouterr().out
    assert "closed 1 episode(s) left open as aborted (reason log_ended), 1 of them started in an earlier file" in out
    assert [(e["episode"], e["steps"]) for e in _ends(recovered_path(cut))] == [("e", 5)]


def test_a_kill_right_after_a_rotation_leaves_a_file_without_a_message_and_its_episodes_are_still_closed(tmp_path):
    """The cut file holds only its header, schemas and channels: the end records come after the
    last record of the earlier files (the loaders merge files by log time; an end stamped before
    its episode's start ended nothing, and the episode was ``unknown``)."""
    log = McapLog(tmp_path, prefix="replica", flush_seconds=0.0)
    log.episode_start("r1", "e", "wipe", False, None, STRIDE, None, 1000)
    _steps(log, "e", range(0, 3))
    _rotate(log)
    cut = _killed(log)
    assert [r for r in iter_records(cut)] == []
    result = recover(cut, recovered_path(cut))
    assert result.closed == 1 and result.carried == 1
    last = max(r.log_time for r in iter_records(result.earlier[-1]))
    (end,) = [r for r in iter_records(result.dst) if r.topic == TOPIC_EPISODE]
    assert end.log_time > last and end.data["steps"] == 3
    assert [(e.episode, e.outcome, len(e.chunks)) for e in read_episodes(tmp_path).episodes] == [("e", "aborted", 3)]


def test_an_earlier_file_that_cannot_be_read_does_not_stop_the_recovery_of_the_cut_one(tmp_path):
    log = McapLog(tmp_path, prefix="replica", flush_seconds=0.0)
    log.episode_start("r1", "old", "wipe", False, None, STRIDE, None, 1000)
    _steps(log, "old", range(0, 2))
    first = log.path
    _rotate(log)
    log.episode_start("r1", "new", "wipe", False, None, STRIDE, None, 1000)
    _steps(log, "new", range(0, 2))
    _steps(log, "old", range(2, 4))
    cut = _killed(log)
    first.write_bytes(b"not an mcap file at all")
    result = recover(cut, recovered_path(cut))
    assert result.earlier == [first] and result.carried == 0  # what "old" was is not known: no end for it
    assert [e["episode"] for e in _ends(result.dst)] == ["new"]


def test_recover_reads_back_no_more_than_its_byte_budget_of_earlier_files(tmp_path):
    """A process that ran a month of hourly files must not have all of them read: the newest
    earlier files up to EARLIER_BYTES (the newest one always)."""
    from actprobe.logs.recover import earlier_files

    log = McapLog(tmp_path, prefix="replica", flush_seconds=0.0)
    log.episode_start("r1", "e", "wipe", False, None, STRIDE, None, 1000)
    paths = []
    for k in range(6):
        _steps(log, "e", range(2 * k, 2 * k + 2))
        paths.append(log.path)
        _rotate(log)
    last = log.path
    log.close()
    size = paths[-1].stat().st_size
    assert earlier_files(last) == paths
    assert earlier_files(last, max_bytes=int(2.5 * size)) == paths[-2:]
    assert earlier_files(last, max_bytes=1) == paths[-1:]
