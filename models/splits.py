"""Seen-task and unseen-task protocols (DESIGN §4), seeded and reproducible.

Unseen-task: held-out tasks are drawn as the paper's code did, ``random.Random(seed + 1000)
.shuffle`` over the sorted task ids, taking the first ``round(0.3 * n_tasks)`` (3 of 10 for
π0+LIBERO, which gives task_4/5/7, task_2/6/9 and task_0/4/5 for seeds 0/1/2).

Choosing a recipe for unseen tasks uses ``inner_task_folds``: leave-tasks-out folds made from
an unseen split's *training* tasks only, so that no test task's label enters any choice
(``actprobe bench ... --protocols unseen-cv``).
"""

from __future__ import annotations

import random
from dataclasses import dataclass

import numpy as np

from .dataset import Dataset, Episode


@dataclass
class Split:
    protocol: str
    seed: int
    train: list[Episode]
    val: list[Episode]
    test: list[Episode]
    held_out_tasks: list[str]

    def summary(self) -> dict:
        def count(eps: list[Episode]) -> dict:
            return {"episodes": len(eps), "failures": sum(e.failed for e in eps)}

        return {
            "protocol": self.protocol,
            "seed": self.seed,
            "train": count(self.train),
            "val": count(self.val),
            "test": count(self.test),
            "held_out_tasks": self.held_out_tasks,
        }


def held_out_tasks(task_ids: list[str], seed: int, fraction: float = 0.3) -> list[str]:
    tasks = sorted(task_ids)
    random.Random(seed + 1000).shuffle(tasks)
    n = max(1, round(fraction * len(tasks)))
    return sorted(tasks[:n])


# Each protocol's stratified parts (train, val[, test]) as fractions of every (task, label) group.
FRACTIONS = {"seen": (0.70, 0.15, 0.15), "unseen": (0.70 / 0.85, 0.15 / 0.85), "deploy": (0.85, 0.15)}


def _bounds(n: int, fractions: tuple[float, ...]) -> np.ndarray:
    """Where a group of ``n`` episodes is cut into the parts (the last part takes the rest)."""
    bounds = np.round(np.cumsum(fractions) * n).astype(int)
    bounds[-1] = n
    return bounds


def _stratified(episodes: list[Episode], fractions: tuple[float, ...], rng: np.random.Generator) -> list[list[Episode]]:
    """Split each (task, label) group by the given fractions; the last part takes the rest."""
    parts: list[list[Episode]] = [[] for _ in fractions]
    groups: dict[tuple[str, bool], list[Episode]] = {}
    for e in episodes:
        groups.setdefault((e.task_id, e.failed), []).append(e)
    for key in sorted(groups):
        group = groups[key]
        order = rng.permutation(len(group))
        bounds = _bounds(len(group), fractions)
        start = 0
        for i, end in enumerate(bounds):
            parts[i].extend(group[j] for j in order[start:end])
            start = end
    return parts


def make_split(dataset: Dataset, protocol: str, seed: int) -> Split:
    episodes = [e for e in dataset.episodes if e.labelled]
    rng = np.random.default_rng(seed)
    if protocol == "seen":
        train, val, test = _stratified(episodes, FRACTIONS["seen"], rng)
        return Split("seen", seed, train, val, test, [])
    if protocol == "unseen":
        held = held_out_tasks(sorted({e.task_id for e in episodes}), seed)
        seen = [e for e in episodes if e.task_id not in held]
        test = [e for e in episodes if e.task_id in held]
        train, val = _stratified(seen, FRACTIONS["unseen"], rng)
        return Split("unseen", seed, train, val, test, held)
    if protocol == "deploy":
        # A model to ship: every labelled episode, 85/15 train/val (val selects and calibrates).
        train, val = _stratified(episodes, FRACTIONS["deploy"], rng)
        return Split("deploy", seed, train, val, [], [])
    raise ValueError(f"unknown protocol {protocol!r}; expected 'seen', 'unseen' or 'deploy'")


def too_little_data(split: Split) -> str | None:
    """Why ``split`` cannot train a probe, saying how many labelled episodes it takes; None when
    it can. Training selects on the validation q-AUC and calibrates on validation successes, so
    the training and the validation part each need a success and a failure; a part gets an
    episode of a (task, label) group only from a group of a certain size on."""
    lacking = [f"{label} in its {name} part" for name, part in (("training", split.train), ("validation", split.val))
               for label, present in (("success", any(e.outcome == "success" for e in part)),
                                      ("failure", any(e.failed for e in part))) if not present]
    if not lacking:
        return None
    if split.protocol == "unseen" and not (split.train or split.val):  # every task held out (one or two tasks)
        tasks = sorted({e.task_id for e in split.test})
        return (f"too few tasks for --split unseen: its {len(tasks)} task(s) ({', '.join(tasks)}) are all held out "
                f"for testing, which leaves none to train on; use --split seen, or data of more tasks")
    fractions = FRACTIONS[split.protocol]
    need = next(n for n in range(1, 1000) if min(np.diff(_bounds(n, fractions), prepend=0)[:2]) >= 1)
    labelled = split.train + split.val + split.test
    return (f"too little labelled data to train: {len(labelled)} episodes ({sum(e.outcome == 'success' for e in labelled)} "
            f"successes, {sum(e.failed for e in labelled)} failures) leave no {' and no '.join(lacking)}; "
            f"training needs a success and a failure in both, which takes at least {need} successes and "
            f"{need} failures of one task")


def inner_task_folds(split: Split, groups: int = 3) -> list[Split]:
    """Leave-tasks-out folds inside an unseen split's training tasks (its test tasks are never
    touched): the train+val tasks, shuffled with ``random.Random(seed + 2000)``, form ``groups``
    near-equal groups; each fold holds one group out whole as its test set and trains and
    validates on the split's own train/val episodes of the other tasks."""
    if split.protocol != "unseen":
        raise ValueError(f"inner task folds are made from an unseen-task split, not {split.protocol!r}")
    tasks = sorted({e.task_id for e in split.train + split.val})
    if len(tasks) < 2 * groups:
        raise ValueError(f"{len(tasks)} training tasks cannot form {groups} groups of at least two")
    random.Random(split.seed + 2000).shuffle(tasks)
    folds = []
    for group in np.array_split(np.array(tasks, dtype=object), groups):
        held = set(group)
        folds.append(Split(
            "unseen-cv",
            split.seed,
            [e for e in split.train if e.task_id not in held],
            [e for e in split.val if e.task_id not in held],
            [e for e in split.train + split.val if e.task_id in held],
            sorted(held),
        ))
    return folds
