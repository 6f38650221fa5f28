"""The records of the offline pipeline: ``Episode`` and ``Dataset`` (the loaders that make them
are ``models/loaders.py``).

An ``Episode`` is what every part of the offline pipeline consumes, whatever produced it: the
reference release (only per-step TCE and ACM, ``rms_executed``, no raw chunks) or the sidecar's
MCAP logs and ``actprobe sim collect`` (raw chunks, strides, outcome).

When raw chunks are present, features are recomputed from them with the model's feature
variants (``models/features.py``); otherwise the stored per-step features are used and a model
asking for another ACM variant gets a clear error.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np

from ..clients.protocol import OUTCOMES
from .features import (FeatureConfig, first_non_finite_step, raw_episode_features, raw_features_of_episodes,
                       stack_features)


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

    def timeout_or(self, default_timeout: int | None) -> int | None:
        """The episode's own timeout T (sent at step 0), else the model's default."""
        return self.timeout if self.timeout is not None else default_timeout

    def features(self, config: FeatureConfig, default_timeout: int | None = None) -> np.ndarray:
        """Un-normalised (K, 3) features [TCE, ACM, time] under the model's variants."""
        if self.chunks is not None:
            try:
                tce, acm = raw_episode_features(self.chunks, self.strides, config.acm)
            except ValueError as exc:  # a chunk the features refuse: say whose
                raise ValueError(f"episode {self.episode_id}: {exc}") from None
        else:
            if self.acm_variant != config.acm:
                raise ValueError(
                    f"episode {self.episode_id} stores ACM as {self.acm_variant!r} and has no raw chunks; "
                    f"it cannot give the {config.acm!r} variant"
                )
            tce, acm = self.tce, self.acm
        return stack_features(tce, acm, config, self.timeout_or(default_timeout))


def episodes_features(episodes: Sequence[Episode], config: FeatureConfig,
                      default_timeout: int | None = None) -> list[np.ndarray]:
    """``[e.features(config, default_timeout) for e in episodes]``, the same values and errors,
    with the raw chunks of all episodes computed together (``features.raw_features_of_episodes``:
    per-episode numpy calls were most of the features' time on large logs)."""
    out = _features_or_errors(episodes, config, default_timeout)
    for f in out:
        if isinstance(f, str):
            raise ValueError(f)
    return out


def _features_or_errors(episodes: Sequence[Episode], config: FeatureConfig,
                        default_timeout: int | None) -> list:
    """``episodes_features``, with each episode's ValueError as its message in its place."""
    raw = [i for i, e in enumerate(episodes) if e.chunks is not None]
    computed: list = [None] * len(episodes)
    for i, r in zip(raw, raw_features_of_episodes([(episodes[i].chunks, episodes[i].strides) for i in raw], config.acm)):
        computed[i] = r
    out: list = []
    for e, r in zip(episodes, computed):
        try:
            if r is None:
                out.append(e.features(config, default_timeout))  # stored features, or a chunk it refuses
            else:
                out.append(stack_features(r[0], r[1], config, e.timeout_or(default_timeout)))
        except ValueError as exc:
            out.append(str(exc))
    return out


class DatasetError(ValueError):
    """A dataset that cannot be read as a whole (its embedding table or instructions file is
    damaged, say): the commands say so in one line."""


@dataclass(frozen=True)
class LeftOut:
    """An episode of the source data that the pipeline cannot use, and why (a line that is not
    JSON, missing steps, a chunk with NaN, ...). One bad episode in a thousand is left out and
    reported, rather than stopping a training run (``--strict`` makes it an error instead)."""

    episode_id: str
    source: str
    reason: str
    outcome: str | None = None  # when known: ``Dataset.labelled`` keeps only the labelled ones (and the unknown)

    def to_dict(self) -> dict:
        return {"episode": self.episode_id, "source": self.source, "reason": self.reason, "outcome": self.outcome}


@dataclass
class Dataset:
    """Episodes plus the table of task embeddings they refer to (task_id -> vector), and the
    episodes of the source that were left out (``left_out``: the loader's and ``usable``'s)."""

    name: str
    episodes: list[Episode]
    embeddings: dict[str, np.ndarray] = field(default_factory=dict)
    instructions: dict[str, str] = field(default_factory=dict)
    left_out: list[LeftOut] = field(default_factory=list)
    # (file, why) of log files read only in part: damage the readers stop at (``salvage.stopped_at_damage``)
    unread: list[tuple[str, str]] = field(default_factory=list)
    # what the MCAP reader left out of the logs, kind -> count (``LoggedEpisodes.left_out``: chunks
    # after a missing step, episodes without chunks, ...): an episode cut at a gap is kept up to it
    log_drops: dict[str, int] = field(default_factory=dict)

    @property
    def task_ids(self) -> list[str]:
        return sorted({e.task_id for e in self.episodes})

    def labelled(self) -> "Dataset":
        """The episodes labelled success or failure; of those left out, the ones that would have
        been (or whose outcome is not known): an aborted episode left out is no loss to training."""
        left = [x for x in self.left_out if x.outcome in (None, "success", "failure")]
        return Dataset(self.name, [e for e in self.episodes if e.labelled], self.embeddings, self.instructions, left,
                       self.unread, self.log_drops)

    def subset(self, episodes: Iterable[Episode]) -> "Dataset":
        return Dataset(self.name, list(episodes), self.embeddings, self.instructions, self.left_out, self.unread,
                       self.log_drops)

    def usable(self, config: FeatureConfig, default_timeout: int | None = None) -> "Dataset":
        """The episodes whose features under ``config`` compute and are finite; the others join
        ``left_out`` with the reason (the features' own error, so there is one definition of a
        usable chunk: ``features.check_chunk`` and the formulas). The values computed here are
        not kept: features are computed again where they are used, on the splits."""
        kept, left = [], list(self.left_out)
        with np.errstate(over="ignore", invalid="ignore"):  # what overflows is reported below, once
            features = _features_or_errors(self.episodes, config, default_timeout)
        for e, f in zip(self.episodes, features):
            if isinstance(f, str):
                left.append(LeftOut(e.episode_id, e.source, f.removeprefix(f"episode {e.episode_id}: "), e.outcome))
            elif not len(f):
                left.append(LeftOut(e.episode_id, e.source, "no steps", e.outcome))
            elif (step := first_non_finite_step(f)) is not None:
                left.append(LeftOut(e.episode_id, e.source, f"its features are not finite from step {step} "
                                                             "(actions or stored features too large, NaN or Inf)", e.outcome))
            else:
                kept.append(e)
        return Dataset(self.name, kept, self.embeddings, self.instructions, left, self.unread, self.log_drops)

    def summary(self) -> dict:
        eps = self.episodes
        return {
            "name": self.name,
            "episodes": len(eps),
            "failures": sum(e.failed for e in eps),
            "successes": sum(e.outcome == "success" for e in eps),
            "tasks": self.task_ids,
        }
