"""The metrics: one fit-% formula whole-trial, in one pass and from running sums; the calibration figures."""

from __future__ import annotations

import numpy as np

from tikf.metrics import calibration, error_mm, fit_from_sums, fit_percent, scores


def _case(N=400, seed=4):
    rng = np.random.default_rng(seed)
    Z = np.cumsum(rng.standard_normal((N, 3)), axis=0) * 1e-3
    return Z, Z + 1e-4 * rng.standard_normal((N, 3))


def test_scores_are_the_metrics_bit_for_bit():
    """evaluate's one-pass scores equal fit_percent and error_mm exactly, constant-axis special cases included."""
    Z, Y = _case()
    den = np.linalg.norm(Z - Z.mean(axis=0), axis=0)
    assert scores(Z, den, Y) == (fit_percent(Z, Y), *error_mm(Z, Y))
    flat = Z.copy()
    flat[:, 1] = 0.25  # a constant axis: the fit's special cases
    den = np.linalg.norm(flat - flat.mean(axis=0), axis=0)
    for yhat in (flat, flat + 1e-3):
        assert scores(flat, den, yhat) == (fit_percent(flat, yhat), *error_mm(flat, yhat))


def test_fit_from_running_sums_equals_the_whole_trial_fit():
    """The monitor's O(1) fit % from Σy, Σy², Σ(y − ŷ)² equals fit_percent up to rounding."""
    Z, Y = _case()
    got = fit_from_sums(len(Z), Z.sum(axis=0), (Z * Z).sum(axis=0), ((Z - Y) ** 2).sum(axis=0))
    assert abs(got - fit_percent(Z, Y)) < 1e-6


def test_calibration_counts_errors_within_two_sigma_and_the_nees():
    """Coverage is the share of per-axis errors within ±2σ and NEES the mean of Σ e²/σ²; a normal error reported
    with its true variance covers about 95 % with NEES about 3."""
    y = np.zeros((4, 3))
    yhat = np.array([[0.1, 0, 0], [0.3, 0, 0], [0, 0, 0], [0, 0, 0]])
    cov, nees = calibration(y, yhat, np.full((4, 3), 0.01))
    assert cov == 11 / 12 and np.isclose(nees, (1 + 9) / 4)
    rng = np.random.default_rng(1)
    e = rng.standard_normal((200_000, 3)) * 0.5
    cov, nees = calibration(np.zeros_like(e), e, np.full_like(e, 0.25))
    assert abs(cov - 0.9545) < 0.003 and abs(nees - 3) < 0.03
