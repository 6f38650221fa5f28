"""The ``actprobe`` command as a Unix tool: its output piped into a reader that leaves early."""

from __future__ import annotations

import subprocess
import sys

from actprobe.logs.writer import McapLog


def test_a_command_whose_reader_closes_the_pipe_stops_quietly_without_a_traceback(tmp_path):
    with McapLog(tmp_path) as log:  # something for `logs ls` to print
        log.episode_start("r1", "e1", "wipe", False, None, 4, None, 1)
    proc = subprocess.Popen([sys.executable, "-m", "actprobe.cli", "logs", "ls", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # `| head -0`: gone before the command writes its first line
    err = proc.stderr.read().decode()
    assert proc.wait(60) == 1
    assert "Traceback" not in err and "BrokenPipeError" not in err, err
