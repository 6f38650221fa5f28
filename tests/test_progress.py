"""Progress on long work: a tqdm bar when stderr is a terminal (a real pseudo-terminal here),
nothing when it is not or with ``--quiet``; a job in a worker process reports to the parent's bar."""

from __future__ import annotations

import fcntl
import os
import pty
import struct
import subprocess
import sys
import termios

import pytest

from actprobe.clients.sim.workers import map_in_processes, report_progress

BAR_SNIPPET = ("import sys, time\nfrom actprobe.models.progress import progress_bar\n"
               "with progress_bar(total=3, desc='work', unit='item', quiet='--quiet' in sys.argv) as bar:\n"
               "    for _ in range(3):\n        time.sleep(0.05)\n        bar.update(1)\n")


def run_with_stderr_on_a_terminal(args: list[str], timeout: float = 120) -> str:
    """Run ``args`` with stderr on a pseudo-terminal; what it wrote there."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 120, 0, 0))  # a terminal's size
    try:
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=slave, stdin=subprocess.DEVNULL)
        os.close(slave)
        chunks = []
        while True:
            try:
                data = os.read(master, 65536)
            except OSError:  # the child closed the terminal
                break
            if not data:
                break
            chunks.append(data)
        proc.wait(timeout)
    finally:
        os.close(master)
    return b"".join(chunks).decode("utf-8", "replace")


def test_the_progress_bar_draws_on_a_terminal():
    err = run_with_stderr_on_a_terminal([sys.executable, "-c", BAR_SNIPPET])
    assert "work" in err and "/3 [" in err  # the bar, with its total


def test_the_progress_bar_is_silent_when_stderr_is_not_a_terminal():
    res = subprocess.run([sys.executable, "-c", BAR_SNIPPET], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and res.stderr == ""


def test_quiet_silences_the_progress_bar_on_a_terminal():
    err = run_with_stderr_on_a_terminal([sys.executable, "-c", BAR_SNIPPET, "--quiet"])
    assert "work" not in err


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    pytest.importorskip("torch")
    from actprobe.bench.offline import write_log

    folder = tmp_path_factory.mktemp("log")
    write_log(folder, episodes=6, steps=5)
    return folder


def test_actprobe_score_shows_its_progress_on_a_terminal(logged, tiny_model):
    err = run_with_stderr_on_a_terminal([sys.executable, "-m", "actprobe.cli", "score", str(logged), "--model",
                                         str(tiny_model), "--out", os.devnull])
    assert "score" in err and "/6 [" in err and "episode" in err


def test_actprobe_score_shows_no_progress_when_stderr_is_not_a_terminal(logged, tiny_model):
    res = subprocess.run([sys.executable, "-m", "actprobe.cli", "score", str(logged), "--model", str(tiny_model),
                          "--out", os.devnull], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stderr.strip().splitlines() == [res.stderr.strip()] and res.stderr.startswith("scored 6 episodes")


def test_actprobe_score_quiet_shows_no_progress_on_a_terminal(logged, tiny_model):
    err = run_with_stderr_on_a_terminal([sys.executable, "-m", "actprobe.cli", "score", str(logged), "--model",
                                         str(tiny_model), "--out", os.devnull, "--quiet"])
    assert "/6 [" not in err and "scored 6 episodes" in err


def count_items(job: list[int]) -> int:
    for _ in job:
        report_progress(1)
    return len(job)


def test_jobs_in_worker_processes_report_every_item_to_the_parent():
    seen: list[int] = []
    out = map_in_processes(count_items, [[1, 2, 3], [4, 5]], on_progress=seen.append)
    assert out == [3, 2] and sum(seen) == 5


def test_a_job_run_inline_reports_every_item_too():
    seen: list[int] = []
    assert map_in_processes(count_items, [[1, 2, 3, 4]], on_progress=seen.append) == [4]
    assert sum(seen) == 4
    report_progress(1)  # after the call nobody listens: nothing happens
    assert sum(seen) == 4
