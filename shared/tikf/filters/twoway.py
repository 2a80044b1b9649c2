"""Compiled kernels of the surgeon-side estimator in the two-way loop (the loop itself: :mod:`tikf.loop`).

The estimator sits where the master is: it knows every command it sent (command i is master sample i). The robot
executes the newest command it has received; PSM sample j (taken at robot tick j) comes back carrying c_j, the
sequence number of the command in force. The recording is what the robot does when every command arrives at
once, so the instrument after commands 0..m is at y(m): the delay-aware filter runs in **command index** — master
row m is input m, sample j is a measurement of y(c_j) — and its estimate at index k is ``commanded``, where the
instrument will be once the commands already sent are executed.

``now`` is where it is at tick k. With c* the newest echo (of j*, the newest sample), the command in force is some
m in [c*, k]; command i > c* has arrived by tick k with probability q_i, from the forward law
G(l) = P(a command arrives within l ticks), learnt from the echoes:

    q_i = (G(k − i) − G(j* − i)) / (1 − G(j* − i))   for i ≤ j* (it had not arrived by tick j*)
    q_i = G(k − i)                                    for i > j*
    F(m) = P(c_k ≤ m) = Π_{i=m+1..k} (1 − q_i);   w_m = P(c_k = m) = F(m) q_m (m > c*),   w_c* = F(c*)
    now = Σ_m w_m y_m ;   var_now = Σ_m w_m (diag(C P_m Cᵀ) + (y_m − now)²)   (the mixture's mean and variance)

The reported spread of ``now`` is calibrated online against what later arrives: sample j is where the instrument
was at tick j, so when it comes the estimator checks its own estimate published at tick j — did the sample fall
outside the ±2σ band it reported, per axis? — and moves a scale λ of the reported variance so that the share of
misses tracks ``CAL_MISS`` (5 %, the normal 2σ share): log λ += CAL_GAIN · (miss − CAL_MISS). The errors are
heavy-tailed (mostly far inside σ, now and then far outside), so the band is calibrated on its coverage rather than
on a Gaussian variance; the estimate itself is not changed.

G is learnt with each command counted once, when an echo resolves it (``law`` rows: arrivals by lag, commands at
risk by lag, G): a newer sample j whose echo c_j is newer than the last one c* says command c_j arrived within
j − c_j ticks, and that the commands between c* and c_j — superseded — had not arrived by tick j*; commands the
surgeon side never sent (the console was down) are not counted. G is their Kaplan–Meier estimate. (Counting every
echo's view of every pending command instead weighs a long hold of the robot quadratically and biases G for
minutes.) Before any echo one pseudo-arrival at lag 0 stands (G ≡ 1). Counts are halved whenever ``memory``
echoes have come since the last halving, so the law follows a link that changes. Every loop here is bounded by the
history H or the law's length M + 1, never by a number from a message.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from tikf.filters.kernels import (
    IN_KNOWN,
    ST_K,
    _copy1,
    _out,
    _tikf_tick,
    _views,
    after,
    first_after_zero,
    gather_rows,
    start_ring,
)

ARRIVED, AT_RISK, G = 0, 1, 2  # rows of ``law``: arrivals by lag, commands censored (not arrived) by lag, G
# ints of the law's state ``ls``
LS_J = 0  # j*: the newest sample's own tick
LS_C = 1  # c*: the newest echo (the command in force at j*)
LS_N = 2  # echoes since the counts were last halved
LS_TOP = 3  # the largest lag with a count: G is computed up to it (and is flat beyond)
LS_LEN = 4
PRIOR_ARRIVED = 1.0  # the pseudo-arrival at lag 0 (a perfect link) that stands before any data
W_MIN = 1e-12  # a command-in-force hypothesis less likely than this is left out of the mixture
CAL_MISS = 0.05  # the share of samples outside the reported ±2σ band that the calibration aims at
CAL_GAIN = 0.05  # its step per sample (log λ)
CAL_LOG_MIN, CAL_LOG_MAX = -4.6, 9.2  # λ within [0.01, 10⁴]


@njit(cache=True, _nrt=False)
def law_reset(law, ls):
    """The law before any echo: one pseudo-arrival at lag 0 (a perfect link, G ≡ 1); j* = c* = 0 (the trial's start
    is known)."""
    law[:, :] = 0.0
    law[ARRIVED, 0] = PRIOR_ARRIVED
    ls[:] = 0
    law_update(law, ls)


@njit(cache=True, _nrt=False)
def _sent(fl, i, k_old):
    """Whether the surgeon side sent command i (its master row is known), as far as the ring still tells."""
    H = fl.shape[0]
    return i <= k_old - H or (fl[i % H] & IN_KNOWN) != 0


@njit(cache=True, _nrt=False)
def law_learn(law, ls, fl, j, c, k, memory):
    """One echo: PSM sample j (robot tick j) had command c in force. Only a sample newer than every one before (j > j*)
    says something new; each command is counted once, when it is resolved: command c, newly in force, arrived within
    j − c ticks (an arrival at that lag); the commands between the previous echo c* and c were superseded, having not
    arrived by tick j* (each counted at risk up to lag j* − i, if the surgeon side really sent it). The commands after
    c are still pending: they are counted when a later echo resolves them. Impossible echoes (c > j, j beyond the
    current tick k, negative) are ignored. Returns whether the law learnt from it."""
    if c < 0 or c > j or j > k or j <= ls[LS_J]:
        return False
    M = law.shape[1] - 1
    jp, cp = ls[LS_J], ls[LS_C]
    ls[LS_J] = j
    if c <= cp:  # the same command (or an older one) still in force: the pending ones stay pending
        return True
    ls[LS_C] = c
    L = j - c if j - c < M else M
    law[ARRIVED, L] += 1.0
    if L > ls[LS_TOP]:
        ls[LS_TOP] = L
    top = c - 1 if c - 1 < jp else jp  # superseded commands had not arrived by tick j*
    lo = cp + 1 if cp + 1 > c - 1 - M else c - 1 - M  # bounded by the law's length, not by the numbers
    for i in range(lo, top + 1):
        if _sent(fl, i, k):
            a = jp - i if jp - i < M else M
            law[AT_RISK, a] += 1.0
            if a > ls[LS_TOP]:
                ls[LS_TOP] = a
    ls[LS_N] += 1
    if ls[LS_N] >= memory:
        for l in range(M + 1):
            law[ARRIVED, l] *= 0.5
            law[AT_RISK, l] *= 0.5
        ls[LS_N] = memory // 2
    return True


@njit(cache=True, _nrt=False)
def law_update(law, ls):
    """G(l) = 1 − Π_{l' ≤ l} (1 − d(l') / n(l')) (Kaplan–Meier): d the arrivals at lag l', n the commands still at risk
    at l' (arrived at l' or later, or known not to have arrived by l' or later) — up to the largest lag with a count
    (beyond it G is flat: see :func:`_g`)."""
    top = ls[LS_TOP]
    n = 0.0
    for l in range(top, -1, -1):  # G's row holds the at-risk suffix sums for a moment
        n += law[ARRIVED, l] + law[AT_RISK, l]
        law[G, l] = n
    survive = 1.0
    for l in range(top + 1):
        if law[G, l] > 0.0:
            survive *= 1.0 - law[ARRIVED, l] / law[G, l]
        law[G, l] = 1.0 - survive


@njit(cache=True, _nrt=False)
def _g(law, l, top):
    """G(l): 0 for l < 0, G(top) beyond the largest lag with a count."""
    if l < 0:
        return 0.0
    return law[G, l if l < top else top]


@njit(cache=True, _nrt=False)
def in_force_weights(law, top, j_star, c_star, k, lo, w):
    """w[m − lo] = P(command m is in force at tick k) for m in [lo, k], lo ≥ c* (the mass below lo is folded into
    lo). Returns the number of weights."""
    F = 1.0
    for m in range(k, lo, -1):
        if m <= j_star:
            a = _g(law, j_star - m, top)
            q = (_g(law, k - m, top) - a) / (1.0 - a) if 1.0 - a > 1e-12 else 0.0
        else:
            q = _g(law, k - m, top)
        if q < 0.0:
            q = 0.0
        elif q > 1.0:
            q = 1.0
        w[m - lo] = F * q
        F *= 1.0 - q
    w[0] = F
    return k - lo + 1


@njit(cache=True, _nrt=False)
def now_estimate(C, xs, Ps, k, law, ls, y, v, w, ym, vm, y_k, v_k):
    """``now`` at tick k (the mixture over the command in force) into y, v; ``y_k``, ``v_k``: the output at index k
    (``commanded``, already computed); w, ym (H × p), vm are scratch."""
    H = xs.shape[0]
    p = C.shape[0]
    lo = ls[LS_C]
    if lo < k - H + 1:  # older than the history: folded into the oldest index held
        lo = k - H + 1
    if lo > k:
        lo = k
    n = in_force_weights(law, ls[LS_TOP], ls[LS_J], ls[LS_C], k, lo, w)
    for a in range(p):
        y[a] = 0.0
        v[a] = 0.0
    for e in range(n):
        if w[e] < W_MIN:
            continue
        if lo + e == k:
            _copy1(ym[e], y_k)
            _copy1(vm[e], v_k)
        else:
            s = (lo + e) % H
            _out(C, xs[s], Ps[s], ym[e], vm[e])
        for a in range(p):
            y[a] += w[e] * ym[e, a]
    for e in range(n):
        if w[e] < W_MIN:
            continue
        for a in range(p):
            d = ym[e, a] - y[a]
            v[a] += w[e] * (vm[e, a] + d * d)


@njit(cache=True, _nrt=False)
def calibrate(cal, pub, Rd, j, z, k):
    """Sample j (value z) against the ``now`` published at tick j (``pub[j % H]``: y then unscaled variance): move
    log λ (``cal[0]``) towards a CAL_MISS share of per-axis misses of the ±2σ band (λ·var + R). A sample older than
    the ring, or not yet published, is not used."""
    H = pub.shape[0]
    p = Rd.shape[0]
    if j < 1 or j >= k or j <= k - H:
        return
    lam = np.exp(cal[0])
    miss = 0.0
    for a in range(p):
        d = z[a] - pub[j % H, a]
        if d * d > 4.0 * (lam * pub[j % H, p + a] + Rd[a]):
            miss += 1.0
    cal[0] += CAL_GAIN * (miss / p - CAL_MISS)
    if cal[0] < CAL_LOG_MIN:
        cal[0] = CAL_LOG_MIN
    elif cal[0] > CAL_LOG_MAX:
        cal[0] = CAL_LOG_MAX
    cal[1] += 1.0


@njit(cache=True, inline="always")
def loop_learn(Rd, fl, law, ls, cal, pub, k_new, z_seq, z_echo, z_vals, memory, learn):
    """What the PSM samples (own tick ``z_seq``, echo ``z_echo``, values) of one tick teach before the filter runs:
    each calibrates the reported spread against the estimate once published for its tick; the law learns from each
    echo (unless ``learn`` is false: a law given in advance, only j* and c* move)."""
    for e in range(z_seq.shape[0]):
        calibrate(cal, pub, Rd, z_seq[e], z_vals[e], k_new)
    for e in range(z_seq.shape[0]):
        if learn:
            law_learn(law, ls, fl, z_seq[e], z_echo[e], k_new, memory)
        elif z_echo[e] <= z_seq[e] <= k_new and z_echo[e] >= 0:
            if z_seq[e] > ls[LS_J]:
                ls[LS_J] = z_seq[e]
            if z_echo[e] > ls[LS_C]:
                ls[LS_C] = z_echo[e]
    if learn and z_seq.shape[0]:
        law_update(law, ls)


@njit(cache=True, inline="always")
def loop_out(C, xs, Ps, st, law, ls, cal, pub, y_now, v_now, y_cmd, v_cmd, w, ym, vm):
    """After the filter's tick: ``commanded`` (the estimate at index k) and ``now`` (its variance scaled by λ;
    ``pub`` keeps it unscaled). Returns the age in ticks of the newest sample (k − j*)."""
    k = st[ST_K]
    H = xs.shape[0]
    _out(C, xs[k % H], Ps[k % H], y_cmd, v_cmd)
    now_estimate(C, xs, Ps, k, law, ls, y_now, v_now, w, ym, vm, y_cmd, v_cmd)
    p = C.shape[0]
    lam = np.exp(cal[0])
    for a in range(p):
        pub[k % H, a] = y_now[a]
        pub[k % H, p + a] = v_now[a]
        v_now[a] *= lam
    return k - ls[LS_J]


@njit(cache=True, _nrt=False)
def loop_tick(A, B, C, Q, Rd, is_delta, xs, Ps, rs, rl, zs, fl, st, law, ls, cal, pub, k_new, in_steps, in_vals,
              z_seq, z_echo, z_vals, memory, learn, u, AP, Pc, y_now, v_now, y_cmd, v_cmd, w, ym, vm):
    """One surgeon-side tick: master rows by their step; PSM samples (own tick ``z_seq``, echo ``z_echo``, values)
    applied as measurements at their echo after :func:`loop_learn`; then :func:`loop_out`. Returns the age in ticks
    of the newest sample (k − j*)."""
    loop_learn(Rd, fl, law, ls, cal, pub, k_new, z_seq, z_echo, z_vals, memory, learn)
    _tikf_tick(A, B, C, Q, Rd, is_delta, xs, Ps, rs, rl, zs, fl, st, k_new, in_steps, in_vals, z_echo, z_vals, u, AP,
               Pc)
    return loop_out(C, xs, Ps, st, law, ls, cal, pub, y_now, v_now, y_cmd, v_cmd, w, ym, vm)


@njit(cache=True, nogil=True)
def run_twoway(A, B, C, Q, Rd, is_delta, P0, H, law0, learn, memory, raw, Z, z_seq, z_echo, z_tick):
    """A whole trial at the surgeon side. Master row k is known at tick k (it is local). PSM sample ``z_seq[e]``
    with echo ``z_echo[e]`` arrives at tick ``z_tick[e]`` (events sorted by tick) carrying the recorded position of
    the command in force, ``Z[z_echo[e]]``. ``law0`` (3 × (M + 1)) is the starting law (copied); with ``learn``
    false it stays as given (the known-law reference). Returns now (Y, V), commanded (Y, V), the age in ticks of the
    newest sample at each tick, the filter's counters, the final law and calibration (log λ, samples used)."""
    N = raw.shape[0]
    n = A.shape[0]
    m = B.shape[1]
    p = C.shape[0]
    xs, Ps, rs, rl, zs, fl, st = start_ring(C, P0, H, m, raw[0], Z[0])
    law = law0.copy()
    ls = np.zeros(LS_LEN, np.int64)
    if not learn:
        ls[LS_TOP] = law.shape[1] - 1  # a law given whole
    cal = np.zeros(2)
    pub = np.zeros((H, 2 * p))
    Yn, Vn, Yc, Vc = np.empty((N, p)), np.empty((N, p)), np.empty((N, p)), np.empty((N, p))
    age = np.zeros(N, np.int64)
    _out(C, xs[0], Ps[0], Yc[0], Vc[0])
    Yn[0], Vn[0] = Yc[0], Vc[0]
    n_z = z_seq.shape[0]
    z_vals = np.empty((n_z, p))
    for e in range(n_z):
        z_vals[e] = Z[z_echo[e]]
    u, AP, Pc = np.empty(m), np.empty((n, n)), np.empty(n)
    w, ym, vm = np.empty(H), np.empty((H, p)), np.empty((H, p))
    one = np.zeros(1, np.int64)
    za = first_after_zero(z_tick)
    for k in range(1, N):
        zb = after(z_tick, za, k)
        one[0] = k
        # loop_tick in its parts, inlined: one call with its 37 arguments cost about 0.6 µs a tick more
        loop_learn(Rd, fl, law, ls, cal, pub, k, z_seq[za:zb], z_echo[za:zb], z_vals[za:zb], memory, learn)
        _tikf_tick(A, B, C, Q, Rd, is_delta, xs, Ps, rs, rl, zs, fl, st, k, one, raw[k:k + 1], z_echo[za:zb],
                   z_vals[za:zb], u, AP, Pc)
        age[k] = loop_out(C, xs, Ps, st, law, ls, cal, pub, Yn[k], Vn[k], Yc[k], Vc[k], w, ym, vm)
        za = zb
    return Yn, Vn, Yc, Vc, age, st, law, cal


@njit(cache=True, nogil=True)
def run_dead_reckoner(Z, raw, gain, is_delta, z_seq, z_echo, z_tick, ref_echo):
    """The dead reckoner: the newest sample received (by its own tick j) plus the master's motion since, through
    the model's static gain: ŷ_k = Z[c_j] + gain · (r_k − r_ref) on the increment columns, with r_ref the master at
    the sample's own tick j (``ref_echo`` false: where the instrument is now) or at its echo c_j (true: where it
    will be once the commands sent arrive)."""
    N, p = Z.shape
    m = raw.shape[1]
    Y = np.empty((N, p))
    Y[0] = Z[0]
    best_j, best_c = 0, 0
    za = first_after_zero(z_tick)
    for k in range(1, N):
        zb = after(z_tick, za, k)
        for e in range(za, zb):
            if z_seq[e] > best_j:
                best_j, best_c = z_seq[e], z_echo[e]
        za = zb
        ref = best_c if ref_echo else best_j
        for a in range(p):
            s = Z[best_c, a]
            for b in range(m):
                if is_delta[b]:
                    s += gain[a, b] * (raw[k, b] - raw[ref, b])
            Y[k, a] = s
    return Y


def known_law(delay_ns: np.ndarray, lost: np.ndarray, dt_ns: int, M: int, phase: float = 0.0) -> np.ndarray:
    """The forward law of a set of draws, exactly (a reference for tests and figures, never used live): G(l) is the
    share of commands that arrive within l ticks, as ``law`` (3 × (M + 1), counts left empty)."""
    lag = np.maximum(0, np.ceil(delay_ns / dt_ns - phase - 1e-12)).astype(np.int64)
    law = np.zeros((3, M + 1))
    ok = ~lost
    for l in range(M + 1):
        law[G, l] = float(np.mean(ok & (lag <= l)))
    return law


@njit(cache=True, _nrt=False)
def surgeon_advance_rows(sf, si, law, ls, cal, pub, k_new, buf, n, in_cols, z_cols, in_steps, in_tmp, z_seq, z_echo,
                         z_tmp, memory, out, w, ym, vm):
    """The live tick on whole wire rows: :func:`loop_tick` on the packed model and ring (``sf``, ``si`` as
    :func:`tikf.filters.kernels.packed_advance`). ``out`` (4 × p) receives now, its variance, commanded and its
    variance. Returns the age in ticks of the newest sample."""
    A, B, C, Q, Rd, isd, xs, Ps, rs, rl, zs, u, AP, Pc, fl, st = _views(sf, si)
    n_in, n_z = gather_rows(buf, n, in_cols, z_cols, in_steps, in_tmp, z_seq, z_echo, z_tmp)
    return loop_tick(A, B, C, Q, Rd, isd, xs, Ps, rs, rl, zs, fl, st, law, ls, cal, pub, k_new, in_steps[:n_in],
                     in_tmp[:n_in], z_seq[:n_z], z_echo[:n_z], z_tmp[:n_z], memory, True, u, AP, Pc, out[0], out[1],
                     out[2], out[3], w, ym, vm)


@njit(cache=True, _nrt=False)
def baselines_rows(buf, n, in_cols, z_cols, in_steps, in_tmp, z_seq, z_echo, z_tmp, k, raws, state, z_best, gain,
                   is_delta, zoh, dr):
    """zoh (the newest sample received, by its own tick) and dr (it plus the model's static gain × the master's
    motion since that tick) at tick ``k``, from the rows that arrived (:func:`_baselines`)."""
    n_in, n_z = gather_rows(buf, n, in_cols, z_cols, in_steps, in_tmp, z_seq, z_echo, z_tmp)
    _baselines(n_in, n_z, in_steps, in_tmp, z_seq, z_echo, z_tmp, k, raws, state, z_best, gain, is_delta, zoh, dr)


@njit(cache=True, _nrt=False)
def surgeon_baselines_rows(sf, si, law, ls, cal, pub, k_new, buf, n, in_cols, z_cols, in_steps, in_tmp, z_seq, z_echo,
                           z_tmp, memory, out, w, ym, vm, k, raws, state, z_best, gain, is_delta, zoh, dr):
    """:func:`surgeon_advance_rows` and :func:`baselines_rows` (at tick ``k``) on the same rows, gathered once, in
    one compiled call (the live estimator's tick of one instrument's position). Returns the age in ticks of the
    newest sample."""
    A, B, C, Q, Rd, isd, xs, Ps, rs, rl, zs, u, AP, Pc, fl, st = _views(sf, si)
    n_in, n_z = gather_rows(buf, n, in_cols, z_cols, in_steps, in_tmp, z_seq, z_echo, z_tmp)
    age = loop_tick(A, B, C, Q, Rd, isd, xs, Ps, rs, rl, zs, fl, st, law, ls, cal, pub, k_new, in_steps[:n_in],
                    in_tmp[:n_in], z_seq[:n_z], z_echo[:n_z], z_tmp[:n_z], memory, True, u, AP, Pc, out[0], out[1],
                    out[2], out[3], w, ym, vm)
    _baselines(n_in, n_z, in_steps, in_tmp, z_seq, z_echo, z_tmp, k, raws, state, z_best, gain, is_delta, zoh, dr)
    return age


@njit(cache=True, _nrt=False)
def _baselines(n_in, n_z, in_steps, in_tmp, z_seq, z_echo, z_tmp, k, raws, state, z_best, gain, is_delta, zoh, dr):
    """The baselines' tick on gathered rows: ``raws`` (H × m) rings the master rows by step; ``state`` holds the
    newest sample's tick and the newest master step; ``z_best`` its value."""
    H = raws.shape[0]
    for e in range(n_in):
        s = in_steps[e]
        if k - H < s <= k:
            _copy1(raws[s % H], in_tmp[e])
            if s > state[1]:
                state[1] = s
    for e in range(n_z):
        j = z_seq[e]
        if j > state[0] and 0 <= z_echo[e] <= j <= k:
            state[0] = j
            _copy1(z_best, z_tmp[e])
    ref = state[0] if state[0] > k - H else k - H + 1
    now = state[1]
    p = z_best.shape[0]
    for a in range(p):
        zoh[a] = z_best[a]
        s = z_best[a]
        for b in range(raws.shape[1]):
            if is_delta[b]:
                s += gain[a, b] * (raws[now % H, b] - raws[ref % H, b])
        dr[a] = s
