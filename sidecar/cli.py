"""``actprobe serve`` / ``actprobe status`` / ``actprobe watch``."""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
import time

from ..clients.protocol import DEFAULT_PREFIX
from ..clients.session import (EndpointError, ZenohConfigError, add_client_session_arguments, client_config_from_args,
                               zenoh_reason)
from . import config as config_mod


UNCONNECTED_WARNING_S = 3.0  # how long --connect endpoints may take before the operator is told


def _warn_if_unconnected(sidecar, endpoints: list[str]) -> None:
    """A mistyped router address was silent: Zenoh retries it in the background, and the line
    above had said "connected to". One warning if no peer or router is linked after a few
    seconds (the retries go on)."""

    def check() -> None:
        time.sleep(UNCONNECTED_WARNING_S)
        if sidecar.linked() is False:
            print(f"actprobe sidecar {sidecar.id}: warning: no peer or router reached at {', '.join(endpoints)} "
                  f"after {UNCONNECTED_WARNING_S:g} s (still retrying; is it running, is the address right?)",
                  file=sys.stderr, flush=True)

    threading.Thread(target=check, name="actprobe-connect-check", daemon=True).start()


def _stop_at_stdin_eof(sidecar) -> None:
    """A supervised replica (``serve --workers``) stops when its supervisor is gone: the
    supervisor holds this process's stdin open, and EOF on it means it exited, SIGKILL included.
    Orphaned replicas kept serving, and once the supervisor was started again its new replicas of
    the same ids made two of each."""

    def watch() -> None:
        try:  # the raw descriptor: a daemon thread blocked in sys.stdin's buffered read holds its
            while os.read(0, 4096):  # lock, and the interpreter's shutdown then aborts on it
                pass
        except OSError:
            pass
        print(f"actprobe sidecar {sidecar.id}: its supervisor is gone (EOF on stdin); stopping", file=sys.stderr,
              flush=True)
        sidecar.stop()

    threading.Thread(target=watch, name="actprobe-parent-watch", daemon=True).start()


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("serve", help="run the sidecar: score action chunks over Zenoh",
                              description="Run the ActProbe sidecar. Settings come from --config TOML and the flags (flags win).")
    config_mod.add_arguments(p)
    p.add_argument("-v", "--verbose", action="store_true", help="log every episode open/close")
    p.set_defaults(func=cmd_serve)

    for name, helptext, fn in (("status", "print the status of every reachable sidecar", cmd_status),
                               ("watch", "live terminal view of the fleet (robot, episode, step, p, max p, alert)", cmd_watch)):
        q = subparsers.add_parser(name, help=helptext)
        add_client_session_arguments(q)  # --connect, --zenoh-config (an operator's TLS and credentials)
        q.add_argument("--prefix", default=DEFAULT_PREFIX, help="the fleet's key prefix (default %(default)s)")
        q.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for replies (default %(default)s)")
        if name == "status":
            q.add_argument("--json", action="store_true", help="print the raw JSON documents")
        else:
            q.add_argument("--interval", type=float, default=1.0, help="seconds between refreshes (default %(default)s)")
            q.add_argument("--limit", type=int, default=40, help="rows to show")
            q.add_argument("--once", action="store_true", help="print one screen and exit")
        q.set_defaults(func=fn)


def cmd_serve(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("actprobe.sidecar").setLevel(logging.INFO if args.verbose else logging.WARNING)
    from .process import dump_stacks_on_signal, tune_serving_process
    from .server import Sidecar, SidecarError

    dump_stacks_on_signal()  # kill -USR1: every thread's stack to stderr (a hung sidecar, diagnosable)
    try:
        cfg = config_mod.from_args(args)
        if cfg.workers > 1:  # a supervisor of N replicas (sidecar/workers.py), serving nothing itself (so
            # not tuned: each replica is an `actprobe serve` of its own and tunes itself below)
            from .workers import serve_workers

            return serve_workers(cfg, sys.argv[sys.argv.index("serve") + 1:])
        sidecar = Sidecar(cfg)
        sidecar.start()
    except (config_mod.ConfigError, SidecarError) as exc:
        print(f"actprobe serve: {exc}", file=sys.stderr)
        return 2
    tune_serving_process()  # the GIL switch interval, the start-up heap frozen (sidecar/process.py)

    def _stop(signum, frame) -> None:
        sidecar.stop()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    from .launcher import EXIT_WITH_PARENT_ENV

    if os.environ.get(EXIT_WITH_PARENT_ENV) == "1":
        _stop_at_stdin_eof(sidecar)
    own = sorted(sidecar.probe.threshold(cfg.alpha, task) for task in sidecar.probe.tau_per_task)
    taus = f"tau {sidecar.tau:.4f} at alpha {cfg.alpha}" + (
        f"; {len(own)} task(s) calibrated on their own, tau {own[0]:.4f}" + (f"-{own[-1]:.4f}" if own[-1] != own[0] else "")
        if own else "")
    print(f"actprobe sidecar {sidecar.id}: model {cfg.model} ({taus}), "
          f"{sidecar.mode} {'listening on ' + ', '.join(sidecar.listen) if sidecar.listen else 'not listening'}"
          f"{', connecting to ' + ', '.join(cfg.connect) if cfg.connect else ''}", flush=True)
    if cfg.connect:
        _warn_if_unconnected(sidecar, cfg.connect)
    if sidecar.http_address is not None:  # --http: where the operator's browser and Prometheus go
        host, port = sidecar.http_address
        url = f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"
        access = ("" if cfg.http_token_file is None and sidecar.http_data_open else
                  " (the page asks for the --http-token-file token: open it with ?token=...)" if cfg.http_token_file else
                  " (the page and its data are not served on this address without --http-token-file)")
        print(f"actprobe sidecar {sidecar.id}: fleet page {url}/{access}, metrics {url}/metrics, health "
              f"{url}/healthz {url}/readyz", flush=True)
    try:
        sidecar.serve_forever()
    finally:
        sidecar.close()
    if sidecar.exit_reason is not None:  # it stopped by itself (a replica of its id took over)
        print(f"actprobe serve: {sidecar.exit_reason}", file=sys.stderr)
        return 1
    return 0


def _session(args):
    """A Zenoh session for an operator's command, or None (after one line on stderr saying why)
    when none can be opened (nothing listens at the endpoint: a sidecar down, a wrong --connect)."""
    import zenoh

    try:
        return zenoh.open(client_config_from_args(args))
    except (EndpointError, ZenohConfigError) as exc:  # a mistyped --connect: say so, not "is one running there?"
        print(f"actprobe {args.command}: {exc}", file=sys.stderr)
        return None
    except zenoh.ZError as exc:
        print(f"actprobe {args.command}: cannot reach a sidecar or router ({zenoh_reason(exc)}); is one running there? "
              f"(--connect ENDPOINT)", file=sys.stderr)
        return None


def cmd_status(args: argparse.Namespace) -> int:
    from .status import fetch_status, format_status

    session = _session(args)
    if session is None:
        return 1
    try:
        docs = fetch_status(session, args.prefix, timeout=args.timeout)
    finally:
        session.close()
    if not docs:
        print("no sidecar answered", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(docs if len(docs) > 1 else docs[0], indent=2))
    else:
        print("\n".join(format_status(d) for d in docs))
    return 0


def cmd_watch(args: argparse.Namespace) -> int:
    from .status import watch

    session = _session(args)
    if session is None:
        return 1
    try:
        watch(session, args.prefix, interval=args.interval, limit=args.limit, once=args.once)
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
    return 0
