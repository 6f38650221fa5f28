"""Start ``actprobe serve`` in a subprocess and wait until it really serves: the one sidecar
launcher of the tests, the benchmarks and ``actprobe sim``.

"Ready" is not a line of stdout: the launcher opens its own Zenoh session (peer mode, multicast
scouting off, connected to the sidecar's listen endpoint) and returns only once the sidecar's
status queryable ``{prefix}/@sidecar/{id}/status`` answers, from this process (the document's
``process``: a live sidecar that already has the id is not this one's readiness; the new one is
refused and exits 2). The status is answered by the
serving loop, so a caller can put chunks and query the status as soon as ``start()`` returns.
The subprocess is started before that session is opened (no fork while a session is held:
``subprocess`` is fork+exec). Imports zenoh and the thin client's protocol helpers, never torch.

API::

    from actprobe.sidecar.launcher import SidecarProcess, SidecarStartError

    with SidecarProcess(model="path/to/model", log_dir="logs", alpha=0.15) as sc:
        sc.endpoint      # "tcp/127.0.0.1:PORT" (a free loopback port unless endpoint= is given)
        sc.sidecar_id    # passed as --id (random unless sidecar_id= is given)
        sc.pid           # the subprocess's pid
        ...              # ProbeClient(sc.endpoint) ...
    sc.returncode        # 0 after a clean SIGTERM shutdown (the MCAP log is finalised)

    sc = SidecarProcess(model, extra=["--max-horizon", "100"]).start(timeout=60)

    # a secure fleet's sidecar: its own config file; readiness seen by an operator identity
    sc = SidecarProcess(model, config_file="fleet/sidecars/s1/zenoh.json5",
                        probe_config_file="fleet/operators/ops/zenoh.json5").start()
    sc.stop(grace=15)    # SIGTERM, then SIGKILL after the grace period; returns the exit code
                         # (a sidecar still running then is asked for its threads' stacks
                         # first, SIGUSR1, and they go to this process's stderr: why it hung)
    sc.kill()            # SIGKILL now (crash tests)
    sc.stderr_text()     # everything the sidecar wrote to stderr (a file, never a full pipe)

``start()`` raises ``SidecarStartError`` (with the exit code and the tail of stderr) when the
process exits before it is ready, or when it is not ready within ``timeout`` seconds (it is then
stopped). ``command=`` replaces ``python -m actprobe.cli serve`` by another program that takes
the same flags (the benchmarks' server role); ``--model``, ``--listen``, ``--id`` and, when given,
``--prefix``, ``--log-dir``, ``--alpha`` are appended, then ``extra``.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import IO, Mapping, Sequence

import zenoh

from ..clients.protocol import DEFAULT_PREFIX, status_key
from ..clients.session import zenoh_config
from .process import STACK_DUMP_SIGNAL

SERVE_COMMAND = (sys.executable, "-m", "actprobe.cli", "serve")
EXIT_WITH_PARENT_ENV = "ACTPROBE_EXIT_WITH_PARENT"  # "1": the sidecar stops at EOF on its stdin
# The probe session connects before the sidecar listens (it is still importing torch): retry
# often, or Zenoh's default back-off (1 s doubling to 4 s) adds seconds to every start.
STACK_DUMP_SECONDS = 1.0  # a hung sidecar's time to write its stacks before the SIGKILL
_CONNECT_RETRY = {"period_init_ms": 50, "period_max_ms": 250, "period_increase_factor": 1.5}


class SidecarStartError(RuntimeError):
    """The sidecar subprocess exited or did not become ready in time; the message says why.
    ``returncode``: the exit code when it exited (-N: killed by signal N), else None."""

    def __init__(self, message: str, returncode: int | None = None) -> None:
        super().__init__(message)
        self.returncode = returncode


def _descends_from(pid: int, ancestor: int, depth: int = 16) -> bool:
    """Whether process ``pid`` of this machine is ``ancestor`` or one of its descendants (its
    parents read from /proc; False where there is none)."""
    for _ in range(depth):
        if pid == ancestor:
            return True
        if pid <= 1:
            return False
        try:
            with open(f"/proc/{pid}/stat", "rb") as f:
                pid = int(f.read().rsplit(b")", 1)[1].split()[1])  # the field after the state: ppid
        except (OSError, ValueError, IndexError):
            return False
    return False


def free_endpoint(host: str = "127.0.0.1") -> str:
    """A ``tcp/HOST:PORT`` endpoint on a port that is free now (loopback by default)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"


class SidecarProcess:
    """One ``actprobe serve`` subprocess on one listen endpoint; see the module docstring."""

    def __init__(
        self,
        model: str | os.PathLike | None = None,
        *,
        endpoint: str | None = None,
        sidecar_id: str | None = None,
        prefix: str = DEFAULT_PREFIX,
        log_dir: str | os.PathLike | None = None,
        alpha: float | None = None,
        extra: Sequence[str] = (),
        command: Sequence[str] | None = None,
        env: Mapping[str, str] | None = None,
        cwd: str | os.PathLike | None = None,
        stdout: str | os.PathLike | IO | None = None,
        stderr_path: str | os.PathLike | None = None,
        grace: float = 15.0,
        config_file: str | os.PathLike | None = None,
        probe_config_file: str | os.PathLike | None = None,
        exit_with_parent: bool = False,
    ) -> None:
        extra = [str(x) for x in extra]
        clash = sorted({"--id", "--prefix"} & {x.split("=", 1)[0] for x in extra})
        if clash:
            raise ValueError(f"pass {', '.join(clash)} as the launcher's own arguments, not in extra "
                             "(it must know them to see the sidecar ready)")
        self.model = None if model is None else str(model)
        # A sidecar with its own Zenoh config file (a secure fleet's: TLS, credentials, its
        # router) listens where the file says; the launcher then checks readiness with a session
        # of ``probe_config_file`` (an operator identity may query status; a robot may not).
        if config_file is not None and endpoint is None and probe_config_file is None:
            raise ValueError("a sidecar started with config_file needs probe_config_file (or endpoint) to be seen ready")
        self.config_file = None if config_file is None else str(config_file)
        self.probe_config_file = None if probe_config_file is None else str(probe_config_file)
        self.endpoint = endpoint or (free_endpoint() if config_file is None else None)
        self.sidecar_id = sidecar_id or uuid.uuid4().hex[:12]
        self.prefix = prefix
        self.log_dir = None if log_dir is None else str(log_dir)
        self.grace = grace
        argv = list(command or SERVE_COMMAND)
        if self.model is not None:
            argv += ["--model", self.model]
        if self.config_file is not None:
            argv += ["--zenoh-config", self.config_file]
        if self.endpoint is not None:
            argv += ["--listen", self.endpoint]
        argv += ["--id", self.sidecar_id]
        if prefix != DEFAULT_PREFIX:
            argv += ["--prefix", prefix]
        if self.log_dir is not None:
            argv += ["--log-dir", self.log_dir]
        if alpha is not None:
            argv += ["--alpha", str(alpha)]
        self.argv: list[str] = argv + extra
        self.env = {**(os.environ if env is None else env), "PYTHONUNBUFFERED": "1"}
        # The sidecar stops when this process is gone, however it went (SIGKILL included): its
        # stdin is a pipe this process holds open, and EOF on it is the sidecar's SIGTERM
        # (``sidecar/cli.py``). For supervised replicas, which must not outlive their supervisor.
        self.exit_with_parent = exit_with_parent
        if exit_with_parent:
            self.env[EXIT_WITH_PARENT_ENV] = "1"
        else:
            self.env.pop(EXIT_WITH_PARENT_ENV, None)
        self.cwd = cwd
        self._stdout_spec = stdout
        self._stderr_path = None if stderr_path is None else Path(stderr_path)
        self._stderr_unnamed: IO[bytes] | None = None  # the stderr file when no path was given
        self._files: list[IO] = []
        self.proc: subprocess.Popen | None = None
        self.ready_seconds: float | None = None  # from the process start to the first status answer

    # ---- starting ---------------------------------------------------------------------------
    def start(self, timeout: float = 120.0) -> "SidecarProcess":
        """Start the subprocess and return once its status queryable answers (see the module
        docstring); raises SidecarStartError with the reason otherwise."""
        if self.proc is not None:
            raise RuntimeError("this sidecar process was already started")
        if self._stderr_path is None:
            # Unnamed (unlinked at once): nothing is left in /tmp if this process dies before its
            # cleanup, as a SIGKILLed ``--workers`` supervisor does; the space goes with the last fd.
            err = self._stderr_unnamed = tempfile.TemporaryFile(prefix="actprobe-sidecar-stderr-")
        else:
            self._stderr_path.parent.mkdir(parents=True, exist_ok=True)
            err = open(self._stderr_path, "w")
            self._files.append(err)
        out = self._open_stdout()
        t0 = time.monotonic()
        self.proc = subprocess.Popen(self.argv, stdout=out, stderr=err, env=self.env, cwd=self.cwd,
                                     stdin=subprocess.PIPE if self.exit_with_parent else subprocess.DEVNULL)
        try:
            self._wait_ready(t0 + timeout, timeout)
        except BaseException:
            self.stop(grace=min(self.grace, 5.0))
            raise
        self.ready_seconds = time.monotonic() - t0
        return self

    def _open_stdout(self):
        spec = self._stdout_spec
        if spec is None:
            return subprocess.DEVNULL
        if isinstance(spec, (str, os.PathLike)):
            f = open(spec, "w")
            self._files.append(f)
            return f
        return spec

    def _wait_ready(self, deadline: float, timeout: float) -> None:
        if self.probe_config_file is not None:  # the file as written (its identity, TLS, endpoints)
            config = zenoh_config(config_file=self.probe_config_file)
        else:
            config = zenoh_config("peer", (), [self.endpoint], multicast_scouting=False)
        config.insert_json5("connect/retry", json.dumps(_CONNECT_RETRY))
        session = zenoh.open(config)
        try:
            selector = status_key(self.prefix, self.sidecar_id)
            while True:
                if self.proc.poll() is not None:
                    raise SidecarStartError(f"the sidecar exited with code {self.proc.returncode} before it was "
                                            f"ready ({self._describe()}){self._stderr_suffix()}", self.proc.returncode)
                left = deadline - time.monotonic()
                if left <= 0:
                    raise SidecarStartError(f"the sidecar was not ready within {timeout:g} s: its status "
                                            f"{selector} did not answer ({self._describe()}){self._stderr_suffix()}")
                for reply in session.get(selector, timeout=min(0.5, max(left, 0.05))):
                    if reply.ok and self._answered_by_this_process(reply.ok.payload.to_bytes()):
                        return
                time.sleep(0.02)  # a refused connection answers at once: don't spin
        finally:
            session.close()

    def _answered_by_this_process(self, payload: bytes) -> bool:
        """Whether a status answer on this sidecar's id comes from the process started here or
        one it started (a ``--workers`` supervisor's first replica, a ``command=`` wrapper's
        child), not from a live sidecar that already has the id: that one is refused and exits 2,
        and must not look ready meanwhile. A document without ``process`` (a server that does not
        report it) is taken as it is."""
        try:
            proc = json.loads(payload).get("process")
        except (ValueError, UnicodeDecodeError, AttributeError):
            return False
        if not isinstance(proc, dict):
            return True
        if self.proc.pid in (proc.get("pid"), proc.get("parent_pid")):
            return True
        return isinstance(proc.get("pid"), int) and _descends_from(proc["pid"], self.proc.pid)

    def _describe(self) -> str:
        return f"pid {self.proc.pid if self.proc else '-'}, endpoint {self.endpoint}, id {self.sidecar_id}"

    def _stderr_suffix(self, chars: int = 3000) -> str:
        tail = self.stderr_text()[-chars:].strip()
        return f"; its stderr ends with:\n{tail}" if tail else "; it wrote nothing to stderr"

    # ---- the running process ----------------------------------------------------------------
    @property
    def pid(self) -> int:
        if self.proc is None:
            raise RuntimeError("the sidecar process was not started")
        return self.proc.pid

    @property
    def returncode(self) -> int | None:
        """None while running (or never started); the exit code after it ended (-N: signal N)."""
        return None if self.proc is None else self.proc.poll()

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        """Wait for the process to end (subprocess.TimeoutExpired after ``timeout``)."""
        if self.proc is None:
            raise RuntimeError("the sidecar process was not started")
        return self.proc.wait(timeout)

    def send_signal(self, sig: int) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(sig)

    def stderr_text(self) -> str:
        """What the sidecar has written to stderr so far."""
        if self._stderr_unnamed is not None and not self._stderr_unnamed.closed:
            fd = self._stderr_unnamed.fileno()
            return os.pread(fd, os.fstat(fd).st_size, 0).decode(errors="replace")
        if self._stderr_path is None or not self._stderr_path.exists():
            return ""
        for f in self._files:
            if not f.closed:
                f.flush()
        return self._stderr_path.read_text(errors="replace")

    # ---- stopping ---------------------------------------------------------------------------
    def stop(self, grace: float | None = None) -> int | None:
        """SIGTERM (the sidecar closes its episodes and finalises its MCAP log), then SIGKILL if
        it has not exited after ``grace`` seconds. Returns the exit code; safe to call twice."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            grace = self.grace if grace is None else grace
            try:
                self.proc.wait(grace)
            except subprocess.TimeoutExpired:
                self._kill_hung(grace)
        self._close_files()
        return self.proc.returncode

    def _kill_hung(self, grace: float) -> None:
        """SIGKILL a sidecar that did not stop within ``grace`` seconds of SIGTERM, after asking it
        for every thread's stack (``sidecar/process.py``), and say so on this process's stderr
        with the end of the sidecar's: a hang at shutdown is otherwise seen only as exit -9."""
        self.proc.send_signal(STACK_DUMP_SIGNAL)
        try:
            self.proc.wait(STACK_DUMP_SECONDS)
        except subprocess.TimeoutExpired:
            pass
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)
        print(f"actprobe launcher: the sidecar {self.sidecar_id} (pid {self.proc.pid}) did not exit within "
              f"{grace:g} s of SIGTERM and was killed{self._stderr_suffix(8000)}", file=sys.stderr, flush=True)

    def kill(self) -> int | None:
        """SIGKILL now (no shutdown: the MCAP log is left for ``actprobe logs recover``)."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)
        return self.proc.returncode

    def _close_files(self) -> None:
        if self.proc is not None and self.proc.stdin is not None and not self.proc.stdin.closed:
            self.proc.stdin.close()
        for f in self._files:
            if not f.closed:
                f.close()

    def cleanup(self) -> None:
        """Stop the process and close the unnamed stderr file (if the launcher made one); its text
        is gone after this."""
        self.stop()
        if self._stderr_unnamed is not None:
            self._stderr_unnamed.close()

    def __enter__(self) -> "SidecarProcess":
        return self if self.proc is not None else self.start()

    def __exit__(self, *_: object) -> None:
        self.stop()

    def __repr__(self) -> str:
        state = "not started" if self.proc is None else (
            "running" if self.proc.poll() is None else f"exited {self.proc.returncode}")
        return f"SidecarProcess(id={self.sidecar_id}, endpoint={self.endpoint}, {state})"
