"""NARX: the increment-form ARX regressors plus polynomial and random tanh terms (comparison only)."""

from __future__ import annotations

import math
from itertools import combinations_with_replacement

import numpy as np

from tikf.errors import ConfigError
from tikf.sysid.common import incr, lagmat, lstsq
from tikf.sysid.families.base import Family


class NARX(Family):
    """Nonlinear ARX (comparison only, not exportable): increment-form ARX regressors plus nonlinear terms.

    d[k] = θᵀ [d[k-1..k-na+1], u[k..k-nb+1], poly_degree(z[k]), tanh(W r[k] + c)],  z = [u[k], d[k-1]],
    all columns scaled to unit RMS and the nonlinear ones ridge-penalised (λ = ``ridge``·‖column‖²).
    ``hidden`` random tanh units (fixed ``seed``) are optional.
    """

    family = "narx"
    exportable = False

    def __init__(self, na: int = 2, nb: int = 2, degree: int = 2, hidden: int = 0, ridge: float = 1e-3,
                 seed: int = 0):
        super().__init__()
        if na < 1 or nb < 1 or degree < 1 or hidden < 0:
            raise ConfigError(f"narx: bad orders na={na} nb={nb} degree={degree} hidden={hidden}")
        self.na, self.nb, self.degree, self.hidden = int(na), int(nb), int(degree), int(hidden)
        self.ridge, self.seed = float(ridge), int(seed)
        self.pad = max(self.na, self.nb - 1, 1)

    def params(self):
        return {"na": self.na, "nb": self.nb, "degree": self.degree, "hidden": self.hidden,
                "ridge": self.ridge}

    def _features(self, dl: np.ndarray, ul: np.ndarray) -> np.ndarray:
        """Feature rows from lagged increments dl = d[k-1..] and inputs ul = u[k..]."""
        lin = np.hstack([dl, ul])
        z = np.hstack([ul[:, : self.m], dl[:, : self.p]]) / self._zscale
        cols = [lin] + [np.prod(z[:, idx], axis=2) for idx in self._combos]
        if self.hidden:
            cols.append(np.tanh((lin / self._lscale) @ self._Wh + self._ch))
        return np.hstack(cols)

    def _fit(self, data):
        na, nb, p, m = self.na, self.nb, self.p, self.m
        s = max(na, nb - 1)
        D, U, T = [], [], []
        for y, u in data:
            if len(y) <= s + 1:
                continue
            d = incr(y)
            D.append(lagmat(d, range(1, na), s))
            U.append(lagmat(u, range(nb), s))
            T.append(d[s:])
        if not D:
            raise ConfigError(f"narx: every training trial is shorter than {s + 2} samples")
        dl, ul, tgt = np.vstack(D), np.vstack(U), np.vstack(T)
        nz = m + (p if na > 1 else 0)
        self._combos = [np.array(list(combinations_with_replacement(range(nz), deg)), dtype=np.intp)
                        for deg in range(2, self.degree + 1)]
        zraw = np.hstack([ul[:, :m], dl[:, :p]])
        self._zscale = np.sqrt(np.mean(zraw**2, axis=0)) + 1e-300
        lin = np.hstack([dl, ul])
        self._lscale = np.sqrt(np.mean(lin**2, axis=0)) + 1e-300
        rng = np.random.default_rng(self.seed)
        self._Wh = rng.normal(0.0, 1.0 / math.sqrt(max(lin.shape[1], 1)), (lin.shape[1], self.hidden))
        self._ch = rng.uniform(-1.0, 1.0, self.hidden)
        Phi = self._features(dl, ul)
        nlin = lin.shape[1]
        pen = np.arange(Phi.shape[1]) >= nlin
        self._theta = lstsq(Phi, tgt, self.ridge, pen) if pen.any() else lstsq(Phi, tgt)

    def predict_one_step(self, trial):
        y, u = self._pad(trial)
        P = self.pad
        d = incr(y)
        Phi = self._features(lagmat(d, range(1, self.na), P), lagmat(u, range(self.nb), P))
        return y[P - 1:-1] + Phi @ self._theta

    def simulate(self, trial):
        y, u = self._pad(trial)
        P, na, p = self.pad, self.na, self.p
        ul = lagmat(u, range(self.nb), P)
        nd = p * (na - 1)
        th = self._theta
        th_d, th_u = th[:nd], th[nd: nd + ul.shape[1]]
        off = nd + ul.shape[1]
        th_nl = []
        for idx in self._combos:
            th_nl.append((idx, th[off: off + len(idx)]))
            off += len(idx)
        th_h = th[off:]
        lin_u = ul @ th_u  # the inputs' linear part, all samples at once
        uz = ul[:, : self.m] / self._zscale[: self.m]
        dzs = self._zscale[self.m:]
        dh = np.zeros(nd)  # simulated d[k-1..k-na+1], at rest
        yk = y[0].copy()
        out = np.empty((ul.shape[0], p))
        for k in range(ul.shape[0]):
            dk = lin_u[k] + dh @ th_d
            z = np.concatenate((uz[k], dh[:p] / dzs))
            for idx, t in th_nl:
                dk = dk + np.prod(z[idx], axis=1) @ t
            if self.hidden:
                lin = np.concatenate((dh, ul[k]))
                dk = dk + np.tanh((lin / self._lscale) @ self._Wh + self._ch) @ th_h
            yk = yk + dk
            out[k] = yk
            if nd:
                dh = np.concatenate((dk, dh[: nd - p]))
        return out
