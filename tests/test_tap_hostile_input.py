"""``actprobe tap openpi`` under hostile or malformed input, from the robot's side and the server's.

The rules these tests hold the tap to: the policy's traffic passes unchanged whatever the
frames hold; one connection's input never ends, stalls or gaps another robot's episodes; a value
the tap cannot report is passed on and counted, never fatal. The real openpi client, an
openpi-protocol server, a raw websocket client for what the openpi client would never send, and
real Zenoh on loopback (``test_tap_openpi.Wire``: a router whose subscriber records every chunk
and end the tap's reporter puts; no sidecar is needed for that, the thin client puts either way).
"""

from __future__ import annotations

import base64
import hashlib
import logging
import os
import re
import signal
import socket
import threading
import time
from collections import Counter

import msgpack
import numpy as np
import pytest

pytest.importorskip("websockets")
pytest.importorskip("openpi_client")

from openpi_client.websocket_client_policy import WebsocketClientPolicy  # noqa: E402
from websockets.exceptions import InvalidStatus  # noqa: E402

from actprobe.bench.openpi_server import OpenpiProtocolServer  # noqa: E402
from actprobe.clients.msgpack_numpy import decode_array, encode_array  # noqa: E402
from actprobe.clients.taps.frames import encode_frame  # noqa: E402
from actprobe.clients.taps.openpi import REFUSE_LINGER, REFUSING, peer_group  # noqa: E402
from actprobe.clients.taps.reporter_process import MAX_MESSAGE  # noqa: E402

from conftest import wait_until  # noqa: E402
from test_tap_openpi import make_tap, same, wire  # noqa: E402,F401 - the fixtures, shared

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

PROMPT = "put the bowl on the plate"
BANK = np.random.default_rng(7).normal(size=(64, 100, 8)).astype(np.float32)  # chunk k of the one episode


def policy(obs: dict) -> dict:
    """Chunk ``obs["step"]`` of the bank, or what ``obs["answer"]`` asks for."""
    answer = obs.get("answer")
    if answer == "huge":  # over the reporter pipe's message limit
        return {"actions": np.zeros((MAX_MESSAGE // 8 + 1, 2), np.float32)}
    if answer == "junk":  # a response of millions of one-byte values beside its chunk
        return {"actions": BANK[0], "junk": [0] * COSTLY}
    if answer == "wide":  # 100 x 64 float32: 25.6 kB a turn, to fill the pipe quickly
        return {"actions": np.repeat(BANK[int(obs["step"]) % 64], 8, axis=1)}
    return {"actions": BANK[int(obs["step"]) % 64]}


@pytest.fixture
def server():
    with OpenpiProtocolServer(policy, metadata={"action_horizon": 100}) as s:
        yield s


def observation(step: int, **extra) -> dict:
    return {"prompt": PROMPT, "step": step, "observation/state": np.zeros(8, np.float32), **extra}


def sent_chunks(wire, robot: str) -> dict[str, dict[int, np.ndarray]]:
    """Each episode of ``robot`` on the wire: step -> actions (first sends; replays say the same)."""
    out: dict[str, dict[int, np.ndarray]] = {}
    for _r, episode, msg in wire.of("chunk", robot):
        out.setdefault(episode, {}).setdefault(msg["step"], decode_array(msg["actions"]))
    return out


def assert_no_gap(episodes: dict[str, dict[int, np.ndarray]], bank: np.ndarray) -> None:
    """Every episode is consecutive chunks of the bank from its first one: none missing or foreign."""
    for episode, steps in episodes.items():
        assert sorted(steps) == list(range(len(steps))), (episode, sorted(steps))
        first = next(k for k in range(len(bank)) if np.array_equal(bank[k], steps[0]))
        for s, actions in steps.items():
            assert np.array_equal(actions, bank[(first + s) % len(bank)]), f"episode {episode} step {s} is not chunk {first + s}"


def frame_size(data: bytes) -> int | None:
    """The length of the unmasked frame at the start of ``data`` (None: its header is not all in)."""
    if len(data) < 2:
        return None
    n, at = data[1] & 0x7F, 2
    if n >= 126:
        at = 4 if n == 126 else 10
        if len(data) < at:
            return None
        n = int.from_bytes(data[2:at], "big")
    return at + n


def payload(frame: bytes) -> bytes:
    """The payload of an unmasked frame."""
    return frame[{126: 4, 127: 10}.get(frame[1] & 0x7F, 2):]


class RawClient:
    """A websocket client that sends what it is told, masked, frame by frame (RFC 6455)."""

    def __init__(self, port: int, target: str = "/", source: str = "127.0.0.1") -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=10, source_address=(source, 0))
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET {target} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                           f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
        self.buffer = b""
        while b"\r\n\r\n" not in self.buffer:
            self.buffer += self._recv()
        head, _, self.buffer = self.buffer.partition(b"\r\n\r\n")
        self.status = int(head.split(b" ")[1])

    def _recv(self) -> bytes:
        data = self.sock.recv(1 << 16)
        if not data:
            raise ConnectionError("closed by the other end")
        return data

    def send(self, payload: bytes, opcode: int = 0x2) -> None:
        mask = os.urandom(4)
        n = len(payload)
        head = bytes((0x80 | opcode,)) + (bytes((0x80 | n,)) if n < 126 else bytes((0x80 | 126,)) + n.to_bytes(2, "big")
                                          if n < 1 << 16 else bytes((0x80 | 127,)) + n.to_bytes(8, "big"))
        words = n & ~3  # masked 4 bytes at a time
        body = (np.frombuffer(payload, np.uint32, words // 4) ^ np.frombuffer(mask, np.uint32)[0]).tobytes() + \
            bytes(b ^ mask[i] for i, b in enumerate(payload[words:]))
        self.sock.sendall(head + mask + body)

    def frame(self) -> bytes:
        """The next frame from the server, as it came on the wire (servers do not mask)."""
        while True:
            size = frame_size(self.buffer)
            if size is not None and len(self.buffer) >= size:
                out, self.buffer = self.buffer[:size], self.buffer[size:]
                return out
            self.buffer += self._recv()

    def close(self) -> None:
        self.sock.close()


class RawServer:
    """An openpi-style server that answers the handshake and the metadata like openpi, then
    every request with ``answer`` (raw frame bytes, written at once): what a server of another
    language or a broken one could send. With ``then_close`` it closes after its first answer.
    One connection at a time."""

    def __init__(self, answer: bytes, then_close: bool = False) -> None:
        self.answer, self.then_close = answer, then_close
        self.received = 0  # bytes after the handshakes
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.url = f"ws://127.0.0.1:{self.sock.getsockname()[1]}"
        self.port = self.sock.getsockname()[1]
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            with conn:
                self._answer(conn)

    @staticmethod
    def handshake(conn: socket.socket) -> None:
        """The websocket upgrade and openpi's metadata frame."""
        head = b""
        while b"\r\n\r\n" not in head:
            head += conn.recv(4096)
        key = next(line.split(b":", 1)[1].strip() for line in head.split(b"\r\n")
                   if line.lower().startswith(b"sec-websocket-key:"))
        accept = base64.b64encode(hashlib.sha1(key + b"258EAFA5-E914-47DA-95CA-C5AB0DC85B11").digest())
        conn.sendall(b"HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                     b"Sec-WebSocket-Accept: " + accept + b"\r\n\r\n" + encode_frame(0x2, msgpack.packb({})))

    def _answer(self, conn: socket.socket) -> None:
        self.handshake(conn)
        while data := conn.recv(1 << 16):  # each read is (at least part of) a request
            self.received += len(data)
            if self.answer:
                conn.sendall(self.answer)
            if self.then_close:
                return

    def close(self) -> None:
        self.sock.close()


def nested(depth: int) -> bytes:
    """A msgpack value nested ``depth`` lists deep: msgpack reads it, but packs at most 1023."""
    return b"\x91" * depth + b"\xa1x"


# ---- what the pipe to the reporter cannot carry ---------------------------------------------------

@pytest.mark.parametrize("where", ["prompt", "actions"])
def test_a_turn_too_big_for_the_reporters_pipe_leaves_other_robots_episodes_alone(server, make_tap, wire, where):
    """A 16 MB prompt or action chunk cannot cross the pipe to the reporter: before, the reporter
    process died of it, ending every robot's episode. Now such a value (over 1 MiB) is not even
    read: the turn is dropped and counted (``unsendable``)."""
    tap = make_tap(server.url)
    calm = WebsocketClientPolicy(tap.url + "/?robot=calm")
    for k in range(3):
        calm.infer(observation(k))
    big = WebsocketClientPolicy(tap.url + "/?robot=big")
    huge = observation(0, prompt="x" * (MAX_MESSAGE + 1)) if where == "prompt" else observation(0, answer="huge")
    assert big.infer(huge)["actions"].shape == policy(huge)["actions"].shape  # passed on all the same
    for k in range(3, 6):  # behind the big turn in the pipe
        calm.infer(observation(k))
    assert wait_until(lambda: sum(map(len, sent_chunks(wire, "calm").values())) == 6, 10)
    assert "reporter_restarts" not in tap.stats()
    assert len(sent_chunks(wire, "calm")) == 1 and not wire.ends("calm")  # one episode, still open
    assert tap.stats()["unsendable"] == 1


@pytest.mark.parametrize("annotate", [False, True])
def test_a_response_nested_too_deep_to_repack_is_passed_on_with_the_frames_behind_it(make_tap, caplog, annotate):
    """msgpack reads a value nested 1,024 lists deep but packs at most 1,023 (a Python server could
    not send it; another could): before, packing the turn for the pipe raised in the relay, and
    the frames read with it were never passed on (with --annotate, no response ever again)."""
    deep = encode_frame(0x2, b"\x81" + msgpack.packb("actions") + nested(1024))
    good = encode_frame(0x2, msgpack.packb({"actions": encode_array(BANK[0])}))
    server = RawServer(deep + good)  # two frames for one request, in one write
    tap = make_tap(server.url, annotate=annotate)
    client = RawClient(tap.address[1], "/?robot=deep")
    with caplog.at_level(logging.WARNING, logger="actprobe.tap"):
        assert client.frame() == encode_frame(0x2, msgpack.packb({}))  # the metadata
        client.send(msgpack.packb(observation(0), default=lambda a: encode_array(a)))
        client.sock.settimeout(5)
        first, second = client.frame(), client.frame()
        if not annotate:
            assert (first, second) == (deep, good)
        assert np.array_equal(decode_array(msgpack.unpackb(payload(second), raw=False)["actions"]), BANK[0])
        assert wait_until(lambda: tap.stats().get("unsendable") == 1, 5)
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]
    client.close()
    server.close()


# ---- turns the pipe had no room for ---------------------------------------------------------------

@pytest.fixture
def stopped_reporter(server, make_tap, wire):
    """A tap whose reporter process is stopped (SIGSTOP) until the pipe to it is full: the proxy
    drops turns from then on. Yields (tap, client of robot "calm", next step, resume): ``resume``
    continues the reporter and returns once it has read the pipe (the turns before the drop are on
    the wire)."""
    tap = make_tap(server.url)
    calm = WebsocketClientPolicy(tap.url + "/?robot=calm")
    for k in range(3):
        calm.infer(observation(k, answer="wide"))
    assert wait_until(lambda: sum(map(len, sent_chunks(wire, "calm").values())) == 3, 10)
    pid = tap.link.pid
    os.kill(pid, signal.SIGSTOP)
    try:
        k = 3
        while not tap.stats().get("dropped"):
            calm.infer(observation(k, answer="wide"))
            k += 1
            assert k < 400, "the pipe never filled"

        def resume() -> None:
            os.kill(pid, signal.SIGCONT)
            assert wait_until(lambda: sum(map(len, sent_chunks(wire, "calm").values())) == k - tap.stats()["dropped"], 10)

        yield tap, calm, k, resume
    finally:
        os.kill(pid, signal.SIGCONT)


def test_a_turn_the_pipe_had_no_room_for_ends_the_episode_as_aborted(stopped_reporter, wire):
    """Before, the reporter never heard of the turns the proxy dropped: the episode went on with
    chunks missing from its middle, scored as if nothing was missing."""
    _tap, calm, k, resume = stopped_reporter
    resume()
    for step in range(k, k + 3):
        calm.infer(observation(step, answer="wide"))
    wide = np.repeat(BANK, 8, axis=2)
    assert wait_until(lambda: len(sent_chunks(wire, "calm")) == 2 and wire.ends("calm"), 10)
    assert_no_gap(sent_chunks(wire, "calm"), wide)
    (end,) = wire.ends("calm").values()
    assert (end["outcome"], end["meta"]["ended_by"]) == ("aborted", "dropped_chunk")


def test_connections_opened_and_closed_while_the_pipe_is_full_are_still_reported(stopped_reporter, server, wire):
    """Before, the proxy dropped the stream's open and close messages too: a robot that connected
    then was never reported, and one that left then kept its episode open forever."""
    tap, calm, _k, resume = stopped_reporter
    late = WebsocketClientPolicy(tap.url + "/?robot=late")
    calm._ws.close()
    assert wait_until(lambda: tap.stats().get("connections") == 2 and len(tap._connections) == 1, 5)  # calm's is over
    resume()
    for k in range(2):
        late.infer(observation(k))
    assert wait_until(lambda: sum(map(len, sent_chunks(wire, "late").values())) == 2, 10)
    assert wait_until(lambda: [m["meta"]["ended_by"] for m in wire.ends("calm").values()] == ["closed"], 10)


# ---- the request head -----------------------------------------------------------------------------

def test_a_request_target_that_is_no_url_is_relayed_under_the_peers_name(server, make_tap):
    """``GET //[`` is a path to the server, but ``urlsplit`` refuses it ("Invalid IPv6 URL"):
    before, the tap's handler died of it after relaying the 101, and closed the connection."""
    tap = make_tap(server.url)
    direct, tapped = RawClient(server.port, "//["), RawClient(tap.address[1], "//[")
    assert direct.status == tapped.status == 101
    tapped.sock.settimeout(5)
    assert tapped.frame() == direct.frame()  # the metadata: the connection is relayed
    direct.close()
    tapped.close()


def test_a_client_cannot_push_more_than_a_head_while_the_upstream_has_not_answered(make_tap):
    """The bytes after the request head wait for the upstream's answer in the tap: before, without
    bound (a client could make the tap hold gigabytes while a busy server took its time)."""
    silent = socket.socket()  # an upstream that accepts and never answers
    silent.bind(("127.0.0.1", 0))
    silent.listen()
    tap = make_tap(f"ws://127.0.0.1:{silent.getsockname()[1]}", open_timeout=3)
    client = socket.create_connection(("127.0.0.1", tap.address[1]), timeout=10)
    client.sendall(b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\r\n")
    client.setblocking(False)
    pushed, chunk, end = 0, b"\x00" * (1 << 20), time.monotonic() + 1.5
    while time.monotonic() < end:
        try:
            pushed += client.send(chunk)
        except BlockingIOError:
            time.sleep(0.01)
    client.close()
    silent.close()
    assert pushed < 64 << 20, f"the tap took {pushed >> 20} MB before the upstream answered"


# ---- frames that cost the tap too much to read ----------------------------------------------------

COSTLY = 2_000_000  # msgpack values in one frame: 2 MB of fixints, seconds of the tap's walk


@pytest.mark.parametrize("sender", ["robot", "server"])
def test_frames_too_costly_to_read_do_not_stall_another_robots_traffic(server, make_tap, sender):
    """A frame of millions of one-byte values cost the tap's one event loop seconds to walk (a
    few µs a value: 3.6 to 8.8 s here), during which no robot's frames moved; past its reading
    budget a connection is now passed on unread (``connections_unread``), byte for byte. (The
    in-process server's own work on the frame, under the same GIL, stays in the figure.)"""
    tap = make_tap(server.url)
    costly = observation(0, junk=[0] * COSTLY) if sender == "robot" else observation(0, answer="junk")
    request = msgpack.packb(costly, default=encode_array)
    direct, greedy = RawClient(server.port), RawClient(tap.address[1], "/?robot=greedy")
    assert direct.frame() == greedy.frame()  # the metadata
    direct.send(request)
    expected = direct.frame()
    calm = WebsocketClientPolicy(tap.url + "/?robot=calm")
    latencies: list[float] = []
    done = threading.Event()

    def calm_robot() -> None:
        k = 0
        while not done.is_set():
            t = time.perf_counter()
            assert np.array_equal(calm.infer(observation(k))["actions"], BANK[k % 64])
            latencies.append(time.perf_counter() - t)
            k += 1

    thread = threading.Thread(target=calm_robot)
    thread.start()
    try:
        assert wait_until(lambda: len(latencies) >= 5, 5)
        greedy.send(request)
        out = greedy.frame()
        after = len(latencies)
        assert wait_until(lambda: len(latencies) >= after + 5, 5)
    finally:
        done.set()
        thread.join(10)
    assert out == expected
    assert max(latencies) < 1.0, f"another robot's request waited {max(latencies):.2f} s"
    assert tap.stats()["connections_unread"] == 1
    direct.close()
    greedy.close()


def resident_mb() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") >> 20


@pytest.mark.skipif(not os.path.exists("/proc/self/statm"), reason="reads the resident size from /proc")
@pytest.mark.parametrize("shape", ["one frame", "fragments"])
def test_a_message_too_big_to_hold_for_reading_is_passed_on_unread(make_tap, shape):
    """A message is read once it is all in, so the tap held every byte of a frame that said it was
    1 TB long, or of a message whose fragments never end (the server may well take them in
    pieces): memory without bound, for the whole tap. Past 64 MiB the connection is now passed
    on unread, nothing held."""
    server = RawServer(b"")  # takes what comes, answers nothing
    tap = make_tap(server.url)
    client = RawClient(tap.address[1])
    client.frame()  # the metadata
    before, sent, mib = resident_mb(), 256 << 20, b"\x00" * (1 << 20)
    if shape == "one frame":
        client.sock.sendall(bytes((0x82, 0xFF)) + (1 << 40).to_bytes(8, "big") + os.urandom(4))
    for k in range(sent >> 20):
        if shape == "fragments":  # binary then continuations, none final, masked with 0000
            client.sock.sendall(bytes((0x02 if k == 0 else 0x00, 0xFF)) + (1 << 20).to_bytes(8, "big") + bytes(4))
        client.sock.sendall(mib)
    assert wait_until(lambda: server.received >= sent, 10)
    assert resident_mb() - before < 128, f"the tap holds {resident_mb() - before} MB"
    assert tap.stats()["connections_unread"] == 1
    client.close()
    server.close()


def test_a_message_of_endless_empty_fragments_is_passed_on_unread(make_tap):
    """Empty continuation frames never reach a bytes limit, but each one held cost the tap a few
    hundred bytes: 18,000 a second, within the reading budget, grew it 8 MB a second. Past
    MAX_FRAGMENTS (4,096) fragments the connection is passed on unread."""
    server = RawServer(b"")  # takes what comes, answers nothing
    tap = make_tap(server.url)
    client = RawClient(tap.address[1])
    client.frame()  # the metadata
    client.sock.sendall(bytes((0x02, 0x80)) + bytes(4))  # a binary frame, not final, empty, masked
    empty = bytes((0x00, 0x80)) + bytes(4)  # a continuation, not final, empty, masked
    sent = 0
    while sent < 12_000:  # paced under the reading budget (20,000 steps a second)
        client.sock.sendall(empty * 1000)
        sent += 1000
        time.sleep(0.1)
    assert wait_until(lambda: tap.stats().get("connections_unread") == 1, 5), tap.stats()
    client.close()
    server.close()


def test_observations_the_server_never_answers_are_not_kept_without_bound(make_tap):
    """The tap keeps what it read of each observation until its response: before, every one of a
    client's observations that a server never answered, 200 MB for 200 prompts of 1 MB. Now the
    16 newest, each value at most 1 MiB."""
    server = RawServer(b"")  # takes what comes, answers nothing
    tap = make_tap(server.url)
    client = RawClient(tap.address[1])
    client.frame()  # the metadata
    before = resident_mb()
    for k in range(200):
        client.send(msgpack.packb({"prompt": f"{k:03d}".ljust(1000_000, "x"), "step": k}))
    assert wait_until(lambda: tap.stats().get("observations") == 200, 10)
    assert resident_mb() - before < 64, f"the tap holds {resident_mb() - before} MB"
    client.close()
    server.close()


def test_connections_that_come_and_go_leave_nothing_behind_in_the_tap(server, make_tap):
    """With --annotate the proxy keeps each stream's newest score; a connection that closed while
    its turn was still with the reporter got its entry back when the reporter answered (one per
    connection, for good). Now a closed stream's late answers are dropped."""
    tap = make_tap(server.url, annotate=True, annotate_budget_ms=0, task="t")
    request = msgpack.packb(observation(0), default=encode_array)
    for i in range(50):  # each asks once and leaves before its chunk is reported
        client = RawClient(tap.address[1], f"/?robot=r{i}")
        client.frame()
        client.send(request)
        client.frame()
        client.close()
    assert wait_until(lambda: tap.stats().get("episodes_ended_closed") == 50, 10)
    assert wait_until(lambda: not tap.link._latest, 2), f"{len(tap.link._latest)} closed streams kept"


def received_until_closed(port: int, request: bytes) -> bytes:
    """Everything a raw client gets after the metadata for one request, until the connection ends."""
    client = RawClient(port)
    client.frame()
    client.send(request)
    client.sock.settimeout(5)
    out = client.buffer
    while data := client.sock.recv(1 << 16):
        out += data
    client.close()
    return out


@pytest.mark.parametrize("annotate", [False, True])
@pytest.mark.parametrize("cut", ["after a response", "mid-frame"])
def test_what_a_server_sends_before_it_closes_reaches_the_robot(make_tap, annotate, cut):
    """Before, with --annotate a response the server sent just before closing was lost (the
    robot's side was closed while the response waited for its score), and in either mode the
    start of a frame cut by the close was kept back; the robot now gets what it would directly."""
    response = encode_frame(0x2, msgpack.packb({"actions": encode_array(BANK[0])}))
    server = RawServer(response if cut == "after a response" else response[: len(response) // 2], then_close=True)
    tap = make_tap(server.url, annotate=annotate, task="t")
    request = msgpack.packb(observation(0), default=encode_array)
    direct, tapped = received_until_closed(server.port, request), received_until_closed(tap.address[1], request)
    if annotate and cut == "after a response":  # the response carries the annotation
        assert tapped, "nothing reached the robot"
        assert msgpack.unpackb(payload(tapped), raw=False).keys() == {"actions", "actprobe"}
    else:
        assert tapped == direct
    server.close()


def test_a_robot_whose_connections_all_closed_is_no_longer_declared(server, make_tap, wire):
    """The reporter's client declared each robot name it saw (two subscriptions and a liveliness
    token) for good: one more per connection named by its peer address, and a robot gone from
    the tap still looked alive to the sidecar and to ``actprobe status``. Now a robot's last
    connection closing releases them (``RELEASE_AFTER_S`` later, so a late alert still arrives)."""
    tap = make_tap(server.url)
    request = msgpack.packb(observation(0), default=encode_array)
    stay = RawClient(tap.address[1], "/?robot=stays")
    stay.frame()
    stay.send(request)
    for _ in range(20):  # each named by its peer address, a new robot every time
        client = RawClient(tap.address[1])
        client.frame()
        client.send(request)
        client.frame()
        client.close()

    def alive() -> set[str]:
        replies = wire.session.liveliness().get("actprobe/@robot/**", timeout=2)
        return {str(r.ok.key_expr).rsplit("/", 1)[1] for r in replies if r.ok is not None}

    assert wait_until(lambda: tap.stats().get("episodes_ended_closed") == 20, 10)
    assert wait_until(lambda: alive() == {"stays"}, 5), alive()
    stay.close()


def test_log_lines_quote_what_a_robot_sent_cut_short(server, make_tap, wire, caplog, capfd):
    """A robot name (5 kB: the server's longest request line is 8 kB) or an episode marker
    (100 kB) went into the tap's log whole, the name at every connection; what was sent is now
    quoted cut to 80 characters, as everywhere in the project."""
    tap = make_tap(server.url)
    with caplog.at_level(logging.INFO, logger="actprobe.tap"):
        client = WebsocketClientPolicy(tap.url + f"/?robot={'x' * 5000}")  # no name: the peer address instead
        client.infer(observation(0, **{"actprobe/episode_end": "x" * 100_000}))  # no outcome, says the reporter
        assert wait_until(lambda: tap.stats().get("bad_episode_end") == 1, 10)
    lines = [r.getMessage() for r in caplog.records] + capfd.readouterr().err.splitlines()  # the reporter's, on stderr
    assert any("?robot=" in line for line in lines) and any("episode_end" in line for line in lines)
    assert max(map(len, lines)) < 300, max(lines, key=len)[:200]


# ---- connections: how many one peer, and all of them, may hold open ---------------------------------

def test_a_peer_gets_no_more_upstream_connections_than_its_cap(server, make_tap):
    """Each connection held an upstream connection (and got a fresh reading budget) until the
    open timeout, however many one peer opened: 300 raw connections from one address reached
    the server 300 times. Past ``max_connections_per_peer`` the tap now answers 503 itself."""
    tap = make_tap(server.url)  # the defaults
    clients = []
    for _ in range(300):  # a client that reconnects in a loop: each refused connection is closed, as clients do
        clients.append(RawClient(tap.address[1], source="127.0.0.2"))
        if clients[-1].status != 101:
            clients[-1].close()
    statuses = Counter(c.status for c in clients)
    assert wait_until(lambda: len(server.requests) == statuses[101], 5)  # every 101 was the server's
    cap = tap.config.max_connections_per_peer
    assert statuses == {101: cap, 503: 300 - cap}, f"{statuses[101]} of 300 connections reached the server"
    assert tap.stats()["connections_refused_per_peer"] == 300 - cap
    for client in clients:
        client.close()


@pytest.mark.parametrize("a, b", [
    ("::ffff:198.51.100.7", "198.51.100.7"),   # an IPv4 peer seen through a dual-stack socket
    ("fe80::1%eth0", "fe80::1"),                # an IPv6 zone
    ("2001:DB8::1", "2001:db8:0::1"),           # one address written two ways
])
def test_one_address_written_two_ways_is_one_peer(a, b):
    assert peer_group(a) == peer_group(b)


@pytest.mark.parametrize("a, b", [
    ("2001:db8:1:2::1", "2001:db8:1:2::7"),     # two robots on one IPv6 LAN (one /64): two peers
    ("198.51.100.7", "198.51.100.8"),
    ("::1", "2001:db8::1"),
])
def test_addresses_of_different_hosts_are_different_peers(a, b):
    assert peer_group(a) != peer_group(b)


def test_past_the_total_cap_a_connection_from_any_address_is_refused(server, make_tap):
    tap = make_tap(server.url, max_connections=4, max_connections_per_peer=2)
    held = [RawClient(tap.address[1], source=f"127.0.0.{2 + i // 2}") for i in range(4)]  # two peers at their cap
    late = RawClient(tap.address[1], source="127.0.0.9")
    assert [c.status for c in held] == [101] * 4 and late.status == 503
    assert wait_until(lambda: len(server.requests) == 4, 5) and tap.stats()["connections_refused_total"] == 1
    for client in held + [late]:
        client.close()


def test_half_sent_request_heads_give_their_places_back_within_the_head_timeout(server, make_tap):
    """A connection still sending its head holds a place under the caps: 64 of them had held
    every place for the 10 s open timeout, so new robots were refused for that long (and again
    at every reconnect of the attacker)."""
    tap = make_tap(server.url, max_connections=8, max_connections_per_peer=4)
    stalled = [socket.create_connection(("127.0.0.1", tap.address[1]), source_address=(f"127.0.0.{2 + i // 4}", 0))
               for i in range(8)]
    for sock in stalled:
        sock.sendall(b"GET / HTTP/1.1\r\n")  # and nothing more
    try:
        assert wait_until(lambda: len(tap._connections) == 8, 5)
        assert RawClient(tap.address[1], source="127.0.0.9").status == 503  # every place held
        started = time.monotonic()
        assert wait_until(lambda: not tap._connections, 8), "half-sent heads kept their places"
        assert time.monotonic() - started < tap.config.head_timeout + 1.5
        robot = RawClient(tap.address[1], source="127.0.0.9")
        assert robot.status == 101
        robot.close()
    finally:
        for sock in stalled:
            sock.close()


def test_a_refused_openpi_client_gets_a_503_saying_why(server, make_tap):
    tap = make_tap(server.url, max_connections_per_peer=1)
    WebsocketClientPolicy(tap.url + "/?robot=first")
    with pytest.raises(InvalidStatus) as info:
        WebsocketClientPolicy(tap.url + "/?robot=second")
    response = info.value.response
    assert response.status_code == 503 and b"max-connections-per-peer" in response.body


def test_refusing_a_peers_extra_connections_leaves_its_open_ones_working(server, make_tap):
    tap = make_tap(server.url, max_connections_per_peer=2)
    held = [RawClient(tap.address[1], source="127.0.0.2") for _ in range(2)]
    for client in held:
        client.frame()  # the metadata
    refused = [RawClient(tap.address[1], source="127.0.0.2") for _ in range(20)]
    assert {c.status for c in held} == {101} and {c.status for c in refused} == {503}
    for client in refused:  # answered and closed by the tap: nothing left open for them
        client.sock.settimeout(5)
        while client.sock.recv(1 << 16):
            pass
    request = msgpack.packb(observation(3), default=encode_array)
    for client in held:
        client.send(request)
        assert np.array_equal(decode_array(msgpack.unpackb(payload(client.frame()), raw=False)["actions"]), BANK[3])
    for client in held + refused:
        client.close()


def test_a_robot_connecting_while_a_peer_holds_its_maximum_is_served_unchanged(server, make_tap):
    tap = make_tap(server.url)  # the defaults
    greedy = [RawClient(tap.address[1], source="127.0.0.2") for _ in range(tap.config.max_connections_per_peer + 20)]
    assert Counter(c.status for c in greedy)[503] == 20
    robot, direct = WebsocketClientPolicy(tap.url + "/?robot=calm"), WebsocketClientPolicy(server.url)
    for k in range(5):
        assert same(robot.infer(observation(k)), direct.infer(observation(k)))
    for client in greedy:
        client.close()


def test_a_peers_closed_connections_free_their_places(server, make_tap):
    tap = make_tap(server.url, max_connections_per_peer=2)
    for _ in range(3):  # each round fills the peer's places, then leaves
        clients = [RawClient(tap.address[1], source="127.0.0.2") for _ in range(2)]
        assert [c.status for c in clients] == [101, 101]
        for client in clients:
            client.close()
        assert wait_until(lambda: not tap._connections, 5)


def test_refused_connections_their_client_leaves_open_are_closed_and_bounded(server, make_tap):
    """A refused connection is kept for its client to close after the 503 (closing first would reset
    it): a peer that never closes them holds at most ``REFUSING`` at once, each ``REFUSE_LINGER``."""
    tap = make_tap(server.url, max_connections_per_peer=1)
    held = RawClient(tap.address[1], source="127.0.0.2")
    head = b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\r\n"
    left_open = [socket.create_connection(("127.0.0.1", tap.address[1]), source_address=("127.0.0.2", 0))
                 for _ in range(REFUSING + 36)]
    for sock in left_open:
        sock.sendall(head)
    assert wait_until(lambda: tap.stats().get("connections_refused_per_peer") == len(left_open), 5)
    assert len(tap._refusing) <= REFUSING
    assert wait_until(lambda: not tap._refusing, REFUSE_LINGER + 2)
    assert held.status == 101 and len(server.requests) == 1
    for sock in left_open:
        sock.close()
    held.close()


@pytest.mark.parametrize("settings, says", [
    (dict(upstream="ws://127.0.0.1:99999"), "upstream"),
    (dict(upstream="ws://127.0.0.1:abc"), "upstream"),
    (dict(connect=["bogus"]), "bogus"),
    (dict(connect=None, zenoh_config="/nonexistent/zenoh.json5"), "/nonexistent/zenoh.json5"),
])
def test_a_tap_setting_that_cannot_work_is_refused_at_start_with_its_reason(settings, says):
    """Before: a port out of range was a traceback; a bad sidecar endpoint or a missing Zenoh
    config file started the tap, whose reporter then crashed and was restarted every second,
    for good, with nothing monitored."""
    from actprobe.clients.taps.openpi import OpenpiTapConfig, TapConfigError

    with pytest.raises(TapConfigError, match=re.escape(says)):
        OpenpiTapConfig(**{"upstream": "ws://127.0.0.1:8000", **settings})


class PushingServer(RawServer):
    """After the first request, ``total`` bytes of responses nobody asked for, as fast as TCP
    takes them; ``sent`` counts them."""

    def __init__(self, response: bytes, total: int) -> None:
        self.response, self.total, self.sent = response, total, 0
        super().__init__(b"")

    def _answer(self, conn: socket.socket) -> None:
        self.handshake(conn)
        conn.recv(1 << 16)
        batch = self.response * 64
        try:
            while self.sent < self.total:
                conn.sendall(batch)
                self.sent += len(batch)
        except OSError:
            pass


@pytest.mark.skipif(not os.path.exists("/proc/self/statm"), reason="reads the resident size from /proc")
def test_with_annotate_a_server_pushing_responses_is_read_no_faster_than_they_go_on(make_tap):
    """Frames waiting for their annotation had no bound: a server pushing responses nobody
    asked for grew the tap to 0.6-1.3 GB (attack runs). Past ANNOTATE_QUEUE_BYTES the server is
    not read until they have gone on to the robot."""
    from actprobe.clients.msgpack_numpy import encode_array

    response = encode_frame(0x2, msgpack.packb({"actions": encode_array(np.zeros((50, 7), np.float32))}))
    server = PushingServer(response, total=512 << 20)
    tap = make_tap(server.url, annotate=True, annotate_budget_ms=2)
    client = RawClient(tap.address[1])
    client.frame()  # the metadata
    before = resident_mb()
    client.send(msgpack.packb({"prompt": "push"}))
    stop = threading.Event()

    def drain() -> None:  # a robot that reads what it gets
        client.sock.settimeout(0.5)
        while not stop.is_set():
            try:
                if not client.sock.recv(1 << 20):
                    return
            except OSError:
                continue

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    grew = 0
    for _ in range(30):
        time.sleep(0.1)
        grew = max(grew, resident_mb() - before)
    stop.set()
    reader.join(5)
    client.close()
    server.close()
    assert grew < 64, f"the tap grew {grew} MB with {server.sent >> 20} MB pushed"
