"""Metrics against small hand-computed cases."""

import math

import numpy as np
import pytest

from actprobe.models.metrics import (
    cutoffs,
    detection_at,
    evaluate_scores,
    hypervolume,
    paired_difference,
    per_task_q_auc,
    q_auc,
    roc_auc,
)


def test_roc_auc_by_hand():
    # positives 0.8, 0.4; negatives 0.6, 0.2: pairs (0.8>0.6, 0.8>0.2, 0.4<0.6, 0.4>0.2) -> 3/4
    assert roc_auc([0.8, 0.4, 0.6, 0.2], [1, 1, 0, 0]) == pytest.approx(0.75)


def test_roc_auc_counts_ties_as_half():
    assert roc_auc([0.5, 0.5], [1, 0]) == pytest.approx(0.5)
    assert roc_auc([0.7, 0.5, 0.5], [1, 1, 0]) == pytest.approx(0.75)


def test_roc_auc_of_a_single_class_is_nan():
    assert math.isnan(roc_auc([0.1, 0.2], [1, 1]))


LENGTHS, TASKS_OF = [100, 40, 10], ["a", "a", "b"]


def test_the_taskmax_cutoff_is_q_of_the_tasks_longest_episode_capped_by_its_own_length():
    # ceil(0.25 * 100) = 25 for task a, capped by the episode's own length
    assert cutoffs(LENGTHS, TASKS_OF, 0.25, "taskmax").tolist() == [25, 25, 3]


def test_the_perep_cutoff_is_q_of_each_episodes_own_length():
    assert cutoffs(LENGTHS, TASKS_OF, 0.25, "perep").tolist() == [25, 10, 3]


def test_the_taskmin_cutoff_is_q_of_the_tasks_shortest_episode():
    # round((Lmin - 1) q) + 1 -> a: round(39 * .25) + 1 = 11; b: round(9 * .25) + 1 = 3
    assert cutoffs(LENGTHS, TASKS_OF, 0.25, "taskmin").tolist() == [11, 11, 3]


def test_q_auc_looks_only_at_the_first_q_of_each_episode():
    fail = np.array([0.1, 0.1, 0.1, 0.9])  # late spike
    ok = np.array([0.3, 0.3, 0.3, 0.3])
    assert q_auc([fail, ok], [1, 0], ["t", "t"], q=0.5) == 0.0
    assert q_auc([fail, ok], [1, 0], ["t", "t"], q=1.0) == 1.0


def test_hypervolume_of_a_known_staircase():
    # points (T-det, F1): (0.2, 0.5), (0.5, 0.8); reference (1, 0)
    # area = 0.3 * 0.5 + 0.5 * 0.8 = 0.55
    assert hypervolume([0.2, 0.5], [0.5, 0.8]) == pytest.approx(0.55)
    # a dominated point adds nothing
    assert hypervolume([0.2, 0.5, 0.6], [0.5, 0.8, 0.4]) == pytest.approx(0.55)
    assert hypervolume([0.0], [1.0]) == pytest.approx(1.0)


def test_detection_metrics_at_a_threshold_by_hand():
    scores = [np.array([0.1, 0.7, 0.2, 0.1]), np.array([0.1, 0.2]), np.array([0.9, 0.9]), np.array([0.1])]
    labels = [1, 1, 0, 0]
    d = detection_at(scores, labels, 0.5)
    # alerted: ep0 (fail, step 1 of 4), ep2 (success): tp=1 fp=1 fn=1 tn=1
    assert d["f1"] == pytest.approx(0.5)
    assert d["tpr"] == 0.5 and d["tnr"] == 0.5
    assert d["t_det"] == pytest.approx((1 / 4 + 1.0) / 2)  # the missed failure counts as 1.0


def test_evaluate_scores_files_the_q_auc_under_the_q_it_was_computed_at():
    rng = np.random.default_rng(0)
    scores = [rng.random(int(rng.integers(8, 20))) for _ in range(12)]
    labels, tasks = [i % 2 for i in range(12)], [f"t{i % 3}" for i in range(12)]
    m = evaluate_scores(scores, labels, tasks, [0.5, 0.6, 0.7], [0.1, 0.5], q=0.1)
    assert "q25_auc" not in m and "q25_auc_perep" not in m
    assert m["q10_auc"] == q_auc(scores, labels, tasks, 0.1, "taskmax")
    assert m["q10_auc_perep"] == q_auc(scores, labels, tasks, 0.1, "perep")
    assert m["q10_auc_taskmin"] == q_auc(scores, labels, tasks, 0.1, "taskmin")
    default = evaluate_scores(scores, labels, tasks, [0.5, 0.6, 0.7], [0.1, 0.5])
    assert default["q25_auc"] == q_auc(scores, labels, tasks, 0.25) and "q50_auc" in default


def test_per_task_auc_ranks_within_each_task_and_skips_one_class_tasks():
    # task a: the failure scores above its success; task b: below; task c: failures only
    scores = [np.array([0.9]), np.array([0.8]), np.array([0.1]), np.array([0.2]), np.array([0.5])]
    labels, tasks = [1, 0, 1, 0, 1], ["a", "a", "b", "b", "c"]
    assert per_task_q_auc(scores, labels, tasks, q=1.0) == {"a": 1.0, "b": 0.0}
    # pooled, the same scores rank 0.9 > 0.8 > 0.5 > 0.2 > 0.1: pairs won 2 + 1 + 0 of 6
    assert q_auc(scores, labels, tasks, q=1.0) == pytest.approx(3 / 6)


def test_evaluate_scores_files_the_per_task_auc_and_its_mean_beside_the_pooled_one():
    scores = [np.array([0.1, 0.9]), np.array([0.8, 0.2]), np.array([0.1, 0.1]), np.array([0.2, 0.3])]
    labels, tasks = [1, 0, 1, 0], ["a", "a", "b", "b"]
    m = evaluate_scores(scores, labels, tasks, [0.5], [0.1], q=1.0)
    assert m["q100_auc_per_task"] == {"a": 1.0, "b": 0.0}
    assert m["q100_auc_task_mean"] == pytest.approx(0.5)


def test_paired_difference_of_a_constant_gap_has_a_point_interval():
    d = paired_difference([0.7, 0.8, 0.6], [0.6, 0.7, 0.5])
    assert d["mean"] == pytest.approx(0.1)
    assert d["ci95"] == pytest.approx([0.1, 0.1])
    assert d["ahead"] == 3 and d["seeds"] == 3
    assert d["per_seed"] == pytest.approx([0.1, 0.1, 0.1])


def test_paired_difference_interval_spans_zero_when_seeds_disagree():
    d = paired_difference([0.9, 0.5, 0.9, 0.5], [0.5, 0.9, 0.5, 0.9])
    assert d["mean"] == pytest.approx(0.0)
    assert d["ci95"][0] < 0 < d["ci95"][1]
    assert d["ahead"] == 2


def test_paired_difference_is_reproducible_and_needs_a_seed():
    a, b = [0.71, 0.58, 0.80, 0.66], [0.65, 0.60, 0.70, 0.61]
    assert paired_difference(a, b) == paired_difference(a, b)
    with pytest.raises(ValueError, match="at least one seed"):
        paired_difference([], [])


@pytest.mark.parametrize("labels", [[0, 1, 0, 1], [1, 1, 0, 0]])
def test_the_auc_of_nan_scores_is_undefined_whatever_the_labels(labels):
    assert np.isnan(roc_auc([np.nan] * 4, labels))
    assert np.isnan(roc_auc([0.1, np.nan, 0.3, 0.4], labels))
