"""Hostile requests on the sidecar's inputs other than chunks and ends (those are fuzzed by
tests/test_engine_fuzz.py): the HTTP server of ``serve --http`` and the Zenoh control plane (the
status queryable, the replicas' liveliness tokens). Real sidecars (in-process, or ``actprobe
serve``), real sockets, real Zenoh on loopback.

What is held (docs/security.md, "Hostile requests"): a bad request gets a clear error and changes
nothing else; no client holds a thread past a deadline, more threads than a bound, or the serving
loop for more than one status document or snapshot at a time; a token that no sidecar can have
takes no shard.
"""

from __future__ import annotations

import json
import socket
import struct
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest

pytest.importorskip("prometheus_client")

from actprobe.bench.synthetic import TASKS, random_walk_episode  # noqa: E402
from actprobe.clients import ProbeClient  # noqa: E402
from actprobe.clients.session import open_session  # noqa: E402
from actprobe.sidecar import http as web  # noqa: E402
from actprobe.sidecar.launcher import SidecarProcess, free_endpoint  # noqa: E402

from conftest import ROOT, wait_until  # noqa: E402


def free_http() -> str:
    return "127.0.0.1:" + free_endpoint().rsplit(":", 1)[1]


def get(base: str, path: str) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(base + path, timeout=10) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def http_threads() -> int:
    """Threads of this process serving an HTTP connection (socketserver names them so)."""
    return sum("process_request_thread" in t.name for t in threading.enumerate())


def closed_by_server(sock: socket.socket, within: float) -> bool:
    """True if the server closes ``sock`` (EOF or reset) within ``within`` seconds."""
    sock.settimeout(within)
    try:
        while sock.recv(65536):
            pass
        return True
    except ConnectionResetError:
        return True
    except socket.timeout:
        return False


def answered_connections(address: tuple[str, int], path: str, n: int) -> list[socket.socket]:
    """``n`` connections, each with one GET of ``path`` answered 200 (its first bytes read)."""
    out = []
    for _ in range(n):
        s = socket.create_connection(address)
        out.append(s)
        s.sendall(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n".encode())
        s.settimeout(5)
        assert s.recv(64).startswith(b"HTTP/1.1 200")
    return out


@pytest.fixture
def web_sidecar(inproc_sidecar):
    """An in-process sidecar with ``--http``; returns (sidecar, base URL). The HTTP limits are
    module constants read when the server starts (MAX_CONNECTIONS, MAX_EVENT_STREAMS) or when
    used (REQUEST_DEADLINE, SEND_TIMEOUT): monkeypatch them first to test them in seconds."""
    def start():
        sc, _ = inproc_sidecar(http=free_http())
        host, port = sc.http_address
        return sc, f"http://{host}:{port}"
    return start


def open_episodes(endpoint: str, robots: int) -> ProbeClient:
    """A client holding ``robots`` open episodes of 3 scored chunks each (p_max differ)."""
    client = ProbeClient(endpoint, reply_timeout=10)
    assert client.wait_for_sidecar(10)
    for i in range(robots):
        ep = client.episode(f"r{i}", "e1", task=TASKS["task_0"], stride=8)
        for c in random_walk_episode(np.random.default_rng(i), 3, fail=i % 2 == 1):
            ep.score(c, timeout=10)
    return client


# ---- HTTP: connections ---------------------------------------------------------------------------

def test_a_connection_that_sends_nothing_is_closed_at_the_request_deadline(web_sidecar, monkeypatch):
    sc, base = web_sidecar()
    host, port = sc.http_address
    monkeypatch.setattr(web, "REQUEST_DEADLINE", 60.0)  # the attack, with the deadline far off: it holds
    with socket.create_connection((host, port)) as idle:
        assert not closed_by_server(idle, within=2.5)
    monkeypatch.setattr(web, "REQUEST_DEADLINE", 1.0)
    with socket.create_connection((host, port)) as idle:
        t0 = time.monotonic()
        assert closed_by_server(idle, within=5.0)
        assert time.monotonic() - t0 < 3.0
    assert get(base, "/healthz")[0] == 200


def trickle(address: tuple[str, int], request: bytes) -> float | None:
    """Send ``request`` a byte every 0.1 s (each read gets one, none times out alone); the seconds
    until the server cut the connection, None if it read every byte."""
    with socket.create_connection(address) as slow:
        t0 = time.monotonic()
        for byte in request:
            try:
                slow.send(bytes([byte]))
            except OSError:
                return time.monotonic() - t0
            time.sleep(0.1)
    return None


def test_a_request_sent_a_byte_at_a_time_is_cut_at_the_request_deadline(web_sidecar, monkeypatch):
    sc, _ = web_sidecar()
    head = b"GET /metrics HTTP/1.1\r\nHost: x\r\nX-Slow: "
    monkeypatch.setattr(web, "REQUEST_DEADLINE", 60.0)  # the attack, with the deadline far off: it is read on
    assert trickle(sc.http_address, head + b"a" * 10) is None
    monkeypatch.setattr(web, "REQUEST_DEADLINE", 1.0)
    cut = trickle(sc.http_address, head + b"a" * 200)
    assert cut is not None and cut < 4.0, "the server still reads a request trickling in after 4 s"


def test_a_request_head_over_its_byte_limit_gets_431_and_the_connection_closes(web_sidecar):
    # within http.server's own limits (100 headers, 64 KiB a line): 60 such connections ending at
    # EOF once took the sidecar to 2.9 GB
    sc, base = web_sidecar()
    head = b"GET /healthz HTTP/1.1\r\nHost: x\r\n" + b"".join(b"X-%02d: " % i + b"v" * 1000 + b"\r\n" for i in range(98))
    assert web.MAX_HEAD_BYTES < len(head) + 2 < 100 * 1024
    with socket.create_connection(sc.http_address) as client:
        client.sendall(head + b"\r\n")
        client.settimeout(5)
        answer = client.recv(65536)
        assert answer.startswith(b"HTTP/1.1 431"), answer[:80]
        assert closed_by_server(client, within=5.0)
    assert get(base, "/healthz")[0] == 200


def test_connections_beyond_the_limit_get_503_and_no_thread(web_sidecar, monkeypatch):
    """Beyond MAX_CONNECTIONS, when none of them is idle (each has begun a request: a slow
    client's, cut at its REQUEST_DEADLINE), a new connection is refused."""
    monkeypatch.setattr(web, "MAX_CONNECTIONS", 8)
    sc, base = web_sidecar()
    before = http_threads()
    idle = [socket.create_connection(sc.http_address) for _ in range(30)]
    for s in idle:
        s.sendall(b"GET /metrics HTTP/1.1\r\n")  # a request begun, its headers still to come
    try:
        time.sleep(0.5)  # the accepting thread takes every one of them
        assert http_threads() - before <= 8
        extra = socket.create_connection(sc.http_address)
        extra.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        extra.settimeout(5)
        try:
            answer = extra.recv(4096)
        except ConnectionResetError:  # the refusal may reach the client as a reset
            answer = b""
        extra.close()
        assert answer == b"" or answer.startswith(b"HTTP/1.1 503")
    finally:
        for s in idle:
            s.close()
    assert wait_until(lambda: get(base, "/healthz")[0] == 200, timeout=5)


def test_idle_keep_alive_connections_at_the_limit_give_way_to_a_new_one(web_sidecar, monkeypatch):
    """Connections that wait for their next request hold a thread each: at the limit, the one
    idle longest is closed for a new connection. Before, 64 of them, one small request each 8 s,
    kept /healthz (a liveness probe) at 503 for as long as they stayed."""
    monkeypatch.setattr(web, "MAX_CONNECTIONS", 8)
    sc, base = web_sidecar()
    held = []
    try:
        held += answered_connections(sc.http_address, "/metrics", 8)  # kept alive, waiting for a next request
        assert get(base, "/healthz")[0] == 200
        assert sum(closed_by_server(s, within=0.5) for s in held) == 1  # the one idle longest
    finally:
        for s in held:
            s.close()


def test_http_requests_beyond_the_rate_wait_for_their_turn(web_sidecar, monkeypatch):
    """However many connections send them, requests are read at most HTTP_REQUESTS_PER_SECOND
    (a burst of HTTP_REQUEST_BURST): the rest wait before they are read, each on its own
    thread, so a flood costs the serving thread's GIL share nothing beyond that rate. Before, 60
    keep-alive connections sending 60 kB requests raised a calm robot's p99 4-21x."""
    monkeypatch.setattr(web, "HTTP_REQUESTS_PER_SECOND", 20.0)
    monkeypatch.setattr(web, "HTTP_REQUEST_BURST", 5)
    sc, base = web_sidecar()
    with socket.create_connection(sc.http_address) as s:
        s.settimeout(10)
        t0 = time.monotonic()
        for _ in range(25):
            s.sendall(b"GET /nothing HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            answer = b""
            while b"}" not in answer:
                answer += s.recv(65536)
            assert answer.startswith(b"HTTP/1.1 404")
        took = time.monotonic() - t0
    assert took >= (25 - 5) / 20.0 * 0.9, took


def test_healthz_requests_share_the_serving_loops_answers(web_sidecar):
    """Each /healthz asked the serving loop on its own; now they share its answers as the other
    pages share snapshots (at most one every SNAPSHOT_INTERVAL)."""
    sc, base = web_sidecar()
    calls: list[float] = []
    run = sc.run_on_serving_thread
    sc.run_on_serving_thread = lambda fn, timeout=2.0: (calls.append(time.monotonic()), run(fn, timeout))[1]
    statuses: list[int] = []

    def probe() -> None:
        for _ in range(10):
            statuses.append(get(base, "/healthz")[0])

    threads = [threading.Thread(target=probe) for _ in range(8)]
    t0 = time.monotonic()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    seconds = time.monotonic() - t0
    assert statuses.count(200) == 80
    assert len(calls) <= seconds / web.SNAPSHOT_INTERVAL + 3, (len(calls), seconds)


@pytest.mark.parametrize("path", ["/", "/fleet.js", "/api/fleet"])
def test_the_fleet_pages_are_not_served_to_another_host_name(web_sidecar, path):
    """DNS rebinding: a web page an operator opens elsewhere points its own name at the
    sidecar's address, and the browser then reads the fleet page (robot and episode names,
    scores) as that page's. The fleet pages answer only a Host that is an IP address,
    localhost, or a name given with --http-allow-host."""
    sc, base = web_sidecar()
    host, port = sc.http_address
    assert _get_with_host(sc.http_address, path, "evil.example.com")[0] == 403
    assert _get_with_host(sc.http_address, path, f"127.0.0.1:{port}")[0] == 200
    assert _get_with_host(sc.http_address, path, f"localhost:{port}")[0] == 200


def test_metrics_and_health_answer_any_host_name(web_sidecar):
    """What machines read (Prometheus by a DNS name, an orchestrator's probes) holds no robot's
    data and answers any Host."""
    sc, _ = web_sidecar()
    for path in ("/metrics", "/healthz", "/readyz"):
        assert _get_with_host(sc.http_address, path, "sidecar-0.monitoring.svc:9464")[0] == 200


def test_a_host_name_given_with_http_allow_host_is_served_the_fleet_page(inproc_sidecar):
    sc, _ = inproc_sidecar(http=free_http(), http_allow_hosts=["robots.lab"])
    assert _get_with_host(sc.http_address, "/api/fleet", "robots.lab:9464")[0] == 200
    assert _get_with_host(sc.http_address, "/api/fleet", "ROBOTS.LAB")[0] == 200
    assert _get_with_host(sc.http_address, "/api/fleet", "other.lab")[0] == 403


def _get_with_host(address: tuple[str, int], path: str, host: str) -> tuple[int, bytes]:
    with socket.create_connection(address) as s:
        s.sendall(f"GET {path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n".encode())
        s.settimeout(10)
        answer = b""
        while chunk := s.recv(65536):
            answer += chunk
    return int(answer.split(b" ", 2)[1]), answer


def test_an_event_stream_whose_client_never_reads_gives_its_thread_back(web_sidecar, monkeypatch):
    monkeypatch.setattr(web, "SEND_TIMEOUT", 1.0)
    sc, _ = web_sidecar()
    history = sc._http.history
    # a first update of ~9 MB: more than the kernel buffers of the connection hold (4 MB each way)
    sc.run_on_serving_thread(lambda: fill(history, robots=history.max_episodes, steps=history.max_points), timeout=60)
    before = http_threads()
    reader = socket.socket()
    reader.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    reader.connect(sc.http_address)
    reader.sendall(b"GET /events HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
    try:
        assert wait_until(lambda: http_threads() == before + 1, timeout=5)
        assert wait_until(lambda: http_threads() == before, timeout=10), "the stream's thread waits on its reader forever"
    finally:
        reader.close()


def test_event_streams_beyond_the_limit_get_503(web_sidecar, monkeypatch):
    monkeypatch.setattr(web, "MAX_EVENT_STREAMS", 2)
    sc, base = web_sidecar()
    streams = []
    try:
        streams += answered_connections(sc.http_address, "/events", 2)
        status, body = get(base, "/events")
        assert status == 503 and "event streams" in json.loads(body)["error"]
        assert get(base, "/metrics")[0] == 200  # the other pages are served meanwhile
    finally:
        for s in streams:
            s.close()


def test_a_client_that_resets_its_connection_leaves_no_traceback(tiny_model):
    address = free_http()
    host, port = address.rsplit(":", 1)
    with SidecarProcess(tiny_model, extra=["--http", address], cwd=ROOT) as sc:
        for _ in range(10):
            s = socket.create_connection((host, int(port)))
            s.sendall(b"GET /metr")
            s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))  # close = RST
            s.close()
        assert get(f"http://{address}", "/healthz")[0] == 200
        time.sleep(0.5)
        text = sc.stderr_text()
    assert "Traceback" not in text and "Connection reset" not in text, text[-2000:]


# ---- HTTP: what it costs the serving loop --------------------------------------------------------

class _Info:
    def __init__(self, robot: str) -> None:
        self.robot, self.episode, self.task = robot, "e1", "task"


class _Msg:
    def __init__(self, step: int) -> None:
        self.step = step


def fill(history, robots: int, steps: int) -> None:
    """``robots`` open traces of ``steps`` scores each, as the engine would report them."""
    infos = [_Info(f"r{i}") for i in range(robots)]
    for k in range(steps):
        history.scored(infos, [_Msg(k)] * robots, [0.25] * robots, [0.5] * robots, [False] * robots)


def timed(fn, durations: list):
    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            durations.append(time.perf_counter() - t0)
    return wrapper


def test_a_snapshot_of_a_fleet_of_long_episodes_holds_the_serving_loop_briefly(web_sidecar):
    sc, base = web_sidecar()
    history = sc._http.history
    sc.run_on_serving_thread(lambda: fill(history, robots=history.max_episodes, steps=history.max_points), timeout=60)
    on_serving_thread: list[float] = []
    sc._http._take = timed(sc._http._take, on_serving_thread)  # _take is what runs on the serving thread
    status, body = get(base, "/api/fleet")
    assert status == 200 and len(json.loads(body)["traces"]) == history.max_episodes
    (took,) = on_serving_thread
    assert took < 0.25, f"a snapshot held the serving loop {took * 1e3:.0f} ms"


def _scrape_flood(base: str, seconds: float = 1.0, clients: int = 8) -> list[int]:
    """``clients`` threads scraping /metrics back to back for ``seconds``: the answers' statuses."""
    stop = time.monotonic() + seconds
    answered: list[int] = []

    def scrape() -> None:
        while time.monotonic() < stop:
            answered.append(get(base, "/metrics")[0])

    threads = [threading.Thread(target=scrape) for _ in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return answered


def test_a_flood_of_scrapes_takes_at_most_one_snapshot_per_interval(web_sidecar):
    sc, base = web_sidecar()
    taken: list[float] = []
    sc._http._take = timed(sc._http._take, taken)
    answered = _scrape_flood(base)
    assert set(answered) == {200} and len(answered) > len(taken)
    # SNAPSHOT_INTERVAL is 0.1 s: 10 or 11 in a second (a few more allowed for a slow machine)
    assert len(taken) <= 15, f"{len(taken)} snapshots for {len(answered)} scrapes in 1 s"


def test_a_flood_of_scrapes_renders_the_metrics_once_per_snapshot(web_sidecar):
    sc, base = web_sidecar()
    (collector,) = [c for c in sc._http.registry._collector_to_names if isinstance(c, web._SidecarCollector)]
    rendered: list[float] = []
    collector.collect = timed(collector.collect, rendered)
    answered = _scrape_flood(base)
    assert set(answered) == {200}
    assert len(rendered) <= 15, f"{len(rendered)} renderings for {len(answered)} scrapes in 1 s"  # one per snapshot


def _first_event(address: tuple[str, int]) -> bytes:
    """Open /events and read its first ``update`` event whole."""
    with socket.create_connection(address) as s:
        s.sendall(b"GET /events HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        s.settimeout(30)
        got = b""
        while b"event: update" not in got or not got.endswith(b"\n\n"):
            chunk = s.recv(1 << 20)
            assert chunk, got[:200]
            got += chunk
    return got


def test_event_streams_opened_together_share_one_rendering_of_the_whole_state(web_sidecar):
    """A stream's first event is the whole page state: made per stream, a review's 8 clients
    reopening /events on a page of 1,024 long episodes took a calm robot's p99 from 2.6 to
    377-523 ms. It is made once per snapshot, as /api/fleet's body is."""
    sc, _ = web_sidecar()
    history = sc._http.history
    sc.run_on_serving_thread(lambda: fill(history, robots=64, steps=64), timeout=60)
    taken: list[float] = []
    rendered: list[float] = []
    sc._http._take = timed(sc._http._take, taken)
    sc._http.fleet_document = timed(sc._http.fleet_document, rendered)
    firsts: list[bytes] = []
    threads = [threading.Thread(target=lambda: firsts.append(_first_event(sc.http_address))) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert len(firsts) == 6 and all(b'"traces"' in f for f in firsts)
    assert len(rendered) <= len(taken) < 6, (len(rendered), len(taken))


def test_whole_fleet_documents_beyond_the_rate_get_429(web_sidecar):
    sc, base = web_sidecar()
    t0 = time.monotonic()
    answered = [get(base, "/api/fleet")[0] for _ in range(40)]
    allowed = 2 * web.FLEET_DOCUMENTS_PER_SECOND + web.FLEET_DOCUMENTS_PER_SECOND * (time.monotonic() - t0) + 1
    assert set(answered) == {200, 429} and answered.count(200) <= allowed, answered
    assert get(base, "/metrics")[0] == 200  # the small pages are not limited


# ---- Zenoh: the status queryable -----------------------------------------------------------------

@pytest.mark.parametrize("episodes", ["-5", "-1", "abc", "1.5", "+2"])
def test_a_status_query_with_a_bad_episode_count_gets_an_error_reply(inproc_sidecar, episodes):
    sc, endpoint = inproc_sidecar()
    client = open_episodes(endpoint, robots=3)
    raw = open_session(mode="client", connect=[endpoint])
    try:
        replies = list(raw.get(f"actprobe/@sidecar/{sc.id}/status?episodes={episodes}", timeout=5))
        assert len(replies) == 1 and replies[0].ok is None
        assert "episodes must be a non-negative integer" in json.loads(replies[0].err.payload.to_bytes())["error"]
        (good,) = list(raw.get(f"actprobe/@sidecar/{sc.id}/status?episodes=2", timeout=5))
        assert len(json.loads(good.ok.payload.to_bytes())["episode_list"]) == 2  # and the sidecar goes on
    finally:
        raw.close()
        client.close()


def test_status_queries_answered_together_list_each_the_top_of_its_own_count(inproc_sidecar):
    sc, endpoint = inproc_sidecar()
    client = open_episodes(endpoint, robots=5)
    raw = open_session(mode="client", connect=[endpoint])
    try:
        handlers = {n: raw.get(f"actprobe/@sidecar/{sc.id}/status?episodes={n}", timeout=5) for n in (0, 1, 3, 10)}
        docs = {n: json.loads(next(iter(h)).ok.payload.to_bytes()) for n, h in handlers.items()}
    finally:
        raw.close()
        client.close()
    assert "episode_list" not in docs[0]
    every = sorted((row["p_max"] for row in docs[10]["episode_list"]), reverse=True)
    assert len(every) == 5
    for n in (1, 3):
        assert sorted((row["p_max"] for row in docs[n]["episode_list"]), reverse=True) == every[:n]


def test_a_flood_of_status_queries_leaves_a_robots_chunks_scored_promptly(inproc_sidecar):
    sc, endpoint = inproc_sidecar()
    client = open_episodes(endpoint, robots=40)
    ep = client.episode("calm", "e1", task=TASKS["task_0"], stride=8)
    chunks = list(random_walk_episode(np.random.default_rng(7), 21))
    ep.score(chunks[0], timeout=10)
    raw = open_session(mode="client", connect=[endpoint])
    replies = {"ok": 0, "err": 0}
    sent = [0]
    lock = threading.Lock()
    flooding = threading.Event()
    flooding.set()

    def on_reply(reply) -> None:
        with lock:
            replies["ok" if reply.ok is not None else "err"] += 1

    def flood() -> None:  # as fast as one session sends them, none awaited
        while flooding.is_set():
            raw.get(f"actprobe/@sidecar/{sc.id}/status?episodes=40", handler=on_reply, timeout=30)
            sent[0] += 1

    flooder = threading.Thread(target=flood)
    flooder.start()
    latencies = []
    try:
        time.sleep(0.5)
        for c in chunks[1:]:
            t0 = time.perf_counter()
            ep.score(c, timeout=30)
            latencies.append(time.perf_counter() - t0)
            time.sleep(0.05)
        flooding.clear()
        flooder.join()
        # each one answered, with the status or at once with "busy" when MAX_PENDING_STATUS wait
        assert wait_until(lambda: replies["ok"] + replies["err"] == sent[0], timeout=30), (replies, sent)
    finally:
        flooding.clear()
        flooder.join()
        raw.close()
        client.close()
    assert max(latencies) < 0.5, f"chunks scored during {sent[0]} status queries: max {max(latencies):.2f} s"


def test_a_status_document_lists_at_most_its_episode_bound(inproc_sidecar, monkeypatch):
    """An episodes=N had no bound: with 10,240 open episodes an answer was 1.2 MB of JSON."""
    from actprobe.sidecar import status as status_module

    monkeypatch.setattr(status_module, "MAX_STATUS_EPISODES", 3)
    sc, endpoint = inproc_sidecar()
    client = open_episodes(endpoint, robots=5)
    raw = open_session(mode="client", connect=[endpoint])
    try:
        (reply,) = list(raw.get(f"actprobe/@sidecar/{sc.id}/status?episodes=100000", timeout=5))
        assert len(json.loads(reply.ok.payload.to_bytes())["episode_list"]) == 3
    finally:
        raw.close()
        client.close()


def test_a_flood_of_status_queries_takes_a_few_documents_a_second(inproc_sidecar):
    """One document was taken per serving turn that had a status query waiting (and one JSON
    text per distinct episodes=N): a flood of them took the serving thread from the robots."""
    from actprobe.sidecar.status import STATUS_REUSE_SECONDS

    sc, endpoint = inproc_sidecar()
    taken = []
    real = sc.status_document
    sc.status_document = lambda episodes=0: taken.append(episodes) or real(episodes)
    raw = open_session(mode="client", connect=[endpoint])
    answered = []
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.0:
            for n in range(8):  # distinct counts
                raw.get(f"actprobe/@sidecar/{sc.id}/status?episodes={n}", handler=answered.append, timeout=10)
            time.sleep(0.002)
        seconds = time.monotonic() - t0
        assert wait_until(lambda: len(answered) > 0 and all(True for _ in answered), 5)
    finally:
        time.sleep(0.5)
        raw.close()
    assert sum(r.ok is not None for r in answered) > 8
    assert len(taken) <= seconds / STATUS_REUSE_SECONDS + 3, f"{len(taken)} documents in {seconds:.2f} s"


QUERIER = """
import sys, zenoh
from actprobe.clients.session import open_session
s = open_session(mode="client", connect=[sys.argv[1]])
print("open", flush=True)
while True:
    s.get(f"actprobe/@sidecar/{sys.argv[2]}/status?episodes=100000", handler=lambda r: None, timeout=60)
"""


@pytest.mark.slow
def test_a_status_querier_that_stops_reading_does_not_stall_the_robots(inproc_sidecar):
    """A reply goes with the querier's congestion control (BLOCK for a plain get): a querier of
    big status documents SIGSTOPped held the serving thread, and so every robot, for 5.4 s."""
    import os
    import signal
    import subprocess
    import sys

    from actprobe.clients import protocol as proto
    from actprobe.clients.msgpack_numpy import packb

    sc, endpoint = inproc_sidecar()
    opener = open_session(mode="client", connect=[endpoint])
    step0 = packb(proto.chunk_message(0, np.zeros((16, 7), np.float32), 1, 1, task=TASKS["task_0"]))
    for r in range(10):  # 10,240 open episodes: a full list was 1.2 MB of JSON
        for e in range(1024):
            opener.put(proto.episode_key("actprobe", f"big{r}", f"e{e}", "chunk"), step0)
            if e % 256 == 255:
                time.sleep(0.05)
    assert wait_until(lambda: sc.status_document()["open_episodes"] >= 10_000, 30)
    client = ProbeClient(endpoint, reply_timeout=10)
    assert client.wait_for_sidecar(10)
    ep = client.episode("calm", "e1", task=TASKS["task_0"], stride=8)
    chunks = list(random_walk_episode(np.random.default_rng(7), 200))
    ep.score(chunks[0], timeout=10)
    querier = subprocess.Popen([sys.executable, "-c", QUERIER, endpoint, sc.id], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    latencies = []
    try:
        assert querier.stdout.readline().strip() == "open"
        time.sleep(1.5)  # answers flowing
        os.kill(querier.pid, signal.SIGSTOP)
        t0, k = time.monotonic(), 1
        while time.monotonic() - t0 < 7.0 and k < len(chunks):
            t = time.perf_counter()
            ep.score(chunks[k], timeout=30)
            latencies.append(time.perf_counter() - t)
            k += 1
            time.sleep(0.02)
    finally:
        querier.kill()
        querier.wait(10)
        client.close()
        opener.close()
    assert max(latencies) < 1.0, f"a robot's chunk waited {max(latencies):.2f} s behind a stopped status querier"


# ---- Zenoh: the replicas' liveliness tokens ------------------------------------------------------

@pytest.mark.parametrize("replica_id", ["a" * 65, "a b", "x%y"])
def test_a_liveliness_token_with_a_malformed_replica_id_takes_no_shard(inproc_sidecar, replica_id):
    sc, endpoint = inproc_sidecar()
    raw = open_session(mode="client", connect=[endpoint])
    try:
        token = raw.liveliness().declare_token(f"actprobe/@sidecar/{replica_id}")
        well_formed = raw.liveliness().declare_token("actprobe/@sidecar/real-replica-2")  # the control: it does
        assert wait_until(lambda: len(sc.engine.owned_shards()) < 256, timeout=5)
        well_formed.undeclare()
        assert wait_until(lambda: len(sc.engine.owned_shards()) == 256, timeout=5), \
            f"a token @sidecar/{replica_id[:20]} holds {256 - len(sc.engine.owned_shards())} shards"
        token.undeclare()
    finally:
        raw.close()
