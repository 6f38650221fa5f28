"""Log retention (``serve --log-keep-bytes``, ``McapLog(keep_bytes=)``): the log folder's oldest
files are deleted when a file is opened, so a fleet's logs stay under a size the operator chose.
Real MCAP files under tmp_path; another writer's file is held by a real ``flock``."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from actprobe.logs.writer import McapLog
from actprobe.logs.episodes import read_episodes
from actprobe.sidecar.config import ConfigError, ServeConfig

MAX_BYTES, KEEP_BYTES = 20_000, 60_000  # an episode is about 9 kB


def _log_episodes(log: McapLog, first: int, count: int) -> None:
    rng = np.random.default_rng(first)
    for i in range(first, first + count):
        log.episode_start("r1", f"e{i}", "wipe the table", False, None, 4, None, 10)
        for step in range(20):
            log.chunk("r1", f"e{i}", step, rng.standard_normal((8, 7)).astype(np.float32), 4, 1000 + step, False)
            log.score("r1", f"e{i}", step, 0.1, 0.1, False, 0.7, 1000 + step, "ok")
        log.episode_end("r1", f"e{i}", "success", 20, 0.1, False, None, "end", None, "wipe the table")


def _folder_bytes(folder) -> int:
    return sum(p.stat().st_size for p in folder.glob("*.mcap"))


def test_with_keep_bytes_the_oldest_files_are_deleted_and_the_newest_kept(tmp_path):
    with McapLog(tmp_path, max_bytes=MAX_BYTES, flush_seconds=0.0, keep_bytes=KEEP_BYTES) as log:
        _log_episodes(log, 0, 30)
        pruned = log.health()["pruned_files"]
    kept = sorted(p.name for p in tmp_path.glob("*.mcap"))
    assert pruned >= 5 and len(kept) >= 2
    assert kept[0].endswith(f"-{pruned + 1:04d}.mcap")  # the first `pruned` files are the ones gone
    # after each open the folder is under KEEP_BYTES; the file written since grows by one rotation
    assert _folder_bytes(tmp_path) <= KEEP_BYTES + 2 * MAX_BYTES
    last = {e.episode: e for e in read_episodes(tmp_path).episodes}["e29"]  # what remains loads
    assert (len(last.chunks), last.outcome) == (20, "success")


def test_without_keep_bytes_every_file_is_kept(tmp_path):
    with McapLog(tmp_path, max_bytes=MAX_BYTES, flush_seconds=0.0) as log:
        _log_episodes(log, 0, 30)
        assert log.health()["pruned_files"] == 0
    assert len(list(tmp_path.glob("*.mcap"))) == log._seq


def test_retention_spares_a_file_another_live_writer_holds(tmp_path):
    other = McapLog(tmp_path, prefix="replica-b", flush_seconds=0.0)  # oldest, and still being written
    try:
        os.utime(other.path, ns=(1, 1))  # older than anything the first writer makes
        _log_episodes(other, 100, 20)
        with McapLog(tmp_path, max_bytes=MAX_BYTES, flush_seconds=0.0, keep_bytes=KEEP_BYTES) as log:
            _log_episodes(log, 0, 30)
            assert log.health()["pruned_files"] >= 5
        assert other.path.exists()
    finally:
        other.close()


def test_retention_spares_a_killed_writers_file_only_by_age(tmp_path):
    """A file no live writer holds (a killed sidecar's, not yet recovered) is deleted once it is
    among the oldest: retention is by age alone, as documented."""
    code = ("import os, sys; from actprobe.logs.writer import McapLog; log = McapLog(sys.argv[1], prefix='killed', "
            "flush_seconds=0.0); log.episode_start('r9', 'e', 't', False, None, 4, None, 1); log.flush(); "
            "print(log.path, flush=True); os.kill(os.getpid(), 9)")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, timeout=60)
    killed = tmp_path / os.path.basename(out.stdout.strip())
    assert out.returncode == -9 and killed.exists()
    os.utime(killed, ns=(1, 1))
    with McapLog(tmp_path, max_bytes=MAX_BYTES, flush_seconds=0.0, keep_bytes=KEEP_BYTES) as log:
        _log_episodes(log, 0, 30)
    assert not killed.exists()


def test_retention_leaves_other_files_and_subfolders_alone(tmp_path):
    (tmp_path / "notes.mcap").write_bytes(b"x" * 50_000)  # not a writer's name
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "actprobe-20200101T000000Z-0001.mcap").write_bytes(b"x" * 50_000)
    with McapLog(tmp_path, max_bytes=MAX_BYTES, flush_seconds=0.0, keep_bytes=KEEP_BYTES) as log:
        _log_episodes(log, 0, 10)
    assert (tmp_path / "notes.mcap").exists() and (tmp_path / "old" / "actprobe-20200101T000000Z-0001.mcap").exists()


@pytest.mark.parametrize("keep", [-1, MAX_BYTES - 1])
def test_a_keep_bytes_below_a_files_size_is_a_config_error(keep):
    with pytest.raises(ConfigError, match="log_keep_bytes must be 0"):
        ServeConfig(log_keep_bytes=keep, log_max_bytes=MAX_BYTES).validate()


def test_serve_takes_log_keep_bytes_from_its_flag():
    from actprobe.sidecar import config as config_mod
    import argparse

    parser = argparse.ArgumentParser()
    config_mod.add_arguments(parser)
    cfg = config_mod.from_args(parser.parse_args(["--log-keep-bytes", str(2**30)]))
    assert cfg.log_keep_bytes == 2**30
