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


def test_an_output_path_that_is_not_a_regular_file_is_written_through_not_replaced(tmp_path):
    """``--out /dev/null`` (or a FIFO, ``/dev/stdout``): the output was written to a temporary file
    that then replaced the path, so ``score --out /dev/null`` run as root put a regular file in
    place of the machine's /dev/null (this suite did, and apt-get failed on it afterwards). A
    FIFO stands in for the device here."""
    import os
    import stat
    import threading

    from actprobe.models.outputs import replaced_on_success

    fifo = tmp_path / "out.fifo"
    os.mkfifo(fifo)
    got: list[str] = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_text()), daemon=True)
    reader.start()
    with replaced_on_success(fifo) as f:
        f.write("episode,p_max\n")
    reader.join(10)
    assert got == ["episode,p_max\n"]
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
