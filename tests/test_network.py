"""The probe network: Appendix A's size, and streaming step == full-sequence forward."""

import numpy as np
import pytest
import torch

from actprobe.models.network import NetConfig, ProbeNet, count_parameters
from reference_data import PI0_LIBERO, requires_reference


def test_parameter_count_with_a_1024_d_embedding_is_about_23k():
    n = count_parameters(ProbeNet(NetConfig(embed_dim=1024)))
    print(f"ProbeNet(E=1024) parameters: {n}")
    assert n == 22945


def test_layers_are_the_papers():
    net = ProbeNet(NetConfig(embed_dim=384))
    assert net.lstm.input_size == 3 and net.lstm.hidden_size == 32 and net.lstm.num_layers == 1
    assert [m.in_features for m in net.head if isinstance(m, torch.nn.Linear)] == [35, 16, 8]
    assert net.dropout.p == 0.4


def _streamed(net, x, emb):
    h, c = net.initial_state(emb)
    out = []
    for k in range(x.shape[1]):
        logit, h, c = net.step(x[:, k], h, c)
        out.append(torch.sigmoid(logit))
    return torch.stack(out, dim=1)


@pytest.mark.parametrize("use_lstm", [True, False])
def test_streaming_step_matches_the_full_sequence_forward_on_random_episodes(use_lstm):
    torch.manual_seed(0)
    net = ProbeNet(NetConfig(embed_dim=64, use_lstm=use_lstm)).eval()
    x = torch.randn(5, 120, 3)
    emb = torch.randn(5, 64)
    with torch.no_grad():
        full = torch.sigmoid(net(x, emb))
        streamed = _streamed(net, x, emb)
    assert torch.max(torch.abs(full - streamed)) < 1e-5


@requires_reference
def test_streaming_step_matches_the_full_sequence_forward_on_real_episodes():
    from actprobe.models.embedders import embedding_matrix
    from actprobe.models.loaders import load_dataset
    from actprobe.models.features import FeatureConfig, Normalizer
    from actprobe.models.probe import Probe

    ds = load_dataset(PI0_LIBERO)
    eps = ds.episodes[::50]
    cfg = FeatureConfig()
    feats = [e.features(cfg) for e in eps]
    torch.manual_seed(1)
    probe = Probe([ProbeNet(NetConfig(embed_dim=1024))], Normalizer.fit(feats), cfg, {"kind": "table", "dim": 1024})
    emb = embedding_matrix(ds, eps)
    offline = probe.score(feats, emb)
    for f, e, p in zip(feats, emb, offline):
        h, c = probe.initial_state(e[None])
        ps = []
        for k in range(len(f)):
            pk, h, c = probe.step(f[k : k + 1], h, c)
            ps.append(pk[0])
        assert np.max(np.abs(np.array(ps) - p)) < 1e-5


def test_a_wrong_embedding_dimension_is_a_clear_error():
    net = ProbeNet(NetConfig(embed_dim=16))
    with pytest.raises(ValueError, match="dimension 8"):
        net.initial_state(torch.zeros(1, 8))
