"""Episode lifecycle (end frees state; lost robot liveliness and idle timeout close it as
aborted; all logged, also to MCAP), the status queryable, and client-side errors."""

from __future__ import annotations

import contextlib
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from actprobe.clients import ProbeClient, ProbeError, ProtocolError
from actprobe.sidecar.status import fetch_status, format_fleet, format_status
from actprobe.bench.synthetic import TASKS, random_walk_episode

from conftest import free_endpoint, wait_until


def test_end_liveliness_and_idle_close_episodes(inproc_sidecar, tmp_path):
    sc, endpoint = inproc_sidecar(idle_timeout=1.0, log_dir=str(tmp_path / "logs"))
    chunks = random_walk_episode(np.random.default_rng(0), 3)
    # 1. end frees the state
    with ProbeClient(endpoint) as client:
        ep = client.episode("robot-a", "e1", task=TASKS["task_0"], stride=8)
        for c in chunks:
            ep.score(c)
        assert len(sc.table) == 1
        ep.end("success")
        assert wait_until(lambda: len(sc.table) == 0, 5)
        # 3. idle timeout
        ep2 = client.episode("robot-a", "e2", task=TASKS["task_1"], stride=8)
        ep2.score(chunks[0])
        assert wait_until(lambda: sc.stats.episodes_closed["idle"] == 1, 5)
        assert len(sc.table) == 0
        # a chunk after the idle close gets resynced transparently
        assert ep2.score(chunks[1]).step == 1
        ep2.end("failure")
    # 2. the robot's liveliness token disappears with its client session
    client = ProbeClient(endpoint)
    ep3 = client.episode("robot-b", "e3", task=TASKS["task_2"], stride=8)
    ep3.score(chunks[0])
    assert len(sc.table) == 1
    client.close()
    assert wait_until(lambda: sc.stats.episodes_closed["liveliness"] == 1, 10)
    assert len(sc.table) == 0
    assert sc.stats.episodes_closed["end"] == 2

    # everything went to the MCAP log (read while the file is still open: a truncated stream)
    sc.mcap.flush()
    from actprobe.logs.reader import iter_records

    ends = []
    for path in sorted((tmp_path / "logs").glob("*.mcap")):
        for rec in iter_records(path, ["/actprobe/episode"]):
            m = rec.data
            if m["event"] == "end":
                ends.append((m["episode"], m["outcome"], m["reason"]))
    assert ("e1", "success", "end") in ends
    assert ("e2", "aborted", "idle") in ends
    assert ("e3", "aborted", "liveliness") in ends


def test_an_episode_closed_twice_by_idleness_resyncs_both_times(inproc_sidecar):
    """The second loss of state (same sidecar, after a replay to it) is replayed from step 0 too."""
    sc, endpoint = inproc_sidecar(idle_timeout=1.0)
    chunks = random_walk_episode(np.random.default_rng(6), 6)
    with ProbeClient(endpoint, reply_timeout=10) as client:
        ep = client.episode("robot-idle", "e1", task=TASKS["task_0"], stride=8)
        ep.score(chunks[0])
        assert wait_until(lambda: sc.stats.episodes_closed["idle"] == 1, 5)
        assert ep.score(chunks[1]).step == 1  # replayed 0, then 1
        ep.score(chunks[2])
        assert wait_until(lambda: sc.stats.episodes_closed["idle"] == 2, 5)
        assert ep.score(chunks[3], timeout=5).step == 3  # before the fix: stuck, no score ever again
        assert ep.resyncs == 2
        ep.end("success")
        client.flush()
    assert sc.stats.episodes_closed["end"] == 1


def test_chunks_sent_behind_a_refused_step_0_fail_instead_of_hanging(inproc_sidecar):
    sc, endpoint = inproc_sidecar()
    chunks = random_walk_episode(np.random.default_rng(7), 3)
    with ProbeClient(endpoint, reply_timeout=5) as client:
        ep = client.episode("robot-x", "e1", task="a task the table does not know", stride=8)
        futures = [ep.send(c) for c in chunks]  # pipelined: no wait between sends
        for f in futures:
            with pytest.raises(ProbeError) as err:
                f.result(5)
            assert err.value.code == "unknown_task"
        # the episode can still start, under a task the sidecar knows, from step 0
        ep2 = client.episode("robot-x", "e1", task=TASKS["task_0"], stride=8)
        assert ep2.score(chunks[0]).step == 0
        ep2.end("success")


def test_futures_still_pending_at_end_fail_with_episode_ended():
    """No sidecar is reachable, so every chunk's future is still pending when the episode ends."""
    chunks = random_walk_episode(np.random.default_rng(8), 5)
    with ProbeClient(free_endpoint(), reply_timeout=30) as client:
        ep = client.episode("robot-y", "e1", task=TASKS["task_0"], stride=8)
        futures = [ep.send(c) for c in chunks]
        assert not any(f.done() for f in futures)
        ep.end("unknown")
        for f in futures:
            with pytest.raises(ProbeError) as err:
                f.result(2)
            assert err.value.code == "episode_ended"


def test_every_future_resolves_when_an_episode_ends_with_chunks_in_flight(inproc_sidecar):
    sc, endpoint = inproc_sidecar()
    chunks = random_walk_episode(np.random.default_rng(8), 40)
    with ProbeClient(endpoint) as client:
        ep = client.episode("robot-y", "e1", task=TASKS["task_0"], stride=8)
        futures = [ep.send(c) for c in chunks]
        ep.end("unknown")
        for f in futures:  # each resolves, with its score or with episode_ended; none hangs
            try:
                assert f.result(5).step >= 0
            except ProbeError as exc:
                assert exc.code == "episode_ended"


def test_a_chunk_sent_while_a_resync_is_being_replayed_is_replayed_too(inproc_sidecar):
    """Pipelined sends during a resync: the sidecar refuses the chunk that skips ahead
    (bad_step with expected_step); the client replays the gap instead of failing the caller."""
    import threading

    sc, endpoint = inproc_sidecar(idle_timeout=1.0)
    chunks = random_walk_episode(np.random.default_rng(9), 6)
    with ProbeClient(endpoint, reply_timeout=10) as client:
        ep = client.episode("robot-p", "e1", task=TASKS["task_0"], stride=8)
        for c in chunks[:3]:
            ep.score(c)
        assert wait_until(lambda: sc.stats.episodes_closed["idle"] == 1, 5)  # the sidecar loses it
        held, gate1, gate2 = threading.Event(), threading.Event(), threading.Event()
        client._jobs.put((lambda: (held.set(), gate1.wait()), ()))  # hold the client's worker
        assert held.wait(5)
        f3 = ep.send(chunks[3])
        assert wait_until(lambda: client._jobs.qsize() == 1, 5)  # queued: [resync(3)]
        client._jobs.put((gate2.wait, ()))
        f4 = ep.send(chunks[4])
        assert wait_until(lambda: client._jobs.qsize() == 3, 5)  # [resync(3), gate2, resync(4)]
        gate1.set()  # the worker replays 0..3, then waits at gate2
        assert f3.result(5).step == 3
        f5 = ep.send(chunks[5])  # the sidecar has 0..3: step 5 skips step 4
        assert wait_until(lambda: sc.stats.errors["bad_step"] == 1, 5)
        gate2.set()
        assert f4.result(5).step == 4 and f5.result(5).step == 5
        ep.end("success")
        client.flush()
    assert sc.stats.episodes_closed["end"] == 1


def test_a_robot_sending_only_refused_chunks_is_not_idle(inproc_sidecar):
    import time

    from actprobe.clients import protocol as proto
    from actprobe.clients.msgpack_numpy import packb

    sc, endpoint = inproc_sidecar(idle_timeout=1.0)
    chunks = random_walk_episode(np.random.default_rng(12), 2)
    bad = np.full_like(chunks[1], 2e6)  # refused: beyond the value limit
    key = proto.episode_key(proto.DEFAULT_PREFIX, "robot-e", "e1", "chunk")
    with ProbeClient(endpoint) as client:
        ep = client.episode("robot-e", "e1", task=TASKS["task_0"], stride=8)
        ep.score(chunks[0])
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:  # twice the idle timeout; every chunk refused
            # put raw, as a client in another language without the Python client's own checks
            client.session.put(key, packb({"v": 1, "step": 1, "actions": bad, "stride": 8, "t_ns": time.time_ns()}))
            time.sleep(0.3)
        assert sc.stats.errors["bad_field"] >= 5 and sc.stats.episodes_closed["idle"] == 0
        assert ep.score(chunks[1]).step == 1  # still the same episode, no resync
        assert ep.resyncs == 0
        ep.end("success")


def test_close_right_after_end_keeps_the_outcome(inproc_sidecar):
    """close() flushes: the liveliness drop must not overtake the last ends on the wire."""
    sc, endpoint = inproc_sidecar()
    chunks = random_walk_episode(np.random.default_rng(3), 2)
    client = ProbeClient(endpoint)
    assert client.wait_for_sidecar(5)
    for r in range(8):
        ep = client.episode(f"robot-{r}", "e1", task=TASKS["task_0"], stride=8)
        for c in chunks:
            ep.send(c)
        ep.end("success")
    client.close()
    assert wait_until(lambda: sc.stats.episodes_closed["end"] == 8, 5)
    assert sc.stats.episodes_closed["liveliness"] == 0


def test_late_liveliness_event_of_a_sidecar_already_up_does_not_replay(inproc_sidecar):
    """The client's worker may handle the sidecar's liveliness PUT after the first chunk went
    out (a loaded machine); that sidecar has the chunk, so the episode must not be replayed
    from step 0 (which would restart it on the sidecar)."""
    sc, endpoint = inproc_sidecar()
    chunks = random_walk_episode(np.random.default_rng(4), 3)
    with ProbeClient(endpoint) as client:
        assert client.wait_for_sidecar(5)
        ep = client.episode("robot-late", "e1", task=TASKS["task_0"], stride=8)
        fut = ep.send(chunks[0])
        ep._sidecar_appeared(sc.id, client._sidecar_seen[sc.id])  # what the worker does when it gets to the event
        fut.result(5)
        for c in chunks[1:]:
            ep.score(c)
        assert ep.resyncs == 0
        ep.end("success")
        client.flush()
    assert sc.stats.episodes_closed["restart"] == 0 and sc.stats.episodes_closed["end"] == 1


def test_replay_of_steps_a_sidecar_already_holds_is_ignored_not_a_restart(inproc_sidecar):
    """A client replays to every sidecar when a new one appears; the one that holds the episode
    ignores the steps it has (no restart, no second alert, one episode in its log)."""
    sc, endpoint = inproc_sidecar()
    chunks = random_walk_episode(np.random.default_rng(10), 5)
    with ProbeClient(endpoint) as client:
        assert client.wait_for_sidecar(5)
        ep = client.episode("robot-d", "e1", task=TASKS["task_0"], stride=8)
        scores = [ep.score(c) for c in chunks[:3]]
        held, release = threading.Event(), threading.Event()

        def hold() -> None:  # on the serving thread: step 3 waits behind it, so it is still pending below
            held.set()
            release.wait(5)

        holder = threading.Thread(target=sc.run_on_serving_thread, args=(hold, 10))
        holder.start()
        assert held.wait(5)
        fut = ep.send(chunks[3])
        ep._sidecar_appeared("another-sidecar", 1)  # the worker's reaction to a second sidecar's token
        release.set()
        holder.join()
        assert fut.result(5).step == 3 and ep.resyncs == 1
        assert ep.score(chunks[4]).step == 4
        ep.end("success")
        client.flush()
    assert sc.stats.episodes_closed["restart"] == 0 and sc.stats.episodes_closed["end"] == 1
    assert sc.stats.duplicate_replays >= 1
    assert [s.step for s in scores] == [0, 1, 2]


def test_a_sidecar_bug_on_a_chunk_is_an_internal_error_matched_to_its_step(inproc_sidecar):
    sc, endpoint = inproc_sidecar()
    chunks = random_walk_episode(np.random.default_rng(11), 3)
    with ProbeClient(endpoint) as client:
        ep = client.episode("robot-b", "e1", task=TASKS["task_0"], stride=8)
        ep.score(chunks[0])
        # fault injection: the next chunk hits a bug in the serving code, in the compiled one-chunk
        # path (which hands the chunk to the general path) and then in the general path
        for owner, name in ((sc.engine._compiled, "score_one"), (sc.engine, "_take_chunk")):
            def buggy(*args, _owner=owner, _name=name, _real=getattr(owner, name)):
                setattr(_owner, _name, _real)
                raise RuntimeError("injected bug")

            setattr(owner, name, buggy)
        with pytest.raises(ProbeError) as err:
            ep.score(chunks[1], timeout=5)  # before: the reply had no step and the caller timed out
        assert err.value.code == "internal" and err.value.step == 1
        assert ep.score(chunks[1]).step == 1  # the sidecar kept serving, the step is reused
        ep.end("success")
    assert sc.stats.errors["internal"] == 1


def test_status_and_watch_views(inproc_sidecar):
    sc, endpoint = inproc_sidecar()
    with ProbeClient(endpoint) as client:
        ep = client.episode("robot-s", "e1", task=TASKS["task_0"], stride=8)
        for c in random_walk_episode(np.random.default_rng(1), 4):
            ep.score(c)
        docs = fetch_status(client.session, episodes=10)
        assert len(docs) == 1
        d = docs[0]
        for k in ("model", "alpha", "tau", "open_episodes", "chunks", "errors", "alerts", "batch_size",
                  "latency_ms", "uptime_s"):
            assert k in d
        assert d["open_episodes"] == 1 and d["chunks"] == 4 and d["model"]["name"] == "tiny-synthetic"
        assert d["episode_list"][0]["step"] == 3
        assert "robot-s" in format_fleet(docs) and "tau" in format_status(d)
        assert client.status()[0]["id"] == sc.id


def test_watch_redraws_the_fleet_until_interrupted(inproc_sidecar):
    import signal
    import subprocess
    import sys
    import threading

    clear = "\x1b[2J\x1b[H"  # each redraw clears the terminal first
    sc, endpoint = inproc_sidecar()
    with ProbeClient(endpoint) as client:
        ep = client.episode("robot-w", "e1", task=TASKS["task_0"], stride=8)
        for c in random_walk_episode(np.random.default_rng(5), 3):
            ep.score(c)
        proc = subprocess.Popen([sys.executable, "-m", "actprobe.cli", "watch", "--connect", endpoint,
                                 "--interval", "0.3"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        out: list[str] = []
        reader = threading.Thread(target=lambda: out.extend(iter(lambda: proc.stdout.read(1), "")), daemon=True)
        reader.start()
        try:
            assert wait_until(lambda: "".join(out).count(clear) >= 3 or proc.poll() is not None, 30)
        finally:
            proc.send_signal(signal.SIGINT)
            proc.wait(10)
            reader.join(5)
        ep.end("success")
    assert proc.returncode == 0, proc.stderr.read()[-2000:]
    screens = "".join(out).split(clear)[1:]
    assert len(screens) >= 3
    assert all("robot-w" in s and "1 sidecar(s)" in s for s in screens[:2])


def test_status_lists_the_episodes_with_the_highest_running_max_first(inproc_sidecar):
    sc, endpoint = inproc_sidecar()
    with ProbeClient(endpoint) as client:
        eps = []
        for i in range(12):
            ep = client.episode("robot-f", f"e{i:02d}", task=TASKS[f"task_{i % 3}"], stride=8)
            for c in random_walk_episode(np.random.default_rng(100 + i), 3, fail=bool(i % 2)):
                ep.score(c)
            eps.append(ep)
        doc = fetch_status(client.session, episodes=4)[0]
        listed = sorted(e["p_max"] for e in doc["episode_list"])
        assert len(listed) == 4
        assert listed == sorted(e.p_max for e in eps)[-4:]  # the four highest, not the first four opened
        for ep in eps:
            ep.end("unknown")


def test_client_errors_are_clear_exceptions(inproc_sidecar):
    sc, endpoint = inproc_sidecar()
    chunks = random_walk_episode(np.random.default_rng(2), 3)
    with ProbeClient(endpoint) as client:
        ep = client.episode("robot-e", "e1", task="a task nobody trained on", stride=8)
        with pytest.raises(ProbeError) as e:
            ep.score(chunks[0])
        assert e.value.code == "unknown_task" and e.value.step == 0
        ep = client.episode("robot-e", "e2", task=TASKS["task_0"], stride=8)
        ep.score(chunks[0])
        with pytest.raises(ProtocolError):
            ep.send(np.full((16, 7), np.nan))
        with pytest.raises(ProtocolError):
            ep.send(np.zeros((16, 5)))
        assert ep.score(chunks[1]).step == 1  # nothing was sent for the refused chunks
        ep.end("unknown")


FLOODER = """
import sys, time
import numpy as np
from actprobe.clients import protocol as proto
from actprobe.clients.msgpack_numpy import packb
from actprobe.clients.session import open_session
s = open_session(mode="client", connect=[sys.argv[1]])
chunk = packb(proto.chunk_message(1, np.zeros((16, 7), np.float32), 1, 123))
print("flooding", flush=True)
i = 0
while True:  # chunks of episodes the sidecar does not hold: each is answered (resync)
    for r in range(20):
        s.put(proto.episode_key("actprobe", f"fl{r}", f"x{i % 1000}", "chunk"), chunk)
    i += 1
"""


@contextlib.contextmanager
def flooding(endpoint: str, processes: int = 2, seconds_first: float = 2.0):
    """``FLOODER`` processes on ``endpoint`` (flooding for ``seconds_first`` s before the body);
    killed after it."""
    flooders = [subprocess.Popen([sys.executable, "-c", FLOODER, endpoint], stdout=subprocess.PIPE, text=True)
                for _ in range(processes)]
    try:
        for f in flooders:
            assert f.stdout.readline().strip() == "flooding"
        time.sleep(seconds_first)
        yield
    finally:
        for f in flooders:
            f.kill()
            f.wait(10)


@pytest.mark.slow
def test_sigterm_under_a_flood_stops_the_sidecar(start_sidecar_process):
    """The signal handler runs on the serving thread; its wake-up put into the FIFO, full under
    the flood and drained by that same thread only, never returned (fault-injection run: still
    alive 30 s after SIGTERM)."""
    import signal

    sc, endpoint = start_sidecar_process()
    with flooding(endpoint):
        t0 = time.monotonic()
        sc.send_signal(signal.SIGTERM)
        code = sc.wait(20)
        took = time.monotonic() - t0
    assert code == 0 and took < 10, f"exit {code} after {took:.1f} s"


@pytest.mark.slow
def test_ends_and_a_flush_before_a_clients_close_are_handled_in_order_under_a_flood(start_sidecar_process, tmp_path):
    """The flush query and the robot's gone token come through the adapter's queue, its ends
    through the FIFO: under a flood the queue overtook the FIFO, the barrier was answered early
    and the token closed the episodes before their ends were read (20 of 40 logged aborted)."""
    from collections import Counter

    from actprobe.logs.episodes import read_episodes

    logs = tmp_path / "logs"
    sc, endpoint = start_sidecar_process(None, "--log-dir", str(logs), "--robot-rate", "1000000")
    client = ProbeClient(endpoint, reply_timeout=10)
    assert client.wait_for_sidecar(10)
    eps = [client.episode("ender", f"e{i}", task=TASKS["task_0"], stride=8) for i in range(40)]
    chunk = random_walk_episode(np.random.default_rng(3), 1)[0]
    for ep in eps:
        ep.score(chunk, timeout=10)
    with flooding(endpoint):
        for ep in eps:
            ep.end("success")
        client.close()  # flushes, then its token goes
        time.sleep(3.0)
    assert sc.stop() == 0
    outcomes = Counter(e.outcome for e in read_episodes(logs).episodes if e.robot == "ender")
    assert outcomes == {"success": 40}
