"""Accuracy metrics: MATLAB-style NRMSE fit %, RMSE and max error in mm, and the calibration of a reported spread
(2σ coverage, NEES). One fit-% formula (:func:`fit_from_norms`), used whole-trial and from running sums."""

from __future__ import annotations

import numpy as np


def fit_from_norms(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """Per-axis fit % = 100·(1 − ‖y − ŷ‖ / ‖y − mean(y)‖) from the two norms (100 when both are 0, −inf when only
    the truth is constant)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, 100.0 * (1.0 - num / den), np.where(num == 0, 100.0, -np.inf))


def fit_from_sums(n: int, sum_y: np.ndarray, sum_y2: np.ndarray, sse: np.ndarray) -> float:
    """The axis-averaged fit % from running sums over n samples: Σy, Σy², Σ(y − ŷ)² per axis (a live monitor's
    O(1) figure; equal to :func:`fit_percent` up to rounding)."""
    sst = np.maximum(sum_y2 - sum_y**2 / n, 0.0)
    return float(np.mean(fit_from_norms(np.sqrt(sse), np.sqrt(sst))))


def fit_percent_axes(y: np.ndarray, yhat: np.ndarray) -> np.ndarray:
    """Per-axis fit % over the samples (rows)."""
    y = np.asarray(y, dtype=float)
    yhat = np.asarray(yhat, dtype=float)
    if y.shape != yhat.shape:
        raise ValueError(f"truth {y.shape} and estimate {yhat.shape} differ in shape")
    return fit_from_norms(np.linalg.norm(y - yhat, axis=0), np.linalg.norm(y - y.mean(axis=0), axis=0))


def fit_percent(y: np.ndarray, yhat: np.ndarray) -> float:
    """The fit % averaged over the output axes (the paper's "estimation %")."""
    return float(np.mean(fit_percent_axes(y, yhat)))


def error_mm(y: np.ndarray, yhat: np.ndarray) -> tuple[float, float]:
    """(RMSE, max) of the Euclidean position error, in millimetres (inputs in metres)."""
    e = np.linalg.norm(np.asarray(y, float) - np.asarray(yhat, float), axis=1) * 1000.0
    return float(np.sqrt(np.mean(e**2))), float(np.max(e))


def scores(Z: np.ndarray, den: np.ndarray, Y: np.ndarray) -> tuple[float, float, float]:
    """(fit %, RMSE mm, max mm) of one estimate; bit for bit :func:`fit_percent` and :func:`error_mm`, with the
    error computed once and the truth's denominator ‖Z − mean(Z)‖ (per axis) given."""
    D = Z - Y
    S = D * D
    axes = fit_from_norms(np.sqrt(S.sum(axis=0)), den)
    e = np.sqrt(S[:, 0] + S[:, 1] + S[:, 2]) * 1000.0 if S.shape[1] == 3 else np.sqrt(S.sum(axis=1)) * 1000.0
    return float(np.mean(axes)), float(np.sqrt(np.mean(e**2))), float(np.max(e))


def calibration(y: np.ndarray, yhat: np.ndarray, var: np.ndarray) -> tuple[float, float]:
    """(share of per-axis errors within ±2σ, mean NEES Σ_axes e²/σ² per sample) of an estimate reporting the
    variance ``var`` per axis; a zero variance counts as a miss unless the error is zero too."""
    e2 = (np.asarray(y, float) - np.asarray(yhat, float)) ** 2
    v = np.asarray(var, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        nees = np.where(v > 0, e2 / v, np.where(e2 == 0, 0.0, np.inf)).sum(axis=1)
    return float(np.mean(e2 <= 4.0 * v)), float(np.mean(nees))


def summarize(values, confidence: float = 0.95) -> dict:
    """Mean and a normal-approximation confidence interval (t for small n) of a sample of values."""
    from scipy import stats

    v = np.asarray(list(values), dtype=float)
    n = v.size
    mean = float(v.mean()) if n else float("nan")
    if n < 2:
        return {"mean": mean, "lo": mean, "hi": mean, "n": int(n)}
    half = float(stats.t.ppf(0.5 + confidence / 2, n - 1) * v.std(ddof=1) / np.sqrt(n))
    return {"mean": mean, "lo": mean - half, "hi": mean + half, "n": int(n)}


def orientation_scores(R: np.ndarray, q: np.ndarray) -> tuple[float, float]:
    """(RMSE, max) in degrees of the geodesic error of estimates given as unit quaternions ``q`` (N, 4; w, x, y, z)
    against the true rotations ``R`` (N, 3, 3)."""
    from tikf import pose

    e = pose.geodesic_deg(pose.quat_to_rot(q), R)
    return float(np.sqrt(np.mean(e**2))), float(np.max(e))


def orientation_calibration(R: np.ndarray, q: np.ndarray, cov: np.ndarray) -> tuple[float, float]:
    """(share of per-tangent-axis errors within ±2σ, mean NEES eᵀ Σ⁻¹ e) of orientation estimates ``q`` (N, 4) with
    a covariance ``cov`` (N, 3, 3) on the estimate's tangent space, e = log(R̂ᵀ R)."""
    from tikf import pose

    e = pose.error(pose.quat_to_rot(q), R)
    var = np.diagonal(cov, axis1=1, axis2=2)
    inside = float(np.mean(e**2 <= 4.0 * var))
    try:
        nees = np.einsum("ni,ni->n", e, np.linalg.solve(cov, e[..., None])[..., 0])
    except np.linalg.LinAlgError:
        return inside, float("inf")
    return inside, float(np.mean(nees))


def scalar_scores(y: np.ndarray, yhat: np.ndarray, scale: float = 1.0) -> tuple[float, float]:
    """(RMSE, max) of |y − ŷ| × ``scale`` (e.g. radians → degrees)."""
    e = np.abs(np.asarray(y, float) - np.asarray(yhat, float)) * scale
    return float(np.sqrt(np.mean(e**2))), float(np.max(e))
