"""TF: per-output transfer functions with a common denominator, refined by output-error minimisation."""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import lfilter

from tikf.errors import ConfigError
from tikf.sysid.common import incr, lstsq
from tikf.sysid.families.arx import arx_layout
from tikf.sysid.families.base import Family


def _shift(x: np.ndarray, l: int) -> np.ndarray:
    """x[k-l] with zeros before the start (along axis 0)."""
    if l == 0:
        return x
    out = np.zeros_like(x)
    out[l:] = x[:-l]
    return out


class _OutputError:
    """Simulation error of one output's increments d_i = Σ_j (B_ij / F_i) u_j over segments, and its
    exact Jacobian (∂d̂/∂b_jl = q⁻ˡ u_j / F, ∂d̂/∂f_l = −q⁻ˡ d̂ / F); filters start at rest."""

    def __init__(self, segs, i: int, nf: int, nb: int, burn: int):
        self.segs, self.i, self.nf, self.nb, self.burn = segs, i, nf, nb, burn
        self._key = None

    def _eval(self, theta):
        key = theta.tobytes()
        if key == self._key:
            return
        nf, nb, burn = self.nf, self.nb, self.burn
        m = self.segs[0][0].shape[1]
        a = np.r_[1.0, theta[:nf]]
        b = theta[nf:].reshape(m, nb)
        res, jac = [], []
        for us, ds in self.segs:
            w = lfilter([1.0], a, us, axis=0)  # u_j / F
            Jb = np.stack([_shift(w, l) for l in range(nb)], 2).reshape(len(w), m * nb)
            dh = Jb @ b.reshape(-1)
            cols = [Jb]
            if nf:
                g = lfilter([1.0], a, dh)
                cols.insert(0, -np.stack([_shift(g, l) for l in range(1, nf + 1)], 1))
            res.append(ds[burn:, self.i] - dh[burn:])
            jac.append(-np.hstack(cols)[burn:])
        self._res, self._jac, self._key = np.concatenate(res), np.vstack(jac), key

    def residual(self, theta):
        self._eval(theta)
        return self._res

    def jacobian(self, theta):
        self._eval(theta)
        return self._jac


class TF(Family):
    """Per-output MISO transfer functions with a common denominator and an integrator.

    For output i:  (1 − q⁻¹) F_i(q) y_i[k] = Σ_j B_ij(q) u_j[k],  F_i = 1 + f_1 q⁻¹ + … + f_nf q⁻ⁿᶠ,
    B_ij = b_0 + … + b_{nb-1} q^{-(nb-1)}; i.e. the increment d_i = Σ_j (B_ij / F_i) u_j. The parameters are
    initialised by least squares (equation error, ARX) and refined by output-error minimisation of the
    simulated increments (``scipy.optimize.least_squares``) on a subsample: one segment from the middle of
    each training trial, ``oe_samples`` samples in all, filters started at rest with ``burn`` samples
    discarded. Minimising the error of simulated increments rather than integrated positions keeps the
    criterion free of the drift a clutched master leaves. Realised as a state space via the ARX layout
    (y[k] = −Σ a_il y_i[k-l] + Σ B u, with A_i(q) = (1 − q⁻¹) F_i(q); diagonal A matrices).
    """

    family = "tf"
    exportable = True

    def __init__(self, nf: int = 1, nb: int = 2, oe: bool = True, oe_samples: int = 20000, burn: int = 30):
        super().__init__()
        if nf < 0 or nb < 1:
            raise ConfigError(f"tf orders must be nf ≥ 0, nb ≥ 1 (nf={nf}, nb={nb})")
        self.nf, self.nb, self.oe = int(nf), int(nb), bool(oe)
        self.oe_samples, self.burn = int(oe_samples), int(burn)
        self.pad = max(self.nf + 1, self.nb - 1, 1)

    def params(self):
        return {"nf": self.nf, "nb": self.nb, "oe": self.oe, "oe_samples": self.oe_samples,
                "oe_improvement": getattr(self, "oe_improvement", None)}

    @staticmethod
    def _stable(f: np.ndarray) -> bool:
        return f.size == 0 or bool(np.all(np.abs(np.roots(np.r_[1.0, f])) < 1.0 - 1e-9))

    def _fit(self, data):
        nf, nb, p, m = self.nf, self.nb, self.p, self.m
        s = max(nf, nb - 1) + 1
        Dl, Ul, T = [], [], []
        for y, u in data:
            if len(y) <= s + 1:
                continue
            d = incr(y)
            if nf:
                Dl.append(np.stack([d[s - l: len(d) - l] for l in range(1, nf + 1)], 2))  # (n, p, nf)
            Ul.append(np.stack([u[s - l: len(u) - l] for l in range(nb)], 2))  # (n, m, nb)
            T.append(d[s:])
        if not T:
            raise ConfigError(f"tf: every training trial is shorter than {s + 2} samples")
        Ul_all, T_all = np.concatenate(Ul), np.concatenate(T)
        Dl_all = np.concatenate(Dl) if nf else None
        # subsample for the output-error refinement
        segs = []
        per = max(self.oe_samples // len(data), 4 * self.burn)
        for y, u in data:
            L = min(len(y) - 1, per + self.burn)
            if L <= self.burn + 1:
                continue
            a = 1 + (len(y) - 1 - L) // 2
            segs.append((u[a: a + L], incr(y)[a: a + L]))
        self.F = np.zeros((p, nf))
        self.Bc = np.zeros((p, m, nb))
        improvements = []
        for i in range(p):
            Phi = Ul_all.reshape(len(Ul_all), m * nb)
            if nf:
                Phi = np.hstack([-Dl_all[:, i, :], Phi])
            th0 = lstsq(Phi, T_all[:, i: i + 1])[:, 0]
            if not self._stable(th0[:nf]):
                r = np.roots(np.r_[1.0, th0[:nf]])
                r = np.where(np.abs(r) >= 1, 0.99 / np.conj(r), r)
                th0[:nf] = np.real(np.poly(r))[1:]
            th = th0
            if self.oe and segs:
                oe = _OutputError(segs, i, nf, nb, self.burn)
                c0 = float(np.sum(oe.residual(th0) ** 2))
                sol = least_squares(oe.residual, th0, jac=oe.jacobian, x_scale="jac", method="trf",
                                    max_nfev=100)
                if self._stable(sol.x[:nf]) and 2 * sol.cost <= c0:
                    th = sol.x
                    improvements.append(1.0 - 2 * sol.cost / c0 if c0 > 0 else 0.0)
            self.F[i] = th[:nf]
            self.Bc[i] = th[nf:].reshape(m, nb)
        self.oe_improvement = float(np.mean(improvements)) if improvements else 0.0

    def _fir(self, u_pad: np.ndarray) -> np.ndarray:
        """v_i[k] = Σ_j B_ij(q) u_j[k] for the unpadded rows."""
        P = self.pad
        Ul = np.stack([u_pad[P - l: len(u_pad) - l] for l in range(self.nb)], 2)  # (N, m, nb)
        return np.einsum("njl,ijl->ni", Ul, self.Bc)

    def predict_one_step(self, trial):
        y, u = self._pad(trial)
        P = self.pad
        d = incr(y)
        dh = self._fir(u)
        for l in range(1, self.nf + 1):
            dh -= d[P - l: len(d) - l] * self.F[:, l - 1]
        return y[P - 1:-1] + dh

    def simulate(self, trial):
        y, u = self._pad(trial)
        v = self._fir(u)
        d = np.column_stack([lfilter([1.0], np.r_[1.0, self.F[i]], v[:, i]) for i in range(self.p)])
        return y[0] + np.cumsum(d, axis=0)

    def _linear_form(self):
        p, m, na, nb = self.p, self.m, self.nf + 1, self.nb
        A = []
        a = np.array([np.convolve([1.0, -1.0], np.r_[1.0, self.F[i]]) for i in range(p)])  # (p, na+1)
        for l in range(1, na + 1):
            A.append(np.diag(-a[:, l]))
        B = [self.Bc[:, :, l] for l in range(nb)]
        return arx_layout(A, B, p, m)
