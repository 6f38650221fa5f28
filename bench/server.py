"""The benchmarks' server process: a sidecar plus the bare-Zenoh references in its own session.

``python -m actprobe.bench.server --model M --listen EP --id ID [--log-dir D] [--max-episodes N]``
runs a ``Sidecar`` (as ``actprobe serve`` does, with a long idle timeout) and, in the same Zenoh
session, the references the benchmarks compare it with:

- an echo: ``bench/echo/ping`` is put back to ``bench/echo/pong`` from the subscriber callback
  (what the sidecar's reply path cannot beat);
- a sink: ``bench/sink/data`` samples are counted; ``bench/sink/done`` answers the count and the
  seconds between the first and last on ``bench/sink/count``.

``BenchServer`` starts it through the sidecar launcher (ready = its status answers) and, when
``ACTPROBE_BENCH_PYSPY=FILE`` is set, records it with py-spy.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from ..sidecar.launcher import SidecarProcess
from .common import ECHO_PING, ECHO_PONG, SINK, SINK_COUNT, SINK_DONE

SERVER_COMMAND = (sys.executable, "-m", "actprobe.bench.server")


class BenchServer:
    """The server process on a free loopback endpoint, ready when constructed; ``close()`` stops
    it (SIGTERM, then SIGKILL)."""

    def __init__(self, model: str, *extra: str, log_dir: str | None = None) -> None:
        self.process = SidecarProcess(model, log_dir=log_dir, extra=extra, command=SERVER_COMMAND).start()
        self.endpoint = self.process.endpoint
        self.spy = None
        spy = os.environ.get("ACTPROBE_BENCH_PYSPY")  # profile the sidecar: py-spy collapsed stacks to this file
        if spy:
            self.spy = subprocess.Popen([str(Path(sys.executable).with_name("py-spy")), "record", "--format", "raw",
                                         "--threads", "--rate", "200", "--nonblocking", "-o", spy, "--pid", str(self.pid)],
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    @property
    def pid(self) -> int:
        return self.process.pid

    def close(self) -> None:
        if self.spy is not None:
            self.spy.send_signal(signal.SIGINT)
            self.spy.wait(30)
        self.process.stop()
        self.process.cleanup()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m actprobe.bench.server")
    ap.add_argument("--model", required=True)
    ap.add_argument("--listen", required=True)
    ap.add_argument("--id", dest="sidecar_id")
    ap.add_argument("--max-episodes", type=int, default=100_000)
    ap.add_argument("--log-dir")
    ap.add_argument("--no-compiled", dest="compiled", action="store_false",
                    help="serve through the Python path (ServeConfig.compiled = False)")
    a = ap.parse_args(argv)
    import zenoh

    from ..sidecar.config import ServeConfig
    from ..sidecar.process import tune_serving_process
    from ..sidecar.server import Sidecar

    cfg = ServeConfig(model=a.model, listen=[a.listen], sidecar_id=a.sidecar_id, idle_timeout=3600.0,
                      max_episodes=a.max_episodes, log_dir=a.log_dir, compiled=a.compiled)
    sc = Sidecar(cfg).start()
    s = sc._session  # the references share the sidecar's session: same process, same path
    block = zenoh.CongestionControl.DROP  # as the sidecar's replies (sidecar/server.py)
    enc = zenoh.Encoding("application/msgpack")
    pong = zenoh.KeyExpr(ECHO_PONG)
    put = s.put

    def on_ping(sample) -> None:
        put(pong, sample.payload.to_bytes(), encoding=enc, congestion_control=block)

    sink = {"n": 0, "first": 0, "last": 0}
    perf = time.perf_counter_ns

    def on_sink(sample) -> None:
        sample.payload.to_bytes()
        t = perf()
        if sink["n"] == 0:
            sink["first"] = t
        sink["n"] += 1
        sink["last"] = t

    def on_done(sample) -> None:
        n, dt = sink["n"], (sink["last"] - sink["first"]) / 1e9
        sink.update(n=0, first=0, last=0)
        put(SINK_COUNT, json.dumps({"n": n, "seconds": dt}).encode())

    decls = [s.declare_subscriber(ECHO_PING, on_ping), s.declare_subscriber(SINK, on_sink),
             s.declare_subscriber(SINK_DONE, on_done)]
    tune_serving_process()  # as `actprobe serve` does
    signal.signal(signal.SIGTERM, lambda *_: sc.stop())
    signal.signal(signal.SIGINT, lambda *_: sc.stop())
    try:
        sc.serve_forever()
    finally:
        for d in decls:
            d.undeclare()
        sc.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
