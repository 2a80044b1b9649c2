"""ARX: full-matrix MIMO ARX by least squares, and the exported state-space layout it shares with TF."""

from __future__ import annotations

import numpy as np

from tikf.errors import ConfigError
from tikf.sysid.common import incr, lagmat, lstsq
from tikf.sysid.families.base import Family


def arx_layout(Alist, Blist, p: int, m: int):
    """State-space form of an ARX model in the exported layout.

    x[k] = [y[k]; y[k]-y[k-1]; …; y[k-na+2]-y[k-na+1]; u[k]; …; u[k-nb+2]] — position, recent output
    increments, recent inputs. Returns (A, B, C, M, W, labels).
    """
    na, nb = len(Alist), len(Blist)
    ny, nu = p * na, m * max(nb - 1, 0)
    ns = ny + nu
    As, Bs = np.zeros((ns, ns)), np.zeros((ns, m))
    for i in range(na):
        As[:p, i * p:(i + 1) * p] = Alist[i]
    for j in range(1, nb):
        As[:p, ny + (j - 1) * m: ny + j * m] = Blist[j]
    Bs[:p] = Blist[0]
    for i in range(1, na):
        As[i * p:(i + 1) * p, (i - 1) * p: i * p] = np.eye(p)
    if nb >= 2:
        Bs[ny: ny + m] = np.eye(m)
    for j in range(2, nb):
        As[ny + (j - 1) * m: ny + j * m, ny + (j - 2) * m: ny + (j - 1) * m] = np.eye(m)
    # stacked s = [y[k..k-na+1], u[k..k-nb+2]]  ->  x = T s (differences of consecutive outputs)
    T, Ti = np.eye(ns), np.eye(ns)
    for i in range(1, na):
        T[i * p:(i + 1) * p, (i - 1) * p: i * p] = np.eye(p)
        T[i * p:(i + 1) * p, i * p:(i + 1) * p] = -np.eye(p)
        Ti[i * p:(i + 1) * p, :p] = np.eye(p)
        for l in range(1, i + 1):
            Ti[i * p:(i + 1) * p, l * p:(l + 1) * p] = -np.eye(p)
    W = max(na - 1, nb - 1, 1)
    Ms = np.zeros((ns, (W + 1) * p + W * m))
    for i in range(na):
        Ms[i * p:(i + 1) * p, i * p:(i + 1) * p] = np.eye(p)
    for j in range(nb - 1):
        c = (W + 1) * p + j * m
        Ms[ny + j * m: ny + (j + 1) * m, c: c + m] = np.eye(m)
    C = np.zeros((p, ns))
    C[:, :p] = np.eye(p)
    labels = (["y[k]"] + [f"y[k-{i - 1}]-y[k-{i}]" for i in range(1, na)]
              + [f"u[k-{j}]" for j in range(nb - 1)])
    return T @ As @ Ti, T @ Bs, C, T @ Ms, W, labels


class ARX(Family):
    """MIMO ARX, y[k] = Σ_{i=1..na} A_i y[k-i] + Σ_{j=0..nb-1} B_j u[k-j] (full matrices), least squares.

    ``form="level"`` regresses the positions directly; ``form="increment"`` regresses d[k] on
    d[k-1..k-na+1] and u, i.e. the same ARX with the unit-root constraint Σ A_i = I (an integrator), which
    keeps free runs from leaking towards the coordinate origin. ``ridge`` is relative (λ·‖column‖²).
    """

    family = "arx"
    exportable = True

    def __init__(self, na: int = 2, nb: int = 2, ridge: float = 0.0, form: str = "increment"):
        super().__init__()
        if na < 1 or nb < 1:
            raise ConfigError(f"arx orders must be ≥ 1 (na={na}, nb={nb})")
        if form not in ("level", "increment"):
            raise ConfigError(f"arx form must be 'level' or 'increment', not {form!r}")
        self.na, self.nb, self.ridge, self.form = int(na), int(nb), float(ridge), form
        self.pad = max(self.na, self.nb - 1, 1)

    def params(self):
        return {"na": self.na, "nb": self.nb, "ridge": self.ridge, "form": self.form}

    def _fit(self, data):
        na, nb, p, m = self.na, self.nb, self.p, self.m
        s = max(na, nb - 1)
        Phis, Ys = [], []
        for y, u in data:
            if len(y) <= s + 1:
                continue
            if self.form == "level":
                Phis.append(np.hstack([lagmat(y, range(1, na + 1), s), lagmat(u, range(nb), s)]))
                Ys.append(y[s:])
            else:
                d = incr(y)
                Phis.append(np.hstack([lagmat(d, range(1, na), s), lagmat(u, range(nb), s)]))
                Ys.append(d[s:])
        if not Phis:
            raise ConfigError(f"arx: every training trial is shorter than {s + 2} samples")
        th = lstsq(np.vstack(Phis), np.vstack(Ys), self.ridge)
        if self.form == "level":
            A = [th[i * p:(i + 1) * p].T for i in range(na)]
            off = na * p
        else:
            At = [th[i * p:(i + 1) * p].T for i in range(na - 1)]
            A = [np.eye(p) + (At[0] if na > 1 else 0.0)]
            A += [At[i] - At[i - 1] for i in range(1, na - 1)]
            if na > 1:
                A.append(-At[na - 2])
            off = (na - 1) * p
        B = [th[off + j * m: off + (j + 1) * m].T for j in range(nb)]
        self.A, self.B = np.array(A), np.array(B)

    def predict_one_step(self, trial):
        y, u = self._pad(trial)
        P = self.pad
        yh = lagmat(u, range(self.nb), P) @ np.vstack([b.T for b in self.B])
        return yh + lagmat(y, range(1, self.na + 1), P) @ np.vstack([a.T for a in self.A])

    def simulate(self, trial):
        y, u = self._pad(trial)
        P, na = self.pad, self.na
        F = lagmat(u, range(self.nb), P) @ np.vstack([b.T for b in self.B])
        hist = [y[0].copy() for _ in range(na)]  # y[k-1], …, y[k-na]
        out = np.empty_like(F)
        A = list(self.A)
        for k in range(F.shape[0]):
            yk = F[k].copy()
            for i in range(na):
                yk += A[i] @ hist[i]
            hist.insert(0, yk)
            hist.pop()
            out[k] = yk
        return out

    def _linear_form(self):
        return arx_layout(list(self.A), list(self.B), self.p, self.m)
