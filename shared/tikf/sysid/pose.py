"""How an instrument's orientation and jaw follow its master: families compared on held-out users, maps exported.

Both are predicted from an *anchor* a (an instrument sample and the master row in force then) for the master row
m = a + h, h ticks later (:class:`tikf.model.OrientationMap`, :class:`tikf.model.JawMap`). A family's residual at
horizon h is the RMS, over a held-out group's samples k ≥ h (anchor k − h), of the geodesic angle between R̂ and
the recorded rotation, or of ĵ − jaw, in degrees; it is averaged over the groups: leave-one-user-out (or
leave-one-trial-out for one user), as for position (:func:`tikf.sysid.compare`).

Orientation (rotations projected on SO(3), :func:`tikf.pose.rotations`):

``frame``  F = argmin_F Σ |ω_p − F ω_m|² over the world-frame increments ω = log(R(k) R(k−h)ᵀ) of master and
           instrument (Kabsch: F = U diag(1, 1, det U Vᵀ) Vᵀ of Σ ω_p ω_mᵀ = U S Vᵀ); R̂ = F Rm_m Rm_aᵀ Fᵀ Rp_a
``world``  the same with F = I
``fixed``  E = proj(Σ_k Rm(k)ᵀ Fᵀ Rp(k)) (chordal mean), R̂ = F Rm_m E: no anchor
``hold``   R̂ = Rp_a (the reference; not exported)

Jaw (f a static map of the master's grip, ĵ = jaw_a + f(grip_m) − f(grip_a); fitted on levels with one free
intercept per trial, i.e. on the per-trial demeaned data, so that per-trial jaw offsets do not bend f):

``affine``    f(g) = a g + b (least squares), i.e. the increment model jaw += a Δgrip
``monotone``  f nondecreasing, piecewise linear on ``JAW_KNOTS`` knots at training-grip quantiles, flat beyond:
              bounded least squares (``scipy.optimize.lsq_linear``) on the knot increments, each ≥ 0
``dynamic``   one piecewise-linear map per lag (the same knots, flat beyond), ũ(s) = Σ_l f_l(g(s − l)), fitted by
              least squares on the increments Δjaw(k) = Σ_l Δf_l(g(k − l)); and the AR(1) coefficient ρ of the
              offset o = jaw − ũ's increments, by least squares on the training data
``hold``      ĵ = jaw_a (the reference)

Every jaw map carries the jaw's mechanical range (the training jaw's extremes): its predictions are clipped to it.

The exported family of each is the one with the best residual at ``horizon_ticks`` (default 5). Its variance
``r + q·h`` (rad², per tangent axis for orientation) is the non-negative least-squares line through the mean squared
error (per axis) of its anchored predictions on the training data at h = 1 … 12; r is floored.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import lsq_linear, nnls

from tikf import pose
from tikf.errors import ConfigError, DataError
from tikf.model import JawMap, OrientationMap

ORIENTATION_FAMILIES = ("frame", "world", "fixed")
JAW_FAMILIES = ("affine", "monotone", "dynamic")
JAW_LAGS = 5  # the dynamic map's lag maps f_0 … f_4 (the jaw follows the grip over about 150 ms at 30 Hz)
REFERENCE = "hold"
TABLE_HORIZONS = (1, 5, 10)  # the horizons of the tables (ticks)
CURVE_HORIZONS = (1, 2, 3, 5, 7, 10, 15, 20, 30)  # … and of the residual-vs-horizon figure
VARIANCE_HORIZONS = tuple(range(1, 13))  # the horizons q, r are fitted on (those a two-way link puts between
# the newest sample and the command in force)
HORIZON_TICKS = 5
JAW_KNOTS = 12
ROT_R_FLOOR = 1e-3**2  # rad²: (1 mrad)² per axis
JAW_R_FLOOR = 1e-3**2  # rad²
GRIP_MIN_RANGE_RAD = 1e-3  # a master grip that moves less than this carries no jaw map
POSE_MODES = ("auto", "require", "off")


@dataclass(frozen=True)
class Track:
    """One trial's signals for one instrument: master and instrument rotations (N, 3, 3) and master grip and
    instrument jaw (N,) in rad; None where the trial's columns are unusable."""

    trial: str
    user: str
    n: int  # samples
    Rm: np.ndarray | None
    Rp: np.ndarray | None
    grip: np.ndarray | None
    jaw: np.ndarray | None

    def __len__(self) -> int:
        return self.n


def tracks(trials, psm: str, mtm: str) -> tuple[list[Track], list[str]]:
    """The :class:`Track` of ``psm`` driven by ``mtm`` in each trial, and one line per trial whose rotation or
    grip/jaw columns are unusable (not finite, not rotations: e.g. a file without rotation columns)."""
    out, warnings = [], []
    for tr in trials:
        try:
            Rm, Rp = pose.rotations(tr.kin, mtm, tr.name), pose.rotations(tr.kin, psm, tr.name)
        except DataError as e:
            Rm = Rp = None
            warnings.append(f"{e}: left out of {psm}'s orientation identification")
        grip, jaw = tr.get(f"{mtm}.grip")[:, 0].copy(), tr.get(f"{psm}.grip")[:, 0].copy()
        if not (np.all(np.isfinite(grip)) and np.all(np.isfinite(jaw))):
            grip = jaw = None
            warnings.append(f"{tr.name}: {mtm}.grip or {psm}.grip holds NaN or inf: left out of {psm}'s jaw "
                            "identification")
        out.append(Track(tr.name, tr.user, len(tr), Rm, Rp, grip, jaw))
    return out, warnings


# ----------------------------------------------------------------------------------------------------
# orientation
# ----------------------------------------------------------------------------------------------------
def _increments(R: np.ndarray, h: int) -> np.ndarray:
    """World-frame rotation increments over h ticks: log(R(k) R(k−h)ᵀ), (N−h, 3)."""
    return pose.log(R[h:] @ np.swapaxes(R[:-h], -1, -2))


def fit_frame(train: list[Track], h: int = HORIZON_TICKS) -> np.ndarray:
    """F: the rotation carrying the master's world-frame increments over h ticks onto the instrument's (Kabsch)."""
    S = np.zeros((3, 3))
    for t in train:
        if len(t) > h:
            S += _increments(t.Rp, h).T @ _increments(t.Rm, h)  # Σ ω_p ω_mᵀ
    U, _, Vt = np.linalg.svd(S)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


def fit_offset(train: list[Track], F: np.ndarray) -> np.ndarray:
    """E: the chordal mean of Rm(k)ᵀ Fᵀ Rp(k) over the training samples (projected on SO(3))."""
    S = sum(np.einsum("kji,kjm->im", t.Rm, F.T @ t.Rp) for t in train)
    return pose.project(S)


def orientation_map(family: str, F: np.ndarray, E: np.ndarray, h: int = HORIZON_TICKS, q: float = 0.0,
                    r: float = ROT_R_FLOOR, residual_deg: dict | None = None) -> OrientationMap:
    """The validated map of ``family`` (``world`` takes F = I)."""
    F = np.eye(3) if family == "world" else F
    return OrientationMap(family=family, F=np.asarray(F).tolist(), E=np.asarray(E).tolist(), q_rad2_per_tick=q,
                          r_rad2=r, horizon_ticks=h, residual_deg=residual_deg or {})


def orientation_predict(omap: OrientationMap | None, t: Track, h: int) -> np.ndarray:
    """R̂ of samples k = h … N−1 from anchors k − h; ``omap=None`` is ``hold``."""
    if omap is None:
        return t.Rp[:-h]
    return omap.predict(t.Rm[h:], t.Rm[:-h], t.Rp[:-h])


def _orientation_predictors(train: list[Track], h: int) -> dict[str, Callable]:
    """Per family (fitted on ``train``) a function (track, horizon) → residual angles in degrees."""
    F = fit_frame(train, h)
    E = {"frame": fit_offset(train, F), "world": fit_offset(train, np.eye(3))}
    E["fixed"] = E["frame"]
    maps = {fam: orientation_map(fam, F, E[fam], h) for fam in ORIENTATION_FAMILIES}
    maps[REFERENCE] = None
    return {fam: (lambda t, k, m=m: pose.geodesic_deg(orientation_predict(m, t, k), t.Rp[k:]))
            for fam, m in maps.items()}


def fit_orientation(train: list[Track], family: str, h: int = HORIZON_TICKS,
                    residual_deg: dict | None = None) -> tuple[OrientationMap, dict]:
    """The exported map of ``family`` fitted on ``train`` with its q, r; and the variance fit's figures."""
    F = fit_frame(train, h)
    E = fit_offset(train, np.eye(3) if family == "world" else F)
    omap = orientation_map(family, F, E, h)
    msq = [_mean_sq([pose.error(orientation_predict(omap, t, k), t.Rp[k:]) for t in train if len(t) > k])
           for k in VARIANCE_HORIZONS]
    q, r, fit = _variance_line(msq, ROT_R_FLOOR)
    return omap.model_copy(update={"q_rad2_per_tick": q, "r_rad2": r, "residual_deg": residual_deg or {}}), fit


# ----------------------------------------------------------------------------------------------------
# jaw
# ----------------------------------------------------------------------------------------------------
def jaw_knots(grip: np.ndarray, n: int = JAW_KNOTS) -> np.ndarray:
    """``n`` knots from the grip's quantiles: those closer than range/(2n) to a kept one dropped (a grip that
    dwells at its ends puts many quantiles there), then the widest gaps halved until there are ``n`` again."""
    qs = np.quantile(grip, np.linspace(0.0, 1.0, n))
    lo, hi = qs[0], qs[-1]
    if hi - lo < GRIP_MIN_RANGE_RAD:
        raise ConfigError(f"the master grip moves {np.degrees(hi - lo):.3g}° only: no jaw map can be fitted")
    gap = (hi - lo) / (2 * n)
    kept = [lo]
    for x in qs[1:-1]:
        if x - kept[-1] >= gap and hi - x >= gap:
            kept.append(x)
    kept.append(hi)
    while len(kept) < n:
        i = int(np.argmax(np.diff(kept)))
        kept.insert(i + 1, 0.5 * (kept[i] + kept[i + 1]))
    return np.asarray(kept)


def _demeaned(train: list[Track], X: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[slice]]:
    """(X, jaw) with each trial's mean taken out (the free per-trial intercepts), and each trial's rows."""
    rows, off = [], 0
    for t in train:
        rows.append(slice(off, off + len(t)))
        off += len(t)
    y = np.concatenate([t.jaw for t in train])
    Xd, yd = X.copy(), y.copy()
    for sl in rows:
        Xd[sl] -= X[sl].mean(axis=0)
        yd[sl] -= y[sl].mean()
    return Xd, yd, rows


def fit_jaw_shape(train: list[Track], family: str, n_knots: int = JAW_KNOTS) -> tuple[np.ndarray, np.ndarray]:
    """(knots, values) of f fitted on ``train``: its level is the sample-weighted mean of the trial intercepts."""
    g = np.concatenate([t.grip for t in train])
    y = np.concatenate([t.jaw for t in train])
    if family == "affine":
        x = np.array([g.min(), g.max()])
        if x[1] - x[0] < GRIP_MIN_RANGE_RAD:
            raise ConfigError(f"the master grip moves {np.degrees(x[1] - x[0]):.3g}° only: no jaw map can be fitted")
        Xd, yd, _ = _demeaned(train, g[:, None])
        a = float(Xd[:, 0] @ yd / (Xd[:, 0] @ Xd[:, 0]))
        return x, float(np.mean(y - a * g)) + a * x
    if family != "monotone":
        raise ConfigError(f"unknown jaw family {family!r}; known: {', '.join(JAW_FAMILIES)}")
    x = jaw_knots(g, n_knots)
    S = np.clip((g[:, None] - x[None, :-1]) / np.diff(x)[None, :], 0.0, 1.0)  # ramps: f(g) = f(x_0) + S d
    Sd, yd, _ = _demeaned(train, S)
    d = lsq_linear(Sd, yd, bounds=(0.0, np.inf), method="bvls").x
    return x, float(np.mean(y - S @ d)) + np.concatenate([[0.0], np.cumsum(d)])


def _hats(g: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(N, K) piecewise-linear basis of the knots x at grips g (flat beyond the ends): f(g) = B(g) · values."""
    gg = np.clip(g, x[0], x[-1])
    i = np.clip(np.searchsorted(x, gg) - 1, 0, x.size - 2)
    t = (gg - x[i]) / (x[i + 1] - x[i])
    B = np.zeros((g.size, x.size))
    B[np.arange(g.size), i] = 1.0 - t
    B[np.arange(g.size), i + 1] += t
    return B


def fit_jaw_dynamic(train: list[Track], n_knots: int = JAW_KNOTS, lags: int = JAW_LAGS) -> dict:
    """The ``dynamic`` map fitted on ``train``: lag maps by least squares on the jaw's increments (each trial's own
    rows), the static map their sum, and ρ of the offset's increments."""
    x = jaw_knots(np.concatenate([t.grip for t in train]), n_knots)
    X, Y = [], []
    for t in train:
        dB = np.diff(_hats(t.grip, x), axis=0)
        if dB.shape[0] <= lags:
            continue
        X.append(np.concatenate([dB[lags - 1 - l:dB.shape[0] - l] for l in range(lags)], axis=1))
        Y.append(np.diff(t.jaw)[lags - 1:])
    beta = np.linalg.lstsq(np.concatenate(X), np.concatenate(Y), rcond=1e-10)[0].reshape(lags, x.size)
    level = float(np.mean(np.concatenate([t.jaw for t in train]))) - float(np.mean(
        np.concatenate([_hats(t.grip, x) for t in train]) @ beta.sum(axis=0)))
    beta[0] += level  # the static map's level (increments do not see it; only differences are used)
    lag_maps = beta.tolist()
    static = JawMap(family="dynamic", grip_rad=x.tolist(), jaw_rad=beta.sum(axis=0).tolist(), lag_jaw_rad=lag_maps,
                    q_rad2_per_tick=0.0, r_rad2=JAW_R_FLOOR, horizon_ticks=1)
    a, b = [], []
    for t in train:
        do = np.diff(t.jaw - static.filtered(t.grip))
        a.append(do[:-1])
        b.append(do[1:])
    a, b = np.concatenate(a), np.concatenate(b)
    rho = float(np.clip(a @ b / (a @ a), -0.95, 0.95)) if a @ a > 0 else 0.0
    return {"grip_rad": x, "jaw_rad": beta.sum(axis=0), "lag_jaw_rad": lag_maps, "offset_ar": rho}


def jaw_map(family: str, knots: np.ndarray, values: np.ndarray, h: int = HORIZON_TICKS, q: float = 0.0,
            r: float = JAW_R_FLOOR, residual_deg: dict | None = None, **extra) -> JawMap:
    """The validated map (monotone values made exactly nondecreasing against rounding; ``extra``: the mechanical
    range, and for ``dynamic`` ``lag_jaw_rad`` and ``offset_ar``)."""
    values = np.maximum.accumulate(values) if family == "monotone" else values
    return JawMap(family=family, grip_rad=np.asarray(knots).tolist(), jaw_rad=np.asarray(values).tolist(),
                  q_rad2_per_tick=q, r_rad2=r, horizon_ticks=h, residual_deg=residual_deg or {}, **extra)


def _fit_jaw_map(train: list[Track], family: str, h: int = HORIZON_TICKS) -> JawMap:
    """The map of ``family`` fitted on ``train``, with the jaw's mechanical range (its extremes there)."""
    jaw = np.concatenate([t.jaw for t in train])
    rng = [float(jaw.min()), float(jaw.max())] if np.ptp(jaw) > 0 else []
    if family == "dynamic":
        d = fit_jaw_dynamic(train)
        return jaw_map(family, d.pop("grip_rad"), d.pop("jaw_rad"), h, jaw_range_rad=rng, **d)
    return jaw_map(family, *fit_jaw_shape(train, family), h, jaw_range_rad=rng)


def jaw_predict(jmap: JawMap | None, t: Track, h: int) -> np.ndarray:
    """ĵ of samples k = h … N−1 from anchors k − h; ``jmap=None`` is ``hold``."""
    if jmap is None:
        return t.jaw[:-h]
    return jmap.predict_series(t.grip, t.jaw, h)


def _jaw_predictors(train: list[Track], h: int) -> dict[str, Callable]:
    maps = {fam: _fit_jaw_map(train, fam, h) for fam in JAW_FAMILIES}
    maps[REFERENCE] = None
    return {fam: (lambda t, k, m=m: np.degrees(jaw_predict(m, t, k) - t.jaw[k:])) for fam, m in maps.items()}


def fit_jaw(train: list[Track], family: str, h: int = HORIZON_TICKS,
            residual_deg: dict | None = None) -> tuple[JawMap, dict]:
    """The exported jaw map of ``family`` fitted on ``train`` with its q, r; and the variance fit's figures."""
    jmap = _fit_jaw_map(train, family, h)
    msq = [_mean_sq([jaw_predict(jmap, t, k) - t.jaw[k:] for t in train if len(t) > k]) for k in VARIANCE_HORIZONS]
    q, r, fit = _variance_line(msq, JAW_R_FLOOR)
    return jmap.model_copy(update={"q_rad2_per_tick": q, "r_rad2": r, "residual_deg": residual_deg or {}}), fit


# ----------------------------------------------------------------------------------------------------
# shared: variance, validation, selection
# ----------------------------------------------------------------------------------------------------
def _mean_sq(errors: list[np.ndarray]) -> float:
    e = np.concatenate([np.reshape(x, (len(x), -1)) for x in errors]) if errors else np.empty((0, 1))
    return float(np.mean(e**2)) if e.size else float("nan")


def _variance_line(msq: list[float], floor: float) -> tuple[float, float, dict]:
    """(q, r) ≥ 0 of msq(h) ≈ r + q·h (non-negative least squares), r floored; and the points fitted."""
    h = np.asarray(VARIANCE_HORIZONS, dtype=np.float64)
    m = np.asarray(msq)
    ok = np.isfinite(m)
    if not ok.any():
        return 0.0, floor, {"h_ticks": [], "msq_rad2": []}
    (r, q), _ = nnls(np.column_stack([np.ones(ok.sum()), h[ok]]), m[ok])
    return float(q), float(max(r, floor)), {"h_ticks": h[ok].astype(int).tolist(), "msq_rad2": m[ok].tolist()}


def _rms(errors: list[np.ndarray]) -> float:
    e = np.concatenate(errors) if errors else np.empty(0)
    return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")


def _groups(usable: list[Track]) -> tuple[str, list[tuple[str, list[Track]]]]:
    users = sorted({t.user for t in usable})
    if len(users) >= 2:
        groups = [(u, [t for t in usable if t.user == u]) for u in users]
        return "leave-one-user-out", groups
    if len(usable) >= 2:
        return "leave-one-trial-out", [(t.trial, [t]) for t in usable]
    return "none", []


def _residuals(predictors: dict[str, Callable], test: list[Track], horizons) -> dict[str, list[float]]:
    return {fam: [_rms([p(t, h) for t in test if len(t) > h]) for h in horizons] for fam, p in predictors.items()}


def _validate(usable: list[Track], predictors_of: Callable, test_users, h: int) -> dict:
    """Folds (held-out group → residual per family and curve horizon), their mean, and the test-user split."""
    scheme, groups = _groups(usable)
    folds = []
    for held, test in groups:
        names = {t.trial for t in test}
        train = [t for t in usable if t.trial not in names]
        folds.append({"held_out": held, "test_trials": sorted(names),
                      "residual_deg": _residuals(predictors_of(train, h), test, CURVE_HORIZONS)})
    fams = list(folds[0]["residual_deg"]) if folds else []
    summary = {f: np.nanmean([fo["residual_deg"][f] for fo in folds], axis=0).tolist() for f in fams}
    split = None
    if test_users:
        tu = set(test_users)
        test, train = [t for t in usable if t.user in tu], [t for t in usable if t.user not in tu]
        if test and train:
            split = {"test_users": sorted(tu), "residual_deg": _residuals(predictors_of(train, h), test,
                                                                          CURVE_HORIZONS)}
    return {"scheme": scheme, "folds": folds, "summary": summary, "split": split}


def _select(val: dict, exportable, requested: str, h: int, default: str) -> tuple[str, str]:
    """(family, why): the requested one, else the exportable family with the best validated residual at h."""
    if requested != "best":
        if requested not in exportable:
            raise ConfigError(f"family {requested!r} cannot be exported; use 'best' or one of {', '.join(exportable)}")
        return requested, "requested"
    if not val["folds"]:
        return default, "no validation possible (single trial); default"
    i = CURVE_HORIZONS.index(h)
    score = {f: val["summary"][f][i] for f in exportable}
    best = min(score, key=score.get)
    others = ", ".join(f"{f} {score[f]:.3f}°" for f in exportable if f != best)
    return best, f"best {val['scheme']} residual at h={h}: {score[best]:.3f}° (vs {others})"


def _figures(val: dict, families) -> dict:
    """The map's ``residual_deg``: the validation scheme and each family's residual at the table horizons."""
    idx = [CURVE_HORIZONS.index(h) for h in TABLE_HORIZONS]
    out = {"scheme": val["scheme"], "h_ticks": list(TABLE_HORIZONS)}
    fig = lambda v: v if np.isfinite(v) else None  # noqa: E731 (no test sample that far ahead: JSON null)
    out.update({f: [fig(val["summary"][f][i]) for i in idx] for f in families if f in val["summary"]})
    return out


def _binned_medians(usable: list[Track], bins: int = 24, min_count: int = 10) -> dict:
    """The median jaw per grip bin (equal widths over the grip's range; bins with fewer than ``min_count`` samples
    left out), for the figure."""
    g = np.concatenate([t.grip for t in usable])
    y = np.concatenate([t.jaw for t in usable])
    idx = np.minimum(((g - g.min()) / (np.ptp(g) / bins)).astype(int), bins - 1)
    keep = [i for i in range(bins) if np.count_nonzero(idx == i) >= min_count]
    return {"grip_rad": [float(np.median(g[idx == i])) for i in keep],
            "jaw_rad": [float(np.median(y[idx == i])) for i in keep]}


# ----------------------------------------------------------------------------------------------------
# entry points
# ----------------------------------------------------------------------------------------------------
def _no_map(component: str, psm: str, reason: str, mode: str, warnings: list[str]) -> dict:
    msg = f"{psm}: {reason}: exported without a{'n' if component == 'orientation' else ''} {component} map"
    if mode == "require":
        raise DataError(psm, f"{reason} (--pose require)")
    warnings.append(msg)
    return {"exported": False, "reason": reason}


def identify_orientation(usable: list[Track], psm: str, family: str = "best", h: int = HORIZON_TICKS,
                         test_users=None, validate: bool = True) -> tuple[dict, OrientationMap]:
    """Compare the orientation families on ``usable`` tracks and fit the exported one on all of them."""
    val = (_validate(usable, _orientation_predictors, test_users, h) if validate
           else {"scheme": "none", "folds": [], "summary": {}, "split": None})
    fam, why = _select(val, ORIENTATION_FAMILIES, family, h, "frame")
    omap, var = fit_orientation(usable, fam, h, {**_figures(val, (*ORIENTATION_FAMILIES, REFERENCE)),
                                                 "selected_by": why})
    F = np.asarray(omap.F)
    rep = {"exported": True, "trials": [t.trial for t in usable], "families": [*ORIENTATION_FAMILIES, REFERENCE],
           "horizons": list(CURVE_HORIZONS), "horizon_ticks": h, **val,
           "export": {"family": fam, "selected_by": why, "F_angle_deg": float(np.degrees(np.linalg.norm(pose.log(F)))),
                      "q_rad2_per_tick": omap.q_rad2_per_tick, "r_rad2": omap.r_rad2, "variance_fit": var}}
    return rep, omap


def identify_jaw(usable: list[Track], psm: str, family: str = "best", h: int = HORIZON_TICKS,
                 test_users=None, validate: bool = True) -> tuple[dict, JawMap]:
    """Compare the jaw families on ``usable`` tracks and fit the exported one on all of them."""
    val = (_validate(usable, _jaw_predictors, test_users, h) if validate
           else {"scheme": "none", "folds": [], "summary": {}, "split": None})
    fam, why = _select(val, JAW_FAMILIES, family, h, "monotone")
    jmap, var = fit_jaw(usable, fam, h, {**_figures(val, (*JAW_FAMILIES, REFERENCE)), "selected_by": why})
    maps = {f: {"grip_rad": m.grip_rad, "jaw_rad": m.jaw_rad} for f in JAW_FAMILIES
            for m in (_fit_jaw_map(usable, f, h),)} if validate else {}
    rep = {"exported": True, "trials": [t.trial for t in usable], "families": [*JAW_FAMILIES, REFERENCE],
           "horizons": list(CURVE_HORIZONS), "horizon_ticks": h, **val,
           "export": {"family": fam, "selected_by": why, "q_rad2_per_tick": jmap.q_rad2_per_tick,
                      "r_rad2": jmap.r_rad2, "variance_fit": var, "grip_rad": jmap.grip_rad, "jaw_rad": jmap.jaw_rad},
           "maps": maps, "binned": _binned_medians(usable) if validate else {}}
    return rep, jmap


def identify_pose(trials, psm: str, mtm: str, orientation: str = "best", jaw: str = "best",
                  h: int = HORIZON_TICKS, test_users=None, mode: str = "auto", validate: bool = True
                  ) -> tuple[dict, OrientationMap | None, JawMap | None, list[str]]:
    """Orientation and jaw maps of ``psm`` driven by ``mtm``: ``(report, orientation map, jaw map, warnings)``.

    ``orientation``/``jaw``: a family or ``"best"`` (the best validated residual at ``h``). ``mode``: ``auto``
    leaves out trials whose columns are unusable and exports no map where none is left (each said in one line in
    ``warnings``); ``require`` raises DataError instead; ``off`` identifies neither. ``validate=False`` skips the
    comparison (a requested family is fitted directly).
    """
    if mode not in POSE_MODES:
        raise ConfigError(f"pose mode must be one of {', '.join(POSE_MODES)}, not {mode!r}")
    if h not in CURVE_HORIZONS:
        raise ConfigError(f"horizon {h} ticks: choose one of {', '.join(map(str, CURVE_HORIZONS))}")
    if mode == "off":
        off = {"exported": False, "reason": "not asked for (pose off)"}
        return {"psm": psm, "mtm": mtm, "orientation": off, "jaw": off}, None, None, []
    ts, warnings = tracks(trials, psm, mtm)
    if mode == "require" and warnings:
        raise DataError(psm, f"{warnings[0]} (--pose require)")
    report = {"psm": psm, "mtm": mtm}
    usable = [t for t in ts if t.Rm is not None and len(t) > h]
    omap = jmap = None
    if usable:
        report["orientation"], omap = identify_orientation(usable, psm, orientation, h, test_users, validate)
    else:
        report["orientation"] = _no_map("orientation", psm, f"no trial with usable {psm}.rot and {mtm}.rot columns",
                                        mode, warnings)
    usable = [t for t in ts if t.grip is not None and len(t) > h]
    span = float(np.ptp(np.concatenate([t.grip for t in usable]))) if usable else 0.0
    if span >= GRIP_MIN_RANGE_RAD:
        report["jaw"], jmap = identify_jaw(usable, psm, jaw, h, test_users, validate)
    else:
        report["jaw"] = _no_map("jaw", psm, f"{mtm}.grip does not move ({np.degrees(span):.3g}°)", mode, warnings)
    return report, omap, jmap, warnings
