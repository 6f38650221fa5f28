"""Isolation inside one sidecar: what one robot sends cannot stall, crowd out or flood the
others, and memory stays within the configured bounds (issue 9, item 3).

Driven through the transport-free engine with real msgpack payloads and the real tiny model.
"""

from __future__ import annotations

import logging
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh

from actprobe.bench.synthetic import TASKS, random_walk_episode
from actprobe.clients import protocol as proto
from actprobe.clients.msgpack_numpy import packb
from actprobe.sidecar.config import ServeConfig
from actprobe.sidecar.engine import CHUNK, EMBEDDED, END, Engine


from conftest import make_engine as engine_for, wait_until


def send(engine: Engine, robot: str, episode: str, step: int, chunk, t_ns: int | None = None, **header) -> list[dict]:
    key = proto.episode_key("actprobe", robot, episode, "chunk")
    msg = proto.chunk_message(step, chunk, 8, step if t_ns is None else t_ns, **header)
    return scores(engine.process([(CHUNK, key, packb(msg), 0)]))


def scores(puts: list) -> list[dict]:
    """The score replies among an engine's puts (alerts left out)."""
    return [msgpack.unpackb(p, raw=False) for k, p, _t in puts if str(k).endswith("/score")]


CHUNKS = random_walk_episode(np.random.default_rng(0), 6)


def test_meta_nested_900_deep_is_bad_field_not_an_internal_error(model):
    engine = engine_for(model)
    meta: dict = {}
    inner = meta
    for _ in range(900):
        inner["x"] = {}
        inner = inner["x"]
    (reply,) = send(engine, "r", "e", 0, CHUNKS[0], task=TASKS["task_0"], meta=meta)
    assert reply["status"] == "error" and reply["error"]["code"] == "bad_field", reply
    assert engine.stats.errors["internal"] == 0 and len(engine.table) == 0


def test_meta_over_max_meta_bytes_is_refused(model):
    engine = engine_for(model, max_meta_bytes=1000)
    (reply,) = send(engine, "r", "e", 0, CHUNKS[0], task=TASKS["task_0"], meta={"blob": "x" * 2000})
    assert reply["error"]["code"] == "bad_field" and "max_meta_bytes" in reply["error"]["message"]
    (reply,) = send(engine, "r", "e", 0, CHUNKS[0], task=TASKS["task_0"], meta={"note": "small"})
    assert reply["status"] == "ok"


def test_a_long_robot_name_gives_a_short_error_and_log_line(model, caplog):
    engine = engine_for(model)
    name = "r" * 10_000
    key = f"actprobe/00/{name}/e/chunk"
    with caplog.at_level(logging.WARNING, logger="actprobe.sidecar"):
        (_k, payload, _t), = engine.process([(CHUNK, key, packb(proto.chunk_message(0, CHUNKS[0], 8, 0, task="t")), 0)])
    reply = msgpack.unpackb(payload, raw=False)
    assert reply["error"]["code"] == "bad_key"
    assert len(reply["error"]["message"]) < 300
    assert sum(len(r.getMessage()) for r in caplog.records) < 600


def test_warnings_about_bad_input_are_rate_limited(model, caplog):
    engine = engine_for(model, fair_share=1000)
    key = proto.episode_key("actprobe", "r", "e", "chunk")
    with caplog.at_level(logging.WARNING, logger="actprobe.sidecar"):
        engine.process([(CHUNK, key, b"\xc1", 0)] * 1000)
    assert engine.stats.errors["not_msgpack"] == 1000  # every message is still answered and counted
    assert len(caplog.records) <= 10


def test_one_robot_cannot_hold_more_than_its_open_episode_quota(model):
    engine = engine_for(model, max_episodes_per_robot=3)
    for i in range(3):
        assert send(engine, "greedy", f"e{i}", 0, CHUNKS[0], task=TASKS["task_0"])[0]["status"] == "ok"
    (reply,) = send(engine, "greedy", "e3", 0, CHUNKS[0], task=TASKS["task_0"])
    assert reply["error"]["code"] == "too_many_episodes"
    assert send(engine, "greedy", "e0", 0, CHUNKS[0], task=TASKS["task_0"])[0]["status"] == "ok"  # a restart is fine
    assert send(engine, "other", "e0", 0, CHUNKS[0], task=TASKS["task_0"])[0]["status"] == "ok"


def test_a_robot_over_its_message_rate_is_told_once_a_second_and_others_are_served(model):
    engine = engine_for(model, robot_rate=10.0)  # burst: 2 s worth = 20 messages
    answers = []
    for k in range(40):  # well within a second
        answers += send(engine, "flood", f"e{k}", 0, CHUNKS[0], task=TASKS["task_0"])
    codes = [a["status"] if a["status"] != "error" else a["error"]["code"] for a in answers]
    assert codes == ["ok"] * 20 + ["rate_limited"]  # the other 19 are dropped unanswered
    assert engine.stats.quota_drops == 19 and len(engine.table) == 20
    assert send(engine, "calm", "e", 0, CHUNKS[0], task=TASKS["task_0"])[0]["status"] == "ok"


def test_a_chunk_the_compiled_round_cannot_take_counts_as_its_cost_against_the_robots_rate(model):
    """A new H at every step sends each chunk to the Python path (12 to 20 times the compiled cost):
    one robot doing so within its message rate held every robot's rounds up (a calm robot's p50
    1 ms to 8.5-10 ms). Each such chunk now counts PYTHON_PATH_COST messages; a robot whose
    chunks keep one shape is charged one each, as before."""
    from actprobe.sidecar.engine import PYTHON_PATH_COST

    rng = np.random.default_rng(5)
    codes = {}
    for robot, varying in (("steady", False), ("varying", True)):
        engine = engine_for(model, robot_rate=100.0)  # burst: 2 s worth = 200 messages
        answers = send(engine, robot, "e", 0, CHUNKS[0], task=TASKS["task_0"])
        for k in range(1, 40):  # well within a second, and within the 200 messages of its burst
            h = int(rng.integers(2, 30)) if varying else CHUNKS[0].shape[0]
            answers += send(engine, robot, "e", k, rng.normal(0, 0.1, (h, 7)).astype(np.float32))
        codes[robot] = [a["status"] if a["status"] != "error" else a["error"]["code"] for a in answers]
    assert codes["steady"] == ["ok"] * 40
    assert "rate_limited" in codes["varying"], codes["varying"]
    assert codes["varying"].index("rate_limited") <= 200 // PYTHON_PATH_COST + 2


def test_a_calm_robot_sharing_rounds_with_a_robot_alternating_its_horizon_is_charged_one_message_a_chunk(model):
    """The attacker's chunk of the calm robot's H (after one of another H) shared the calm robot's
    group of the round; the compiled round refused the group, and both robots were charged."""
    engine = engine_for(model, robot_rate=100.0)  # burst: 200 messages
    engine.chunk_by_chunk = False  # rounds of both robots' chunks (as with --http or a log)
    rng = np.random.default_rng(6)
    codes = []
    for k in range(120):  # well within a second: the calm robot's 120 messages fit its burst
        events = []
        for robot, h in (("calm", 16), ("alternating", 16 if k % 2 == 0 else 10)):
            msg = proto.chunk_message(k, rng.normal(0, 0.1, (h, 7)).astype(np.float32), 8, k,
                                      task=TASKS["task_0"] if k == 0 else None)
            events.append((CHUNK, proto.episode_key("actprobe", robot, "e", "chunk"), packb(msg), 0))
        codes += [a["status"] if a["status"] != "error" else a["error"]["code"] for a in scores(engine.process(events))
                  if a["robot"] == "calm"]
    assert codes == ["ok"] * 120


def test_a_robot_over_its_rate_and_told_is_muted_and_dropped_unread_until_its_bucket_refills(model):
    engine = engine_for(model, robot_rate=10.0)  # burst: 20 messages, then one every 0.1 s
    for k in range(25):
        send(engine, "flood", f"e{k}", 0, CHUNKS[0], task=TASKS["task_0"])
    flood_key = proto.episode_key("actprobe", "flood", "e99", "chunk")
    calm_key = proto.episode_key("actprobe", "calm", "e", "chunk")
    assert "flood" in engine.quotas.muted and "calm" not in engine.quotas.muted
    drops = engine.stats.quota_drops
    assert engine.drop_muted(flood_key)  # what the batch would have dropped, unread
    assert not engine.drop_muted(calm_key)
    assert engine.stats.quota_drops == drops + 1 and engine.stats.dropped_unread == 1
    time.sleep(0.15)  # a token again: no longer muted, and forgotten
    assert not engine.drop_muted(flood_key) and "flood" not in engine.quotas.muted
    assert send(engine, "flood", "e99", 0, CHUNKS[0], task=TASKS["task_0"])[0]["status"] == "ok"


def flooded_quotas(rate: float, now: float):
    """Quotas whose robot "flood" has spent its burst at ``now`` and been told (muted)."""
    from actprobe.clients.protocol import ProtocolError
    from actprobe.sidecar.quotas import RobotQuotas

    quotas = RobotQuotas(rate, 60, unheld_end_burst=64)
    assert all(quotas.message("flood", now) for _ in range(int(2 * rate)))
    with pytest.raises(ProtocolError, match="rate_limited"):
        quotas.message("flood", now)
    return quotas


def test_a_muted_robot_stays_muted_until_its_bucket_holds_20_ms_of_its_rate_again():
    """The mute lifted at the next token (every 0.2 ms at 5,000/s), so under a flood most
    messages were read, queued and refused in the batch: 1,682 of 98,973 were dropped unread."""
    from actprobe.sidecar.quotas import MUTE_REFILL_SECONDS

    t = 100.0
    quotas = flooded_quotas(5000.0, t)
    assert quotas.is_muted("flood", t + 0.001)  # 5 tokens back: still muted
    assert not quotas.message("flood", t + 0.001)
    assert not quotas.is_muted("flood", t + MUTE_REFILL_SECONDS + 0.001)
    assert quotas.message("flood", t + MUTE_REFILL_SECONDS + 0.001)


def test_muting_in_bursts_keeps_a_flooding_robots_admitted_rate():
    from actprobe.clients.protocol import ProtocolError

    t, rate = 100.0, 5000.0
    quotas = flooded_quotas(rate, t)
    admitted = 0
    for i in range(1, 50_001):  # one second at 50,000 messages/s
        try:
            admitted += quotas.message("flood", t + i / 50_000)
        except ProtocolError:  # the refusal answered once a second
            pass
    assert rate - 150 <= admitted <= rate + 1


def test_a_flooding_robot_over_its_rate_is_dropped_before_it_is_read_and_others_are_served(inproc_sidecar):
    """Through Zenoh: the serving loop drops a muted robot's messages in its drain loop (the
    status counts them as dropped_unread), answers the flood's one refusal a second, and scores
    a calm robot meanwhile."""
    from actprobe.clients import ProbeClient

    sc, endpoint = inproc_sidecar(robot_rate=50.0)
    with ProbeClient(endpoint, reply_timeout=10) as client:
        assert client.wait_for_sidecar(10)
        refusals = []
        flood = client.session.declare_subscriber(proto.episode_key("actprobe", "flood", "*", "score"),
                                                  lambda sample: refusals.append(sample.payload.to_bytes()))
        t0 = time.monotonic()
        for k in range(3000):
            client.session.put(proto.episode_key("actprobe", "flood", f"f{k}", "chunk"),
                               packb(proto.chunk_message(0, CHUNKS[0], 8, k + 1, task=TASKS["task_0"])))
        calm = client.episode("calm", "e", task=TASKS["task_0"], stride=8)
        assert [calm.score(c, timeout=10).step for c in CHUNKS[:3]] == [0, 1, 2]
        status = client.status()[0]
        seconds = time.monotonic() - t0
        flood.undeclare()
    assert status["dropped_unread"] > 0
    assert status["quota_drops"] >= status["dropped_unread"]
    codes = [msgpack.unpackb(r, raw=False).get("error", {}).get("code") for r in refusals]
    assert 1 <= codes.count("rate_limited") <= int(seconds) + 2  # one a second


def test_a_robot_bringing_new_task_texts_too_fast_is_refused(model):
    _path, probe, _table = model
    engine = engine_for(model, max_new_tasks_per_minute=5)
    rng = np.random.default_rng(1)
    codes = []
    for i in range(8):  # client-sent vectors: each new one is a new task for the cache
        v = rng.normal(0, 1, probe.embed_dim).astype(np.float32)
        r = send(engine, "r", f"e{i}", 0, CHUNKS[0], task_embedding=v)[0]
        codes.append(r["status"] if r["status"] != "error" else r["error"]["code"])
    assert codes == ["ok"] * 5 + ["rate_limited"] * 3


def test_the_task_cache_is_bounded_and_an_evicted_task_scores_the_same_when_it_returns(model):
    _path, probe, _table = model
    engine = engine_for(model, task_cache_size=4, max_new_tasks_per_minute=100)
    rng = np.random.default_rng(2)
    vectors = [rng.normal(0, 1, probe.embed_dim).astype(np.float32) for _ in range(10)]
    first = send(engine, "r", "e", 0, CHUNKS[0], task_embedding=vectors[0])[0]["p"]
    for i, v in enumerate(vectors[1:]):
        send(engine, "r", f"x{i}", 0, CHUNKS[0], task_embedding=v)
    assert len(engine.tasks) == 4 and engine.tasks.evictions == 6
    again = send(engine, "r", "e2", 0, CHUNKS[0], task_embedding=vectors[0])[0]["p"]
    assert again == first


def test_a_task_evicted_by_other_robots_is_not_charged_again_to_the_robot_that_brings_it_back(model):
    """Other names' new vectors evicted a robot's texts from the cache again and again, and each
    return was charged as a new task: the robot was refused rate_limited for its own three texts."""
    _path, probe, _table = model
    engine = engine_for(model, task_cache_size=2, max_new_tasks_per_minute=3)
    rng = np.random.default_rng(4)
    mine = [rng.normal(0, 1, probe.embed_dim).astype(np.float32) for _ in range(3)]
    codes = []
    for round_ in range(4):
        for j, v in enumerate(mine):  # each evicts the one before (a cache of 2, others' vectors between)
            r = send(engine, "victim", f"e{round_}-{j}", 0, CHUNKS[0], task_embedding=v)[0]
            codes.append(r["status"] if r["status"] != "error" else r["error"]["code"])
            for k in range(2):
                send(engine, f"other-{round_}-{j}-{k}", "e", 0, CHUNKS[0],
                     task_embedding=rng.normal(0, 1, probe.embed_dim).astype(np.float32))
    assert engine.tasks.evictions > 12 and codes == ["ok"] * 12
    extra = rng.normal(0, 1, probe.embed_dim).astype(np.float32)  # a fourth text: over its 3 a minute
    r = send(engine, "victim", "e-new", 0, CHUNKS[0], task_embedding=extra)[0]
    assert r["status"] == "error" and r["error"]["code"] == "rate_limited"


def test_a_name_muted_once_and_gone_is_forgotten_by_the_sweep():
    """A mute ends a second after it was told; a name that sent nothing more stayed muted for
    good (100,000 over-rate names, 100,000 entries)."""
    quotas = flooded_quotas(10.0, 100.0)
    assert "flood" in quotas.muted
    quotas.sweep(100.5)
    assert "flood" in quotas.muted
    quotas.sweep(101.1)
    assert quotas.muted == {}


class GatedEmbedder:
    """The model's own table embedder, held at a gate for one text: an embedding that takes as
    long as the test wants (a sentence model on a long text takes 10-150 ms)."""

    def __init__(self, table, slow_text: str) -> None:
        self.table, self.slow_text, self.gate = table, slow_text, threading.Event()
        self.dim = table.dim

    def embed(self, text: str) -> np.ndarray:
        if text == self.slow_text:
            assert self.gate.wait(10)
        return self.table.embed(text)

    def spec(self) -> dict:
        return self.table.spec()


def test_a_new_task_text_is_embedded_off_the_serving_path_and_its_episode_resumes_in_order(model):
    path, probe, table = model
    slow = TASKS["task_1"]
    embedder = GatedEmbedder(table, slow)
    woken = threading.Semaphore(0)
    engine = engine_for(model, embedder=embedder, wake=woken.release)

    def settle() -> list[dict]:  # what the transport does when woken: hand the engine an EMBEDDED event
        assert woken.acquire(timeout=10)
        return scores(engine.process([(EMBEDDED, None, None, 0)]))

    assert send(engine, "calm", "e", 0, CHUNKS[0], task=TASKS["task_0"]) == []  # parked while embedded
    (calm0,) = settle()
    assert calm0["status"] == "ok" and calm0["step"] == 0
    # the slow text: its step 0 and step 1 wait; the calm robot is served meanwhile
    assert send(engine, "slow", "e", 0, CHUNKS[0], task=slow) == []
    assert send(engine, "slow", "e", 1, CHUNKS[1]) == []
    for k in range(1, 5):
        (r,) = send(engine, "calm", "e", k, CHUNKS[k])
        assert r["status"] == "ok" and r["step"] == k
    embedder.gate.set()
    resumed = settle()
    assert [(r["robot"], r["step"], r["status"]) for r in resumed] == [("slow", 0, "ok"), ("slow", 1, "ok")]
    inline = engine_for(model)  # the same episode with the text embedded inline
    expected = [send(inline, "slow", "e", k, CHUNKS[k], **({"task": slow} if k == 0 else {}))[0]["p"] for k in (0, 1)]
    assert [r["p"] for r in resumed] == expected


def test_an_episode_resumed_after_its_embedding_is_scored_in_a_batch_the_one_chunk_path_takes_whole(model):
    """A parked step 0 whose text is embedded goes on in the next batch whatever that batch holds:
    here one steady chunk of another episode, which the one-chunk path answers alone (before, the
    resumed step 0 was never answered and its episode stayed before step 0)."""
    path, probe, table = model
    slow = TASKS["task_1"]
    embedder = GatedEmbedder(table, slow)
    woken = threading.Semaphore(0)
    engine = engine_for(model, embedder=embedder, wake=woken.release)
    assert send(engine, "calm", "e", 0, CHUNKS[0], task=TASKS["task_0"]) == []
    assert woken.acquire(timeout=10)
    assert [r["status"] for r in scores(engine.process([(EMBEDDED, None, None, 0)]))] == ["ok"]
    assert send(engine, "slow", "e", 0, CHUNKS[0], task=slow) == []  # parked
    embedder.gate.set()
    assert woken.acquire(timeout=10)  # embedded; the batch below comes before the EMBEDDED event
    got = send(engine, "calm", "e", 1, CHUNKS[1])
    assert [(r["robot"], r["step"], r["status"]) for r in got] == [("calm", 1, "ok"), ("slow", 0, "ok")]
    (r1,) = send(engine, "slow", "e", 1, CHUNKS[1])
    assert (r1["step"], r1["status"]) == (1, "ok")


def test_a_flooding_robot_waits_behind_its_share_and_the_others_are_scored_in_the_first_batch(model):
    """Fair service: a batch takes at most fair_share messages of one robot; the rest wait, in
    order, for the next batches, and nothing is lost."""
    engine = engine_for(model, fair_share=4, max_episodes_per_robot=100, robot_rate=1e6)
    key = lambda robot, ep: proto.episode_key("actprobe", robot, ep, "chunk")  # noqa: E731
    flood = [(CHUNK, key("flood", f"e{i}"), packb(proto.chunk_message(0, CHUNKS[0], 8, i, task=TASKS["task_0"])), 0)
             for i in range(10)]
    calm = (CHUNK, key("calm", "e"), packb(proto.chunk_message(0, CHUNKS[0], 8, 0, task=TASKS["task_0"])), 0)
    first = scores(engine.process(flood + [calm]))
    assert [r["robot"] for r in first] == ["flood"] * 4 + ["calm"]
    assert engine.backlog == 6
    second, third = scores(engine.process([])), scores(engine.process([]))
    assert [r["episode"] for r in second + third] == [f"e{i}" for i in range(4, 10)] and engine.backlog == 0


def test_dropping_the_waiting_chunks_keeps_the_waiting_ends_in_order(model):
    """What a replica back from a freeze does with its backlog (sidecar/freeze.py): the chunks
    go unscored, the ends stay and are taken in order, and the byte counts come back to zero."""
    engine = engine_for(model, fair_share=2, max_episodes_per_robot=100, robot_rate=1e6)
    key = lambda ep, kind: proto.episode_key("actprobe", "flood", ep, kind)  # noqa: E731
    opens = [(CHUNK, key(f"e{i}", "chunk"), packb(proto.chunk_message(0, CHUNKS[0], 8, i, task=TASKS["task_0"])), 0)
             for i in range(3)]
    scores(engine.process(opens[:2]))  # e0 and e1 open
    waiting = opens[2:] + [(END, key("e0", "end"), packb(proto.end_message("success")), 0),
                           (CHUNK, key("e1", "chunk"), packb(proto.chunk_message(1, CHUNKS[1], 8, 1)), 0),
                           (END, key("e1", "end"), packb(proto.end_message("failure")), 0)]
    filler = [(CHUNK, key(f"f{i}", "chunk"), packb(proto.chunk_message(0, CHUNKS[0], 8, 9, task=TASKS["task_0"])), 0)
              for i in range(2)]
    scores(engine.process(filler + waiting))  # the share goes to the filler: the rest waits
    assert engine.backlog == 4
    assert engine.drop_waiting_chunks() == 2  # e2's step 0 and e1's step 1
    assert engine.backlog == 2 and engine.backlog_bytes > 0  # the two ends wait, nothing else
    engine.process([])
    assert engine.backlog == 0 and engine.backlog_bytes == 0
    assert set(engine.table.info) == {("flood", "f0"), ("flood", "f1")}  # e0 and e1 ended, e2 never opened
    assert engine.stats.chunks == 4


def test_a_running_sidecar_serves_other_robots_while_a_new_task_text_is_embedded(model):
    """The Zenoh adapter wires the engine's embedding worker: while one robot's new task text is
    being embedded, a robot whose text is known is scored; the first is answered once its text is
    ready. (New texts queue behind each other on the one worker.)"""
    from conftest import free_endpoint

    from actprobe.clients import ProbeClient
    from actprobe.sidecar.server import Sidecar

    path, probe, table = model
    embedder = GatedEmbedder(table, TASKS["task_1"])
    endpoint = free_endpoint()
    sc = Sidecar(ServeConfig(model=path, listen=[endpoint]), probe=probe, embedder=embedder).start()
    thread = sc.run_in_thread()
    try:
        with ProbeClient(endpoint, reply_timeout=10) as client:
            assert client.wait_for_sidecar(10)
            calm = client.episode("calm", "e", task=TASKS["task_0"], stride=8)
            assert calm.score(CHUNKS[0], timeout=5).step == 0  # its text is cached from now on
            slow = client.episode("slow", "e", task=TASKS["task_1"], stride=8).send(CHUNKS[0])
            assert [calm.score(c, timeout=5).step for c in CHUNKS[1:5]] == [1, 2, 3, 4]
            assert not slow.done()
            embedder.gate.set()
            assert slow.result(10).step == 0
    finally:
        sc.stop()
        thread.join(5)
        sc.close()


def test_a_robot_sending_big_messages_gets_its_share_of_a_batch_in_bytes(model):
    """Fair service weighs a message by its size: a batch takes a robot's messages up to
    fair_share_bytes of payload (its first one always), so big messages cannot make a batch long
    for everyone; the rest wait in order and nothing is lost."""
    engine = engine_for(model, fair_share_bytes=3000, max_episodes_per_robot=100, robot_rate=1e6)
    key = lambda robot, ep: proto.episode_key("actprobe", robot, ep, "chunk")  # noqa: E731
    big_meta = {"note": "x" * 900}  # a chunk of about 1.4 kB: two fit in 3,000 bytes
    flood = [(CHUNK, key("flood", f"e{i}"), packb(proto.chunk_message(0, CHUNKS[0], 8, i, task=TASKS["task_0"],
                                                                      meta=big_meta)), 0) for i in range(5)]
    assert all(1000 < len(e[2]) < 1500 for e in flood)
    calm = (CHUNK, key("calm", "e"), packb(proto.chunk_message(0, CHUNKS[0], 8, 0, task=TASKS["task_0"])), 0)
    first = scores(engine.process(flood + [calm]))
    assert [r["robot"] for r in first] == ["flood"] * 2 + ["calm"]
    assert engine.backlog == 3 and engine.backlog_bytes > sum(len(e[2]) for e in flood[2:])
    rest = scores(engine.process([])) + scores(engine.process([]))
    assert [r["episode"] for r in rest] == ["e2", "e3", "e4"] and engine.backlog == engine.backlog_bytes == 0


def test_a_message_alone_over_what_is_held_for_a_robot_is_dropped_with_its_size_named(model, caplog):
    """With max_payload raised past the per-robot hold, one message past the robot's share of a
    turn is dropped on its own: the warning names its size (it had said "0 messages, 0 bytes")."""
    from actprobe.sidecar import engine as engine_module

    limit = engine_module.MAX_BACKLOG_BYTES_PER_ROBOT
    engine = engine_for(model, max_payload=2 * limit, fair_share_bytes=1, robot_rate=1e6)
    key = proto.episode_key("actprobe", "big", "e", "chunk")
    first = packb({"v": 1, "step": 1, "stride": 8})
    huge = packb({"v": 1, "step": 1, "stride": 8, "junk": b"x" * (limit + 1)})
    with caplog.at_level(logging.WARNING, logger="actprobe.sidecar"):
        engine.process([(CHUNK, key, first, 0), (CHUNK, key, huge, 0)])
    assert engine.stats.backlog_drops == 1 and engine.backlog == 0
    (warning,) = [r.getMessage() for r in caplog.records if "holds back for one robot" in r.getMessage()]
    assert f"a message of {len(huge) + len(key) + engine_module.HELD_OVERHEAD} bytes" in warning


def test_a_message_bigger_than_the_byte_share_is_still_served_one_per_batch(model):
    engine = engine_for(model, fair_share_bytes=100, max_episodes_per_robot=100, robot_rate=1e6)
    flood = [(CHUNK, proto.episode_key("actprobe", "flood", f"e{i}", "chunk"),
              packb(proto.chunk_message(0, CHUNKS[0], 8, i, task=TASKS["task_0"])), 0) for i in range(3)]
    served = [len(scores(engine.process(flood if k == 0 else []))) for k in range(4)]
    assert served == [1, 1, 1, 0]


def test_what_a_robot_has_waiting_is_bounded_in_bytes_and_beyond_it_is_dropped_unanswered(model):
    """A count of held messages bounds nothing when each may be 1 MiB: one robot's backlog holds
    at most MAX_BACKLOG_BYTES_PER_ROBOT; beyond, its messages are dropped unanswered, as if lost
    (a client resends), and the others are served."""
    from actprobe.sidecar import engine as engine_module

    engine = engine_for(model, fair_share_bytes=1, max_episodes_per_robot=100, robot_rate=1e6)
    key = proto.episode_key("actprobe", "big", "e", "chunk")
    big = packb({"v": 1, "step": 1, "stride": 8, "junk": b"x" * 900_000})
    n = 2 * engine_module.MAX_BACKLOG_BYTES_PER_ROBOT // len(big)
    calm = (CHUNK, proto.episode_key("actprobe", "calm", "e", "chunk"),
            packb(proto.chunk_message(0, CHUNKS[0], 8, 0, task=TASKS["task_0"])), 0)
    replies = scores(engine.process([(CHUNK, key, big, 0)] * n + [calm]))
    assert engine.backlog_bytes <= engine_module.MAX_BACKLOG_BYTES_PER_ROBOT
    assert engine.backlog < n - 1 and engine.stats.backlog_drops == n - 1 - engine.backlog  # one was served
    assert [r["error"]["code"] for r in replies if r["robot"] == "big"] == ["missing_field"]  # the one served
    assert [r["status"] for r in replies if r["robot"] == "calm"] == ["ok"]


def test_messages_waiting_for_a_task_embedding_are_bounded_in_bytes_and_beyond_dropped_unanswered(model, monkeypatch):
    from actprobe.sidecar import engine as engine_module

    monkeypatch.setattr(engine_module, "MAX_PARKED_BYTES", 32_000_000)  # a robot's part: 4,000,000
    path, probe, table = model
    slow = TASKS["task_1"]
    embedder = GatedEmbedder(table, slow)
    engine = engine_for(model, embedder=embedder, wake=lambda: None, robot_rate=1e6, fair_share_bytes=10**8)
    assert send(engine, "slow", "e", 0, CHUNKS[0], task=slow) == []  # parked while its text is embedded
    key = proto.episode_key("actprobe", "slow", "e", "chunk")
    big = packb({"v": 1, "step": 1, "stride": 8, "junk": b"x" * 900_000})
    replies = scores(engine.process([(CHUNK, key, big, 0)] * 8))
    status = engine.status_document()
    assert status["parked_bytes"] <= 4_000_000 and status["parked_messages"] == 1 + 4
    # the rest dropped unanswered, as if lost: a refusal of a copy of the waiting step 0 would
    # make the client give up the step the sidecar goes on to score
    assert replies == [] and status["parked_drops"] == 4
    embedder.gate.set()


def test_a_per_shard_replica_drops_what_its_callbacks_cannot_queue_and_serves_on(inproc_sidecar):
    """A replica owning some shards takes chunks from Zenoh callbacks, which cannot wait: while
    its serving loop is busy they queue at most MAX_QUEUED_BYTES, and beyond it drop (counted
    as intake_drops; the client resends a lost chunk). Unbounded, one peer's costly messages grew
    a replica 140 MB a second."""
    from actprobe.clients import ProbeClient
    from actprobe.sidecar import server as server_module

    robot = "calm"
    sc, endpoint = inproc_sidecar(shards=[proto.shard(robot)])
    release = threading.Event()
    busy = threading.Thread(target=lambda: sc.run_on_serving_thread(lambda: release.wait(30), timeout=40))
    with ProbeClient(endpoint, reply_timeout=20) as client:
        assert client.wait_for_sidecar(10)
        busy.start()  # the serving loop now waits: nothing leaves the queue
        big = packb({"v": 1, "step": 1, "stride": 8, "junk": b"x" * 1_000_000})
        n = server_module.MAX_QUEUED_BYTES // len(big) + 20
        for k in range(n):
            client.session.put(proto.episode_key("actprobe", robot, f"big{k}", "chunk"), big)
        assert wait_until(lambda: sc.engine.stats.intake_drops >= 10, timeout=20)
        assert sc._intake.queued <= server_module.MAX_QUEUED_BYTES
        release.set()
        busy.join(40)
        calm = client.episode(robot, "e", task=TASKS["task_0"], stride=8)
        assert [calm.score(c, timeout=20).step for c in CHUNKS[:3]] == [0, 1, 2]
        assert wait_until(lambda: sc._intake.queued == 0)
        assert client.status()[0]["intake_drops"] >= 10


class RecordingEmbedder:
    """Embeds every text as the model's first task (only the order matters here), recording the
    order; held at a gate on ``gate_text`` (None: on every text)."""

    def __init__(self, table, gate_text: str) -> None:
        self.table, self.gate_text, self.gate, self.order = table, gate_text, threading.Event(), []
        self.dim = table.dim

    def embed(self, text: str) -> np.ndarray:
        self.order.append(text)
        if self.gate_text is None or text == self.gate_text:
            assert self.gate.wait(10)
        return self.table.embed(TASKS["task_0"])

    def spec(self) -> dict:
        return self.table.spec()


def test_new_task_texts_are_embedded_one_robot_at_a_time_in_turn(model):
    """One robot's queue of new texts does not hold another robot's text behind all of it: the
    embedding worker takes the robots in turn (a security test: 60 texts of 4 kB from one robot
    held another's new text 12.8 s)."""
    _path, _probe, table = model
    embedder = RecordingEmbedder(table, "a-1")
    engine = engine_for(model, embedder=embedder, wake=lambda: None)
    assert send(engine, "flood", "e1", 0, CHUNKS[0], task="a-1") == []
    assert wait_until(lambda: embedder.order == ["a-1"])  # the worker is on it, held
    for episode, text in (("e2", "a-2"), ("e3", "a-3")):
        assert send(engine, "flood", episode, 0, CHUNKS[0], task=text) == []
    assert send(engine, "calm", "e", 0, CHUNKS[0], task="b-1") == []
    embedder.gate.set()
    assert wait_until(lambda: len(embedder.order) == 4)
    assert embedder.order == ["a-1", "a-2", "b-1", "a-3"]


def test_one_robot_cannot_fill_the_messages_waiting_for_embeddings(model):
    """A robot's parked messages are at most an eighth of the whole: past it, its own are
    refused and another robot's new episode still waits for its text, not refused."""
    from actprobe.sidecar import engine as engine_module

    _path, _probe, table = model
    embedder = RecordingEmbedder(table, None)
    engine = engine_for(model, embedder=embedder, wake=lambda: None, robot_rate=1e9, fair_share=10**6,
                        fair_share_bytes=10**9, max_episodes_per_robot=10**4)
    share = engine_module.MAX_PARKED // 8
    flood = []
    for i in range(share // 200 + 2):  # episodes of new texts, 200 chunks behind each
        key = proto.episode_key("actprobe", "flood", f"f{i}", "chunk")
        flood.append((CHUNK, key, packb(proto.chunk_message(0, CHUNKS[0], 8, 1, task=f"text {i}")), 0))
        flood += [(CHUNK, key, packb(proto.chunk_message(k, CHUNKS[k % 6], 8, k + 1)), 0) for k in range(1, 200)]
    refused = scores(engine.process(flood))
    assert "rate_limited" in {r["error"]["code"] for r in refused if r["status"] == "error"}
    assert engine.status_document()["parked_messages"] == share
    assert send(engine, "calm", "e", 0, CHUNKS[0], task="calm text") == []  # parked, not refused
    assert engine.status_document()["parked_messages"] == share + 1
    embedder.gate.set()


def test_texts_queued_for_embedding_are_bounded_whatever_names_bring_them(model, monkeypatch):
    """Each name's quota of new texts does not bound many names: past MAX_QUEUED_TEXTS queued, a
    new text is refused rate_limited (12,000 names had queued 11,999 texts, about 40 minutes of
    the embedding thread's work)."""
    from actprobe.sidecar import task_cache

    monkeypatch.setattr(task_cache, "MAX_QUEUED_TEXTS", 8, raising=False)
    _path, _probe, table = model
    embedder = RecordingEmbedder(table, None)  # the thread holds the first text: nothing drains
    engine = engine_for(model, embedder=embedder, wake=lambda: None)
    answers = [send(engine, f"name-{i}", "e", 0, CHUNKS[0], task=f"text {i}") for i in range(20)]
    refused = [a[0]["error"] for a in answers if a]
    assert engine.tasks.pending == 8 and len(refused) == 12
    assert {e["code"] for e in refused} == {"rate_limited"} and "waiting to be embedded" in refused[0]["message"]
    embedder.gate.set()


def test_a_text_whose_step_0_found_no_room_to_wait_is_not_embedded(model, monkeypatch):
    """A step 0 refused for want of room among the parked messages leaves its text out of the
    embedding thread's queue (it had stayed queued, work for no one)."""
    from actprobe.sidecar import engine as engine_module

    monkeypatch.setattr(engine_module, "MAX_PARKED", 16)  # a robot's part: 2 messages
    _path, _probe, table = model
    embedder = RecordingEmbedder(table, None)
    engine = engine_for(model, embedder=embedder, wake=lambda: None, max_episodes_per_robot=100)
    assert send(engine, "r", "e0", 0, CHUNKS[0], task="first") == []  # the thread takes it, held
    assert wait_until(lambda: embedder.order == ["first"])
    assert send(engine, "r", "e1", 0, CHUNKS[0], task="second") == []  # parked: the robot's part is now full
    (refused,) = send(engine, "r", "e2", 0, CHUNKS[0], task="third")
    assert refused["error"]["code"] == "rate_limited"
    assert engine.tasks.pending == 2  # "first" (being embedded) and "second"; not "third"
    embedder.gate.set()
    assert wait_until(lambda: len(embedder.order) == 2)
    time.sleep(0.2)
    assert embedder.order == ["first", "second"]


def test_a_robot_flooding_flush_queries_is_answered_busy_past_its_rate_and_others_flush(inproc_sidecar):
    """Flush queries skip the status queries' bound (a barrier must not be refused for an
    operator's queries); each robot's are limited to FLUSHES_PER_SECOND instead, the rest
    answered busy from the callback, so one robot's flood does not load the serving loop."""
    import zenoh

    from actprobe.clients import ProbeClient
    from actprobe.sidecar import server as server_module

    sc, endpoint = inproc_sidecar()
    with ProbeClient(endpoint, reply_timeout=10) as client:
        assert client.wait_for_sidecar(10)
        t0 = time.monotonic()
        handlers = [client.session.get(proto.flush_key("actprobe", "flood"), target=zenoh.QueryTarget.ALL,
                                       consolidation=zenoh.ConsolidationMode.NONE, timeout=5) for _ in range(300)]
        replies = [r for h in handlers for r in h]
        seconds = time.monotonic() - t0
        answered = sum(r.ok is not None for r in replies)
        busy = [r.err.payload.to_string() for r in replies if r.err is not None]
        assert answered <= server_module.FLUSHES_PER_SECOND * (1 + seconds) + 1
        assert len(busy) == 300 - answered and all("busy" in b for b in busy)
        calm = client.episode("calm", "e", task=TASKS["task_0"], stride=8)
        calm.score(CHUNKS[0])
        assert client.flush()  # another robot's barrier is answered


def test_flush_queries_of_many_robot_names_are_answered_busy_past_the_rate_in_all(inproc_sidecar, monkeypatch):
    """The per-robot rate does not bound a peer that flushes under many names (or wildcard
    keys): flush queries are also limited to FLUSHES_PER_SECOND_IN_ALL together. (Set to 100
    here: at 1,000 the bound would pass unlimited answers whenever sending took 2 s.)"""
    import zenoh

    from actprobe.clients import ProbeClient
    from actprobe.sidecar import server as server_module

    monkeypatch.setattr(server_module, "FLUSHES_PER_SECOND_IN_ALL", 100.0)
    n = 1000
    sc, endpoint = inproc_sidecar()
    with ProbeClient(endpoint, reply_timeout=10) as client:
        assert client.wait_for_sidecar(10)
        t0 = time.monotonic()
        handlers = [client.session.get(proto.flush_key("actprobe", f"name-{i}"), target=zenoh.QueryTarget.ALL,
                                       consolidation=zenoh.ConsolidationMode.NONE, timeout=10) for i in range(n)]
        replies = [r for h in handlers for r in h]
        seconds = time.monotonic() - t0
        answered = sum(r.ok is not None for r in replies)
        busy = [r.err.payload.to_string() for r in replies if r.err is not None]
        assert seconds < 8, "sending took too long for the bound to tell"
        assert answered <= server_module.FLUSHES_PER_SECOND_IN_ALL * (1 + seconds) + 1, (answered, seconds)
        assert len(busy) == n - answered and all("busy" in b for b in busy)


def test_a_key_longer_than_any_valid_one_is_dropped_before_it_is_held(inproc_sidecar):
    """A key is as long as the sender makes it (Zenoh carried 60 kB ones), and a held message
    keeps its key: 60 kB keys on 1-byte payloads held 3.6 GB counted as 15 MiB. The transport
    drops a chunk/end key longer than any valid one (``max_episode_key_len``) unread, in the
    all-shards FIFO and in a replica's callbacks alike."""
    from actprobe.clients import ProbeClient

    robot = "calm"
    for shards in (None, [proto.shard(robot)]):
        sc, endpoint = inproc_sidecar(**({"shards": shards} if shards else {}))
        with ProbeClient(endpoint, reply_timeout=10) as client:
            assert client.wait_for_sidecar(10)
            long_key = proto.episode_key("actprobe", robot, "e" * 60_000, "chunk")
            for _ in range(20):
                client.session.put(long_key, b"x", congestion_control=zenoh.CongestionControl.BLOCK)  # none dropped by the sender
            calm = client.episode(robot, "e", task=TASKS["task_0"], stride=8)
            assert [calm.score(c, timeout=10).step for c in CHUNKS[:2]] == [0, 1]
            assert wait_until(lambda: sc.engine.stats.long_keys_dropped == 20)
            assert sc.engine.backlog == 0 and sc.engine.stats.errors["bad_key"] == 0


def test_a_robot_token_flapping_as_fast_as_it_can_is_handled_a_few_times_not_once_a_flap(inproc_sidecar):
    """A robot may declare and undeclare its own liveliness token (a secure fleet's ACL allows
    that too) tens of thousands of times a second. Each removal had been queued and handled on
    its own, with a nudge and a FIFO marker each, and other robots' p99 rose 8-35x (attack
    runs). Removals that come while one of the robot's is waiting are merged into it."""
    from actprobe.clients import ProbeClient
    from actprobe.clients.session import open_session

    sc, endpoint = inproc_sidecar()
    flapper = open_session(mode="peer", connect=[endpoint])
    try:
        with ProbeClient(endpoint, reply_timeout=10) as client:
            assert client.wait_for_sidecar(10)
            flaps = 5000
            for _ in range(flaps):
                flapper.liveliness().declare_token(proto.robot_token_key("actprobe", "flapper")).undeclare()
            calm = client.episode("calm", "e", task=TASKS["task_0"], stride=8)
            assert [calm.score(c, timeout=10).step for c in CHUNKS[:3]] == [0, 1, 2]
            assert wait_until(lambda: client.status()[0]["robot_gone_events"] > 0, 10)
            handled = client.status()[0]["robot_gone_events"]
    finally:
        flapper.close()
    assert 1 <= handled <= flaps // 10, handled



def test_a_token_removal_that_comes_after_the_waiting_one_was_taken_is_queued_again_once_handled():
    """Merging must not swallow a removal that came after the waiting one was taken: the
    episodes the robot opened in between must be closed too, not left to the idle timeout."""
    from actprobe.sidecar.robot_removals import RobotRemovals

    removals = RobotRemovals()
    assert removals.came("arm") is True  # queued
    assert removals.came("arm") is False  # merged into the queued one
    assert removals.handled("arm") is True  # one came since: queue it again
    assert removals.handled("arm") is False
    assert removals.came("arm") is True and removals.handled("arm") is False
    assert not removals


def _varying_h_chunks(rng, steps, first: int = 0, replay: bool = False, episode: str = "e") -> list:
    """Chunk events of robot "varying", steps first..: a new H every step (a replay asks for the
    score of its last step, as the client's does)."""
    return [(CHUNK, proto.episode_key("actprobe", "varying", episode, "chunk"),
             packb(proto.chunk_message(k, rng.normal(0, 0.1, (2 + k % 20, 7)).astype(np.float32), 8, k, replay=replay,
                                       want_score=replay and k == steps - 1,
                                       task=TASKS["task_0"] if k == 0 else None)), 0)
            for k in range(first, steps)]


def test_a_long_replay_of_a_robot_whose_chunks_vary_in_h_is_scored_whole(model):
    """A resync replays the whole episode: a replay pays the Python path's cost after scoring, as
    before (charged at admission, a replay over burst / PYTHON_PATH_COST chunks, here 10, was
    never let in whole)."""
    engine = engine_for(model, robot_rate=100.0)  # burst: 200 messages, 10 at the Python path's cost
    engine.chunk_by_chunk = False
    answers = scores(engine.process(_varying_h_chunks(np.random.default_rng(9), 150, replay=True)))
    for _ in range(100):
        if not engine.has_work:
            break
        answers += scores(engine.process([]))
    assert [a["status"] for a in answers] == ["ok"] and answers[0]["step"] == 149  # a replay is answered at its last step


def test_a_robot_whose_chunks_took_the_python_path_pays_their_cost_when_admitted(model):
    """Charged only after scoring, a robot let in with tokens for 100 messages had every chunk of
    a turn admitted at one token each, tens of Python-path chunks, before its first charge."""
    from actprobe.sidecar.engine import PYTHON_PATH_COST

    engine = engine_for(model, robot_rate=100.0)  # burst: 200 messages
    engine.chunk_by_chunk = False
    rng = np.random.default_rng(8)
    engine.process(_varying_h_chunks(rng, 2))  # step 1 has a new H: the Python path
    answers = scores(engine.process(_varying_h_chunks(rng, 60, first=2)))
    for _ in range(30):
        answers += scores(engine.process([]))
    scored = [a for a in answers if a["status"] == "ok"]
    assert 0 < len(scored) <= 200 // PYTHON_PATH_COST  # what its bucket holds at that cost, not 180
