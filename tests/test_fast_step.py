"""The numpy streaming step (models/fast_step.py) equals ProbeNet.step (torch) to 1e-5, and the
Probe uses it without changing a probability (streamed == full-sequence forward)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from actprobe.models.fast_step import FastStep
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
    fast = FastStep([net])
    rng = np.random.default_rng(batch)
    h = rng.normal(0, 1, (batch, 32)).astype(np.float32)
    c = rng.normal(0, 2, (batch, 32)).astype(np.float32)
    for _ in range(5):  # a few chained steps
        x = rng.normal(0, 2, (batch, 3)).astype(np.float32)
        with torch.no_grad():
            logit, h_t, c_t = net.step(torch.from_numpy(x), torch.from_numpy(h), torch.from_numpy(c))
        l_n, h_n, c_n = fast.member_step(0, x, h, c)
        np.testing.assert_allclose(l_n, logit.numpy(), atol=1e-5, rtol=0)
        np.testing.assert_allclose(h_n, h_t.numpy(), atol=1e-5, rtol=0)
        np.testing.assert_allclose(c_n, c_t.numpy(), atol=1e-5, rtol=0)
        h, c = h_t.numpy(), c_t.numpy()


@pytest.mark.parametrize("members", [1, 3])
def test_probe_step_numpy_equals_torch_and_the_full_forward(members):
    nets = _nets(members)
    norm = Normalizer(np.array([0.3, 1.0]), np.array([0.5, 0.7]))
    probe = Probe(nets, norm, FeatureConfig(), {"kind": "table", "dim": 24})
    rng = np.random.default_rng(0)
    B, K = 5, 12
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
    p_n, h_n, _ = FastStep(probe.nets).step(probe.normalizer(x), h, c)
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
