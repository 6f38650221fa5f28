"""``python -m actprobe.sidecar.router --listen ENDPOINT``: a plain Zenoh router (a Python session
in router mode) for machines without a zenohd binary, joining sidecars and robots that connect
to it. It routes only, and reads no message over ``--max-message-bytes`` (Zenoh's own limit is
1 GiB a message); it runs until SIGTERM/SIGINT. The failover and router-fault tests kill and
restart it; ``actprobe serve --workers N`` opens the same kind of session in its own process.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from ..clients.protocol import DEFAULT_ENDPOINT, max_message_bytes
from ..clients.session import set_max_message_size, zenoh_config, zenoh_reason


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m actprobe.sidecar.router")
    ap.add_argument("--listen", action="append", metavar="ENDPOINT", help=f"endpoint to listen on (default {DEFAULT_ENDPOINT})")
    ap.add_argument("--connect", action="append", metavar="ENDPOINT", help="another router to join (repeatable)")
    ap.add_argument("--zenoh-config", dest="zenoh_config", metavar="JSON5", help="a Zenoh config file, used as written")
    ap.add_argument("--max-message-bytes", type=int, default=max_message_bytes(), metavar="N",
                    help="drop messages over N bytes unread (default %(default)s: what a sidecar at the default "
                         "max_payload reads; a --zenoh-config file that sets transport/link/rx/max_message_size wins)")
    a = ap.parse_args(argv)
    import zenoh

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        conf = zenoh_config("router", a.listen, a.connect, None, a.zenoh_config, default_listen=[DEFAULT_ENDPOINT])
        session = zenoh.open(set_max_message_size(conf, a.max_message_bytes))
    except (ValueError, zenoh.ZError) as exc:  # EndpointError, ZenohConfigError: named; a port in use
        print(f"zenoh router: cannot open the session: {zenoh_reason(exc)}", file=sys.stderr)
        return 2
    print(f"zenoh router listening on {', '.join(a.listen or [DEFAULT_ENDPOINT])}", flush=True)
    try:
        stop.wait()
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
