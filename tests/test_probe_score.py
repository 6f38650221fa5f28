"""``Probe.score`` batches episodes by length: the same per-step probabilities, in the episodes'
order, as scoring each episode alone."""

from __future__ import annotations

import numpy as np
import torch

from actprobe.models.config import NetConfig
from actprobe.models.features import FeatureConfig, Normalizer
from actprobe.models.network import ProbeNet
from actprobe.models.probe import Probe


def _probe() -> Probe:
    torch.manual_seed(0)
    nets = [ProbeNet(NetConfig(embed_dim=8)) for _ in range(2)]
    return Probe(nets, Normalizer(np.array([0.1, 0.2]), np.array([1.5, 0.7])), FeatureConfig(), {"kind": "table"})


def test_score_of_episodes_of_mixed_lengths_equals_each_scored_alone():
    rng = np.random.default_rng(0)
    probe = _probe()
    lengths = [30, 1, 7, 30, 12, 2, 25, 0, 9]
    feats = [rng.standard_normal((k, 3)) for k in lengths]
    emb = rng.standard_normal((len(feats), 8)).astype(np.float32)
    together = probe.score(feats, emb, batch=3)
    assert [len(p) for p in together] == lengths
    for f, e, p in zip(feats, emb, together):
        alone = probe.score([f], e[None])[0]
        assert p.dtype == np.float64
        np.testing.assert_allclose(p, alone, rtol=0, atol=1e-6)


def test_score_runs_on_its_threads_and_leaves_torchs_setting_as_it_found_it():
    rng = np.random.default_rng(1)
    probe = _probe()
    feats, emb = [rng.standard_normal((20, 3))], rng.standard_normal((1, 8)).astype(np.float32)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        one = probe.score(feats, emb, threads=1)
        assert torch.get_num_threads() == 2
        np.testing.assert_array_equal(one[0], probe.score(feats, emb, threads=None)[0])
    finally:
        torch.set_num_threads(before)
