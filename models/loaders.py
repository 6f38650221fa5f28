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
import zipfile
from pathlib import Path
from typing import Iterator

import numpy as np

from .dataset import Dataset, DatasetError, Episode, LeftOut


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
    with neither task text nor embedding are left out (nothing to condition the probe on) and
    listed in ``left_out``."""
    from ..logs.episodes import read_episodes  # the MCAP reader needs the server extra

    logged = read_episodes(path)
    episodes, left_out = [], []
    for e in logged.episodes:
        if e.task is None and e.task_embedding is None:
            left_out.append(LeftOut(e.episode_id, e.source, "neither task text nor embedding (nothing to condition on)",
                                    e.outcome))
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
    instructions = {e.task_id: e.task for e in episodes if e.task is not None}
    return Dataset(name=logged.name, episodes=episodes, instructions=instructions, left_out=left_out,
                   unread=list(logged.unread), log_drops=dict(logged.left_out))


def _read_jsonl(path: Path) -> Iterator[tuple[int, dict | str]]:
    """(line number, row) per non-empty line; a line that is not a JSON object gives its problem
    as a string in place of the row (that episode is left out, not the file)."""
    with path.open("rb") as f:
        for n, raw in enumerate(f, 1):
            try:
                line = raw.decode("utf-8").strip()
            except UnicodeDecodeError as exc:
                yield n, f"not UTF-8 text ({exc.reason} at byte {exc.start})"
                continue
            if not line:
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError as exc:
                yield n, f"not valid JSON ({exc.msg})"
                continue
            except (ValueError, RecursionError) as exc:  # an integer of 4,300+ digits; nesting too deep
                yield n, f"not JSON the loader reads ({type(exc).__name__}: {str(exc)[:80]})"
                continue
            yield n, row if isinstance(row, dict) else f"not a JSON object but {type(row).__name__}"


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
        from .npz import check_embedding_table, load_npz_arrays

        try:
            z = load_npz_arrays(emb_path, ("task_ids", "embeddings"), optional=("instructions",))
            ids = [str(t) for t in z["task_ids"]]
            vecs = np.asarray(z["embeddings"], dtype=np.float32)
            check_embedding_table(vecs)
            if len(vecs) != len(ids):
                raise ValueError(f"embeddings of shape {vecs.shape} for {len(ids)} task ids")
            embeddings = {t: vecs[i] for i, t in enumerate(ids)}
            if "instructions" in z:
                instructions = {t: str(s) for t, s in zip(ids, z["instructions"])}
        except (OSError, ValueError, KeyError, TypeError, AttributeError, zipfile.BadZipFile) as exc:  # the whole
            # table (every episode needs it); TypeError/AttributeError: an .npy array, not an archive, under that name
            raise DatasetError(f"{emb_path}: not a task embedding table (task_ids, embeddings): {exc}") from None
    instr_path = folder / "task_instructions.json"
    if instr_path.exists():
        try:
            extra = json.loads(instr_path.read_bytes())
        except (UnicodeDecodeError, ValueError, RecursionError) as exc:  # also: 4,300+ digits, nesting too deep
            raise DatasetError(f"{instr_path}: not valid JSON ({exc})") from None
        if not isinstance(extra, dict) or not all(isinstance(v, str) for v in extra.values()):
            raise DatasetError(f"{instr_path}: not an object of task id -> instruction text")
        instructions.update(extra)

    episodes, left_out = [], []
    missing: dict[str, int] = {}  # task ids the table lacks -> lines
    first_seen: dict[str, str] = {}  # episode id -> the line that gave it
    for path in logs:
        for n, row in _read_jsonl(path):
            try:
                if isinstance(row, str):
                    raise ValueError(row)
                episode = _reference_episode(row, f"{path}:{n}", embeddings, instructions)
                if episode.episode_id in first_seen:  # a copied file: the same episode in train and test would
                    # inflate every figure (a helper's copy of one task file put 11 of 15 test episodes in train)
                    raise ValueError(f"the same task and episode id as {first_seen[episode.episode_id]}")
                first_seen[episode.episode_id] = episode.source
                episodes.append(episode)
            except _NoEmbedding as exc:  # the table's problem, not this line's: said once, below
                missing[exc.task] = missing.get(exc.task, 0) + 1
            except (KeyError, TypeError, ValueError, OverflowError) as exc:  # this line's episode, not the file
                reason = f"no {exc.args[0]!r} field" if isinstance(exc, KeyError) else str(exc)
                left_out.append(_left_out_line(row, path, n, reason))
    if missing:  # a stale table: training on the other tasks alone would be a silent surprise
        raise DatasetError(f"{emb_path}: no embedding for task ids {sorted(missing)} ({sum(missing.values())} lines "
                           f"use them; the table has {sorted(embeddings)})")
    return Dataset(name=folder.name, episodes=episodes, embeddings=embeddings, instructions=instructions,
                   left_out=left_out)


def _left_out_line(row: dict | str, path: Path, n: int, reason: str) -> LeftOut:
    """A line left out, named as its episode would have been (task/episode) when the line says."""
    if isinstance(row, dict) and "task_id" in row and "episode_id" in row:
        name = f"{row['task_id']}/{row['episode_id']}"
    else:
        name = f"{path.name}:{n}"
    success = row.get("success") if isinstance(row, dict) else None
    outcome = ("success" if success else "failure") if isinstance(success, bool) else None
    return LeftOut(name, f"{path}:{n}", reason, outcome)


def _reference_episode(row: dict, source: str, embeddings: dict[str, np.ndarray], instructions: dict[str, str]) -> Episode:
    """One JSONL row of the reference layout as an ``Episode`` whose source is ``file:line``
    (KeyError, TypeError or ValueError for a row that is not one)."""
    task_id = _task_key(row["task_id"], embeddings)
    steps = sorted(row["steps"], key=lambda s: s["t"])
    if [s["t"] for s in steps] != list(range(len(steps))):
        raise ValueError("missing or repeated steps")
    if row["success"] not in (True, False):  # 1 and 0 are True and False; "false" would have been a success
        raise ValueError(f"success must be true or false, got {row['success']!r}")
    return Episode(
        episode_id=f"{task_id}/{row['episode_id']}",
        task_id=task_id,
        task=row.get("task_description") or instructions.get(task_id),
        outcome="success" if row["success"] else "failure",
        source=source,
        tce=np.array([s["chunk_mse"] for s in steps], dtype=np.float64),
        acm=np.array([s["action_norm"] for s in steps], dtype=np.float64),
        acm_variant="rms_executed",
    )


class _NoEmbedding(ValueError):
    """A task id the dataset's embedding table lacks."""

    def __init__(self, task: str) -> None:
        super().__init__(f"task id {task!r} has no entry in task_embeddings.npz")
        self.task = task


def _task_key(raw: object, embeddings: dict[str, np.ndarray]) -> str:
    """Task ids in the JSONL may be ints (0) while the table says 'task_0': match them up."""
    key = str(raw)
    if key in embeddings or not embeddings:
        return key
    prefixed = f"task_{key}"
    if prefixed in embeddings:
        return prefixed
    raise _NoEmbedding(key)
