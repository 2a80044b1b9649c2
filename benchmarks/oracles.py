"""Reference filters written on filterpy, as one would without tikf: the baselines of ``tikf bench`` and the
oracles the tests check tikf's filters against (the same estimate at every tick to 1e-9)."""

from __future__ import annotations

import numpy as np
from filterpy.kalman import KalmanFilter


def filterpy_kf(ar, z0):
    """A filterpy KalmanFilter on the model arrays ``ar``, started at x = C⁺ z0 with P0."""
    kf = KalmanFilter(dim_x=ar.A.shape[0], dim_z=ar.C.shape[0], dim_u=ar.B.shape[1])
    kf.F, kf.B, kf.H, kf.Q, kf.R = ar.A, ar.B, ar.C, ar.Q, np.diag(ar.Rd)
    kf.x = (np.linalg.pinv(ar.C) @ z0).reshape(-1, 1)
    kf.P = ar.P0.copy()
    return kf


def filterpy_paper(ar, U, Z, z_sample, z_tick):
    """The paper's Algorithm 1 on filterpy: per tick k predict with u[k], then update with the measurement
    that arrived last at tick k, or (none arrived) the previous one again. Returns the position per tick."""
    N = len(Z)
    kf = filterpy_kf(ar, Z[0])
    Ucol, Zcol = U[:, :, None], Z[:, :, None]
    C = ar.C
    Y = np.empty((N, C.shape[0]))
    Y[0] = (C @ kf.x).ravel()
    z = Zcol[0]
    e, n_ev = 0, len(z_tick)
    while e < n_ev and z_tick[e] <= 0:
        e += 1
    predict, update = kf.predict, kf.update
    for k in range(1, N):
        while e < n_ev and z_tick[e] == k:
            z = Zcol[z_sample[e]]
            e += 1
        predict(u=Ucol[k])
        update(z)
        Y[k] = (C @ kf.x).ravel()
    return Y


class FilterpyDelayAware:
    """The delay-aware (out-of-sequence-correct) filter written on filterpy, as one would without tikf.

    It keeps the filterpy state (x, P) and the measurement of each of the last ``history`` steps. A late
    measurement is stored at the step it was taken; the filter goes back to the saved state before that
    step and re-runs predict (+ update where a measurement is held) up to now. Measurements older than the
    history, for future steps, for step 0 or duplicated are dropped, as :func:`tikf.filters.kernels.tikf_tick`
    does. The master stream is undelayed (the paper's experiment), so u[k] is known at tick k.
    """

    def __init__(self, ar, U, z0, history: int):
        self.kf = filterpy_kf(ar, z0)
        self.H = H = int(history)
        self.U = U[:, :, None]
        self.xs = [None] * H
        self.Ps = [None] * H
        self.zs = [None] * H
        self.xs[0], self.Ps[0] = self.kf.x.copy(), self.kf.P.copy()
        self.k = 0
        self.replayed = 0

    def tick(self, k: int, arrivals) -> None:
        """Advance to step ``k`` with ``arrivals``: (sample step, measurement column) that arrived by now."""
        H, kf, zs = self.H, self.kf, self.zs
        for i in range(self.k + 1, k + 1):
            zs[i % H] = None
        start = self.k + 1
        oldest = k - H + 2
        for j, z in arrivals:
            if j > k or j < oldest or j <= 0 or zs[j % H] is not None:
                continue
            zs[j % H] = z
            start = min(start, j)
        if start <= self.k:  # late data: back to the saved state before it
            kf.x = self.xs[(start - 1) % H].copy()
            kf.P = self.Ps[(start - 1) % H].copy()
            self.replayed += self.k + 1 - start
        for i in range(start, k + 1):
            kf.predict(u=self.U[i])
            z = zs[i % H]
            if z is not None:
                kf.update(z)
            self.xs[i % H] = kf.x.copy()
            self.Ps[i % H] = kf.P.copy()
        self.k = k


def filterpy_delay_aware(ar, U, Z, z_sample, z_tick, history: int):
    """:class:`FilterpyDelayAware` over a whole trial; the position it publishes at each tick, and the number
    of steps it re-ran."""
    N = len(Z)
    f = FilterpyDelayAware(ar, U, Z[0], history)
    Zcol = Z[:, :, None]
    C = ar.C
    Y = np.empty((N, C.shape[0]))
    Y[0] = (C @ f.kf.x).ravel()
    e, n_ev = 0, len(z_tick)
    while e < n_ev and z_tick[e] <= 0:
        e += 1
    for k in range(1, N):
        b = e
        while b < n_ev and z_tick[b] == k:
            b += 1
        f.tick(k, [(int(j), Zcol[j]) for j in z_sample[e:b]])
        e = b
        Y[k] = (C @ f.kf.x).ravel()
    return Y, f.replayed
