"""PNG plots of evaluation results: F1 vs T-det curves (every method on one figure) and ROC curves.

Both take the per-job results that ``bench.run_job`` and ``actprobe eval`` produce:
``{"protocol", "seed", "labels", "methods": {name: {"sweep": [...], "roc_scores": [...]}}}``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from ..logs.plot import save_figure

COLORS = {"actprobe": "tab:red", "stac_single": "tab:blue", "acm_only": "tab:green", "mlp_only": "tab:purple"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def roc_curve(scores: Sequence[float], labels: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(scores, float)
    y = np.asarray(labels, bool)
    thresholds = np.unique(s)[::-1]
    tpr = [0.0] + [float((s[y] >= t).mean()) for t in thresholds]
    fpr = [0.0] + [float((s[~y] >= t).mean()) for t in thresholds]
    return np.array(fpr), np.array(tpr)


def _protocols(jobs: list[dict]) -> list[str]:
    return list(dict.fromkeys(j["protocol"] for j in jobs))


def _panels(plt, jobs: list[dict], width: float):
    """One axis per protocol, with that protocol's jobs."""
    protocols = _protocols(jobs)
    fig, axes = plt.subplots(1, len(protocols), figsize=(width * len(protocols), 4.2), squeeze=False)
    return fig, [(ax, proto, [j for j in jobs if j["protocol"] == proto]) for ax, proto in zip(axes[0], protocols)]


def plot_f1_tdet(jobs: list[dict], path: str | Path, title: str = "") -> Path:
    """One panel per protocol; each method's (T-det, F1) curve over the alpha sweep, averaged over seeds."""
    plt = _plt()
    fig, panels = _panels(plt, jobs, 5.5)
    for ax, proto, pj in panels:
        for method in pj[0]["methods"]:
            t = np.nanmean([[r["t_det"] for r in j["methods"][method]["sweep"]] for j in pj], axis=0)
            f = np.mean([[r["f1"] for r in j["methods"][method]["sweep"]] for j in pj], axis=0)
            hv = np.mean([j["methods"][method]["hypervolume"] for j in pj])
            ax.plot(t, f, "o-", ms=3, color=COLORS.get(method), label=f"{method} (HV {hv:.3f})")
        ax.set_xlabel("T-det (first alert / episode length; lower is earlier)")
        ax.set_ylabel("F1")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.set_title(f"{title} {proto}-task".strip())
        ax.legend(fontsize=8, loc="lower right")
    return save_figure(plt, fig, path)


def plot_roc(jobs: list[dict], path: str | Path, title: str = "") -> Path:
    """ROC of the whole-episode max score, test episodes of all seeds pooled, one panel per protocol."""
    plt = _plt()
    from .metrics import roc_auc

    fig, panels = _panels(plt, jobs, 4.8)
    for ax, proto, pj in panels:
        labels = np.concatenate([j["labels"] for j in pj])
        for method in pj[0]["methods"]:
            # Scores are ranked within a seed only; pooling seeds is for the picture, AUC per seed.
            scores = np.concatenate([j["methods"][method]["roc_scores"] for j in pj])
            fpr, tpr = roc_curve(scores, labels)
            auc = np.mean([roc_auc(j["methods"][method]["roc_scores"], j["labels"]) for j in pj])
            ax.plot(fpr, tpr, color=COLORS.get(method), label=f"{method} (AUC {auc:.3f})")
        ax.plot([0, 1], [0, 1], "k:", lw=0.8)
        ax.set_xlabel("false-positive rate")
        ax.set_ylabel("true-positive rate")
        ax.set_title(f"{title} {proto}-task, whole episode".strip())
        ax.legend(fontsize=8, loc="lower right")
        ax.grid(alpha=0.3)
    return save_figure(plt, fig, path)
