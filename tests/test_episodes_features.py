"""Features of many episodes at once (``dataset.episodes_features`` over
``features.raw_features_of_episodes``) against each episode's own ``Episode.features``, and the
batched formulas against a plain loop of their definition."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from actprobe.models import features
from actprobe.models.dataset import Episode, episodes_features
from actprobe.models.features import FeatureConfig, acm_batch, tce_batch

CONFIGS = [FeatureConfig(acm, t) for acm in ("rms_executed", "l2_chunk") for t in ("absolute", "timeout")]


def _episodes(rng) -> list[Episode]:
    out = []
    for n in range(60):
        h, d = [(16, 7), (10, 14), (1, 1), (3, 2)][n % 4]
        dtype = [np.float32, np.float64, np.float16, np.float32][n % 3]
        k = int(rng.integers(1, 30))
        chunks = [(rng.standard_normal((h, d)) * 3).astype(dtype) for _ in range(k)]
        strides = rng.integers(1, h + 3, k)  # a stride below 1 is refused (test_features)
        out.append(Episode(f"e{n}", "t", "t", "failure", "x", chunks=chunks, strides=strides,
                           timeout=None if n % 5 else 40))
    # what the batched path leaves to each episode's own call: ragged horizons, int chunks,
    # a scalar stride, stored features
    out.append(Episode("ragged", "t", "t", "success", "x", strides=np.array([4, 4, 4]),
                       chunks=[rng.standard_normal((h, 7)) for h in (16, 12, 16)]))
    out.append(Episode("ints", "t", "t", "success", "x", chunks=[np.arange(14).reshape(2, 7)] * 3,
                       strides=np.array([1, 1, 1])))
    out.append(Episode("scalar-stride", "t", "t", "success", "x", chunks=[rng.standard_normal((4, 2))] * 3, strides=2))
    return out


@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: f"{c.acm}-{c.time_input}")
def test_episodes_features_equal_each_episodes_own_features(config, monkeypatch):
    monkeypatch.setattr(features, "MANY_BLOCK", 37)  # blocks that cut through episodes
    eps = _episodes(np.random.default_rng(0))
    together = episodes_features(eps, config, default_timeout=50)
    alone = [e.features(config, 50) for e in eps]
    assert len(together) == len(alone)
    for a, b in zip(alone, together):
        assert a.shape == b.shape and a.dtype == b.dtype
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-12)


def test_episodes_features_raise_the_error_of_the_first_episode_that_fails():
    rng = np.random.default_rng(1)
    good = Episode("good", "t", "t", "success", "x", chunks=[rng.standard_normal((4, 2))] * 3, strides=np.array([2, 2, 2]))
    nan = Episode("nan", "t", "t", "success", "x", chunks=[np.full((4, 2), np.nan)] * 3, strides=np.array([2, 2, 2]))
    stored = Episode("stored", "t", "t", "success", "x", tce=np.zeros(3), acm=np.zeros(3), acm_variant="l2_chunk")
    with pytest.raises(ValueError, match="NaN or Inf"):
        episodes_features([good, nan, stored], FeatureConfig())
    with pytest.raises(ValueError, match="stores ACM as 'l2_chunk'"):
        episodes_features([good, stored, nan], FeatureConfig())


def test_an_episode_with_a_nan_in_a_group_gets_its_error_and_no_warning():
    rng = np.random.default_rng(1)
    good = Episode("good", "t", "t", "success", "x", chunks=[rng.standard_normal((4, 2))] * 3, strides=np.array([2, 2, 2]))
    inf = Episode("inf", "t", "t", "success", "x", chunks=[np.full((4, 2), np.inf)] * 3, strides=np.array([2, 2, 2]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # inf - inf in the batch would warn "invalid value"
        with pytest.raises(ValueError, match="NaN or Inf"):
            episodes_features([good, inf, good], FeatureConfig())


def _tce_loop(prev, prev_len, cur, cur_len, s):
    overlap = min(prev_len - s, cur_len)
    if overlap <= 0:
        return float(np.mean((cur[0] - prev[prev_len - 1]) ** 2))
    rows = [np.mean((prev[min(max(s + i, 0), len(prev) - 1)] - cur[i]) ** 2) for i in range(overlap)]
    return float(np.mean(rows))


def _acm_loop(cur, cur_len, s, variant):
    if variant == "l2_chunk":
        return float(np.sqrt(np.sum(cur[:cur_len] ** 2)))
    executed = min(max(s, 1), cur_len)
    return float(np.sqrt(np.mean(cur[:executed] ** 2)))


def test_batched_formulas_equal_a_plain_loop_of_their_definition():
    rng = np.random.default_rng(2)
    for _ in range(300):
        b, h, ph, d = (int(x) for x in rng.integers(1, 18, 4))
        prev = rng.standard_normal((b, ph, d)) * 10 ** rng.uniform(-3, 3)
        cur = rng.standard_normal((b, h, d))
        pl, cl, s = rng.integers(1, ph + 1, b), rng.integers(1, h + 1, b), rng.integers(-2, 20, b)
        tce = tce_batch(prev, pl, cur, cl, s)
        want = [_tce_loop(prev[j], pl[j], cur[j], cl[j], s[j]) for j in range(b)]
        np.testing.assert_allclose(tce, want, rtol=1e-13, atol=0)
        for variant in ("rms_executed", "l2_chunk"):
            want = [_acm_loop(cur[j], cl[j], s[j], variant) for j in range(b)]
            np.testing.assert_allclose(acm_batch(cur, cl, s, variant), want, rtol=1e-13, atol=0)
