"""The monitor's scoring of one instrument: :class:`Instrument` keeps, per tick, the truth (position, orientation,
jaw — where the instrument is and where the commands sent will take it) and the estimator's estimates of it (now,
commanded, zoh, dr), in arrays grown with the trial clock, and running scores of every estimate of every component,
updated in O(1) when a tick has both. The live figures come from the running sums; the report's from the arrays
through :mod:`tikf.metrics` (the functions ``tikf.evaluate`` scores with offline).

Orientation: the truth is the row's rotation block projected on SO(3) (:func:`tikf.pose.project`), kept as a unit
quaternion (w, x, y, z), w ≥ 0; a block further than :data:`tikf.pose.ORTHO_TOL` from its projection is no rotation:
that tick's orientation is not scored (counted). The error of an estimate q̂ is e = log(R̂ᵀ R) on the estimate's
tangent space (radians), its size the geodesic angle; ±2σ coverage per tangent axis (|e_a| ≤ 2σ_a, σ_a² the
covariance diagonal) and NEES eᵀΣ⁻¹e. Jaw: the row's grip column (radians), the error ĵ − j.
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from tikf import pose
from tikf.metrics import (
    calibration,
    error_mm,
    fit_from_sums,
    fit_percent,
    orientation_calibration,
    orientation_scores,
    scalar_scores,
)

ARM_BLOCK = {"left": 0, "right": 19}  # start of an arm's 19 values in the 38 PSM values (JIGSAWS layout)
COMPONENTS = ("position", "orientation", "jaw")
ESTIMATES = ("now", "commanded", "zoh", "dr")  # the estimator's, then what a display without it would show
WITH_SPREAD = ("now", "commanded")  # the estimates with a covariance
# the histograms' bucket bounds (Prometheus ``le``): position errors (m); orientation and jaw errors (rad)
ERROR_BUCKETS_M = (0.0001, 0.00025, 0.0005, 0.001, 0.0015, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.02, 0.05)
ANGLE_BUCKETS_RAD = tuple(math.radians(d) for d in (0.1, 0.25, 0.5, 1, 2, 3, 5, 7.5, 10, 15, 20, 30, 45, 90))
DEG = 180.0 / math.pi
# bits of Instrument.present: which estimates (and spreads) a tick's estimate carried
Q_BIT = {e: 1 << i for i, e in enumerate(ESTIMATES)}
J_BIT = {e: 1 << (4 + i) for i, e in enumerate(ESTIMATES)}
QCOV_BIT = {"now": 1 << 8, "commanded": 1 << 9}
JVAR_BIT = {"now": 1 << 10, "commanded": 1 << 11}


def truth_of(est: str) -> str:
    """The truth an estimate is judged against: ``commanded`` against where the commands will take the instrument
    (``psm_commanded``), the others against where it is (``psm``)."""
    return "commanded" if est == "commanded" else "now"


def grown(a: np.ndarray, n: int) -> np.ndarray:
    """``a`` with its first axis grown to ``n`` (zeros appended)."""
    out = np.zeros((n, *a.shape[1:]), a.dtype)
    out[:a.shape[0]] = a
    return out


class Hist:
    """A histogram kept as observations come, O(log buckets) each: counts per bucket (upper bounds ``edges``,
    inclusive; the last bucket lies above them), their number and sum. Non-finite values are not counted."""

    def __init__(self, edges: tuple[float, ...]):
        self.edges = tuple(edges)
        self.counts = [0] * (len(self.edges) + 1)
        self.n, self.sum = 0, 0.0

    def add(self, v: float) -> None:
        if math.isfinite(v):
            self.counts[bisect.bisect_left(self.edges, v)] += 1
            self.n += 1
            self.sum += v

    def cumulative(self) -> list[tuple[float, int]]:
        """(upper bound, observations ≤ it) per bound, as Prometheus' buckets (``+Inf`` is ``n``)."""
        out, c = [], 0
        for edge, k in zip(self.edges, self.counts, strict=False):
            c += k
            out.append((edge, c))
        return out


# --- rotations, in plain Python for one tick (numpy's per-call cost is larger than the work) ---------------------
def quat_of(m) -> tuple[float, float, float, float]:
    """(w, x, y, z), w ≥ 0, of a rotation given as 9 row-major values (Shepperd's method: the largest of the four
    candidates), as :func:`tikf.pose.quat`."""
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m
    tr = m00 + m11 + m22
    i = max(range(4), key=(tr, m00, m11, m22).__getitem__)
    if i == 0:
        v = (1 + tr, m21 - m12, m02 - m20, m10 - m01)
    elif i == 1:
        v = (m21 - m12, 1 + 2 * m00 - tr, m01 + m10, m02 + m20)
    elif i == 2:
        v = (m02 - m20, m01 + m10, 1 + 2 * m11 - tr, m12 + m21)
    else:
        v = (m10 - m01, m02 + m20, m12 + m21, 1 + 2 * m22 - tr)
    s = 2.0 * math.sqrt(max(v[i], 1e-300))
    q = [c / s for c in v]
    n = math.sqrt(sum(c * c for c in q))
    sign = -1.0 if q[0] < 0 else 1.0
    return tuple(sign * c / n for c in q)


def tangent_error(q_est, q_true) -> tuple[tuple[float, float, float], float]:
    """(e, |e|): the error log(R̂ᵀ R) of the estimate ``q_est`` against ``q_true`` (both (w, x, y, z)) on the
    estimate's tangent space, and its size, the geodesic angle (radians, in [0, π])."""
    a0, a1, a2, a3 = q_est
    b0, b1, b2, b3 = q_true
    w = a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3  # conj(q̂) ⊗ q
    x = a0 * b1 - a1 * b0 - a2 * b3 + a3 * b2
    y = a0 * b2 + a1 * b3 - a2 * b0 - a3 * b1
    z = a0 * b3 - a1 * b2 + a2 * b1 - a3 * b0
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    th = 2.0 * math.atan2(s, w)
    k = th / s if s > 1e-12 else 2.0
    return (x * k, y * k, z * k), th


def nees3(e, c) -> float:
    """eᵀ C⁻¹ e of a 3-vector and a 3×3 matrix (9 row-major values); inf when C is singular."""
    a, b, cc, d, ee, f, g, h, i = c
    A, B, C = ee * i - f * h, -(d * i - f * g), d * h - ee * g  # cofactors: C⁻¹ = adj(C) / det
    det = a * A + b * B + cc * C
    if det == 0 or not math.isfinite(det):
        return math.inf
    inv = (A, -(b * i - cc * h), b * f - cc * ee, B, a * i - cc * g, -(a * f - cc * d), C, -(a * h - b * g),
           a * ee - b * d)
    x, y, z = e
    return (x * (inv[0] * x + inv[1] * y + inv[2] * z) + y * (inv[3] * x + inv[4] * y + inv[5] * z)
            + z * (inv[6] * x + inv[7] * y + inv[8] * z)) / det


def truth_quaternions(blocks: np.ndarray) -> tuple[list[tuple], list[bool]]:
    """The unit quaternions of rotation blocks (m, 3, 3) projected on SO(3), and whether each is a rotation at all
    (entries within ±2 — a rotation's are within ±1 —, within :data:`tikf.pose.ORTHO_TOL` of its projection); one
    projection for all of them (absurd blocks are not given to the SVD)."""
    ok = np.all(np.abs(blocks) <= 2.0, axis=(1, 2))
    B = np.where(ok[:, None, None], blocks, np.eye(3))
    P = pose.project(B)
    ok &= np.linalg.norm(B - P, axis=(1, 2)) <= pose.ORTHO_TOL
    return [quat_of(p) for p in P.reshape(-1, 9).tolist()], ok.tolist()


# --- running scores ---------------------------------------------------------------------------------------------
class PositionScore:
    """One position estimate against its truth: running sums (fit %, RMSE, max, ±2σ coverage per axis, NEES) and the
    histogram of the distances (m). Plain floats: a tick's three values cost less so than through numpy."""

    def __init__(self):
        self.n, self.sum, self.sum2, self.sse, self.emax = 0, [0.0] * 3, [0.0] * 3, [0.0] * 3, 0.0
        self.hits = self.axes = 0
        self.nees_sum = 0.0
        self.hist = Hist(ERROR_BUCKETS_M)

    def add(self, y, yhat, var=None) -> None:
        """One tick: the truth ``y`` and the estimate ``yhat`` (3 floats each), the estimate's variance per axis."""
        self.n += 1
        d2 = [(a - b) * (a - b) for a, b in zip(y, yhat, strict=True)]  # inf, never OverflowError, when absurd
        for i in range(3):
            self.sum[i] += y[i]
            self.sum2[i] += y[i] * y[i]
            self.sse[i] += d2[i]
        err = math.sqrt(d2[0] + d2[1] + d2[2])
        self.emax = max(self.emax, err)
        self.hist.add(err)
        if var is not None:
            self.axes += 3
            for d, v in zip(d2, var, strict=True):
                self.hits += d <= 4.0 * v
                self.nees_sum += d / v if v > 0 else (math.inf if d > 0 else 0.0)

    def live(self) -> dict:
        """fit %, RMSE and max error (mm) from the running sums."""
        if not self.n:
            return {"fit_percent": None, "rmse_mm": None, "max_error_mm": None}
        fit = fit_from_sums(self.n, np.array(self.sum), np.array(self.sum2), np.array(self.sse))
        return {"fit_percent": fit if self.n >= 2 else None, "rmse_mm": 1000.0 * math.sqrt(sum(self.sse) / self.n),
                "max_error_mm": 1000.0 * self.emax}

    def calibration(self) -> dict:
        return {"coverage_2sigma": self.hits / self.axes if self.axes else None,
                "nees": self.nees_sum / (self.axes / 3) if self.axes else None}


class AngleScore:
    """One orientation or jaw estimate against its truth: running sums of the error's size (rad; RMSE, max), ±2σ
    coverage per axis and NEES when the estimate has a spread, and the histogram of the sizes (rad)."""

    def __init__(self):
        self.n, self.sse, self.emax = 0, 0.0, 0.0
        self.hits = self.axes = self.n_nees = 0
        self.nees_sum = 0.0
        self.hist = Hist(ANGLE_BUCKETS_RAD)

    def add(self, size: float, e=None, var=None, nees: float = 0.0) -> None:
        self.n += 1
        self.sse += size * size
        self.emax = max(self.emax, size)
        self.hist.add(size)
        if var is not None:
            self.hits += sum(1 for x, v in zip(e, var, strict=True) if x * x <= 4.0 * v)
            self.axes += len(var)
            self.n_nees += 1
            self.nees_sum += nees

    def live(self, spread: bool) -> dict:
        out = {"n": self.n, "rmse_deg": DEG * math.sqrt(self.sse / self.n) if self.n else None,
               "max_deg": DEG * self.emax if self.n else None}
        if spread:
            out["coverage_2sigma"] = self.hits / self.axes if self.axes else None
            out["nees"] = self.nees_sum / self.n_nees if self.n_nees else None
        return out


def _scalar_nees(d: float, v: float) -> float:
    return d * d / v if v > 0 else (0.0 if d == 0 else math.inf)


class Instrument:
    """One instrument (``side``) of a trial: per tick its truth and the estimates of it (arrays grown by
    :meth:`grow`), and the running scores of every component and estimate (:attr:`scores`)."""

    def __init__(self, side: str):
        self.side = side
        b = ARM_BLOCK[side]
        self.pos_sl, self.rot_sl, self.jaw_i = slice(b, b + 3), slice(b + 3, b + 12), b + 18
        self.cap = 0

        def z(*shape, dtype=np.float64):
            return np.zeros((0, *shape), dtype)

        truths = ("now", "commanded")
        self.truth = {t: z(3) for t in truths}  # where it is / where the commands sent will take it (m)
        self.truth_q = {t: z(4) for t in truths}  # its orientation (projected), w ≥ 0
        self.truth_q_ok = {t: z(dtype=bool) for t in truths}  # the row's rotation block is a rotation
        self.truth_jaw = {t: z() for t in truths}  # rad
        self.has = z(dtype=bool)  # an estimate of this instrument came for the tick
        self.present = z(dtype=np.uint16)  # which orientation / jaw estimates and spreads it carried (*_BIT)
        self.pos = {e: z(3) for e in ESTIMATES}
        self.var = {e: z(3) for e in WITH_SPREAD}
        self.quat = {e: z(4) for e in ESTIMATES}
        self.quat_cov = {e: z(9) for e in WITH_SPREAD}
        self.jaw = {e: z() for e in ESTIMATES}
        self.jaw_var = {e: z() for e in WITH_SPREAD}
        self.scores = {"position": {e: PositionScore() for e in ESTIMATES},
                       "orientation": {e: AngleScore() for e in ESTIMATES}, "jaw": {e: AngleScore() for e in ESTIMATES}}
        self.rejected_rotation = 0  # truth rows (psm or psm_commanded) whose rotation block is not a rotation

    def _groups(self):
        return (self.truth, self.truth_q, self.truth_q_ok, self.truth_jaw, self.pos, self.var, self.quat,
                self.quat_cov, self.jaw, self.jaw_var)

    def grow(self, n: int) -> None:
        for g in self._groups():
            for k, a in g.items():
                g[k] = grown(a, n)
        self.has, self.present = grown(self.has, n), grown(self.present, n)
        self.cap = n

    # --- inputs (the core has checked the tick and made room for it) ----------------------------------------------
    def on_truth(self, k: int, psm, psm_commanded, quats, oks) -> None:
        """Tick ``k``'s truth rows (38 values each) and their rotation blocks' quaternions and validity
        (where it is, then where the commands will take it)."""
        for t, row, q, ok in zip(("now", "commanded"), (psm, psm_commanded), quats, oks, strict=True):
            self.truth[t][k] = row[self.pos_sl]
            self.truth_jaw[t][k] = row[self.jaw_i]
            self.truth_q_ok[t][k] = ok
            if ok:
                self.truth_q[t][k] = q
        self.rejected_rotation += int(not all(oks))

    def on_estimate(self, k: int, ie) -> None:
        """Tick ``k``'s :class:`~tikf_services.wire.InstrumentEstimate` of this instrument."""
        bits = 0
        for e, p, q, j in (("now", ie.pos, ie.quat, ie.jaw), ("commanded", ie.commanded_pos, ie.commanded_quat,
                                                              ie.commanded_jaw),
                           ("zoh", ie.zoh_pos, ie.zoh_quat, ie.zoh_jaw), ("dr", ie.dr_pos, ie.dr_quat, ie.dr_jaw)):
            self.pos[e][k] = p
            if q is not None:
                self.quat[e][k] = q
                bits |= Q_BIT[e]
            if j is not None:
                self.jaw[e][k] = j
                bits |= J_BIT[e]
        for e, v, c, jv in (("now", ie.var, ie.quat_cov, ie.jaw_var),
                            ("commanded", ie.commanded_var, ie.commanded_quat_cov, ie.commanded_jaw_var)):
            self.var[e][k] = v
            if c is not None:
                self.quat_cov[e][k] = c
                bits |= QCOV_BIT[e]
            if jv is not None:
                self.jaw_var[e][k] = jv
                bits |= JVAR_BIT[e]
        self.present[k] = bits
        self.has[k] = True

    def align(self, k: int) -> None:
        """Tick ``k`` has its truth and this instrument's estimate: score every estimate of every component."""
        bits = int(self.present[k])
        sc = self.scores
        truth = {t: self.truth[t][k].tolist() for t in ("now", "commanded")}
        for e in ESTIMATES:
            t = truth_of(e)
            spread = e in WITH_SPREAD
            sc["position"][e].add(truth[t], self.pos[e][k].tolist(), self.var[e][k].tolist() if spread else None)
            if bits & Q_BIT[e] and self.truth_q_ok[t][k]:
                err, size = tangent_error(self.quat[e][k].tolist(), self.truth_q[t][k].tolist())
                if spread and bits & QCOV_BIT[e]:
                    c = self.quat_cov[e][k].tolist()
                    sc["orientation"][e].add(size, err, (c[0], c[4], c[8]), nees3(err, c))
                else:
                    sc["orientation"][e].add(size)
            if bits & J_BIT[e]:
                d = float(self.jaw[e][k]) - float(self.truth_jaw[t][k])
                if spread and bits & JVAR_BIT[e]:
                    v = float(self.jaw_var[e][k])
                    sc["jaw"][e].add(abs(d), (d,), (v,), _scalar_nees(d, v))
                else:
                    sc["jaw"][e].add(abs(d))

    # --- figures -----------------------------------------------------------------------------------------------
    def live(self) -> dict:
        """``{position, orientation, jaw}.<estimate>`` from the running sums (the report's keys)."""
        out = {"position": {}, "orientation": {}, "jaw": {}}
        for e in ESTIMATES:
            p = self.scores["position"][e]
            lv = p.live()
            out["position"][e] = {"n": p.n, "fit_percent": lv["fit_percent"], "rmse_mm": lv["rmse_mm"],
                                  "max_mm": lv["max_error_mm"]}
            if e in WITH_SPREAD:
                out["position"][e].update(p.calibration())
            for comp in ("orientation", "jaw"):
                out[comp][e] = self.scores[comp][e].live(e in WITH_SPREAD)
        return out

    def report(self, idx: np.ndarray) -> dict:
        """The same figures from the arrays over the ticks ``idx`` that have their truth and an estimate, with
        :mod:`tikf.metrics`: position fit %, RMSE and max (mm); orientation geodesic RMSE and max (degrees) and jaw
        RMSE and max (degrees); ±2σ coverage and NEES of now and commanded."""
        idx = idx[self.has[idx]]
        bits = self.present[idx]
        out = {"position": {}, "orientation": {}, "jaw": {}}
        for e in ESTIMATES:
            t = truth_of(e)
            y, yhat = self.truth[t][idx], self.pos[e][idx]
            p = {"n": int(idx.size), "fit_percent": None, "rmse_mm": None, "max_mm": None}
            if idx.size:
                p["rmse_mm"], p["max_mm"] = error_mm(y, yhat)
                if idx.size >= 2:
                    p["fit_percent"] = fit_percent(y, yhat)
            if e in WITH_SPREAD:
                cov, nees = calibration(y, yhat, self.var[e][idx]) if idx.size else (None, None)
                p.update(coverage_2sigma=cov, nees=nees)
            out["position"][e] = p

            m = idx[((bits & Q_BIT[e]) != 0) & self.truth_q_ok[t][idx]]
            o = _angle_figures(m.size, e)
            if m.size:
                R, q = pose.quat_to_rot(self.truth_q[t][m]), self.quat[e][m]
                o["rmse_deg"], o["max_deg"] = orientation_scores(R, q)
                if e in WITH_SPREAD:
                    c = (self.present[m] & QCOV_BIT[e]) != 0
                    if c.any():
                        o["coverage_2sigma"], o["nees"] = orientation_calibration(
                            R[c], q[c], self.quat_cov[e][m[c]].reshape(-1, 3, 3))
            out["orientation"][e] = o

            m = idx[(bits & J_BIT[e]) != 0]
            j = _angle_figures(m.size, e)
            if m.size:
                y, yhat = self.truth_jaw[t][m], self.jaw[e][m]
                j["rmse_deg"], j["max_deg"] = scalar_scores(y, yhat, DEG)
                if e in WITH_SPREAD:
                    c = (self.present[m] & JVAR_BIT[e]) != 0
                    if c.any():
                        j["coverage_2sigma"], j["nees"] = calibration(y[c, None], yhat[c, None],
                                                                      self.jaw_var[e][m[c], None])
            out["jaw"][e] = j
        return out


def _angle_figures(n: int, est: str) -> dict:
    out = {"n": int(n), "rmse_deg": None, "max_deg": None}
    if est in WITH_SPREAD:
        out.update(coverage_2sigma=None, nees=None)
    return out


class GivenTrack:
    """A given estimator's (``estimate/given``) estimates of one trial, one per tick as they came (the first of a
    tick is the one scored), and their flags and compute; scored at report time against the instruments' truth,
    with the same functions as the built-in's."""

    def __init__(self, name: str):
        self.name = name
        self.by_step: dict[int, object] = {}  # step -> GivenEstimate
        self.failed = self.no_estimate = self.over_budget = self.stale = 0

    def add(self, e) -> bool:
        """Keep ``e`` (a wire.GivenEstimate); False for a second one of its tick."""
        if e.step in self.by_step:
            return False
        self.by_step[e.step] = e
        self.failed += bool(e.flags & 4)
        self.over_budget += bool(e.flags & 8)
        self.no_estimate += bool(e.flags & 16)
        self.stale += bool(e.flags & 1)
        return True

    def counts(self) -> dict:
        """The live counts (O(1)): ticks, failed, no estimate, over budget, STALE, and the alarm (failed or over
        budget at least once)."""
        return {"ticks": len(self.by_step), "failed": self.failed, "no_estimate": self.no_estimate,
                "over_budget": self.over_budget, "stale": self.stale, "alarm": bool(self.failed or self.over_budget)}

    def report(self, instruments: dict, truth_has: np.ndarray) -> dict:
        """Per instrument ``{position, orientation, jaw}.{now, commanded}`` (what it gave) against the truth the
        built-in estimate is scored against, and the counts: ticks, failed, no estimate, over budget, STALE, compute
        p50 / p99 / max (µs)."""
        steps = np.array(sorted(s for s in self.by_step if s < truth_has.size and truth_has[s]), np.int64)
        comp = np.array([e.compute_ns for e in self.by_step.values()], np.float64) / 1e3
        out = {**self.counts(), "scored": int(steps.size),
               "compute_us": {"p50": float(np.percentile(comp, 50)) if comp.size else None,
                              "p99": float(np.percentile(comp, 99)) if comp.size else None,
                              "max": float(comp.max()) if comp.size else None},
               "instruments": {}}
        for side, ins in instruments.items():
            ies = [self.by_step[int(s)].instruments.get(side) for s in steps]
            keep = np.array([ie is not None for ie in ies], bool)
            idx, ies = steps[keep], [ie for ie in ies if ie is not None]
            if not idx.size:
                continue
            out["instruments"][side] = _given_figures(ins, idx, ies)
        return out


def _given_figures(ins: Instrument, idx: np.ndarray, ies: list) -> dict:
    res = {"position": {}, "orientation": {}, "jaw": {}}
    for e, p_f, v_f, q_f, qc_f, j_f, jv_f in (("now", "pos", "var", "quat", "quat_cov", "jaw", "jaw_var"),
                                                ("commanded", "commanded_pos", "commanded_var", "commanded_quat",
                                                 "commanded_quat_cov", "commanded_jaw", "commanded_jaw_var")):
        t = truth_of(e)
        have = np.array([getattr(ie, p_f) is not None for ie in ies], bool)
        if have.any():
            m = idx[have]
            y, yhat = ins.truth[t][m], np.array([getattr(ie, p_f) for ie, h in zip(ies, have, strict=True) if h])
            p = {"n": int(m.size), "fit_percent": fit_percent(y, yhat) if m.size >= 2 else None}
            p["rmse_mm"], p["max_mm"] = error_mm(y, yhat)
            var = [getattr(ie, v_f) for ie, h in zip(ies, have, strict=True) if h]
            if all(v is not None for v in var):
                p["coverage_2sigma"], p["nees"] = calibration(y, yhat, np.array(var))
            res["position"][e] = p
        sel = [(k, ie) for k, ie in zip(idx, ies, strict=True) if getattr(ie, q_f) is not None and ins.truth_q_ok[t][k]]
        if sel:
            m = np.array([k for k, _ in sel])
            R, q = pose.quat_to_rot(ins.truth_q[t][m]), np.array([getattr(ie, q_f) for _, ie in sel])
            o = {"n": int(m.size)}
            o["rmse_deg"], o["max_deg"] = orientation_scores(R, q)
            covs = [getattr(ie, qc_f) for _, ie in sel]
            if all(c is not None for c in covs):
                o["coverage_2sigma"], o["nees"] = orientation_calibration(R, q, np.array(covs).reshape(-1, 3, 3))
            res["orientation"][e] = o
        sel = [(k, ie) for k, ie in zip(idx, ies, strict=True) if getattr(ie, j_f) is not None]
        if sel:
            m = np.array([k for k, _ in sel])
            y, yhat = ins.truth_jaw[t][m], np.array([getattr(ie, j_f) for _, ie in sel])
            j = {"n": int(m.size)}
            j["rmse_deg"], j["max_deg"] = scalar_scores(y, yhat, DEG)
            jv = [getattr(ie, jv_f) for _, ie in sel]
            if all(v is not None for v in jv):
                j["coverage_2sigma"], j["nees"] = calibration(y[:, None], yhat[:, None], np.array(jv)[:, None])
            res["jaw"][e] = j
    return res
