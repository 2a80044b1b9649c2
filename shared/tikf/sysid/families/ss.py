"""SS: a linear state space by the subspace method N4SID on output increments, integrated to positions."""

from __future__ import annotations

import math

import numpy as np

from tikf.errors import ConfigError
from tikf.sysid.common import incr
from tikf.sysid.families.base import Family


class SS(Family):
    """Linear state space by N4SID on output increments, integrated to positions.

    Identified model (innovation form, increments d[k] = y[k] − y[k−1]):
        z[k+1] = Az z[k] + Bz u[k] + K e[k],   d[k] = Cz z[k] + Dz u[k] + e[k].
    Block Hankel matrices of ``horizon`` past and future blocks are built per trial (u and d scaled to
    unit RMS) and stacked; the oblique projection of the future increments along the future inputs onto
    the past data, O = Lw W_p, comes from one least-squares fit; the SVD of O (via its Gram matrix) gives
    the order (``order=None``: BIC of the one-step increment residual over 0..``max_order``) and the
    state map ẑ[k] = L · [u, d over k−horizon..k−1]. Cz, Dz and then Az, Bz follow by least squares on
    the state sequence (within trials). The position is the integral: exported state
    x[k] = [y[k]; ẑ[k+1]], A = [[I, Cz], [0, Az]], B = [[Dz], [Bz]], C = [I, 0].
    """

    family = "ss"
    exportable = True

    def __init__(self, order: int | None = None, horizon: int = 10, max_order: int | None = None,
                 max_rows: int = 200_000):
        super().__init__()
        if horizon < 1 or (order is not None and order < 0) or max_rows < 10:
            raise ConfigError(f"ss: bad horizon={horizon}, order={order} or max_rows={max_rows}")
        self.order, self.horizon, self.max_order, self.max_rows = order, int(horizon), max_order, int(max_rows)
        self.pad = self.horizon + 1

    def params(self):
        return {"order": getattr(self, "n", None), "order_requested": self.order, "horizon": self.horizon,
                "singular_values": getattr(self, "sv", [])[:12], "hankel_stride": getattr(self, "stride", None)}

    def _fit(self, data):
        i, p, m = self.horizon, self.p, self.m
        blocks = []
        for y, u in data:
            d, u1 = incr(y)[1:], u[1:]
            j = len(d) - 2 * i  # Hankel columns t = 0..j-1, each with a successor t+1 inside the trial
            if j >= 2:
                blocks.append((u1, d, j))
        if not blocks:
            raise ConfigError(f"ss: every training trial is shorter than {2 * i + 3} samples")
        if self.order is not None and self.order > i * p:
            raise ConfigError(f"ss: order {self.order} exceeds horizon·p = {i * p}")
        # at most max_rows Hankel columns: a stride keeps memory bounded on long (resampled) data
        self.stride = stride = max(1, math.ceil(sum(b[2] for b in blocks) / self.max_rows))
        su = np.sqrt(np.mean(np.vstack([b[0] for b in blocks]) ** 2, axis=0))
        sd = np.sqrt(np.mean(np.vstack([b[1] for b in blocks]) ** 2, axis=0))
        su[su == 0], sd[sd == 0] = 1.0, 1.0
        scale_w = np.r_[np.tile(1.0 / su, i), np.tile(1.0 / sd, i)]  # raw window -> scaled window

        def past(u1, d, t):  # raw past windows [u[t..t+i-1], d[t..t+i-1]] (rows t), state at t+i
            return np.hstack([u1[t + l] for l in range(i)] + [d[t + l] for l in range(i)])

        W0, W1, Uf, Df, Un, Dn = [], [], [], [], [], []
        for u1, d, j in blocks:
            t = np.arange(0, j, stride)
            W0.append(past(u1, d, t))
            W1.append(past(u1, d, t + 1))
            Uf.append(np.hstack([u1[t + i + l] / su for l in range(i)]))
            Df.append(np.hstack([d[t + i + l] / sd for l in range(i)]))
            Un.append(u1[t + i])
            Dn.append(d[t + i])
        W0, W1, Uf, Df, Un, Dn = (np.vstack(a) for a in (W0, W1, Uf, Df, Un, Dn))
        Wp = W0 * scale_w
        nw = Wp.shape[1]
        Lw = np.linalg.lstsq(np.hstack([Wp, Uf]), Df, rcond=None)[0][:nw]  # oblique projection O = Wp Lw
        O = Wp @ Lw
        w, U = np.linalg.eigh(O.T @ O / O.shape[0])
        order = np.argsort(w)[::-1]
        w, U = np.clip(w[order], 0.0, None), U[:, order]
        self.sv = [float(math.sqrt(x)) for x in w]
        nmax = min(self.max_order if self.max_order is not None else 3 * p, i * p)
        cands = [self.order] if self.order is not None else list(range(nmax + 1))
        Ntot = Dn.shape[0]
        # a relative floor on the residual covariance, so that exact (noise-free) data do not compare
        # round-off between orders: 1e-10 of the increments' variance
        floor = (1e-10 * float(np.mean(np.var(Dn, axis=0))) + 1e-300) * np.eye(p)
        best = None
        for n in cands:
            if n > 0 and w[n - 1] <= 1e-14 * max(w[0], 1e-300):
                break
            L = ((U[:, :n] / np.sqrt(w[:n])).T @ Lw.T) * scale_w  # state map on raw windows
            Z = W0 @ L.T
            Phi = np.hstack([Z, Un])
            CD = np.linalg.lstsq(Phi, Dn, rcond=None)[0]
            E = Dn - Phi @ CD
            logdet = np.linalg.slogdet(E.T @ E / Ntot + floor)[1]
            bic = Ntot * logdet + math.log(Ntot) * (n * (2 * p + m + n) + p * m)
            if best is None or bic < best[0]:
                best = (bic, n, L, Z, CD)
        _, n, L, Z, CD = best
        if n:  # rescale the states to metres: each state's RMS = the increments' RMS
            t = math.sqrt(float(np.mean(Dn**2))) / np.sqrt(np.mean(Z**2, axis=0))
            t[~np.isfinite(t)] = 1.0
            L, Z, CD = L * t[:, None], Z * t, np.vstack([CD[:n] / t[:, None], CD[n:]])
        self.n, self.L = n, L
        self.Cz, self.Dz = CD[:n].T, CD[n:].T
        if n:
            AB = np.linalg.lstsq(np.hstack([Z, Un]), W1 @ L.T, rcond=None)[0]
            self.Az, self.Bz = AB[:n].T, AB[n:].T
        else:
            self.Az, self.Bz = np.zeros((0, 0)), np.zeros((0, m))

    def _states(self, y_pad, u_pad, N):
        """ẑ[k] for the unpadded k = 0..N-1 from the padded rest-history signals."""
        i = self.horizon
        d = incr(y_pad)
        P = self.pad
        rows = np.arange(P, P + N)
        Wu = np.hstack([u_pad[rows - i + l] for l in range(i)])
        Wd = np.hstack([d[rows - i + l] for l in range(i)])
        return np.hstack([Wu, Wd]) @ self.L.T

    def predict_one_step(self, trial):
        y, u = self._pad(trial)
        N = len(trial)
        Z = self._states(y, u, N)
        return y[self.pad - 1:-1] + Z @ self.Cz.T + u[self.pad:] @ self.Dz.T

    def simulate(self, trial):
        y, u = self._pad(trial)
        un = u[self.pad:]
        if self.n == 0:
            return y[0] + np.cumsum(un @ self.Dz.T, axis=0)
        Z = self._states(y, u, 1)[0]  # the at-rest state (zero for increment inputs)
        Bu = un @ self.Bz.T
        Du = un @ self.Dz.T
        d = np.empty_like(Du)
        for k in range(un.shape[0]):
            d[k] = self.Cz @ Z + Du[k]
            Z = self.Az @ Z + Bu[k]
        return y[0] + np.cumsum(d, axis=0)

    def _linear_form(self):
        p, m, n, i = self.p, self.m, self.n, self.horizon
        A = np.zeros((p + n, p + n))
        A[:p, :p] = np.eye(p)
        A[:p, p:] = self.Cz
        A[p:, p:] = self.Az
        B = np.vstack([self.Dz, self.Bz])
        C = np.hstack([np.eye(p), np.zeros((p, n))])
        W = i
        M = np.zeros((p + n, (W + 1) * p + W * m))
        M[:p, :p] = np.eye(p)
        # ẑ[k+1] = L · [u[k-i+1..k], d[k-i+1..k]];  block l is time k-i+1+l = lag i-1-l
        for l in range(i):
            lag = i - 1 - l
            Lu = self.L[:, l * m:(l + 1) * m]
            Ld = self.L[:, i * m + l * p: i * m + (l + 1) * p]
            cu = (W + 1) * p + lag * m
            M[p:, cu: cu + m] += Lu
            M[p:, lag * p:(lag + 1) * p] += Ld  # d = y[lag] - y[lag+1]
            M[p:, (lag + 1) * p:(lag + 2) * p] -= Ld
        labels = ["y[k]"] + ([f"z[k+1] ({n} subspace states)"] if n else [])
        return A, B, C, M, W, labels
