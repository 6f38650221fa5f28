"""Training-free baselines (DESIGN §4), scored on the same features as the probe.

- STAC-Single: the running sum of TCE (disagreement of consecutive chunks on their overlap),
  the single-sample variant of STAC reproduced in the SAFE codebase.
- ACM-only: the action chunk magnitude itself.

Both give per-step scores; like the probe's p, the alert rule takes their running max and the
threshold is calibrated the same way on validation successes. The third baseline, the MLP-only
probe, is the probe's own network without the LSTM (``TrainConfig(use_lstm=False)``).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np


def stac_single(features: Sequence[np.ndarray]) -> list[np.ndarray]:
    return [np.cumsum(f[:, 0]) for f in features]


def acm_only(features: Sequence[np.ndarray]) -> list[np.ndarray]:
    return [np.asarray(f[:, 1], dtype=np.float64) for f in features]


SCORERS = {"stac_single": stac_single, "acm_only": acm_only}
