"""A tap's ``ChunkReporter`` in a process of its own, and the proxy's end of the pipe to it.

Why a process: a reporter thread in the proxy's process shares its GIL. On a busy machine the OS
preempts that thread while it holds the GIL (decoding a chunk, encoding it, Zenoh's reply
callbacks), and the proxy's event loop stalls behind it: measured back to back on 2 busy cores,
the tap added 0.5 ms p50 with no reporting at all and 0.9 to 1.7 ms with a reporter thread. In
its own process the reporter (and the Zenoh session) can only compete for a CPU, never for the
proxy's interpreter; the proxy's share per request is to pick the three values out of the frames
(``frames.top_level_fields``) and write one small message into a pipe, never waiting on it.

Pipe protocol: each message is a little-endian u32 length and a msgpack map. Proxy -> reporter
(stdin): ``open {stream, robot, meta}``, ``turn {stream, seq, at, asked, prompt, end,
actions, stride}`` (``actions`` still the openpi ndarray map, decoded in the reporter by the
project's array codec; ``at``, the response's arrival, and ``asked``, the request's, are
``time.monotonic()``, one clock for every process on the machine),
``close_stream {stream}``, ``close``; a ``turn`` carries ``gap: true`` when turns of its stream
were dropped since the last one sent (the reporter ends that stream's episode as ``aborted``
first, as for its own queue's drops). Reporter -> proxy (stdout): ``status {stats, sidecars}``
(every ``status_every`` seconds and at exit), and with ``annotate``: ``episode {stream}`` when a
stream's episode opens, ``score {stream, seq, score}`` once per turn (``score`` None when the
chunk will not be scored).

The reporter is started with ``python -m actprobe.clients.taps.reporter_process CONFIG_JSON``
(``ReporterConfig``). If it dies the proxy logs it, counts ``reporter_restarts``, starts a new one
after a back-off and opens the live streams in it again (their episodes start anew); turns in the
meantime are dropped (``dropped``), as are turns when the pipe holds more than ``max_buffer``
bytes (the reporter is stopped or stuck); a stream's ``open`` and ``close_stream`` always go
(without them the reporter would never report the connection, or never end its episode). A turn
the pipe cannot carry (a value the proxy did not read, ``frames.TooBig``; over ``MAX_MESSAGE``;
nested deeper than msgpack packs) is dropped too and counted ``unsendable``. The policy's traffic never waits for any of it.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import os
import queue
import signal
import struct
import sys
import threading
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import msgpack

from ..client import ProbeClient
from ..msgpack_numpy import decode_array
from ..protocol import DEFAULT_ENDPOINT, DEFAULT_PREFIX, short
from .frames import TooBig
from .reporter import ChunkReporter, EpisodeRules, Turn, turn_from_values

log = logging.getLogger("actprobe.tap")

_LEN = struct.Struct("<I")
MAX_MESSAGE = 16 << 20


@dataclass
class ReporterConfig:
    """What the reporter process needs (passed as JSON on its command line)."""

    connect: list[str] | None = field(default_factory=lambda: [DEFAULT_ENDPOINT])  # None: the zenoh_config file's
    prefix: str = DEFAULT_PREFIX
    zenoh_config: str | None = None
    rules: dict = field(default_factory=dict)  # EpisodeRules fields
    max_pending: int = 256
    annotate: bool = False
    status_every: float = 0.2
    nice: int = 10  # added to the reporter's niceness (0: as the proxy)


def _frame(msg: dict) -> bytes:
    """One pipe message; ``ValueError`` if it cannot be one (the reader refuses a message over
    ``MAX_MESSAGE``; msgpack unpacks 1,024 nested lists but packs at most 1,023)."""
    try:
        body = msgpack.packb(msg, use_bin_type=True)
    except (ValueError, TypeError, OverflowError) as exc:
        raise ValueError(f"cannot be packed: {exc}") from None
    if len(body) > MAX_MESSAGE:
        raise ValueError(f"{len(body)} bytes, over the pipe's {MAX_MESSAGE}")
    return _LEN.pack(len(body)) + body


def _turn_frame(msg: dict) -> bytes:
    """A ``turn`` message; ``ValueError`` if the pipe cannot carry it: a value the proxy did not
    read (``TooBig``), or what ``_frame`` refuses."""
    big = [f"{name} of {value.size} bytes" for name, value in msg.items() if isinstance(value, TooBig)]
    if big:
        raise ValueError(f"{', '.join(big)}: not read")
    return _frame(msg)


def piped_score(score: Any) -> dict | None:
    """The part of a ``Score`` that crosses the pipe (and goes into an annotation)."""
    if score is None:
        return None
    return {"p": score.p, "p_max": score.p_max, "alert": score.alert, "tau": score.tau, "step": score.step}


# ---- the reporter process ----------------------------------------------------------------------

def _read_messages(stream) -> Any:
    while True:
        head = stream.read(_LEN.size)
        if len(head) < _LEN.size:
            return
        (n,) = _LEN.unpack(head)
        if n > MAX_MESSAGE:
            raise ValueError(f"pipe message of {n} bytes")
        body = stream.read(n)
        if len(body) < n:
            return
        yield msgpack.unpackb(body, raw=False, strict_map_key=False)


def turn_from_fields(msg: dict) -> Turn:
    """The ``Turn`` of a pipe ``turn`` message (or of ``openpi.openpi_fields``); arrays through the project's validated codec."""
    actions = msg.get("actions")
    if isinstance(actions, dict):
        actions = decode_array(actions)
    turn = turn_from_values(msg.get("prompt"), msg.get("end"), actions)
    stride, asked = msg.get("stride"), msg.get("asked")
    if type(stride) is int and stride >= 1:
        turn = dataclasses.replace(turn, stride=stride)
    return dataclasses.replace(turn, asked=asked) if type(asked) is float else turn


def child_main(argv: list[str]) -> int:
    """The reporter process: read the proxy's messages until ``close`` or end of input."""
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    # The tap ends this process (``close``, or its stdin closing when the tap dies): a SIGTERM or
    # Ctrl-C sent to the tap's process group (systemd's stop, a terminal) had killed it before the
    # tap could end the open episodes, which the sidecar then closed as aborted.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    config = ReporterConfig(**json.loads(argv[0]))
    if config.nice:
        os.nice(config.nice)  # on a busy machine the policy's traffic goes first, monitoring after
    out = sys.stdout.buffer
    outbox: queue.SimpleQueue = queue.SimpleQueue()  # callbacks hand messages here, never block

    def writer() -> None:
        while True:
            msg = outbox.get()
            if msg is None:
                return
            try:
                out.write(_frame(msg))
                out.flush()
            except (BrokenPipeError, OSError):
                return

    def on_alert(alert: Any) -> None:
        log.warning("ALERT robot %s episode %s step %d: p_max %.3f >= tau %.3f (task %s)", alert.robot, alert.episode,
                    alert.step, alert.p_max, alert.tau, short(alert.task))

    ids: dict[int, int] = {}  # id(Stream) -> the proxy's stream number
    client = ProbeClient(config.connect, prefix=config.prefix, zenoh_config_file=config.zenoh_config)
    reporter = ChunkReporter(client, EpisodeRules(**config.rules), max_pending=config.max_pending, on_alert=on_alert,
                             on_episode=(lambda st, _name: outbox.put({"op": "episode", "stream": ids.get(id(st))}))
                             if config.annotate else None)
    writer_thread = threading.Thread(target=writer, name="actprobe-tap-pipe-out", daemon=True)
    writer_thread.start()
    done = threading.Event()

    def report_status() -> None:
        while not done.wait(config.status_every):
            outbox.put({"op": "status", "stats": reporter.stats(), "sidecars": client.sidecars})

    threading.Thread(target=report_status, name="actprobe-tap-status", daemon=True).start()

    def warn_if_no_sidecar() -> None:  # a wrong --connect was silent until an end went unacknowledged (10 s)
        if not client.wait_for_sidecar(client.sidecar_grace):
            log.warning("no sidecar reachable at %s after %.0f s: frames pass unscored until one appears",
                        ", ".join(config.connect) if isinstance(config.connect, (list, tuple)) else
                        config.connect or "the Zenoh config's endpoints", client.sidecar_grace)

    threading.Thread(target=warn_if_no_sidecar, name="actprobe-tap-sidecar-check", daemon=True).start()
    streams: dict[int, Any] = {}
    try:
        for msg in _read_messages(sys.stdin.buffer):
            op = msg.get("op")
            if op == "turn":
                stream = streams.get(msg.get("stream"))
                if stream is None:
                    continue
                if msg.get("gap"):  # the proxy dropped turns of this stream: the episode misses chunks
                    reporter.end_episode(stream, "aborted", "dropped_chunk")
                on_score = None
                if config.annotate:
                    sid, seq = msg.get("stream"), msg.get("seq")
                    on_score = lambda score, sid=sid, seq=seq: outbox.put(  # noqa: E731
                        {"op": "score", "stream": sid, "seq": seq, "score": piped_score(score)})
                reporter.submit(stream, lambda msg=msg: turn_from_fields(msg), msg.get("at"), on_score)
            elif op == "open":
                stream = reporter.open_stream(msg["robot"], msg.get("meta"))
                streams[msg["stream"]] = stream
                ids[id(stream)] = msg["stream"]
            elif op == "close_stream":
                stream = streams.pop(msg.get("stream"), None)
                if stream is not None:
                    ids.pop(id(stream), None)
                    reporter.close_stream(stream)
            elif op == "close":
                break
    finally:
        for stream in streams.values():
            reporter.close_stream(stream)
        reporter.drain(10)
        reporter.close()
        client.close()
        done.set()
        outbox.put({"op": "status", "stats": reporter.stats(), "sidecars": [], "final": True})
        outbox.put(None)
        writer_thread.join(5)  # the final counters must reach the proxy before the process exits
    return 0


# ---- the proxy's end -----------------------------------------------------------------------------

STUCK_BUFFERS = 8  # times ReporterLink.max_buffer of open and close frames waiting: the reporter is stuck


class ReporterLink:
    """Starts the reporter process and talks to it from the proxy's event loop; every method but
    ``start``/``close`` returns at once."""

    def __init__(self, config: ReporterConfig, max_buffer: int = 1 << 20, restart_after: float = 1.0) -> None:
        self.config = config
        self.max_buffer = max_buffer
        self.restart_after = restart_after
        self.sidecars: list[str] = []
        self._child_stats: dict[str, int] = {}
        self._ended_stats: Counter[str] = Counter()  # of reporters that exited
        self._stats: Counter[str] = Counter()
        self._streams: dict[int, tuple[str, dict]] = {}
        self._gaps: set[int] = set()  # streams with a turn dropped since their last one sent
        self._latest: dict[int, dict | None] = {}
        # Per stream: the last prompt and time of its turns, and the seq of the last turn that may
        # open an episode; scores of earlier turns are not its episode's (annotate only).
        self._last_turn: dict[int, tuple[Any, float]] = {}
        self._episode_seq: dict[int, int] = {}
        self._rules = EpisodeRules(**config.rules)
        self._waiters: dict[int, asyncio.Future] = {}
        self._next_stream = 0
        self._next_seq = 0
        self._proc: asyncio.subprocess.Process | None = None
        self._reader: asyncio.Task | None = None
        self._closing = False

    async def start(self) -> None:
        args = [sys.executable, "-m", "actprobe.clients.taps.reporter_process",
                json.dumps(dataclasses.asdict(self.config))]
        self._proc = await asyncio.create_subprocess_exec(*args, stdin=asyncio.subprocess.PIPE,
                                                          stdout=asyncio.subprocess.PIPE)
        for sid, (robot, meta) in self._streams.items():
            self._send(_frame({"op": "open", "stream": sid, "robot": robot, "meta": meta}))
        self._reader = asyncio.ensure_future(self._read(self._proc))

    async def _read(self, proc: asyncio.subprocess.Process) -> None:
        try:
            while True:
                head = await proc.stdout.readexactly(_LEN.size)
                body = await proc.stdout.readexactly(_LEN.unpack(head)[0])
                self._take(msgpack.unpackb(body, raw=False, strict_map_key=False))
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        await proc.wait()
        if self._closing:
            return
        self._stats["reporter_restarts"] += 1
        log.error("tap: the reporter process exited (code %s); starting a new one in %.1f s",
                  proc.returncode, self.restart_after)
        self._proc = None
        self._ended_stats.update(self._child_stats)  # the counts of the reporter that died stay counted
        self._child_stats = {}
        self.sidecars = []  # until the new reporter's session sees one
        for waiter in self._waiters.values():
            if not waiter.done():
                waiter.set_result(None)
        await asyncio.sleep(self.restart_after)
        if not self._closing:
            await self.start()

    def _take(self, msg: dict) -> None:
        op, sid = msg.get("op"), msg.get("stream")
        if op == "score":
            score = msg.get("score")
            if score is not None and sid in self._streams and msg.get("seq", -1) >= self._episode_seq.get(sid, 0):
                # (a closed stream's last scores, and those of an episode before this one: nothing to keep)
                latest = self._latest.get(sid)
                if latest is None or score["step"] >= latest["step"]:
                    self._latest[sid] = score
            waiter = self._waiters.get(msg.get("seq"))
            if waiter is not None and not waiter.done():
                waiter.set_result(score)
        elif op == "episode" and sid in self._streams:
            self._latest[sid] = None
        elif op == "status":
            self._child_stats = msg.get("stats") or {}
            self.sidecars = list(msg.get("sidecars") or [])

    def _send(self, frame: bytes, droppable: bool = False) -> bool:
        """Write one pipe message. A ``droppable`` one (a turn) is not written while the pipe holds
        ``max_buffer`` bytes (the reporter is stopped or stuck: never let the pipe grow); the
        others (a stream's open and close: a few per connection) are, up to STUCK_BUFFERS times
        that: past it the reporter has read nothing for that long (stopped, or hung), and it is
        killed, so the restart above gives the open streams to a new one. Before, a SIGSTOPped
        reporter let the pipe grow about 110 kB a second under connection churn, for good, with
        nothing monitored."""
        proc = self._proc
        if proc is None or proc.stdin is None or proc.stdin.is_closing():
            return False
        waiting = proc.stdin.transport.get_write_buffer_size()
        if droppable and waiting > self.max_buffer:
            return False
        if waiting > STUCK_BUFFERS * self.max_buffer:
            if proc.returncode is None:
                self._stats["reporter_stuck_kills"] += 1
                log.error("tap: the reporter process has not read its pipe (%d bytes waiting): killing it; a new one "
                          "takes the open streams", waiting)
                proc.kill()
                # returncode stays None until the child watcher has reaped the process, which must
                # first get a CPU to die on: until then each open or close frame killed it and
                # counted it again (2 to 5 kills for one, a loaded machine's test runs). Its pipe
                # is of no use any more: aborted, it is closing, and the check above returns at once
                proc.stdin.transport.abort()
            return False
        proc.stdin.write(frame)
        return True

    @property
    def pid(self) -> int | None:
        """The running reporter process's pid (None while it is being restarted)."""
        return None if self._proc is None else self._proc.pid

    # ---- the proxy's calls ----------------------------------------------------------------------
    def open_stream(self, robot: str, meta: dict) -> int:
        sid = self._next_stream
        self._next_stream += 1
        self._streams[sid] = (robot, meta)
        self._latest[sid] = None
        self._send(_frame({"op": "open", "stream": sid, "robot": robot, "meta": meta}))
        return sid

    def submit(self, stream: int, fields: dict, at: float, want_score: bool = False) -> asyncio.Future | None:
        """Queue one turn (``fields``: prompt, end, actions). With ``want_score``, a future that
        resolves to its score fields (None: not scored); None if the turn was dropped."""
        seq = self._next_seq
        self._next_seq += 1
        if self._may_open_episode(stream, fields, at):
            self._latest[stream] = None  # the previous episode's score must not annotate this one's turns
            self._episode_seq[stream] = seq
        msg = {"op": "turn", "stream": stream, "seq": seq, "at": at, **fields}
        if stream in self._gaps:
            msg["gap"] = True
        try:
            frame = _turn_frame(msg)
        except ValueError as exc:  # one robot's absurd prompt or server's absurd chunk: only that turn is lost
            self._stats["unsendable"] += 1
            if self._stats["unsendable"] == 1:
                log.warning("tap: a turn cannot go to the reporter (%s); further cases are only counted", exc)
            frame = None
        if frame is None or not self._send(frame, droppable=True):
            if frame is not None:
                self._stats["dropped"] += 1
            self._gaps.add(stream)
            return None
        self._gaps.discard(stream)
        if not want_score:
            return None
        waiter = asyncio.get_running_loop().create_future()
        self._waiters[seq] = waiter
        waiter.add_done_callback(lambda _f, seq=seq: self._waiters.pop(seq, None))
        return waiter

    def _may_open_episode(self, stream: int, fields: dict, at: float) -> bool:
        """Whether this turn may end the stream's episode before it (``EpisodeRules``: an episode
        marker, a new prompt, an idle gap, a dropped turn before it), as the reporter will decide
        later. Before, the first response of a new episode was annotated with the last score of
        the one before, its alert included (a review's run: a robot stopping on ``alert`` would
        have stopped at the start of the next episode)."""
        prompt = turn_from_values(fields.get("prompt"), None, None).prompt  # as the reporter reads it
        last = self._last_turn.get(stream)
        self._last_turn[stream] = (prompt if prompt is not None else (last[0] if last else None), at)
        if fields.get("end") is not None or stream in self._gaps:
            return True
        if last is None:
            return False
        asked = fields["asked"] if type(fields.get("asked")) is float else None
        return self._rules.ends_episode(last[0], last[1], prompt, at, asked) is not None

    def latest(self, stream: int) -> dict | None:
        """The newest score of the stream's open episode (annotate only)."""
        return self._latest.get(stream)

    def close_stream(self, stream: int) -> None:
        self._streams.pop(stream, None)
        self._latest.pop(stream, None)
        self._last_turn.pop(stream, None)
        self._episode_seq.pop(stream, None)
        self._gaps.discard(stream)
        self._send(_frame({"op": "close_stream", "stream": stream}))

    def stats(self) -> dict[str, int]:
        merged = Counter(self._child_stats)
        merged.update(self._ended_stats)
        merged.update(self._stats)
        return dict(merged)

    async def close(self, timeout: float = 15.0) -> None:
        """Let the reporter end every episode and exit (killed after ``timeout``)."""
        self._closing = True
        proc = self._proc
        if proc is None:
            return
        self._send(_frame({"op": "close"}))
        if proc.stdin is not None:
            proc.stdin.close()
        try:
            await asyncio.wait_for(asyncio.shield(self._reader), timeout)
        except asyncio.TimeoutError:
            proc.kill()
            await proc.wait()


if __name__ == "__main__":
    sys.exit(child_main(sys.argv[1:]))
