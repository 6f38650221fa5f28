"""Offline scoring for users: a model artifact applied to recorded chunks, with the sidecar's
figures (per-chunk p, running max, the alert against the artifact's tau at an alpha).

``actprobe.load_probe(MODEL)`` returns an ``OfflineProbe``; ``score_episode(chunks, task=...)``
scores one episode, ``score_dataset(dataset)`` every episode of a ``Dataset``
(``models/loaders.load_dataset``: sidecar logs or the reference layout); ``actprobe score`` writes
them as JSONL or CSV. Nothing is computed here: features come from ``models/features.py``
(through ``dataset.Episode``), p from ``Probe.score`` (through ``evaluation.probe_scores``), the
alert from ``calibrate.alerts``, so these are the numbers training, eval and the sidecar use.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Iterable, Iterator, Sequence

import numpy as np

from .artifact import load_probe as load_artifact
from .calibrate import DEFAULT_ALPHA, alerts, first_alert_step
from .dataset import Dataset, Episode
from .embedders import Embedder, resolve
from .evaluation import probe_scores
from .probe import Probe
from .progress import progress_bar

BATCH = 256  # episodes per Probe.score call (and per progress step)


@dataclass(frozen=True)
class EpisodeScores:
    """One episode's figures: ``p``, ``p_max`` and ``alerted`` (the alert rule holds) per
    chunk; ``alert`` when the running max reaches ``tau`` (the artifact's tau at ``alpha``),
    first at ``alert_step``."""

    p: np.ndarray
    p_max: np.ndarray
    alerted: np.ndarray
    tau: float
    alpha: float
    alert: bool
    alert_step: int | None

    @classmethod
    def of(cls, p: np.ndarray, tau: float, alpha: float) -> "EpisodeScores":
        p = np.asarray(p, np.float64)
        p_max = np.maximum.accumulate(p) if p.size else p
        alerted = np.asarray(alerts(p_max, tau), bool).reshape(-1)
        return cls(p, p_max, alerted, float(tau), float(alpha), bool(alerted.any()), first_alert_step(p, tau))


class OfflineProbe:
    """A model artifact ready to score recorded episodes (torch, the server extra)."""

    def __init__(self, probe: Probe, embedder: Embedder, folder: str | Path) -> None:
        self.probe, self.embedder, self.folder = probe, embedder, Path(folder)

    @property
    def alphas(self) -> list[float]:
        """The alphas the artifact has a tau for."""
        return sorted(float(a) for a in self.probe.tau)

    def tau(self, alpha: float = DEFAULT_ALPHA, task: str | None = None) -> float:
        """The artifact's tau at ``alpha`` for an episode of ``task`` (its text): the task's own
        when ``calibrate --per-task`` gave it one, as the sidecar judges it, else the global one
        (ValueError naming the calibrated alphas when ``alpha`` is not one)."""
        return self.probe.threshold(alpha, task)

    def score_episode(self, chunks: Sequence[np.ndarray], task: str | None = None, *,
                      task_embedding: np.ndarray | None = None, stride: int | Sequence[int] = 1,
                      timeout: int | None = None, alpha: float = DEFAULT_ALPHA) -> EpisodeScores:
        """Score one episode's (H, D) chunks in order, as the sidecar would have: ``stride`` is
        the number of actions executed per chunk (one value, or one per chunk), ``timeout`` the
        episode budget T in chunks (models with the ``timeout`` time input), the task given by
        its text or its vector."""
        arrays = [np.asarray(c, np.float64) for c in chunks]
        if not arrays:
            raise ValueError("an episode needs at least one chunk")
        if any(a.ndim != 2 for a in arrays) or len({a.shape[1] for a in arrays}) != 1:
            raise ValueError(f"chunks must be (H, D) arrays with one D, got shapes {[a.shape for a in arrays][:5]}")
        strides = np.full(len(arrays), stride, np.int64) if np.ndim(stride) == 0 else np.asarray(stride, np.int64)
        if strides.shape != (len(arrays),) or (strides < 1).any():
            raise ValueError(f"stride must be >= 1, one value or one per chunk ({len(arrays)}), got {stride!r}")
        vector = resolve(self.embedder, task, task_embedding)
        episode = Episode("episode", task or "task", task, "unknown", "score_episode", chunks=arrays,
                          strides=strides, timeout=timeout, embedding=vector)
        tau = self.tau(alpha, task)
        p = probe_scores(self.probe, Dataset("score_episode", [episode]), [episode], self.embedder)[0]
        return EpisodeScores.of(p, tau, alpha)

    def score_dataset(self, dataset: Dataset, alpha: float = DEFAULT_ALPHA,
                      quiet: bool = False) -> Iterator[tuple[Episode, EpisodeScores]]:
        """Every episode of ``dataset`` with its scores, in order (a progress bar on a terminal
        unless ``quiet``). Task vectors as ``embeddings.embedding_matrix`` gives them: an episode's
        own; else, for a model with a text embedder, that embedder on the task text; else the
        dataset's table when it has the model's dimension (a table of another width is set
        aside); else a table embedder on the text."""
        self.tau(alpha)  # an alpha the artifact has no tau for is refused before any scoring
        table_dims = {int(np.asarray(v).size) for v in dataset.embeddings.values()}
        if table_dims and table_dims != {self.probe.embed_dim}:  # a table of another embedder
            dataset = Dataset(dataset.name, dataset.episodes, {}, dataset.instructions)
        episodes = dataset.episodes
        with progress_bar(total=len(episodes), desc="score", unit="episode", quiet=quiet) as bar:
            for start in range(0, len(episodes), BATCH):
                batch = episodes[start : start + BATCH]
                for episode, p in zip(batch, probe_scores(self.probe, dataset, batch, self.embedder)):
                    yield episode, EpisodeScores.of(p, self.tau(alpha, episode.task), alpha)
                bar.update(len(batch))


def load(model: str | Path) -> OfflineProbe:
    """The model artifact folder ``model`` as an ``OfflineProbe`` (ArtifactError if it is bad)."""
    probe, embedder = load_artifact(model)
    return OfflineProbe(probe, embedder, model)


# ---- output: one row per chunk, one per episode -----------------------------------------------
CHUNK_FIELDS = ("record", "episode", "task", "outcome", "step", "p", "p_max", "alert")
EPISODE_FIELDS = ("record", "episode", "task", "outcome", "steps", "p_max", "alert", "alert_step", "tau", "alpha")


def rows(scored: Iterable[tuple[Episode, EpisodeScores]]) -> Iterator[dict]:
    """Each episode's chunk rows (``record`` "chunk") then its summary row (``record`` "episode")."""
    for episode, s in scored:
        head = {"episode": episode.episode_id, "task": episode.task or episode.task_id, "outcome": episode.outcome}
        for k in range(len(s.p)):
            yield {"record": "chunk", **head, "step": k, "p": float(s.p[k]), "p_max": float(s.p_max[k]),
                   "alert": bool(s.alerted[k])}
        yield {"record": "episode", **head, "steps": len(s.p), "p_max": float(s.p_max[-1]) if len(s.p) else None,
               "alert": s.alert, "alert_step": s.alert_step, "tau": s.tau, "alpha": s.alpha}


def write_rows(records: Iterable[dict], out: IO[str], fmt: str) -> int:
    """Write ``rows`` as JSONL (one object per line) or CSV (one header, every field; a field a
    record does not have is empty); returns how many were written."""
    n = 0
    if fmt == "csv":
        writer = csv.DictWriter(out, fieldnames=list(dict.fromkeys(CHUNK_FIELDS + EPISODE_FIELDS)), restval="")
        writer.writeheader()
        for record in records:
            writer.writerow({k: ("" if v is None else _csv_text(v) if isinstance(v, str) else v) for k, v in record.items()})
            n += 1
    elif fmt == "jsonl":
        for record in records:
            out.write(json.dumps(record) + "\n")
            n += 1
    else:
        raise ValueError(f"unknown output format {fmt!r}; expected jsonl or csv")
    return n


# A text cell a spreadsheet would read as a formula: task texts and names are the clients' free
# text, and "=HYPERLINK(...)" in a task had gone into the CSV as it was (OWASP's "CSV injection").
_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def _csv_text(text: str) -> str:
    """``text`` as a CSV cell no spreadsheet runs: a leading ' when it starts like a formula."""
    return "'" + text if text.startswith(_FORMULA_START) else text


JSONL_SUFFIXES = (".jsonl", ".json", ".ndjson")


def output_format(path: str | Path | None) -> str:
    """csv for a ``.csv`` file; JSONL for ``.jsonl``, ``.json``, ``.ndjson``, a name with no
    suffix, stdout and what is not a regular file (``/dev/null``, a FIFO); any other suffix is an
    OutputError (``--out s.txt`` had silently written JSONL)."""
    from .outputs import OutputError

    if path is None or (Path(path).exists() and not Path(path).is_file()):
        return "jsonl"
    suffix = Path(path).suffix.lower()
    if not suffix:
        return "jsonl"
    if suffix == ".csv":
        return "csv"
    if suffix in JSONL_SUFFIXES:
        return "jsonl"
    raise OutputError(f"{path}: the format is chosen by the suffix, .csv or {', '.join(JSONL_SUFFIXES)}; got "
                      f"{suffix}")
