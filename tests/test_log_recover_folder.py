"""``actprobe logs recover FOLDER`` after a crash of several sidecars, and the file a running
sidecar writes left alone (by ``logs recover`` of a folder or of that file): recovered, it would
close the live episodes as aborted, and the readers, which take a recovered copy in place of its
original, would lose what the sidecar writes after. Real ``actprobe serve`` processes killed with
SIGKILL, real MCAP files."""

from __future__ import annotations

import time

import numpy as np
import pytest

from actprobe.bench.synthetic import TASKS, random_walk_episode
from actprobe.cli import main
from actprobe.clients import ProbeClient
from actprobe.logs import files as files_module
from actprobe.logs.episodes import read_episodes
from actprobe.logs.errors import RecoverError
from actprobe.logs.files import recovered_path
from actprobe.logs.recover import recover
from actprobe.logs.writer import McapLog
from actprobe.sidecar.launcher import SidecarProcess

CHUNKS = random_walk_episode(np.random.default_rng(3), 12)


def _run_episodes(client: ProbeClient, robot: str, n: int, steps: int, end: bool) -> None:
    for i in range(n):
        ep = client.episode(robot, f"e{i}", task=TASKS["task_0"], stride=8)
        for k in range(steps):
            ep.score(CHUNKS[k])
        if end:
            ep.end("success")
    client.flush()


def _originals(folder):
    return [p for p in folder.glob("*.mcap") if not p.name.endswith(".recovered.mcap")]


def test_a_file_a_live_writer_holds_is_not_recovered(tmp_path):
    log = McapLog(tmp_path, prefix="live", flush_seconds=0.0)
    log.episode_start("r1", "e", "wipe", False, None, 8, None, 1000)
    with pytest.raises(RecoverError, match="a running sidecar is writing it"):
        recover(log.path, recovered_path(log.path))
    assert not recovered_path(log.path).exists()
    log.close()
    recover(log.path, recovered_path(log.path))  # closed: no longer held


def test_without_the_writers_lock_a_live_file_is_recovered_and_hides_what_follows(tmp_path, monkeypatch):
    """What the lock prevents: the recovered copy of a live file closes its episode as aborted,
    and the loader, reading the copy in place of the file, never sees the episode's real end."""
    monkeypatch.setattr(files_module, "fcntl", None)
    log = McapLog(tmp_path, prefix="live", flush_seconds=0.0)
    log.episode_start("r1", "e", "wipe", False, None, 8, None, 1000)
    log.chunk("r1", "e", 0, CHUNKS[0], 8, 1000, False)
    recover(log.path, recovered_path(log.path))
    log.episode_end("r1", "e", "success", 1, 0.1, False, None, "end", None, "wipe")
    log.close()
    (episode,) = read_episodes(tmp_path).episodes
    assert episode.outcome == "aborted"  # the real end, "success", is lost


def test_logs_recover_of_a_folder_passes_over_a_dangling_link_and_a_folder_named_mcap(tmp_path, capsys):
    log = McapLog(tmp_path / "killed", prefix="killed", flush_seconds=0.0)
    log.episode_start("r1", "e", "wipe", False, None, 8, None, 1000)
    log.flush()
    cut = tmp_path / "killed" / "cut.mcap"
    cut.write_bytes(log.path.read_bytes())
    log.close()
    log.path.unlink()
    (tmp_path / "gone.mcap").symlink_to(tmp_path / "nowhere.mcap")
    (tmp_path / "odd.mcap").mkdir()
    assert main(["logs", "recover", str(tmp_path)]) == 0
    assert recovered_path(cut).exists() and f"{tmp_path}: 1 unfinished file(s) recovered" in capsys.readouterr().out


@pytest.mark.slow
def test_logs_recover_of_a_folder_recovers_the_killed_sidecars_files_and_leaves_the_live_ones(tiny_model, tmp_path, capsys):
    root = tmp_path / "logs"
    killed = SidecarProcess(model=str(tiny_model), log_dir=str(root / "killed")).start()
    try:
        with ProbeClient(killed.endpoint, reply_timeout=5) as client:  # its robots still running at the kill
            _run_episodes(client, "robot-k", 3, 6, end=False)
            time.sleep(1.2)  # what was scored more than ~1 s before a SIGKILL is in the log (flushed each 0.5 s)
            killed.kill()
    finally:
        killed.kill()
    finished = SidecarProcess(model=str(tiny_model), log_dir=str(root / "finished")).start()
    try:
        with ProbeClient(finished.endpoint, reply_timeout=5) as client:
            _run_episodes(client, "robot-f", 2, 4, end=True)
    finally:
        assert finished.stop() == 0
    live = SidecarProcess(model=str(tiny_model), log_dir=str(root / "live")).start()
    client = ProbeClient(live.endpoint, reply_timeout=5)
    try:
        _run_episodes(client, "robot-l", 1, 3, end=False)
        assert main(["logs", "recover", str(root)]) == 0
        out = capsys.readouterr().out
        (killed_file,) = _originals(root / "killed")
        (live_file,) = _originals(root / "live")
        assert recovered_path(killed_file).exists() and "closed 3 episode(s) left open as aborted" in out
        assert not recovered_path(live_file).exists() and f"{live_file}: being written by a running sidecar" in out
        assert not any(p.name.endswith(".recovered.mcap") for p in (root / "finished").glob("*"))
        assert f"{root}: 1 unfinished file(s) recovered" in out
        assert main(["logs", "recover", str(root)]) == 0  # again: the recovered file has its copy
        assert f"{root}: 0 unfinished file(s) recovered" in capsys.readouterr().out
    finally:
        client.close()
        assert live.stop() == 0
    outcomes = sorted((e.robot, e.outcome) for e in read_episodes(root).episodes)
    assert outcomes == [("robot-f", "success")] * 2 + [("robot-k", "aborted")] * 3 + [("robot-l", "aborted")]
