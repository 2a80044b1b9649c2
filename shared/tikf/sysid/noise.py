"""The measurement noise R of the instrument position, and making a covariance positive semi-definite."""

from __future__ import annotations

import numpy as np

from tikf.sysid.common import R_FLOOR, lagmat, lstsq


def psd(S: np.ndarray, jitter_rel: float = 1e-9, floor: float = 0.0) -> np.ndarray:
    """``S`` symmetrised, negative eigenvalues clipped, plus a small jitter on the diagonal."""
    S = 0.5 * (S + S.T)
    w, V = np.linalg.eigh(S)
    w = np.clip(w, 0.0, None)
    S = (V * w) @ V.T
    S = 0.5 * (S + S.T)
    jit = max(jitter_rel * float(np.trace(S)) / max(S.shape[0], 1), floor)
    return S + jit * np.eye(S.shape[0])


def mad_var(x: np.ndarray) -> np.ndarray:
    """Robust per-column variance, (1.4826 · median absolute deviation)²."""
    return (1.4826 * np.median(np.abs(x - np.median(x, axis=0)), axis=0)) ** 2


def measurement_noise(data: list[tuple[np.ndarray, np.ndarray]], lags: int = 5) -> np.ndarray:
    """Diagonal R of the PSM position from the high-frequency part of its increments, floored at (1 µm)².

    ``data`` holds (y, u) per trial. The output increments are regressed on the inputs u[k..k-lags+1] (a
    FIR, pooled over trials, samples with outlying residuals — e.g. clutch periods, where the master
    moves and the instrument does not — trimmed in three passes). White measurement noise v of variance
    σ² on y leaves the residual e[k] = w[k] + v[k] − v[k−1]; for an MA(1) residual
    var(e[k] − e[k−1]) − var(e[k] + e[k−1]) = −4 cov(e[k], e[k−1]) = 4σ², evaluated with robust (MAD)
    variances. On the synthetic generator this recovers its ``sensor_noise_m`` to about 1 %.
    """
    Phis, Ys = [], []
    for y, u in data:
        if len(y) >= lags + 3:
            Phis.append(lagmat(u[1:], range(lags), lags - 1))
            Ys.append(np.diff(y, axis=0)[lags - 1:])
    p = data[0][0].shape[1]
    if not Phis:
        return np.eye(p) * R_FLOOR
    Phi, Y = np.vstack(Phis), np.vstack(Ys)
    keep = np.ones(len(Y), bool)
    for _ in range(3):
        theta = lstsq(Phi[keep], Y[keep])
        E = Y - Phi @ theta
        scale = mad_var(E[keep])
        scale[scale <= 0] = 1e-300
        new = np.sum(E**2 / scale, axis=1) < 27.0  # (3 σ)² per axis, summed over 3 axes
        if new.sum() < max(10, len(Y) // 4) or np.array_equal(new, keep):
            break
        keep = new
    sums, diffs, off = [], [], 0
    for Y_ in Ys:
        e = E[off: off + len(Y_)]
        off += len(Y_)
        sums.append(e[1:] + e[:-1])
        diffs.append(e[1:] - e[:-1])
    var = (mad_var(np.vstack(diffs)) - mad_var(np.vstack(sums))) / 4.0
    return np.diag(np.maximum(var, R_FLOOR))
