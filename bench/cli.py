"""``actprobe bench ...``: the one registration of the bench command group.

``bench latency | throughput | memory | offline | tap | failover | isolation`` are the speed
benchmarks of this package (one module each); ``bench paper DATA`` and ``bench DATA_DIR`` are the detection benchmarks, handled
by ``actprobe.models.cli.cmd_bench``. Registering imports nothing beyond the standard library,
so ``actprobe --help`` stays fast and works on a thin install.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

SPEED_BENCHMARKS = {name: f"actprobe.bench.{name}" for name in ("latency", "throughput", "memory", "offline", "tap", "failover", "isolation")}
# one line each for `actprobe bench --help` (each benchmark's own --help has its flags)
TARGETS = {
    "paper DATA_DIR": "the detection benchmark on the π0+LIBERO reference data (the paper's table)",
    "DATA_DIR": "the detection benchmark on any dataset folder",
    "latency": "one robot's round trip against a bare Zenoh echo",
    "throughput": "saturation and open loop against a Python echo server (--replicas N: 1 vs N replicas)",
    "memory": "the sidecar's resident memory holding many open episodes",
    "offline": "scoring a large MCAP log against the log reader alone",
    "tap": "what `actprobe tap openpi` adds to a robot's infer()",
    "failover": "a fleet load across 2 replicas, one SIGKILLed mid-run",
    "isolation": "a calm robot's latency alone and while another robot floods the sidecar",
}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks: " + " | ".join(TARGETS), add_help=False)
    p.add_argument("-h", "--help", action="store_true", dest="bench_help", help="list the benchmarks")
    p.add_argument("target", nargs="?", help="paper, a dataset folder, or a speed benchmark name")
    p.add_argument("rest", nargs=argparse.REMAINDER)
    p.set_defaults(func=cmd_bench)


def overview() -> str:
    width = max(map(len, TARGETS))
    return "usage: actprobe bench TARGET [flags]   (actprobe bench TARGET --help: its flags)\n\n" + "\n".join(
        f"  {name:<{width}}  {what}" for name, what in TARGETS.items())


def cmd_bench(args: argparse.Namespace) -> int:
    if args.bench_help or args.target is None:
        print(overview(), file=sys.stdout if args.bench_help else sys.stderr)
        return 0 if args.bench_help else 2
    if args.target in SPEED_BENCHMARKS:
        return main([args.target, *args.rest])
    from ..models.cli import cmd_bench as detection_benchmark

    return detection_benchmark(args)


def main(argv: list[str] | None = None) -> int:
    """Run one speed benchmark: ``NAME [flags]``; prints the figures, writes ``--json OUT``.
    Exit code 1 if a throughput run left a chunk unanswered or answered with an error."""
    from .common import print_figures, write_figures

    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv:
        print(overview(), file=sys.stderr)
        return 2
    name, rest = argv[0], argv[1:]
    if name not in SPEED_BENCHMARKS:
        print(f"unknown benchmark {name!r}; expected one of {', '.join(SPEED_BENCHMARKS)}", file=sys.stderr)
        return 2
    out = rest[rest.index("--json") + 1] if "--json" in rest else None
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--zenoh-config")
    config_file = pre.parse_known_args(rest)[0].zenoh_config
    if config_file:  # every session of this process and of its subprocesses starts from it
        from ..clients.session import CONFIG_ENV

        os.environ[CONFIG_ENV] = os.path.abspath(config_file)
    module = SPEED_BENCHMARKS[name]
    if name == "throughput" and any(x.split("=", 1)[0] == "--replicas" for x in rest):
        module = "actprobe.bench.replicas"  # 1 vs N replicas in the same run (bench/replicas.py)
    figs = importlib.import_module(module).run(rest)
    print_figures(figs)
    write_figures(figs, out)
    bad = [f for f in figs if f["name"].startswith("throughput") and (f["params"].get("unanswered") or f["params"].get("errors"))]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
