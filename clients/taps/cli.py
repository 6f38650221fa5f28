"""``actprobe tap openpi``: the flags mirror ``OpenpiTapConfig`` (see ``docs/taps.md``)."""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import logging
import signal
import sys

from ..protocol import DEFAULT_ENDPOINT

STOPPED = "actprobe tap openpi: stopped "  # then the final counters as JSON (read by `bench tap`)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("tap", help="monitor a policy server that knows nothing of ActProbe (a proxy in front of it)",
                              description="Taps: proxies in front of policy servers (docs/taps.md).")
    kinds = p.add_subparsers(dest="tap_kind", metavar="KIND")
    o = kinds.add_parser(
        "openpi", help="proxy for openpi websocket policy servers (WebsocketClientPolicy connects to it)",
        description="Forward an openpi client's websocket traffic to its policy server unchanged and send each "
                    "response's action chunk to the sidecar, off the response path.")
    o.add_argument("--upstream", help="the openpi policy server (default ws://127.0.0.1:8000)")
    o.add_argument("--listen", help="HOST:PORT the robot connects to (default 127.0.0.1:8001)")
    o.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"sidecar or router endpoint, repeatable (default: the --zenoh-config file's, else {DEFAULT_ENDPOINT})")
    o.add_argument("--zenoh-config", dest="zenoh_config", metavar="FILE", help="Zenoh config file for the tap's session")
    o.add_argument("--prefix", help="key prefix (default actprobe)")
    o.add_argument("--robot", help="robot name when the client's URL has no ?robot= (default: the peer address)")
    o.add_argument("--stride", type=int, help="actions executed per chunk: openpi's replan_steps (default 5)")
    o.add_argument("--task", help="task text when the observations carry no 'prompt'")
    o.add_argument("--episode-timeout", dest="episode_timeout", type=int, metavar="T",
                   help="episode budget in chunks, for models with the timeout input")
    o.add_argument("--idle-gap", dest="idle_gap", type=float, metavar="SECONDS",
                   help="a pause this long from a response to the next request starts a new episode (default 10; 0: never)")
    o.add_argument("--max-chunks", dest="max_chunks", type=int, metavar="N",
                   help="chunks an episode holds before it is ended and the next opens (default 10000; 0: no limit)")
    o.add_argument("--annotate", action="store_true", default=None,
                   help="add an 'actprobe' entry (p, p_max, alert, tau, step, fresh) to each response")
    o.add_argument("--annotate-budget-ms", dest="annotate_budget_ms", type=float, metavar="MS",
                   help="how long a response may wait for its own score with --annotate (default 2)")
    o.add_argument("--max-pending", dest="max_pending", type=int,
                   help="chunks queued for the sidecar before new ones are dropped (default 256)")
    o.add_argument("--head-timeout", dest="head_timeout", type=float, metavar="SECONDS",
                   help="how long a new connection may take to send its request head (default 2)")
    o.add_argument("--open-timeout", dest="open_timeout", type=float, metavar="SECONDS",
                   help="upstream handshake / health request timeout (default 10)")
    o.add_argument("--max-connections", dest="max_connections", type=int, metavar="N",
                   help="connections open at once, all peers together; past it the tap answers 503 (default 64)")
    o.add_argument("--max-connections-per-peer", dest="max_connections_per_peer", type=int, metavar="N",
                   help="connections open at once from one peer address; past it the tap answers 503 (default 8)")
    o.add_argument("-v", "--verbose", action="store_true", help="log connections and episodes")
    o.set_defaults(func=cmd_tap_openpi)
    p.set_defaults(func=lambda _args: (p.print_help(), 2)[1])


def cmd_tap_openpi(args: argparse.Namespace) -> int:
    from .openpi import OpenpiTap, OpenpiTapConfig, TapConfigError

    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    fields = {f.name for f in dataclasses.fields(OpenpiTapConfig)}
    given = {k: v for k, v in vars(args).items() if k in fields and v is not None}
    try:
        config = OpenpiTapConfig(**given)
    except TapConfigError as exc:
        print(f"actprobe tap openpi: {exc}", file=sys.stderr)
        return 2
    tap = OpenpiTap(config)

    def ready(t: OpenpiTap) -> None:
        robot = f"?robot=, else {config.robot}" if config.robot else "?robot=, else the peer address"
        print(f"actprobe tap openpi: {t.url} -> {config.upstream}; sidecar {', '.join(config.connect or [f'the endpoints of {config.zenoh_config}'])}; "
              f"robot {robot}; stride {config.stride}{'; annotate' if config.annotate else ''}", flush=True)

    async def run() -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, tap.stop)
        await tap.serve(ready)

    try:
        asyncio.run(run())
    except OSError as exc:  # the listen address is taken or not ours
        print(f"actprobe tap openpi: cannot listen on {config.listen}: {exc}", file=sys.stderr)
        return 2
    finally:
        tap.close()
    print(f"{STOPPED}{json.dumps(tap.stats(), sort_keys=True)}", file=sys.stderr, flush=True)
    return 0
