"""A resend is idempotent and a moved episode is not ended (issue 9): the engine's replicas
section (``Engine._resent``, ``Engine.release_shards``, ``owned_shards``), without Zenoh."""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest

from actprobe.bench.synthetic import TASKS, random_walk_episode
from actprobe.clients import protocol as proto
from actprobe.clients.msgpack_numpy import packb
from actprobe.sidecar.engine import CHUNK


from conftest import make_engine


def chunk(robot: str, step: int, actions: np.ndarray, t_ns: int) -> tuple:
    key = proto.episode_key("actprobe", robot, "e", "chunk")
    msg = proto.chunk_message(step, actions, 8, t_ns, task=TASKS["task_0"] if step == 0 else None)
    return CHUNK, key, packb(msg), time.perf_counter_ns()


def scores(puts: list) -> list[dict]:
    return [msgpack.unpackb(p, raw=False) for k, p, _t in puts if str(k).endswith("/score")]


CHUNKS = random_walk_episode(np.random.default_rng(5), 6, fail=True)


def test_a_resend_of_the_last_scored_step_is_answered_again_with_the_same_score(model):
    eng = make_engine(model)
    first = [scores(eng.process([chunk("r", k, c, 100 + k)]))[0] for k, c in enumerate(CHUNKS)]
    again = scores(eng.process([chunk("r", 5, CHUNKS[5], 105)]))
    assert len(again) == 1 and again[0]["status"] == "ok"
    assert {k: again[0][k] for k in ("step", "p", "p_max", "alert", "t_ns")} == \
           {k: first[5][k] for k in ("step", "p", "p_max", "alert", "t_ns")}
    assert eng.stats.chunks == 6 and eng.resends_answered == 1  # not scored twice


def test_after_a_resend_the_episode_goes_on_as_if_it_had_not_come(model):
    plain, resent = make_engine(model), make_engine(model)
    for k, c in enumerate(CHUNKS[:4]):
        plain.process([chunk("r", k, c, k)])
        resent.process([chunk("r", k, c, k)])
    resent.process([chunk("r", 3, CHUNKS[3], 3)])
    a = scores(plain.process([chunk("r", 4, CHUNKS[4], 4)]))[0]
    b = scores(resent.process([chunk("r", 4, CHUNKS[4], 4)]))[0]
    assert (a["p"], a["p_max"]) == (b["p"], b["p_max"])


def test_a_copy_of_a_chunk_in_the_same_batch_is_scored_once(model):
    eng = make_engine(model)
    eng.process([chunk("r", 0, CHUNKS[0], 0)])
    out = scores(eng.process([chunk("r", 1, CHUNKS[1], 1), chunk("r", 1, CHUNKS[1], 1)]))
    assert [m["step"] for m in out] == [1] and out[0]["status"] == "ok"


def test_other_actions_for_the_last_scored_step_are_bad_step_not_that_steps_score(model):
    """A resend was known by its step alone: a second sender on the same robot and episode name
    got the first one's score for a chunk it never had scored."""
    plain, eng = make_engine(model), make_engine(model)
    for k, c in enumerate(CHUNKS[:5]):
        plain.process([chunk("r", k, c, k)])
        eng.process([chunk("r", k, c, k)])
    other = scores(eng.process([chunk("r", 4, CHUNKS[4] + 0.5, 99)]))
    assert len(other) == 1 and other[0]["status"] == "error" and other[0]["error"]["code"] == "bad_step"
    assert "other actions" in other[0]["error"]["message"] and "expected_step" not in other[0]
    assert eng.resends_answered == 0
    a, b = (scores(e.process([chunk("r", 5, CHUNKS[5], 5)]))[0] for e in (plain, eng))
    assert (a["p"], a["p_max"]) == (b["p"], b["p_max"])  # the episode as if it had not come


def test_other_actions_for_a_step_scored_earlier_in_the_same_batch_are_bad_step(model):
    """[step 1, step 1 with other actions] in one batch: the second was ignored as a copy, so its
    sender learned nothing until its resend came in a later batch."""
    eng = make_engine(model)
    eng.process([chunk("r", 0, CHUNKS[0], 0)])
    out = scores(eng.process([chunk("r", 1, CHUNKS[1], 1), chunk("r", 1, CHUNKS[1] + 0.5, 7)]))
    assert [(m["step"], m["status"], m.get("error", {}).get("code")) for m in out] == [(1, "ok", None), (1, "error", "bad_step")]


@pytest.mark.parametrize("chunk_by_chunk", [True, False], ids=["chunk-by-chunk", "batched"])
def test_other_actions_for_a_step_queued_in_the_same_batch_are_bad_step_on_both_paths(model, chunk_by_chunk):
    """[step 1, step 1 with other actions] with the batch scored in rounds (a log or the fleet
    page): the second was ignored as a copy of the queued original, so its sender heard nothing
    until its resend, one retry interval later. An exact copy is still ignored."""
    for other, expected in ((CHUNKS[1] + 0.5, [(1, "ok", None), (1, "error", "bad_step")]), (CHUNKS[1], [(1, "ok", None)])):
        eng = make_engine(model)
        eng.chunk_by_chunk = chunk_by_chunk
        eng.process([chunk("r", 0, CHUNKS[0], 0)])
        out = scores(eng.process([chunk("r", 1, CHUNKS[1], 1), chunk("r", 1, other, 7)]))
        # in rounds an error is answered as the chunk is taken, before the round's scores
        assert sorted(((m["step"], m["status"], m.get("error", {}).get("code")) for m in out), key=str) == sorted(expected, key=str)
        assert eng.stats.chunks == 2


def test_a_resend_in_another_float_dtype_with_the_same_values_is_still_a_resend(model):
    eng = make_engine(model)
    for k, c in enumerate(CHUNKS[:3]):
        eng.process([chunk("r", k, c.astype(np.float32), k)])
    again = scores(eng.process([chunk("r", 2, CHUNKS[2].astype(np.float32).astype(np.float64), 2)]))
    assert again[0]["status"] == "ok" and eng.resends_answered == 1


def test_a_resend_of_an_earlier_step_says_where_the_episode_is(model):
    eng = make_engine(model)
    for k, c in enumerate(CHUNKS[:4]):
        eng.process([chunk("r", k, c, k)])
    (err,) = scores(eng.process([chunk("r", 1, CHUNKS[1], 1)]))
    assert err["status"] == "error" and err["error"]["code"] == "bad_step" and err["expected_step"] == 4


@pytest.mark.parametrize("chunk_by_chunk", [True, False], ids=["chunk-by-chunk", "batched"])
def test_a_copy_of_an_earlier_step_taken_in_the_same_batch_is_ignored_on_both_paths(model, chunk_by_chunk):
    """[1, 2, copy of 1], and [1, another robot gone, copy of 1] (a flush between them): each step
    is answered once, as a copy of the last step taken in the batch is."""
    from actprobe.sidecar.engine import ROBOT_GONE

    cases = [(chunk("r", 2, CHUNKS[2], 2), [(1, "ok"), (2, "ok")]),
             ((ROBOT_GONE, "someone-else", None, 0), [(1, "ok")])]
    for between, expected in cases:
        eng = make_engine(model)
        eng.chunk_by_chunk = chunk_by_chunk
        eng.process([chunk("r", 0, CHUNKS[0], 0)])
        out = scores(eng.process([chunk("r", 1, CHUNKS[1], 1), between, chunk("r", 1, CHUNKS[1], 1)]))
        assert [(m["step"], m["status"]) for m in out] == expected


@pytest.mark.parametrize("chunk_by_chunk", [True, False], ids=["chunk-by-chunk", "batched"])
def test_a_resend_of_an_earlier_batchs_step_is_bad_step_even_beside_the_episodes_next_chunk(model, chunk_by_chunk):
    """A copy of step 1 (taken two batches ago) beside step 3 in one batch: step 3 is scored and
    the copy is told where the episode is, as alone (before, the batched path ignored it as queued,
    so the client learned nothing until it resent again)."""
    eng = make_engine(model)
    eng.chunk_by_chunk = chunk_by_chunk
    for k in range(3):
        eng.process([chunk("r", k, CHUNKS[k], k)])
    out = scores(eng.process([chunk("r", 3, CHUNKS[3], 3), chunk("r", 1, CHUNKS[1], 1)]))
    got = sorted((m["step"], m["status"], m.get("expected_step")) for m in out)
    assert got == [(1, "error", 4), (3, "ok", None)]


@pytest.mark.parametrize("chunk_by_chunk", [True, False], ids=["chunk-by-chunk", "batched"])
def test_a_resend_of_the_last_scored_step_behind_its_successor_is_bad_step_on_both_paths(model, chunk_by_chunk):
    """[2, copy of 1], step 1 scored in an earlier batch: step 2 was taken first, so the copy is of
    an earlier step on both paths (before, the batched path, not having scored step 2 yet,
    answered step 1 again, and the one-chunk path bad_step)."""
    eng = make_engine(model)
    eng.chunk_by_chunk = chunk_by_chunk
    for k in range(2):
        eng.process([chunk("r", k, CHUNKS[k], k)])
    out = scores(eng.process([chunk("r", 2, CHUNKS[2], 2), chunk("r", 1, CHUNKS[1], 1)]))
    assert sorted((m["step"], m["status"], m.get("expected_step")) for m in out) == [(1, "error", 3), (2, "ok", None)]


# ---- a resend of step 0 (fault-injection runs: a SIGSTOPped sidecar, a killed --workers worker) ----

def test_a_resend_of_step_0_after_it_was_scored_is_answered_again_not_a_restart(model, tmp_path):
    """Taken for a restart, the copy closed the episode ("restart") and opened it anew: the logs
    held one episode as two (three with a second resend), and an alert at step 0 fired again."""
    from actprobe.logs.episodes import read_episodes

    eng = make_engine(model, log_dir=str(tmp_path))
    (first,) = scores(eng.process([chunk("r", 0, CHUNKS[0], 100)]))
    (again,) = scores(eng.process([chunk("r", 0, CHUNKS[0], 100)]))
    assert again["status"] == "ok" and {k: again[k] for k in ("step", "p", "p_max", "t_ns")} == \
           {k: first[k] for k in ("step", "p", "p_max", "t_ns")}
    for k in range(1, 6):
        eng.process([chunk("r", k, CHUNKS[k], 100 + k)])
    assert eng.stats.episodes_opened == 1 and eng.resends_answered == 1
    assert "restart" not in eng.stats.episodes_closed
    eng.close()
    (episode,) = read_episodes(tmp_path).episodes
    assert len(episode.chunks) == 6


@pytest.mark.parametrize("chunk_by_chunk", [True, False], ids=["chunk-by-chunk", "batched"])
def test_a_copy_of_step_0_in_the_same_batch_is_scored_once(model, chunk_by_chunk):
    eng = make_engine(model)
    eng.chunk_by_chunk = chunk_by_chunk
    out = scores(eng.process([chunk("r", 0, CHUNKS[0], 100), chunk("r", 0, CHUNKS[0], 100)]))
    assert [(m["step"], m["status"]) for m in out] == [(0, "ok")]
    assert eng.stats.episodes_opened == 1


def test_a_resend_of_step_0_after_later_steps_says_where_the_episode_is(model):
    plain, eng = make_engine(model), make_engine(model)
    for k in range(3):
        plain.process([chunk("r", k, CHUNKS[k], 100 + k)])
        eng.process([chunk("r", k, CHUNKS[k], 100 + k)])
    (err,) = scores(eng.process([chunk("r", 0, CHUNKS[0], 100)]))
    assert err["status"] == "error" and err["error"]["code"] == "bad_step" and err["expected_step"] == 3
    a, b = (scores(e.process([chunk("r", 3, CHUNKS[3], 103)]))[0] for e in (plain, eng))
    assert (a["p"], a["p_max"]) == (b["p"], b["p_max"])  # the episode as if it had not come
    assert eng.stats.episodes_opened == 1


@pytest.mark.parametrize("scored", [1, 3], ids=["step 0 last scored", "past step 0"])
def test_a_step_0_with_the_same_t_ns_but_other_actions_restarts_the_episode(model, scored):
    """A sender whose t_ns is not a clock (a constant, or counted per episode) restarts with the
    same t_ns: other actions tell its restart from a resend, as the log readers tell them apart."""
    eng = make_engine(model)
    for k in range(scored):
        eng.process([chunk("r", k, CHUNKS[k], 100 + k)])
    (m,) = scores(eng.process([chunk("r", 0, CHUNKS[0] + 0.5, 100)]))
    assert (m["step"], m["status"]) == (0, "ok")
    assert eng.stats.episodes_opened == 2 and eng.stats.episodes_closed["restart"] == 1


def test_a_step_0_with_a_new_t_ns_still_restarts_the_episode(model):
    eng = make_engine(model)
    for k in range(3):
        eng.process([chunk("r", k, CHUNKS[k], 100 + k)])
    (m,) = scores(eng.process([chunk("r", 0, CHUNKS[0], 200)]))
    assert (m["step"], m["status"]) == (0, "ok")
    assert eng.stats.episodes_opened == 2 and eng.stats.episodes_closed["restart"] == 1


def test_released_shards_drop_their_episodes_with_a_moved_record_not_an_end(model, tmp_path):
    from actprobe.logs.reader import iter_records
    from actprobe.logs.schema import TOPIC_EPISODE

    eng = make_engine(model, log_dir=str(tmp_path))
    robots = ["r-a", "r-b"]
    for robot in robots:
        eng.process([chunk(robot, 0, CHUNKS[0], 0)])
    gone = proto.shard("r-a")
    assert proto.shard("r-b") != gone
    assert eng.release_shards([gone]) == 1
    assert eng.table.get("r-a", "e") is None and eng.table.get("r-b", "e") is not None
    eng.close()
    ends = [r.data for f in tmp_path.glob("*.mcap") for r in iter_records(f) if r.topic == TOPIC_EPISODE]
    ended = [(e["robot"], e["outcome"], e["reason"]) for e in ends if e["event"] == "end"]
    assert ended == [("r-a", "unknown", "moved")]  # r-b goes on; r-a is not over, it moved


def test_the_status_lists_the_owned_shards(model):
    eng = make_engine(model)
    assert eng.status_document()["shards"] == [f"{i:02x}" for i in range(256)]
    eng.shards = ["0a", "ff"]
    assert eng.status_document()["shards"] == ["0a", "ff"]
    assert make_engine(model, shards=["10", "01"]).status_document()["shards"] == ["01", "10"]
