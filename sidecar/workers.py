"""``actprobe serve --workers N``: N replicas on one machine, one process each, one endpoint.

The parent process serves no chunk itself. It opens a Zenoh session in router mode on the
configured listen endpoints (what clients connect to; a Python router, since no zenohd is
packaged here), then starts N ``actprobe serve`` subprocesses through the sidecar launcher
(``sidecar/launcher.py``), each a peer on a free loopback port connected to that router, with
ids ``{id}`` (worker 0) and ``{id}-{i}``. The replicas share the 256 shards by rendezvous
hashing over their liveliness tokens (``sidecar/shards.py``), so nothing here assigns shards.

Supervision: a worker that exits (crash, SIGKILL, OOM) is started again after ``RESTART_DELAY``
seconds; while it is down its shards are served by the others (failover), and when it is back
they move to it again. A worker that keeps failing (it dies soon after each start, or cannot be
started: a model folder gone, a port refused) is retried with a delay that doubles up to
``MAX_RESTART_DELAY`` (``RestartBackoff``), as systemd's restart limits would, so a crash loop
does not load the model twice a second forever; once a worker has stayed up ``STABLE_SECONDS``
its next restart is quick again. The others keep serving meanwhile: restarts are scheduled, not
slept through, so one failing worker never delays another's. A worker stops by itself when the
parent is gone, SIGKILL included: the parent holds its stdin open, and EOF is its SIGTERM
(``SidecarProcess(exit_with_parent=True)``). Orphans had served on beside a restarted parent's new
workers of the same ids. SIGTERM/SIGINT to the parent are forwarded to every worker (each closes
its episodes and finalises its own MCAP log under ``{log_dir}/{worker id}``), then the router
closes. A worker that cannot start at all (bad model) ends the parent with its reason.

Why a router in the parent and not "worker 0 listens, the others connect": the endpoint must
outlive any worker, or killing worker 0 would cut every client off the fleet.

In a secure fleet (``--zenoh-config`` a sidecar identity's file, a *client* of the fleet's
router: ``actprobe secure init``) the fleet's router is that endpoint already: the parent opens
no router, and every worker uses the file as written (TLS and the sidecar identity, no listener
of its own, nothing that skips the router), seen ready through a session of the same identity.
Any other file secures the parent's router only: a file that encrypts, authenticates or restricts
its links (``session.security_settings``) is refused, since each worker's own loopback listener
would be plain TCP beside it.
"""

from __future__ import annotations

import concurrent.futures
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

from ..clients.session import set_drop_wait, set_lease, set_max_message_size, zenoh_config
from .config import ConfigError, ServeConfig, parse_http_address
from .launcher import SidecarProcess, SidecarStartError, free_endpoint

RESTART_DELAY = 0.5  # seconds between a worker's exit and its restart
MAX_RESTART_DELAY = 30.0  # the longest wait between two attempts of a worker that keeps failing
STABLE_SECONDS = 60.0  # a worker up this long has recovered: its next restart is quick again
WORKER_START_TIMEOUT = 120.0
STOP_GRACE = 15.0  # seconds a worker has to finish after SIGTERM before SIGKILL


def worker_ids(base: str, n: int) -> list[str]:
    """The replicas' sidecar ids: ``base`` for worker 0, ``base-1`` ... for the others."""
    return [base] + [f"{base}-{i}" for i in range(1, n)]


def worker_http(address: str, index: int) -> str:
    """Worker ``index``'s ``--http``: each replica serves its own /metrics, health and fleet page
    (its shards' robots) on PORT + index; port 0 stays 0 (each takes a free port and prints it)."""
    host, port = parse_http_address(address)
    port = port + index if port else 0
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def worker_argv(argv: list[str]) -> list[str]:
    """The parent's ``actprobe serve`` flags minus those the supervisor sets per worker
    (``--workers``, ``--listen``, ``--connect``, ``--id``, ``--prefix``, ``--router``,
    ``--log-dir``), and ``--http`` (one port cannot serve N processes: ``worker_http``), plus ``--workers 1``
    (a TOML ``workers`` setting must not make a worker supervise)."""
    takes_value = {"--workers", "--listen", "--connect", "--id", "--log-dir", "--prefix", "--http"}
    flags = {"--router"}
    out: list[str] = []
    skip = False
    for a in argv:
        if skip:
            skip = False
            continue
        name = a.split("=", 1)[0]
        if name in takes_value:
            skip = "=" not in a
            continue
        if name in flags:
            continue
        out.append(a)
    return out + ["--workers", "1"]


class RestartBackoff:
    """When to start a failed worker again: ``RESTART_DELAY`` after a worker that had been up
    ``STABLE_SECONDS``, doubling with each failure in a row (an exit soon after its start, or a
    start that failed) up to ``MAX_RESTART_DELAY``."""

    def __init__(self, first: float = RESTART_DELAY, longest: float = MAX_RESTART_DELAY,
                 stable: float = STABLE_SECONDS) -> None:
        self.first, self.longest, self.stable = first, longest, stable
        self.failures = 0  # failures in a row

    def delay(self, up_for: float | None) -> float:
        """The wait before the next attempt, after a worker that ran ``up_for`` seconds (None: it
        never started)."""
        if up_for is not None and up_for >= self.stable:
            self.failures = 0
        wait = min(self.first * 2 ** self.failures, self.longest)
        self.failures += 1
        return wait


class Supervisor:
    """The router session and the N worker processes; ``start()``, ``run()`` until stopped."""

    def __init__(self, cfg: ServeConfig, argv: list[str]) -> None:
        self.cfg = cfg
        self.base_id = cfg.sidecar_id or uuid.uuid4().hex[:12]
        self.ids = worker_ids(self.base_id, cfg.workers)
        self.router_endpoints: list[str] = []
        self.common = worker_argv(argv)
        self.workers: dict[str, SidecarProcess] = {}
        self.restarts = 0
        self._started_at: dict[str, float] = {}  # monotonic time each worker was last seen ready
        self._backoff = {wid: RestartBackoff() for wid in self.ids}
        self._due: dict[str, float] = {}  # workers down -> when to try again (monotonic)
        self._stop = threading.Event()
        self._router = None

    def _fleet_client(self) -> bool:
        """Whether the config file makes each worker a client of a fleet's router. Any other file
        is the parent's router's, and its workers listen on loopback TCP ports of their own with
        it: refused (``ConfigError``) if the file secures its links, since those listeners
        would not be (a local process with no certificate had scored chunks through one)."""
        if not self.cfg.zenoh_config:
            return False
        from ..clients.session import mode_of, read_config_file, security_settings

        config = read_config_file(self.cfg.zenoh_config)
        mode = mode_of(config)
        if mode == "client":
            return True
        secured = security_settings(config)
        if secured:
            raise ConfigError(
                f"--workers with the Zenoh file {self.cfg.zenoh_config} (mode {mode or 'unset'}, {', '.join(secured)}): "
                "each worker would add a plain loopback TCP listener that the file does not secure. Run the fleet's "
                "router on its own with that file (python -m actprobe.sidecar.router --zenoh-config FILE, or zenohd) "
                "and give --workers a sidecar identity's client file (actprobe secure init; docs/security.md)")
        return False

    def start(self) -> "Supervisor":
        import zenoh

        from ..clients import protocol as proto
        from ..clients.session import endpoints

        if self._fleet_client():
            self.common = _without(self.common, "--zenoh-config")  # the launcher passes it (config_file)
            with concurrent.futures.ThreadPoolExecutor(len(self.ids)) as pool:
                futures = {wid: pool.submit(self._start_worker, wid) for wid in self.ids}
            return self._collect(futures)
        conf = zenoh_config("router", self.cfg.listen, self.cfg.connect or None, self.cfg.multicast_scouting or None,
                            self.cfg.zenoh_config, default_listen=[proto.DEFAULT_ENDPOINT])
        set_drop_wait(conf, self.cfg.reply_wait)  # it forwards the workers' replies: the same wait as theirs
        set_lease(conf, self.cfg.lease)  # clients see the endpoint gone as soon as a worker's peers would
        set_max_message_size(conf, self.cfg.max_message_bytes())  # what the workers read, no more
        self.router_endpoints = endpoints(conf, "listen")
        self._router = zenoh.open(conf)
        # started together (each waits for its own status to answer): N imports of torch overlap
        with concurrent.futures.ThreadPoolExecutor(len(self.ids)) as pool:
            futures = {wid: pool.submit(self._start_worker, wid) for wid in self.ids}
        return self._collect(futures)

    def _collect(self, futures: dict) -> "Supervisor":
        """The first start's outcome: a worker that cannot start (it exited with a code: a bad
        model, a port refused) stops them all with its reason; one killed by a signal while it
        started (SIGKILL, the OOM killer) is started again, as after any later death (before,
        that too ended the supervisor)."""
        failures = []
        for wid, fut in futures.items():
            try:
                self.workers[wid] = fut.result()
                self._started_at[wid] = time.monotonic()
            except SidecarStartError as exc:
                if exc.returncode is not None and exc.returncode < 0:
                    wait = self._backoff[wid].delay(None)
                    self._due[wid] = time.monotonic() + wait
                    print(f"actprobe serve: worker {wid} was killed by signal {-exc.returncode} while it started; "
                          f"starting it again in {wait:g} s", file=sys.stderr, flush=True)
                else:
                    failures.append(f"worker {wid}: {exc}")
            except Exception as exc:  # noqa: BLE001 - stop the others, report the reason
                failures.append(f"worker {wid}: {exc}")
        if failures:
            raise SidecarStartError("; ".join(failures))
        return self

    def _start_worker(self, wid: str) -> SidecarProcess:
        extra = [*self.common]
        for ep in self.router_endpoints:
            extra += ["--connect", _loopback(ep)]
        log_dir = str(Path(self.cfg.log_dir) / wid) if self.cfg.log_dir else None
        if self.cfg.http:
            extra += ["--http", worker_http(self.cfg.http, self.ids.index(wid))]
        if self._router is None and self.cfg.zenoh_config:  # a secure fleet's sidecar: its file as written
            proc = SidecarProcess(None, sidecar_id=wid, prefix=self.cfg.prefix, log_dir=log_dir, extra=extra,
                                  stdout=sys.stdout, config_file=self.cfg.zenoh_config,
                                  probe_config_file=self.cfg.zenoh_config, exit_with_parent=True)
        else:
            proc = SidecarProcess(None, endpoint=free_endpoint(), sidecar_id=wid, prefix=self.cfg.prefix,
                                  log_dir=log_dir, extra=extra, stdout=sys.stdout, exit_with_parent=True)
        return proc.start(WORKER_START_TIMEOUT)

    def run(self) -> int:
        """Restart workers that exit until stopped (``RestartBackoff``); then stop them all."""
        while not self._stop.wait(0.2):
            now = time.monotonic()
            for wid, proc in list(self.workers.items()):
                if wid in self._due or proc.poll() is None:
                    continue
                proc.cleanup()
                wait = self._backoff[wid].delay(now - self._started_at[wid])
                self._due[wid] = now + wait
                print(f"actprobe serve: worker {wid} exited with code {proc.returncode}; restarting it in {wait:g} s",
                      file=sys.stderr, flush=True)
            for wid, due in sorted(self._due.items(), key=lambda item: item[1]):
                if self._stop.is_set() or due > time.monotonic():
                    continue
                try:
                    self.workers[wid] = self._start_worker(wid)
                except SidecarStartError as exc:
                    wait = self._backoff[wid].delay(None)
                    self._due[wid] = time.monotonic() + wait
                    print(f"actprobe serve: cannot restart worker {wid} (retrying in {wait:g} s): {exc}",
                          file=sys.stderr, flush=True)
                    continue
                del self._due[wid]
                self._started_at[wid] = time.monotonic()
                self.restarts += 1
        return self.close()

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> int:
        """SIGTERM every worker (each finishes its episodes and log), wait, then close the router."""
        for proc in self.workers.values():
            proc.send_signal(signal.SIGTERM)  # all at once: they finish their logs in parallel
        deadline = time.monotonic() + STOP_GRACE
        for proc in self.workers.values():  # one SIGTERM each: a second one could land after the
            try:  # worker's handler is gone (interpreter shutdown) and end it with -15
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        codes = [proc.stop() for proc in self.workers.values()]  # SIGTERM/SIGKILL only to those still running
        # a worker waiting to be restarted had its exit reported when it died: not this stop's failure
        failed = {wid: c for wid, c in zip(self.workers, codes) if c not in (0, None) and wid not in self._due}
        for wid in failed:
            tail = self.workers[wid].stderr_text()[-2000:].strip()
            print(f"actprobe serve: worker {wid} exited with code {failed[wid]}" + (f"; its stderr ends with:\n{tail}" if tail else ""),
                  file=sys.stderr, flush=True)
        for proc in self.workers.values():
            proc.cleanup()
        if self._router is not None:
            self._router.close()
            self._router = None
        return 1 if failed else 0


def _without(argv: list[str], flag: str) -> list[str]:
    """``argv`` without ``flag`` and its value (``--flag V`` or ``--flag=V``)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == flag:
            skip = True
        elif not a.startswith(flag + "="):
            out.append(a)
    return out


def _loopback(endpoint: str) -> str:
    """The endpoint a worker on this machine connects to: a wildcard host becomes loopback."""
    proto_part, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    if host in ("0.0.0.0", "[::]", "::", ""):
        host = "127.0.0.1"
    return f"{proto_part}/{host}:{port}"


def serve_workers(cfg: ServeConfig, argv: list[str]) -> int:
    """``actprobe serve --workers N`` (N > 1): supervise until SIGTERM/SIGINT."""
    sup = Supervisor(cfg, argv)
    signal.signal(signal.SIGTERM, lambda *_: sup.stop())
    signal.signal(signal.SIGINT, lambda *_: sup.stop())
    try:
        sup.start()
    except (SidecarStartError, Exception) as exc:  # noqa: BLE001 - the reason, not a traceback
        print(f"actprobe serve: {exc}", file=sys.stderr)
        sup.close()
        return 2
    print(f"actprobe serve: {cfg.workers} workers {', '.join(sup.ids)} behind router "
          f"{', '.join(sup.router_endpoints)}", flush=True)
    return sup.run()
