"""A replica frozen past its lease (a real SIGSTOP, then SIGCONT) while the clients go on: the
other replica takes its shards and the clients resend to it; the frozen one, back, must not
score what its sockets held (``sidecar/freeze.py``). Real sidecar processes with logs, real
Zenoh on loopback, the thin client."""

from __future__ import annotations

import os
import signal
import time
from collections import Counter

import pytest

from actprobe.bench.failover import undisturbed_scores, wait_split
from actprobe.bench.fleet_load import STRIDE, fleet_episodes
from actprobe.clients import ProbeClient
from actprobe.clients import protocol as proto
from actprobe.logs.files import log_files
from actprobe.logs.reader import iter_records
from actprobe.sidecar.freeze import FreezeWatch
from actprobe.sidecar.launcher import SidecarProcess

from conftest import ROOT, wait_until


def test_a_gap_without_cpu_time_is_a_freeze():
    watch = FreezeWatch(0.2)
    time.sleep(0.35)  # the process does nothing, as when it is stopped
    assert watch.take(time.monotonic()) >= 0.3
    assert watch.take(time.monotonic()) == 0.0  # taken once


def test_a_gap_spent_busy_is_not_a_freeze():
    watch = FreezeWatch(0.2)
    end = time.monotonic() + 0.35
    while time.monotonic() < end:  # a long batch holding the serving thread: the tick could not beat
        pass
    assert watch.take(time.monotonic()) == 0.0


def test_a_freeze_seen_by_the_tick_thread_is_taken_by_the_serving_thread():
    watch = FreezeWatch(0.2)
    time.sleep(0.35)
    watch.beat()  # the tick thread ran first after the freeze
    assert watch.take(time.monotonic()) >= 0.3


@pytest.fixture
def two_replicas_with_logs(tiny_model, tmp_path):
    a = SidecarProcess(tiny_model, sidecar_id="fz-a", log_dir=tmp_path / "fz-a", cwd=ROOT).start()
    b = SidecarProcess(tiny_model, sidecar_id="fz-b", log_dir=tmp_path / "fz-b", extra=["--connect", a.endpoint],
                       cwd=ROOT).start()
    yield a, b
    for sc in (a, b):
        sc.send_signal(signal.SIGCONT)
        sc.kill()
        sc.cleanup()


def _alert_records(folder) -> Counter:
    counts: Counter = Counter()
    for f in log_files([folder]):
        for rec in iter_records(f, topics=["/actprobe/alert"]):
            counts[rec.data["robot"], rec.data["episode"]] += 1
    return counts


def _alerting_episodes(tiny_model, shards=None, n=8):
    """``n`` fleet episodes (of the given shards) whose first alert comes at step 2 or later, and
    that step for each."""
    episodes = [e for e in fleet_episodes(range(200), 120) if shards is None or proto.shard(e[0]) in shards]
    reference, tau = undisturbed_scores(str(tiny_model), episodes)
    first_alert = {e[0]: next((k for k, (_p, p_max) in enumerate(reference[e[0]]) if p_max >= tau), None)
                   for e in episodes}
    chosen = [e for e in episodes if first_alert[e[0]] and first_alert[e[0]] >= 2][:n]
    assert len(chosen) == n
    return chosen, first_alert


@pytest.mark.slow
def test_a_replica_frozen_past_its_lease_does_not_score_what_it_was_sent_meanwhile(two_replicas_with_logs, tiny_model,
                                                                                 tmp_path):
    """Each episode's alerting step is sent 1.42 s into a 4 s freeze of its owner, just before
    the 1.5 s lease ends: it waits in the frozen replica's socket, and the client resends it to
    the replica that takes the shards. Before the fix, the frozen one scored it too once back:
    8 of 8 episodes had two alert records (a fault test's runs: 4 of 4)."""
    a, b = two_replicas_with_logs
    owned = wait_split(a.endpoint, ["fz-a", "fz-b"])
    chosen, first_alert = _alerting_episodes(tiny_model, owned["fz-b"])
    on_alert: Counter = Counter()
    with ProbeClient([a.endpoint, b.endpoint], retry_interval=0.2) as client:
        assert client.wait_for_sidecar(10)
        running = []
        for robot, episode, task, chunks in chosen:
            ep = client.episode(robot, episode, task=task, stride=STRIDE, on_alert=lambda al: on_alert.update([al.robot]))
            k = first_alert[robot]
            for step in range(k):
                ep.score(chunks[step], timeout=5)
            running.append((ep, chunks, k))
        os.kill(b.pid, signal.SIGSTOP)
        stopped = time.monotonic()
        time.sleep(1.42)
        futures = [ep.send(chunks[k]) for ep, chunks, k in running]
        scores = [f.result(timeout=10) for f in futures]
        assert all(s.alert for s in scores)
        time.sleep(max(0.0, 4.0 - (time.monotonic() - stopped)))
        os.kill(b.pid, signal.SIGCONT)
        wait_split(a.endpoint, ["fz-a", "fz-b"])  # it has joined again and serves its share
        for ep, chunks, k in running:
            for step in range(k + 1, k + 4):
                ep.score(chunks[step], timeout=10)
            ep.end("failure")
        client.flush()
    a.stop()
    b.stop()
    assert dict(on_alert) == {robot: 1 for robot, *_ in chosen}
    records = _alert_records(tmp_path / "fz-a") + _alert_records(tmp_path / "fz-b")
    assert {key: n for key, n in records.items() if n != 1} == {}
    assert len(records) == 8


@pytest.mark.slow
def test_a_replica_alone_when_frozen_leaves_too_if_another_started_meanwhile(tiny_model, tmp_path):
    """The frozen replica was alone, and a second one started during the freeze and took its
    shards. Deciding from the replicas it knew before the freeze, it went on and scored what its
    sockets held: two alert records for 8 of 8 episodes (a fault test, 3 of 3 runs). It now
    decides once the tokens that came meanwhile are in."""
    a = SidecarProcess(tiny_model, sidecar_id="fz-a", log_dir=tmp_path / "fz-a", cwd=ROOT).start()
    b = SidecarProcess(tiny_model, sidecar_id="fz-b", log_dir=tmp_path / "fz-b", extra=["--connect", a.endpoint],
                       cwd=ROOT)
    try:
        chosen, first_alert = _alerting_episodes(tiny_model)
        on_alert: Counter = Counter()
        with ProbeClient([a.endpoint, b.endpoint], retry_interval=0.2) as client:
            assert client.wait_for_sidecar(10)
            running = []
            for robot, episode, task, chunks in chosen:
                ep = client.episode(robot, episode, task=task, stride=STRIDE,
                                    on_alert=lambda al: on_alert.update([al.robot]))
                for step in range(first_alert[robot]):
                    ep.score(chunks[step], timeout=5)
                running.append((ep, chunks, first_alert[robot]))
            os.kill(a.pid, signal.SIGSTOP)
            stopped = time.monotonic()
            b.start()  # a second replica joins while the first is frozen
            time.sleep(max(0.0, 1.42 - (time.monotonic() - stopped)))
            futures = [ep.send(chunks[k]) for ep, chunks, k in running]
            assert all(f.result(timeout=10).alert for f in futures)
            time.sleep(max(0.0, 4.0 - (time.monotonic() - stopped)))
            os.kill(a.pid, signal.SIGCONT)
            wait_split(a.endpoint, ["fz-a", "fz-b"])
            for ep, chunks, k in running:
                for step in range(k + 1, k + 4):
                    ep.score(chunks[step], timeout=10)
                ep.end("failure")
            client.flush()
    finally:
        for sc in (a, b):
            sc.send_signal(signal.SIGCONT)
            sc.stop()
            sc.cleanup()
    assert dict(on_alert) == {robot: 1 for robot, *_ in chosen}
    records = _alert_records(tmp_path / "fz-a") + _alert_records(tmp_path / "fz-b")
    assert {key: n for key, n in records.items() if n != 1} == {} and len(records) == 8


def test_a_replica_left_alone_by_a_death_during_its_freeze_serves_every_shard(tiny_model):
    """fz-a is killed while fz-b is frozen: back, fz-b finds itself alone and goes on, but it had
    served its old share only, for good (a review: 80 of 256 shards unserved 50 s later, their
    robots' chunks unanswered)."""
    a = SidecarProcess(tiny_model, sidecar_id="fz-a", cwd=ROOT).start()
    b = SidecarProcess(tiny_model, sidecar_id="fz-b", extra=["--connect", a.endpoint], cwd=ROOT).start()
    try:
        before = wait_split(a.endpoint, ["fz-a", "fz-b"])
        os.kill(b.pid, signal.SIGSTOP)
        time.sleep(2.0)
        a.kill()
        time.sleep(1.0)
        os.kill(b.pid, signal.SIGCONT)
        wait_split(b.endpoint, ["fz-b"], timeout=5)  # every shard, within the failover target and a margin
        robot = next(f"bot-{i}" for i in range(1000) if proto.shard(f"bot-{i}") in before["fz-a"])
        with ProbeClient(b.endpoint) as client:
            assert client.wait_for_sidecar(5)
            ep = client.episode(robot, "e", task=fleet_episodes(range(1), 4)[0][2], stride=STRIDE)
            assert ep.score(fleet_episodes(range(1), 4)[0][3][0], timeout=5).sidecar == "fz-b"
    finally:
        for sc in (a, b):
            sc.send_signal(signal.SIGCONT)
            sc.kill()
            sc.cleanup()


def test_a_frozen_replica_whose_id_was_taken_meanwhile_stops_instead_of_serving_beside_it(tiny_model):
    """A replacement of fz-b started while fz-b was frozen (its token gone, the id check passed).
    Back, fz-b had joined again beside it: both served the same shards, and 1,671 of 4,800 chunks
    were scored twice in a review's run."""
    a = SidecarProcess(tiny_model, sidecar_id="fz-a", cwd=ROOT).start()
    b = SidecarProcess(tiny_model, sidecar_id="fz-b", extra=["--connect", a.endpoint], cwd=ROOT).start()
    twin = SidecarProcess(tiny_model, sidecar_id="fz-b", extra=["--connect", a.endpoint], cwd=ROOT)
    try:
        wait_split(a.endpoint, ["fz-a", "fz-b"])
        os.kill(b.pid, signal.SIGSTOP)
        time.sleep(2.5)  # past its lease: its token is gone
        twin.start()
        os.kill(b.pid, signal.SIGCONT)
        assert b.wait(15) == 1
        assert "was taken on prefix" in b.stderr_text() and "one id, one replica" in b.stderr_text()
        assert twin.poll() is None
        owned = wait_split(a.endpoint, ["fz-a", "fz-b"])
        assert sum(map(len, owned.values())) == 256
    finally:
        for sc in (a, b, twin):
            sc.send_signal(signal.SIGCONT)
            sc.kill()
            sc.cleanup()


def _end_records(folder) -> Counter:
    counts: Counter = Counter()
    for f in log_files([folder]):
        for rec in iter_records(f, topics=["/actprobe/episode"]):
            if rec.data.get("event") == "end" and rec.data.get("reason") == "end":
                counts[rec.data["robot"], rec.data["episode"], rec.data["outcome"]] += 1
    return counts


def _ends_after_a_freeze(a: SidecarProcess, b: SidecarProcess, tmp_path, freeze: float, delay: float) -> tuple:
    """8 episodes owned by ``b`` score 3 chunks each; ``b`` is stopped ``freeze`` s, and ``delay``
    s after it runs again every episode ends ``failure``. Returns the end records of both logs
    (reason ``end``, by robot, episode and outcome) and what they should be: each once."""
    owned = wait_split(a.endpoint, ["fz-a", "fz-b"])
    episodes = [e for e in fleet_episodes(range(200), 120) if proto.shard(e[0]) in owned["fz-b"]][:8]
    with ProbeClient([a.endpoint, b.endpoint], retry_interval=0.2) as client:
        assert client.wait_for_sidecar(10)
        running = []
        for robot, episode, task, chunks in episodes:
            ep = client.episode(robot, episode, task=task, stride=STRIDE)
            for step in range(3):
                ep.score(chunks[step], timeout=5)
            running.append(ep)
        os.kill(b.pid, signal.SIGSTOP)
        time.sleep(freeze)
        os.kill(b.pid, signal.SIGCONT)
        time.sleep(delay)
        for ep in running:
            ep.end("failure")
        assert wait_until(lambda: not client._unacked_ends, timeout=10)
    a.stop()
    b.stop()
    records = _end_records(tmp_path / "fz-a") + _end_records(tmp_path / "fz-b")
    return records, Counter({(robot, episode, "failure"): 1 for robot, episode, *_ in episodes})


@pytest.mark.slow
def test_an_end_sent_just_after_a_frozen_replica_runs_again_is_logged_once(two_replicas_with_logs, tmp_path):
    """The ends go 0.03 s after a 3 s freeze of their episodes' owner ends: it is leaving, and
    both replicas took each end (8 of 8 ends logged twice in 4 of 5 runs with ends sent once,
    ``ack_ends=False``). The leaving replica now drops an end that asks for an ack, and the
    client resends it until the replica serving the shard acknowledges it."""
    records, once_each = _ends_after_a_freeze(*two_replicas_with_logs, tmp_path, freeze=3.0, delay=0.03)
    assert records == once_each


@pytest.mark.slow
def test_an_end_sent_while_the_client_reconnects_to_a_rejoining_replica_is_logged(two_replicas_with_logs, tmp_path):
    """The ends go 0.6 s after a 2 s freeze: the replica has joined again and the other one has
    given its shards back, but the client's link to it had run out and is not back yet. Sent
    once (``ack_ends=False``), all 8 ends were lost in 1 of 3 runs (the episodes ``aborted``);
    resent until acknowledged, each is logged once."""
    records, once_each = _ends_after_a_freeze(*two_replicas_with_logs, tmp_path, freeze=2.0, delay=0.6)
    assert records == once_each
