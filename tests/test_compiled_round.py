"""The compiled round (``sidecar/_round.c``) against the Python path, which defines it.

Two engines, one with ``compiled=True`` and one with ``compiled=False``, take the same events; every
reply and every column of their episode tables must agree (p to float32 precision). The streams
mix what the compiled path takes (one shape, step-0 starts and restarts, alerts, float32 and
float64 chunks) with what it hands back to the Python path (mixed shapes in a round, a horizon
change, float16 chunks).
"""

from __future__ import annotations

import dataclasses
import time

import msgpack
import numpy as np
import pytest

from actprobe.bench.synthetic import TASKS, random_walk_episode
from actprobe.clients import protocol as proto
from actprobe.clients.msgpack_numpy import packb
from actprobe.models.features import FeatureConfig
from actprobe.sidecar import compiled_round
from actprobe.sidecar.config import ServeConfig
from actprobe.sidecar.engine import CHUNK, END, Engine

TABLE_COLUMNS = ("step", "dim", "p_max", "p_last", "alerted", "first_alert", "chunks", "emb_idx")


def test_the_compiled_round_is_built_by_the_install():
    """``make install`` (pip on a machine with a C compiler) builds it; the sidecar then uses it."""
    assert compiled_round.available(), "actprobe.sidecar._round was not built: is a C compiler installed?"


def _engines(model, probe=None, **overrides):
    path, tiny, embedder = model
    probe = probe or tiny
    make = lambda compiled: Engine(ServeConfig(model=path, listen=[], compiled=compiled, **overrides), probe,
                                   embedder, "eq")
    fast, ref = make(True), make(False)
    assert fast._compiled is not None and ref._compiled is None
    return fast, ref


def _chunk(robot, episode, step, actions, stride, task=None, timeout=None):
    key = proto.episode_key("actprobe", robot, episode, "chunk")
    msg = proto.chunk_message(step, actions, stride, 1000 + step, task=task, timeout=timeout)
    return CHUNK, key, packb(msg), time.perf_counter_ns()


def _end(robot, episode, outcome="success"):
    return END, proto.episode_key("actprobe", robot, episode, "end"), packb(proto.end_message(outcome)), 0


def _fleet_batches(rng, robots=12, steps=30, dtypes=(np.float32,), shapes=((16, 7),), restart_at=None, timeout=None):
    """Batches of a small fleet: each robot runs episodes of its own shape and dtype; some end,
    one restarts mid-episode (step 0 again on the same key); every batch holds every robot's next
    chunk, so the rounds have many episodes."""
    episodes = []
    for r in range(robots):
        h, d = shapes[r % len(shapes)]
        fail = bool(r % 3 == 0)
        chunks = random_walk_episode(rng, steps, h, d, stride=1 + r % 8, fail=fail, dtype=dtypes[r % len(dtypes)])
        episodes.append((f"robot-{r}", chunks, 1 + r % 8, TASKS[f"task_{r % 3}"]))
    batches = []
    for k in range(steps):
        batch = []
        for robot, chunks, stride, task in episodes:
            step = k if restart_at is None or k < restart_at or robot != "robot-1" else k - restart_at
            batch.append(_chunk(robot, "ep", step, chunks[k], stride, task if step == 0 else None, timeout))
        batches.append(batch)
    batches.append([_end(robot, "ep", "failure" if i % 3 == 0 else "success") for i, (robot, *_) in enumerate(episodes)])
    return batches


def _run_both(fast, ref, batches):
    for batch in batches:
        a, b = fast.process(batch), ref.process(batch)
        assert len(a) == len(b)
        for (ka, pa, ta), (kb, pb, tb) in zip(a, b):
            ma, mb = msgpack.unpackb(pa, raw=False), msgpack.unpackb(pb, raw=False)
            assert str(ka) == str(kb) and ta == tb
            assert set(ma) == set(mb)
            for field in ma:
                if field in ("p", "p_max"):
                    assert ma[field] == pytest.approx(mb[field], abs=2e-6), (ka, ma, mb)
                else:
                    assert ma[field] == mb[field], (ka, field, ma, mb)
    return fast, ref


def _assert_same_tables(fast, ref):
    ta, tb = fast.table, ref.table
    assert set(ta.info) == set(tb.info)
    for name in TABLE_COLUMNS:
        if name in ("p_max", "p_last"):
            np.testing.assert_allclose(getattr(ta, name), getattr(tb, name), atol=2e-6, rtol=0, err_msg=name)
        else:
            np.testing.assert_array_equal(getattr(ta, name), getattr(tb, name), err_msg=name)
    np.testing.assert_allclose(ta.h, tb.h, atol=2e-6, rtol=1e-5)  # float32 state: relative
    np.testing.assert_allclose(ta.c, tb.c, atol=2e-6, rtol=1e-5)
    for key, info in ta.info.items():
        slot_a, slot_b = info.slot, tb.info[key].slot
        np.testing.assert_array_equal(ta.prev.chunk(slot_a), tb.prev.chunk(slot_b))


def test_a_fleet_of_one_shape_scores_the_same_compiled_and_in_python(model):
    fast, ref = _run_both(*_engines(model), _fleet_batches(np.random.default_rng(0)))
    assert fast.stats.alerts == ref.stats.alerts > 0  # the streams cross tau: the alert rule is compared
    assert fast.stats.compiled_batches == fast.stats.batches and ref.stats.compiled_batches == 0
    _assert_same_tables(fast, ref)


def test_one_robot_alone_scores_the_same_compiled_and_in_python(model):
    """Rounds of one chunk: the sidecar's latency path."""
    fast, ref = _engines(model)
    _run_both(fast, ref, _fleet_batches(np.random.default_rng(1), robots=1, steps=60)[:-1])
    assert fast.stats.compiled_batches == fast.stats.batches == 60
    _assert_same_tables(fast, ref)


def test_a_restart_and_float64_chunks_score_the_same_compiled_and_in_python(model):
    batches = _fleet_batches(np.random.default_rng(2), dtypes=(np.float32, np.float64), restart_at=11)
    fast, ref = _run_both(*_engines(model), batches[:-1])
    _assert_same_tables(fast, ref)


def test_rounds_of_mixed_shapes_and_float16_fall_back_to_the_python_path_and_score_the_same(model):
    batches = _fleet_batches(np.random.default_rng(3), dtypes=(np.float32, np.float16), shapes=((16, 7), (10, 7), (8, 3)))
    fast, ref = _run_both(*_engines(model), batches[:-1])
    assert fast.stats.compiled_batches == 0  # not one round of a single shape and dtype
    _assert_same_tables(fast, ref)


@pytest.mark.parametrize("acm, time_input", [("l2_chunk", "absolute"), ("rms_executed", "timeout")])
def test_each_feature_variant_scores_the_same_compiled_and_in_python(model, acm, time_input):
    probe = dataclasses.replace(model[1], features=FeatureConfig(acm=acm, time_input=time_input))
    batches = _fleet_batches(np.random.default_rng(4), timeout=40 if time_input == "timeout" else None)
    fast, ref = _run_both(*_engines(model, probe), batches)
    _assert_same_tables(fast, ref)


def test_the_mlp_only_variant_scores_the_same_compiled_and_in_python(model):
    """``use_lstm=False`` (the MLP baseline): the state passes through unchanged."""
    import torch

    from actprobe.models.network import NetConfig, ProbeNet

    tiny = model[1]
    torch.manual_seed(0)
    cfg = dataclasses.replace(tiny.net_config, use_lstm=False)
    probe = dataclasses.replace(tiny, nets=[ProbeNet(cfg) for _ in range(2)])
    fast, ref = _run_both(*_engines(model, probe), _fleet_batches(np.random.default_rng(5)))
    _assert_same_tables(fast, ref)


def test_a_large_round_scores_the_same_compiled_and_in_python(model):
    """300 episodes in a round: the compiled path lets other threads run meanwhile."""
    batches = _fleet_batches(np.random.default_rng(6), robots=300, steps=4)
    fast, ref = _run_both(*_engines(model), batches)
    _assert_same_tables(fast, ref)
