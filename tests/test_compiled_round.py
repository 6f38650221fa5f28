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
from actprobe.sidecar.engine import CHUNK, END, ROBOT_GONE, Engine

TABLE_COLUMNS = ("step", "dim", "p_max", "p_last", "alerted", "first_alert", "chunks", "emb_idx")


def test_the_compiled_round_is_built_by_the_install():
    """``make install`` (pip on a machine with a C compiler) builds it; the sidecar then uses it."""
    assert compiled_round.available(), "actprobe.sidecar._round was not built: is a C compiler installed?"


def _engines(model, probe=None, chunk_by_chunk=False, **overrides):
    """(compiled, Python) engines. ``chunk_by_chunk``: the compiled engine's batches go chunk by
    chunk through the one-chunk path as served (``Engine.chunk_by_chunk``); by default a batch of
    many chunks is one batched compiled round, which is what these tests compare."""
    path, tiny, embedder = model
    probe = probe or tiny
    make = lambda compiled: Engine(ServeConfig(model=path, listen=[], compiled=compiled, **overrides), probe,
                                   embedder, "eq")
    fast, ref = make(True), make(False)
    assert fast._compiled is not None and ref._compiled is None
    fast.chunk_by_chunk = chunk_by_chunk
    for engine in (fast, ref):  # every scored round's (score key, row (p, p_max, alert, new_alert, tce, acm, time))
        engine.rows_seen = []
        publish, publish_one = engine._publish, engine._publish_one
        engine._publish = lambda rnd, rows, _p=publish, _e=engine: (
            _e.rows_seen.extend(zip([info.score_key for info in rnd.infos], rows)), _p(rnd, rows))
        engine._publish_one = lambda info, step, t_ns, row, t_recv, _p=publish_one, _e=engine: (
            _e.rows_seen.append((info.score_key, row)), _p(info, step, t_ns, row, t_recv))
    return fast, ref


@pytest.fixture(params=["batched rounds", "chunk by chunk"])
def chunk_by_chunk(request) -> bool:
    """Both ways the compiled engine takes a batch of many chunks."""
    return request.param == "chunk by chunk"


def _chunk(robot, episode, step, actions, stride, task=None, timeout=None):
    key = proto.episode_key("actprobe", robot, episode, "chunk")
    msg = proto.chunk_message(step, actions, stride, 1000 + step, task=task, timeout=timeout)
    return CHUNK, key, packb(msg), time.perf_counter_ns()


def _end(robot, episode, outcome="success"):
    return END, proto.episode_key("actprobe", robot, episode, "end"), packb(proto.end_message(outcome)), 0


def _fleet_batches(rng, robots=12, steps=30, dtypes=(np.float32,), shapes=((16, 7),), restart_at=None, timeout=None,
                   max_stride=8):
    """Batches of a small fleet: each robot runs an episode of its own shape, dtype and stride
    (1 to ``max_stride``); all end at the last batch,
    one restarts mid-episode (step 0 again on the same key); every batch holds every robot's next
    chunk, so the rounds have many episodes."""
    episodes = []
    for r in range(robots):
        h, d = shapes[r % len(shapes)]
        fail = bool(r % 3 == 0)
        stride = 1 + r % max_stride
        chunks = random_walk_episode(rng, steps, h, d, stride=stride, fail=fail, dtype=dtypes[r % len(dtypes)])
        episodes.append((f"robot-{r}", chunks, stride, TASKS[f"task_{r % 3}"]))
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
        # the same replies in each episode's order (across episodes, the order of puts is free: the
        # compiled engine answers the one-chunk path's chunks before the rest of a batch)
        a, b = sorted(a, key=lambda put: str(put[0])), sorted(b, key=lambda put: str(put[0]))
        for (ka, pa, ta), (kb, pb, tb) in zip(a, b):
            ma, mb = msgpack.unpackb(pa, raw=False), msgpack.unpackb(pb, raw=False)
            assert str(ka) == str(kb) and ta == tb
            assert set(ma) == set(mb)
            for field in ma:
                if field in ("p", "p_max"):
                    assert ma[field] == pytest.approx(mb[field], abs=2e-6), (ka, ma, mb)
                else:
                    assert ma[field] == mb[field], (ka, field, ma, mb)
    # each episode's rows in its order (across episodes the order is free, as for the puts)
    in_order = lambda seen: np.array([row for _key, row in sorted(seen, key=lambda kr: kr[0])])
    rows_a, rows_b = in_order(fast.rows_seen), in_order(ref.rows_seen)
    assert rows_a.shape == rows_b.shape
    np.testing.assert_array_equal(rows_a[:, 2:4], rows_b[:, 2:4])  # alert, new alert
    np.testing.assert_allclose(rows_a[:, :2], rows_b[:, :2], atol=2e-6, rtol=0)  # p, p_max: float32 network
    np.testing.assert_allclose(rows_a[:, 4:], rows_b[:, 4:], rtol=1e-12, atol=1e-15)  # features (float64) and the tau applied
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


def test_a_fleet_of_one_shape_scores_the_same_compiled_and_in_python(model, chunk_by_chunk):
    fast, ref = _run_both(*_engines(model, chunk_by_chunk=chunk_by_chunk), _fleet_batches(np.random.default_rng(0)))
    assert fast.stats.alerts == ref.stats.alerts > 0  # the streams cross tau: the alert rule is compared
    assert fast.stats.one_chunk_path == (12 * 29 if chunk_by_chunk else 0)  # every step after 0 of 12 robots
    assert fast.stats.compiled_batches == fast.stats.batches and ref.stats.compiled_batches == 0
    _assert_same_tables(fast, ref)


def test_one_robot_alone_scores_the_same_compiled_and_in_python(model):
    """Rounds of one chunk: the sidecar's latency path."""
    fast, ref = _engines(model)
    _run_both(fast, ref, _fleet_batches(np.random.default_rng(1), robots=1, steps=60)[:-1])
    assert fast.stats.compiled_batches == fast.stats.batches == 60
    _assert_same_tables(fast, ref)


def test_a_restart_and_float64_chunks_score_the_same_compiled_and_in_python(model, chunk_by_chunk):
    batches = _fleet_batches(np.random.default_rng(2), dtypes=(np.float32, np.float64), restart_at=11)
    fast, ref = _run_both(*_engines(model, chunk_by_chunk=chunk_by_chunk), batches[:-1])
    _assert_same_tables(fast, ref)


def test_long_chunks_score_the_same_compiled_and_in_python(model, chunk_by_chunk):
    """ACT's 100 x 14: on the one-chunk path the values sit misaligned in the message and are read
    from an aligned copy, on the stack (float32, 5,600 bytes) or allocated (float64, 11,200)."""
    batches = _fleet_batches(np.random.default_rng(7), robots=4, steps=12, dtypes=(np.float32, np.float64),
                             shapes=((100, 14),))
    fast, ref = _run_both(*_engines(model, chunk_by_chunk=chunk_by_chunk), batches[:-1])
    assert fast.stats.one_chunk_path == (4 * 11 if chunk_by_chunk else 0)
    _assert_same_tables(fast, ref)


def test_rounds_of_mixed_shapes_and_float16_are_scored_group_by_group_and_score_the_same(model, chunk_by_chunk):
    """A round of several shapes and dtypes is scored one (shape, dtype) group at a time: the
    compiled path takes the float32 and float64 groups, the Python path the float16 ones. (The
    whole round went to the Python path before, so one robot's odd chunks slowed every robot's.)"""
    batches = _fleet_batches(np.random.default_rng(3), dtypes=(np.float32, np.float16), shapes=((16, 7), (10, 7), (8, 3)))
    fast, ref = _run_both(*_engines(model, chunk_by_chunk=chunk_by_chunk), batches[:-1])
    if not chunk_by_chunk:  # chunk by chunk, the one-chunk path takes the float32 episodes' steps
        assert fast.stats.batches < fast.stats.compiled_batches  # several compiled groups a round
    _assert_same_tables(fast, ref)


@pytest.mark.parametrize("acm, time_input", [("l2_chunk", "absolute"), ("rms_executed", "timeout")])
def test_each_feature_variant_scores_the_same_compiled_and_in_python(model, acm, time_input, chunk_by_chunk):
    probe = dataclasses.replace(model[1], features=FeatureConfig(acm=acm, time_input=time_input))
    batches = _fleet_batches(np.random.default_rng(4), timeout=40 if time_input == "timeout" else None)
    fast, ref = _run_both(*_engines(model, probe, chunk_by_chunk=chunk_by_chunk), batches)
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


def test_a_large_round_scores_the_same_compiled_and_in_python(model, chunk_by_chunk):
    """300 episodes in a round: the compiled path lets other threads run meanwhile."""
    batches = _fleet_batches(np.random.default_rng(6), robots=300, steps=4)
    fast, ref = _run_both(*_engines(model, chunk_by_chunk=chunk_by_chunk), batches)
    _assert_same_tables(fast, ref)


# ---- the chunk decoder ----------------------------------------------------------------------------

def _same_decode(payload: bytes, max_bytes: int | None = proto.MAX_PAYLOAD) -> proto.ChunkMsg | None:
    """compiled_round.fast_chunk and protocol.fast_chunk agree on ``payload`` (the compiled result),
    and whatever they take, the general path (the definition) takes the same way."""
    got, want = compiled_round.fast_chunk(payload, max_bytes), proto.fast_chunk(payload, max_bytes)
    if want is None:
        assert got is None
        return None
    general = proto.parse_chunk(proto.decode_map(payload, max_bytes))  # raises if the fast paths took an error
    for name in ("step", "stride", "t_ns", "replay", "want_score", "alerted"):
        assert getattr(want, name) == getattr(general, name) and type(getattr(want, name)) is type(getattr(general, name))
    assert got is not None
    for name in ("step", "stride", "t_ns", "replay", "want_score", "alerted", "task", "timeout", "meta"):
        assert getattr(got, name) == getattr(want, name), name
        assert type(getattr(got, name)) is type(getattr(want, name)), name
    assert got.actions.dtype == want.actions.dtype and got.actions.shape == want.actions.shape
    np.testing.assert_array_equal(got.actions, want.actions)
    return got


def _raw(fields: dict, actions=None) -> bytes:
    """A chunk map with the actions encoded as the client does, then ``fields`` on top."""
    a = np.arange(12, dtype=np.float32).reshape(4, 3) / 7 if actions is None else actions
    return msgpack.packb({**proto.chunk_message(3, a, 2, 123), **fields}, use_bin_type=True)


def test_the_compiled_decoder_decodes_the_common_chunk_message_as_the_protocol_does():
    from actprobe.sidecar import _round

    for payload in (_raw({}), _raw({}, np.ones((50, 7), np.float64)),
                    _raw({"replay": True, "want_score": True, "t_ns": 2**63 - 1}),
                    _raw({"t_ns": None, "replay": None}), _raw({"t_ns": -(2**63)})):
        assert _round.decode_chunk(payload, proto.MAX_PAYLOAD, proto.MAX_ABS_VALUE) is not None  # C, not the fallback
        assert _same_decode(payload) is not None


def test_the_compiled_decoder_takes_a_replay_marked_alerted():
    """A failover's replays of episodes past their alert carry all eight fields; the new owner
    decodes them in C, not on the general path (about half its time while rebuilding them)."""
    from actprobe.sidecar import _round

    a = np.ones((16, 7), np.float32)
    for alerted in (True, False, None):
        payload = msgpack.packb({**proto.chunk_message(3, a, 2, 123, replay=True, want_score=True, alerted=True),
                                 "alerted": alerted}, use_bin_type=True)
        assert _round.decode_chunk(payload, proto.MAX_PAYLOAD, proto.MAX_ABS_VALUE) is not None
        assert _same_decode(payload).alerted is bool(alerted)


@pytest.mark.parametrize("change", [
    {"v": 2}, {"v": True}, {"step": 0}, {"step": 1.5}, {"stride": 0}, {"stride": False}, {"t_ns": 1.5}, {"t_ns": "x"},
    {"replay": 1}, {"want_score": "yes"}, {"alerted": 0}, {"alerted": [True]}, {"task": "a task"}, {"extra": 1}, {"step": 2**64 - 1}, {"t_ns": 2**63 + 5},
])
def test_the_compiled_decoder_agrees_on_each_altered_field(change):
    _same_decode(_raw(change))


@pytest.mark.parametrize("actions", [
    np.ones((4, 3), np.float16), np.ones((4, 3), np.int32), np.full((4, 3), np.nan, np.float32),
    np.full((4, 3), np.inf), np.full((4, 3), 2e6), np.full((4, 3), -1e6), np.ones((1, 1), np.float32),
])
def test_the_compiled_decoder_agrees_on_each_kind_of_array(actions):
    _same_decode(_raw({}, actions))


def test_the_compiled_decoder_agrees_on_other_array_layouts_and_trailing_bytes():
    a = np.ones((2, 2), np.float32)
    openpi = {b"__ndarray__": True, b"data": a.tobytes(), b"dtype": "<f4", b"shape": [2, 2]}
    assert _same_decode(msgpack.packb({"v": 1, "step": 1, "stride": 1, "actions": openpi}, use_bin_type=True))
    mixed = {b"__ndarray__": True, "data": a.tobytes(), b"dtype": "<f4", b"shape": [2, 2]}
    _same_decode(msgpack.packb({"v": 1, "step": 1, "stride": 1, "actions": mixed}, use_bin_type=True))
    short = {"__ndarray__": True, "data": a.tobytes()[:-1], "dtype": "<f4", "shape": [2, 2]}
    _same_decode(msgpack.packb({"v": 1, "step": 1, "stride": 1, "actions": short}, use_bin_type=True))
    _same_decode(_raw({}) + b"\x00")
    _same_decode(_raw({}), max_bytes=10)
    _same_decode(_raw({}), max_bytes=None)
    _same_decode(b"")
    _same_decode(b"\xc1")


def test_the_compiled_decoder_agrees_on_random_corruptions_of_a_chunk():
    rng = np.random.default_rng(0)
    base = bytearray(_raw({"replay": False}))
    decoded = 0
    for _ in range(3000):
        b = bytearray(base)
        for _ in range(int(rng.integers(1, 4))):
            b[int(rng.integers(len(b)))] = int(rng.integers(256))
        if rng.random() < 0.2:
            b = b[: int(rng.integers(len(b)))]
        decoded += _same_decode(bytes(b)) is not None
    assert 0 < decoded < 3000  # some corruptions still decode (in the data), most do not


def test_the_compiled_decoder_agrees_on_a_map_with_a_repeated_key():
    a = np.ones((2, 2), np.float32)
    parts = [("v", 1), ("step", 1), ("stride", 1), ("actions", proto.chunk_message(1, a, 1)["actions"]), ("step", 2)]
    payload = bytes([0x80 | len(parts)]) + b"".join(msgpack.packb(k) + msgpack.packb(v, use_bin_type=True) for k, v in parts)
    assert proto.fast_chunk(payload).step == 2  # the last one wins in a dict
    _same_decode(payload)


def test_per_task_thresholds_score_the_same_compiled_and_in_python(model, chunk_by_chunk):
    """A k-shot calibrated task alerts at its own tau in both paths (others at the model's)."""
    tiny = model[1]
    probe = dataclasses.replace(tiny, tau_per_task={TASKS["task_1"]: {k: 0.0 for k in tiny.tau},
                                                    TASKS["task_2"]: {k: 1.1 for k in tiny.tau}})
    fast, ref = _run_both(*_engines(model, probe, chunk_by_chunk=chunk_by_chunk), _fleet_batches(np.random.default_rng(7))[:-1])
    _assert_same_tables(fast, ref)
    for info in fast.table.info.values():
        want = {TASKS["task_1"]: 0.0, TASKS["task_2"]: 1.1}.get(info.task, fast.tau)
        assert fast.table.tau[info.slot] == want
        if want != fast.tau:  # 0: every score crosses it; 1.1: none can
            assert bool(fast.table.alerted[info.slot]) == (want == 0.0)


def test_act_like_chunks_and_strides_beyond_the_horizon_score_the_same_compiled_and_in_python(model):
    """D >= 8 (ACT's 100 x 14, here 10 x 14) and H = 4 chunks with strides up to 9 (no overlap)."""
    for shapes, max_stride in ((((10, 14),), 8), (((4, 3),), 9)):
        fast, ref = _run_both(*_engines(model), _fleet_batches(np.random.default_rng(8), shapes=shapes,
                                                               max_stride=max_stride)[:-1])
        assert fast.stats.compiled_batches == fast.stats.batches
        _assert_same_tables(fast, ref)


def test_a_horizon_change_mid_episode_falls_back_and_scores_the_same(model):
    """An episode whose previous chunk has another H: the compiled path refuses the round."""
    rng = np.random.default_rng(9)
    long_chunks, short_chunks = random_walk_episode(rng, 6, 16, 7), random_walk_episode(rng, 6, 10, 7)
    batches = [[_chunk("r", "e", k, (long_chunks if k < 3 else short_chunks)[k], 4, TASKS["task_0"] if k == 0 else None)]
               for k in range(6)]
    fast, ref = _run_both(*_engines(model), batches)
    assert fast.stats.compiled_batches == 5  # all but the round with the change
    _assert_same_tables(fast, ref)


def test_a_one_member_model_scores_the_same_compiled_and_in_python(model):
    probe = dataclasses.replace(model[1], nets=model[1].nets[:1])
    fast, ref = _run_both(*_engines(model, probe), _fleet_batches(np.random.default_rng(10)))
    _assert_same_tables(fast, ref)


def test_a_model_the_compiled_round_does_not_know_is_served_by_the_python_path(model):
    """A feature variant added to models/ but not to _round.c: the sidecar still starts, compiled off."""
    tiny = model[1]
    features = FeatureConfig()
    object.__setattr__(features, "acm", "a_new_variant")  # as if FeatureConfig had gained one
    probe = dataclasses.replace(tiny, features=features)
    assert compiled_round.supports(tiny) and not compiled_round.supports(probe)
    engine = Engine(ServeConfig(model=model[0], listen=[]), probe, model[2], "new-variant")
    assert engine._compiled is None


def test_the_kept_buffers_follow_the_table_as_it_grows_between_rounds(model):
    """The compiled round keeps the table columns' buffers between calls (``_round.new_cache``);
    robots joining one batch at a time make the table replace its arrays (it grows by doubling)
    while earlier episodes keep being scored: same replies and table as the Python path."""
    fast, ref = _engines(model)
    rng = np.random.default_rng(11)
    robots = [(f"joiner-{r}", r // 10, random_walk_episode(rng, 30, 16, 7, stride=1 + r % 4, fail=bool(r % 2)), 1 + r % 4)
              for r in range(300)]  # ten join at each batch: the table's 64 rows double to 512
    batches = []
    for k in range(30):
        batches.append([_chunk(name, "ep", k - j, chunks[k - j], stride, TASKS["task_0"] if k == j else None)
                        for name, j, chunks, stride in robots if k >= j])
    caps = []
    for batch in batches:
        _run_both(fast, ref, [batch])
        caps.append(fast.table.cap)
    assert len(set(caps)) >= 4  # the table grew several times while being scored
    assert fast.stats.compiled_batches == fast.stats.batches
    _assert_same_tables(fast, ref)


# ---- the one-chunk path (_round.score_one: a batch of one chunk, payload to row) -----------------

def _one_robot(rng, steps=40, h=16, d=7, stride=4, dtype=np.float32, timeout=None, robot="r", episode="e"):
    chunks = random_walk_episode(rng, steps, h, d, stride=stride, fail=True, dtype=dtype)
    return [[_chunk(robot, episode, k, chunks[k], stride, TASKS["task_0"] if k == 0 else None, timeout)]
            for k in range(steps)], chunks


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_one_robot_alone_takes_the_one_chunk_path_and_scores_the_same_as_python(model, dtype):
    """Batches of one chunk (the latency path): every step after 0 is taken by ``score_one``."""
    batches, _ = _one_robot(np.random.default_rng(13), steps=60, dtype=dtype)
    fast, ref = _run_both(*_engines(model), batches)
    assert fast.stats.one_chunk_path == 59 and ref.stats.one_chunk_path == 0
    # the failing stream crosses tau after step 0 (on the one-chunk path): the alert rule is compared
    assert fast.stats.alerts == ref.stats.alerts == 1
    _assert_same_tables(fast, ref)


@pytest.mark.parametrize("acm, time_input", [("l2_chunk", "absolute"), ("rms_executed", "timeout")])
def test_each_feature_variant_on_the_one_chunk_path_scores_the_same_as_python(model, acm, time_input):
    probe = dataclasses.replace(model[1], features=FeatureConfig(acm=acm, time_input=time_input))
    batches, _ = _one_robot(np.random.default_rng(13), timeout=50 if time_input == "timeout" else None)
    fast, ref = _run_both(*_engines(model, probe), batches)
    assert fast.stats.one_chunk_path == 39
    _assert_same_tables(fast, ref)


def test_a_one_member_model_on_the_one_chunk_path_scores_the_same_as_python(model):
    probe = dataclasses.replace(model[1], nets=model[1].nets[:1])
    fast, ref = _run_both(*_engines(model, probe), _one_robot(np.random.default_rng(14))[0])
    assert fast.stats.one_chunk_path == 39
    _assert_same_tables(fast, ref)


def _raw_chunk(robot, episode, fields: dict):
    return CHUNK, proto.episode_key("actprobe", robot, episode, "chunk"), packb(fields), time.perf_counter_ns()


def test_what_the_one_chunk_path_does_not_take_is_answered_as_the_python_path_answers_it(model):
    """Every kind of chunk the steady state is not, one per batch, between plain next steps: the
    general path answers each (errors, resends, replays, restarts, shape changes) exactly as the
    Python path does, and the plain steps around them go on through ``score_one``."""
    rng = np.random.default_rng(15)
    batches, chunks = _one_robot(rng, steps=12)
    good = lambda k, **kw: [_chunk("r", "e", k, chunks[k], 4, **kw)]
    msg = lambda k, **kw: proto.chunk_message(k, chunks[k], 4, 1000 + k, **kw)
    odd = [
        good(9),  # skips ahead: bad_step
        [_raw_chunk("r", "e", msg(4))],  # a resend of the last scored step: answered again
        [_raw_chunk("r", "e", msg(2))],  # an older step: bad_step with expected_step
        [_raw_chunk("r", "e", msg(1, replay=True))],  # a replay of a held step: ignored
        [_raw_chunk("r", "e", proto.chunk_message(5, chunks[5][:, :6], 4, 1005))],  # D changed
        [_raw_chunk("r", "e", proto.chunk_message(5, np.full((16, 7), np.nan, np.float32), 4, 1005))],  # not finite
        [_raw_chunk("r", "e", proto.chunk_message(5, np.zeros((200, 7), np.float32), 4, 1005))],  # over max_horizon
        [_raw_chunk("r", "e", {**msg(5), "surprise": 1})],  # a field the compiled decoder does not take
        [_raw_chunk("r", "e", {**msg(5), "v": 2})],  # another protocol version
        [_raw_chunk("r", "e", proto.chunk_message(5, chunks[5][:10], 4, 1005))],  # another H: the Python round
        good(6),
        [_raw_chunk("r", "other", msg(3))],  # an episode this sidecar does not hold: resync
        [_chunk("r", "e", 0, chunks[0], 4, task=TASKS["task_1"])],  # a restart
    ]
    stream = batches[:5] + odd + [good(k) for k in range(1, 8)] + [[_end("r", "e")]]
    fast, ref = _run_both(*_engines(model), stream)
    assert fast.stats.errors == ref.stats.errors and set(fast.stats.errors) >= {"bad_step", "dim_changed", "bad_shape"}
    assert fast.stats.resyncs == ref.stats.resyncs == 1
    assert fast.stats.one_chunk_path == 4 + 1 + 7  # steps 1-4, step 6 after the H change, steps 1-7 after the restart
    _assert_same_tables(fast, ref)


def test_a_chunk_marked_alerted_is_left_to_the_general_path_which_holds_its_alert_back(model):
    """``alerted`` says the sender has had the episode's alert: the one-chunk path, which always
    alerts, declines such a chunk, so neither engine alerts again and both answer alike."""
    batches, chunks = _one_robot(np.random.default_rng(13), steps=60)
    plain, _ = _run_both(*_engines(model), batches)
    assert plain.stats.alerts == 1 and plain.stats.one_chunk_path == 59  # unmarked, it alerts past step 0:
    assert plain.rows_seen[0][1][3] == 0  # not at step 0 (new_alert)
    marked = [batches[0]] + [[_raw_chunk("r", "e", {**proto.chunk_message(k, chunks[k], 4, 1000 + k), "alerted": True})]
                             for k in range(1, 60)]
    fast, ref = _run_both(*_engines(model), marked)
    assert fast.stats.one_chunk_path == 0
    assert fast.stats.alerts == ref.stats.alerts == 0
    _assert_same_tables(fast, ref)


def test_a_batch_chunk_by_chunk_answers_what_the_one_chunk_path_declines_as_the_python_path_does(model):
    """Odd messages of one episode in the same batches as another episode's plain steps, some
    followed by the episode's next step in the same batch: chunk by chunk, the plain steps go
    through ``score_one`` and the rest, in each episode's order, through the general path."""
    rng = np.random.default_rng(17)
    _, chunks = _one_robot(rng, steps=12)
    plain, other = _one_robot(rng, steps=14, robot="s", episode="calm")
    msg = lambda k, **kw: proto.chunk_message(k, chunks[k], 4, 1000 + k, **kw)
    r = lambda fields: _raw_chunk("r", "e", fields)
    odd = [
        [r(msg(k, task=TASKS["task_0"] if k == 0 else None)) for k in range(4)],  # a new episode and its next steps
        [r(msg(6))],  # skips ahead: bad_step
        [r(msg(3)), r(msg(4))],  # a resend of the last scored step, then the next step
        [r({**msg(5), "surprise": 1}), r(msg(6))],  # a field the compiled decoder does not take, then the next
        [r(msg(2, replay=True)), r(proto.chunk_message(7, chunks[7][:, :6], 4, 1007))],  # a replay; D changed
        [r(msg(7)), _end("r", "e"), r(msg(0, task=TASKS["task_1"])), r(msg(1))],  # end, and a new episode on the key
    ]
    stream = [odd[i] + plain[i] for i in range(len(odd))] + plain[len(odd):]
    fast, ref = _run_both(*_engines(model, chunk_by_chunk=True), stream)
    assert fast.stats.errors == ref.stats.errors and set(fast.stats.errors) >= {"bad_step", "dim_changed"}
    assert fast.stats.one_chunk_path >= 13  # the calm episode's steps 1-13, beside the odd ones
    _assert_same_tables(fast, ref)


def test_a_robot_gone_in_a_batch_chunk_by_chunk_closes_its_episodes_between_its_chunks(model):
    """A robot's liveliness lost in the middle of a batch: its chunk before is scored, its episode
    closed, its chunk after answered as the Python path answers it (resync); others go on."""
    rng = np.random.default_rng(18)
    gone, _ = _one_robot(rng, steps=8, robot="r")
    calm, _ = _one_robot(rng, steps=8, robot="s")
    stream = [gone[k] + calm[k] for k in range(5)]
    stream.append(gone[5] + [(ROBOT_GONE, "r", None, 0)] + gone[6] + calm[5])
    fast, ref = _run_both(*_engines(model, chunk_by_chunk=True), stream + calm[6:])
    assert ("r", "e") not in fast.table.info and ("s", "e") in fast.table.info
    assert fast.stats.resyncs == ref.stats.resyncs == 1
    _assert_same_tables(fast, ref)


def test_a_chunk_the_one_chunk_path_declines_writes_nothing(model):
    """``score_one`` returns None before it writes: the table is as it was, byte for byte."""
    fast, _ref = _engines(model)
    batches, chunks = _one_robot(np.random.default_rng(16), steps=6)
    for batch in batches[:3]:
        fast.process(batch)
    info = fast.table.info[("r", "e")]
    before = {name: getattr(fast.table, name).copy() for name in TABLE_COLUMNS + ("h", "c", "last_seen")}
    prev = fast.table.prev.chunk(info.slot).copy()
    declined = [packb(proto.chunk_message(k, chunks[k], 4, 1, replay=replay))
                for k, replay in ((2, False), (4, False), (3, True))]  # repeats, skips, a replay
    declined.append(packb(proto.chunk_message(3, chunks[3][:8], 4, 1)))  # another H
    for payload in declined:
        assert fast._compiled.score_one(payload, info.slot, fast.table, fast.table.prev, fast.tasks.h0, fast.tasks.c0,
                                        time.monotonic()) is None
    for name, was in before.items():
        np.testing.assert_array_equal(getattr(fast.table, name), was, err_msg=name)
    np.testing.assert_array_equal(fast.table.prev.chunk(info.slot), prev)


# ---- the score reply's encoder --------------------------------------------------------------------

@pytest.mark.parametrize("robot, episode, sidecar", [("r", "e", "sid"), ("r" * 31, "e" * 32, "s" * 255),
                                                     ("arm-é", "épisode-ü" * 40, "s" * 256), ("x" * 70_000, "e", "s")])
def test_the_compiled_score_encoder_gives_msgpack_s_bytes_of_the_score_message(robot, episode, sidecar):
    model = {"name": "default", "version": "2026-12-18"}
    compiled, reference = compiled_round.score_encoder(model), compiled_round.score_encoder(model, compiled=False)
    rng = np.random.default_rng(17)
    steps = [0, 1, 127, 128, 255, 256, 65_535, 65_536, 2**32 - 1, 2**32, 2**63 - 1]
    stamps = [None, 0, 1, 1_765_000_000_000_000_000, 2**63 - 1, 2**63, 2**64 - 1]
    values = [0.0, -0.0, 1.0, float("nan"), float("inf"), 1e-300, *rng.random(8).tolist()]
    for step in steps:
        for t_ns in stamps:
            p, p_max, tau = rng.choice(values, 3).tolist()
            for alert in (False, True):
                args = (robot, episode, step, p, p_max, alert, tau, t_ns, sidecar)
                assert compiled(*args) == reference(*args), args


def test_the_compiled_score_encoder_refuses_what_msgpack_refuses():
    compiled, reference = compiled_round.score_encoder({"name": "m"}), compiled_round.score_encoder({"name": "m"}, False)
    for t_ns in (2**64, -(2**63) - 1):
        for encode in (compiled, reference):
            with pytest.raises((OverflowError, ValueError, TypeError)):
                encode("r", "e", 1, 0.1, 0.1, False, 0.5, t_ns, "s")


def test_a_bug_while_publishing_a_one_chunk_score_is_an_internal_error_and_serving_goes_on(model):
    fast, _ref = _engines(model)
    batches, _ = _one_robot(np.random.default_rng(18), steps=4)
    fast.process(batches[0])
    fast.process(batches[1])
    real = fast._score_reply

    def buggy(*args):  # fault injection: the next score reply hits a bug
        fast._score_reply = real
        raise RuntimeError("injected bug")

    fast._score_reply = buggy
    (key, payload, _t), = fast.process(batches[2])
    reply = msgpack.unpackb(payload, raw=False)
    assert reply["status"] == "error" and reply["error"]["code"] == "internal" and reply["step"] == 2
    assert fast.stats.one_chunk_path == 2 and fast.stats.errors["internal"] == 1
    after = fast.process(batches[3])  # the score (and, as it happens, the alert)
    assert msgpack.unpackb(after[0][1], raw=False)["status"] == "ok"


def test_the_one_chunk_path_logs_every_chunk_and_score_as_the_python_path_does(model, tmp_path):
    """With a log, the one-chunk path hands the chunk's actions (a view of its payload) to the log."""
    from actprobe.logs.episodes import read_episodes

    fast, unused_ref = _engines(model, log_dir=str(tmp_path / "fast"))
    unused_fast, ref = _engines(model, log_dir=str(tmp_path / "ref"))
    unused_ref.close()
    unused_fast.close()
    batches, chunks = _one_robot(np.random.default_rng(19), steps=20, dtype=np.float64)
    _run_both(fast, ref, batches + [[_end("r", "e")]])
    assert fast.stats.one_chunk_path == 19
    fast.close()
    ref.close()
    (a,), (b,) = read_episodes(tmp_path / "fast").episodes, read_episodes(tmp_path / "ref").episodes
    assert len(a.chunks) == len(b.chunks) == 20 and a.outcome == b.outcome == "success"
    for got, want, sent in zip(a.chunks, b.chunks, chunks):
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(got, sent)


def test_the_compiled_object_count_agrees_with_the_protocol_s_on_random_payloads_and_cuts():
    rng = np.random.default_rng(1)
    compiled = compiled_round.object_counter(True)
    assert compiled is not proto.count_objects  # the extension's (the install builds it)
    payloads = [_raw({}), _raw({"replay": False}), b"", b"\xc1", b"\xdf\xff\xff\xff\xff", b"\xdd\x00\x00\x00\x02\x80"]
    for _ in range(300):
        value = rng.integers(0, 2**31, int(rng.integers(0, 50))).tolist()
        value = {"a": value, "b": [{"c": b"\x00" * int(rng.integers(0, 300))}, "d" * int(rng.integers(0, 70_000)), 1.5, None]}
        payloads.append(msgpack.packb(value, use_bin_type=True))
    base = _raw({"replay": False})
    for _ in range(2000):  # corruptions: headers with huge lengths, cut payloads, bytes msgpack never uses
        b = bytearray(base)
        for _ in range(int(rng.integers(1, 4))):
            b[int(rng.integers(len(b)))] = int(rng.integers(256))
        payloads.append(bytes(b[: int(rng.integers(len(b) + 1))]))
    for p in payloads:
        for limit in (0, 1, 5, 40, 10**9):
            assert compiled(p, limit) == proto.count_objects(p, limit), (p[:40], limit)
