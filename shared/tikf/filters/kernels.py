"""Compiled (numba) Kalman-filter kernels shared by the offline batch runs and the live estimator.

Model convention (see :mod:`tikf.model`): x[k] = A x[k-1] + B u[k] + w,  y[k] = C x[k] + v, with R diagonal
(one scalar update per output dimension). The same per-tick functions run one tick at a time in the live
service and in a loop over whole trials offline, so both give the same numbers.

Inputs are handed to the kernels *raw* (the recorded master columns ``r``); a feature flagged ``is_delta``
becomes the increment since the last known master sample, other features are used as they are. A master
sample that never arrived contributes a zero increment (absolute features hold their last value); its
motion is then applied at the next master sample that does arrive.

Ring buffers (``H`` steps of history, slot ``i % H``) hold, per step i: the posterior ``xs[i]``, ``Ps[i]``,
the raw input ``rs[i]``, the last known raw input at or before i ``rl[i]``, the measurement ``zs[i]`` and
flags (bit 0: input known, bit 1: measurement present).

Every kernel that allocates nothing and returns no array is compiled without numba's runtime (``_nrt=False``): the
arrays it is handed are borrowed from its caller, which keeps them alive, so it counts no references. With the
runtime each array argument and each view (``xs[s]``) costs an atomic increment and decrement of its buffer's count:
some 2,000 per live 1 kHz tick, about half of its compiled time on this project's machine. numba refuses to compile
such a kernel if it would allocate or return an array; array copies are written as loops (:func:`_copy1`), since
numba's slice assignment may allocate a temporary. The whole-trial runners (``run_*``), which allocate their outputs,
keep the runtime and call the same kernels.
"""

from __future__ import annotations

import numpy as np
from numba import njit, types
from numba.core.imputils import impl_ret_borrowed
from numba.extending import intrinsic
from numba.np.arrayobj import make_array, populate_array

IN_KNOWN = 1
HAS_Z = 2

# counters in the int64 state array ``st``
ST_K = 0  # current step (last estimated)
ST_NEWEST = 1  # newest step with a measurement (-1: none)
ST_TOO_OLD = 2  # measurements/inputs older than the history (dropped)
ST_FUTURE = 3  # measurements/inputs for steps after the current one (dropped)
ST_DUP = 4  # second measurement/input for a step that has one (dropped)
ST_REPLAYED = 5  # steps recomputed because of late data (a cost figure)
ST_BASE = 6  # the starting step (its state came with the start; later data for it is a duplicate)
ST_LEN = 7


@intrinsic
def _view(typingctx, buf, start, shape):
    """``buf[start:start + prod(shape)].reshape(shape)`` for a C-contiguous 1-D ``buf``, without the call into
    numba's reshape helper (~30 ns each: the ten in :func:`_views` were a fifth of a live step). Same array, same
    results; no bounds check, so the caller checks the buffer's length once."""
    if not (isinstance(buf, types.Array) and buf.ndim == 1 and buf.layout == "C" and isinstance(start, types.Integer)
            and isinstance(shape, types.UniTuple) and isinstance(shape.dtype, types.Integer)):
        return None
    retty = types.Array(buf.dtype, shape.count, "C")

    def codegen(context, builder, sig, args):
        aryty, startty, shapety = sig.args
        ary = make_array(aryty)(context, builder, args[0])
        off = context.cast(builder, args[1], startty, types.intp)
        dims = [context.cast(builder, builder.extract_value(args[2], i), shapety.dtype, types.intp)
                for i in range(shapety.count)]
        strides = [ary.itemsize]
        for d in reversed(dims[1:]):
            strides.insert(0, builder.mul(strides[0], d))
        out = make_array(retty)(context, builder)
        populate_array(out, data=builder.gep(ary.data, [off]), shape=dims, strides=strides, itemsize=ary.itemsize,
                       meminfo=ary.meminfo, parent=ary.parent)
        return impl_ret_borrowed(context, builder, retty, out._getvalue())

    return retty(buf, start, shape), codegen


@njit(cache=True, inline="always")
def _copy1(dst, src):
    """dst[:] = src, element by element (numba's array assignment may allocate a temporary for overlapping memory,
    which the kernels without its runtime cannot do)."""
    for a in range(dst.shape[0]):
        dst[a] = src[a]


@njit(cache=True, inline="always")
def _copy2(dst, src):
    """dst[:, :] = src (2-D), element by element."""
    for a in range(dst.shape[0]):
        for b in range(dst.shape[1]):
            dst[a, b] = src[a, b]


@njit(cache=True, fastmath=True, _nrt=False)
def _predict(A, B, Q, x_prev, P_prev, u, x, P, AP):
    """x = A x_prev + B u ;  P = A P_prev Aᵀ + Q (written into x, P; AP is n×n scratch)."""
    n = A.shape[0]
    m = B.shape[1]
    for i in range(n):
        s = 0.0
        for j in range(n):
            s += A[i, j] * x_prev[j]
        for j in range(m):
            s += B[i, j] * u[j]
        x[i] = s
    # AP = A P_prev, skipping A's zeros (identified models are companion-like and mostly zero); zr: A's rows that
    # are all zero (bit i; rows from 63 on are not marked)
    AP[:, :] = 0.0
    zr = 0
    for i in range(n):
        zero = True
        for l in range(n):
            a = A[i, l]
            if a != 0.0:
                zero = False
                for j in range(n):
                    AP[i, j] += a * P_prev[l, j]
        if zero and i < 63:
            zr |= 1 << i
    # P = AP Aᵀ + Q, lower triangle then mirrored (P stays exactly symmetric). Where row i or j of A is zero every
    # term of the sum is ±0 (AP's row i is exactly zero, or A's row j), so P[i, j] is Q[i, j] in any order of summation
    for i in range(n):
        for j in range(i + 1):
            if (i < 63 and (zr >> i) & 1) or (j < 63 and (zr >> j) & 1):
                P[i, j] = Q[i, j]
                P[j, i] = Q[i, j]
                continue
            s = Q[i, j]
            for l in range(n):
                s += AP[i, l] * A[j, l]
            P[i, j] = s
            P[j, i] = s


@njit(cache=True, fastmath=True, _nrt=False)
def _update_sequential(C, Rd, x, P, z, Pc):
    """One scalar update per output dimension i (R diagonal):
    S = c P cᵀ + R_ii ;  K = P cᵀ / S ;  x = x + K (z_i − c x) ;  P = P − K c P."""
    n = x.shape[0]
    p = C.shape[0]
    for i in range(p):
        # Pc = P cᵀ  (P symmetric). When c has a single non-zero c_j (C selects a state, as identified models' does)
        # every other term is ±0 and Pc[a] = P[a, j] c_j in any order of summation
        col = -1
        for b in range(n):
            if C[i, b] != 0.0:
                col = b if col == -1 else -2
        if col >= 0:
            c = C[i, col]
            for a in range(n):
                Pc[a] = P[a, col] * c
        else:
            for a in range(n):
                s = 0.0
                for b in range(n):
                    s += P[a, b] * C[i, b]
                Pc[a] = s
        S = Rd[i]
        y = z[i]
        for a in range(n):
            S += C[i, a] * Pc[a]
            y -= C[i, a] * x[a]
        for a in range(n):
            x[a] += Pc[a] / S * y
        for a in range(n):
            ka = Pc[a] / S
            for b in range(a + 1):
                P[a, b] -= ka * Pc[b]
                P[b, a] = P[a, b]


@njit(cache=True, _nrt=False)
def _input_vector(B_cols, is_delta, r, r_prev, known, r_last, u):
    """u from the raw master row: increments for delta features, values otherwise; zero/hold when unknown."""
    for j in range(B_cols):
        if known:
            u[j] = r[j] - r_prev[j] if is_delta[j] else r[j]
        else:
            u[j] = 0.0 if is_delta[j] else r_last[j]


@njit(cache=True, _nrt=False)
def tikf_init(xs, Ps, rs, rl, zs, fl, st, x0, P0, r0, step0):
    """Start at ``step0`` with state x0, covariance P0 and master row r0 (all known)."""
    H = xs.shape[0]
    fl[:] = 0
    s = step0 % H
    _copy1(xs[s], x0)
    _copy2(Ps[s], P0)
    _copy1(rs[s], r0)
    _copy1(rl[s], r0)
    fl[s] = IN_KNOWN
    st[:] = 0
    st[ST_K] = step0
    st[ST_NEWEST] = step0
    st[ST_BASE] = step0


@njit(cache=True)
def tikf_tick(A, B, C, Q, Rd, is_delta, xs, Ps, rs, rl, zs, fl, st, k_new,
              in_steps, in_vals, z_steps, z_vals):
    """Advance the delay-aware filter to step ``k_new`` with the data that arrived since the last tick.

    ``in_steps``/``in_vals``: master rows by their sample step; ``z_steps``/``z_vals``: PSM measurements by
    their sample step. Late data is inserted at the step it was taken and the state is recomputed from
    there to ``k_new`` with the stored inputs and measurements (out-of-sequence-correct); data older than
    the history, for future steps, or duplicated is counted and dropped. Returns nothing; the estimate is
    ``xs[k_new % H]``, ``Ps[k_new % H]``.
    """
    n = A.shape[0]
    _tikf_tick(A, B, C, Q, Rd, is_delta, xs, Ps, rs, rl, zs, fl, st, k_new, in_steps, in_vals, z_steps, z_vals,
               np.empty(B.shape[1]), np.empty((n, n)), np.empty(n))


@njit(cache=True, _nrt=False)
def _insert(steps, vals, ring, fl, flag, st, k_new, oldest, base, start):
    """Put the rows ``vals`` of steps ``steps`` into ``ring`` (flagging them ``flag``): one for a future step, older
    than the history, or for a step that has one is counted and dropped. Returns the earliest step to recompute."""
    H = fl.shape[0]
    for e in range(steps.shape[0]):
        i = steps[e]
        if i > k_new:
            st[ST_FUTURE] += 1
            continue
        if i < oldest:
            st[ST_TOO_OLD] += 1
            continue
        s = i % H
        if i <= base or fl[s] & flag:
            st[ST_DUP] += 1
            continue
        _copy1(ring[s], vals[e])
        fl[s] |= flag
        if flag == HAS_Z and i > st[ST_NEWEST]:
            st[ST_NEWEST] = i
        if i < start:
            start = i
    return start


@njit(cache=True, _nrt=False)
def after(ticks, a, k):
    """The end of the run of events at tick ``k`` that starts at ``a`` (events sorted by tick)."""
    b = a
    while b < ticks.shape[0] and ticks[b] == k:
        b += 1
    return b


@njit(cache=True, _nrt=False)
def first_after_zero(ticks):
    """The first event after tick 0 (the initial state already holds sample 0)."""
    a = 0
    while a < ticks.shape[0] and ticks[a] <= 0:
        a += 1
    return a


@njit(cache=True, _nrt=False)
def _tikf_tick(A, B, C, Q, Rd, is_delta, xs, Ps, rs, rl, zs, fl, st, k_new, in_steps, in_vals, z_steps, z_vals,
               u, AP, Pc):
    """:func:`tikf_tick` with caller-owned scratch (u: m, AP: n×n, Pc: n), for loops that tick many times."""
    H = xs.shape[0]
    m = B.shape[1]
    k_old = st[ST_K]
    if k_new < k_old:
        k_new = k_old
    # open the new steps: nothing known yet
    for i in range(k_old + 1, k_new + 1):
        fl[i % H] = 0
    start = k_old + 1  # first step to (re)compute
    oldest = k_new - H + 2  # the earliest step whose predecessor is still held
    base = st[ST_BASE]
    start = _insert(in_steps, in_vals, rs, fl, IN_KNOWN, st, k_new, oldest, base, start)
    start = _insert(z_steps, z_vals, zs, fl, HAS_Z, st, k_new, oldest, base, start)
    for i in range(start, k_new + 1):
        s = i % H
        sp = (i - 1) % H
        known = (fl[s] & IN_KNOWN) != 0
        _input_vector(m, is_delta, rs[s], rl[sp], known, rl[sp], u)
        if known:
            _copy1(rl[s], rs[s])
        else:
            _copy1(rl[s], rl[sp])
        _predict(A, B, Q, xs[sp], Ps[sp], u, xs[s], Ps[s], AP)
        if fl[s] & HAS_Z:
            _update_sequential(C, Rd, xs[s], Ps[s], zs[s], Pc)
    st[ST_REPLAYED] += (k_new + 1 - start) - (k_new - k_old)
    st[ST_K] = k_new


@njit(cache=True, _nrt=False)
def tikf_step(A, B, C, Q, Rd, is_delta, xs, Ps, rs, rl, zs, fl, st, r, z, has_z, u, AP, Pc):
    """The common case in one call: the next step's master row and (optionally) its own measurement
    (u, AP, Pc: scratch of m, n×n and n)."""
    H = xs.shape[0]
    k = st[ST_K] + 1
    s = k % H
    sp = (k - 1) % H
    m = B.shape[1]
    _input_vector(m, is_delta, r, rl[sp], True, rl[sp], u)
    _copy1(rs[s], r)
    _copy1(rl[s], r)
    fl[s] = IN_KNOWN
    _predict(A, B, Q, xs[sp], Ps[sp], u, xs[s], Ps[s], AP)
    if has_z:
        _copy1(zs[s], z)
        fl[s] |= HAS_Z
        st[ST_NEWEST] = k
        _update_sequential(C, Rd, xs[s], Ps[s], z, Pc)
    st[ST_K] = k


@njit(cache=True, _nrt=False)
def _out(C, x, P, y, pv):
    """y = C x ; pv = diag(C P Cᵀ).

    Each sum is taken in the same order (over a, then b) for every p; with p = 3 the three sums are
    interleaved so that they do not wait on each other's additions (same result, bit for bit)."""
    p, n = C.shape
    if p == 3:
        y0 = 0.0
        y1 = 0.0
        y2 = 0.0
        for a in range(n):
            xa = x[a]
            y0 += C[0, a] * xa
            y1 += C[1, a] * xa
            y2 += C[2, a] * xa
        v0 = 0.0
        v1 = 0.0
        v2 = 0.0
        for a in range(n):
            c0 = C[0, a]
            c1 = C[1, a]
            c2 = C[2, a]
            for b in range(n):
                pab = P[a, b]
                v0 += c0 * pab * C[0, b]
                v1 += c1 * pab * C[1, b]
                v2 += c2 * pab * C[2, b]
        y[0] = y0
        y[1] = y1
        y[2] = y2
        pv[0] = v0
        pv[1] = v1
        pv[2] = v2
        return
    for i in range(p):
        s = 0.0
        for a in range(n):
            s += C[i, a] * x[a]
        y[i] = s
        v = 0.0
        for a in range(n):
            for b in range(n):
                v += C[i, a] * P[a, b] * C[i, b]
        pv[i] = v


@njit(cache=True)
def start_ring(C, P0, H, m, r0, z0):
    """The history ring of a whole-trial run (H steps: states, covariances, raw inputs, last known inputs,
    measurements, flags; the counters), started at step 0 from the master row r0 and the measurement z0."""
    n = C.shape[1]
    xs = np.zeros((H, n))
    Ps = np.zeros((H, n, n))
    rs = np.zeros((H, m))
    rl = np.zeros((H, m))
    zs = np.zeros((H, C.shape[0]))
    fl = np.zeros(H, np.int64)
    st = np.zeros(ST_LEN, np.int64)
    tikf_init(xs, Ps, rs, rl, zs, fl, st, np.linalg.pinv(C) @ z0, P0, r0, 0)
    return xs, Ps, rs, rl, zs, fl, st


@njit(cache=True, nogil=True)
def run_tikf(A, B, C, Q, Rd, is_delta, P0, H, raw, Z, in_sample, in_tick, z_sample, z_tick):
    """Whole trial offline. Deliveries are events sorted by tick (then arrival): master row ``in_sample[e]``
    arrives at tick ``in_tick[e]``, measurement ``z_sample[e]`` at tick ``z_tick[e]``. Returns the estimate
    published at each tick (N, p), its output variance (N, p), the age in steps of the newest measurement
    and the counters."""
    N = raw.shape[0]
    n = A.shape[0]
    m = B.shape[1]
    p = C.shape[0]
    xs, Ps, rs, rl, zs, fl, st = start_ring(C, P0, H, m, raw[0], Z[0])
    Y = np.empty((N, p))
    V = np.empty((N, p))
    age = np.empty(N, np.int64)
    _out(C, xs[0], Ps[0], Y[0], V[0])
    age[0] = 0
    n_in = in_sample.shape[0]
    n_z = z_sample.shape[0]
    # every event's values gathered once (each tick hands over a slice), and the scratch reused by all ticks
    in_vals = np.empty((n_in, m))
    for e in range(n_in):
        in_vals[e] = raw[in_sample[e]]
    z_vals = np.empty((n_z, p))
    for e in range(n_z):
        z_vals[e] = Z[z_sample[e]]
    u = np.empty(m)
    AP = np.empty((n, n))
    Pc = np.empty(n)
    ia, za = first_after_zero(in_tick), first_after_zero(z_tick)
    for k in range(1, N):
        ib, zb = after(in_tick, ia, k), after(z_tick, za, k)
        _tikf_tick(A, B, C, Q, Rd, is_delta, xs, Ps, rs, rl, zs, fl, st, k, in_sample[ia:ib], in_vals[ia:ib],
                   z_sample[za:zb], z_vals[za:zb], u, AP, Pc)
        s = k % H
        _out(C, xs[s], Ps[s], Y[k], V[k])
        age[k] = k - st[ST_NEWEST]
        ia = ib
        za = zb
    return Y, V, age, st


@njit(cache=True, _nrt=False)
def paper_tick(A, B, C, Q, Rd, x, P, u, z, xn, Pn, AP, Pc):
    """One step of Algorithm 1: x = A x + B u ; P = A P Aᵀ + Q ; then one scalar update per dimension of z
    (the caller holds the previous z on loss). xn, Pn, AP, Pc are scratch."""
    _predict(A, B, Q, x, P, u, xn, Pn, AP)
    _copy1(x, xn)
    _copy2(P, Pn)
    _update_sequential(C, Rd, x, P, z, Pc)


@njit(cache=True, nogil=True)
def run_paper(A, B, C, Q, Rd, P0, U, Z, z_sample, z_tick):
    """The paper's Algorithm 1 over a whole trial: per tick k predict with u[k], then take the measurement
    that arrived last at tick k — or, when none did (loss), the previous one again — and update each output
    dimension in turn. ``U`` are the inputs as the filter sees them."""
    N = U.shape[0]
    n = A.shape[0]
    p = C.shape[0]
    Cp = np.linalg.pinv(C)
    x = Cp @ Z[0]
    P = P0.copy()
    xn = np.empty(n)
    Pn = np.empty((n, n))
    AP = np.empty((n, n))
    Pc = np.empty(n)
    Y = np.empty((N, p))
    V = np.empty((N, p))
    z = Z[0].copy()
    _out(C, x, P, Y[0], V[0])
    za = first_after_zero(z_tick)
    for k in range(1, N):
        zb = after(z_tick, za, k)
        if zb > za:
            z[:] = Z[z_sample[zb - 1]]  # the last to arrive this tick wins; none: hold the previous sample
        za = zb
        paper_tick(A, B, C, Q, Rd, x, P, U[k], z, xn, Pn, AP, Pc)
        _out(C, x, P, Y[k], V[k])
    return Y, V


@njit(cache=True, nogil=True)
def run_zoh(Z, z_sample, z_tick):
    """What a display without an estimator shows: the newest (by sample index) measurement received."""
    N, p = Z.shape
    Y = np.empty((N, p))
    best = 0
    Y[0] = Z[0]
    za = first_after_zero(z_tick)
    for k in range(1, N):
        zb = after(z_tick, za, k)
        for e in range(za, zb):
            if z_sample[e] > best:
                best = z_sample[e]
        za = zb
        Y[k] = Z[best]
    return Y


# --- packed calling convention for the live per-step path ------------------------------------------------
# A Python→numba call costs about 0.15 µs per array argument, so the live filter hands over everything as
# one float buffer (model, then state, then scratch) and one int buffer (n, m, p, H, then the flags, then
# the counters), which these wrappers view as the arrays above.
DIMS = 4


@njit(cache=True, inline="always")
def _views(sf, si):
    n, m, p, H = si[0], si[1], si[2], si[3]
    if (sf.shape[0] < 2 * n * n + n * m + p * n + p + m + H * (n + n * n + 2 * m + p) + m + n * n + n
            or si.shape[0] < DIMS + H + ST_LEN):
        raise ValueError("packed buffers too small for their dimensions")
    o = 0
    A = _view(sf, o, (n, n))
    o += n * n
    B = _view(sf, o, (n, m))
    o += n * m
    C = _view(sf, o, (p, n))
    o += p * n
    Q = _view(sf, o, (n, n))
    o += n * n
    Rd = sf[o:o + p]
    o += p
    isd = sf[o:o + m]  # 1.0 / 0.0: read by truth value, as the flags are (a view, not a new array)
    o += m
    xs = _view(sf, o, (H, n))
    o += H * n
    Ps = _view(sf, o, (H, n, n))
    o += H * n * n
    rs = _view(sf, o, (H, m))
    o += H * m
    rl = _view(sf, o, (H, m))
    o += H * m
    zs = _view(sf, o, (H, p))
    o += H * p
    u = sf[o:o + m]
    o += m
    AP = _view(sf, o, (n, n))
    o += n * n
    Pc = sf[o:o + n]
    return A, B, C, Q, Rd, isd, xs, Ps, rs, rl, zs, u, AP, Pc, si[DIMS:DIMS + H], si[DIMS + H:]


def model_buffer_len(n, m, p):
    return 2 * n * n + n * m + p * n + p + m


def state_buffer_len(n, m, p, H):
    return H * (n + n * n + 2 * m + p) + m + n * n + n


@njit(cache=True, _nrt=False)
def packed_step(sf, si, r, z, has_z):
    """:func:`tikf_step` on the packed buffers."""
    A, B, C, Q, Rd, isd, xs, Ps, rs, rl, zs, u, AP, Pc, fl, st = _views(sf, si)
    tikf_step(A, B, C, Q, Rd, isd, xs, Ps, rs, rl, zs, fl, st, r, z, has_z, u, AP, Pc)


@njit(cache=True)
def packed_tick(sf, si, k_new, in_steps, in_vals, z_steps, z_vals):
    """:func:`tikf_tick` on the packed buffers."""
    A, B, C, Q, Rd, isd, xs, Ps, rs, rl, zs, _u, _AP, _Pc, fl, st = _views(sf, si)
    tikf_tick(A, B, C, Q, Rd, isd, xs, Ps, rs, rl, zs, fl, st, k_new, in_steps, in_vals, z_steps, z_vals)


@njit(cache=True, _nrt=False)
def packed_advance(sf, si, k_new, in_steps, in_vals, z_steps, z_vals, y, pv):
    """:func:`packed_tick`, then y = C x, pv = diag(C P Cᵀ) at the new step; returns the age of the newest
    measurement in steps (one compiled call per live tick)."""
    A, B, C, Q, Rd, isd, xs, Ps, rs, rl, zs, u, AP, Pc, fl, st = _views(sf, si)
    _tikf_tick(A, B, C, Q, Rd, isd, xs, Ps, rs, rl, zs, fl, st, k_new, in_steps, in_vals, z_steps, z_vals, u, AP, Pc)
    H = xs.shape[0]
    s = st[ST_K] % H
    _out(C, xs[s], Ps[s], y, pv)
    return st[ST_K] - st[ST_NEWEST]


ROW_VALUES = 3  # an Arrivals row: kind, step, echo, then the values


@njit(cache=True, _nrt=False)
def gather_rows(buf, n, in_cols, z_cols, in_steps, in_tmp, z_seq, z_echo, z_tmp):
    """Split the first ``n`` rows of ``buf`` (kind, step, echo, values…; kind 0 a master row, 1 a PSM row) into the
    master rows' steps and read columns ``in_cols`` and the PSM rows' own steps, echoes and columns ``z_cols``;
    returns (number of master rows, number of PSM rows)."""
    n_in = 0
    n_z = 0
    for e in range(n):
        if buf[e, 0] == 0.0:
            in_steps[n_in] = np.int64(buf[e, 1])
            for c in range(in_cols.shape[0]):
                in_tmp[n_in, c] = buf[e, ROW_VALUES + in_cols[c]]
            n_in += 1
        else:
            z_seq[n_z] = np.int64(buf[e, 1])
            z_echo[n_z] = np.int64(buf[e, 2])
            for c in range(z_cols.shape[0]):
                z_tmp[n_z, c] = buf[e, ROW_VALUES + z_cols[c]]
            n_z += 1
    return n_in, n_z


@njit(cache=True, _nrt=False)
def packed_advance_rows(sf, si, k_new, buf, n, in_cols, z_cols, in_steps, in_tmp, z_seq, z_echo, z_tmp, y, pv):
    """:func:`packed_advance` on whole wire rows (:func:`gather_rows`; each PSM row is a measurement at its echo,
    the command index it measures)."""
    n_in, n_z = gather_rows(buf, n, in_cols, z_cols, in_steps, in_tmp, z_seq, z_echo, z_tmp)
    return packed_advance(sf, si, k_new, in_steps[:n_in], in_tmp[:n_in], z_echo[:n_z], z_tmp[:n_z], y, pv)
