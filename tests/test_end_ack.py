"""Acknowledged ends (docs/protocol.md, ``end``): an end with ``want_ack`` is answered ``ended``
on its score key once the sidecar has taken it, and the same end sent again (its ack lost) is
answered again but logged once. Engines with real MCAP logs, no Zenoh; the client's side, with
real sidecar processes stopped by real signals, is at the end of the file."""

from __future__ import annotations

import os
import signal

import msgpack
import numpy as np
import pytest

from actprobe.bench.synthetic import TASKS, random_walk_episode
from actprobe.clients import ProbeClient
from actprobe.clients import protocol as proto
from actprobe.clients.msgpack_numpy import packb
from actprobe.logs.episodes import read_episodes
from actprobe.logs.reader import iter_records
from actprobe.logs.schema import TOPIC_EPISODE
from actprobe.sidecar.engine import CHUNK, END
from actprobe.sidecar.launcher import SidecarProcess

from conftest import ROOT, make_engine, wait_until

CHUNKS = random_walk_episode(np.random.default_rng(5), 6)
ROBOT = "arm-1"
SCORE_KEY = proto.episode_key("actprobe", ROBOT, "ep-1", "score")


def chunk(step: int, episode: str = "ep-1") -> tuple:
    msg = proto.chunk_message(step, CHUNKS[step], 8, 1000 + step, task=TASKS["task_0"])
    return CHUNK, proto.episode_key("actprobe", ROBOT, episode, "chunk"), packb(msg), 0


def end(outcome: str, t_ns: int | None = 5000, want_ack: bool = True, episode: str = "ep-1", alerted: bool = False) -> tuple:
    msg = proto.end_message(outcome, t_ns=t_ns, want_ack=want_ack, alerted=alerted)
    return END, proto.episode_key("actprobe", ROBOT, episode, "end"), packb(msg), 0


def acks(puts: list) -> list[dict]:
    return [m for _k, m in ((str(k), msgpack.unpackb(p, raw=False)) for k, p, _t in puts) if m.get("status") == "ended"]


def end_records(folder) -> list[dict]:
    return [r.data for f in sorted(folder.glob("**/*.mcap")) for r in iter_records(f, topics=[TOPIC_EPISODE])
            if r.data.get("event") == "end"]


def test_an_end_asking_for_an_ack_is_answered_ended_on_the_score_key_after_it_is_logged(model, tmp_path):
    engine = make_engine(model, log_dir=str(tmp_path))
    for k in range(3):
        engine.process([chunk(k)])
    puts = engine.process([end("failure")])
    assert [str(k) for k, _p, _t in puts] == [SCORE_KEY]
    (ack,) = acks(puts)
    assert ack == {"v": 1, "robot": ROBOT, "episode": "ep-1", "status": "ended", "outcome": "failure", "t_ns": 5000,
                   "sidecar": "test-engine"}
    engine.close()
    (record,) = end_records(tmp_path)
    assert (record["outcome"], record["steps"], record["reason"]) == ("failure", 3, "end")


def test_the_same_end_sent_again_is_acknowledged_again_and_logged_once(model, tmp_path):
    engine = make_engine(model, log_dir=str(tmp_path))
    for k in range(3):
        engine.process([chunk(k)])
    first = acks(engine.process([end("failure")]))
    again = acks(engine.process([end("failure")]) + engine.process([end("failure")]))
    assert len(first) == 1 and again == first * 2
    assert engine.stats.ends_resent == 2
    engine.close()
    assert [r["outcome"] for r in end_records(tmp_path)] == ["failure"]


def test_an_end_without_want_ack_is_not_answered_as_in_v1(model, tmp_path):
    engine = make_engine(model, log_dir=str(tmp_path))
    engine.process([chunk(0)])
    assert engine.process([end("success", t_ns=None, want_ack=False)]) == []
    engine.close()
    assert [r["outcome"] for r in end_records(tmp_path)] == ["success"]


def test_a_later_episode_of_the_same_name_is_ended_and_logged_again(model, tmp_path):
    """The ack is remembered by (robot, episode) and the end's t_ns: an episode name reused
    (a tap's per-connection name, a restarted run) ends with a new t_ns and is logged."""
    engine = make_engine(model, log_dir=str(tmp_path))
    engine.process([chunk(0)])
    assert len(acks(engine.process([end("failure", t_ns=5000)]))) == 1
    engine.process([chunk(0)])
    assert len(acks(engine.process([end("success", t_ns=9000)]))) == 1
    engine.close()
    assert [r["outcome"] for r in end_records(tmp_path)] == ["failure", "success"]
    assert engine.stats.ends_resent == 0


def test_an_end_of_an_episode_not_held_here_is_logged_and_acknowledged(model, tmp_path):
    """Its shard moved here since its last chunk: the end is this replica's to log, and its ack
    stops the client's resends (a resend then is acknowledged, not logged again)."""
    engine = make_engine(model, log_dir=str(tmp_path))
    assert len(acks(engine.process([end("failure", episode="moved")]))) == 1
    assert len(acks(engine.process([end("failure", episode="moved")]))) == 1
    engine.close()
    assert [(r["episode"], r["outcome"]) for r in end_records(tmp_path)] == [("moved", "failure")]


def test_the_end_of_an_episode_that_moved_here_after_its_last_chunk_is_counted_closed_with_its_alert(model, tmp_path):
    """The replica that held it counts it moved, not closed; the one that takes its end counts it
    closed, and alerted by the end's word (a review: 3 of 24 episodes of a rebalance had been
    closed in no replica's metrics)."""
    from actprobe.sidecar.fleet import FleetHistory

    engine = make_engine(model, log_dir=str(tmp_path))
    engine.observer = history = FleetHistory()
    engine.process([end("success", episode="moved-1", alerted=True)])
    engine.process([end("failure", episode="moved-2")])
    assert history.closed_count == {("success", "end"): 1, ("failure", "end"): 1}
    assert history.alerted_count == {"success": 1}  # a false alert, raised by the replica it moved from
    assert engine.stats.episodes_closed == {"end": 2}
    engine.close()


def test_the_end_of_an_episode_this_sidecar_closed_as_idle_is_logged_and_not_counted_closed_again(model, tmp_path):
    """Counted closed (aborted, idle) by the sweep; its end, later, had been counted once more."""
    import time

    from actprobe.sidecar.fleet import FleetHistory

    engine = make_engine(model, log_dir=str(tmp_path))
    engine.observer = history = FleetHistory()
    for k in range(3):
        engine.process([chunk(k)])
    engine.sweep(time.monotonic() + engine.config.idle_timeout + 1)
    assert len(acks(engine.process([end("success")]))) == 1
    assert history.closed_count == {("aborted", "idle"): 1} and engine.stats.episodes_closed == {"idle": 1}
    engine.close()
    assert [(r["outcome"], r["reason"]) for r in end_records(tmp_path)] == [("aborted", "idle"), ("success", "end")]


def test_with_no_log_an_unheld_end_past_the_robots_rate_is_acknowledged_and_not_counted(model):
    engine = make_engine(model, max_episodes_per_robot=2)  # a burst of 2
    answered = [len(acks(engine.process([end("failure", episode=f"never-{i}")]))) for i in range(4)]
    assert answered == [1, 1, 1, 1] and engine.stats.episodes_closed == {"end": 2}
    engine.close()


def test_an_unheld_end_over_the_robots_rate_is_neither_logged_nor_acknowledged(model, tmp_path):
    """The disk is everyone's: past the robot's rate for them such ends are not logged, and not
    acknowledged either, so the client's resend, later, can still be logged."""
    engine = make_engine(model, log_dir=str(tmp_path), max_episodes_per_robot=2)  # a burst of 2
    answered = [len(acks(engine.process([end("failure", episode=f"never-{i}")]))) for i in range(4)]
    assert answered == [1, 1, 0, 0]
    assert engine.stats.unheld_ends_not_logged == 2 and engine.stats.episodes_closed == {"end": 2}
    engine.close()
    assert len(end_records(tmp_path)) == 2


def test_an_earlier_episodes_end_resent_after_the_name_was_reused_does_not_end_the_new_episode(model, tmp_path):
    """Episode A's end was lost (the link down), the name was reused for A', and A's end, resent,
    came after A''s step 0. Taken for A''s end, it closed A' with A's outcome and A''s next
    chunk was answered resync (a review's engine check of this change). It is acknowledged now,
    not logged, and A' goes on."""
    engine = make_engine(model, log_dir=str(tmp_path))
    engine.process([chunk(0), chunk(1)])  # A: t_ns 1000, 1001
    reused = proto.chunk_message(0, CHUNKS[0], 8, 9000, task=TASKS["task_0"])  # A' starts later
    engine.process([(CHUNK, proto.episode_key("actprobe", ROBOT, "ep-1", "chunk"), packb(reused), 0)])
    assert len(acks(engine.process([end("failure", t_ns=2000)]))) == 1
    assert engine.stats.stale_ends == 1
    step1 = proto.chunk_message(1, CHUNKS[1], 8, 9001)
    (reply,) = [msgpack.unpackb(p, raw=False) for _k, p, _t in
                engine.process([(CHUNK, proto.episode_key("actprobe", ROBOT, "ep-1", "chunk"), packb(step1), 0)])]
    assert (reply["status"], reply["step"]) == ("ok", 1)
    engine.process([end("success", t_ns=9500)])
    engine.close()
    assert [(r["outcome"], r["reason"], r["steps"]) for r in end_records(tmp_path)] == \
        [("aborted", "restart", 2), ("success", "end", 2)]


def test_an_end_with_a_want_ack_that_is_not_a_bool_is_refused_bad_field(model):
    engine = make_engine(model)
    payload = packb({"v": 1, "outcome": "success", "t_ns": 1, "want_ack": "yes"})
    (puts,) = [engine.process([(END, proto.episode_key("actprobe", ROBOT, "ep-1", "end"), payload, 0)])]
    (reply,) = [msgpack.unpackb(p, raw=False) for _k, p, _t in puts]
    assert (reply["status"], reply["error"]["code"]) == ("error", "bad_field")


# ---- the client, against real sidecar processes ----------------------------------------------------

@pytest.fixture
def sidecar_with_logs(tiny_model, tmp_path):
    sc = SidecarProcess(tiny_model, sidecar_id="ack-a", log_dir=tmp_path / "logs", cwd=ROOT).start()
    yield sc
    sc.send_signal(signal.SIGCONT)
    sc.kill()
    sc.cleanup()


def _end_while_stopped(sc: SidecarProcess, client: ProbeClient) -> None:
    """Score 3 chunks, SIGSTOP the sidecar until the client's link to it has gone (its lease),
    end the episode ``failure`` then, and SIGCONT it: the end was put with no one to take it."""
    assert client.wait_for_sidecar(10)
    ep = client.episode(ROBOT, "ep-1", task=TASKS["task_0"], stride=8)
    for k in range(3):
        ep.score(CHUNKS[k], timeout=10)
    os.kill(sc.pid, signal.SIGSTOP)
    assert wait_until(lambda: not client.sidecars, timeout=15)
    ep.end("failure")
    os.kill(sc.pid, signal.SIGCONT)
    assert client.wait_for_sidecar(15)


@pytest.mark.slow
def test_an_end_put_while_the_link_to_the_sidecar_is_down_is_resent_and_logged(sidecar_with_logs, tmp_path):
    """Sent once (``ack_ends=False``, as before), this end was lost: the sidecar closed the
    episode as ``aborted`` (``liveliness``) and the dataset had that outcome (the fault check of
    this change, 2 of 2 runs). Resent until acknowledged, it is logged with its outcome."""
    with ProbeClient(sidecar_with_logs.endpoint, retry_interval=0.2) as client:
        _end_while_stopped(sidecar_with_logs, client)
        assert wait_until(lambda: not client._unacked_ends, timeout=10)
        assert client.end_resends >= 1 and client.ends_unacknowledged == 0
    sidecar_with_logs.stop()
    (ep,) = read_episodes(tmp_path / "logs").episodes
    assert (ep.episode_id, ep.outcome, len(ep.chunks)) == (f"{ROBOT}/ep-1", "failure", 3)
    # the sidecar, running again, found the robot's token gone with the link and closed the episode
    # (a provisional record); the resent end came after, and it is the one the dataset reads
    last = end_records(tmp_path / "logs")[-1]
    assert (last["outcome"], last["reason"]) == ("failure", "end")


@pytest.mark.slow
def test_close_waits_for_the_acks_of_the_ends_it_sent(sidecar_with_logs, tmp_path):
    """Ended just before ``close``: the client waits for the sidecar's ack (not a flush), so the
    end is in the log and not closed as aborted when the robot's token goes."""
    with ProbeClient(sidecar_with_logs.endpoint) as client:
        assert client.wait_for_sidecar(10)
        for i in range(20):
            ep = client.episode(ROBOT, f"ep-{i}", task=TASKS["task_0"], stride=8)
            ep.send(CHUNKS[0])
            ep.end("success")
    assert not client._unacked_ends and client.ends_unacknowledged == 0
    sidecar_with_logs.stop()
    records = end_records(tmp_path / "logs")
    assert sorted(r["episode"] for r in records) == sorted(f"ep-{i}" for i in range(20))
    assert {(r["outcome"], r["reason"]) for r in records} == {("success", "end")}
