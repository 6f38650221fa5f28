"""The ``actprobe`` command. Each part of the product registers its own subcommands:

- ``actprobe.models.cli``: train, calibrate, eval
- ``actprobe.bench.cli``: bench paper / bench DATA_DIR (handled by models), bench latency|throughput|memory|offline
- ``actprobe.sidecar.cli``: serve, status, watch
- ``actprobe.logs.cli``: logs ls / logs recover
- ``actprobe.logs.plot``: plot (an episode's logged p over steps, as a PNG)
- ``actprobe.clients.sim.cli``: sim run / sim collect / sim train-policy
- ``actprobe.clients.taps.cli``: tap openpi
- ``actprobe.deploy.cli``: secure init

Parts are imported only when present and only their registration runs at start-up, so
``actprobe --help`` stays fast and a thin-client install without torch still works.
"""

from __future__ import annotations

import argparse
import importlib
import sys

PARTS = ("actprobe.models.cli", "actprobe.bench.cli", "actprobe.sidecar.cli", "actprobe.logs.cli", "actprobe.logs.plot", "actprobe.clients.sim.cli",
         "actprobe.clients.taps.cli", "actprobe.deploy.cli")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="actprobe", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in PARTS:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name and name.startswith(exc.name):
                continue  # that part is not in this install
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
