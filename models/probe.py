"""The deployable probe: trained network(s), feature normalisation, feature variants, taus.

One ``Probe`` serves offline evaluation (``score``: whole episodes at once) and streaming
(``initial_state`` + ``step``: one chunk per episode, many episodes per call). Both paths run
the same weights through ``ProbeNet``; an ensemble averages member probabilities. The sidecar
serves the same artifact without torch (``models/serving_probe.ServingProbe``, the same
streaming surface, held equal to this class by ``tests/test_serving_probe.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch

from .calibrate import ALPHA_GRID, tau_by_alpha
from .fast_step import FastStep
from .features import FeatureConfig, Normalizer
from .network import NetConfig, ProbeNet
from .serving_probe import StreamingProbe


# Intra-op threads of Probe.score. The LSTM's steps are small matrix products (512 x 32 x 128):
# two threads meet at every step, which on 2 cores gained 1.4x when both were idle and lost
# 10-20x when another process held one (200,000 steps, 3 members: 0.58 s vs 0.80 s with one
# thread idle; 18 s vs 1-2 s with one core busy; docs/performance.md). The values are the same.
SCORE_THREADS = 1

# Batches up to this size step in numpy (measured faster than torch there; see fast_step.py).
FAST_STEP_MAX_BATCH = 2048


@dataclass
class Probe(StreamingProbe):
    nets: list[ProbeNet]
    normalizer: Normalizer
    features: FeatureConfig
    embedder: dict  # the embedder spec (kind, dim, ...)
    tau: dict[str, float] = field(default_factory=dict)  # alpha key -> tau
    # task text -> {alpha key -> tau}: tasks calibrated on their own successes (calibrate --per-task)
    tau_per_task: dict[str, dict[str, float]] = field(default_factory=dict)
    default_timeout: int | None = None  # T used by the "timeout" time input when a sender gives none
    name: str = "actprobe"
    version: str = "0"
    # sha256 of the artifact's files (models/artifact.artifact_digest); "" when not loaded from one
    digest: str = ""
    info: dict = field(default_factory=dict)  # training data, split, metrics (goes into model.json)

    def __post_init__(self) -> None:
        for net in self.nets:
            net.eval()
        self._fast: FastStep | None = None

    @property
    def net_config(self) -> NetConfig:
        return self.nets[0].config

    @property
    def members(self) -> int:
        return len(self.nets)

    @property
    def fast_step(self) -> FastStep:
        """The numpy copy of the nets (made at the first use; ``refresh_fast_step`` after
        changing their weights)."""
        if self._fast is None:
            self._fast = FastStep.from_nets(self.nets)
        return self._fast

    # ---- offline: whole episodes -------------------------------------------------------------
    @torch.no_grad()
    def score(self, features: Sequence[np.ndarray], embeddings: np.ndarray, batch: int = 512,
              threads: int | None = SCORE_THREADS) -> list[np.ndarray]:
        """Per-step failure probabilities of episodes given un-normalised (K, 3) features.

        Episodes are batched in order of length, so that a batch pads its episodes to about
        their own length (the LSTM only looks back: padding changes no value, it only costs
        time); the results come back in the episodes' order. torch runs with ``threads``
        intra-op threads meanwhile (None: as set), see ``SCORE_THREADS``."""
        if threads is None or threads == torch.get_num_threads():
            return self._score(features, embeddings, batch)
        before = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            return self._score(features, embeddings, batch)
        finally:
            torch.set_num_threads(before)

    def _score(self, features: Sequence[np.ndarray], embeddings: np.ndarray, batch: int) -> list[np.ndarray]:
        order = sorted(range(len(features)), key=lambda i: len(features[i]))
        emb_all = np.asarray(embeddings, np.float32)
        out: list = [None] * len(features)
        for start in range(0, len(order), batch):
            idx = order[start : start + batch]
            feats = [self.normalizer(features[i]) for i in idx]
            if not len(feats[-1]):  # episodes without a step (the longest of the batch has none)
                for i in idx:
                    out[i] = np.zeros(0)
                continue
            x, lengths = pad_features(feats)
            emb = torch.as_tensor(emb_all[idx])
            p = torch.stack([torch.sigmoid(net(x, emb)) for net in self.nets]).mean(0).numpy()
            for j, (i, L) in enumerate(zip(idx, lengths)):
                out[i] = p[j, :L].astype(np.float64)
        return out

    # ---- streaming: one chunk per episode ----------------------------------------------------
    @torch.no_grad()
    def initial_state(self, embeddings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(h, c), each (M, B, hidden) float32, for B task embeddings (M ensemble members)."""
        emb = torch.as_tensor(np.asarray(embeddings, np.float32).reshape(-1, self.embed_dim))
        hs, cs = zip(*(net.initial_state(emb) for net in self.nets))
        return torch.stack(hs).numpy(), torch.stack(cs).numpy()

    def step(
        self, raw_features: np.ndarray, h: np.ndarray, c: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One decision step for B episodes: un-normalised (B, 3) features and (M, B, hidden)
        states -> (p (B,), h, c).

        Up to ``FAST_STEP_MAX_BATCH`` episodes the step runs in numpy (``fast_step.FastStep``,
        the same arithmetic on the same weights, copied from the nets at the first call: call
        ``refresh_fast_step()`` after changing them); torch's per-call overhead dominates there.
        Larger batches run ``ProbeNet.step`` itself (``step_torch``)."""
        x = self.normalizer(raw_features)
        if len(x) <= FAST_STEP_MAX_BATCH:
            return self.fast_step.step(x, h, c)
        return self._step_torch(x, h, c)

    def refresh_fast_step(self) -> None:
        """Forget the numpy copy of the weights (after the nets' weights changed)."""
        self._fast = None

    def step_torch(
        self, raw_features: np.ndarray, h: np.ndarray, c: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``step`` through ``ProbeNet.step`` (torch) at any batch size."""
        return self._step_torch(self.normalizer(raw_features), h, c)

    @torch.no_grad()
    def _step_torch(self, normalised: np.ndarray, h: np.ndarray, c: np.ndarray):
        x = torch.as_tensor(normalised, dtype=torch.float32)
        ps, hs, cs = [], [], []
        for m, net in enumerate(self.nets):
            logit, h1, c1 = net.step(x, torch.as_tensor(h[m]), torch.as_tensor(c[m]))
            ps.append(torch.sigmoid(logit))
            hs.append(h1)
            cs.append(c1)
        return torch.stack(ps).mean(0).double().numpy(), torch.stack(hs).numpy(), torch.stack(cs).numpy()

    def calibrate(self, success_max_scores: Sequence[float], alphas: Sequence[float]) -> None:
        """tau(alpha) from held-out successes' max scores (the conformal rule of ``calibrate.py``)."""
        self.tau = tau_by_alpha(success_max_scores, alphas)

    def calibrate_task(self, task: str, success_max_scores: Sequence[float],
                       alphas: Sequence[float] = ALPHA_GRID) -> None:
        """The task's own tau(alpha) from its successes' max scores, by the same conformal rule
        (k-shot calibration of a new task); the global tau and the other tasks' are kept."""
        self.tau_per_task[task] = tau_by_alpha(success_max_scores, alphas)


def pad_features(feats: Sequence[np.ndarray]) -> tuple[torch.Tensor, list[int]]:
    lengths = [len(f) for f in feats]
    x = np.zeros((len(feats), max(lengths), feats[0].shape[1]), dtype=np.float32)
    for i, f in enumerate(feats):
        x[i, : len(f)] = f
    return torch.from_numpy(x), lengths
