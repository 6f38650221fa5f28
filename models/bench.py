"""The detection benchmark: every method on the seen-task and unseen-task protocols, every seed.

``actprobe bench paper DATA_DIR`` (π0+LIBERO) and ``actprobe bench DATA_DIR`` (any dataset, e.g.
the robosuite one) both run this. Each (protocol, seed) job trains ActProbe and the MLP-only
probe on the split's train episodes, selects and calibrates on its validation episodes, and
scores the test episodes; STAC-Single and ACM-only need no training and are calibrated on the
same validation successes. Jobs run in parallel worker processes (one torch thread each).

Per protocol the result holds, beside each method's per-seed numbers, the paired per-seed
difference ActProbe - STAC-Single with its bootstrap 95 % interval (``paired``): on unseen tasks
the seed-to-seed spread is larger than the differences between methods, so run 10 seeds
(``--seeds 0 1 2 3 4 5 6 7 8 9``) to tell them apart; the 3-seed default is the paper's protocol.
``q25_auc_task_mean`` (the q25-AUC within each task, averaged) sits beside the pooled q25-AUC, so
a gain from ranking episodes within a task is told apart from a task-level prior. The
``unseen-cv`` protocol scores leave-tasks-out folds inside each unseen split's training tasks
(``splits.inner_task_folds``), never its test tasks: it is how a recipe is chosen.

The unseen protocol also has k-shot rows (``kshot``, k = 3, 5, 10 by default): k successes of
each held-out task, drawn by the seed (``evaluation.kshot_split``), calibrate that task's own tau
and are removed from its test set; every method's alert-rule figures with those taus sit beside
the same figures with the global tau on the same reduced test set (paired over seeds).
"""

from __future__ import annotations

import multiprocessing as mp
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Sequence

import numpy as np

from .baselines import BASELINES
from .dataset import Dataset
from .embedders import Embedder, dataset_embedder
from .evaluation import KShotSplit, SplitScores, evaluate_kshot, evaluate_split, kshot_split, method_scores
from .loaders import load_dataset
from .metrics import paired_difference
from .progress import progress_bar
from .splits import Split, inner_task_folds, make_split
from .train import TrainConfig, train_probe

METHODS = ("actprobe", "stac_single", "acm_only", "mlp_only")
SUMMARY_METRICS = ("q25_auc", "q25_auc_task_mean", "q50_auc", "ep_auc", "hypervolume")
# The paired comparison every protocol reports: per seed, this method minus the reference.
PAIRED = ("actprobe", "stac_single")
PAIRED_METRICS = ("q25_auc", "q25_auc_task_mean")
# k-shot calibration of the unseen protocol's test tasks: the k values, and the figures summarised
KSHOT = (3, 5, 10)
KSHOT_RULE_METRICS = ("f1", "t_det", "false_alert_rate", "tpr", "hypervolume")


def score_method(method: str, dataset: Dataset, split: Split, cfg: TrainConfig, embedder: Embedder | None) -> SplitScores:
    """(validation, test) scores of one method on one split; the probes are trained here."""
    if method in BASELINES:
        return method_scores(method, dataset, split.val, split.test, features=cfg.features,
                             default_timeout=cfg.default_timeout)
    if method in ("actprobe", "mlp_only"):
        mcfg = cfg if method == "actprobe" else replace(cfg, use_lstm=False)
        probe = train_probe(dataset, split.train, split.val, mcfg, embedder)
        return method_scores(probe, dataset, split.val, split.test, embedder)
    raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")


def evaluate_methods(dataset: Dataset, split: Split, cfg: TrainConfig, methods: Sequence[str],
                     embedder: Embedder | None,
                     kshots: Sequence[KShotSplit] = ()) -> dict:
    """Every method's test metrics on one split (method -> metrics, with its seconds); with
    ``kshots``, each method's k-shot rows under ``kshot`` (str(k) -> row, ``kshot_seconds``)."""
    out = {}
    for method in methods:
        tm = time.perf_counter()
        scores = score_method(method, dataset, split, cfg, embedder)
        metrics = evaluate_split(scores, split.val, split.test)
        if kshots:
            tk = time.perf_counter()
            metrics["kshot"] = {str(ks.k): evaluate_kshot(scores, split.val, split.test, ks) for ks in kshots}
            metrics["kshot_seconds"] = time.perf_counter() - tk
        metrics["seconds"] = time.perf_counter() - tm
        out[method] = metrics
    return out


def run_job(data: str, protocol: str, seed: int, cfg: TrainConfig, methods: Sequence[str], embedder_kind: str | None,
            kshot: Sequence[int] = KSHOT) -> dict:
    """One (protocol, seed) job; runs in a worker process.

    An ``unseen`` job also scores the k-shot rows of every k in ``kshot`` (``kshot`` in the job:
    which episodes calibrated each task, and what was left to test).

    ``unseen-cv`` never reads the unseen split's test tasks: it runs the leave-tasks-out folds
    inside its training tasks and reports, per method, the mean over those folds of each summary
    metric (each fold's own numbers under ``folds``)."""
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    dataset = load_dataset(data).labelled().usable(cfg.features, cfg.default_timeout)  # the CLI reported what is left out
    embedder = dataset_embedder(dataset, embedder_kind)
    cfg = replace(cfg, seed=seed)
    if protocol == "unseen-cv":
        outer = make_split(dataset, "unseen", seed)
        folds = []
        for fold in inner_task_folds(outer):
            metrics = evaluate_methods(dataset, fold, cfg, methods, embedder)
            folds.append({"split": fold.summary(),
                          "methods": {m: {k: metrics[m][k] for k in SUMMARY_METRICS} for m in methods}})
        mean = {m: {k: float(np.nanmean([f["methods"][m][k] for f in folds])) for k in SUMMARY_METRICS}
                for m in methods}
        return {"protocol": protocol, "seed": seed, "split": outer.summary() | {"test": "not used"},
                "methods": mean, "folds": folds, "seconds": time.perf_counter() - t0}
    split = make_split(dataset, protocol, seed)
    kshots = [kshot_split(split.test, k, seed) for k in kshot] if protocol == "unseen" else []
    out = {"protocol": protocol, "seed": seed, "split": split.summary(),
           "methods": evaluate_methods(dataset, split, cfg, methods, embedder, kshots)}
    if kshots:
        out["kshot"] = {str(ks.k): ks.summary() for ks in kshots}
    out["labels"] = [int(e.failed) for e in split.test]
    out["tasks"] = [e.task_id for e in split.test]
    out["seconds"] = time.perf_counter() - t0
    return out


def run_benchmark(
    data: str | Path,
    seeds: Sequence[int] = (0, 1, 2),
    protocols: Sequence[str] = ("seen", "unseen"),
    methods: Sequence[str] = METHODS,
    cfg: TrainConfig = TrainConfig(),
    name: str | None = None,
    workers: int = 2,
    embedder: str | None = None,
    progress: bool = True,
    kshot: Sequence[int] = KSHOT,
) -> dict:
    jobs = [(p, s) for p in protocols for s in seeds]
    t0 = time.perf_counter()
    results: list[dict] = []
    with progress_bar(total=len(jobs), desc="bench", unit="job", quiet=not progress) as bar:
        def done(r: dict) -> None:
            results.append(r)
            bar.update(1)
            if progress:  # each job's figures as it finishes (above the bar on a terminal)
                bar.write(f"  {r['protocol']:>6} seed {r['seed']}: "
                          + "  ".join(f"{m} {r['methods'][m]['q25_auc']:.3f}" for m in methods)
                          + f"  ({r['seconds']:.0f}s)", file=sys.stdout)

        if workers > 1:
            with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
                futures = [pool.submit(run_job, str(data), p, s, cfg, methods, embedder, kshot) for p, s in jobs]
                for fut in futures:
                    done(fut.result())
        else:
            for p, s in jobs:
                done(run_job(str(data), p, s, cfg, methods, embedder, kshot))
    summary: dict = {}
    paired: dict = {}
    for p in protocols:
        summary[p] = {}
        for m in methods:
            per = [r for r in results if r["protocol"] == p]
            summary[p][m] = {
                k: {"mean": float(np.mean([r["methods"][m][k] for r in per])),
                    "per_seed": [float(r["methods"][m][k]) for r in per]}
                for k in SUMMARY_METRICS
            }
        if all(m in methods for m in PAIRED):
            paired[p] = {k: paired_difference(summary[p][PAIRED[0]][k]["per_seed"], summary[p][PAIRED[1]][k]["per_seed"])
                         for k in PAIRED_METRICS}
    unseen = [r for r in results if r["protocol"] == "unseen" and "kshot" in r]
    return {
        "benchmark": name or Path(data).name,
        "q": 0.25,
        "seeds": list(seeds),
        "results": summary,
        # per protocol and metric: ActProbe - STAC-Single per seed, bootstrap 95 % CI over seeds
        "paired": paired,
        # unseen protocol, per k and method: global vs k-shot tau on the same reduced test sets
        "kshot": summarise_kshot(unseen, methods, kshot) if unseen else {},
        "config": cfg.to_dict(),
        "wall_seconds": time.perf_counter() - t0,
        "jobs": results,
    }


def summarise_kshot(jobs: Sequence[dict], methods: Sequence[str], kshot: Sequence[int]) -> dict:
    """str(k) -> the reduced test sets' sizes, how many tasks were k-shot calibrated per seed, and
    per method the q25-AUC of the reduced test sets and, under ``global`` and ``kshot``, each
    alert-rule figure's mean over seeds (NaN-aware: a seed whose reduced test set has no success
    has no false-alert rate) and per-seed values; ``paired``: k-shot - global per seed with its
    bootstrap 95 % interval (seeds where both are defined)."""
    jobs = sorted(jobs, key=lambda r: r["seed"])
    out: dict = {}
    for k in map(str, kshot):
        per_method = {}
        for m in methods:
            rows = [r["methods"][m]["kshot"][k] for r in jobs]
            entry = {key: _seed_stat([row[key] for row in rows]) for key in ("q25_auc", "q25_auc_task_mean")}
            for rule in ("global", "kshot"):
                entry[rule] = {key: _seed_stat([row[rule][key] for row in rows]) for key in KSHOT_RULE_METRICS}
            entry["paired"] = {}
            for key in KSHOT_RULE_METRICS:
                a, b = np.array(entry["kshot"][key]["per_seed"]), np.array(entry["global"][key]["per_seed"])
                ok = np.isfinite(a) & np.isfinite(b)
                if ok.any():
                    entry["paired"][key] = paired_difference(a[ok], b[ok])
            per_method[m] = entry
        out[k] = {"test_episodes": [r["kshot"][k]["test"]["episodes"] for r in jobs],
                  "calibrated_tasks": [len(r["kshot"][k]["calibration"]) for r in jobs],
                  "methods": per_method}
    return out


def _seed_stat(values: Sequence[float]) -> dict:
    v = np.asarray(values, dtype=np.float64)
    return {"mean": float(np.nanmean(v)) if np.isfinite(v).any() else float("nan"), "per_seed": [float(x) for x in v]}


def format_table(result: dict) -> str:
    lines = [f"benchmark {result['benchmark']}: q={result['q']} AUC (taskmax), mean over seeds {result['seeds']}"]
    width = max(22, 6 * len(result["seeds"]))
    header = (f"{'protocol':<9} {'method':<12} {'q25_auc':>8} {'per seed':<{width}} {'per-task':>8} {'q50_auc':>8} "
              f"{'ep_auc':>7} {'hypervol':>8}")
    lines += [header, "-" * len(header)]
    for p, methods in result["results"].items():
        for m, r in methods.items():
            per = " ".join(f"{v:.3f}" for v in r["q25_auc"]["per_seed"])
            lines.append(
                f"{p:<9} {m:<12} {r['q25_auc']['mean']:>8.3f} {per:<{width}} {r['q25_auc_task_mean']['mean']:>8.3f} "
                f"{r['q50_auc']['mean']:>8.3f} {r['ep_auc']['mean']:>7.3f} {r['hypervolume']['mean']:>8.3f}"
            )
        for k, d in result.get("paired", {}).get(p, {}).items():
            lines.append(
                f"{p:<9} {PAIRED[0]} - {PAIRED[1]} {k}: {d['mean']:+.3f} (95% CI {d['ci95'][0]:+.3f} to "
                f"{d['ci95'][1]:+.3f}), ahead on {d['ahead']}/{d['seeds']} seeds"
            )
    if result.get("kshot"):
        lines += ["", "unseen k-shot: k successes of each test task calibrate its own tau and leave the test set; "
                  "global tau on the same episodes (alpha 0.15; hypervolume over the sweep)"]
        header = (f"{'k':>3} {'method':<12} {'test eps':>8} {'q25_auc':>8} {'F1 glob/k':>13} {'T-det glob/k':>13} "
                  f"{'false al. glob/k':>16} {'hypervol glob/k':>15}")
        lines += [header, "-" * len(header)]
        for k, per in result["kshot"].items():
            for m, e in per["methods"].items():
                both = {key: f"{e['global'][key]['mean']:.3f}/{e['kshot'][key]['mean']:.3f}" for key in KSHOT_RULE_METRICS}
                lines.append(f"{k:>3} {m:<12} {np.mean(per['test_episodes']):>8.0f} {e['q25_auc']['mean']:>8.3f} "
                             f"{both['f1']:>13} {both['t_det']:>13} {both['false_alert_rate']:>16} "
                             f"{both['hypervolume']:>15}")
                d = e["paired"].get("f1")
                if d:
                    lines.append(f"{'':>3} {'':<12} F1 k-shot - global {d['mean']:+.3f} (95% CI {d['ci95'][0]:+.3f} "
                                 f"to {d['ci95'][1]:+.3f}), ahead on {d['ahead']}/{d['seeds']} seeds")
    lines.append(f"wall time {result['wall_seconds']:.0f} s")
    return "\n".join(lines)


