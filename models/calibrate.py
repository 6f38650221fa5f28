"""Split conformal calibration of the alert threshold (DESIGN §3) and the alert rule.

The alert rule itself (the running max of p reaches tau) is the protocol's, ``clients.protocol.alerts``,
re-exported here: the sidecar's Python path, the offline pipeline, the log readers and the
simulated fleet decide "alert" through it (the compiled round applies the same rule in C, held
equal by its tests). The threshold comes from n held-out *successful* episodes' max scores S_i:
``tau = quantile(S, min(ceil((n + 1)(1 - alpha)) / n, 1))`` taken as the
ceil((n + 1)(1 - alpha))-th smallest score (no interpolation), which is what makes the
guarantee exact under exchangeability: a new successful episode alerts with probability at
most alpha, as long as alpha >= 1 / (n + 1) (see ``conformal_rank``).
"""

from __future__ import annotations

import math
from typing import Iterable, Mapping

import numpy as np

from ..clients.protocol import alerts, first_alert_step  # noqa: F401 (the alert rule, re-exported)

DEFAULT_ALPHA = 0.15
# The alpha values, from one source: the sweep of DESIGN §4, 20 values from 0.02 to 0.95.
#
# - SWEEP_ALPHAS, the sweep itself, is what the metrics use (``eval``, ``bench``: the F1/T-det
#   rows and their hypervolume). The values are linspace's, unrounded, as they always were, so
#   the metrics and their JSON are unchanged; 0.15 is not one of them, and adding it would add a
#   point to every sweep and change the hypervolume.
# - ALPHA_GRID, the calibration grid (the ``tau`` keys a model artifact stores), is the sweep
#   rounded to the 4 decimals of ``alpha_key`` plus the default operating point 0.15, which the
#   sidecar serves unless told otherwise: 21 values, the artifacts' keys as they always were.
SWEEP_ALPHAS = tuple(float(a) for a in np.linspace(0.02, 0.95, 20))
ALPHA_GRID = tuple(sorted({round(a, 4) for a in SWEEP_ALPHAS} | {DEFAULT_ALPHA}))


def conformal_tau(success_scores: Iterable[float], alpha: float) -> float:
    """Threshold at false-alert level alpha from the max scores of held-out successes."""
    s = np.asarray(list(success_scores), dtype=np.float64)
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    n = len(s)
    if n == 0:
        raise ValueError("conformal calibration needs at least one successful episode")
    return float(np.sort(s)[conformal_rank(n, alpha) - 1])


def conformal_rank(n: int, alpha: float) -> int:
    """k = min(ceil((n + 1)(1 - alpha)), n): tau is the k-th smallest of n scores.

    Computed as an integer rank, not through a float quantile level: ``(n + 1) * (1 - alpha)``
    and ``n * (k / n)`` pick up rounding errors (``20 * (1 - 0.95)`` is 1.0000000000000009) that
    a ceil turns into the next rank. When k would exceed n (alpha < 1 / (n + 1)), tau is the
    largest score and the guarantee no longer holds: a new success then alerts with
    probability up to 1 / (n + 1) > alpha."""
    return max(1, min(math.ceil((n + 1) * (1.0 - alpha) - 1e-9), n))


def tau_by_alpha(success_scores: Iterable[float], alphas: Iterable[float] = ALPHA_GRID) -> dict[str, float]:
    """{alpha as text: tau} for the artifact (JSON keys must be strings)."""
    s = list(success_scores)
    return {alpha_key(a): conformal_tau(s, a) for a in alphas}


def alpha_key(alpha: float) -> str:
    return f"{float(alpha):.4f}"


def threshold(tau: Mapping[str, float], tau_per_task: Mapping[str, Mapping[str, float]], alpha: float,
              task: str | None = None) -> float:
    """The threshold rule, the one place it is decided: the task's own tau at ``alpha`` when the
    task was calibrated on its own successes (k-shot calibration, ``tau_per_task``: task text ->
    {alpha key: tau}), else the global tau. ``Probe.threshold`` and the k-shot rows of ``bench``
    both call it.

    A task's own tau comes from ``tau_by_alpha`` on its k successes, the same conformal rule as the
    global one; with few successes the rank saturates: tau is the largest of the k scores whenever
    ``k < 2 / alpha - 1`` (every k <= 12 at alpha 0.15), and the guarantee (a new success alerts
    with probability <= alpha) holds only from ``k >= 1 / alpha - 1`` (k >= 6 at 0.15); below that
    a new success alerts with probability up to 1 / (k + 1) (0.25 at k = 3)."""
    key = alpha_key(alpha)
    own = tau_per_task.get(task) if task is not None else None
    table, what = (own, f"task {task!r}") if own is not None else (tau, "this model")
    if key not in table:
        known = ", ".join(sorted(table))
        raise ValueError(f"alpha {alpha} was not calibrated for {what} (calibrated: {known})")
    return float(table[key])


