"""Loaders: every dataset the product reads, turned into a ``Dataset`` (``models/dataset.py``).

- the reference release layout (``metrics_logs/*.jsonl`` + ``task_embeddings.npz``);
- the sidecar's MCAP logs and ``actprobe sim collect`` output, read as episodes by
  ``actprobe.logs.episodes`` (the log format's one home); here they only become ``Episode`` records.

``task_id`` of a logged episode is its task text, so the unseen-task protocol splits by
instruction; an episode that came with only an embedding gets ``embedding:<hash>``. A logged
dataset carries no embedding table: the embedder embeds the texts at training time.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import numpy as np

from .dataset import Dataset, Episode

log = logging.getLogger(__name__)


def load_dataset(path: str | Path) -> Dataset:
    """Any dataset the product knows: a reference-layout folder, or a folder/file of MCAP logs."""
    path = Path(path)
    if (path / "metrics_logs").is_dir():
        return load_reference_layout(path)
    if path.suffix == ".mcap" or (path.is_dir() and any(path.rglob("*.mcap"))):
        return load_mcap_dataset(path)
    raise FileNotFoundError(f"{path}: neither a reference-layout folder (metrics_logs/) nor MCAP logs")


def load_mcap_dataset(path: str | Path) -> Dataset:
    """Episodes of a .mcap file, or of all .mcap files under a folder (recursively); episodes
    with neither task text nor embedding are left out (nothing to condition the probe on)."""
    from ..logs.episodes import read_episodes  # the MCAP reader needs the server extra

    logged = read_episodes(path)
    episodes, no_task = [], 0
    for e in logged.episodes:
        if e.task is None and e.task_embedding is None:
            no_task += 1
            continue
        if e.task is not None:
            task_id = e.task
        else:
            task_id = "embedding:" + hashlib.sha1(e.task_embedding.tobytes()).hexdigest()[:12]
        episodes.append(
            Episode(
                episode_id=e.episode_id,
                task_id=task_id,
                task=e.task,
                outcome=e.outcome,
                source=e.source,
                chunks=e.chunks,
                strides=e.strides,
                timeout=e.timeout,
                embedding=e.task_embedding,
                meta=e.meta,
            )
        )
    if no_task:
        log.warning("MCAP logs: left out %d episodes with neither task text nor embedding", no_task)
    instructions = {e.task_id: e.task for e in episodes if e.task is not None}
    return Dataset(name=logged.name, episodes=episodes, instructions=instructions)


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
