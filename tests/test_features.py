"""Feature formulas on hand-computed cases, and streaming == vectorised."""

import numpy as np
import pytest

from actprobe.models.features import (
    FeatureConfig,
    Normalizer,
    StreamingFeatures,
    acm_batch,
    episode_features,
    raw_episode_features,
    tce_batch,
    time_feature,
)


def one(prev, cur, s):
    prev, cur = np.asarray(prev, float), np.asarray(cur, float)
    return float(tce_batch(prev[None], [len(prev)], cur[None], [len(cur)], [s])[0])


def test_tce_compares_the_overlap_prev_s_onward_with_the_start_of_cur():
    prev = [[0.0], [1.0], [2.0], [3.0]]  # H=4, D=1
    cur = [[1.0], [3.0], [5.0], [7.0]]
    # s=2: prev[2:] = [2, 3] vs cur[:2] = [1, 3] -> ((2-1)^2 + 0) / 2
    assert one(prev, cur, 2) == pytest.approx(0.5)


def test_tce_averages_over_action_dimensions_too():
    prev = [[0.0, 0.0], [1.0, 2.0], [1.0, 1.0]]
    cur = [[1.0, 0.0], [0.0, 0.0], [0.0, 0.0]]
    # s=1: prev[1:] = [[1,2],[1,1]] vs cur[:2] = [[1,0],[0,0]] -> (0 + 4 + 1 + 1) / 4
    assert one(prev, cur, 1) == pytest.approx(1.5)


def test_tce_without_overlap_compares_cur_first_with_prev_last():
    # H = s = 1 (autoregressive policies)
    assert one([[1.0, 2.0]], [[2.0, 4.0]], 1) == pytest.approx((1 + 4) / 2)
    # stride beyond the previous horizon
    assert one([[0.0], [1.0]], [[4.0], [9.0]], 3) == pytest.approx(9.0)


def test_tce_truncates_to_the_shorter_chunk():
    prev = [[0.0]] * 8
    cur = [[1.0], [1.0]]  # H_cur = 2 < H_prev - s = 6
    assert one(prev, cur, 2) == pytest.approx(1.0)


def test_tce_is_zero_at_step_zero_and_follows_a_variable_stride():
    chunks = [np.arange(4.0)[:, None], np.arange(1.0, 5.0)[:, None] * 2, np.zeros((4, 1))]
    tce, _ = raw_episode_features(chunks, [2, 1, 3], "rms_executed")
    assert tce[0] == 0.0
    # step 1, s=1: prev[1:] = [1,2,3] vs cur[:3] = [2,4,6] -> (1 + 4 + 9) / 3
    assert tce[1] == pytest.approx(14 / 3)
    # step 2, s=3: prev[3:] = [8] vs cur[:1] = [0] -> 64
    assert tce[2] == pytest.approx(64.0)


def test_acm_rms_executed_uses_the_first_s_actions():
    cur = np.array([[3.0, 4.0], [0.0, 0.0], [100.0, 100.0]])
    # s=2: sqrt((9 + 16 + 0 + 0) / 4)
    assert acm_batch(cur[None], [3], [2], "rms_executed")[0] == pytest.approx(2.5)


def test_acm_l2_chunk_is_the_norm_of_the_flattened_chunk():
    cur = np.array([[3.0, 4.0], [0.0, 12.0]])
    assert acm_batch(cur[None], [2], [1], "l2_chunk")[0] == pytest.approx(13.0)


def test_time_inputs_absolute_and_timeout():
    assert time_feature(50, "absolute", None) == pytest.approx(0.5)
    assert time_feature(51, "timeout", 104) == pytest.approx(51 / 103)
    with pytest.raises(ValueError, match="timeout"):
        time_feature(3, "timeout", None)


def test_feature_config_rejects_unknown_variants():
    with pytest.raises(ValueError):
        FeatureConfig(acm="l1")
    with pytest.raises(ValueError):
        FeatureConfig(time_input="relative")


@pytest.mark.parametrize("acm", ["rms_executed", "l2_chunk"])
@pytest.mark.parametrize("time_input", ["absolute", "timeout"])
def test_streaming_equals_vectorised_with_variable_stride_and_horizon(acm, time_input):
    rng = np.random.default_rng(0)
    horizons = [16, 16, 12, 16, 1, 8, 16]
    chunks = [rng.normal(size=(h, 7)) for h in horizons]
    strides = [8, 8, 4, 8, 1, 9, 8]
    cfg = FeatureConfig(acm=acm, time_input=time_input)
    batch = episode_features(chunks, strides, cfg, timeout=30)
    stream = StreamingFeatures(cfg, timeout=30)
    streamed = np.stack([stream.push(c, s) for c, s in zip(chunks, strides)])
    np.testing.assert_allclose(streamed, batch, rtol=0, atol=1e-12)


def test_streaming_equals_vectorised_when_h_equals_s_equals_one():
    rng = np.random.default_rng(1)
    chunks = [rng.normal(size=(1, 7)) for _ in range(20)]
    cfg = FeatureConfig()
    stream = StreamingFeatures(cfg)
    streamed = np.stack([stream.push(c, 1) for c in chunks])
    np.testing.assert_allclose(streamed, episode_features(chunks, 1, cfg), atol=1e-12)
    assert streamed[3, 0] == pytest.approx(np.mean((chunks[3][0] - chunks[2][0]) ** 2))


def test_nan_in_a_chunk_is_an_error_not_a_feature():
    stream = StreamingFeatures(FeatureConfig())
    with pytest.raises(ValueError, match="NaN"):
        stream.push(np.array([[np.nan, 0.0]]), 1)
    assert stream.step == 0 and stream.prev is None


def test_a_change_of_action_dimension_mid_episode_is_an_error():
    stream = StreamingFeatures(FeatureConfig())
    stream.push(np.zeros((4, 7)), 2)
    with pytest.raises(ValueError, match="dimension"):
        stream.push(np.zeros((4, 6)), 2)
    assert stream.step == 1


def test_normalizer_z_scores_tce_and_acm_but_not_time():
    feats = [np.array([[1.0, 10.0, 0.0], [3.0, 30.0, 0.01]])]
    norm = Normalizer.fit(feats)
    out = norm(feats[0])
    np.testing.assert_allclose(out[:, :2], [[-1, -1], [1, 1]], atol=1e-6)
    np.testing.assert_allclose(out[:, 2], [0.0, 0.01])
    assert Normalizer.from_dict(norm.to_dict())(feats[0]).tolist() == out.tolist()


@pytest.mark.parametrize("stride", [0, -3])
def test_a_stride_below_one_is_refused_not_read_as_one(stride):
    from actprobe.models.features import raw_episode_features, raw_features_of_episodes

    chunks = [np.full((4, 2), float(k), np.float32) for k in range(3)]
    with pytest.raises(ValueError, match="stride must be >= 1"):
        raw_episode_features(chunks, stride, "rms_executed")
    assert raw_features_of_episodes([(chunks, np.full(3, stride, np.int64))], "rms_executed") == [None]
