"""The evaluation pipeline, written once: score a split's episodes with a method, calibrate on the
validation successes' max scores, compute the DESIGN §4 metrics on the test episodes.

Every path that turns scores into a threshold or into metrics goes through here: ``actprobe
train`` (test metrics of a protocol split, and the calibration of every trained probe),
``actprobe calibrate``, ``actprobe eval``, ``actprobe bench`` (``models/bench.py``), and the
sim benchmarks (they call ``method_scores`` and ``evaluate_split`` on their own splits).

- ``probe_scores``: per-step p of episodes under a probe (its feature variants, its default
  timeout, the episodes' task embeddings);
- ``method_scores``: a method's (validation, test) scores on a split, for a trained probe or
  a training-free baseline;
- ``success_max_scores``: the max score of each successful episode, the conformal calibration
  set of DESIGN §3;
- ``calibrate_probe``: tau(alpha) of a probe from the successes among some episodes;
- ``evaluate_split``: the metrics of one method on one split, thresholds calibrated on its
  validation successes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np

from .baselines import BASELINES, baseline_scores
from .calibrate import ALPHA_GRID, SWEEP_ALPHAS, tau_by_alpha
from .dataset import Dataset, Episode, embedding_matrix
from .features import FeatureConfig
from .metrics import evaluate_scores

if TYPE_CHECKING:  # the probe needs torch; this module's baselines and metrics do not
    from .embedders import Embedder
    from .probe import Probe


@dataclass
class SplitScores:
    """One method's per-step scores of a split's validation and test episodes."""

    val: list[np.ndarray]
    test: list[np.ndarray]


def probe_scores(probe: "Probe", dataset: Dataset, episodes: Sequence[Episode], embedder: "Embedder | None") -> list[np.ndarray]:
    """Per-step failure probabilities of ``episodes`` under ``probe``."""
    features = [e.features(probe.features, probe.default_timeout) for e in episodes]
    return probe.score(features, embedding_matrix(dataset, episodes, embedder))


def method_scores(
    method: "str | Probe",
    dataset: Dataset,
    val: Sequence[Episode],
    test: Sequence[Episode],
    embedder: "Embedder | None" = None,
    features: FeatureConfig | None = None,
    default_timeout: int | None = None,
) -> SplitScores:
    """Scores of a trained probe, or of a baseline by name (``BASELINES``); a baseline fits any
    choice it makes on ``val`` only and reads the features ``features``/``default_timeout``
    (a probe uses its own)."""
    if not isinstance(method, str):
        return SplitScores(probe_scores(method, dataset, val, embedder), probe_scores(method, dataset, test, embedder))
    if method not in BASELINES:
        raise ValueError(f"unknown baseline {method!r}; expected one of {BASELINES}")
    features = features or FeatureConfig()
    f_val = [e.features(features, default_timeout) for e in val]
    f_test = [e.features(features, default_timeout) for e in test]
    val_scores, test_scores = baseline_scores(method, f_val, [int(e.failed) for e in val], f_test)
    return SplitScores(val_scores, test_scores)


def success_max_scores(scores: Sequence[np.ndarray], episodes: Sequence[Episode]) -> list[float]:
    """The max score of each successful episode: what conformal calibration ranks (DESIGN §3)."""
    return [float(np.max(s)) for s, e in zip(scores, episodes) if e.outcome == "success"]


def calibrate_probe(
    probe: "Probe",
    dataset: Dataset,
    episodes: Sequence[Episode],
    embedder: "Embedder | None",
    alphas: Sequence[float] = ALPHA_GRID,
) -> int:
    """Set ``probe.tau`` from the successful ones among ``episodes``; returns how many there were
    (ValueError when there are none)."""
    successes = [e for e in episodes if e.outcome == "success"]
    if not successes:
        raise ValueError("calibration needs at least one successful episode")
    probe.calibrate(success_max_scores(probe_scores(probe, dataset, successes, embedder), successes), alphas)
    return len(successes)


def evaluate_split(
    scores: SplitScores,
    val: Sequence[Episode],
    test: Sequence[Episode],
    alphas: Sequence[float] = SWEEP_ALPHAS,
) -> dict:
    """The DESIGN §4 metrics of one method on ``test`` (``metrics.evaluate_scores``), thresholds
    calibrated on the validation successes, plus each test episode's max score for ROC plots."""
    metrics = evaluate_scores(
        scores.test,
        [int(e.failed) for e in test],
        [e.task_id for e in test],
        success_max_scores(scores.val, val),
        alphas,
    )
    metrics["roc_scores"] = [float(np.max(s)) for s in scores.test]
    return metrics
