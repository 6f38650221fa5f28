"""``actprobe tap openpi``: the real openpi client, an openpi-protocol server, a real sidecar.

The policy server (``actprobe.bench.openpi_server``) answers like openpi's: metadata on connect,
msgpack-numpy responses, a traceback text frame and a 1011 close on error, ``GET /healthz``. Its
policy is deterministic (each observation says which chunk of which episode to return). Every
Zenoh session here meets at one router in the test process, whose subscriber sees the chunks and
ends the tap puts and the scores the sidecar puts: what "the sidecar's scores" are below.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import http.client
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest

pytest.importorskip("websockets")
pytest.importorskip("openpi_client")

from openpi_client.websocket_client_policy import WebsocketClientPolicy  # noqa: E402
from websockets.exceptions import ConnectionClosedError, InvalidStatus  # noqa: E402

from actprobe.bench.openpi_server import OpenpiProtocolServer  # noqa: E402
from actprobe.bench.synthetic import TASKS, random_walk_episode  # noqa: E402
from actprobe.clients.session import zenoh_config  # noqa: E402
from actprobe.clients.taps.openpi import OpenpiTap, OpenpiTapConfig, robot_name  # noqa: E402

from conftest import ROOT, free_endpoint, wait_until  # noqa: E402

# openpi-client 0.1.2 opens its connection without a context manager; websockets >= 14 warns
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

STRIDE = 8
PROMPTS = [TASKS["task_0"], TASKS["task_1"], TASKS["task_2"]]
BANK = {prompt: random_walk_episode(np.random.default_rng(i), 30, stride=STRIDE, fail=bool(i % 2))
        for i, prompt in enumerate(PROMPTS)}


def free_port() -> int:
    return int(free_endpoint().rsplit(":", 1)[1])


def policy(obs: dict) -> dict:
    """Deterministic: the chunk ``obs["step"]`` of the prompt's episode, and fields of other types."""
    if "explode" in obs:
        raise ValueError(f"policy failed on purpose: {obs['explode']}")
    k = int(obs["step"])
    return {"actions": BANK[obs.get("prompt") or PROMPTS[0]][k], "state": np.arange(k, k + 3, dtype=np.int64),
            "info": {"step": k, "tags": ["a", b"b"], "x": 0.5}}


def observation(prompt: str, k: int, **extra) -> dict:
    rng = np.random.default_rng(k)
    return {"prompt": prompt, "step": k, "observation/image": rng.integers(0, 255, (32, 32, 3), dtype=np.uint8),
            "observation/state": rng.normal(size=8).astype(np.float32), **extra}


def same(a, b) -> bool:
    """Deep equality with arrays compared by dtype, shape and value."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


def offline_p(model, chunks, task) -> np.ndarray:
    from actprobe.models.artifact import load_probe
    from actprobe.models.features import episode_features

    probe, emb = load_probe(model)
    return probe.score([episode_features(chunks, STRIDE, probe.features)], emb.embed(task)[None])[0]


class Wire:
    """A Zenoh router every session connects to; its subscriber records each protocol message."""

    def __init__(self) -> None:
        import zenoh

        self.endpoint = free_endpoint()
        self.session = zenoh.open(zenoh_config("router", listen=[self.endpoint]))
        self.messages: list[tuple[str, str, str, dict]] = []  # (kind, robot, episode, message)
        self._sub = self.session.declare_subscriber("actprobe/**", self._on_sample)

    def _on_sample(self, sample) -> None:  # a Zenoh thread: record and return
        parts = str(sample.key_expr).split("/")
        msg = msgpack.unpackb(sample.payload.to_bytes(), raw=False, strict_map_key=False)
        self.messages.append((parts[-1], parts[-3], parts[-2], msg))

    def of(self, kind: str, robot: str | None = None) -> list[tuple[str, str, dict]]:
        return [(r, e, m) for k, r, e, m in list(self.messages) if k == kind and robot in (None, r)]

    def episodes(self, robot: str | None = None) -> list[tuple[str, str]]:
        """(robot, episode) in the order their step-0 chunks were put."""
        return [(r, e) for r, e, m in self.of("chunk", robot) if m["step"] == 0 and not m.get("replay")]

    def scores(self, robot: str, episode: str) -> dict[int, dict]:
        return {m["step"]: m for r, e, m in self.of("score", robot) if e == episode and m["status"] == "ok"}

    def ends(self, robot: str | None = None) -> dict[tuple[str, str], dict]:
        return {(r, e): m for r, e, m in self.of("end", robot)}

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


@pytest.fixture
def wire():
    w = Wire()
    yield w
    w.close()


@pytest.fixture
def server():
    with OpenpiProtocolServer(policy, metadata={"action_horizon": 16, "robot": "sim"}) as s:
        yield s


@pytest.fixture
def make_tap(wire):
    taps: list[OpenpiTap] = []

    def make(upstream: str, **overrides) -> OpenpiTap:
        settings = {"listen": "127.0.0.1:0", "connect": [wire.endpoint], "stride": STRIDE, **overrides}
        tap = OpenpiTap(OpenpiTapConfig(upstream=upstream, **settings)).start()
        taps.append(tap)
        return tap

    yield make
    for tap in taps:
        tap.close()


@pytest.fixture
def sidecar(inproc_sidecar, wire):
    """An in-process sidecar connected to the router; returns the Sidecar."""
    sc, _endpoint = inproc_sidecar(connect=[wire.endpoint])
    return sc


def run_episode(client: WebsocketClientPolicy, prompt: str, steps: int, start: int = 0, **extra) -> list[dict]:
    return [client.infer(observation(prompt, k, **extra)) for k in range(start, start + steps)]


def wait_for_sidecar(tap: OpenpiTap) -> None:
    assert tap.wait_for_sidecar(15), "the tap's reporter never saw the sidecar"


# ---- frames pass unchanged ----------------------------------------------------------------------

def test_responses_and_observations_through_the_tap_equal_a_direct_connection(server, make_tap):
    tap = make_tap(server.url)  # no sidecar at all: the traffic must not care
    direct = WebsocketClientPolicy(server.url)
    direct_out = run_episode(direct, PROMPTS[0], 12)
    direct_frames, server.received[:] = list(server.received), []
    tapped = WebsocketClientPolicy(tap.url)
    tapped_out = run_episode(tapped, PROMPTS[0], 12)
    assert same(tapped.get_server_metadata(), direct.get_server_metadata())
    assert all(same(a, b) for a, b in zip(tapped_out, direct_out)) and len(tapped_out) == 12
    assert server.received == direct_frames  # what the server got is byte for byte the same


def test_healthz_and_plain_http_are_answered_by_the_policy_server(server, make_tap):
    tap = make_tap(server.url)

    def get(port: int, path: str) -> tuple[int, bytes]:
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
        conn.request("GET", path)
        resp = conn.getresponse()
        out = (resp.status, resp.read())
        conn.close()
        return out

    assert get(tap.address[1], "/healthz") == get(server.port, "/healthz") == (200, b"OK\n")
    assert get(tap.address[1], "/other") == get(server.port, "/other")  # the server's 426, relayed


def test_an_unreachable_upstream_is_answered_502(make_tap):
    tap = make_tap(f"ws://127.0.0.1:{free_port()}", open_timeout=2)
    with pytest.raises(InvalidStatus) as info:
        WebsocketClientPolicy(tap.url)
    assert info.value.response.status_code == 502
    conn = http.client.HTTPConnection("127.0.0.1", tap.address[1], timeout=5)
    conn.request("GET", "/healthz")
    assert conn.getresponse().status == 502


def test_a_server_traceback_and_its_close_code_pass_through(server, make_tap):
    tap = make_tap(server.url)
    seen = []
    for url in (server.url, tap.url):
        client = WebsocketClientPolicy(url)
        client.infer(observation(PROMPTS[0], 0))
        with pytest.raises(RuntimeError, match="policy failed on purpose: boom") as error:
            client.infer(observation(PROMPTS[0], 1, explode="boom"))
        with pytest.raises(ConnectionClosedError) as closed:
            client.infer(observation(PROMPTS[0], 2))
        seen.append((str(error.value).splitlines()[0], closed.value.rcvd.code, closed.value.rcvd.reason))
    assert seen[0] == seen[1] and seen[0][1] == 1011


def test_the_clients_path_query_and_api_key_reach_the_server(server, make_tap):
    tap = make_tap(server.url)
    WebsocketClientPolicy(tap.url + "/?robot=arm-9", api_key="secret-key")
    path, headers = server.requests[-1]
    assert path == "/?robot=arm-9"
    assert headers.get("Authorization") == "Api-Key secret-key"


# ---- the sidecar's view ---------------------------------------------------------------------------

def test_the_sidecars_scores_of_tapped_chunks_equal_offline_scores(server, make_tap, sidecar, wire, tiny_model):
    tap = make_tap(server.url)
    wait_for_sidecar(tap)
    client = WebsocketClientPolicy(tap.url + "/?robot=arm-1")
    for prompt in PROMPTS[:2]:
        run_episode(client, prompt, 20)
    assert wait_until(lambda: sum(len(wire.scores("arm-1", e)) for _, e in wire.episodes("arm-1")) == 40, 15)
    for (_robot, episode), prompt in zip(wire.episodes("arm-1"), PROMPTS[:2]):
        scores = wire.scores("arm-1", episode)
        np.testing.assert_allclose([scores[k]["p"] for k in range(20)], offline_p(tiny_model, BANK[prompt][:20], prompt),
                                   atol=1e-5)


def test_each_new_prompt_starts_a_new_episode(server, make_tap, sidecar, wire):
    tap = make_tap(server.url)
    wait_for_sidecar(tap)
    client = WebsocketClientPolicy(tap.url + "/?robot=arm-1")
    for prompt, steps in zip(PROMPTS, (5, 7, 4)):
        run_episode(client, prompt, steps)
    assert wait_until(lambda: len(wire.of("chunk", "arm-1")) == 16 and len(wire.ends("arm-1")) == 2, 10)
    episodes = wire.episodes("arm-1")
    assert len(episodes) == 3  # and the third is still open
    chunks = [(e, m) for _r, e, m in wire.of("chunk", "arm-1")]
    for (_r, episode), prompt, steps in zip(episodes, PROMPTS, (5, 7, 4)):
        mine = [m for e, m in chunks if e == episode]
        assert [m["step"] for m in mine] == list(range(steps)) and mine[0]["task"] == prompt
    assert [wire.ends("arm-1")[ep]["meta"]["ended_by"] for ep in episodes[:2]] == ["new_prompt", "new_prompt"]


def test_a_new_connection_starts_a_new_episode_and_closing_ends_it(server, make_tap, sidecar, wire):
    tap = make_tap(server.url, robot="cell-2")
    wait_for_sidecar(tap)
    for _ in range(2):
        client = WebsocketClientPolicy(tap.url)
        run_episode(client, PROMPTS[0], 4)
        client._ws.close()
    assert wait_until(lambda: len(wire.ends("cell-2")) == 2, 5)
    assert len(wire.episodes("cell-2")) == 2
    assert {m["outcome"] for m in wire.ends("cell-2").values()} == {"unknown"}
    assert {m["meta"]["ended_by"] for m in wire.ends("cell-2").values()} == {"closed"}


def test_an_idle_gap_starts_a_new_episode(server, make_tap, sidecar, wire):
    tap = make_tap(server.url, idle_gap=0.3)
    wait_for_sidecar(tap)
    client = WebsocketClientPolicy(tap.url + "/?robot=arm-1")
    run_episode(client, PROMPTS[0], 3)
    time.sleep(0.5)
    run_episode(client, PROMPTS[0], 3, start=3)
    assert wait_until(lambda: len(wire.of("chunk", "arm-1")) == 6, 10)
    assert len(wire.episodes("arm-1")) == 2
    assert wait_until(lambda: [m["meta"]["ended_by"] for m in wire.ends("arm-1").values()] == ["idle_gap"], 5)


def test_a_server_slower_than_the_idle_gap_splits_no_episode(make_tap, sidecar, wire):
    """The gap is the robot's pause, from a response to its next request. Measured between two
    responses, a server taking 1.2 s per inference behind --idle-gap 1 made every chunk an
    episode of its own (a review's run)."""
    def slow(obs: dict) -> dict:
        time.sleep(0.5)
        return policy(obs)

    with OpenpiProtocolServer(slow, metadata={"action_horizon": 16, "robot": "sim"}) as server:
        tap = make_tap(server.url, idle_gap=0.3)
        wait_for_sidecar(tap)
        client = WebsocketClientPolicy(tap.url + "/?robot=arm-1")
        run_episode(client, PROMPTS[0], 4)  # back to back: no pause at all
        assert wait_until(lambda: len(wire.of("chunk", "arm-1")) == 4, 10)
    assert len(wire.episodes("arm-1")) == 1


def test_the_episode_end_key_ends_the_episode_with_its_outcome(server, make_tap, sidecar, wire):
    tap = make_tap(server.url)
    wait_for_sidecar(tap)
    client = WebsocketClientPolicy(tap.url + "/?robot=arm-1")
    run_episode(client, PROMPTS[0], 4)
    run_episode(client, PROMPTS[0], 1, start=4, **{"actprobe/episode_end": "success"})  # the 4 before succeeded
    run_episode(client, PROMPTS[0], 2, start=5)
    assert wait_until(lambda: len(wire.of("chunk", "arm-1")) == 7 and wire.ends("arm-1"), 10)
    first, second = wire.episodes("arm-1")
    assert list(wire.ends("arm-1")) == [first] and wire.ends("arm-1")[first]["outcome"] == "success"
    steps = {ep: [m["step"] for _r, e, m in wire.of("chunk", "arm-1") if e == ep[1]] for ep in (first, second)}
    assert steps == {first: [0, 1, 2, 3], second: [0, 1, 2]}  # the marked observation's chunk opens the next


def test_two_robots_through_one_tap_are_told_apart_by_the_query(server, make_tap, sidecar, wire, tiny_model):
    tap = make_tap(server.url)
    wait_for_sidecar(tap)
    errors = []

    def robot(name: str, prompt: str) -> None:
        try:
            run_episode(WebsocketClientPolicy(tap.url + f"/?robot={name}"), prompt, 15)
        except Exception as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=robot, args=(f"arm-{i}", PROMPTS[i])) for i in (1, 2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors
    assert wait_until(lambda: all(len(wire.episodes(f"arm-{i}")) == 1 for i in (1, 2)), 10)
    for i in (1, 2):
        (_r, episode), = wire.episodes(f"arm-{i}")
        assert wait_until(lambda: len(wire.scores(f"arm-{i}", episode)) == 15, 10)
        scores = wire.scores(f"arm-{i}", episode)
        np.testing.assert_allclose([scores[k]["p"] for k in range(15)],
                                   offline_p(tiny_model, BANK[PROMPTS[i]][:15], PROMPTS[i]), atol=1e-5)


def test_the_robot_name_is_the_query_else_the_flag_else_the_peer_address():
    assert robot_name("arm-1", "cell-2", ("127.0.0.1", 5000)) == "arm-1"
    assert robot_name("bad/name", "cell-2", ("127.0.0.1", 5000)) == "cell-2"  # an invalid key chunk is ignored
    assert robot_name(None, "cell-2", ("127.0.0.1", 5000)) == "cell-2"
    assert robot_name(None, None, ("127.0.0.1", 5000)) == "127.0.0.1-5000"
    assert robot_name(None, None, ("::1", 5000, 0, 0)) == "1-5000"


# ---- the sidecar down, stopped, restarted ---------------------------------------------------------

def _latencies(client: WebsocketClientPolicy, prompt: str, start: int, n: int) -> list[float]:
    out = []
    for k in range(start, start + n):
        t = time.perf_counter()
        response = client.infer(observation(prompt, k))
        out.append(time.perf_counter() - t)
        assert np.array_equal(response["actions"], BANK[prompt][k])
    return out


def test_the_tap_survives_the_sidecar_being_killed_and_restarted(server, make_tap, wire, start_sidecar_process,
                                                                 tiny_model):
    sc, endpoint = start_sidecar_process(None, "--connect", wire.endpoint)
    tap = make_tap(server.url)
    wait_for_sidecar(tap)
    client = WebsocketClientPolicy(tap.url + "/?robot=arm-1")
    prompt = PROMPTS[1]
    _latencies(client, prompt, 0, 10)
    assert wait_until(lambda: len(wire.episodes("arm-1")) == 1, 10)
    (_r, episode), = wire.episodes("arm-1")
    assert wait_until(lambda: len(wire.scores("arm-1", episode)) == 10, 10)
    sc.kill()
    _latencies(client, prompt, 10, 5)  # answered while no sidecar runs
    start_sidecar_process(endpoint, "--connect", wire.endpoint)
    _latencies(client, prompt, 15, 10)
    # the client replays the episode to the new sidecar: every step scored, as if never interrupted
    assert wait_until(lambda: len(wire.scores("arm-1", episode)) == 25, 30)
    scores = wire.scores("arm-1", episode)
    np.testing.assert_allclose([scores[k]["p"] for k in range(25)], offline_p(tiny_model, BANK[prompt][:25], prompt),
                               atol=1e-5)


@pytest.mark.parametrize("outage", ["killed", "stopped"])
def test_policy_traffic_goes_on_at_the_same_latency_while_the_sidecar_is_out(server, make_tap, wire,
                                                                             start_sidecar_process, outage):
    sc, _endpoint = start_sidecar_process(None, "--connect", wire.endpoint)
    tap = make_tap(server.url)
    wait_for_sidecar(tap)
    client = WebsocketClientPolicy(tap.url + "/?robot=arm-1")
    prompt = PROMPTS[0]
    _latencies(client, prompt, 0, 5)  # warm-up
    up = _latencies(client, prompt, 0, 30)
    if outage == "killed":
        sc.kill()
    else:
        sc.send_signal(signal.SIGSTOP)  # alive, connected, answering nothing: a sidecar as slow as can be
    try:
        out = _latencies(client, prompt, 0, 30)
    finally:
        if outage == "stopped":
            sc.send_signal(signal.SIGCONT)
    assert np.median(out) < 3 * np.median(up) + 0.002, (np.median(up), np.median(out))
    assert tap.stats()["responses"] == 65


def test_a_full_queue_drops_chunks_and_cuts_the_episode_as_aborted(sidecar, wire):
    """A turn the reporter cannot take at once is dropped, never waited for; the episode it
    belonged to ends as aborted (it now misses a chunk) and the next chunk opens a new one."""
    from actprobe.clients import ProbeClient
    from actprobe.clients.taps.reporter import ChunkReporter, EpisodeRules, Turn

    with ProbeClient(wire.endpoint) as client:
        assert client.wait_for_sidecar(15)
        reporter = ChunkReporter(client, EpisodeRules(stride=STRIDE), max_pending=1)
        stream = reporter.open_stream("arm-q")
        release = threading.Event()
        chunks = BANK[PROMPTS[0]]

        def slow_turn() -> Turn:  # a decoder that takes its time: the worker is busy
            release.wait(10)
            return Turn(chunks[0], PROMPTS[0])

        assert reporter.submit(stream, slow_turn)
        assert wait_until(lambda: reporter.pending == 0, 5)  # taken by the worker, which now waits
        assert reporter.submit(stream, Turn(chunks[1], PROMPTS[0]))
        assert not reporter.submit(stream, Turn(chunks[2], PROMPTS[0]))  # one queued already: dropped
        release.set()
        assert wait_until(lambda: reporter.pending == 0, 5)
        assert reporter.submit(stream, Turn(chunks[3], PROMPTS[0]))
        assert reporter.drain()
        reporter.close()
        assert reporter.stats()["dropped"] == 1
        assert wait_until(lambda: len(wire.of("chunk", "arm-q")) == 3 and wire.ends("arm-q"), 5)
        first, second = wire.episodes("arm-q")
        assert wire.ends("arm-q")[first]["outcome"] == "aborted"
        assert wire.ends("arm-q")[first]["meta"]["ended_by"] == "dropped_chunk"
        sent = {ep: [m["actions"] for _r, e, m in wire.of("chunk", "arm-q") if e == ep[1]] for ep in (first, second)}
        assert [len(sent[first]), len(sent[second])] == [2, 1]  # chunks 0, 1 | the gap | chunk 3 opens the next


def test_a_chunk_the_sidecar_refuses_cuts_the_episode_as_aborted_and_the_next_opens_a_new_one(sidecar, wire):
    """The robot ran the refused chunk, so the episode misses it, as with a dropped one. Before,
    the episode went on: the next chunks took the refused one's step, and the sidecar scored
    and logged an episode with a chunk missing from its middle that looked whole."""
    from actprobe.clients import ProbeClient
    from actprobe.clients.taps.reporter import ChunkReporter, EpisodeRules, Turn

    chunks = BANK[PROMPTS[0]]
    too_long = np.zeros((129, chunks[0].shape[1]), np.float32)  # over the sidecar's max_horizon (128)
    with ProbeClient(wire.endpoint) as client:
        assert client.wait_for_sidecar(15)
        reporter = ChunkReporter(client, EpisodeRules(stride=STRIDE))
        stream = reporter.open_stream("arm-r")
        for c in [chunks[0], chunks[1], too_long]:
            assert reporter.submit(stream, Turn(c, PROMPTS[0]))
        assert wait_until(lambda: reporter.stats().get("refused_bad_shape") == 1, 10), reporter.stats()
        for c in chunks[3:5]:
            assert reporter.submit(stream, Turn(c, PROMPTS[0]))
        assert reporter.drain()
        assert wait_until(lambda: len(wire.episodes("arm-r")) == 2 and len(wire.ends("arm-r")) == 1, 10), wire.episodes("arm-r")
        first, second = wire.episodes("arm-r")
        steps = lambda: [m["step"] for _r, e, m in wire.of("chunk", "arm-r") if e == second[1]]  # noqa: E731
        assert wait_until(lambda: len(steps()) == 2, 10), steps()  # both seen on the wire
        reporter.close()
        assert wire.ends("arm-r")[first]["outcome"] == "aborted"
        assert wire.ends("arm-r")[first]["meta"]["ended_by"] == "refused_chunk"
        assert steps() == [0, 1]


def test_an_episode_that_reaches_max_chunks_is_ended_and_the_next_opens(sidecar, wire):
    """The client keeps an open episode's every chunk for a resync: one that nothing ended (one
    prompt, no pause) had grown the tap's memory without a limit."""
    from actprobe.clients import ProbeClient
    from actprobe.clients.taps.reporter import ChunkReporter, EpisodeRules, Turn

    chunks = BANK[PROMPTS[0]]
    with ProbeClient(wire.endpoint) as client:
        assert client.wait_for_sidecar(15)
        reporter = ChunkReporter(client, EpisodeRules(stride=STRIDE, max_chunks=3))
        stream = reporter.open_stream("arm-m")
        for c in chunks[:7]:
            assert reporter.submit(stream, Turn(c, PROMPTS[0]))
        assert reporter.drain()
        assert wait_until(lambda: len(wire.episodes("arm-m")) == 3 and len(wire.ends("arm-m")) == 2, 10)
        first, second, third = wire.episodes("arm-m")
        assert [m["step"] for _r, e, m in wire.of("chunk", "arm-m") if e == third[1]] == [0]
        assert wire.ends("arm-m")[first]["meta"]["ended_by"] == "max_chunks"
        assert reporter.stats()["episodes_ended_max_chunks"] == 2
        reporter.close()


def test_max_chunks_must_be_a_count():
    from actprobe.clients.taps.reporter import EpisodeRules

    with pytest.raises(ValueError, match="max_chunks must be an integer >= 0"):
        EpisodeRules(max_chunks=-1)


# ---- --annotate ----------------------------------------------------------------------------------

def test_annotate_adds_each_chunks_own_score_when_it_is_ready_in_time(server, make_tap, sidecar, wire, tiny_model):
    tap = make_tap(server.url, annotate=True, annotate_budget_ms=2000)
    wait_for_sidecar(tap)
    client = WebsocketClientPolicy(tap.url + "/?robot=arm-1")
    out = run_episode(client, PROMPTS[1], 12)
    assert all(r["actprobe"]["fresh"] for r in out)
    assert [r["actprobe"]["step"] for r in out] == list(range(12))
    np.testing.assert_allclose([r["actprobe"]["p"] for r in out], offline_p(tiny_model, BANK[PROMPTS[1]][:12], PROMPTS[1]),
                               atol=1e-5)
    assert np.array_equal([r["actprobe"]["p_max"] for r in out], np.maximum.accumulate([r["actprobe"]["p"] for r in out]))
    assert all(same({k: v for k, v in r.items() if k != "actprobe"}, policy(observation(PROMPTS[1], k)))
               for k, r in enumerate(out))


def test_annotate_with_no_score_in_time_carries_the_latest_known(server, make_tap, sidecar, wire):
    tap = make_tap(server.url, annotate=True, annotate_budget_ms=0)
    wait_for_sidecar(tap)
    client = WebsocketClientPolicy(tap.url + "/?robot=arm-1")
    out = []
    for k in range(10):
        out.append(client.infer(observation(PROMPTS[0], k)))
        assert wait_until(lambda: tap.stats().get("scores", 0) == k + 1, 10)  # known before request k + 1
    entries = [r["actprobe"] for r in out]
    assert not any(e["fresh"] for e in entries)
    assert entries[0]["step"] is None and entries[0]["p"] is None  # nothing known yet
    assert [e["step"] for e in entries[1:]] == list(range(9))  # the previous chunk's score
    assert all(same({k: v for k, v in r.items() if k != "actprobe"}, policy(observation(PROMPTS[0], k)))
               for k, r in enumerate(out))


@pytest.mark.parametrize("boundary", ["new_prompt", "marked", "first_prompt"])
def test_annotate_never_carries_the_previous_episodes_score_into_the_next(server, make_tap, sidecar, wire, boundary):
    """With no fresh score in time, the first response of a new episode had carried the last one
    of the episode before, ``alert`` included: a robot stopping on it would stop at the start of
    every next episode (a review's run)."""
    from actprobe.clients.taps.reporter import OBS_EPISODE_END

    # first_prompt: turns without a prompt (the episode's task from --task), then one with a prompt
    tap = make_tap(server.url, annotate=True, annotate_budget_ms=0, task=PROMPTS[0])
    wait_for_sidecar(tap)
    client = WebsocketClientPolicy(tap.url + "/?robot=arm-1")
    for k in range(4):
        obs = observation(PROMPTS[0], k)
        if boundary == "first_prompt":
            del obs["prompt"]
        client.infer(obs)
        assert wait_until(lambda: tap.stats().get("scores", 0) == k + 1, 10)  # known before the next request
    nxt = observation(PROMPTS[0], 0, **{OBS_EPISODE_END: "failure"}) if boundary == "marked" else \
        observation(PROMPTS[1], 0)
    first = client.infer(nxt)["actprobe"]
    assert first["step"] is None and first["p"] is None and first["alert"] is None, first
    assert wait_until(lambda: tap.stats().get("scores", 0) == 5, 10)
    assert client.infer(observation(PROMPTS[0] if boundary == "marked" else PROMPTS[1], 1))["actprobe"]["step"] == 0


# ---- the command -----------------------------------------------------------------------------------

@contextlib.contextmanager
def tap_command(server, port: int, connect: str, *extra: str, new_session: bool = False):
    """``actprobe tap openpi`` in a subprocess (``new_session``: in a process group of its own, as
    systemd or a terminal starts it), its first stdout line read; killed at the end if it still
    runs."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "actprobe.cli", "tap", "openpi", "--upstream", server.url, "--listen",
         f"127.0.0.1:{port}", "--connect", connect, "--robot", "cli-arm", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env={**os.environ, "PYTHONUNBUFFERED": "1"},
        start_new_session=new_session)
    try:
        proc.first_line = proc.stdout.readline()
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(5)
        proc.stdout.close()
        proc.stderr.close()


def test_tap_openpi_command_serves_until_sigterm(server, wire, tmp_path):
    port = free_port()
    with tap_command(server, port, wire.endpoint, "--stride", str(STRIDE)) as proc:
        line = proc.first_line
        assert line.startswith(f"actprobe tap openpi: ws://127.0.0.1:{port} -> {server.url}"), line
        out = run_episode(WebsocketClientPolicy(f"ws://127.0.0.1:{port}"), PROMPTS[0], 3)
        assert np.array_equal(out[2]["actions"], BANK[PROMPTS[0]][2])
        assert wait_until(lambda: len(wire.of("chunk", "cli-arm")) == 3, 10)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 0
        err = proc.stderr.read()
        assert '"responses": 3' in err and "no sidecar reachable" not in err


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_to_the_taps_process_group_still_ends_the_open_episode(server, wire, sig):
    """systemd's stop and a terminal's Ctrl-C signal the whole group, the reporter process too:
    it had died at once, and no end reached the sidecar."""
    with tap_command(server, free_port(), wire.endpoint, "--stride", str(STRIDE), new_session=True) as proc:
        port = int(proc.first_line.split("ws://127.0.0.1:", 1)[1].split(" ", 1)[0])
        robot = WebsocketClientPolicy(f"ws://127.0.0.1:{port}")  # its connection stays open: the episode too
        run_episode(robot, PROMPTS[0], 3)
        assert wait_until(lambda: len(wire.of("chunk", "cli-arm")) == 3, 10)
        assert not wire.of("end", "cli-arm")
        os.killpg(proc.pid, sig)
        assert proc.wait(20) == 0
        assert wait_until(lambda: wire.of("end", "cli-arm"), 10), "no end reached the wire"
        assert "Traceback" not in proc.stderr.read()


def test_tap_openpi_says_when_no_sidecar_is_reachable_at_its_endpoint(server):
    """A wrong --connect had been silent until an end went unacknowledged (10 s), and then blamed
    an old sidecar."""
    nowhere = free_endpoint()
    with tap_command(server, free_port(), nowhere) as proc:
        assert proc.first_line.startswith("actprobe tap openpi:")
        time.sleep(4.0)  # past the client's 2 s grace
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 0
        assert f"no sidecar reachable at {nowhere}" in proc.stderr.read()


def test_tap_openpi_command_refuses_a_bad_upstream_in_one_line():
    r = subprocess.run([sys.executable, "-m", "actprobe.cli", "tap", "openpi", "--upstream", "http://127.0.0.1:1"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == ["actprobe tap openpi: upstream must be a ws:// or wss:// URL with a host, "
                                             "got 'http://127.0.0.1:1'"]


def test_a_turns_own_stride_goes_with_its_chunk(sidecar, wire):
    """Frameworks whose chunks arrive at a varying pace (LeRobot async) give each turn its stride."""
    from actprobe.clients import ProbeClient
    from actprobe.clients.taps.reporter import ChunkReporter, EpisodeRules, Turn

    with ProbeClient(wire.endpoint) as client:
        assert client.wait_for_sidecar(15)
        reporter = ChunkReporter(client, EpisodeRules(stride=STRIDE))
        stream = reporter.open_stream("arm-s")
        for k, stride in enumerate((None, 3, 11)):
            reporter.submit(stream, Turn(BANK[PROMPTS[0]][k], PROMPTS[0], stride=stride))
        assert reporter.drain()
        assert wait_until(lambda: len(wire.of("chunk", "arm-s")) == 3, 5)
        assert [m["stride"] for _r, _e, m in wire.of("chunk", "arm-s")] == [STRIDE, 3, 11]
        reporter.close()


def test_a_killed_reporter_process_is_restarted_and_the_traffic_never_notices(server, make_tap, sidecar, wire):
    tap = make_tap(server.url)
    wait_for_sidecar(tap)
    client = WebsocketClientPolicy(tap.url + "/?robot=arm-1")
    _latencies(client, PROMPTS[0], 0, 5)
    assert wait_until(lambda: len(wire.of("chunk", "arm-1")) == 5, 10)
    first = tap.link.pid
    os.kill(first, signal.SIGKILL)
    _latencies(client, PROMPTS[0], 5, 10)  # answered while the reporter is gone or starting again
    assert wait_until(lambda: tap.link.pid not in (None, first) and tap.stats().get("reporter_restarts") == 1, 15)
    assert wait_until(lambda: tap.wait_for_sidecar(0.1), 15)
    _latencies(client, PROMPTS[0], 15, 5)
    # the new reporter opened the stream again: its chunks start a new episode, scored as usual
    assert wait_until(lambda: len(wire.episodes("arm-1")) == 2, 15)
    (_r, episode) = wire.episodes("arm-1")[1]
    assert wait_until(lambda: len(wire.scores("arm-1", episode)) == 5, 15)
    assert tap.stats()["responses"] == 20


def test_a_stopped_reporter_process_is_killed_and_replaced_before_its_pipe_grows_without_bound(server, make_tap, wire):
    """A stopped (or hung) reporter reads nothing: the turns for it were dropped, but each
    connection's open and close frames went on piling up in the pipe, 110 kB a second under
    churn, for good, with nothing monitored (an attack helper's run)."""
    from actprobe.clients.taps import reporter_process

    tap = make_tap(server.url)
    tap.link.max_buffer = 1024  # stuck past STUCK_BUFFERS x 1 kB of frames
    stopped = tap.link.pid
    os.kill(stopped, signal.SIGSTOP)
    try:
        for _ in range(3000):  # opens and closes only (the frames that were never dropped), past the OS's pipe buffer
            with socket.create_connection(tap.address, timeout=10) as s:
                s.sendall(b"GET /?robot=churn HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                          b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")
                s.recv(4096)  # the 101: the tap has opened the connection's stream
            if tap.link.pid != stopped:
                break
        assert wait_until(lambda: tap.link.pid not in (None, stopped), 15)
        assert tap.stats().get("reporter_stuck_kills") == 1
        assert tap.link.max_buffer * reporter_process.STUCK_BUFFERS < 16 << 10
    finally:
        try:
            os.kill(stopped, signal.SIGKILL)
        except ProcessLookupError:
            pass


def test_a_stuck_reporter_is_killed_and_counted_once_however_many_frames_come_before_it_is_reaped(server, make_tap):
    """The stuck-pipe check saw the killed process as running until the event loop reaped it, so
    every frame sent in between killed it again and counted one more kill (2 to 5 in a loaded
    machine's runs of the test above). Here the frames come in one event-loop callback, where
    no reaping can happen between them."""
    from actprobe.clients.taps import reporter_process

    tap = make_tap(server.url)
    link = tap.link
    link.max_buffer = 1024
    stopped = link.pid
    os.kill(stopped, signal.SIGSTOP)
    frame = reporter_process._frame({"op": "close_stream", "stream": "x" * 2000})
    done = concurrent.futures.Future()

    def send_many() -> None:  # on the tap's loop: no await, so no reaping, between the frames
        done.set_result([link._send(frame) for _ in range(200)])

    try:
        tap._loop.call_soon_threadsafe(send_many)
        sent = done.result(10)
        assert not all(sent)  # the pipe filled: the later frames were refused
        assert tap.stats().get("reporter_stuck_kills") == 1
        assert wait_until(lambda: link.pid not in (None, stopped), 15)
        assert tap.stats().get("reporter_stuck_kills") == 1
    finally:
        try:
            os.kill(stopped, signal.SIGKILL)
        except ProcessLookupError:
            pass


def test_the_taps_session_comes_from_its_zenoh_config_file_as_written(server, make_tap, sidecar, wire, tmp_path):
    """``--zenoh-config`` alone: the tap's sidecar session uses the file's mode and endpoints
    (before, the built-in loopback endpoint replaced the file's)."""
    config = tmp_path / "tap.json5"
    config.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [wire.endpoint]},
                                  "scouting": {"multicast": {"enabled": False}}}))
    tap = make_tap(server.url, connect=None, zenoh_config=str(config))
    assert tap.config.connect is None
    wait_for_sidecar(tap)
    run_episode(WebsocketClientPolicy(tap.url + "/?robot=arm-9"), PROMPTS[0], 5)
    assert wait_until(lambda: sum(len(wire.scores("arm-9", e)) for _, e in wire.episodes("arm-9")) == 5, 15)


def test_chunks_unscored_when_the_client_closes_are_not_counted_as_refused():
    from actprobe.clients import ProbeClient
    from actprobe.clients.taps.reporter import ChunkReporter, EpisodeRules, Turn

    client = ProbeClient(free_endpoint(), sidecar_grace=0.1)  # no sidecar: the chunks wait for a score
    reporter = ChunkReporter(client, EpisodeRules(stride=STRIDE))
    stream = reporter.open_stream("arm-c")
    for c in BANK[PROMPTS[0]][:3]:
        assert reporter.submit(stream, Turn(c, PROMPTS[0]))
    assert reporter.drain()
    client.close()
    assert wait_until(lambda: reporter.stats().get("unscored_at_close") == 3, 5), reporter.stats()
    stats = reporter.stats()
    assert not any(k.startswith("refused_") for k in stats) and "episodes_ended_refused_chunk" not in stats
    reporter.close()
