"""The numpy streaming step (models/fast_step.py) equals ProbeNet.step (torch) to 1e-5, and the
Probe uses it without changing a probability (streamed == full-sequence forward)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from actprobe.models.fast_step import STACKED_MAX_BATCH, FastStep
from actprobe.models.features import FeatureConfig, Normalizer
from actprobe.models.network import NetConfig, ProbeNet
from actprobe.models.probe import FAST_STEP_MAX_BATCH, Probe


def _nets(n: int, use_lstm: bool = True, embed_dim: int = 24) -> list[ProbeNet]:
    nets = []
    for seed in range(n):
        torch.manual_seed(seed)
        net = ProbeNet(NetConfig(embed_dim=embed_dim, use_lstm=use_lstm)).eval()
        with torch.no_grad():  # larger weights than the init, so saturated gates are exercised too
            for p in net.parameters():
                p.mul_(3.0)
        nets.append(net)
    return nets


@pytest.mark.parametrize("use_lstm", [True, False])
@pytest.mark.parametrize("batch", [1, 7, 300])
def test_fast_step_equals_probenet_step(use_lstm, batch):
    net = _nets(1, use_lstm)[0]
    fast = FastStep.from_nets([net])
    rng = np.random.default_rng(batch)
    h = rng.normal(0, 1, (batch, 32)).astype(np.float32)
    c = rng.normal(0, 2, (batch, 32)).astype(np.float32)
    for _ in range(5):  # a few chained steps
        x = rng.normal(0, 2, (batch, 3)).astype(np.float32)
        with torch.no_grad():
            logit, h_t, c_t = net.step(torch.from_numpy(x), torch.from_numpy(h), torch.from_numpy(c))
        l_n, h_n, c_n = (a[0] for a in fast.logits(x, h[None], c[None]))
        np.testing.assert_allclose(l_n, logit.numpy(), atol=1e-5, rtol=0)
        np.testing.assert_allclose(h_n, h_t.numpy(), atol=1e-5, rtol=0)
        np.testing.assert_allclose(c_n, c_t.numpy(), atol=1e-5, rtol=0)
        h, c = h_t.numpy(), c_t.numpy()


@pytest.mark.parametrize("members", [1, 3])
@pytest.mark.parametrize("B", [5, STACKED_MAX_BATCH + 1])  # one stacked pass / member by member
def test_probe_step_numpy_equals_torch_and_the_full_forward(members, B):
    nets = _nets(members)
    norm = Normalizer(np.array([0.3, 1.0]), np.array([0.5, 0.7]))
    probe = Probe(nets, norm, FeatureConfig(), {"kind": "table", "dim": 24})
    rng = np.random.default_rng(0)
    K = 12
    emb = rng.normal(0, 1, (B, 24)).astype(np.float32)
    feats = [np.abs(rng.normal(0, 1, (K, 3))) for _ in range(B)]
    offline = probe.score(feats, emb)
    h, c = probe.initial_state(emb)
    h2, c2 = h.copy(), c.copy()
    for k in range(K):
        x = np.stack([f[k] for f in feats])
        p, h, c = probe.step(x, h, c)  # numpy (B <= FAST_STEP_MAX_BATCH)
        p_t, h2, c2 = probe.step_torch(x, h2, c2)
        assert p.dtype == np.float64 and h.shape == (members, B, 32)
        np.testing.assert_allclose(p, p_t, atol=1e-5, rtol=0)
        np.testing.assert_allclose(h, h2, atol=1e-5, rtol=0)
        np.testing.assert_allclose(p, [o[k] for o in offline], atol=1e-5, rtol=0)


def test_large_batches_use_torch_and_agree():
    probe = Probe(_nets(1), Normalizer(np.zeros(2), np.ones(2)), FeatureConfig(), {"kind": "table", "dim": 24})
    B = FAST_STEP_MAX_BATCH + 1
    rng = np.random.default_rng(1)
    x = rng.normal(0, 1, (B, 3))
    h = rng.normal(0, 1, (1, B, 32)).astype(np.float32)
    c = rng.normal(0, 1, (1, B, 32)).astype(np.float32)
    p, h1, _ = probe.step(x, h, c)
    p_n, h_n, _ = FastStep.from_nets(probe.nets).step(probe.normalizer(x), h, c)
    np.testing.assert_allclose(p, p_n, atol=1e-5, rtol=0)
    np.testing.assert_allclose(h1, h_n, atol=1e-5, rtol=0)


def test_refresh_picks_up_new_weights():
    probe = Probe(_nets(1), Normalizer(np.zeros(2), np.ones(2)), FeatureConfig(), {"kind": "table", "dim": 24})
    x = np.ones((2, 3))
    h = np.zeros((1, 2, 32), np.float32)
    p0, _, _ = probe.step(x, h, h)
    with torch.no_grad():
        probe.nets[0].head[4].bias.add_(1.0)
    probe.refresh_fast_step()
    p1, _, _ = probe.step(x, h, h)
    p_t, _, _ = probe.step_torch(x, h, h)
    assert not np.allclose(p0, p1)
    np.testing.assert_allclose(p1, p_t, atol=1e-5, rtol=0)


# ---- the sidecar's fast paths give what the general paths give -----------------------------------

def _chunk_payloads():
    import msgpack

    from actprobe.clients.msgpack_numpy import encode_array, packb

    a = np.arange(14, dtype=np.float32).reshape(2, 7)
    good = {"v": 1, "step": 3, "actions": encode_array(a), "stride": 2, "t_ns": 123}
    out = [packb(good), packb({**good, "replay": True, "want_score": True}), packb({**good, "t_ns": None}),
           packb({**good, "replay": True, "want_score": True, "alerted": True}), packb({**good, "alerted": None}),
           packb({**good, "replay": True, "alerted": False}),
           packb({k: v for k, v in good.items() if k != "t_ns"}), packb({**good, "actions": encode_array(a.astype(np.float64))}),
           packb({**good, "actions": encode_array(a.astype(np.float16))})]
    str_keys = {"__ndarray__": True, "data": a.tobytes(), "dtype": "<f4", "shape": [2, 7]}  # what older clients write
    out.append(packb({**good, "actions": str_keys}))
    bad_arr = dict(encode_array(a))
    variants = [
        {**good, "step": 0, "task": "x"}, {**good, "v": 2}, {**good, "v": True}, {**good, "step": True},
        {**good, "stride": 0}, {**good, "replay": 1}, {**good, "extra": 1}, {**good, "t_ns": "x"},
        {**good, "alerted": 1}, {**good, "alerted": 0}, {**good, "alerted": "yes"},
        {**good, "actions": [[1.0, 2.0], [3.0, 4.0]]}, {**good, "actions": {**bad_arr, b"dtype": "<i4"}},
        {**good, "actions": {**bad_arr, b"shape": [7, 2, 1]}}, {**good, "actions": {**bad_arr, b"shape": [3, 7]}},
        {**good, "actions": encode_array(np.full((2, 7), np.nan, np.float32))},
        {**good, "actions": encode_array(np.zeros((0, 7), np.float32))},
    ]
    out += [packb(v) for v in variants]
    openpi = msgpack.packb({b"v": 1, b"step": 3, b"stride": 2, b"actions": {b"__ndarray__": True, b"data": a.tobytes(),
                                                                            b"dtype": b"<f4", b"shape": [2, 7]}})
    out += [openpi, b"\xc1garbage", msgpack.packb([1, 2]), packb({**good, "meta": {"a": 1}})]
    return out


def test_fast_chunk_equals_decode_map_plus_parse_chunk():
    from actprobe.clients import protocol as proto

    fast_hits = 0
    for payload in _chunk_payloads():
        try:
            slow = proto.parse_chunk(proto.decode_map(payload))
        except proto.ProtocolError:
            slow = None
        fast = proto.fast_chunk(payload)
        if fast is None:
            continue  # the sidecar then takes the general path
        fast_hits += 1
        assert slow is not None
        assert (fast.step, fast.stride, fast.t_ns, fast.replay, fast.want_score, fast.alerted) == (
            slow.step, slow.stride, slow.t_ns, slow.replay, slow.want_score, slow.alerted)
        assert type(fast.alerted) is bool
        assert fast.actions.dtype == slow.actions.dtype and np.array_equal(fast.actions, slow.actions)
        assert fast.task is None and fast.meta == {} and slow.task is None
    assert fast_hits >= 10  # both array key layouts and a replay's flags take the fast path


def test_rounds_of_one_leave_the_same_state_and_replies_as_one_batched_round(tiny_model):
    """The engine scores a round of one chunk through a slice of the table and a larger round
    through gathers: the table state and the replies are the same."""
    import time

    import msgpack

    from actprobe.clients import protocol as proto
    from actprobe.clients.msgpack_numpy import packb
    from actprobe.models.artifact import load_probe
    from actprobe.sidecar.config import ServeConfig
    from actprobe.sidecar.engine import CHUNK, Engine
    from actprobe.bench.synthetic import TASKS, random_walk_episode

    rng = np.random.default_rng(3)
    eps = [random_walk_episode(rng, 12, fail=bool(i % 2)) for i in range(3)]
    probe, embedder = load_probe(str(tiny_model))

    def run(one_by_one: bool):
        engine = Engine(ServeConfig(model=str(tiny_model), listen=[]), probe, embedder, "test")
        sent = []
        for k in range(12):
            items = []
            for i, chunks in enumerate(eps):
                robot = f"r{i}"
                msg = proto.chunk_message(k, chunks[k], 8, k, task=TASKS[f"task_{i}"])
                items.append((CHUNK, f"actprobe/{proto.shard(robot)}/{robot}/e/chunk", packb(msg), time.perf_counter_ns()))
            if one_by_one:
                for it in items:
                    sent += engine.process([it])
            else:
                sent += engine.process(items)
        tb = engine.table
        state = {n: getattr(tb, n)[: len(eps)].copy() for n in ("step", "p_max", "p_last", "alerted", "first_alert", "chunks")} | {
            "h": tb.h[:, : len(eps)].copy(), "prev": np.stack([tb.prev.chunk(s) for s in range(len(eps))])}
        return state, [(str(key), msgpack.unpackb(payload, raw=False)) for key, payload, _t in sent]

    a, replies_one = run(True)
    b, replies_batch = run(False)
    for name in a:
        np.testing.assert_allclose(a[name], b[name], atol=1e-6, rtol=0, err_msg=name)
    assert sorted(k for k, _ in replies_one if k.endswith("/alert")) == sorted(k for k, _ in replies_batch if k.endswith("/alert"))
    ra = sorted(((k, m) for k, m in replies_one if k.endswith("/score")), key=lambda x: (x[0], x[1]["step"]))
    rb = sorted(((k, m) for k, m in replies_batch if k.endswith("/score")), key=lambda x: (x[0], x[1]["step"]))
    assert len(ra) == len(rb) == 36
    for (ka, ma), (kb, mb) in zip(ra, rb):
        assert ka == kb and ma["step"] == mb["step"] and ma["alert"] == mb["alert"]
        assert abs(ma["p"] - mb["p"]) < 1e-6 and abs(ma["p_max"] - mb["p_max"]) < 1e-6


def test_a_shard_set_keeps_the_callback_receive_path(inproc_sidecar):
    """A sidecar serving a set of shards subscribes per shard with callbacks (no FIFO) and scores."""
    from actprobe.clients import ProbeClient
    from actprobe.clients import protocol as proto
    from actprobe.bench.synthetic import TASKS, random_walk_episode

    robot = "robot-shard"
    sc, endpoint = inproc_sidecar(shards=[proto.shard(robot)])
    assert sc._fifo is None
    chunks = random_walk_episode(np.random.default_rng(0), 4)
    with ProbeClient(endpoint, reply_timeout=10) as client:
        assert client.wait_for_sidecar(10)
        ep = client.episode(robot, "e1", task=TASKS["task_0"], stride=8)
        scores = [ep.score(c) for c in chunks]
        ep.end("success")
    assert [s.step for s in scores] == [0, 1, 2, 3]


def test_all_shards_uses_the_fifo_and_stops_promptly(tiny_model):
    from conftest import free_endpoint

    from actprobe.sidecar.config import ServeConfig
    from actprobe.sidecar.server import Sidecar

    sc = Sidecar(ServeConfig(model=str(tiny_model), listen=[free_endpoint()])).start()
    try:
        assert sc._fifo is not None
        thread = sc.run_in_thread()
        sc.stop()
        thread.join(3)
        assert not thread.is_alive()
    finally:
        sc.close()


def test_fast_step_refuses_weights_that_do_not_match_the_architecture():
    config = NetConfig(embed_dim=24)
    state = {k: v.numpy() for k, v in _nets(1)[0].state_dict().items()}
    with pytest.raises(ValueError, match=r"member 0's weights do not match the architecture \(missing \['lang.0.bias'\]"):
        FastStep([{k: v for k, v in state.items() if k != "lang.0.bias"}], config)
    with pytest.raises(ValueError, match="shape mismatch"):
        FastStep([{**state, "head.4.bias": np.zeros(2, np.float32)}], config)
