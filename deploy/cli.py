"""``actprobe secure init FLEET.toml --out DIR``: write a fleet's CA, certificates, passwords and
Zenoh configs (router with access control; robots, sidecars, operators as its clients)."""

from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("secure", help="a fleet's security files (TLS, authentication, access control)",
                              description="Write a fleet's security files: CA, certificates, passwords, Zenoh configs with access control.")
    sub = p.add_subparsers(dest="secure_command", metavar="COMMAND", required=True)
    q = sub.add_parser("init", help="write the CA, certificates, passwords and Zenoh configs of FLEET.toml",
                       description="Write a fleet's security files (see deploy/README.md and docs/security.md).")
    q.add_argument("fleet", metavar="FLEET.toml", help="robots, sidecars, operators and the router's address")
    q.add_argument("--out", required=True, metavar="DIR", help="folder to write (must be empty unless --force)")
    q.add_argument("--install-root", metavar="PATH", default=None,
                   help="where the folders will live on the machines, as the configs name them "
                        "(default: DIR itself, to try the fleet on this machine)")
    q.add_argument("--force", action="store_true", help="write into a folder that is not empty (a new CA)")
    q.set_defaults(func=cmd_init)


def cmd_init(args: argparse.Namespace) -> int:
    from .secure import Fleet, FleetError, init

    try:
        fleet = Fleet.from_toml(args.fleet)
        written = init(fleet, args.out, install_root=args.install_root, force=args.force)
    except FleetError as exc:
        print(f"actprobe secure init: {exc}", file=sys.stderr)
        return 2
    print(f"wrote the security files of {len(fleet.robots)} robots, {len(fleet.sidecars)} sidecars and "
          f"{len(fleet.operators)} operators to {args.out} (see {args.out}/README.txt):")
    for name, path in written.items():
        print(f"  {name}: {path}")
    return 0
