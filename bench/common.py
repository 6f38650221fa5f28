"""What every speed benchmark shares: the figure record and its printing, the common flags, the
model served, process counters from /proc, the chunk message and the probe session.

The model served is the shipped default model unless ``--model`` says otherwise (``--model
synthetic``: a tiny probe trained in a few seconds; ``--model PATH``), so the figures are those of
what users run; ``model_label`` names it in each figure's params.

A figure is ``{"name", "value", "unit", "reference", "ratio", "params"}``. ``reference`` is always
measured in the same run (the machine may be busy: only figures taken side by side mean
anything); a figure with no same-run reference has ``reference`` and ``ratio`` NaN. A design
target is not a reference: it goes in ``params["target"]`` (text) and ``params["target_value"]``
(same unit as ``value``), and is printed as such.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import tempfile
import time
from typing import TYPE_CHECKING, Iterable

import numpy as np

from ..clients.protocol import DEFAULT_PREFIX
from ..models.default_model import default_model_dir
from ..models.outputs import write_json

if TYPE_CHECKING:
    import zenoh

PREFIX = DEFAULT_PREFIX
SYNTHETIC = "synthetic"  # --model synthetic: the tiny probe of bench/synthetic.py, trained per run
# Keys of the bare-Zenoh references hosted by the benchmark server (bench/server.py), outside
# the protocol's key space so the sidecar never sees them.
ECHO_PING, ECHO_PONG = "bench/echo/ping", "bench/echo/pong"
SINK, SINK_DONE, SINK_COUNT = "bench/sink/data", "bench/sink/done", "bench/sink/count"


class BenchmarkError(RuntimeError):
    """A benchmark run that cannot be reported (lost chunks, missing data): the reason."""


# ---- figures --------------------------------------------------------------------------------------

def percentiles(values: Iterable[float], qs: Iterable[float] = (50, 99)) -> dict:
    """``{"p50": ..., "p99": ..., "max": ...}`` of ``values`` (NaN when there are none)."""
    v = np.asarray(values, np.float64)
    if not len(v):
        return {f"p{q}": float("nan") for q in qs} | {"max": float("nan")}
    return {f"p{q}": float(np.percentile(v, q)) for q in qs} | {"max": float(v.max())}


def figure(name: str, value: float, unit: str, reference: float, params: dict) -> dict:
    """One figure against its same-run reference (NaN: none measured)."""
    ratio = float(value) / float(reference) if reference and not math.isnan(reference) else float("nan")
    return {"name": name, "value": float(value), "unit": unit, "reference": float(reference), "ratio": ratio,
            "params": params}


def print_figures(figs: list[dict]) -> None:
    print(f"{'figure':<34} {'value':>12} {'reference':>12} {'ratio':>8}  unit")
    for f in figs:
        target = f["params"].get("target_value")
        none = "no same-run reference; " if math.isnan(f["reference"]) else ""
        note = f"  ({none}target {target:g} {f['unit']})" if target is not None else ""
        print(f"{f['name']:<34} {f['value']:>12.4g} {f['reference']:>12.4g} {f['ratio']:>8.3g}  {f['unit']}{note}")


def write_figures(figs: list[dict], path: str | None) -> None:
    """The figures as JSON at ``path`` (``--json``; None: nowhere)."""
    if path:
        print(f"wrote {write_json(figs, path)}")


# ---- flags and the model served -------------------------------------------------------------------

def _bounded(kind: type, low: float, inclusive: bool):
    """An argparse type: ``kind`` at least (or above) ``low``. A benchmark given 0 chunks printed
    NaN figures, and 0 episodes a traceback."""
    word = "at least" if inclusive else "above"

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not (value >= low if inclusive else value > low) or value != value:  # NaN fails both
            raise argparse.ArgumentTypeError(f"must be {word} {low:g}, got {text}")
        return value

    parse.__name__ = kind.__name__  # what argparse names in "invalid int value"
    return parse


positive_int = _bounded(int, 1, True)
non_negative_int = _bounded(int, 0, True)
positive_float = _bounded(float, 0, False)
non_negative_float = _bounded(float, 0, True)


def add_common_args(ap: argparse.ArgumentParser) -> None:
    """Flags every speed benchmark takes: the chunk shape, the model served, the JSON output."""
    ap.add_argument("--horizon", type=positive_int, default=16, help="chunk length H")
    ap.add_argument("--dim", type=positive_int, default=7, help="action dimension D")
    ap.add_argument("--model", metavar="PATH|synthetic",
                    help="model artifact folder to serve (default: the shipped default model, what `actprobe serve` "
                         f"serves: {default_model_dir()}); '{SYNTHETIC}': a tiny synthetic probe trained here in a few "
                         "seconds (an 8-wide table embedder instead of the sentence model: faster to start, not what "
                         "users run; what the smoke tests serve)")
    ap.add_argument("--json", help="write the figures here as JSON")
    ap.add_argument("--no-compiled", dest="compiled", action="store_false",
                    help="the sidecar scores through the Python path, not the compiled round, and the benchmark's "
                         "in-process thin client (latency, isolation) codes chunks and replies in Python, not the "
                         "compiled codec (an A/B of the two)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar (there is none when stderr is not a terminal)")
    ap.add_argument("--zenoh-config", dest="zenoh_config", metavar="JSON5",
                    help="a Zenoh config file every session of the benchmark starts from (its sidecars', the load's, "
                         "the clients': e.g. transport or authentication settings), its subprocesses included; the "
                         "benchmark's own loopback endpoints and modes are set on top")


def model_to_serve(args: argparse.Namespace, tmp: list) -> str:
    """The model folder a benchmark serves: by default the shipped default model (what users run,
    sentence embedder included); ``--model synthetic`` trains a tiny synthetic probe now in a
    temporary folder (appended to ``tmp`` for the caller to clean up); ``--model PATH`` is PATH."""
    if args.model == SYNTHETIC:
        from .synthetic import train_tiny_model

        d = tempfile.TemporaryDirectory()
        tmp.append(d)
        return str(train_tiny_model(f"{d.name}/tiny"))
    # the sidecar subprocess needs the server extra (and the default model its sentence embedder):
    # missing, it is one line from `actprobe` here, not a traceback in a subprocess's stderr
    require_modules("torch", *(() if args.model else ("sentence_transformers",)))
    return str(args.model) if args.model else str(default_model_dir())


def require_modules(*names: str) -> None:
    """ModuleNotFoundError for the first of ``names`` this install lacks (found without importing
    it: ``actprobe`` turns the error into the one line naming the extra to install)."""
    for name in names:
        if importlib.util.find_spec(name) is None:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)


def server_flags(args: argparse.Namespace) -> list[str]:
    """The benchmark server's flags that the common flags set (``--no-compiled``)."""
    return [] if getattr(args, "compiled", True) else ["--no-compiled"]


def model_label(args: argparse.Namespace) -> str:
    """Which model a run served, for the figures' params: the default, the synthetic probe or a path."""
    if args.model == SYNTHETIC:
        return "tiny synthetic"
    return str(args.model) if args.model else f"default ({default_model_dir()})"


# ---- process counters -----------------------------------------------------------------------------

def cpu_seconds(pid: int) -> float:
    """user + system CPU seconds of a process so far."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_bytes(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise BenchmarkError(f"no VmRSS for pid {pid}")


# ---- Zenoh ----------------------------------------------------------------------------------------

def chunk_payload(chunk: np.ndarray, step: int, task: str | None = "pick up the red block") -> bytes:
    """A v1 chunk message as the thin client sends it."""
    from ..clients import protocol as proto
    from ..clients.msgpack_numpy import packb

    return packb(proto.chunk_message(step, chunk, 8, time.time_ns(), task=task or None))


def peer_session(endpoint: str) -> zenoh.Session:
    """A peer session connected to ``endpoint`` (multicast scouting off, no listener)."""
    import zenoh

    from ..clients.session import zenoh_config

    return zenoh.open(zenoh_config("peer", (), [endpoint], False, None))


def sidecar_status(endpoint: str, sidecar_id: str | None = None) -> dict:
    """The status document of the sidecar at ``endpoint`` (of ``sidecar_id`` if given; {} if none
    answered in 3 s)."""
    from ..sidecar.status import fetch_status

    s = peer_session(endpoint)
    try:
        docs = [d for d in fetch_status(s, PREFIX, timeout=3.0) if sidecar_id in (None, d.get("id"))]
    finally:
        s.close()
    return docs[0] if docs else {}
