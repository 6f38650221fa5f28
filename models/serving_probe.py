"""The probe as the sidecar serves it, in numpy only: no torch anywhere on the serving path.

``models/probe.Probe`` (torch) stays the definition, for training and offline scoring. The
sidecar needs only its streaming side: the task's initial state, the batched step, the
normalisation, the feature variants and the taus. ``ServingProbe`` holds exactly that, loaded
straight from an artifact (``models/artifact.load_serving_probe``: model.json and the
safetensors weights through ``safetensors.numpy``), and runs the network through
``models/fast_step.FastStep``, the numpy evaluation of ``ProbeNet`` that ``Probe.step`` itself
uses up to 2,048 episodes per call. Why: importing torch held ~190 MB of the serving process,
which has to hold 100,000 open episodes in 500 MB (docs/performance.md, memory).

``StreamingProbe`` is what the two share and what the sidecar relies on (``threshold``,
``embed_dim``, ``hidden``, ``members``, ``net_config``, ``fast_step``, ``initial_state``,
``step``, plus the fields ``normalizer``, ``features``, ``tau``, ``tau_per_task``,
``default_timeout``, ``name``, ``version``), so an ``Engine`` serves either.
``tests/test_serving_probe.py`` holds a ``ServingProbe`` to the ``Probe`` of the same artifact.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .calibrate import DEFAULT_ALPHA
from .calibrate import threshold as threshold_rule
from .config import NetConfig
from .fast_step import FastStep
from .features import FeatureConfig, Normalizer


class StreamingProbe:
    """The serving surface of a probe (mixin): subclasses provide ``net_config``, ``members``,
    ``fast_step``, ``initial_state``, ``step`` and the fields listed in the module docstring."""

    tau: dict[str, float]
    tau_per_task: dict[str, dict[str, float]]

    @property
    def embed_dim(self) -> int:
        return self.net_config.embed_dim

    @property
    def hidden(self) -> int:
        return self.net_config.hidden

    def threshold(self, alpha: float = DEFAULT_ALPHA, task: str | None = None) -> float:
        """tau at ``alpha`` for an episode of ``task`` (its text): the task's own tau when the
        artifact has one for it, else the global one (``calibrate.threshold``, the one rule);
        ValueError when that alpha was not calibrated."""
        return threshold_rule(self.tau, self.tau_per_task, alpha, task)


@dataclass
class ServingProbe(StreamingProbe):
    """A probe artifact's streaming side in numpy (see the module docstring)."""

    fast_step: FastStep
    normalizer: Normalizer
    features: FeatureConfig
    embedder: dict  # the embedder spec (kind, dim, ...)
    tau: dict[str, float] = field(default_factory=dict)  # alpha key -> tau
    tau_per_task: dict[str, dict[str, float]] = field(default_factory=dict)  # task text -> {alpha key -> tau}
    default_timeout: int | None = None  # T used by the "timeout" time input when a sender gives none
    name: str = "actprobe"
    version: str = "0"
    # sha256 of the artifact's files (models/artifact.artifact_digest); "" when not loaded from one
    digest: str = ""
    info: dict = field(default_factory=dict)  # the rest of model.json

    @property
    def net_config(self) -> NetConfig:
        return self.fast_step.config

    @property
    def members(self) -> int:
        return self.fast_step.members

    def initial_state(self, embeddings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(h, c), each (M, B, hidden) float32, for B task embeddings (M ensemble members)."""
        return self.fast_step.initial_state(np.asarray(embeddings, np.float32).reshape(-1, self.embed_dim))

    def step(self, raw_features: np.ndarray, h: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One decision step for B episodes: un-normalised (B, 3) features and (M, B, hidden)
        states -> (p (B,) float64, h, c)."""
        return self.fast_step.step(self.normalizer(raw_features), h, c)
