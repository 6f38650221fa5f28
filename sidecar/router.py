"""``python -m actprobe.sidecar.router --listen ENDPOINT``: a plain Zenoh router (a Python session
in router mode) for machines without a zenohd binary, joining sidecars and robots that connect
to it. It routes only; it runs until SIGTERM/SIGINT. The failover and router-fault tests kill and
restart it; ``actprobe serve --workers N`` opens the same kind of session in its own process.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from ..clients.protocol import DEFAULT_ENDPOINT
from ..clients.session import zenoh_config


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m actprobe.sidecar.router")
    ap.add_argument("--listen", action="append", metavar="ENDPOINT", help=f"endpoint to listen on (default {DEFAULT_ENDPOINT})")
    ap.add_argument("--connect", action="append", metavar="ENDPOINT", help="another router to join (repeatable)")
    ap.add_argument("--zenoh-config", dest="zenoh_config", metavar="JSON5", help="a Zenoh config file, used as written")
    a = ap.parse_args(argv)
    import zenoh

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    session = zenoh.open(zenoh_config("router", a.listen, a.connect, None, a.zenoh_config,
                                      default_listen=[DEFAULT_ENDPOINT]))
    print(f"zenoh router listening on {', '.join(a.listen or [DEFAULT_ENDPOINT])}", flush=True)
    try:
        stop.wait()
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
