"""The serving engine without any transport: events in, puts out.

These tests drive ``actprobe.sidecar.engine.Engine`` with plain msgpack bytes, the way the Zenoh
adapter does, and read its replies: what the engine decides does not depend on Zenoh.
"""

from __future__ import annotations

import time
from collections import Counter

import msgpack
import numpy as np
import pytest

from actprobe.clients import protocol as proto
from actprobe.clients.msgpack_numpy import packb
from actprobe.models.features import episode_features
from actprobe.logs.schema import END_LIVELINESS
from actprobe.sidecar.engine import CHUNK, END
from actprobe.bench.synthetic import TASKS, random_walk_episode


from conftest import make_engine


def chunk_event(robot: str, episode: str, step: int, actions: np.ndarray, stride: int, task: str | None = None) -> tuple:
    key = proto.episode_key("actprobe", robot, episode, "chunk")
    return CHUNK, key, packb(proto.chunk_message(step, actions, stride, step, task=task)), time.perf_counter_ns()


def replies(puts: list) -> list[tuple[str, dict]]:
    return [(str(key), msgpack.unpackb(payload, raw=False)) for key, payload, _t in puts]


def offline_scores(model, chunks: list[np.ndarray], stride: int, task: str) -> np.ndarray:
    _path, probe, embedder = model
    feats = episode_features([c.astype(np.float32).astype(np.float64) for c in chunks], stride, probe.features)
    return probe.score([feats], embedder.embed(task)[None])[0]


def test_a_round_of_episodes_with_different_chunk_shapes_scores_as_offline(model):
    """Chunks of different H and D in one round take the grouped, zero-padded feature path; each
    episode's streamed p equals the offline forward pass over its own chunks."""
    rng = np.random.default_rng(5)
    shapes = [(16, 7), (10, 7), (16, 4), (8, 2), (16, 7)]
    strides = [8, 5, 8, 3, 4]
    steps = 6
    episodes = []
    for i, ((h, d), s) in enumerate(zip(shapes, strides)):
        chunks = [rng.normal(0, 0.3, (h, d)).astype(np.float32) for _ in range(steps)]
        episodes.append((f"r{i}", TASKS[f"task_{i % 3}"], s, chunks))
    engine = make_engine(model)
    engine.chunk_by_chunk = False  # a batch is one round (served, the one-chunk path takes steady chunks alone)
    scores: dict[str, list[float]] = {robot: [] for robot, *_ in episodes}
    for k in range(steps):  # every step of every episode in one batch: one round of mixed shapes
        batch = [chunk_event(robot, "e", k, chunks[k], s, task) for robot, task, s, chunks in episodes]
        for key, msg in replies(engine.process(batch)):
            if key.endswith("/score"):
                assert msg["status"] == "ok", msg
                scores[msg["robot"]].append(msg["p"])
    assert engine.stats.batches == steps  # one round per step: the shapes never split a round
    for robot, task, s, chunks in episodes:
        np.testing.assert_allclose(scores[robot], offline_scores(model, chunks, s, task), atol=1e-5, rtol=0,
                                   err_msg=robot)


def test_a_dimension_change_is_refused_with_dim_changed_and_the_episode_goes_on(model):
    engine = make_engine(model)
    chunks = random_walk_episode(np.random.default_rng(1), 3)
    engine.process([chunk_event("r", "e", 0, chunks[0], 8, TASKS["task_0"])])
    (key, msg), = replies(engine.process([chunk_event("r", "e", 1, chunks[1][:, :5], 8)]))
    assert msg["status"] == "error" and msg["error"]["code"] == "dim_changed" and msg["step"] == 1
    (key, msg), = replies(engine.process([chunk_event("r", "e", 1, chunks[1], 8)]))
    assert msg["status"] == "ok" and msg["step"] == 1


def test_a_chunk_for_an_unknown_episode_is_answered_resync_from_step_zero(model):
    engine = make_engine(model)
    chunk = random_walk_episode(np.random.default_rng(2), 2)[1]
    (key, msg), = replies(engine.process([chunk_event("r", "e", 1, chunk, 8)]))
    assert key.endswith("/r/e/score") and msg["status"] == "resync" and msg["expected_step"] == 0


def test_scores_carry_the_chunk_receive_time_and_other_puts_do_not(model):
    """The adapter measures processing latency from the receive time the engine hands back with
    each score, and only with scores."""
    engine = make_engine(model, alpha=0.02)  # the highest tau: no alert at step 0
    chunks = random_walk_episode(np.random.default_rng(3), 2)
    event = chunk_event("r", "e", 0, chunks[0], 8, TASKS["task_0"])
    (key, _payload, t_recv), = engine.process([event])
    assert t_recv == event[3]
    bad = (CHUNK, event[1], b"\xc1", time.perf_counter_ns())  # 0xc1 is never valid msgpack
    (key, payload, t_recv), = engine.process([bad])
    assert t_recv is None and msgpack.unpackb(payload)["error"]["code"] == "not_msgpack"


def test_an_end_closes_the_episode_and_frees_its_slot(model):
    engine = make_engine(model)
    chunks = random_walk_episode(np.random.default_rng(4), 2)
    engine.process([chunk_event("r", "e", 0, chunks[0], 8, TASKS["task_0"])])
    assert len(engine.table) == 1
    end_key = proto.episode_key("actprobe", "r", "e", "end")
    assert engine.process([(END, end_key, packb(proto.end_message("success")), 0)]) == []
    assert len(engine.table) == 0 and engine.stats.episodes_closed["end"] == 1


def test_a_history_replay_that_crosses_tau_puts_and_logs_no_second_alert(model, tmp_path):
    """After a restart the client replays steps whose scores it already has (replay: true, no
    want_score): the alert among them went out, and into a log, when those steps were scored."""
    from actprobe.logs.reader import iter_records
    from actprobe.logs.schema import TOPIC_ALERT

    chunks = random_walk_episode(np.random.default_rng(7), 12, fail=True)
    first = make_engine(model, alpha=0.95)  # the lowest tau: the failing episode alerts
    alert_steps = []
    for k, c in enumerate(chunks):
        for key, msg in replies(first.process([chunk_event("r", "e", k, c, 8, TASKS["task_0"])])):
            if key.endswith("/alert"):
                alert_steps.append(msg["step"])
    assert len(alert_steps) == 1 and alert_steps[0] < len(chunks) - 1

    second = make_engine(model, alpha=0.95, log_dir=str(tmp_path))
    key = proto.episode_key("actprobe", "r", "e", "chunk")
    last = len(chunks) - 1
    events = [(CHUNK, key, packb(proto.chunk_message(k, c, 8, k, task=TASKS["task_0"], replay=True,
                                                     want_score=k == last)), 0) for k, c in enumerate(chunks)]
    puts = replies(second.process(events))
    assert [(k.rsplit("/", 1)[1], m["step"]) for k, m in puts] == [("score", last)]
    assert second.stats.alerts == 0
    second.close()
    logged = [r for f in tmp_path.glob("*.mcap") for r in iter_records(f) if r.topic == TOPIC_ALERT]
    assert logged == []


@pytest.mark.parametrize("alerted", [False, True], ids=["no alert yet", "alert had"])
def test_a_replay_wanting_the_score_of_the_alerting_step_alerts_unless_the_client_has_had_the_alert(model, tmp_path, alerted):
    """The client replays its pending step to a new owner with want_score. If the replica that
    scored it first had alerted and the client got that alert (only the score was lost), a second
    alert went out and into the new owner's log: the replay now says so ("alerted")."""
    from actprobe.logs.reader import iter_records
    from actprobe.logs.schema import TOPIC_ALERT

    chunks = random_walk_episode(np.random.default_rng(7), 12, fail=True)
    first = make_engine(model, alpha=0.95)  # the lowest tau: the failing episode alerts
    alert_step = next(msg["step"] for k, c in enumerate(chunks)
                      for key, msg in replies(first.process([chunk_event("r", "e", k, c, 8, TASKS["task_0"])]))
                      if key.endswith("/alert"))
    new_owner = make_engine(model, alpha=0.95, log_dir=str(tmp_path))
    key = proto.episode_key("actprobe", "r", "e", "chunk")
    events = [(CHUNK, key, packb(proto.chunk_message(k, c, 8, k, task=TASKS["task_0"], replay=True,
                                                     want_score=k == alert_step, alerted=alerted)), 0)
              for k, c in enumerate(chunks[: alert_step + 1])]
    puts = replies(new_owner.process(events))
    (score,) = [m for k, m in puts if k.endswith("/score")]
    assert score["step"] == alert_step and score["alert"] is True  # the score says so either way
    assert [m["step"] for k, m in puts if k.endswith("/alert")] == ([] if alerted else [alert_step])
    new_owner.close()
    logged = [r for f in tmp_path.glob("*.mcap") for r in iter_records(f) if r.topic == TOPIC_ALERT]
    assert len(logged) == (0 if alerted else 1)


def test_a_long_chunk_policy_costs_only_its_own_episodes_memory(model):
    """An ACT-like robot (100 x 14 chunks) beside a fleet of 16 x 7 episodes: the fleet's block of
    previous chunks keeps its shape, and the long chunks' block goes when their episode ends."""
    engine = make_engine(model)
    rng = np.random.default_rng(8)
    fleet = [f"r{i}" for i in range(20)]
    for k in range(3):
        engine.process([chunk_event(r, "e", k, rng.normal(0, 0.3, (16, 7)).astype(np.float32), 8, TASKS["task_0"])
                        for r in fleet])
    fleet_block = engine.table.prev.blocks[0].nbytes
    act = [rng.normal(0, 0.3, (100, 14)).astype(np.float32) for _ in range(4)]
    scores = []
    for k, c in enumerate(act):
        for key, msg in replies(engine.process([chunk_event("act", "e", k, c, 1, TASKS["task_1"])])):
            if key.endswith("/score"):
                assert msg["status"] == "ok", msg
                scores.append(msg["p"])
    assert engine.table.prev.shapes == [(16, 7), (100, 14)]
    assert engine.table.prev.blocks[0].nbytes == fleet_block
    np.testing.assert_allclose(scores, offline_scores(model, act, 1, TASKS["task_1"]), atol=1e-5, rtol=0)
    end_key = proto.episode_key("actprobe", "act", "e", "end")
    engine.process([(END, end_key, packb(proto.end_message("success")), 0)])
    engine.sweep(time.monotonic())
    assert engine.table.prev.blocks[1].nbytes == 0 and engine.table.prev.blocks[0].nbytes == fleet_block


def test_an_episode_whose_chunk_length_changes_scores_as_offline(model):
    rng = np.random.default_rng(9)
    chunks = [rng.normal(0, 0.3, (h, 7)).astype(np.float32) for h in (16, 10, 10, 16, 12)]
    others = [rng.normal(0, 0.3, (16, 7)).astype(np.float32) for _ in chunks]
    engine = make_engine(model)
    got = []
    for k, (c, o) in enumerate(zip(chunks, others)):  # in a round with a steady episode
        batch = [chunk_event("var", "e", k, c, 4, TASKS["task_2"]), chunk_event("steady", "e", k, o, 4, TASKS["task_2"])]
        got += [m["p"] for key, m in replies(engine.process(batch)) if key.endswith("/score") and m["robot"] == "var"]
    np.testing.assert_allclose(got, offline_scores(model, chunks, 4, TASKS["task_2"]), atol=1e-5, rtol=0)


def test_an_episode_of_a_task_with_its_own_tau_is_answered_and_alerted_with_it(model):
    """k-shot calibration (``calibrate --per-task``): the task's tau, the model's for other tasks."""
    import dataclasses

    path, tiny, embedder = model
    own = {k: 0.0 for k in tiny.tau}  # every score crosses it: the first step alerts
    probe = dataclasses.replace(tiny, tau_per_task={TASKS["task_1"]: own})
    engine = make_engine((path, probe, embedder))
    chunks = random_walk_episode(np.random.default_rng(3), 2)
    out = replies(engine.process([chunk_event("r1", "e", 0, chunks[0], 8, TASKS["task_1"]),
                                  chunk_event("r0", "e", 0, chunks[0], 8, TASKS["task_0"])]))
    scores = {msg["robot"]: msg for key, msg in out if key.endswith("/score")}
    alerts = [msg["robot"] for key, msg in out if key.endswith("/alert")]
    assert scores["r1"]["tau"] == 0.0 and scores["r1"]["alert"] and alerts == ["r1"]
    assert scores["r0"]["tau"] == engine.tau == tiny.threshold(engine.config.alpha) and not scores["r0"]["alert"]


def test_a_model_whose_task_tau_lacks_the_served_alpha_is_refused_at_start(model):
    import dataclasses

    from actprobe.sidecar.engine import SidecarError

    path, tiny, embedder = model
    probe = dataclasses.replace(tiny, tau_per_task={TASKS["task_1"]: {"0.5000": 0.3}})
    with pytest.raises(SidecarError, match="alpha 0.15 was not calibrated for task"):
        make_engine((path, probe, embedder))


def test_a_stride_beyond_int64_is_refused_with_bad_field_and_other_robots_are_scored(model):
    """Found in review: a stride of 2**63 passed the parser and failed the whole round."""
    engine = make_engine(model)
    chunks = random_walk_episode(np.random.default_rng(4), 2)
    engine.process([chunk_event("a", "e", 0, chunks[0], 8, TASKS["task_0"]),
                    chunk_event("b", "e", 0, chunks[0], 8, TASKS["task_0"])])
    out = replies(engine.process([chunk_event("a", "e", 1, chunks[1], 2**63), chunk_event("b", "e", 1, chunks[1], 8)]))
    by_robot = {msg["robot"]: msg for key, msg in out if key.endswith("/score")}
    assert by_robot["a"]["status"] == "error" and by_robot["a"]["error"]["code"] == "bad_field"
    assert by_robot["b"]["status"] == "ok"


@pytest.mark.parametrize("compiled", [False, True], ids=["python", "compiled"])
@pytest.mark.parametrize("dtype", [np.float32, np.float16])
def test_a_new_episode_on_a_slot_freed_by_another_chunk_shape_scores_beside_others(model, compiled, dtype):
    """A slot keeps no row of the block its last episode used: 17 episodes of (1, 3) chunks put
    slot 0's previous chunk in row 16 of that block; once it closes, a new (16, 7) episode on slot
    0 shares a round with a (16, 7) episode whose block has 16 rows. Both are scored (before, the
    round read row 16 of the 16-row block and both chunks were answered ``internal``)."""
    engine = make_engine(model, compiled=compiled)
    engine.chunk_by_chunk = False
    task = TASKS["task_0"]
    small = np.zeros((1, 3), dtype)
    engine.process([chunk_event(f"a{i}", "e", 0, small, 1, task) for i in range(17)])
    x = random_walk_episode(np.random.default_rng(3), 2, 16, 7)
    engine.process([chunk_event("x", "e", 0, x[0].astype(dtype), 8, task)])
    engine.process([(END, proto.episode_key("actprobe", "a0", "e", "end"), packb(proto.end_message("success")), None)])
    y = random_walk_episode(np.random.default_rng(4), 1, 16, 7)
    out = replies(engine.process([chunk_event("x", "e", 1, x[1].astype(dtype), 8),
                                  chunk_event("y", "e", 0, y[0].astype(dtype), 8, task)]))
    scored = {msg["robot"]: msg for key, msg in out if key.endswith("/score")}
    assert scored["x"]["status"] == "ok" and scored["y"]["status"] == "ok", scored
    assert engine.table.info[("y", "e")].slot == 0  # the freed slot was reused
    got = [scored["x"]["p"], scored["y"]["p"]]
    want = [offline_scores(model, [c.astype(dtype) for c in x], 8, task)[1],
            offline_scores(model, [y[0].astype(dtype)], 8, task)[0]]
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("compiled", [False, True], ids=["python", "compiled"])
@pytest.mark.parametrize("logged", [False, True], ids=["no-log", "log"])
def test_a_t_ns_beyond_int64_is_bad_field_on_every_path_and_the_other_robots_chunk_is_scored_once(
        model, tmp_path, compiled, logged):
    """t_ns is an int64 (the log stores it as one): the fast decoders decline a larger one, so the
    general path answers bad_field, as at step 0. Before, they took it, and with a log the round
    failed writing it: both robots' chunks were answered ``internal``."""
    engine = make_engine(model, compiled=compiled, log_dir=str(tmp_path) if logged else None)
    x = random_walk_episode(np.random.default_rng(6), 2, 16, 7)
    task = TASKS["task_0"]
    engine.process([chunk_event(r, "e", 0, x[0], 8, task) for r in ("good", "bad")])
    bad = proto.chunk_message(1, x[1], 8, 2**63)
    out = replies(engine.process([chunk_event("good", "e", 1, x[1], 8),
                                  (CHUNK, proto.episode_key("actprobe", "bad", "e", "chunk"), packb(bad), 0)]))
    engine.close()
    got = sorted((msg["robot"], msg["status"], (msg.get("error") or {}).get("code")) for key, msg in out
                 if key.endswith("/score"))
    assert got == [("bad", "error", "bad_field"), ("good", "ok", None)]


@pytest.mark.parametrize("key", ["end", "a/end"])
def test_an_end_on_a_key_too_short_for_an_episode_is_bad_key_not_internal(model, key):
    """The engine takes events from any transport: a key with no robot and episode segments is
    refused as a chunk on such a key is (bad_key), not answered as a sidecar bug."""
    engine = make_engine(model)
    (reply,) = replies(engine.process([(END, key, packb(proto.end_message("success")), None)]))
    assert reply[1]["error"]["code"] == "bad_key"
    assert engine.stats.errors["internal"] == 0


def test_a_mass_disconnect_is_closed_a_bounded_number_of_episodes_a_batch(model, tmp_path, monkeypatch):
    """50 robots' tokens gone together (a router restart) closed 50,000 episodes, each with a
    log record, in one turn: every robot waited 1.4-1.7 s. Closes now go CLOSES_PER_BATCH a batch."""
    from actprobe.logs.episodes import read_episodes
    from actprobe.sidecar import engine as engine_module
    from actprobe.sidecar.engine import ROBOT_GONE

    monkeypatch.setattr(engine_module, "CLOSES_PER_BATCH", 4)
    engine = make_engine(model, log_dir=str(tmp_path))
    chunks = random_walk_episode(np.random.default_rng(9), 2)
    for r in range(3):
        for e in range(3):
            engine.process([chunk_event(f"r{r}", f"e{e}", 0, chunks[0], 8, TASKS["task_0"])])
    engine.process([(ROBOT_GONE, f"r{r}", None, 0) for r in range(3)])
    assert len(engine.table) == 5 and engine.has_work
    batches = 1
    while engine.has_work:
        engine.process([])
        batches += 1
    assert len(engine.table) == 0 and batches == 3 and engine.stats.episodes_closed[END_LIVELINESS] == 9
    engine.close()
    assert {e.outcome for e in read_episodes(tmp_path).episodes} == {"aborted"}


def test_a_chunk_for_a_gone_robots_episode_not_yet_closed_is_answered_as_after_the_close(model, monkeypatch):
    from actprobe.sidecar import engine as engine_module
    from actprobe.sidecar.engine import ROBOT_GONE

    monkeypatch.setattr(engine_module, "CLOSES_PER_BATCH", 1)
    engine = make_engine(model)
    chunks = random_walk_episode(np.random.default_rng(9), 2)
    for e in range(3):
        engine.process([chunk_event("r", f"e{e}", 0, chunks[0], 8, TASKS["task_0"])])
    engine.process([(ROBOT_GONE, "r", None, 0)])
    assert len(engine.table) == 2  # e0 closed, e1 and e2 still to close
    (key, msg), = replies(engine.process([chunk_event("r", "e2", 1, chunks[1], 8)]))
    assert key.endswith("/r/e2/score") and msg["status"] == "resync"  # closed first, as if at once
    assert engine.table.get("r", "e2") is None and engine.stats.episodes_closed[END_LIVELINESS] == 3


def test_an_end_for_a_gone_robots_episode_not_yet_closed_closes_it_with_its_outcome(model, tmp_path, monkeypatch):
    """Its end had closed it as aborted (liveliness) first and then been an end of an episode
    not held, which is logged at a bounded rate: 73 of 100 real outcomes were lost."""
    from actprobe.logs.episodes import read_episodes
    from actprobe.sidecar import engine as engine_module
    from actprobe.sidecar.engine import ROBOT_GONE

    monkeypatch.setattr(engine_module, "CLOSES_PER_BATCH", 1)
    engine = make_engine(model, log_dir=str(tmp_path))
    chunks = random_walk_episode(np.random.default_rng(9), 2)
    for e in range(30):
        engine.process([chunk_event("r", f"e{e}", 0, chunks[0], 8, TASKS["task_0"])])
    end = lambda e: (END, proto.episode_key("actprobe", "r", f"e{e}", "end"), packb(proto.end_message("success")), 0)
    engine.process([(ROBOT_GONE, "r", None, 0)] + [end(e) for e in range(1, 30)])
    while engine.has_work:
        engine.process([])
    engine.close()
    outcomes = Counter(e.outcome for e in read_episodes(tmp_path).episodes)
    assert outcomes == {"aborted": 1, "success": 29}


def test_a_chunk_over_the_size_limit_is_refused_with_its_step_and_t_ns(model):
    """The refusal must name the chunk it refuses: without its step the client matches it to no
    chunk, drops it, and resends the chunk for a second before a refusal it can match comes
    (the common chunk's fast decoder had left them out)."""
    engine = make_engine(model, max_horizon=16)
    rng = np.random.default_rng(0)
    engine.process([chunk_event("r", "e", 0, rng.normal(0, 0.3, (16, 7)).astype(np.float32), 8, TASKS["task_0"])])
    ((key, msg),) = replies(engine.process([chunk_event("r", "e", 1, rng.normal(0, 0.3, (17, 7)).astype(np.float32), 8)]))
    assert msg["error"]["code"] == "bad_shape"
    assert (msg["step"], msg["t_ns"]) == (1, 1)
