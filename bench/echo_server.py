"""The bare Python echo server: the reference of ``bench throughput``'s saturation figure.

``python -m actprobe.bench.echo_server --listen EP [--id ID] [--prefix P]``

The ceiling of a Python server of protocol v1 on this machine, not a model's: the least a
Python process can do per chunk and still answer it the way the sidecar does, so that the
sidecar's saturation reads as a fraction of what any Python server here could reach (issue 14's
goal: >= 50 %). The same load process (``bench/load.py --mode closed``) drives it with the same
payloads. Per message, and nothing else (no model, no episode table, no features, no log):

- chunks and ends arrive on one subscription to ``protocol.chunk_and_end_key(prefix)`` with a
  FIFO channel that the main thread reads itself (what the sidecar's serving loop does when it
  serves every shard: no Python callback per message);
- a chunk: its message decoded (plain ``msgpack.unpackb``), and a fixed ``ok`` score
  (``protocol.score_message``, p = ``P``) put on the episode's ``score`` key (the chunk key with
  its last part replaced) with the sidecar's encoding and congestion control;
- an end: decoded and counted, unanswered (the sidecar answers an end only with an error).

Enough of the rest for the benchmarks' and clients' side to see "a sidecar": a status queryable
on ``protocol.status_key(prefix, id)`` (JSON: its counters; the sidecar launcher's readiness
check waits for it, and the benchmark reads the counters to check every chunk was answered) and
the sidecar liveliness token (``ProbeClient.wait_for_sidecar``). No flush queryable, no resync,
no error replies: a message it cannot decode is counted in ``errors_total`` and not answered.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from typing import TYPE_CHECKING

from ..clients import protocol as proto

if TYPE_CHECKING:
    import zenoh

P = 0.5  # the fixed score of every reply
TAU = 1.0  # above any p: the echo never alerts
MODEL = {"name": "echo", "version": "0"}
COMMAND = (sys.executable, "-m", "actprobe.bench.echo_server")


class Counters:
    """What the echo has seen (written by the serving thread only; read by the status callback)."""

    def __init__(self) -> None:
        self.chunks = self.replies = self.ends = self.errors = 0
        self.t0 = time.monotonic()

    def document(self, sidecar_id: str) -> dict:
        return {"id": sidecar_id, "role": "echo", "model": MODEL, "tau": TAU, "chunks": self.chunks,
                "replies": self.replies, "ends": self.ends, "errors_total": self.errors,
                "uptime_s": time.monotonic() - self.t0}


def serve(session: zenoh.Session, prefix: str, sidecar_id: str, stop: threading.Event, counters: Counters) -> None:
    """The serving loop: block on the FIFO, then answer every chunk already there, until ``stop``
    is set (then a session-local put on the subscription's key wakes the loop).

    As lean as Python gets, so that it is a ceiling: the reply key is the chunk key with its last
    part replaced (the sidecar validates the key; the echo trusts it), the message is decoded
    with plain ``msgpack.unpackb`` (the actions stay the encoded map: no array is built), the
    reply is packed by one reused ``msgpack.Packer``. Like the sidecar's serving loop, it drains
    what the FIFO holds before blocking again."""
    import msgpack
    import zenoh

    fifo = session.declare_subscriber(proto.chunk_and_end_key(prefix), zenoh.handlers.FifoChannel(1 << 13))
    recv, try_recv = fifo.recv, fifo.try_recv
    put = session.put
    enc, block = zenoh.Encoding(proto.ENCODING), zenoh.CongestionControl.DROP  # as the sidecar's replies (sidecar/server.py)
    unpack, pack, score = msgpack.unpackb, msgpack.Packer(use_bin_type=True).pack, proto.score_message
    c = counters
    try:
        while not stop.is_set():
            try:
                sample = recv()
            except Exception:  # the subscriber was undeclared
                break
            while sample is not None:
                if stop.is_set():  # the wake-up of main()
                    return
                key = str(sample.key_expr)
                try:
                    msg = unpack(sample.payload.to_bytes(), raw=False)
                    if key.endswith("/end"):
                        c.ends += 1
                    elif key.endswith("/chunk"):
                        c.chunks += 1
                        _, robot, episode, _kind = key.rsplit("/", 3)
                        put(key[:-5] + "score", pack(score(robot, episode, msg["step"], P, P, False, TAU, MODEL,
                                                           msg.get("t_ns"), sidecar_id)),
                            encoding=enc, congestion_control=block)
                        c.replies += 1
                except (ValueError, msgpack.UnpackException, KeyError, TypeError):
                    c.errors += 1
                sample = try_recv()
    finally:
        fifo.undeclare()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m actprobe.bench.echo_server")
    ap.add_argument("--listen", required=True, help="the endpoint to listen on (e.g. tcp/127.0.0.1:7447)")
    ap.add_argument("--id", dest="sidecar_id", default="echo", help="the id its status and liveliness token carry")
    ap.add_argument("--prefix", default=proto.DEFAULT_PREFIX)
    a = ap.parse_args(argv)
    import zenoh

    from ..clients.session import set_drop_wait, zenoh_config
    from ..sidecar.config import ServeConfig
    from ..sidecar.process import tune_serving_process

    # the sidecar's reply wait (ServeConfig.reply_wait), so the reference replies as it does
    session = zenoh.open(set_drop_wait(zenoh_config("peer", [a.listen], (), False, None), ServeConfig.reply_wait))
    tune_serving_process()  # as `actprobe serve` and the benchmarks' server do, before it looks ready
    counters, stop = Counters(), threading.Event()
    json_enc = zenoh.Encoding(proto.STATUS_ENCODING)
    status_key = proto.status_key(a.prefix, a.sidecar_id)

    def on_status(query) -> None:
        query.reply(status_key, json.dumps(counters.document(a.sidecar_id)), encoding=json_enc)

    decls = [session.declare_queryable(status_key, on_status),
             session.liveliness().declare_token(proto.sidecar_token_key(a.prefix, a.sidecar_id))]
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    # the serving loop blocks in Zenoh's recv, where the main thread would not see a signal
    server = threading.Thread(target=serve, args=(session, a.prefix, a.sidecar_id, stop, counters), name="echo-serve")
    server.start()
    try:
        while not stop.wait(0.5) and server.is_alive():
            pass
    finally:
        stop.set()
        # a session-local end on the subscription's key unblocks the loop's recv
        session.put(proto.episode_key(a.prefix, "echo-stop", "x", "end"), b"",
                    allowed_destination=zenoh.Locality.SESSION_LOCAL)
        server.join(10)
        for d in decls:
            d.undeclare()
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
