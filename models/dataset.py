"""Episode records and the loaders that make them.

An ``Episode`` is what every part of the offline pipeline consumes, whatever produced it:

- the reference release (``metrics_logs/*.jsonl`` + ``task_embeddings.npz``), which carries only
  per-step TCE and ACM (``rms_executed``), no raw chunks;
- the sidecar's MCAP logs and ``actprobe sim collect`` (raw chunks, strides, outcome), loaded by
  ``actprobe.models.mcap_dataset``.

When raw chunks are present, features are recomputed from them with the model's feature
variants (``models/features.py``); otherwise the stored per-step features are used and a model
asking for another ACM variant gets a clear error.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from .features import FeatureConfig, raw_episode_features, stack_features

OUTCOMES = ("success", "failure", "unknown", "aborted")


@dataclass
class Episode:
    episode_id: str
    task_id: str  # key into the dataset's embedding table and the split unit of the unseen protocol
    task: str | None  # instruction text, if known
    outcome: str  # one of OUTCOMES; only success / failure are labelled
    source: str  # where it came from (file path, "sim:<robot>", ...)
    tce: np.ndarray | None = None  # (K,) stored features, when no raw chunks are kept
    acm: np.ndarray | None = None
    acm_variant: str | None = None  # which ACM the stored `acm` is
    chunks: list[np.ndarray] | None = None  # raw (H, D) chunks, one per decision step
    strides: np.ndarray | None = None  # (K,) stride s_k of each chunk
    timeout: int | None = None  # episode budget T in chunks, if the sender gave one
    embedding: np.ndarray | None = None  # a task embedding sent with the episode, if any
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.outcome not in OUTCOMES:
            raise ValueError(f"episode {self.episode_id}: outcome must be one of {OUTCOMES}, got {self.outcome!r}")

    @property
    def length(self) -> int:
        return len(self.chunks) if self.chunks is not None else len(self.tce)

    @property
    def labelled(self) -> bool:
        return self.outcome in ("success", "failure")

    @property
    def failed(self) -> bool:
        return self.outcome == "failure"

    def features(self, config: FeatureConfig, default_timeout: int | None = None) -> np.ndarray:
        """Un-normalised (K, 3) features [TCE, ACM, time] under the model's variants."""
        if self.chunks is not None:
            tce, acm = raw_episode_features(self.chunks, self.strides, config.acm)
        else:
            if self.acm_variant != config.acm:
                raise ValueError(
                    f"episode {self.episode_id} stores ACM as {self.acm_variant!r} and has no raw chunks; "
                    f"it cannot give the {config.acm!r} variant"
                )
            tce, acm = self.tce, self.acm
        timeout = self.timeout if self.timeout is not None else default_timeout
        return stack_features(tce, acm, config, timeout)


@dataclass
class Dataset:
    """Episodes plus the table of task embeddings they refer to (task_id -> vector)."""

    name: str
    episodes: list[Episode]
    embeddings: dict[str, np.ndarray] = field(default_factory=dict)
    instructions: dict[str, str] = field(default_factory=dict)

    @property
    def task_ids(self) -> list[str]:
        return sorted({e.task_id for e in self.episodes})

    def labelled(self) -> "Dataset":
        return Dataset(self.name, [e for e in self.episodes if e.labelled], self.embeddings, self.instructions)

    def subset(self, episodes: Iterable[Episode]) -> "Dataset":
        return Dataset(self.name, list(episodes), self.embeddings, self.instructions)

    def max_length(self) -> int:
        return max(e.length for e in self.episodes)

    def summary(self) -> dict:
        eps = self.episodes
        return {
            "name": self.name,
            "episodes": len(eps),
            "failures": sum(e.failed for e in eps),
            "successes": sum(e.outcome == "success" for e in eps),
            "tasks": self.task_ids,
        }


def _read_jsonl(path: Path) -> list[dict]:
    rows = []
    with path.open() as f:
        for n, line in enumerate(f, 1):
            line = line.strip()
            if not line:
                continue
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise ValueError(f"{path}:{n}: not valid JSON ({exc.msg})") from None
    return rows


def load_reference_layout(folder: str | Path) -> Dataset:
    """Load a folder laid out like the reference release, whatever its task names.

    ``metrics_logs/*.jsonl``: one episode per line with ``task_id``, ``task_description``,
    ``success``, ``steps: [{t, chunk_mse, action_norm}]``; ``task_embeddings.npz`` with
    ``task_ids``, ``embeddings`` (and optionally ``instructions``); optional
    ``task_instructions.json``.
    """
    folder = Path(folder)
    logs = sorted((folder / "metrics_logs").glob("*.jsonl"))
    if not logs:
        raise FileNotFoundError(f"{folder}: no metrics_logs/*.jsonl files")
    embeddings: dict[str, np.ndarray] = {}
    instructions: dict[str, str] = {}
    emb_path = folder / "task_embeddings.npz"
    if emb_path.exists():
        with np.load(emb_path, allow_pickle=False) as z:
            ids = [str(t) for t in z["task_ids"]]
            vecs = np.asarray(z["embeddings"], dtype=np.float32)
            embeddings = {t: vecs[i] for i, t in enumerate(ids)}
            if "instructions" in z:
                instructions = {t: str(s) for t, s in zip(ids, z["instructions"])}
    instr_path = folder / "task_instructions.json"
    if instr_path.exists():
        instructions.update(json.loads(instr_path.read_text()))

    episodes = []
    for path in logs:
        for row in _read_jsonl(path):
            task_id = _task_key(row["task_id"], embeddings)
            steps = sorted(row["steps"], key=lambda s: s["t"])
            if [s["t"] for s in steps] != list(range(len(steps))):
                raise ValueError(f"{path}: episode {row.get('episode_id')} has missing or repeated steps")
            episodes.append(
                Episode(
                    episode_id=f"{task_id}/{row['episode_id']}",
                    task_id=task_id,
                    task=row.get("task_description") or instructions.get(task_id),
                    outcome="success" if row["success"] else "failure",
                    source=str(path),
                    tce=np.array([s["chunk_mse"] for s in steps], dtype=np.float64),
                    acm=np.array([s["action_norm"] for s in steps], dtype=np.float64),
                    acm_variant="rms_executed",
                )
            )
    return Dataset(name=folder.name, episodes=episodes, embeddings=embeddings, instructions=instructions)


def _task_key(raw: object, embeddings: dict[str, np.ndarray]) -> str:
    """Task ids in the JSONL may be ints (0) while the table says 'task_0': match them up."""
    key = str(raw)
    if key in embeddings or not embeddings:
        return key
    prefixed = f"task_{key}"
    if prefixed in embeddings:
        return prefixed
    raise ValueError(f"task id {raw!r} has no entry in task_embeddings.npz (known: {sorted(embeddings)})")


def load_dataset(path: str | Path) -> Dataset:
    """Any dataset the product knows: a reference-layout folder, or a folder/file of MCAP logs."""
    path = Path(path)
    if (path / "metrics_logs").is_dir():
        return load_reference_layout(path)
    if path.suffix == ".mcap" or (path.is_dir() and any(path.rglob("*.mcap"))):
        from .mcap_dataset import load_mcap_dataset

        return load_mcap_dataset(path)
    raise FileNotFoundError(f"{path}: neither a reference-layout folder (metrics_logs/) nor MCAP logs")


def embedding_matrix(dataset: Dataset, episodes: Sequence[Episode], embedder=None) -> np.ndarray:
    """(N, E) task embeddings of the episodes: the episode's own vector, the dataset's table, or
    the embedder applied to the task text, in that order."""
    rows = []
    for e in episodes:
        if e.embedding is not None:
            rows.append(np.asarray(e.embedding, np.float32))
        elif e.task_id in dataset.embeddings:
            rows.append(dataset.embeddings[e.task_id])
        elif embedder is not None and e.task:
            rows.append(embedder.embed(e.task))
        else:
            raise ValueError(f"episode {e.episode_id}: no task embedding for task {e.task_id!r}")
    return np.stack(rows).astype(np.float32)
