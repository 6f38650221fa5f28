"""Split conformal calibration: the threshold formula and its false-alert guarantee."""

import math

import numpy as np
import pytest

from actprobe.models.calibrate import ALPHA_GRID, alerts, conformal_tau, first_alert_step, tau_by_alpha


def test_tau_is_the_ceil_n_plus_1_one_minus_alpha_order_statistic():
    s = np.arange(1.0, 11.0)  # n = 10
    # ceil(11 * 0.85) = 10 -> the 10th smallest
    assert conformal_tau(s, 0.15) == 10.0
    # ceil(11 * 0.5) = 6 -> the 6th smallest
    assert conformal_tau(s, 0.5) == 6.0
    # level capped at 1 when n is small
    assert conformal_tau([0.2, 0.9], 0.05) == 0.9


def test_tau_rank_is_exact_where_float_arithmetic_rounds_up():
    # 29 * (15 / 29) = 15.000000000000002 and 20 * (1 - 0.95) = 1.0000000000000009: a float
    # quantile level or a plain ceil picks the next order statistic
    assert conformal_tau(np.arange(1.0, 30.0), 0.5) == 15.0  # n = 29: ceil(30 * 0.5) = 15
    assert conformal_tau(np.arange(1.0, 20.0), 0.95) == 1.0  # n = 19: ceil(20 * 0.05) = 1


def test_tau_is_the_exact_order_statistic_for_every_n_and_alpha_of_the_grid():
    from fractions import Fraction

    for n in range(1, 200):
        s = np.arange(1.0, n + 1.0)
        for a in ALPHA_GRID:
            exact = math.ceil((n + 1) * (1 - Fraction(str(a))))  # exact rational arithmetic
            assert conformal_tau(s, a) == float(min(max(exact, 1), n)), (n, a)


def test_calibration_without_successes_is_an_error():
    with pytest.raises(ValueError, match="at least one"):
        conformal_tau([], 0.1)


def test_false_alert_rate_of_held_out_successes_stays_within_binomial_tolerance_of_alpha():
    rng = np.random.default_rng(123)
    n_cal, n_test, trials = 60, 200, 200
    for alpha in (0.05, 0.15, 0.3):
        rates = []
        for _ in range(trials):
            scores = rng.beta(2, 5, size=n_cal + n_test)  # exchangeable successes
            tau = conformal_tau(scores[:n_cal], alpha)
            rates.append(np.mean(alerts(scores[n_cal:], tau)))
        mean_rate = float(np.mean(rates))
        # E[rate] <= alpha (exactly (n+1-k)/(n+1) for continuous scores); tolerance: 4 binomial sd
        sd = math.sqrt(alpha * (1 - alpha) / (n_test * trials))
        expected = (n_cal + 1 - math.ceil((n_cal + 1) * (1 - alpha))) / (n_cal + 1)
        assert mean_rate <= alpha + 4 * sd, (alpha, mean_rate)
        assert abs(mean_rate - expected) <= 4 * sd + 0.02, (alpha, mean_rate, expected)


def test_tau_grid_covers_the_sweep_and_the_default():
    taus = tau_by_alpha(np.linspace(0, 1, 50))
    assert "0.1500" in taus and len(taus) == len(ALPHA_GRID) >= 20
    values = [taus[k] for k in sorted(taus, key=float)]
    assert values == sorted(values, reverse=True)  # larger alpha, lower threshold


def test_first_alert_is_where_the_running_max_reaches_tau():
    assert first_alert_step(np.array([0.1, 0.6, 0.2, 0.9]), 0.5) == 1
    assert first_alert_step(np.array([0.1, 0.2]), 0.5) is None
    assert first_alert_step(np.array([0.5]), 0.5) == 0


def test_the_metrics_sweep_and_the_calibration_grid_come_from_one_sweep():
    from actprobe.models.calibrate import DEFAULT_ALPHA, SWEEP_ALPHAS

    # The metrics keep the 20 unrounded sweep values (so eval/bench JSON is what it was) ...
    assert SWEEP_ALPHAS == tuple(float(a) for a in np.linspace(0.02, 0.95, 20))
    # ... and the artifact's tau keys are that sweep rounded to its key precision, plus the default.
    assert ALPHA_GRID == tuple(sorted({round(a, 4) for a in SWEEP_ALPHAS} | {DEFAULT_ALPHA}))
    assert DEFAULT_ALPHA not in SWEEP_ALPHAS and len(ALPHA_GRID) == 21
