"""Compiled kernels of the surgeon-side estimator for the rest of each instrument: its orientation and its jaw.

They follow the same physics as the position (:mod:`tikf.filters.twoway`): at robot tick k the instrument is where
command c_k, the command in force, put it. With j* the newest sample received (own tick), c* its echo, and
its orientation Rp* and jaw j*, the hypothesis "command m is in force" predicts, through the identified maps
(:class:`tikf.model.OrientationMap`, :class:`tikf.model.JawMap`; F the master→patient frame rotation, f the static
grip→jaw map; the jaw follows the grip a few ticks late, so its map is one piecewise-linear f_l per lag l, and
f = Σ_l f_l the static map — the jaw's response to a grip held still):

    R̂(m) = F · Rm(m) · Rm(c*)ᵀ · Fᵀ · Rp*        (anchored families; ``fixed``: R̂(m) = F · Rm(m) · E)
    ĵ(m) = j* + ũ(m) − ũ(c*),   ũ(s) = Σ_l f_l(g(s − l))   (one lag: a static map)
    each with a variance per tangent axis / of the jaw  v(m) = r + q · (m − c*); ĵ(m) within the jaw's range

and ``now`` is the mixture over the command in force, weighted by w_m = P(c_k = m) from the forward law G learnt
from the echoes (:func:`tikf.filters.twoway.in_force_weights`, the same law and weights as the position):

    R̄ = the principal eigenvector of Σ_m w_m q_m q_mᵀ (q_m the unit quaternion of R̂(m): the mean on SO(3))
    Σ = Σ_m w_m (φ_m φ_mᵀ + v(m) I),  φ_m = log(R̄ᵀ R̂(m))   (its spread on the tangent space at R̄)
    ĵ = Σ_m w_m ĵ(m),   σ² = Σ_m w_m (v(m) + (ĵ(m) − ĵ)²)

``commanded`` is the hypothesis m = k (every command sent has arrived) with v(k). The reported spreads of ``now``
are calibrated online as the position's is: each sample j that arrives is where the instrument was at tick j, so it
is checked against the ``now`` published at tick j (per tangent axis, and for the jaw) and a scale λ per component
moves so that CAL_MISS of them fall outside ±2σ. Beside them, on the same data: ``zoh`` (Rp*, j*) and ``dr`` (the
newest sample composed with the master's motion since the sample's own tick through the maps' static part, as the
position's dr uses the model's static gain: F Rm(k) Rm(j*)ᵀ Fᵀ Rp*, and j* + f(g(k)) − f(g(j*))).

Rotations are unit quaternions (w, x, y, z) here; a row's 9 rotation values are made one by Shepperd's method and
normalised (a recorded block is orthonormal to a few 1e-6). Every loop is bounded by the history H, the law's length
or the number of instruments, never by a number from a message.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from tikf.filters.kernels import IN_KNOWN, _copy1, after, first_after_zero, gather_rows
from tikf.filters.twoway import (
    CAL_GAIN,
    CAL_LOG_MAX,
    CAL_LOG_MIN,
    CAL_MISS,
    LS_C,
    LS_J,
    LS_LEN,
    LS_TOP,
    W_MIN,
    in_force_weights,
    law_learn,
    law_reset,
    law_update,
)

ROW = 10  # a row's values per instrument as the kernels read them: 9 rotation (row-major), then grip / jaw
SLOT = 6  # a ring slot per instrument: a master's P = q_F ⊗ q(Rm), its grip g and ũ = Σ_l f_l(g(· − l)); the
# anchor's: q(Rp), its jaw and the jaw offset's velocity Δo (per command)
# the parameters of each instrument's maps, ``par`` (I × NPAR)
P_ROT, P_FIXED, P_QR, P_RR, P_JAW, P_KNOTS, P_FLAT, P_QJ, P_RJ, P_LAGS, P_RHO, P_JLO, P_JHI = range(13)  # K, L knots
# and lags; the jaw's mechanical range [P_JLO, P_JHI] (±inf: none)
# the jaw map's values ``vals`` (I × (1 + L) × K): row 0 the static map f at the knots, row 1 + l the map f_l of lag l
NPAR = 13
OFFSET_GAP = 3  # the jaw offset's velocity is measured between anchors at most this many commands apart
# the outputs of each instrument per tick, ``out`` (I × OUT)
O_NOW_Q, O_NOW_COV, O_CMD_Q, O_CMD_COV, O_ZOH_Q, O_DR_Q = 0, 4, 13, 17, 26, 30
O_JAW, O_JAW_VAR, O_JAW_CMD, O_JAW_CMD_VAR, O_JAW_ZOH, O_JAW_DR = 34, 35, 36, 37, 38, 39
OUT = 40
# the published ``now`` kept per tick for the calibration, ``pub`` (H × I × PUB): quaternion, the diagonal of the
# unscaled covariance, the jaw and its unscaled variance
PUB = 9
# int state ``ps``: the current tick, the trial's starting tick (its rows came with the start), rows refused (a
# rotation that is not one), the anchor's own tick and echo
PS_K, PS_BASE, PS_BAD, PS_AJ, PS_AC, PS_LEN = 0, 1, 2, 3, 4, 5
ORTHO_TOL = 0.02  # a row's rotation block further than this from orthonormal (max |RᵀR − I|) is refused (the
# masters' recorded blocks are orthonormal to 1.4e-3, the instruments' to 5e-3)


@njit(cache=True, inline="always")
def qmul(a, b, o):
    """o = a ⊗ b (Hamilton product, scalar first); o may not alias a or b."""
    o[0] = a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3]
    o[1] = a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2]
    o[2] = a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1]
    o[3] = a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0]


@njit(cache=True, inline="always")
def qconj(a, o):
    o[0] = a[0]
    o[1] = -a[1]
    o[2] = -a[2]
    o[3] = -a[3]


@njit(cache=True, _nrt=False)
def rot_quat(r, o):
    """The unit quaternion (w ≥ 0) of the 9 row-major values ``r`` of a rotation (Shepperd's method, normalised).
    Returns False (``o`` untouched) when the block is not finite or not orthonormal to ORTHO_TOL."""
    for i in range(9):
        if not np.isfinite(r[i]):
            return False
    for a in range(3):
        for b in range(3):
            s = r[a] * r[b] + r[3 + a] * r[3 + b] + r[6 + a] * r[6 + b]  # (RᵀR)_ab
            if abs(s - (1.0 if a == b else 0.0)) > ORTHO_TOL:
                return False
    tr = r[0] + r[4] + r[8]
    if tr >= r[0] and tr >= r[4] and tr >= r[8]:
        w, x, y, z = 1.0 + tr, r[7] - r[5], r[2] - r[6], r[3] - r[1]
    elif r[0] >= r[4] and r[0] >= r[8]:
        w, x, y, z = r[7] - r[5], 1.0 + 2.0 * r[0] - tr, r[1] + r[3], r[2] + r[6]
    elif r[4] >= r[8]:
        w, x, y, z = r[2] - r[6], r[1] + r[3], 1.0 + 2.0 * r[4] - tr, r[5] + r[7]
    else:
        w, x, y, z = r[3] - r[1], r[2] + r[6], r[5] + r[7], 1.0 + 2.0 * r[8] - tr
    nrm = np.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        nrm = -nrm
    o[0], o[1], o[2], o[3] = w / nrm, x / nrm, y / nrm, z / nrm
    return True


@njit(cache=True, inline="always")
def qlog(q, phi):
    """φ = log(q): the rotation vector (angle in [0, π]) of the unit quaternion q."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = np.sqrt(x * x + y * y + z * z)
    k = 2.0 * np.arctan2(s, w) / s if s > 1e-12 else 2.0
    phi[0], phi[1], phi[2] = k * x, k * y, k * z


@njit(cache=True, _nrt=False)
def jaw_map(par, knots, vals, i, r, g):
    """Row r of instrument i's jaw map at grip g (r = 0: the static map f, 1 + l: f_l): piecewise-linear through its
    knots, flat beyond them (a saturating map) or extended linearly (``P_FLAT`` 0)."""
    n = int(par[i, P_KNOTS])
    v = vals[i, r]
    if g <= knots[i, 0]:
        if par[i, P_FLAT] != 0.0:
            return v[0]
        return v[0] + (g - knots[i, 0]) * (v[1] - v[0]) / (knots[i, 1] - knots[i, 0])
    if g >= knots[i, n - 1]:
        if par[i, P_FLAT] != 0.0:
            return v[n - 1]
        return v[n - 1] + (g - knots[i, n - 1]) * (v[n - 1] - v[n - 2]) / (knots[i, n - 1] - knots[i, n - 2])
    for e in range(1, n):
        if g <= knots[i, e]:
            t = (g - knots[i, e - 1]) / (knots[i, e] - knots[i, e - 1])
            return v[e - 1] + t * (v[e] - v[e - 1])
    return v[n - 1]


@njit(cache=True, _nrt=False)
def enter_master(qfe, row, i, slot, t):
    """Instrument i's master row (ROW values) as the hypotheses use it: ``slot`` = (q_F ⊗ q(Rm), grip) — the
    master's rotation carried into the patient frame (ũ is filled by :func:`_filter_jaw`). False (``slot``
    untouched) when the rotation is not one."""
    if not rot_quat(row[:9], t):
        return False
    qmul(qfe[i, 0:4], t, slot)
    slot[4] = row[9]
    return True


@njit(cache=True, inline="always")
def master_at(mr, fl, s, k, am, i):
    """The ring slot (:func:`enter_master`) of instrument i's master at step s: the row of s if known, else the
    newest known before it within the ring, else ``am`` (the anchor's)."""
    H = mr.shape[0]
    lo = k - H + 1
    t = s
    while t >= lo and t >= 0:
        if (fl[t % H] & IN_KNOWN) != 0:
            return mr[t % H, i]
        t -= 1
    return am[i]


@njit(cache=True, _nrt=False)
def _filter_jaw(par, knots, vals, mr, fl, ps, s0, k, am):
    """ũ(s) = Σ_l f_l(g(s − l)) into the known steps s of [s0, k] (a row entered late re-filters the steps after it;
    steps before the trial's start read its first row)."""
    H = mr.shape[0]
    base = ps[PS_BASE]
    lo = s0 if s0 > k - H + 1 else k - H + 1
    for s in range(lo, k + 1):
        if (fl[s % H] & IN_KNOWN) == 0:
            continue
        for i in range(par.shape[0]):
            if par[i, P_JAW] == 0.0:
                continue
            acc = 0.0
            for l in range(int(par[i, P_LAGS])):
                acc += jaw_map(par, knots, vals, i, 1 + l, master_at(mr, fl, s - l if s - l > base else base, k, am,
                                                                         i)[4])
            mr[s % H, i, 5] = acc


@njit(cache=True, _nrt=False)
def pose_init(par, qfe, knots, vals, mr, fl, ps, an, am, aj, law, ls, cal, pub, step0, m0, z0, t):
    """Start at ``step0`` from its master row ``m0`` and PSM row ``z0`` (I × ROW each, their rotations valid): both
    known, the newest sample and the anchor."""
    law_reset(law, ls)
    fl[:] = 0
    ps[:] = 0
    ps[PS_K] = step0
    ps[PS_BASE] = step0
    ps[PS_AJ] = step0
    ps[PS_AC] = step0
    H = mr.shape[0]
    for i in range(m0.shape[0]):
        enter_master(qfe, m0[i], i, mr[step0 % H, i], t[0])
        rot_quat(z0[i, :9], an[i])
        an[i, 4] = z0[i, 9]
    fl[step0 % H] = IN_KNOWN
    _filter_jaw(par, knots, vals, mr, fl, ps, step0, step0, am)
    for i in range(m0.shape[0]):
        _copy1(am[i], mr[step0 % H, i])
        _copy1(aj[i], mr[step0 % H, i])
    cal[:] = 0.0
    pub[:] = 0.0
    ls[LS_J] = step0
    ls[LS_C] = step0


@njit(cache=True, _nrt=False)
def _calibrate(par, cal, pub, j, z, k, t):
    """Sample j (PSM row z, I × ROW) against the ``now`` published at tick j: per instrument and component, the share
    of per-axis misses of the ±2σ band moves that component's log λ (``cal[i, 0]`` orientation, ``cal[i, 2]`` jaw;
    ``[1]``/``[3]`` count the samples used). A sample older than the ring or not yet published is not used."""
    H = pub.shape[0]
    if j < 1 or j >= k or j <= k - H:
        return
    s = j % H
    for i in range(par.shape[0]):
        if par[i, P_ROT] != 0.0 and rot_quat(z[i, :9], t[0]):
            qconj(pub[s, i, 0:4], t[1])
            qmul(t[1], t[0], t[2])
            qlog(t[2], t[3])
            lam = np.exp(cal[i, 0])
            miss = 0.0
            for a in range(3):
                if t[3, a] * t[3, a] > 4.0 * lam * pub[s, i, 4 + a]:
                    miss += 1.0
            cal[i, 0] = min(max(cal[i, 0] + CAL_GAIN * (miss / 3.0 - CAL_MISS), CAL_LOG_MIN), CAL_LOG_MAX)
            cal[i, 1] += 1.0
        if par[i, P_JAW] != 0.0 and np.isfinite(z[i, 9]):
            d = z[i, 9] - pub[s, i, 7]
            miss = 1.0 if d * d > 4.0 * np.exp(cal[i, 2]) * pub[s, i, 8] else 0.0
            cal[i, 2] = min(max(cal[i, 2] + CAL_GAIN * (miss - CAL_MISS), CAL_LOG_MIN), CAL_LOG_MAX)
            cal[i, 3] += 1.0


@njit(cache=True, _nrt=False)
def _enter_rows(qfe, mr, fl, ps, k_new, in_steps, in_rows, t):
    """Enter this tick's master rows into the ring (one for a future step, older than the ring, the start's or
    already known is left out; one whose rotation is not one is counted in ``ps[PS_BAD]``). Returns the earliest
    step entered (k_new + 1 if none)."""
    H = mr.shape[0]
    oldest = k_new - H + 2
    first = k_new + 1
    for e in range(in_steps.shape[0]):
        s = in_steps[e]
        if s > k_new or s < oldest or s <= ps[PS_BASE] or (fl[s % H] & IN_KNOWN) != 0:
            continue
        ok = True
        for i in range(mr.shape[1]):
            if not enter_master(qfe, in_rows[e, i], i, mr[s % H, i], t[0]):
                ok = False
        if ok:
            fl[s % H] |= IN_KNOWN
            if s < first:
                first = s
        else:
            ps[PS_BAD] += 1
    return first


@njit(cache=True, _nrt=False)
def _anchor(par, mr, fl, ps, an, am, aj, k_new, z_seq, z_echo, z_rows, t):
    """The newest usable sample (by its own tick, newer than the anchor) becomes the anchor, with the master rows at
    its echo and at its own tick; a sample whose rotation is not one is counted in ``ps[PS_BAD]``."""
    I = par.shape[0]
    best = -1
    for e in range(z_seq.shape[0]):
        j, c = z_seq[e], z_echo[e]
        if not (0 <= c <= j <= k_new and j > ps[PS_AJ] and (best < 0 or j > z_seq[best])):
            continue
        ok = True
        for i in range(I):
            if par[i, P_ROT] != 0.0 and not rot_quat(z_rows[e, i, :9], t[0]):
                ok = False
        if ok:
            best = e
        else:
            ps[PS_BAD] += 1
    if best < 0:
        return
    c_old = ps[PS_AC]
    ps[PS_AJ], ps[PS_AC] = z_seq[best], z_echo[best]
    for i in range(I):
        if par[i, P_ROT] != 0.0:
            rot_quat(z_rows[best, i, :9], an[i])
        o_old = an[i, 4] - am[i, 5]  # the jaw offset o = jaw − ũ at the previous anchor's echo
        an[i, 4] = z_rows[best, i, 9]
        _copy1(am[i], master_at(mr, fl, ps[PS_AC], k_new, am, i))
        _copy1(aj[i], master_at(mr, fl, ps[PS_AJ], k_new, aj, i))
        gap = ps[PS_AC] - c_old
        if gap > OFFSET_GAP:
            an[i, 5] = 0.0
        elif gap > 0:
            an[i, 5] = (an[i, 4] - am[i, 5] - o_old) / gap


@njit(cache=True, _nrt=False)
def pose_learn(par, qfe, knots, vals, mr, fl, ps, an, am, aj, law, ls, cal, pub, k_new, in_steps, in_rows,
               z_seq, z_echo, z_rows, memory, t):
    """What one tick's arrivals teach, before the estimates: each PSM sample calibrates the spreads against the
    ``now`` published at its tick; the law learns from each echo (as the position's does, before this tick's master
    rows are entered); the new steps are opened and the master rows entered; the newest sample becomes the anchor.
    ``k_new`` becomes the current tick."""
    H = mr.shape[0]
    k_old = ps[PS_K]
    if k_new < k_old:
        k_new = k_old
    for e in range(z_seq.shape[0]):
        _calibrate(par, cal, pub, z_seq[e], z_rows[e], k_new, t)
    for e in range(z_seq.shape[0]):
        law_learn(law, ls, fl, z_seq[e], z_echo[e], k_new, memory)
    if z_seq.shape[0]:
        law_update(law, ls)
    for s in range(k_old + 1, k_new + 1):
        fl[s % H] = 0
    first = _enter_rows(qfe, mr, fl, ps, k_new, in_steps, in_rows, t)
    _filter_jaw(par, knots, vals, mr, fl, ps, first, k_new, am)
    ps[PS_K] = k_new
    _anchor(par, mr, fl, ps, an, am, aj, k_new, z_seq, z_echo, z_rows, t)


@njit(cache=True, _nrt=False)
def _quat_mean(w, qs, n, v, o):
    """o = the principal eigenvector of Σ_e w_e q_e q_eᵀ (w ≥ 0 convention) by power iteration from the sign-aligned
    weighted sum (the hypotheses are close: a few iterations reach 1e-14); ``v`` is 4-long scratch."""
    for a in range(4):
        o[a] = 0.0
    ref = -1
    used = 0
    for e in range(n):
        if w[e] < W_MIN:
            continue
        if ref < 0:
            ref = e
        used += 1
        d = qs[e, 0] * qs[ref, 0] + qs[e, 1] * qs[ref, 1] + qs[e, 2] * qs[ref, 2] + qs[e, 3] * qs[ref, 3]
        sg = 1.0 if d >= 0.0 else -1.0
        for a in range(4):
            o[a] += sg * w[e] * qs[e, a]
    for _ in range(32 if used > 1 else 1):
        nrm = np.sqrt(o[0] * o[0] + o[1] * o[1] + o[2] * o[2] + o[3] * o[3])
        for a in range(4):
            o[a] /= nrm
            v[a] = 0.0
        for e in range(n):
            if w[e] < W_MIN:
                continue
            d = qs[e, 0] * o[0] + qs[e, 1] * o[1] + qs[e, 2] * o[2] + qs[e, 3] * o[3]
            for a in range(4):
                v[a] += w[e] * d * qs[e, a]
        nrm = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2] + v[3] * v[3])
        change = 0.0
        for a in range(4):
            x = v[a] / nrm
            change = max(change, abs(x - o[a]))
            o[a] = x
        if change < 1e-14:
            break
    if o[0] < 0.0:
        for a in range(4):
            o[a] = -o[a]


@njit(cache=True, _nrt=False)
def _orientation(i, lo, n, w, qfe, par, mr, fl, ps, an, am, aj, k, cal, pub, qs, out, t):
    """Instrument i's orientation at tick k: now (the mixture), commanded, zoh and dr into ``out[i]``."""
    H = mr.shape[0]
    ac = ps[PS_AC]
    A = t[4]  # every hypothesis is P(m) ⊗ A: A = P(c*)⁻¹ ⊗ q(Rp*) (anchored) or q_E (fixed)
    if par[i, P_FIXED] != 0.0:
        _copy1(A, qfe[i, 4:8])
    else:
        qconj(am[i, 0:4], t[0])
        qmul(t[0], an[i, 0:4], A)
    for e in range(n):
        if w[e] >= W_MIN:
            qmul(master_at(mr, fl, lo + e, k, am, i)[0:4], A, qs[e])
    qbar = out[i, O_NOW_Q:O_NOW_Q + 4]
    _quat_mean(w, qs, n, t[5], qbar)
    cov = out[i, O_NOW_COV:O_NOW_COV + 9]
    cov[:] = 0.0
    qconj(qbar, t[1])
    for e in range(n):
        if w[e] < W_MIN:
            continue
        qmul(t[1], qs[e], t[2])
        qlog(t[2], t[3])
        h = lo + e - ac
        v = par[i, P_RR] + par[i, P_QR] * (h if h > 0 else 0)
        for a in range(3):
            for b in range(3):
                cov[3 * a + b] += w[e] * t[3, a] * t[3, b]
            cov[4 * a] += w[e] * v
    s = k % H
    _copy1(pub[s, i, 0:4], qbar)
    lam = np.exp(cal[i, 0])
    for a in range(3):
        pub[s, i, 4 + a] = cov[4 * a]
    for a in range(9):
        cov[a] *= lam
    mk = master_at(mr, fl, k, k, am, i)
    qmul(mk[0:4], A, out[i, O_CMD_Q:O_CMD_Q + 4])
    h = k - ac
    v = par[i, P_RR] + par[i, P_QR] * (h if h > 0 else 0)
    out[i, O_CMD_COV:O_CMD_COV + 9] = 0.0
    for a in range(3):
        out[i, O_CMD_COV + 4 * a] = v
    _copy1(out[i, O_ZOH_Q:O_ZOH_Q + 4], an[i, 0:4])
    qconj(aj[i, 0:4], t[1])  # dr: F Rm(k) Rm(j*)ᵀ Fᵀ Rp* = P(k) ⊗ P(j*)⁻¹ ⊗ q(Rp*)
    qmul(mk[0:4], t[1], t[2])
    qmul(t[2], an[i, 0:4], out[i, O_DR_Q:O_DR_Q + 4])
    for o in (O_NOW_Q, O_CMD_Q, O_DR_Q):
        if out[i, o] < 0.0:
            for a in range(4):
                out[i, o + a] = -out[i, o + a]


@njit(cache=True, inline="always")
def _within(x, lo, hi):
    """x clipped to the jaw's mechanical range."""
    return lo if x < lo else (hi if x > hi else x)


@njit(cache=True, inline="always")
def _kappa(rho, h):
    """Σ_{l=1..h} ρˡ = ρ (1 − ρʰ) / (1 − ρ): how much of the offset's velocity the next h commands carry."""
    if h <= 0 or rho == 0.0:
        return 0.0
    return rho * (1.0 - rho**h) / (1.0 - rho)


@njit(cache=True, _nrt=False)
def _jaw(i, lo, n, w, par, knots, vals, mr, fl, ps, an, am, aj, k, cal, pub, out, pred):
    """Instrument i's jaw at tick k: now (the mixture), commanded, zoh and dr into ``out[i]``. The offset o = jaw − ũ
    is carried forward from the anchor with its velocity decaying as the identified AR(1) of its increments
    (ρ): o(c* + h) = o(c*) + ρ (1 − ρʰ) / (1 − ρ) Δo. ``pred`` (≥ n) is scratch: each hypothesis' jaw."""
    H = mr.shape[0]
    ac = ps[PS_AC]
    d0 = an[i, 4] - am[i, 5]  # ĵ(m) = j* + ũ(m) − ũ(c*) + κ(m − c*) Δo: the ring holds ũ
    rho = par[i, P_RHO]
    jlo, jhi = min(par[i, P_JLO], an[i, 4]), max(par[i, P_JHI], an[i, 4])  # a jaw seen is within reach
    mean = 0.0
    for e in range(n):
        if w[e] >= W_MIN:
            pred[e] = _within(d0 + master_at(mr, fl, lo + e, k, am, i)[5] + _kappa(rho, lo + e - ac) * an[i, 5],
                              jlo, jhi)
            mean += w[e] * pred[e]
    var = 0.0
    for e in range(n):
        if w[e] >= W_MIN:
            d = pred[e] - mean
            h = lo + e - ac
            var += w[e] * (par[i, P_RJ] + par[i, P_QJ] * (h if h > 0 else 0) + d * d)
    s = k % H
    pub[s, i, 7] = mean
    pub[s, i, 8] = var
    out[i, O_JAW] = mean
    out[i, O_JAW_VAR] = var * np.exp(cal[i, 2])
    fk = master_at(mr, fl, k, k, am, i)[5]
    h = k - ac
    out[i, O_JAW_CMD] = _within(d0 + fk + _kappa(rho, h) * an[i, 5], jlo, jhi)
    out[i, O_JAW_CMD_VAR] = par[i, P_RJ] + par[i, P_QJ] * (h if h > 0 else 0)
    out[i, O_JAW_ZOH] = an[i, 4]
    # dr through the static map (as the position's dr goes through the model's static gain, without dynamics)
    out[i, O_JAW_DR] = _within(an[i, 4] + jaw_map(par, knots, vals, i, 0, master_at(mr, fl, k, k, am, i)[4]) -
                               jaw_map(par, knots, vals, i, 0, aj[i, 4]), jlo, jhi)


@njit(cache=True, _nrt=False)
def pose_out(par, qfe, knots, vals, mr, fl, ps, an, am, aj, law, ls, cal, pub, w, qs, out, t):
    """Every instrument's orientation and jaw at the current tick (``ps[PS_K]``) into ``out`` (I × OUT), from the
    weights of the commands that may be in force (the position's law and formula)."""
    H = mr.shape[0]
    k = ps[PS_K]
    lo = ls[LS_C]
    if lo < k - H + 1:
        lo = k - H + 1
    if lo > k:
        lo = k
    n = in_force_weights(law, ls[LS_TOP], ls[LS_J], ls[LS_C], k, lo, w)
    for i in range(par.shape[0]):
        if par[i, P_ROT] != 0.0:
            _orientation(i, lo, n, w, qfe, par, mr, fl, ps, an, am, aj, k, cal, pub, qs, out, t)
        if par[i, P_JAW] != 0.0:
            _jaw(i, lo, n, w, par, knots, vals, mr, fl, ps, an, am, aj, k, cal, pub, out, qs[:, 0])


def pose_state(I: int, H: int, M: int):
    """The arrays of one trial's pose estimator: ring (H × I × SLOT), flags, int state, anchor rows (I × SLOT: the
    sample's, its echo's master, its own tick's master), law (3 × M), law state, calibration (I × 4), published ring
    (H × I × PUB), weights, hypotheses (H × 4), outputs (I × OUT), scratch (6 × 4)."""
    return (np.zeros((H, I, SLOT)), np.zeros(H, np.int64), np.zeros(PS_LEN, np.int64), np.zeros((I, SLOT)),
            np.zeros((I, SLOT)), np.zeros((I, SLOT)), np.zeros((3, M)), np.zeros(LS_LEN, np.int64),
            np.zeros((I, 4)), np.zeros((H, I, PUB)), np.zeros(H), np.zeros((H, 4)), np.zeros((I, OUT)),
            np.zeros((6, 4)))


@njit(cache=True, nogil=True)
def run_pose(par, qfe, knots, vals, H, M, memory, mrows, zrows, z_seq, z_echo, z_tick):
    """A whole trial at the surgeon side: master rows ``mrows`` (N × I × ROW; row k known at tick k), the PSM sample
    ``z_seq[e]`` with echo ``z_echo[e]`` arriving at tick ``z_tick[e]`` (sorted by tick) carrying the rows
    ``zrows[z_echo[e]]`` (the recording at the command in force). Returns the outputs per tick (N × I × OUT), the
    final calibration (I × 4) and the number of refused rows."""
    N = mrows.shape[0]
    I = par.shape[0]
    mr, fl, ps, an, am, aj = np.zeros((H, I, SLOT)), np.zeros(H, np.int64), np.zeros(PS_LEN, np.int64), \
        np.zeros((I, SLOT)), np.zeros((I, SLOT)), np.zeros((I, SLOT))
    law, ls, cal, pub = np.zeros((3, M)), np.zeros(LS_LEN, np.int64), np.zeros((I, 4)), np.zeros((H, I, PUB))
    w, qs, t = np.zeros(H), np.zeros((H, 4)), np.zeros((6, 4))
    pose_init(par, qfe, knots, vals, mr, fl, ps, an, am, aj, law, ls, cal, pub, 0, mrows[0], zrows[0], t)
    outs = np.zeros((N, I, OUT))
    pose_out(par, qfe, knots, vals, mr, fl, ps, an, am, aj, law, ls, cal, pub, w, qs, outs[0], t)
    n_z = z_seq.shape[0]
    zv = np.empty((n_z, I, ROW))
    for e in range(n_z):
        zv[e] = zrows[z_echo[e]]
    one = np.zeros(1, np.int64)
    za = first_after_zero(z_tick)
    for k in range(1, N):
        zb = after(z_tick, za, k)
        one[0] = k
        pose_learn(par, qfe, knots, vals, mr, fl, ps, an, am, aj, law, ls, cal, pub, k, one, mrows[k:k + 1],
                   z_seq[za:zb], z_echo[za:zb], zv[za:zb], memory, t)
        pose_out(par, qfe, knots, vals, mr, fl, ps, an, am, aj, law, ls, cal, pub, w, qs, outs[k], t)
        za = zb
    return outs, cal, ps[PS_BAD]


@njit(cache=True, _nrt=False)
def pose_advance_rows(par, qfe, knots, vals, mr, fl, ps, an, am, aj, law, ls, cal, pub, w, qs, out, t, k_new,
                      buf, n, in_cols, z_cols, in_steps, in_tmp, z_seq, z_echo, z_tmp, memory):
    """The live tick on whole wire rows (:func:`tikf.filters.kernels.gather_rows` with the instruments' ROW columns
    of the master and PSM rows): :func:`pose_learn` then :func:`pose_out`."""
    I = par.shape[0]
    n_in, n_z = gather_rows(buf, n, in_cols, z_cols, in_steps, in_tmp, z_seq, z_echo, z_tmp)
    pose_learn(par, qfe, knots, vals, mr, fl, ps, an, am, aj, law, ls, cal, pub, k_new, in_steps[:n_in],
               in_tmp[:n_in].reshape((n_in, I, ROW)), z_seq[:n_z], z_echo[:n_z], z_tmp[:n_z].reshape((n_z, I, ROW)),
               memory, t)
    pose_out(par, qfe, knots, vals, mr, fl, ps, an, am, aj, law, ls, cal, pub, w, qs, out, t)
