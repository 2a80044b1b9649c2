"""The live estimator's whole tick in one compiled call: every instrument's position filter with its baselines
(:func:`tikf.filters.twoway.surgeon_baselines_rows`) and the pose estimator of all orientations and jaws
(:func:`tikf.filters.pose_kernels.pose_advance_rows`), each reading its own columns of the same wire rows.

A Python call into numba costs about 90 ns per array argument (unboxing), and the three calls of a tick took some 90
arguments. Here every array of those estimators lives in two buffers, one of floats (``F``) and one of ints (``I``),
laid out once per trial by :class:`tikf.filters.LiveTick` (which points the estimators' own arrays at the same
memory, so that they read and start as before); the call takes those two, the tick and the rows. ``I`` starts with
a header (:data:`H_LEN` ints) and a directory: entry e (:data:`DIR` + 4e) is (offset, d0, d1, d2) of one array, in
``F`` or in ``I`` as the entry's place in the layout says. The kernels called are the same functions on the same
arrays, so the numbers are those of the separate calls, bit for bit. Like them it runs without numba's runtime (see
:mod:`tikf.filters.kernels`): its views count no references, and it allocates nothing — a tick with more rows than
its scratch holds is refused, :class:`tikf.filters.LiveTick` makes room first.
"""

from __future__ import annotations

from numba import njit

from tikf.filters.kernels import DIMS, ST_K, _view
from tikf.filters.pose_kernels import pose_advance_rows
from tikf.filters.twoway import surgeon_baselines_rows

# the header of ``I``
H_POS = 0  # position instruments (each a filter and its baselines)
H_POSE = 1  # 1: a pose estimator follows them
H_MEM = 2  # the position filters' law memory
H_PMEM = 3  # the pose estimator's
H_CAP = 4  # rows the scratch holds (more in one tick: scratch made for that tick)
H_W = 5  # the widest columns any reader reads of a row
H_LEN = 8
DIR = H_LEN  # the directory: 4 ints per entry

# the entries of one position instrument, from its base index POS_N · i: floats, then ints
SF, LAW, CAL, PUB, OUT, W, YM, VM, RAWS, ZBEST, GAIN, ZOH, DR = range(13)
SI, LS, INC, ZC, STATE, ISD = range(13, 19)
POS_N = 19
# the pose estimator's, from POS_N · (position instruments)
(PAR, QFE, KNOTS, VALS, MR, AN, AM, AJ, PLAW, PCAL, PPUB, PW, QS, POUT, T) = range(15)
(FL, PS, PLS, PINC, PZC) = range(15, 20)
POSE_N = 20
# after them: the scratch (floats, ints) and the ages (ints)
SCR_F, SCR_I, AGES = 0, 1, 2
TAIL_N = 3


@njit(cache=True, inline="always")
def _f1(F, I, e):
    d = DIR + 4 * e
    return _view(F, I[d], (I[d + 1],))


@njit(cache=True, inline="always")
def _f2(F, I, e):
    d = DIR + 4 * e
    return _view(F, I[d], (I[d + 1], I[d + 2]))


@njit(cache=True, inline="always")
def _f3(F, I, e):
    d = DIR + 4 * e
    return _view(F, I[d], (I[d + 1], I[d + 2], I[d + 3]))


@njit(cache=True, inline="always")
def _i1(I, e):
    d = DIR + 4 * e
    return _view(I, I[d], (I[d + 1],))


@njit(cache=True, _nrt=False)
def live_tick(F, I, k, buf, n):
    """Tick ``k`` of every estimator laid out in ``F``, ``I`` on the first ``n`` wire rows of ``buf`` (as
    :class:`tikf.filters.Arrivals` holds them): each position filter advanced to max(k, its step) with its baselines
    at k, then the pose estimator; each instrument's age in ticks of the newest sample in the ``AGES`` entry.
    Returns the last instrument's age."""
    P = I[H_POS]
    tail = POS_N * P + (POSE_N if I[H_POSE] else 0)
    w = I[H_W]
    if n > I[H_CAP]:
        raise ValueError("more rows than the scratch holds (LiveTick grows it before the call)")
    fs = _f1(F, I, tail + SCR_F)
    js = _i1(I, tail + SCR_I)
    in_steps, z_seq, z_echo = js[:n], js[n:2 * n], js[2 * n:3 * n]
    ages = _i1(I, tail + AGES)
    age = 0
    for i in range(P):
        b = POS_N * i
        sf, si = _f1(F, I, b + SF), _i1(I, b + SI)
        in_cols, z_cols = _i1(I, b + INC), _i1(I, b + ZC)
        in_tmp = _view(fs, 0, (n, in_cols.shape[0]))
        z_tmp = _view(fs, n * w, (n, z_cols.shape[0]))
        kf = si[DIMS + si[3] + ST_K]  # the filter's step (st[ST_K], after the flags of its H steps)
        age = surgeon_baselines_rows(sf, si, _f2(F, I, b + LAW), _i1(I, b + LS), _f1(F, I, b + CAL),
                                     _f2(F, I, b + PUB), k if k > kf else kf, buf, n, in_cols, z_cols, in_steps,
                                     in_tmp, z_seq, z_echo, z_tmp, I[H_MEM], _f2(F, I, b + OUT), _f1(F, I, b + W),
                                     _f2(F, I, b + YM), _f2(F, I, b + VM), k, _f2(F, I, b + RAWS), _i1(I, b + STATE),
                                     _f1(F, I, b + ZBEST), _f2(F, I, b + GAIN), _i1(I, b + ISD), _f1(F, I, b + ZOH),
                                     _f1(F, I, b + DR))
        ages[i] = age
    if I[H_POSE]:
        b = POS_N * P
        in_cols, z_cols = _i1(I, b + PINC), _i1(I, b + PZC)
        pose_advance_rows(_f2(F, I, b + PAR), _f2(F, I, b + QFE), _f2(F, I, b + KNOTS), _f3(F, I, b + VALS),
                          _f3(F, I, b + MR), _i1(I, b + FL), _i1(I, b + PS), _f2(F, I, b + AN), _f2(F, I, b + AM),
                          _f2(F, I, b + AJ), _f2(F, I, b + PLAW), _i1(I, b + PLS), _f2(F, I, b + PCAL),
                          _f3(F, I, b + PPUB), _f1(F, I, b + PW), _f2(F, I, b + QS), _f2(F, I, b + POUT),
                          _f2(F, I, b + T), k, buf, n, in_cols, z_cols, in_steps, _view(fs, 0, (n, in_cols.shape[0])),
                          z_seq, z_echo, _view(fs, n * w, (n, z_cols.shape[0])), I[H_PMEM])
    return age
