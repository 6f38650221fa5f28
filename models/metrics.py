"""Offline detection metrics (DESIGN §4): q-AUC, the alpha sweep and its hypervolume.

Scores are per-step failure scores of each episode (a list of 1-D arrays, one per episode, of
that episode's length); labels are 1 for failure.
"""

from __future__ import annotations

import math
from collections import defaultdict
from typing import Sequence

import numpy as np

from .calibrate import conformal_tau, first_alert_step

CUTOFF_MODES = ("taskmax", "perep", "taskmin")


def roc_auc(scores: Sequence[float], labels: Sequence[int]) -> float:
    """Area under the ROC curve (Mann-Whitney U with average ranks for ties); NaN if one class is
    empty or a score is NaN or infinite (a NaN sorts last, so it had counted as the highest score:
    four NaN scores gave 0.75 or 0.0 by their labels, and training kept a NaN model as its best)."""
    s = np.asarray(scores, dtype=np.float64)
    y = np.asarray(labels, dtype=bool)
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0 or not np.all(np.isfinite(s)):
        return float("nan")
    order = np.argsort(s, kind="mergesort")
    ranks = np.empty(len(s), dtype=np.float64)
    sorted_s = s[order]
    i = 0
    while i < len(s):
        j = i
        while j + 1 < len(s) and sorted_s[j + 1] == sorted_s[i]:
            j += 1
        ranks[order[i : j + 1]] = 0.5 * (i + j) + 1.0
        i = j + 1
    return float((ranks[y].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def cutoffs(lengths: Sequence[int], tasks: Sequence[str], q: float, mode: str = "taskmax") -> np.ndarray:
    """How many leading steps of each episode count at fraction q (DESIGN §4)."""
    lengths = np.asarray(lengths, dtype=np.int64)
    by_task: dict[str, list[int]] = defaultdict(list)
    for L, t in zip(lengths, tasks):
        by_task[t].append(int(L))
    out = np.empty(len(lengths), dtype=np.int64)
    for i, (L, t) in enumerate(zip(lengths, tasks)):
        if mode == "taskmax":
            c = min(math.ceil(q * max(by_task[t])), L)
        elif mode == "perep":
            c = math.ceil(q * L)
        elif mode == "taskmin":
            c = round((min(by_task[t]) - 1) * q) + 1
        else:
            raise ValueError(f"unknown cutoff mode {mode!r}; expected one of {CUTOFF_MODES}")
        out[i] = max(1, min(int(c), int(L)))
    return out


def max_until(scores: Sequence[np.ndarray], cut: Sequence[int]) -> np.ndarray:
    return np.array([float(np.max(s[:c])) for s, c in zip(scores, cut)])


def q_auc(
    scores: Sequence[np.ndarray], labels: Sequence[int], tasks: Sequence[str], q: float = 0.25, mode: str = "taskmax"
) -> float:
    """ROC-AUC over episodes of max(p[:cutoff]); q = 1 is the whole episode."""
    lengths = [len(s) for s in scores]
    return roc_auc(max_until(scores, cutoffs(lengths, tasks, q, mode)), labels)


def per_task_q_auc(
    scores: Sequence[np.ndarray], labels: Sequence[int], tasks: Sequence[str], q: float = 0.25, mode: str = "taskmax"
) -> dict[str, float]:
    """q-AUC within each task that has both outcomes (task -> AUC): whether a method ranks
    episodes *within* a task, apart from any task-level prior that the pooled AUC also rewards."""
    peak = max_until(scores, cutoffs([len(s) for s in scores], tasks, q, mode))
    y = np.asarray(labels, dtype=int)
    t = np.asarray(tasks)
    out = {}
    for task in sorted(set(tasks)):
        sel = t == task
        if 0 < y[sel].sum() < sel.sum():
            out[task] = roc_auc(peak[sel], y[sel])
    return out


def paired_difference(a: Sequence[float], b: Sequence[float], reps: int = 10_000, seed: int = 0) -> dict:
    """Mean of the paired per-seed differences a - b, its percentile-bootstrap 95 % interval
    (seeds resampled with replacement; seeded, so a report is reproducible) and on how many
    seeds a is ahead: the per-seed spread of unseen-task AUC is larger than the differences
    between methods, so only the paired difference over many seeds can tell them apart."""
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    if d.size == 0:
        raise ValueError("paired_difference needs at least one seed")
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, d.size, size=(reps, d.size))].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return {"mean": float(d.mean()), "ci95": [float(lo), float(hi)], "ahead": int((d > 0).sum()),
            "seeds": int(d.size), "per_seed": [float(v) for v in d]}


def detection_at(scores: Sequence[np.ndarray], labels: Sequence[int], tau: float | Sequence[float]) -> dict:
    """F1, T-det, TPR, TNR, balanced accuracy of the alert rule at threshold tau: one tau for
    every episode, or one per episode (k-shot calibration: each task's own; the row then has no
    ``tau``)."""
    y = np.asarray(labels, dtype=bool)
    taus = np.broadcast_to(np.asarray(tau, dtype=np.float64), (len(scores),))
    first = [first_alert_step(s, t) for s, t in zip(scores, taus)]
    alerted = np.array([f is not None for f in first])
    tp = int((alerted & y).sum())
    fp = int((alerted & ~y).sum())
    fn = int((~alerted & y).sum())
    tn = int((~alerted & ~y).sum())
    f1 = 2 * tp / (2 * tp + fp + fn) if tp else 0.0
    tpr = tp / (tp + fn) if (tp + fn) else float("nan")
    tnr = tn / (tn + fp) if (tn + fp) else float("nan")
    tdets = [(f / len(s) if f is not None else 1.0) for s, f, yi in zip(scores, first, y) if yi]
    return {
        **({"tau": float(tau)} if np.ndim(tau) == 0 else {}),
        "f1": f1,
        "t_det": float(np.mean(tdets)) if tdets else float("nan"),
        "tpr": tpr,
        "tnr": tnr,
        "balanced_accuracy": 0.5 * (tpr + tnr),
    }


def alpha_sweep(
    val_success_scores: Sequence[float],
    test_scores: Sequence[np.ndarray],
    test_labels: Sequence[int],
    alphas: Sequence[float],
) -> list[dict]:
    """Detection metrics on test at tau(alpha) calibrated on validation successes."""
    rows = []
    for a in alphas:
        row = detection_at(test_scores, test_labels, conformal_tau(val_success_scores, a))
        row["alpha"] = float(a)
        rows.append(row)
    return rows


def hypervolume(t_det: Sequence[float], f1: Sequence[float]) -> float:
    """Area dominated by the (T-det, F1) points against the reference point (T-det=1, F1=0):
    the union of rectangles [t_i, 1] x [0, f_i] (earlier and higher is better)."""
    pts = sorted((min(max(float(t), 0.0), 1.0), max(float(f), 0.0)) for t, f in zip(t_det, f1) if not math.isnan(t))
    area, best = 0.0, 0.0
    for i, (t, f) in enumerate(pts):
        best = max(best, f)
        t_next = pts[i + 1][0] if i + 1 < len(pts) else 1.0
        area += (t_next - t) * best
    return area


def evaluate_scores(
    scores: Sequence[np.ndarray],
    labels: Sequence[int],
    tasks: Sequence[str],
    val_success_scores: Sequence[float],
    alphas: Sequence[float],
    q: float = 0.25,
) -> dict:
    """All the DESIGN §4 numbers of one method on one test set: the q-AUC at ``q`` (filed as
    ``q{100 q}_auc``: ``q25_auc`` at the default q = 0.25) in the three cutoff modes, the q-AUC at
    0.5 and of whole episodes, the q-AUC within each task (``q25_auc_per_task``, task -> AUC) and
    its mean over tasks (``q25_auc_task_mean``), and the alpha sweep with its hypervolume."""
    sweep = alpha_sweep(val_success_scores, scores, labels, alphas)
    name = q_name(q)
    per_task = per_task_q_auc(scores, labels, tasks, q, "taskmax")
    out = {
        f"{name}_auc": q_auc(scores, labels, tasks, q, "taskmax"),
        "q50_auc": q_auc(scores, labels, tasks, 0.5, "taskmax"),
        "ep_auc": q_auc(scores, labels, tasks, 1.0, "taskmax"),
        f"{name}_auc_perep": q_auc(scores, labels, tasks, q, "perep"),
        f"{name}_auc_taskmin": q_auc(scores, labels, tasks, q, "taskmin"),
        f"{name}_auc_per_task": per_task,
        f"{name}_auc_task_mean": float(np.mean(list(per_task.values()))) if per_task else float("nan"),
        "hypervolume": hypervolume([r["t_det"] for r in sweep], [r["f1"] for r in sweep]),
        "sweep": sweep,
    }
    return out


def q_name(q: float) -> str:
    """The metric name of a q fraction: 0.25 -> "q25", 0.1 -> "q10", 0.125 -> "q12.5"."""
    return f"q{round(100 * float(q), 6):g}"
