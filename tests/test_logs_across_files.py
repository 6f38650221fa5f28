"""Logs of several sidecars read as one dataset (issue 9, item 4): an episode that moved between
replicas, or was rebuilt by a restarted sidecar after a SIGKILL, is one episode, each step once,
with the outcome of its real end. Real MCAP files written by the sidecar's own writer."""

from __future__ import annotations

import json
import re
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from actprobe.logs.episodes import read_episodes
from actprobe.logs.recover import recover
from actprobe.logs.schema import END_LIVELINESS, END_LOG_ENDED, END_MOVED
from actprobe.logs.writer import McapLog

STRIDE = 4
CHUNKS = [np.random.default_rng(0).standard_normal((8, 3)).astype(np.float32) for _ in range(10)]


def start(log: McapLog, robot="r1", episode="e1", t0: int = 1000) -> None:
    """The start record of an episode whose step 0 was sent at t_ns ``t0``."""
    log.episode_start(robot, episode, "wipe the table", False, None, STRIDE, {"site": "lab"}, t0)


def steps(log: McapLog, ks, replay: bool = False, robot="r1", episode="e1", t0: int = 1000) -> None:
    """Chunks (and scores) of steps ``ks``, step k sent at t_ns ``t0 + k``."""
    for k in ks:
        log.chunk(robot, episode, k, CHUNKS[k], STRIDE, t0 + k, replay)
        log.score(robot, episode, k, 0.1, 0.1, False, 0.5, t0 + k, "ok")


def end(log: McapLog, outcome: str, reason: str, n: int, robot="r1", episode="e1") -> None:
    log.episode_end(robot, episode, outcome, n, 0.1, False, None, reason, None, "wipe the table")


def only_episode(folder: Path):
    (episode,) = read_episodes(folder).episodes
    return episode


def assert_all_steps(episode) -> None:
    assert len(episode.chunks) == len(CHUNKS)
    for got, want in zip(episode.chunks, CHUNKS):
        np.testing.assert_array_equal(got, want)


def test_an_episode_that_moved_between_replicas_is_one_episode_in_step_order(tmp_path):
    a, b = McapLog(tmp_path / "a", prefix="replica_a"), McapLog(tmp_path / "b", prefix="replica_b")
    start(a)
    steps(a, range(0, 4))
    end(a, "unknown", END_MOVED, 4)  # replica a gave the shard to b
    start(b)
    steps(b, range(0, 4), replay=True)  # b rebuilt it from the client's replay
    steps(b, range(4, 7))
    end(b, "unknown", END_MOVED, 7)  # and gave it back
    start(a)
    steps(a, range(0, 7), replay=True)
    steps(a, range(7, 10))
    end(a, "failure", "end", 10)
    a.close()
    b.close()
    episode = only_episode(tmp_path)
    assert episode.outcome == "failure" and episode.episode_id == "r1/e1"
    assert_all_steps(episode)


def moved_to_a_clock_behind(folder: Path) -> None:
    """Replica a's steps 0-3 and replica b's whole episode (replays of 0-3, 4-9, the end), b's
    written first: what b's clock behind gives its records in log time."""
    a, b = McapLog(folder / "a", prefix="replica_a"), McapLog(folder / "b", prefix="replica_b")
    start(b)
    steps(b, range(0, 4), replay=True)
    steps(b, range(4, 10))
    end(b, "failure", "end", 10)
    start(a)
    steps(a, range(0, 4))
    end(a, "unknown", END_MOVED, 4)
    a.close()
    b.close()


def test_an_episode_that_moved_to_a_replica_whose_clock_is_behind_is_one_episode(tmp_path):
    """The merge orders records by log time: with the new owner's clock 5 s behind, its records
    (the replays of the moved steps, the rest, the real end) all came before the old owner's, and
    the old owner's part was read as a second episode (fault-injection run: every moved episode
    in two)."""
    moved_to_a_clock_behind(tmp_path)
    episode = only_episode(tmp_path)
    assert (episode.episode_id, episode.outcome) == ("r1/e1", "failure")
    assert_all_steps(episode)


def test_a_later_episode_of_the_same_name_is_not_taken_for_an_old_owners_part(tmp_path):
    log = McapLog(tmp_path, prefix="only")
    start(log)
    steps(log, range(0, 4))
    end(log, "success", "end", 4)
    start(log, t0=5000)
    steps(log, range(0, 3), t0=5000)  # a new episode under the name: another step 0
    log.close()
    first, second = read_episodes(tmp_path).episodes
    assert (first.outcome, second.episode_id, len(second.chunks), second.outcome) == ("success", "r1/e1#2", 3, "unknown")


def test_an_episode_a_killed_sidecar_left_open_and_a_restarted_one_finished_is_one_episode(tmp_path):
    killed = McapLog(tmp_path / "first", prefix="first", flush_seconds=0.0)
    start(killed)
    steps(killed, range(0, 5))
    killed.flush()
    cut = tmp_path / "first" / "killed.mcap"
    cut.write_bytes(killed.path.read_bytes())  # what a SIGKILL leaves: no summary, no footer
    killed.path.unlink()
    killed.close()
    result = recover(cut, tmp_path / "first" / "killed.recovered.mcap")
    assert result.closed == 1
    restarted = McapLog(tmp_path / "second", prefix="second")
    start(restarted)
    steps(restarted, range(0, 5), replay=True)
    steps(restarted, range(5, 10))
    end(restarted, "success", "end", 10)
    restarted.close()
    episode = only_episode(tmp_path)
    assert episode.outcome == "success"
    assert_all_steps(episode)


def test_a_provisional_end_that_nothing_continues_stands(tmp_path):
    log = McapLog(tmp_path, prefix="only")
    start(log)
    steps(log, range(0, 6))
    end(log, "aborted", END_LOG_ENDED, 6)
    log.close()
    episode = only_episode(tmp_path)
    assert episode.outcome == "aborted" and len(episode.chunks) == 6


def restarted_after_a_move(folder: Path) -> None:
    """Steps 0-2 and a provisional end (moved), then the robot starts the episode over: a fresh
    step 0, not a replay, sent later (another t_ns), 4 steps and a real end."""
    log = McapLog(folder, prefix="only")
    start(log)
    steps(log, range(0, 3))
    end(log, "unknown", END_MOVED, 3)
    start(log, t0=5000)
    steps(log, range(0, 4), t0=5000)
    end(log, "success", "end", 4)
    log.close()


def test_a_fresh_step_zero_after_a_provisional_end_is_a_new_episode(tmp_path):
    restarted_after_a_move(tmp_path)
    first, second = read_episodes(tmp_path).episodes
    assert (first.episode_id, len(first.chunks), first.outcome) == ("r1/e1", 3, "unknown")
    assert (second.episode_id, len(second.chunks), second.outcome) == ("r1/e1#2", 4, "success")


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled walk", "python walk"])
def test_a_resend_of_step_0_logged_again_after_a_liveliness_close_continues_the_episode(tmp_path, compiled):
    """A router restart lost step 0's reply and the robot's liveliness: the sidecar closed the
    episode (provisional) and took the client's resend of step 0 (same t_ns) for a new start.
    The loader read a restart: a 1-step aborted episode beside the real one."""
    log = McapLog(tmp_path, prefix="only")
    start(log)
    steps(log, range(0, 1))
    end(log, "aborted", END_LIVELINESS, 1)
    start(log)
    steps(log, range(0, 10))  # step 0 again, its t_ns the same: the resend
    end(log, "failure", "end", 10)
    log.close()
    (episode,) = read_episodes(tmp_path, compiled=compiled).episodes
    assert (episode.episode_id, episode.outcome) == ("r1/e1", "failure")
    assert_all_steps(episode)


# ---- `actprobe logs ls` over several files -------------------------------------------------------

def ls_total(paths, capsys) -> dict:
    """The total row of ``actprobe logs ls PATHS``, by column name."""
    from actprobe.cli import main

    assert main(["logs", "ls", *map(str, paths)]) == 0
    lines = capsys.readouterr().out.splitlines()
    header, total = lines[0].split(), re.split(r"\s{2,}", lines[-1].strip())
    assert total[0].startswith("total (")
    # the total row leaves STATE and CONTINUED empty: its cells are the others, in order
    names = [h for h in header if h not in ("STATE", "CONTINUED")]
    return dict(zip(names, total))


def test_logs_ls_counts_an_episode_a_rotated_file_left_open_and_the_next_ended_once(tmp_path, capsys):
    """A rotated file's row said the episode was OPEN, and the total counted it twice (one open,
    one more that ended): the files of one log, listed together, are one log."""
    log = McapLog(tmp_path, prefix="replica", flush_seconds=0.0)
    start(log, episode="long")
    steps(log, range(0, 4), episode="long")
    start(log, episode="short")
    steps(log, range(0, 2), episode="short")
    end(log, "failure", "end", 2, episode="short")
    first = log.path
    log._rotate()  # what reaching max_bytes does
    steps(log, range(4, 8), episode="long")
    end(log, "success", "end", 8, episode="long")
    start(log, episode="running")
    steps(log, range(0, 2), episode="running")
    log.close()
    from actprobe.cli import main

    assert main(["logs", "ls", "--json", str(tmp_path)]) == 0
    rows = {Path(r["path"]): r for r in json.loads(capsys.readouterr().out)}
    assert (rows[first]["open"], rows[first]["continued"]) == (0, 1)
    total = ls_total([tmp_path], capsys)
    assert (total["EPISODES"], total["SUCCESS"], total["FAILURE"], total["OPEN"]) == ("3", "1", "1", "1")


def test_logs_ls_counts_an_episode_that_moved_between_replicas_once_with_its_real_end(tmp_path, capsys):
    a, b = McapLog(tmp_path / "a", prefix="replica_a"), McapLog(tmp_path / "b", prefix="replica_b")
    start(a)
    steps(a, range(0, 4))
    end(a, "unknown", END_MOVED, 4)  # replica a gave the shard to b
    start(b)
    steps(b, range(0, 10), replay=True)
    end(b, "failure", "end", 10)
    a.close()
    b.close()
    total = ls_total([tmp_path / "a", tmp_path / "b"], capsys)
    assert (total["EPISODES"], total["FAILURE"], total["UNKNOWN"], total["OPEN"]) == ("1", "1", "0", "0")


def test_logs_ls_counts_an_episode_name_used_again_after_its_end_twice(tmp_path, capsys):
    a, b = McapLog(tmp_path / "a", prefix="replica_a"), McapLog(tmp_path / "b", prefix="replica_b")
    start(a)
    steps(a, range(0, 2))
    end(a, "success", "end", 2)
    start(b)
    steps(b, range(0, 2))
    end(b, "failure", "end", 2)
    a.close()
    b.close()
    total = ls_total([tmp_path / "a", tmp_path / "b"], capsys)
    assert (total["EPISODES"], total["SUCCESS"], total["FAILURE"]) == ("2", "1", "1")


def test_logs_ls_counts_a_new_step_0_after_a_provisional_end_as_a_new_episode_as_the_loader_does(tmp_path):
    restarted_after_a_move(tmp_path)
    from actprobe.logs.summary import across_files, summarize

    totals = across_files([summarize(p) for p in tmp_path.glob("*.mcap")])
    loaded = read_episodes(tmp_path).episodes
    assert totals.episodes == len(loaded) == 2
    assert totals.outcomes == dict(Counter(e.outcome for e in loaded)) == {"unknown": 1, "success": 1}


def test_logs_ls_counts_an_episode_moved_to_a_replica_whose_clock_is_behind_once_as_the_loader_does(tmp_path):
    from actprobe.logs.summary import across_files, summarize

    moved_to_a_clock_behind(tmp_path)
    totals = across_files([summarize(p) for p in tmp_path.rglob("*.mcap")])
    assert (totals.episodes, totals.outcomes, totals.open) == (1, {"failure": 1}, 0) and len(read_episodes(tmp_path).episodes) == 1


def test_logs_ls_totals_read_a_file_beside_its_recovered_copy_as_that_copy(tmp_path, capsys):
    """``logs ls`` lists both; the totals counted the episode, and its alert, twice."""
    log = McapLog(tmp_path, prefix="only", flush_seconds=0.0)
    start(log)
    steps(log, range(0, 3))
    log.alert("r1", "e1", 2, 0.9, 0.9, 0.5, "wipe the table", 1002)
    log.flush()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(log.path.read_bytes())
    log.close()
    log.path.unlink()
    recover(cut, tmp_path / "cut.recovered.mcap")
    total = ls_total([tmp_path], capsys)
    assert (total["EPISODES"], total["ABORTED"], total["OPEN"], total["ALERTS"]) == ("1", "1", "0", "1")


def test_logs_ls_totals_count_the_alerts_of_a_byte_copy_of_a_log_once(tmp_path, capsys):
    """Its episodes were counted once and its alerts twice (a review: 24 episodes, 42 alerts
    for 21)."""
    log = McapLog(tmp_path, prefix="only")
    start(log)
    steps(log, range(0, 3))
    log.alert("r1", "e1", 2, 0.9, 0.9, 0.5, "wipe the table", 1002)
    end(log, "failure", "end", 3)
    log.close()
    (tmp_path / "backup-A.mcap").write_bytes(log.path.read_bytes())
    total = ls_total([tmp_path], capsys)
    assert (total["EPISODES"], total["FAILURE"], total["ALERTS"]) == ("1", "1", "1")


def test_logs_ls_totals_count_a_step_0_alert_both_replicas_logged_during_a_move_once(tmp_path, capsys):
    """While shards move, the old owner and the new one both take a new episode's step 0 (a
    review: 748 alerts for 746 alerted episodes in a join under load)."""
    a, b = McapLog(tmp_path / "a", prefix="replica_a"), McapLog(tmp_path / "b", prefix="replica_b")
    for log in (a, b):
        start(log)
        steps(log, [0])
        log.alert("r1", "e1", 0, 0.9, 0.9, 0.5, "wipe the table", 1000)
    end(a, "unknown", END_MOVED, 1)
    steps(b, range(1, 3))
    end(b, "failure", "end", 3)
    a.close()
    b.close()
    total = ls_total([tmp_path / "a", tmp_path / "b"], capsys)
    assert (total["EPISODES"], total["FAILURE"], total["ALERTS"]) == ("1", "1", "1")


READ_UNDER_A_FILE_LIMIT = """
import resource, sys
resource.setrlimit(resource.RLIMIT_NOFILE, (128, 128))
from actprobe.logs.episodes import read_episodes
print(len(read_episodes(sys.argv[1]).episodes))
"""


def test_a_folder_of_more_files_than_may_be_open_at_once_reads_whole(tmp_path):
    import subprocess
    import sys

    for i in range(300):  # 300 rotated files, one episode each, more than the 128 descriptors allowed
        with McapLog(tmp_path, prefix=f"w{i:03d}") as log:
            log.episode_start("r1", f"e{i}", "wipe", False, None, 4, None, 1)
            log.chunk("r1", f"e{i}", 0, np.zeros((4, 7), np.float32), 4, 1, False)
            log.episode_end("r1", f"e{i}", "success", 1, None, False, None, "end", None, "wipe")
    run = subprocess.run([sys.executable, "-c", READ_UNDER_A_FILE_LIMIT, str(tmp_path)], capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0 and run.stdout.strip() == "300", run.stderr[-2000:]


def test_actprobe_plot_draws_an_episode_that_moved_between_replicas_whole_with_its_real_end(tmp_path):
    from actprobe.logs.plot import scored_episodes

    a, b = McapLog(tmp_path / "a", prefix="replica_a"), McapLog(tmp_path / "b", prefix="replica_b")
    start(a)
    steps(a, range(0, 4))
    end(a, "unknown", END_MOVED, 4)  # replica a gave the shard to b: a provisional end
    start(b)
    steps(b, range(0, 4), replay=True)
    steps(b, range(4, 10))
    a.close()
    end(b, "failure", "end", 10)
    b.close()
    (episode,) = scored_episodes([tmp_path])
    assert episode.episode_id == "r1/e1" and episode.steps == list(range(10))
    assert (episode.outcome, episode.reason) == ("failure", "end")
