"""The sidecar launcher (``actprobe.sidecar.launcher.SidecarProcess``): real ``actprobe serve``
subprocesses, real Zenoh on loopback, real signals and MCAP files."""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from actprobe.clients import ProbeClient
from actprobe.clients.protocol import status_key
from actprobe.clients.session import open_session
from actprobe.sidecar.launcher import SidecarProcess, SidecarStartError
from actprobe.bench.synthetic import TASKS, random_walk_episode


def _status_now(sc: SidecarProcess) -> list[dict]:
    """One status query to exactly this sidecar, from a fresh session, with no waiting for it."""
    session = open_session(mode="peer", connect=[sc.endpoint])
    try:
        return [json.loads(r.ok.payload.to_bytes()) for r in session.get(status_key(sc.prefix, sc.sidecar_id), timeout=2)
                if r.ok]
    finally:
        session.close()


def test_status_answers_as_soon_as_start_returns(tiny_model):
    with SidecarProcess(tiny_model) as sc:
        assert sc.returncode is None and sc.pid > 0
        (doc,) = _status_now(sc)
        assert doc["id"] == sc.sidecar_id


def test_a_chunk_is_scored_right_after_start(tiny_model):
    with SidecarProcess(tiny_model, sidecar_id="launcher-test") as sc, ProbeClient(sc.endpoint) as client:
        ep = client.episode("robot-l", "e0", task=TASKS["task_0"], stride=8)
        score = ep.score(random_walk_episode(np.random.default_rng(0), 1)[0], timeout=10)
        assert score.step == 0 and score.sidecar == "launcher-test"


def test_a_sidecar_started_two_processes_below_its_command_is_seen_ready(tiny_model):
    """The answer must come from the process started or one it started: a wrapper that runs the
    sidecar in a subshell (two levels below) was never taken as ready."""
    inner = "import subprocess, sys; sys.exit(subprocess.call([sys.executable, '-m', 'actprobe.cli', 'serve', *sys.argv[1:]]))"
    outer = f"import subprocess, sys; sys.exit(subprocess.call([sys.executable, '-c', {inner!r}, *sys.argv[1:]]))"
    sc = SidecarProcess(tiny_model, command=[sys.executable, "-c", outer], exit_with_parent=True)
    try:
        sc.start(60)
        (doc,) = _status_now(sc)
        assert doc["process"]["parent_pid"] != sc.pid and doc["id"] == sc.sidecar_id
    finally:
        sc.kill()
        sc.cleanup()  # the sidecar, two levels down, stops at EOF on the stdin the launcher held


def test_a_launcher_killed_with_sigkill_leaves_no_files_in_the_temporary_folder(tiny_model, tmp_path):
    """The sidecar's stderr goes to a file the launcher keeps open: an unnamed one, so nothing is
    left when the launcher dies before its cleanup (a ``--workers`` supervisor SIGKILLed). Each
    such death had left a folder with its workers' stderr in /tmp."""
    script = textwrap.dedent(f"""
        import os, signal, sys
        from actprobe.sidecar.launcher import SidecarProcess
        sc = SidecarProcess({str(tiny_model)!r}, exit_with_parent=True).start(60)
        print(sc.pid, flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    launcher = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                              env={**os.environ, "TMPDIR": str(tmp_path)})
    assert launcher.returncode == -signal.SIGKILL, launcher.stderr
    sidecar_pid = int(launcher.stdout.split()[0])
    deadline = time.monotonic() + 30
    while Path(f"/proc/{sidecar_pid}").exists() and time.monotonic() < deadline:
        time.sleep(0.1)  # it stops at EOF on the stdin its launcher held
    assert not Path(f"/proc/{sidecar_pid}").exists(), "the sidecar outlived its launcher"
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_a_log_folder_that_cannot_be_made_stops_serve_with_one_line(tmp_path, capsys):
    """It was a FileNotFoundError traceback: the sidecar must not serve scores it cannot log."""
    from actprobe.cli import main

    (tmp_path / "a-file").write_text("")
    assert main(["serve", "--listen", "tcp/127.0.0.1:0", "--log-dir", str(tmp_path / "a-file" / "logs")]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line == f"actprobe serve: cannot write logs to {tmp_path / 'a-file' / 'logs'}: Not a directory"


def test_a_bad_model_path_raises_with_the_sidecars_reason(tmp_path):
    missing = tmp_path / "no-such-model"
    sc = SidecarProcess(missing)
    t0 = time.monotonic()
    with pytest.raises(SidecarStartError) as err:
        sc.start(timeout=60)
    assert time.monotonic() - t0 < 30  # noticed when the process exits, not at the timeout
    assert "exited with code 2" in str(err.value)
    assert "model artifact not found" in str(err.value) and str(missing) in str(err.value)
    assert sc.returncode == 2


NEVER_READY = "import sys, time; print('stuck loading the model', file=sys.stderr, flush=True); time.sleep(120)"


def test_a_sidecar_that_never_answers_times_out_with_its_stderr_and_is_stopped():
    sc = SidecarProcess(command=[sys.executable, "-c", NEVER_READY], grace=2)
    with pytest.raises(SidecarStartError) as err:
        sc.start(timeout=2)
    assert "not ready within 2 s" in str(err.value) and "stuck loading the model" in str(err.value)
    assert sc.returncode == -signal.SIGTERM


def test_stop_sends_sigterm_and_the_mcap_log_is_finalised(tiny_model, tmp_path):
    from actprobe.cli import main

    log_dir = tmp_path / "logs"
    sc = SidecarProcess(tiny_model, log_dir=log_dir).start()
    with ProbeClient(sc.endpoint) as client:
        ep = client.episode("robot-l", "e1", task=TASKS["task_1"], stride=8)
        for chunk in random_walk_episode(np.random.default_rng(1), 5):
            ep.score(chunk, timeout=10)
        ep.end("success")
        assert client.flush(10)
    assert sc.stop() == 0  # the SIGTERM handler's clean exit (a SIGKILL would be -9)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["logs", "ls", "--json", str(log_dir)]) == 0
    (summary,) = json.loads(out.getvalue())
    assert summary["finished"] is True
    assert summary["episodes"] == 1 and summary["outcomes"] == {"success": 1}


# A stand-in sidecar that answers its status but ignores SIGTERM: the launcher must escalate.
# It dumps its stacks on SIGUSR1 as `actprobe serve` does.
DEAF = textwrap.dedent("""
    import argparse, signal, time
    from actprobe.clients.protocol import status_key
    from actprobe.clients.session import open_session
    from actprobe.sidecar.process import dump_stacks_on_signal
    dump_stacks_on_signal()
    ap = argparse.ArgumentParser()
    ap.add_argument("--listen"); ap.add_argument("--id")
    a = ap.parse_args()
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    s = open_session(mode="peer", listen=[a.listen])
    key = status_key("actprobe", a.id)
    q = s.declare_queryable(key, lambda query: query.reply(key, b'{"id": "%s"}' % a.id.encode()))
    time.sleep(300)
""")


def test_stop_kills_a_process_that_ignores_sigterm_after_the_grace_period():
    sc = SidecarProcess(command=[sys.executable, "-c", DEAF]).start(timeout=60)
    t0 = time.monotonic()
    assert sc.stop(grace=1.0) == -signal.SIGKILL
    assert 1.0 <= time.monotonic() - t0 < 10


def test_a_sidecar_killed_for_not_stopping_leaves_its_threads_stacks_on_the_launchers_stderr(capsys):
    sc = SidecarProcess(command=[sys.executable, "-c", DEAF]).start(timeout=60)
    sc.stop(grace=1.0)
    err = capsys.readouterr().err
    assert f"the sidecar {sc.sidecar_id} (pid {sc.pid}) did not exit within 1 s of SIGTERM and was killed" in err
    assert "(most recent call first)" in err and 'File "<string>", line' in err  # the stand-in's sleep


def test_serve_writes_every_threads_stack_to_stderr_on_sigusr1_and_goes_on_serving(tiny_model):
    with SidecarProcess(tiny_model) as sc:
        sc.send_signal(signal.SIGUSR1)
        deadline = time.monotonic() + 10
        while "serve_forever" not in sc.stderr_text() and time.monotonic() < deadline:
            time.sleep(0.05)
        text = sc.stderr_text()
        assert "serve_forever" in text and text.count("Thread 0x") >= 3  # the serving thread and Zenoh's
        assert sc.returncode is None and _status_now(sc)[0]["id"] == sc.sidecar_id


def test_id_and_prefix_in_extra_are_refused():
    with pytest.raises(ValueError, match="--id"):
        SidecarProcess(extra=["--id", "x"])


def test_the_launcher_imports_without_torch():
    code = "import sys; sys.modules['torch'] = None; import actprobe.sidecar.launcher; assert 'torch' not in sys.modules or sys.modules['torch'] is None; print('ok')"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr
