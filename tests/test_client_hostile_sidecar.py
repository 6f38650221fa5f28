"""What a buggy or hostile sidecar can do to the thin client: replies that are malformed, that do
not echo the t_ns the client sent, or resync requests in a loop. The client drops them (counted
in ``ProbeClient.dropped``), fires ``on_alert`` only for a genuine alert, never replays a step it
did not send, bounds how often it replays, and closes promptly whatever is queued.

A real Zenoh session on loopback plays the sidecar: it answers each chunk with what a script
says, from its own thread (never inside a Zenoh callback).
"""

from __future__ import annotations

import logging
import queue
import threading
import time

import msgpack
import numpy as np
import pytest

from actprobe.clients import ProbeClient, ProbeTimeout
from actprobe.clients import protocol as proto
from actprobe.clients.msgpack_numpy import unpackb
from actprobe.clients.session import open_session
from actprobe.sidecar.launcher import free_endpoint

from conftest import wait_until

SID = "scripted"
PREFIX = proto.DEFAULT_PREFIX
CHUNK = np.zeros((4, 2), np.float32)


def score(robot: str, episode: str, chunk: dict, **changes) -> dict:
    """The ok reply a sidecar sends for ``chunk``, with ``changes`` on top."""
    return {**proto.score_message(robot, episode, chunk["step"], 0.25, 0.25, False, 0.5, {"name": "x"},
                                  chunk["t_ns"], SID), **changes}


def acknowledge(robot: str, episode: str, end: dict) -> list:
    """What a sidecar answers to an end: an ack if it asks for one."""
    if not end.get("want_ack"):
        return []
    return [("score", proto.end_ack_message(robot, episode, end["outcome"], end.get("t_ns"), SID))]


class ScriptedSidecar:
    """Answers every chunk with ``script(robot, episode, chunk) -> [(kind, map), ...]`` (kind
    ``score`` or ``alert``), and every end with ``end_script`` likewise (by default the ack a
    sidecar sends); records the chunks and ends it got (a replay batch's chunks one by one, as a
    sidecar takes them)."""

    def __init__(self, script, end_script=None) -> None:
        self.endpoint = free_endpoint()
        self.script, self.end_script = script, end_script or acknowledge
        self.chunks: list[dict] = []
        self.ends: list[dict] = []
        self.batches = 0  # replay batches received
        self.session = open_session(mode="peer", listen=[self.endpoint], connect=(), multicast_scouting=False)
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._decls = [self.session.liveliness().declare_token(proto.sidecar_token_key(PREFIX, SID)),
                       self.session.declare_subscriber(proto.chunk_and_end_key(PREFIX),
                                                       lambda s: self._inbox.put((str(s.key_expr), s.payload.to_bytes())))]
        self._thread = threading.Thread(target=self._answer, daemon=True)
        self._thread.start()

    def _answer(self) -> None:
        while (item := self._inbox.get()) is not None:
            key, payload = item
            _, robot, episode, what = proto.parse_episode_key(key, PREFIX)
            batch = proto.split_chunk_batch(payload) if what == "chunk" else None  # a replay batch: its chunks
            self.batches += batch is not None
            for one in batch or [payload]:
                msg_in = unpackb(one)
                (self.chunks if what == "chunk" else self.ends).append(msg_in)
                script = self.script if what == "chunk" else self.end_script
                for kind, msg in script(robot, episode, msg_in):
                    self.session.put(key[: -len(what)] + kind, msgpack.packb(msg, use_bin_type=True))

    def replayed(self) -> list[int]:
        return [c["step"] for c in self.chunks if c.get("replay")]

    def close(self) -> None:
        self._inbox.put(None)
        self._thread.join(5)
        for d in self._decls:
            d.undeclare()
        self.session.close()


@pytest.fixture
def sidecar():
    made: list[ScriptedSidecar] = []

    def make(script, end_script=None) -> ScriptedSidecar:
        made.append(ScriptedSidecar(script, end_script))
        return made[-1]

    yield make
    for s in made:
        s.close()


@pytest.fixture
def errors(caplog):
    """ERROR records of the client and of Zenoh's callback handler (an exception out of a callback)."""
    caplog.set_level(logging.WARNING)
    return lambda: [r for r in caplog.records if r.levelno >= logging.ERROR]


def client_for(s: ScriptedSidecar, **kw) -> ProbeClient:
    client = ProbeClient(s.endpoint, reply_timeout=3, **kw)
    assert client.wait_for_sidecar(10)
    return client


def test_an_alert_without_the_t_ns_sent_for_its_step_does_not_fire_on_alert(sidecar, errors):
    """A step is easy to guess (they count from 0); the t_ns the client sent is not."""
    s = sidecar(lambda r, e, c: [("alert", {k: v for k, v in score(r, e, c, alert=True).items() if k != "t_ns"}),
                                 ("score", score(r, e, c))])
    fired = []
    with client_for(s) as client:
        ep = client.episode("robot-1", "ep-1", task="pick", on_alert=fired.append)
        assert ep.score(CHUNK).p == 0.25
        time.sleep(0.2)  # the worker would have run on_alert by now
        assert fired == [] and not ep.alerted and client.dropped["alert_unsent_step"] == 1
    assert errors() == []


@pytest.mark.parametrize("bad", [{"p": None}, {"tau": "x"}, {"step": [0]}, {"step": True}],
                         ids=["p-none", "tau-str", "step-list", "step-bool"])
def test_a_malformed_score_for_the_sent_step_leaves_the_step_to_the_real_reply(sidecar, errors, bad):
    """Before, the pending step was taken and then the reply failed to parse inside the Zenoh
    callback: the real reply after it was dropped as a duplicate and the future never resolved."""
    s = sidecar(lambda r, e, c: [("score", score(r, e, c, **bad)), ("score", score(r, e, c))])
    with client_for(s) as client:
        ep = client.episode("robot-1", "ep-1", task="pick")
        got = ep.score(CHUNK)
        assert (got.step, got.p, type(got.step)) == (0, 0.25, int)
        assert sum(client.dropped.values()) == 1 and client.dropped["duplicate_score"] == 0
    assert errors() == []


def resync(r: str, e: str, c: dict, **changes) -> dict:
    return {**proto.resync_message(r, e, c["step"], c["t_ns"], 0, 0.5, {"name": "x"}, SID), **changes}


@pytest.mark.parametrize("bad", [{"expected_step": -2}, {"expected_step": "x"}, {"expected_step": 3},
                                 {"t_ns": 1}], ids=["negative", "str", "beyond-step", "wrong-t_ns"])
def test_a_resync_that_does_not_fit_the_sent_step_replays_nothing(sidecar, errors, bad):
    """Before, a negative expected_step replayed the last chunks labelled as steps -2 and -1 (a
    list's negative index), a str one failed in the worker, and a forged t_ns replayed it all."""
    def script(r, e, c):
        return [("score", resync(r, e, c, **bad))] if c["step"] == 2 and not c.get("replay") else [("score", score(r, e, c))]

    s = sidecar(script)
    with client_for(s, retry_interval=0.5) as client:
        ep = client.episode("robot-1", "ep-1", task="pick")
        ep.score(CHUNK), ep.score(CHUNK)
        with pytest.raises(ProbeTimeout):
            ep.score(CHUNK, timeout=0.3)  # its only answer was the resync: no score
        assert s.replayed() == [] and ep.resyncs == 0 and client.dropped["resync_unmatched"] >= 1
    assert errors() == []


def test_a_sidecar_asking_for_a_resync_again_and_again_under_new_ids_costs_one_replay(sidecar, errors):
    """50 resyncs for the same step, each from another (invisible) sidecar id: one replay of the
    history, not 50 (before: 50 x 20 chunks)."""
    def script(r, e, c):
        if c["step"] == 19 and not c.get("replay"):
            return [("score", resync(r, e, c, sidecar=f"ghost-{i}")) for i in range(50)]
        return [] if c.get("replay") else [("score", score(r, e, c))]

    s = sidecar(script)
    with client_for(s, retry_interval=5, retry_max_interval=10) as client:
        ep = client.episode("robot-1", "ep-1", task="pick")
        for _ in range(19):
            ep.score(CHUNK)
        ep.send(CHUNK)
        deadline = time.monotonic() + 5
        while len(s.replayed()) < 20 and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(1.0)  # the other 49 resyncs are handled meanwhile
        assert s.replayed() == list(range(20)) and ep.resyncs == 1
    assert errors() == []


def test_resync_jobs_queued_before_close_send_nothing_on_the_closed_session(sidecar, errors):
    """The worker is held in an on_alert callback while 500 resyncs queue up behind it, and is let
    go once close() has closed the session: the queued jobs return at once (before: each replayed
    the history on the closed session, every put an ERROR record)."""
    def script(r, e, c):
        if c.get("replay"):
            return []
        if c["step"] == 9:
            return [("score", resync(r, e, c, sidecar=f"ghost-{i}")) for i in range(500)]
        return [("score", score(r, e, c, alert=c["step"] == 8))]

    release, queued = threading.Event(), threading.Event()
    s = sidecar(script)
    client = client_for(s)
    ep = client.episode("robot-1", "ep-1", task="pick", on_alert=lambda alert: (queued.set(), release.wait(30)))
    for _ in range(9):
        ep.score(CHUNK)
    assert queued.wait(5)
    ep.send(CHUNK)
    deadline = time.monotonic() + 5
    while client._jobs.qsize() < 500 and time.monotonic() < deadline:
        time.sleep(0.01)
    client.close()  # waits for the held worker in vain, then closes the session
    release.set()
    deadline = time.monotonic() + 5
    while any(t.name.startswith("actprobe-client") for t in threading.enumerate()) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not [t for t in threading.enumerate() if t.name.startswith("actprobe-client")]
    assert s.replayed() == [] and errors() == []


def _wait(cond, timeout=5.0) -> bool:
    until = time.monotonic() + timeout
    while not cond() and time.monotonic() < until:
        time.sleep(0.01)
    return cond()


def _alert_for(chunk: dict, t_ns=None) -> bytes:
    return msgpack.packb(proto.alert_message("arm-1", "ep-1", chunk["step"], 0.9, 0.9, 0.5, "t",
                                             chunk["t_ns"] if t_ns is None else t_ns, SID), use_bin_type=True)


def _alert_after_end(sidecar, t_ns=None) -> tuple[ProbeClient, object, list]:
    """One chunk sent, the episode ended, then an alert for that chunk (with ``t_ns``, default
    the one sent) put by a sidecar that answers nothing by itself; returns the (open) client,
    the episode and the alerts fired so far."""
    s = sidecar(lambda robot, episode, chunk: [])
    alerts: list = []
    client = client_for(s)
    ep = client.episode("arm-1", "ep-1", task="t", on_alert=alerts.append)
    ep.send(CHUNK)
    assert _wait(lambda: s.chunks)
    ep.end("failure")
    s.session.put(proto.episode_key(PREFIX, "arm-1", "ep-1", "alert"), _alert_for(s.chunks[0], t_ns))
    return client, ep, alerts


def test_an_alert_that_arrives_after_the_episode_ended_still_fires_on_alert(sidecar):
    # a tap ends an episode right after its last chunk: the sidecar's alert for that chunk comes later
    client, ep, alerts = _alert_after_end(sidecar)
    with client:
        assert _wait(lambda: alerts), f"no alert fired; dropped: {dict(client.dropped)}"
        assert alerts[0].step == 0 and ep.alerted
        assert client.dropped["alert_unknown_episode"] == 0


def test_a_forged_alert_for_an_ended_episode_is_still_dropped(sidecar):
    client, ep, alerts = _alert_after_end(sidecar, t_ns=12345)
    with client:
        assert _wait(lambda: client.dropped["alert_unsent_step"] == 1)
        assert alerts == [] and not ep.alerted


def test_a_tap_stream_closed_right_after_its_last_chunk_still_gets_that_chunk_s_alert(sidecar):
    # a connection that sends its last request and hangs up: the alert for that chunk comes after the close
    from actprobe.clients.taps.reporter import ChunkReporter, EpisodeRules, Turn

    def slow_alert(robot, episode, chunk):
        time.sleep(0.3)  # the sidecar's own thread, not a Zenoh callback
        return [("score", score(robot, episode, chunk, p=0.9, p_max=0.9, alert=True)),
                ("alert", proto.alert_message(robot, episode, chunk["step"], 0.9, 0.9, 0.5, "t", chunk["t_ns"], SID))]

    s = sidecar(slow_alert)
    alerts = []
    with client_for(s) as client:
        reporter = ChunkReporter(client, EpisodeRules(stride=2, task="t"), on_alert=alerts.append)
        stream = reporter.open_stream("arm-1")
        assert reporter.submit(stream, Turn(CHUNK))
        reporter.close_stream(stream)
        assert reporter.drain()
        assert _wait(lambda: alerts, 3), f"the alert was lost; dropped: {dict(client.dropped)}"
        assert alerts[0].robot == "arm-1" and alerts[0].step == 0
        assert "arm-1" in client._robots  # still declared: released RELEASE_AFTER_S after the close
        reporter.close()  # releases what is left, once its end is acknowledged (the retry thread)
        assert wait_until(lambda: "arm-1" not in client._robots, 3)


@pytest.mark.parametrize("alert_at_step_0", [True, False], ids=["after the alert", "no alert"])
def test_a_replay_says_whether_the_client_has_had_the_episodes_alert(sidecar, alert_at_step_0):
    """A new owner that scores the replayed, still-pending step would alert again (and log it)
    after the first replica's alert reached the client: the replay carries ``alerted``."""
    def script(r, e, c):
        if c["step"] == 0 and not c.get("replay"):
            out = [("score", score(r, e, c, alert=alert_at_step_0, p_max=0.9 if alert_at_step_0 else 0.25))]
            return ([("alert", score(r, e, c, alert=True))] if alert_at_step_0 else []) + out
        if c["step"] == 1 and not c.get("replay"):
            return [("score", resync(r, e, c))]  # a new owner, without the episode's state
        return [("score", score(r, e, c))] if c.get("want_score") else []

    s = sidecar(script)
    fired = []
    with client_for(s) as client:
        ep = client.episode("robot-1", "ep-1", task="pick", on_alert=fired.append)
        ep.score(CHUNK)
        assert wait_until(lambda: len(fired) == int(alert_at_step_0))
        assert ep.score(CHUNK).step == 1
    replays = [c for c in s.chunks if c.get("replay")]
    assert [c["step"] for c in replays] == [0, 1]
    assert [c.get("alerted", False) for c in replays] == [alert_at_step_0] * 2


def test_a_reply_too_big_for_any_sidecar_is_dropped_before_it_is_decoded(sidecar, errors):
    """A forger's 1 MB of empty maps took 156 ms of the callback thread to decode, each."""
    s = sidecar(lambda r, e, c: [("score", {"pad": [{}] * 40_000}), ("score", score(r, e, c))])
    with client_for(s) as client:
        ep = client.episode("robot-1", "ep-1", task="pick")
        assert ep.score(CHUNK).p == 0.25
        assert client.dropped["oversized"] == 1 and client.dropped["undecodable"] == 0
    assert errors() == []


def test_a_flood_of_forged_replies_logs_a_few_warnings_not_one_each(sidecar, caplog):
    s = sidecar(lambda r, e, c: [("score", score(r, e, c, step=7))] * 200 + [("score", score(r, e, c))])
    caplog.set_level(logging.WARNING, logger="actprobe.client")
    with client_for(s) as client:
        ep = client.episode("robot-1", "ep-1", task="pick")
        assert ep.score(CHUNK).p == 0.25
        assert wait_until(lambda: client.dropped["score_unsent_step"] == 200)
    lines = [r for r in caplog.records if "dropped a reply" in r.getMessage()]
    assert 1 <= len(lines) <= 10


def test_an_end_ack_without_the_t_ns_sent_does_not_stop_the_ends_resends(sidecar, errors):
    """An ``ended`` reply must echo the end's t_ns: one with another (a forgery, or the ack of an
    earlier episode of the same name) is dropped, and the end is sent again until the real one."""
    acks = []
    s = sidecar(lambda r, e, c: [("score", score(r, e, c))],
                lambda r, e, end: acks.pop(0)(r, e, end) if acks else [])
    forged = lambda r, e, end: [("score", proto.end_ack_message(r, e, end["outcome"], end["t_ns"] - 1, SID))]
    real = lambda r, e, end: [("score", proto.end_ack_message(r, e, end["outcome"], end["t_ns"], SID))]
    acks += [forged, forged, real]
    with client_for(s, retry_interval=0.05, retry_max_interval=0.05) as client:
        ep = client.episode("robot-1", "ep-1", task="pick")
        ep.score(CHUNK, timeout=3)
        ep.end("failure")
        assert wait_until(lambda: not client._unacked_ends, timeout=5)
        assert client.dropped["end_ack_unmatched"] == 2
        time.sleep(0.3)  # no resend after the real ack
    assert len(s.ends) == 3 and len({end["t_ns"] for end in s.ends}) == 1
    assert client.end_resends == 2 and client.ends_unacknowledged == 0
    assert errors() == []


def test_a_robot_released_while_its_end_awaits_its_ack_is_released_once_the_ack_comes(sidecar, errors):
    """Undeclared at once, the robot's score subscription was gone before the ack came: the end
    was resent for reply_timeout and counted unacknowledged. ``release_robot`` leaves the
    release to the retry thread (it never waits), which makes it after the ack."""
    def late_ack(robot, episode, end):
        time.sleep(0.5)  # the sidecar's own thread, not a Zenoh callback
        return acknowledge(robot, episode, end)

    s = sidecar(lambda r, e, c: [("score", score(r, e, c))], late_ack)
    with client_for(s) as client:
        ep = client.episode("robot-1", "ep-1", task="pick")
        ep.score(CHUNK, timeout=3)
        ep.end("success")
        assert client.release_robot("robot-1")
        assert "robot-1" in client._robots  # its ack is awaited
        assert wait_until(lambda: "robot-1" not in client._robots, 3)
        assert not client._unacked_ends and client.ends_unacknowledged == 0
    assert errors() == []


# ---- replay batches (docs/protocol.md) ----------------------------------------------------------------

def replaying_sidecar(sidecar, at: int = 39, **resync_changes) -> ScriptedSidecar:
    """Answers every chunk, except step ``at``, which it asks to be replayed (``resync_changes``
    on the resync), and the replayed chunks, of which only those that want a score."""
    def script(r, e, c):
        if c["step"] == at and not c.get("replay"):
            return [("score", resync(r, e, c, **resync_changes))]
        return [("score", score(r, e, c))] if not c.get("replay") or c.get("want_score") else []

    return sidecar(script)


def scored_steps(s: ScriptedSidecar, n: int = 40) -> list[int]:
    with client_for(s) as client:
        ep = client.episode("robot-1", "ep-1", task="pick")
        return [ep.score(CHUNK).step for _ in range(n)]


def test_a_replay_goes_in_batches_of_at_most_what_the_sidecar_asked_for(sidecar, errors):
    s = replaying_sidecar(sidecar, batch_max=16)
    assert scored_steps(s) == list(range(40))
    assert s.replayed() == list(range(40)) and s.batches == 3  # 16 + 16 + 8
    assert errors() == []


def test_a_replay_goes_chunk_by_chunk_to_a_sidecar_that_does_not_ask_for_batches(sidecar, errors):
    """An older sidecar's resync has no batch_max: it reads one chunk message per put."""
    s = replaying_sidecar(sidecar, batch_max=None)
    assert scored_steps(s) == list(range(40))
    assert s.replayed() == list(range(40)) and s.batches == 0
    assert errors() == []


@pytest.mark.parametrize("batch_max", [1, 0, -5, "64", 2.5, True])
def test_a_batch_max_that_is_no_count_above_one_replays_chunk_by_chunk(sidecar, errors, batch_max):
    s = replaying_sidecar(sidecar, batch_max=batch_max)
    assert scored_steps(s) == list(range(40))
    assert s.replayed() == list(range(40)) and s.batches == 0
    assert errors() == []


def test_a_batch_max_beyond_the_protocol_limit_is_held_to_it(sidecar, errors):
    s = replaying_sidecar(sidecar, at=149, batch_max=10**9)
    assert scored_steps(s, 150) == list(range(150))
    assert s.replayed() == list(range(150)) and s.batches == 3  # 64 + 64 + 22, not one batch of 150
    assert errors() == []


@pytest.mark.parametrize("alert", [True, False], ids=["after the alert", "no alert"])
def test_an_end_says_whether_the_client_has_had_the_episodes_alert(sidecar, alert):
    """A replica the episode moved to after its last chunk counts the end closed, and alerted by
    the end's word: it never saw the alert, the replica that held the episode did."""
    def script(r, e, c):
        out = [("score", score(r, e, c, alert=alert, p_max=0.9 if alert else 0.25))]
        return ([("alert", score(r, e, c, alert=True))] if alert else []) + out

    s = sidecar(script)
    with client_for(s) as client:
        ep = client.episode("robot-1", "ep-1", task="pick")
        ep.score(CHUNK)
        assert wait_until(lambda: ep.alerted == alert)
        ep.end("success")
        assert wait_until(lambda: s.ends)
    assert s.ends[0].get("alerted", False) is alert
