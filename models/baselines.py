"""Training-free baselines (DESIGN §4), scored on the same features as the probe.

- STAC-Single: the running sum of TCE (disagreement of consecutive chunks on their overlap),
  the single-sample variant of STAC reproduced in the SAFE codebase.
- ACM-only: the action chunk magnitude itself. Whether large or small chunks signal failure
  depends on the policy (on π0+LIBERO failing episodes emit *smaller* chunks), so its sign is
  the one fitted on the validation episodes, never on test.

Both give per-step scores; like the probe's p, the alert rule takes their running max and the
threshold is calibrated the same way on validation successes. The third baseline, the MLP-only
probe, is the probe's own network without the LSTM (``TrainConfig(use_lstm=False)``).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .metrics import roc_auc

BASELINES = ("stac_single", "acm_only")


def stac_single(features: Sequence[np.ndarray]) -> list[np.ndarray]:
    return [np.cumsum(f[:, 0]) for f in features]


def acm_only(features: Sequence[np.ndarray], sign: float = 1.0) -> list[np.ndarray]:
    return [sign * np.asarray(f[:, 1], dtype=np.float64) for f in features]


def baseline_scores(
    name: str, val_features: Sequence[np.ndarray], val_labels: Sequence[int], test_features: Sequence[np.ndarray]
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(validation scores, test scores) of a baseline; any fitted choice uses validation only."""
    if name == "stac_single":
        return stac_single(val_features), stac_single(test_features)
    if name == "acm_only":
        auc = roc_auc([float(np.max(s)) for s in acm_only(val_features)], val_labels)
        sign = -1.0 if auc < 0.5 else 1.0
        return acm_only(val_features, sign), acm_only(test_features, sign)
    raise ValueError(f"unknown baseline {name!r}; expected one of {BASELINES}")
