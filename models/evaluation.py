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
  validation successes;
- ``calibrate_probe_per_task``: each task's own tau(alpha) from its successes (``calibrate
  --per-task``);
- ``kshot_split`` / ``evaluate_kshot``: the k-shot rows of the unseen protocol (k successes of
  each test task calibrate its own tau and leave the test set; the global tau on the same
  reduced test set beside it).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Sequence

import numpy as np

from .baselines import BASELINES, baseline_scores
from .calibrate import ALPHA_GRID, DEFAULT_ALPHA, SWEEP_ALPHAS, tau_by_alpha, threshold
from .dataset import Dataset, Episode, episodes_features
from .embedders import embedding_matrix
from .features import FeatureConfig
from .metrics import detection_at, evaluate_scores, hypervolume, per_task_q_auc, q_auc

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
    features = episodes_features(episodes, probe.features, probe.default_timeout)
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
    f_val = episodes_features(val, features, default_timeout)
    f_test = episodes_features(test, features, default_timeout)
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


# ---- k-shot calibration of a task: its own tau from k of its successes -----------------------
def task_text(episode: Episode) -> str | None:
    """What a task's own tau is filed under: the task text, as the sidecar receives it at step 0
    (an episode that carried only a vector has none, and is judged against the global tau)."""
    return episode.task


def calibrate_probe_per_task(
    probe: "Probe",
    dataset: Dataset,
    episodes: Sequence[Episode],
    embedder: "Embedder | None",
    tasks: Sequence[str] | None = None,
    k: int | None = None,
    alphas: Sequence[float] = ALPHA_GRID,
) -> dict[str, int]:
    """Give each task among ``episodes``' successes (restricted to ``tasks`` if given) its own
    tau(alpha) in ``probe.tau_per_task``, from its first ``k`` successes in order (all of them
    without ``k``), by the global conformal rule; returns task -> successes used. The global tau
    and the other tasks' own taus are kept. ValueError when a named task has no success."""
    if k is not None and k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    by_task: dict[str, list[Episode]] = {}
    for e in episodes:
        text = task_text(e)
        if e.outcome == "success" and text is not None and (tasks is None or text in tasks):
            by_task.setdefault(text, []).append(e)
    missing = [t for t in (tasks or []) if t not in by_task]
    if missing:
        raise ValueError(f"no successful episode of task {missing[0]!r} to calibrate it on")
    if not by_task:
        raise ValueError("per-task calibration needs successful episodes that name their task text")
    chosen = {task: eps[:k] for task, eps in by_task.items()}
    flat = [e for eps in chosen.values() for e in eps]
    maxima = iter(success_max_scores(probe_scores(probe, dataset, flat, embedder), flat))
    for task, eps in chosen.items():
        probe.calibrate_task(task, [next(maxima) for _ in eps], alphas)
    return {task: len(eps) for task, eps in chosen.items()}


@dataclass
class KShotSplit:
    """A test set with k successes of each task taken out to calibrate that task's own tau."""

    k: int
    calibration: dict[str, list[Episode]]  # task text -> its k calibration successes
    test: list[Episode]  # what is left of the test set: the k-shot rows are scored on this
    uncalibrated: list[str] = field(default_factory=list)  # tasks with fewer than k successes

    def summary(self) -> dict:
        return {"k": self.k,
                "calibration": {t: [e.episode_id for e in eps] for t, eps in self.calibration.items()},
                "uncalibrated_tasks": self.uncalibrated,
                "test": {"episodes": len(self.test), "failures": sum(e.failed for e in self.test)}}


def kshot_split(test: Sequence[Episode], k: int, seed: int) -> KShotSplit:
    """Take k successes of each test task (by text) out of ``test`` to calibrate its own tau.

    Which ones is drawn by ``seed`` (``default_rng(seed + 3000)``, one permutation per task in
    sorted order, drawn whatever k is), so the k = 3 episodes are among the k = 5 ones. A task
    with fewer than k successes is not k-shot calibrated: it keeps the global tau and all its
    episodes, as a deployment without k successes of it would."""
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    rng = np.random.default_rng(seed + 3000)
    by_task: dict[str, list[Episode]] = {}
    for e in test:
        if e.outcome == "success" and task_text(e) is not None:
            by_task.setdefault(task_text(e), []).append(e)
    calibration, uncalibrated = {}, []
    for task in sorted(by_task):
        order = rng.permutation(len(by_task[task]))
        if len(order) >= k:
            calibration[task] = [by_task[task][i] for i in order[:k]]
        else:
            uncalibrated.append(task)
    used = {id(e) for eps in calibration.values() for e in eps}
    uncalibrated += sorted({task_text(e) for e in test if task_text(e) not in by_task} - {None})
    return KShotSplit(k, calibration, [e for e in test if id(e) not in used], sorted(uncalibrated))


def evaluate_kshot(
    scores: SplitScores,
    val: Sequence[Episode],
    test: Sequence[Episode],
    kshot: KShotSplit,
    alpha: float = DEFAULT_ALPHA,
    alphas: Sequence[float] = SWEEP_ALPHAS,
) -> dict:
    """One method's k-shot row: on ``kshot.test`` (the test set without the calibration
    episodes), the q25-AUC (thresholds do not change it) and the alert rule's figures at ``alpha``
    (F1, T-det, TPR, false-alert rate on successes) and the (T-det, F1) hypervolume over
    ``alphas``, once with the global tau (validation successes) and once with each calibrated
    task's own tau (``calibrate.threshold``, the rule the sidecar serves): a paired comparison."""
    index = {id(e): i for i, e in enumerate(test)}
    rest = [scores.test[index[id(e)]] for e in kshot.test]
    labels = [int(e.failed) for e in kshot.test]
    tasks = [e.task_id for e in kshot.test]
    grid = list(dict.fromkeys([alpha, *alphas]))
    tau = tau_by_alpha(success_max_scores(scores.val, val), grid)
    own = {task: tau_by_alpha(success_max_scores([scores.test[index[id(e)]] for e in eps], eps), grid)
           for task, eps in kshot.calibration.items()}

    def rule(tau_per_task: dict) -> dict:
        def at(a: float) -> dict:
            taus = [threshold(tau, tau_per_task, a, task_text(e)) for e in kshot.test]
            return detection_at(rest, labels, taus)

        sweep = [at(a) for a in alphas]
        row = at(alpha)
        return {"f1": row["f1"], "t_det": row["t_det"], "tpr": row["tpr"], "false_alert_rate": 1.0 - row["tnr"],
                "hypervolume": hypervolume([r["t_det"] for r in sweep], [r["f1"] for r in sweep])}

    per_task = per_task_q_auc(rest, labels, tasks, 0.25)
    return {
        "alpha": float(alpha),
        "test_episodes": len(rest),
        "test_successes": len(rest) - sum(labels),
        "q25_auc": q_auc(rest, labels, tasks, 0.25),
        "q25_auc_task_mean": float(np.mean(list(per_task.values()))) if per_task else float("nan"),
        "global": rule({}) | {"tau": threshold(tau, {}, alpha)},
        "kshot": rule(own) | {"tau": {t: threshold(tau, own, alpha, t) for t in own}},
    }
