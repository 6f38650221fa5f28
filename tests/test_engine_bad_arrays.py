"""Arrays whose shape holds no data but names an extent numpy cannot take ([0, 2**63]) are bad
input like any other: answered ``bad_shape`` in every field that carries an array, on the
compiled and the Python path, and the robot's episode goes on. Before, numpy's reshape raised,
the message was answered ``internal`` (a sidecar bug) and each one wrote a traceback: one robot
within its rate slowed every other (a calm robot's p50 went from 1 ms to 200-300 ms) and wrote
30 MB of tracebacks in 15 s. A bug's traceback is now rate-limited too."""

from __future__ import annotations

import logging
import time

import msgpack
import numpy as np
import pytest

from actprobe.bench.synthetic import TASKS
from actprobe.clients import protocol as proto
from actprobe.clients.msgpack_numpy import DecodeError, decode_array, packb
from actprobe.sidecar.engine import CHUNK, END

from conftest import make_engine


def empty(shape: list[int]) -> dict:
    return {b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": shape}


HUGE_EMPTY = [[0, 2**63], [2**40, 2**40, 0], [0, 2**64 - 1], [2**41, 0]]


@pytest.mark.parametrize("shape", HUGE_EMPTY)
def test_an_empty_array_with_an_extent_past_the_limit_is_bad_shape(shape):
    with pytest.raises(DecodeError) as err:
        decode_array(empty(shape))
    assert err.value.code == "bad_shape"


def test_an_empty_array_within_the_limit_still_decodes():
    assert decode_array(empty([0, 7])).shape == (0, 7)


def key(episode: str, kind: str) -> str:
    return proto.episode_key("actprobe", "r", episode, kind)


def codes(puts: list) -> list:
    return [msgpack.unpackb(p, raw=False).get("error", {}).get("code") for _k, p, _t in puts]


@pytest.mark.parametrize("compiled", [True, False])
def test_every_array_field_with_a_huge_empty_shape_is_answered_bad_shape_and_the_episode_goes_on(model, compiled):
    engine = make_engine(model, compiled=compiled)
    rng = np.random.default_rng(0)
    step0 = proto.chunk_message(0, rng.normal(0, 0.1, (16, 7)).astype(np.float32), 4, 0, task=TASKS["task_0"])
    assert set(codes(engine.process([(CHUNK, key("e", "chunk"), packb(step0), time.perf_counter_ns())]))) == {None}
    hostile = [(CHUNK, "e", {"v": 1, "step": 1, "stride": 4, "t_ns": 1, "actions": empty([0, 2**63])}),
               (CHUNK, "e", {"v": 1, "step": 1, "stride": 4, "t_ns": 1, "actions": empty([2**40, 2**40, 0])}),
               (CHUNK, "other", {**step0, "meta": {"x": empty([0, 2**64 - 1])}}),
               (CHUNK, "other", {**step0, "task": None, "task_embedding": empty([0, 2**63])}),
               (END, "other", {"v": 1, "outcome": "success", "meta": {"x": empty([0, 2**63])}})]
    for kind, episode, msg in hostile:
        event = (kind, key(episode, "chunk" if kind == CHUNK else "end"), packb(msg), time.perf_counter_ns())
        assert codes(engine.process([event])) == ["bad_shape"], msg
    assert engine.stats.errors.get("internal", 0) == 0
    step1 = proto.chunk_message(1, rng.normal(0, 0.1, (16, 7)).astype(np.float32), 4, 1)
    (score,) = [p for k, p, _t in engine.process([(CHUNK, key("e", "chunk"), packb(step1), time.perf_counter_ns())])
                if str(k).endswith("/score")]
    assert msgpack.unpackb(score, raw=False)["status"] == "ok" and msgpack.unpackb(score, raw=False)["step"] == 1


def test_a_bug_that_input_triggers_writes_a_bounded_number_of_tracebacks(model, caplog, monkeypatch):
    """A flood of messages that each hit a bug: every one answered ``internal``, at most
    RateLimitedLog's 10 lines with a traceback per window, and the count of the rest said."""
    engine = make_engine(model)

    def bug(*_args):
        raise RuntimeError("a bug")

    monkeypatch.setattr(engine, "_take_chunk", bug)
    msg = proto.chunk_message(0, np.zeros((16, 7), np.float32), 4, 0, task=TASKS["task_0"])
    with caplog.at_level(logging.ERROR, logger="actprobe.sidecar"):
        answers = [codes(engine.process([(CHUNK, key(f"e{i}", "chunk"), packb(msg), 0)])) for i in range(500)]
    assert answers == [["internal"]] * 500
    tracebacks = [r for r in caplog.records if r.exc_info is not None]
    assert 1 <= len(tracebacks) <= 10, len(tracebacks)
