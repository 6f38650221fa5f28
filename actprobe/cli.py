"""The ``actprobe`` command. Each part of the product registers its own subcommands:

- ``actprobe.models.cli``: train, calibrate, eval, score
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
import importlib.metadata
import re
import sys

from .logs.errors import LogReadError  # (no dependency: importable on a thin-client install)

PARTS = ("actprobe.models.cli", "actprobe.bench.cli", "actprobe.sidecar.cli", "actprobe.logs.cli", "actprobe.logs.plot", "actprobe.clients.sim.cli",
         "actprobe.clients.taps.cli", "actprobe.deploy.cli")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="actprobe", description="ActProbe: runtime failure detection for robot policies from their action chunks. "
                                     "Each subcommand has its own --help.")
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
    except BrokenPipeError:  # `actprobe status | head -1`: the reader left; stop quietly, as Unix tools do
        _quiet_stdout()
        return 1
    except LogReadError as exc:  # a damaged or foreign log given to any command that reads logs
        print(f"actprobe {args.command}: {exc}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        extra = extra_providing(exc.name or "")
        if extra is None:
            raise
        print(f"actprobe {args.command} needs the {extra} extra (no module {exc.name!r} in this install): "
              f"pip install 'actprobe[{install_hint(extra)}]' (from a checkout of the repository: "
              f"pip install '.[{install_hint(extra)}]')", file=sys.stderr)
        return 2


def _quiet_stdout() -> None:
    """Point stdout at /dev/null, so the interpreter's last flush of what the gone reader did not
    take raises nothing more (the recipe of Python's ``signal`` documentation, "Note on SIGPIPE")."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # stdout is no file descriptor (redirected in process)
        pass


def extra_providing(module: str) -> str | None:
    """The optional extra (pyproject's ``[project.optional-dependencies]``, read from this
    install's metadata) whose requirement provides ``module``; None for anything else (a bug,
    or a module no extra provides)."""
    top = module.partition(".")[0].lower()
    try:
        requirements = importlib.metadata.requires("actprobe") or []
    except importlib.metadata.PackageNotFoundError:
        return None
    extras: dict[str, str] = {}
    for requirement in requirements:
        name = _REQUIREMENT_NAME.match(requirement)
        if name is None:
            continue
        module_name = name[0].lower().replace("-", "_").replace(".", "_")
        extra = _EXTRA_MARKER.search(requirement)
        if extra is None:
            extras[module_name] = ""  # a base requirement (numpy also has a pin in sim): not an extra's
        elif extra[1] not in ("all", "dev"):
            extras.setdefault(module_name, extra[1])
    return extras.get(top) or None


def install_hint(extra: str) -> str:
    """The extras to install for a command that needs ``extra``: serving the shipped default
    model needs its embedder as well, so the server extra comes with embed."""
    return "server,embed" if extra == "server" else extra


_REQUIREMENT_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*")
_EXTRA_MARKER = re.compile(r";.*\bextra\s*==\s*['\"]([\w-]+)['\"]")


if __name__ == "__main__":
    sys.exit(main())
