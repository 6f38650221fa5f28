"""Synthetic action-chunk episodes (random walks) and a tiny probe trained on them: the fixtures of
the tests and the synthetic probe and payloads of the benchmarks.

A successful episode follows a smooth random-walk trajectory; each chunk is the next H actions
of that trajectory plus small noise, so consecutive chunks agree on their overlap (low TCE).
A failing episode's noise grows over time (the policy "loses the plot"), so its TCE rises.
numpy only at import; ``make_dataset`` and ``train_tiny_model`` need the server extras (models).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from ..models.dataset import Dataset

TASKS = {
    "task_0": "pick up the red block",
    "task_1": "open the top drawer",
    "task_2": "put the bowl on the plate",
}


def random_walk_episode(rng: np.random.Generator, steps: int = 40, horizon: int = 16, dim: int = 7,
                        stride: int = 8, fail: bool = False,
                        dtype: type | np.dtype = np.float32) -> list[np.ndarray]:
    """``steps`` chunks of shape (horizon, dim)."""
    length = steps * stride + horizon
    traj = np.cumsum(rng.normal(0.0, 0.05, (length, dim)), axis=0)
    chunks = []
    for k in range(steps):
        level = 0.01 + (0.3 * k / max(steps - 1, 1) if fail else 0.0)
        noise = rng.normal(0.0, level, (horizon, dim))
        chunks.append((traj[k * stride : k * stride + horizon] + noise).astype(dtype))
    return chunks


def task_table(dim: int = 8, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {t: rng.normal(0, 1, dim).astype(np.float32) for t in TASKS}


def make_dataset(n: int = 120, steps: int = 30, seed: int = 0, embed_dim: int = 8) -> Dataset:
    """An ``actprobe.models.dataset.Dataset`` of synthetic episodes (needs the server extras)."""
    from ..models.dataset import Dataset, Episode

    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n):
        task_id = f"task_{i % len(TASKS)}"
        fail = bool(i % 2)
        k = int(rng.integers(steps // 2, steps + 1))
        eps.append(Episode(episode_id=f"syn{i}", task_id=task_id, task=TASKS[task_id],
                           outcome="failure" if fail else "success", source="synthetic",
                           chunks=random_walk_episode(rng, k, fail=fail), strides=np.full(k, 8)))
    return Dataset("synthetic", eps, task_table(embed_dim, seed), dict(TASKS))


def train_tiny_model(folder: str | Path, epochs: int = 6, seed: int = 0) -> str | Path:
    """Train and save a small probe on synthetic episodes (a few seconds on one core)."""
    from ..models.artifact import save_probe
    from ..models.embedders import TableEmbedder
    from ..models.train import TrainConfig, train_probe

    ds = make_dataset(seed=seed)
    train = ds.episodes[:80]
    val = ds.episodes[80:]
    probe = train_probe(ds, train, val, TrainConfig(epochs=epochs, eval_every=2, seed=seed))
    probe.name, probe.version = "tiny-synthetic", "test"
    embedder = TableEmbedder(ds.embeddings, {text: tid for tid, text in TASKS.items()})
    save_probe(probe, folder, embedder)
    return folder
