"""The estimators: ``tikf`` (delay-aware), ``paper`` (the paper's Algorithm 1), ``zoh`` (no model) and ``dr``
(a dead reckoner: the newest sample plus the master's motion since, through the model's static gain).

Each has a whole-trial offline runner (compiled, see :mod:`tikf.filters.kernels` and, for the surgeon-side
estimator of the two-way loop, :mod:`tikf.filters.twoway`) and a per-tick object for the live estimator; both
call the same compiled functions.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from tikf import pose
from tikf.data.columns import column_slice
from tikf.errors import ModelError
from tikf.features import parse_feature
from tikf.filters import kernels as K
from tikf.filters import pose_kernels as PS
from tikf.filters import twoway as TW
from tikf.model import JawMap, OrientationMap, StateSpaceModel, output_column

FILTERS = ("tikf", "paper", "zoh")
LOOP_FILTERS = ("tikf", "paper", "zoh", "dr")  # every estimator of the two-way loop (same draws)
LAW_MEMORY = 4096  # echoes the forward law remembers (counts halve after that many)


@dataclass(frozen=True)
class Arrays:
    """A model as contiguous arrays for the kernels, plus how raw master columns become inputs."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    Q: np.ndarray
    Rd: np.ndarray
    is_delta: np.ndarray  # per input column: increment (True) or value (False)
    columns: np.ndarray  # the 76-column indices of the raw master inputs
    P0: np.ndarray

    @classmethod
    def of(cls, model: StateSpaceModel, p0_scale: float | None = None) -> Arrays:
        A, B, C, Q, R = model.matrices()
        cols, delta = [], []
        for name in model.inputs:
            sl, d = parse_feature(name)
            cols += list(range(sl.start, sl.stop))
            delta += [d] * (sl.stop - sl.start)
        # the first sample is known up to the sensor's noise: start each state with that uncertainty
        scale = float(np.max(np.diag(R))) if p0_scale is None else p0_scale
        P0 = np.eye(A.shape[0]) * scale
        return cls(A, B, C, Q, np.ascontiguousarray(np.diag(R)), np.array(delta, dtype=np.bool_),
                   np.array(cols, dtype=np.int64), P0)

    def raw(self, kin: np.ndarray) -> np.ndarray:
        """The raw master columns the model reads, (N, m)."""
        return np.ascontiguousarray(kin[:, self.columns], dtype=np.float64)

    def static_gain(self, horizon_s: float = 10.0, rate_hz: float = 30.0) -> np.ndarray:
        """(p, m): how far the output has moved ``horizon_s`` after a unit step of each raw master column (a unit
        increment at one step): C A^N B — the dead reckoner's gain (0.5 I on JIGSAWS' position increments)."""
        N = max(1, int(round(horizon_s * rate_hz)))
        return np.ascontiguousarray(self.C @ np.linalg.matrix_power(self.A, N) @ self.B)

    def inputs(self, raw: np.ndarray) -> np.ndarray:
        """u[k] for a fully known master stream (increments for delta columns, zero at k = 0)."""
        U = raw.copy()
        d = self.is_delta
        U[1:, d] = raw[1:, d] - raw[:-1, d]
        U[0, d] = 0.0
        return U


_EMPTY_I = np.zeros(0, np.int64)


def _tick_then_estimate(self, step, in_steps, in_vals, z_steps, z_vals):
    """``advance`` for the filters without a combined kernel: :meth:`tick`, then :meth:`estimate`."""
    self.tick(step, in_steps, in_vals, z_steps, z_vals)
    return self.estimate()


class Arrivals:
    """What arrived since the last tick: whole wire rows (``width`` values) of the master (kind 0) and the PSM
    (kind 1) by sample step — a PSM row with its echo, the sequence number of the command in force when it was taken
    (a master row's echo is its step). :meth:`add` only keeps a reference; :meth:`pack` copies the rows added since
    the last pack into one reused buffer (rows of kind, step, echo, values; doubled when full), each row converted
    once by one C call (``struct``), from which every reader (each instrument's position filter and baselines, the
    pose estimator) takes its own columns (:class:`Columns`)."""

    def __init__(self, width: int = 38, capacity: int = 16):
        self.width = width
        self._added: list[tuple] = []
        self.buf = np.zeros((capacity, K.ROW_VALUES + width))
        self.n = 0  # rows packed
        self._row = struct.Struct(f"={K.ROW_VALUES + width}d")  # one buffer row: native doubles, no padding
        self._bytes = memoryview(self.buf).cast("B")  # what struct writes into (cheaper than the array itself)

    def add(self, kind: int, step: int, row, echo: int | None = None) -> None:
        """Hold ``row`` (``width`` numbers) of sample ``step``; kind 0: master, 1: PSM (``echo``: the command in
        force when it was taken; by default its own step, as on a perfect forward link)."""
        self._added.append((kind, step, step if echo is None else echo, row))

    def pack(self) -> None:
        """Copy the rows added since the last pack (or :meth:`clear`) into ``buf``; ``n`` is the number of rows held
        (a second pack with nothing added in between copies nothing). A row of another length raises ValueError."""
        added = self._added
        n = len(added)
        if n == self.n:
            return
        if n > self.buf.shape[0]:
            grown = np.zeros((max(n, 2 * self.buf.shape[0]), K.ROW_VALUES + self.width))
            grown[:self.n] = self.buf[:self.n]
            self.buf = grown
            self._bytes = memoryview(grown).cast("B")
        into, size, buf = self._row.pack_into, self._row.size, self._bytes
        for e in range(self.n, n):
            kind, step, echo, row = added[e]
            if len(row) != self.width:
                raise ValueError(f"a row of {len(row)} values where {self.width} are read")
            into(buf, e * size, float(kind), float(step), float(echo), *row)  # floats: struct converts them fastest
        self.n = n

    def added(self) -> list[tuple]:
        """The rows added since the last :meth:`clear`, in order: (kind, step, echo, *values) each (a new list)."""
        return [(kind, step, echo, *row) for kind, step, echo, row in self._added]

    def clear(self) -> None:
        self._added.clear()
        self.n = 0

    def held(self, kind: int, cols: Columns) -> tuple[np.ndarray, np.ndarray]:
        """(steps, ``cols``' columns of the rows) of ``kind`` added since the last clear, as new arrays; a PSM row's
        step is its echo (the command index it measures)."""
        self.pack()
        b = self.buf[:self.n]
        b = b[b[:, 0] == kind]
        return b[:, 2 if kind else 1].astype(np.int64), \
            np.ascontiguousarray(b[:, K.ROW_VALUES:][:, cols.z_cols if kind else cols.in_cols])


class Columns:
    """Where one reader's values sit in the whole rows an :class:`Arrivals` holds — the master's ``in_cols``, the
    PSM's ``z_cols`` — and that reader's scratch for the compiled tick (grown with the Arrivals' buffer)."""

    def __init__(self, in_cols, z_cols, width: int = 38):
        self.in_cols = np.ascontiguousarray(in_cols, dtype=np.int64)
        self.z_cols = np.ascontiguousarray(z_cols, dtype=np.int64)
        for cols in (self.in_cols, self.z_cols):
            if cols.size and not (0 <= cols.min() and cols.max() < width):
                raise ValueError(f"columns {cols.tolist()} outside a {width}-value row")
        self.width = width
        self._alloc(16)

    @classmethod
    def of(cls, model: StateSpaceModel) -> Columns:
        """A position model's columns in the 38-value wire rows: its raw master inputs and its instrument's
        position."""
        sl = column_slice(output_column(model))
        return cls(Arrays.of(model).columns, np.arange(sl.start, sl.stop) - 38)

    def _alloc(self, cap: int) -> None:
        self.in_steps, self.in_tmp = np.zeros(cap, np.int64), np.zeros((cap, self.in_cols.size))
        self.z_seq, self.z_echo, self.z_tmp = np.zeros(cap, np.int64), np.zeros(cap, np.int64), \
            np.zeros((cap, self.z_cols.size))

    def args(self, arr: Arrivals) -> tuple:
        """What the compiled ticks read of ``arr`` (packed here): its rows and their number, these columns and
        this reader's scratch."""
        arr.pack()
        if arr.buf.shape[0] > self.in_steps.shape[0]:
            self._alloc(arr.buf.shape[0])
        return (arr.buf, arr.n, self.in_cols, self.z_cols, self.in_steps, self.in_tmp, self.z_seq, self.z_echo,
                self.z_tmp)


class _NoColumns:
    """The columns of a model whose names place nothing in the wire rows (a test's ``x, y, z``): reading rows with
    it says so."""

    def __getattr__(self, name):
        raise ValueError("this model's inputs and outputs name no wire columns: give the filter columns=Columns(...)")


def _columns(model: StateSpaceModel, columns: Columns | None):
    """``columns``, else the model's own in the wire rows (:meth:`Columns.of`), else :class:`_NoColumns`."""
    if columns is not None:
        return columns
    try:
        return Columns.of(model)
    except (ModelError, ValueError):
        return _NoColumns()


def _advance_loop_single(self, step: int, arr: Arrivals, baselines: Baselines | None = None,
                         base_step: int | None = None) -> tuple[np.ndarray, int]:
    """``advance_loop`` for the filters with one estimate: ``commanded`` is their estimate too."""
    if baselines is not None:
        baselines.advance(step if base_step is None else base_step, arr)
    y, v, age = self.advance_rows(step, arr)
    out = np.empty((4, y.size))
    out[0], out[1], out[2], out[3] = y, v, y, v
    return out, age


def _advance_rows_via_advance(self, step: int, arr: Arrivals):
    """``advance_rows`` for the filters without a combined kernel: select the columns, then :meth:`advance`."""
    (ins, rows), (zst, zs) = arr.held(0, self.cols), arr.held(1, self.cols)
    return self.advance(step, ins, rows, zst, zs)


def run_offline(ar: Arrays, raw: np.ndarray, Z: np.ndarray, z_events: tuple[np.ndarray, np.ndarray],
                in_events: tuple[np.ndarray, np.ndarray] | None = None, history: int = 64,
                which=FILTERS) -> dict[str, dict]:
    """Run the named filters over one trial. ``Z`` are the true PSM positions (what the sensor sent);
    ``z_events``/``in_events`` are (sample, tick) deliveries sorted by tick; ``in_events=None`` means the
    master stream arrives undelayed (the paper's experiment)."""
    N = raw.shape[0]
    if in_events is None:
        ar_n = np.arange(N, dtype=np.int64)
        in_events = (ar_n, ar_n)
    zs, zt = (np.ascontiguousarray(a, dtype=np.int64) for a in z_events)
    out = {}
    if "tikf" in which:
        Y, V, age, st = K.run_tikf(ar.A, ar.B, ar.C, ar.Q, ar.Rd, ar.is_delta, ar.P0, int(history), raw,
                                   np.ascontiguousarray(Z), in_events[0], in_events[1], zs, zt)
        out["tikf"] = {"y": Y, "var": V, "age": age,
                       "counters": dict(zip(("k", "newest", "too_old", "future", "duplicate", "replayed", "base"),
                                            map(int, st), strict=True))}
    if "paper" in which:
        U = ar.inputs(raw)
        Y, V = K.run_paper(ar.A, ar.B, ar.C, ar.Q, ar.Rd, ar.P0, U, np.ascontiguousarray(Z), zs, zt)
        out["paper"] = {"y": Y, "var": V}
    if "zoh" in which:
        out["zoh"] = {"y": K.run_zoh(np.ascontiguousarray(Z), zs, zt)}
    return out


def run_loop(ar: Arrays, raw: np.ndarray, Z: np.ndarray, run, history: int = 64, which=LOOP_FILTERS,
             rate_hz: float = 30.0, law: np.ndarray | None = None, memory: int = LAW_MEMORY) -> dict[str, dict]:
    """Run the named estimators at the surgeon side of one trial through the loop (``run``: a
    :class:`tikf.loop.LoopRun`): the master is local (row k known at tick k); PSM samples arrive as ``run`` says,
    each carrying the recorded position of its command in force. ``tikf`` gives ``now`` (``y``, ``var``) and
    ``commanded`` (``y_commanded``, ``var_commanded``); ``dr`` gives ``y`` (now) and ``y_commanded``. ``law``: a
    forward law to use as known instead of learning it (a reference; see :func:`tikf.filters.twoway.known_law`)."""
    zs, ze, zt = (np.ascontiguousarray(a, dtype=np.int64) for a in (run.z_seq, run.z_echo, run.z_tick))
    Z = np.ascontiguousarray(Z)
    out = {}
    if "tikf" in which:
        learn = law is None
        law0 = np.zeros((3, int(history))) if learn else np.ascontiguousarray(law, dtype=np.float64)
        if learn:
            TW.law_reset(law0, np.zeros(TW.LS_LEN, np.int64))
        Yn, Vn, Yc, Vc, age, st, law1, cal = TW.run_twoway(ar.A, ar.B, ar.C, ar.Q, ar.Rd, ar.is_delta, ar.P0,
                                                           int(history), law0, learn, int(memory), raw, Z, zs, ze, zt)
        top = int(np.max(np.nonzero(law1[TW.ARRIVED] + law1[TW.AT_RISK])[0], initial=0)) if learn else law1.shape[1] - 1
        G = law1[TW.G].copy()
        G[top + 1:] = G[top]
        out["tikf"] = {"y": Yn, "var": Vn, "y_commanded": Yc, "var_commanded": Vc, "age": age, "law": G,
                       "variance_scale": float(np.exp(cal[0])),
                       "counters": dict(zip(("k", "newest", "too_old", "future", "duplicate", "replayed", "base"),
                                            map(int, st), strict=True))}
    if "paper" in which:
        Y, V = K.run_paper(ar.A, ar.B, ar.C, ar.Q, ar.Rd, ar.P0, ar.inputs(raw), Z, ze, zt)
        out["paper"] = {"y": Y, "var": V}
    if "zoh" in which:
        out["zoh"] = {"y": K.run_zoh(Z, ze, zt)}
    if "dr" in which:
        gain = ar.static_gain(rate_hz=rate_hz)
        out["dr"] = {"y": TW.run_dead_reckoner(Z, raw, gain, ar.is_delta, zs, ze, zt, False),
                     "y_commanded": TW.run_dead_reckoner(Z, raw, gain, ar.is_delta, zs, ze, zt, True)}
    return out


class TikfFilter:
    """The delay-aware estimator, one tick at a time (live use). Steps are sample indices of the trial. ``columns``:
    where its master inputs and measurements sit in the wire rows of an :class:`Arrivals` (default: the model's,
    :meth:`Columns.of`)."""

    def __init__(self, model: StateSpaceModel, history: int = 64, columns: Columns | None = None):
        self.ar = a = Arrays.of(model)
        self.cols = _columns(model, columns)
        n, m, p = a.A.shape[0], a.B.shape[1], a.C.shape[0]
        self.H = H = int(history)
        if H < 2:
            raise ValueError("history must hold at least 2 steps")
        model = np.concatenate([a.A.ravel(), a.B.ravel(), a.C.ravel(), a.Q.ravel(), a.Rd,
                                a.is_delta.astype(np.float64)])
        assert model.size == K.model_buffer_len(n, m, p)
        self._sf = np.zeros(model.size + K.state_buffer_len(n, m, p, H))
        self._sf[:model.size] = model
        self._si = np.zeros(K.DIMS + H + K.ST_LEN, np.int64)
        self._si[:K.DIMS] = (n, m, p, H)
        self._n, self._model_len = n, model.size
        self._bind_views()
        self._Cp = np.linalg.pinv(a.C)
        self._y = np.zeros(p)
        self._v = np.zeros(p)
        self._ya, self._va = np.zeros(p), np.zeros(p)  # advance_rows' results
        self._m, self._p = m, p
        self.started = False

    def _bind_views(self) -> None:
        """The views into the packed buffers ``_sf``, ``_si``, for the unpacked kernels and for reading the estimate
        (made again when the buffers move: :class:`LiveTick`)."""
        n, m, p, H = self._n, self.ar.B.shape[1], self.ar.C.shape[0], self.H
        o = self._model_len
        views = []
        for shape in ((H, n), (H, n, n), (H, m), (H, m), (H, p)):
            size = int(np.prod(shape))
            views.append(self._sf[o:o + size].reshape(shape))
            o += size
        self.xs, self.Ps, self.rs, self.rl, self.zs = views
        self.fl = self._si[K.DIMS:K.DIMS + H]
        self.st = self._si[K.DIMS + H:]

    def start(self, step: int, raw0: np.ndarray, z0: np.ndarray) -> None:
        """Begin at sample ``step`` from a known master row and PSM position."""
        x0 = self._Cp @ np.asarray(z0, dtype=np.float64)
        K.tikf_init(self.xs, self.Ps, self.rs, self.rl, self.zs, self.fl, self.st, x0, self.ar.P0,
                    np.asarray(raw0, dtype=np.float64), int(step))
        self.started = True

    def tick(self, step: int, in_steps=_EMPTY_I, in_vals=None, z_steps=_EMPTY_I, z_vals=None) -> None:
        """Advance to ``step`` using what arrived: master rows and PSM measurements by their sample step."""
        m, p = self._m, self._p
        in_vals = np.zeros((0, m)) if in_vals is None else np.asarray(in_vals, dtype=np.float64).reshape(-1, m)
        z_vals = np.zeros((0, p)) if z_vals is None else np.asarray(z_vals, dtype=np.float64).reshape(-1, p)
        K.packed_tick(self._sf, self._si, int(step),
                      np.asarray(in_steps, dtype=np.int64), in_vals, np.asarray(z_steps, dtype=np.int64), z_vals)

    def step(self, raw: np.ndarray, z: np.ndarray | None) -> None:
        """The common case: the next sample's master row and, unless lost, its own PSM measurement."""
        if z is None:
            K.packed_step(self._sf, self._si, raw, self._y, False)
        else:
            K.packed_step(self._sf, self._si, raw, z, True)

    def advance(self, step: int, in_steps: np.ndarray, in_vals: np.ndarray, z_steps: np.ndarray,
                z_vals: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """:meth:`tick` then :meth:`estimate` in one compiled call; the arrays must already be int64 steps and
        float64 rows of (·, m) and (·, p) (the live estimator's hot path)."""
        y, v = np.empty(self._p), np.empty(self._p)
        c = np.ascontiguousarray  # a no-op on C arrays; another layout would compile another kernel mid-trial
        age = K.packed_advance(self._sf, self._si, int(step), c(in_steps), c(in_vals), c(z_steps), c(z_vals), y, v)
        return y, v, int(age)

    def advance_rows(self, step: int, arr: Arrivals) -> tuple[np.ndarray, np.ndarray, int]:
        """:meth:`advance` with what ``arr`` holds (it is not cleared); the position and variance returned
        are this filter's buffers, overwritten by the next call."""
        age = K.packed_advance_rows(self._sf, self._si, int(step), *self.cols.args(arr), self._ya, self._va)
        return self._ya, self._va, int(age)

    @property
    def k(self) -> int:
        return int(self.st[K.ST_K])

    def estimate(self) -> tuple[np.ndarray, np.ndarray, int]:
        """(position y = C x, its variance diag(C P Cᵀ), age of the newest measurement in steps)."""
        s = self.k % self.H
        K._out(self.ar.C, self.xs[s], self.Ps[s], self._y, self._v)
        return self._y.copy(), self._v.copy(), self.k - int(self.st[K.ST_NEWEST])

    def counters(self) -> dict[str, int]:
        keys = ("too_old", "future", "duplicate", "replayed")
        return {k: int(self.st[i]) for k, i in zip(keys, (K.ST_TOO_OLD, K.ST_FUTURE, K.ST_DUP, K.ST_REPLAYED),
                                                    strict=True)}


class SurgeonFilter(TikfFilter):
    """The surgeon-side estimator of the two-way loop, one tick at a time (live use): :class:`TikfFilter` in command
    index, plus the forward law learnt from the echoes and the calibrated mixture over the command in force (see
    :mod:`tikf.filters.twoway`). :meth:`advance_loop` gives ``now`` and ``commanded``; the same compiled tick as
    :func:`run_loop`, so live and offline give the same numbers."""

    def __init__(self, model: StateSpaceModel, history: int = 64, memory: int = LAW_MEMORY,
                 columns: Columns | None = None):
        super().__init__(model, history, columns)
        p = self._p
        self.memory = int(memory)
        self.law = np.zeros((3, self.H))
        self.ls = np.zeros(TW.LS_LEN, np.int64)
        self.cal = np.zeros(2)
        self.pub = np.zeros((self.H, 2 * p))
        self.out = np.zeros((4, p))
        self._w, self._ym, self._vm = np.zeros(self.H), np.zeros((self.H, p)), np.zeros((self.H, p))

    def start(self, step: int, raw0: np.ndarray, z0: np.ndarray) -> None:
        super().start(step, raw0, z0)
        TW.law_reset(self.law, self.ls)
        self.ls[TW.LS_J] = self.ls[TW.LS_C] = int(step)
        self.cal[:] = 0.0
        self.pub[:] = 0.0

    def advance_loop(self, step: int, arr: Arrivals, baselines: Baselines | None = None,
                     base_step: int | None = None) -> tuple[np.ndarray, int]:
        """Apply what ``arr`` holds (not cleared) and advance to ``step``; returns (rows now, var now, commanded,
        var commanded — this filter's buffer, overwritten by the next call — and the age in ticks of the newest
        sample). ``baselines`` (on the same columns): advanced too, to ``base_step`` (default ``step``), in the same
        compiled call — what :meth:`Baselines.advance` would give."""
        if baselines is None:
            age = TW.surgeon_advance_rows(self._sf, self._si, self.law, self.ls, self.cal, self.pub, int(step),
                                          *self.cols.args(arr), self.memory, self.out, self._w, self._ym, self._vm)
        else:
            b = baselines
            age = TW.surgeon_baselines_rows(self._sf, self._si, self.law, self.ls, self.cal, self.pub, int(step),
                                            *self.cols.args(arr), self.memory, self.out, self._w, self._ym, self._vm,
                                            int(step if base_step is None else base_step), b.raws, b.state, b.z_best,
                                            b.gain, b.is_delta, b.zoh, b.dr)
        return self.out, int(age)

    def counters(self) -> dict[str, int]:
        return {**super().counters(), "variance_scale_milli": int(round(1000 * np.exp(self.cal[0])))}


class Baselines:
    """zoh and the dead reckoner at each live tick, beside any estimator (the figures a surgeon's display would show
    without one): the newest sample received, and it plus the master's motion since its tick through the model's
    static gain — as :func:`run_loop`'s ``zoh`` and ``dr``. ``columns`` as :class:`TikfFilter`'s."""

    def __init__(self, model: StateSpaceModel, history: int = 64, columns: Columns | None = None):
        a = Arrays.of(model)
        self.cols = _columns(model, columns)
        self.gain = a.static_gain(rate_hz=model.rate_hz)
        self.is_delta = a.is_delta
        self.raws = np.zeros((int(history), a.B.shape[1]))
        self.state = np.zeros(2, np.int64)
        self.z_best = np.zeros(a.C.shape[0])
        self.zoh, self.dr = np.zeros(a.C.shape[0]), np.zeros(a.C.shape[0])

    def start(self, step: int, raw0: np.ndarray, z0: np.ndarray) -> None:
        self.raws[:] = np.asarray(raw0, dtype=np.float64)
        self.state[:] = int(step)
        self.z_best[:] = np.asarray(z0, dtype=np.float64)

    def advance(self, step: int, arr: Arrivals) -> tuple[np.ndarray, np.ndarray]:
        """(zoh, dr) at ``step`` after what ``arr`` holds (packed, not cleared) — buffers overwritten next call."""
        TW.baselines_rows(*self.cols.args(arr), int(step), self.raws, self.state, self.z_best, self.gain,
                          self.is_delta, self.zoh, self.dr)
        return self.zoh, self.dr


class PaperFilter:
    """The paper's Algorithm 1, one tick at a time: the measurement that arrived last this tick is used as
    if current; when none arrived the previous one is used again."""

    def __init__(self, model: StateSpaceModel, history: int = 0, columns: Columns | None = None):
        self.ar = a = Arrays.of(model)
        self.cols = _columns(model, columns)
        n, m, p = a.A.shape[0], a.B.shape[1], a.C.shape[0]
        self.x = np.zeros(n)
        self.P = np.zeros((n, n))
        self._scratch = (np.zeros(n), np.zeros((n, n)), np.zeros((n, n)), np.zeros(n))
        self.z = np.zeros(p)
        self.k = 0
        self.newest = 0
        self._rows: dict[int, np.ndarray] = {}
        self._last_row = np.zeros(m)
        self._y, self._v = np.zeros(p), np.zeros(p)

    def start(self, step: int, raw0: np.ndarray, z0: np.ndarray) -> None:
        self.x = np.linalg.pinv(self.ar.C) @ np.asarray(z0, dtype=np.float64)
        self.P = self.ar.P0.copy()
        self.z = np.array(z0, dtype=np.float64)
        self.k = self.newest = int(step)
        self._last_row = np.array(raw0, dtype=np.float64)
        self._rows.clear()

    def tick(self, step: int, in_steps=_EMPTY_I, in_vals=None, z_steps=_EMPTY_I, z_vals=None) -> None:
        a = self.ar
        for i, s in enumerate(np.asarray(in_steps, dtype=np.int64)):
            if s > self.k:
                self._rows[int(s)] = np.asarray(in_vals, dtype=np.float64).reshape(-1, a.B.shape[1])[i]
        zs = np.asarray(z_steps, dtype=np.int64)
        if zs.size:
            self.z = np.asarray(z_vals, dtype=np.float64).reshape(-1, a.C.shape[0])[-1].copy()
            self.newest = max(self.newest, int(zs.max()))
        while self.k < step:
            self.k += 1
            row = self._rows.pop(self.k, None)
            u = np.where(a.is_delta, 0.0, self._last_row)
            if row is not None:
                u = np.where(a.is_delta, row - self._last_row, row)
                self._last_row = row
            K.paper_tick(a.A, a.B, a.C, a.Q, a.Rd, self.x, self.P, u, self.z, *self._scratch)

    advance = _tick_then_estimate
    advance_rows = _advance_rows_via_advance
    advance_loop = _advance_loop_single

    def estimate(self) -> tuple[np.ndarray, np.ndarray, int]:
        K._out(self.ar.C, self.x, self.P, self._y, self._v)
        return self._y.copy(), self._v.copy(), self.k - self.newest

    def counters(self) -> dict[str, int]:
        return {}


class ZohFilter:
    """No model: the newest measurement (by sample index) received so far."""

    def __init__(self, model: StateSpaceModel, history: int = 0, columns: Columns | None = None):
        self.cols = _columns(model, columns)
        p = len(model.outputs)
        self.z = np.zeros(p)
        self._zero = np.zeros(p)
        self.k = 0
        self.newest = 0

    def start(self, step: int, raw0: np.ndarray, z0: np.ndarray) -> None:
        self.z = np.array(z0, dtype=np.float64)
        self.k = self.newest = int(step)

    def tick(self, step: int, in_steps=_EMPTY_I, in_vals=None, z_steps=_EMPTY_I, z_vals=None) -> None:
        zs = np.asarray(z_steps, dtype=np.int64)
        if zs.size and zs.max() > self.newest:
            i = int(np.argmax(zs))
            self.z = np.asarray(z_vals, dtype=np.float64).reshape(-1, self.z.size)[i].copy()
            self.newest = int(zs[i])
        self.k = max(self.k, int(step))

    advance = _tick_then_estimate
    advance_rows = _advance_rows_via_advance
    advance_loop = _advance_loop_single

    def estimate(self) -> tuple[np.ndarray, np.ndarray, int]:
        return self.z.copy(), self._zero.copy(), self.k - self.newest

    def counters(self) -> dict[str, int]:
        return {}


LIVE = {"tikf": SurgeonFilter, "paper": PaperFilter, "zoh": ZohFilter}


class PoseArrays:
    """The instruments' orientation and jaw maps as the pose kernels read them (:mod:`tikf.filters.pose_kernels`),
    and where each instrument's master and PSM values sit in a 76-column trial row and in a 38-value wire row."""

    def __init__(self, instruments, history: int = 64):
        """``instruments``: (master arm e.g. ``mtm_left``, PSM arm e.g. ``psm_right``, orientation map or None, jaw map
        or None) per instrument; a map reads as :class:`tikf.model.OrientationMap` / :class:`tikf.model.JawMap`."""
        I = len(instruments)
        K = max([len(j.grip_rad) for *_, j in instruments if j is not None] or [2])
        L = max([len(_lag_maps(j)) for *_, j in instruments if j is not None] or [1])
        self.par, self.qfe = np.zeros((I, PS.NPAR)), np.zeros((I, 8))
        self.knots, self.vals = np.zeros((I, K)), np.zeros((I, 1 + L, K))
        self.qfe[:, 0] = self.qfe[:, 4] = 1.0
        self.sides = []
        cols76 = {0: [], 1: []}
        for i, (mtm, psm, rot, jaw) in enumerate(instruments):
            self.sides.append(psm.split("_")[1])
            for kind, arm in ((0, mtm), (1, psm)):
                r = column_slice(f"{arm}.rot")
                cols76[kind] += [*range(r.start, r.stop), column_slice(f"{arm}.grip").start]
            if rot is not None:
                self.par[i, PS.P_ROT] = 1.0
                self.par[i, PS.P_FIXED] = 1.0 if rot.family == "fixed" else 0.0
                self.par[i, PS.P_QR], self.par[i, PS.P_RR] = rot.q_rad2_per_tick, rot.r_rad2
                self.qfe[i, :4] = pose.quat(np.asarray(rot.F, dtype=np.float64))
                self.qfe[i, 4:] = pose.quat(np.asarray(rot.E, dtype=np.float64))
            if jaw is not None:
                n, lags = len(jaw.grip_rad), _lag_maps(jaw)
                self.par[i, [PS.P_JAW, PS.P_KNOTS, PS.P_FLAT, PS.P_QJ, PS.P_RJ, PS.P_LAGS, PS.P_RHO]] = \
                    1.0, n, 0.0 if jaw.family == "affine" else 1.0, jaw.q_rad2_per_tick, jaw.r_rad2, len(lags), \
                    getattr(jaw, "offset_ar", 0.0)
                rng = list(getattr(jaw, "jaw_range_rad", None) or [-np.inf, np.inf])
                self.par[i, [PS.P_JLO, PS.P_JHI]] = rng
                self.knots[i, :n] = jaw.grip_rad
                self.knots[i, n:] = self.knots[i, n - 1]
                for r, v in enumerate([jaw.jaw_rad, *lags]):
                    self.vals[i, r, :n] = v
                    self.vals[i, r, n:] = v[-1]
        self.I, self.H = I, int(history)
        self.mtm76 = np.array(cols76[0], np.int64)  # I × ROW columns of the master in a trial row
        self.psm76 = np.array(cols76[1], np.int64)
        self.mtm38, self.psm38 = self.mtm76, self.psm76 - 38  # in the wire's 38-value rows

    @property
    def any(self) -> bool:
        """Whether any instrument has an orientation or a jaw map."""
        return bool(np.any(self.par[:, [PS.P_ROT, PS.P_JAW]] != 0.0))

    def rows(self, kin: np.ndarray, kind: int) -> np.ndarray:
        """(N, I, ROW) of the master (kind 0) or the PSM (1) from 76-column kinematics."""
        cols = self.psm76 if kind else self.mtm76
        return np.ascontiguousarray(kin[:, cols].reshape(len(kin), self.I, PS.ROW), dtype=np.float64)


def _lag_maps(jaw) -> list:
    """A jaw map's per-lag maps f_l (values at its knots); a static map is its own single lag."""
    return list(getattr(jaw, "lag_jaw_rad", None) or [jaw.jaw_rad])


def run_pose(pa: PoseArrays, kin: np.ndarray, run, memory: int = LAW_MEMORY) -> dict:
    """Orientation and jaw of every instrument of ``pa`` over one trial through the loop (``run``, a
    :class:`tikf.loop.LoopRun`): ``out`` (N × I × OUT, :mod:`tikf.filters.pose_kernels`'s layout), the final
    calibration and the rows refused."""
    zs, ze, zt = (np.ascontiguousarray(a, dtype=np.int64) for a in (run.z_seq, run.z_echo, run.z_tick))
    out, cal, bad = PS.run_pose(pa.par, pa.qfe, pa.knots, pa.vals, pa.H, pa.H, int(memory), pa.rows(kin, 0),
                                pa.rows(kin, 1), zs, ze, zt)
    return {"out": out, "variance_scale": np.exp(cal[:, [0, 2]]), "refused": int(bad)}


class PoseEstimator:
    """The orientation and jaw of every instrument, one tick at a time (live use): the same compiled tick as
    :func:`run_pose`, on the whole wire rows an :class:`Arrivals` holds (it reads its own columns of them, so the
    position filters and this share one), so live and offline give the same numbers. :meth:`advance` returns the
    outputs (I × OUT, :mod:`tikf.filters.pose_kernels`' layout; this object's buffer, overwritten by the next call)."""

    def __init__(self, pa: PoseArrays, memory: int = LAW_MEMORY):
        self.pa = pa
        self.memory = int(memory)
        (self.mr, self.fl, self.ps, self.an, self.am, self.aj, self.law, self.ls, self.cal, self.pub, self.w, self.qs,
         self.out, self.t) = PS.pose_state(pa.I, pa.H, pa.H)
        self.cols = Columns(pa.mtm38, pa.psm38)

    def start(self, step: int, mtm_row, psm_row) -> None:
        """Begin at sample ``step`` from its 38-value master and PSM rows; a rotation in them that is not one is a
        ValueError."""
        pa = self.pa
        m0 = np.asarray(mtm_row, dtype=np.float64)[pa.mtm38].reshape(pa.I, PS.ROW)
        z0 = np.asarray(psm_row, dtype=np.float64)[pa.psm38].reshape(pa.I, PS.ROW)
        q = np.zeros(4)
        for i in range(pa.I):
            for row, what in ((m0[i], "master"), (z0[i], "instrument")):
                if pa.par[i, PS.P_ROT] and not PS.rot_quat(np.ascontiguousarray(row[:9]), q):
                    raise ValueError(f"the {pa.sides[i]} {what}'s rotation at step {step} is not a rotation")
        PS.pose_init(pa.par, pa.qfe, pa.knots, pa.vals, self.mr, self.fl, self.ps, self.an, self.am, self.aj, self.law,
                     self.ls, self.cal, self.pub, int(step), m0, z0, self.t)
        PS.pose_out(pa.par, pa.qfe, pa.knots, pa.vals, self.mr, self.fl, self.ps, self.an, self.am, self.aj, self.law,
                    self.ls, self.cal, self.pub, self.w, self.qs, self.out, self.t)

    def advance(self, step: int, arr: Arrivals) -> np.ndarray:
        """Apply the rows ``arr`` holds (packed here, not cleared) and advance to ``step``."""
        pa = self.pa
        PS.pose_advance_rows(pa.par, pa.qfe, pa.knots, pa.vals, self.mr, self.fl, self.ps, self.an, self.am, self.aj,
                             self.law, self.ls, self.cal, self.pub, self.w, self.qs, self.out, self.t, int(step),
                             *self.cols.args(arr), self.memory)
        return self.out

    @property
    def k(self) -> int:
        return int(self.ps[PS.PS_K])

    def counters(self) -> dict[str, int]:
        """Rows refused (a rotation that is not one) and the calibrated scales (×1000) per instrument."""
        out = {"rejected_rotation": int(self.ps[PS.PS_BAD])}
        for i, side in enumerate(self.pa.sides):
            out[f"orientation_scale_milli_{side}"] = int(round(1000 * np.exp(self.cal[i, 0])))
            out[f"jaw_scale_milli_{side}"] = int(round(1000 * np.exp(self.cal[i, 2])))
        return out


class LiveTick:
    """Every instrument's position filter (:class:`SurgeonFilter`) with its :class:`Baselines`, and the pose estimator
    (or None), ticked by one compiled call (:func:`tikf.filters.fused.live_tick`) on the rows an :class:`Arrivals`
    holds — what ``advance_loop`` of each then ``advance`` of the pose would do, the same numbers bit for bit.

    Their arrays are laid out in two buffers and the estimators' own attributes are pointed at them (their contents
    kept), so that :meth:`SurgeonFilter.start`, :meth:`PoseEstimator.start`, their counters and the outputs read as
    before (``filter.out``, ``baselines.zoh``/``dr``, ``pose.out``; ``outs`` lists the first three per instrument).
    ``capacity``: rows a tick's scratch holds; a tick with more lays everything out again with room for them."""

    def __init__(self, pairs: list, pose: PoseEstimator | None = None, capacity: int = 16):
        from tikf.filters import fused as FU

        self.pairs, self.pose = list(pairs), pose
        self._entries = []  # (in F, object or None, its attribute or an array): in the order of fused's entries
        w = 1
        for f, b in self.pairs:
            if not isinstance(f, SurgeonFilter) or not isinstance(b, Baselines):
                raise TypeError("LiveTick ticks SurgeonFilter and Baselines pairs")
            fl = [(f, "_sf"), (f, "law"), (f, "cal"), (f, "pub"), (f, "out"), (f, "_w"), (f, "_ym"), (f, "_vm"),
                  (b, "raws"), (b, "z_best"), (b, "gain"), (b, "zoh"), (b, "dr")]
            it = [(f, "_si"), (f, "ls"), (None, f.cols.in_cols), (None, f.cols.z_cols), (b, "state"),
                  (None, b.is_delta.astype(np.int64))]
            self._entries += [(True, o, a) for o, a in fl] + [(False, o, a) for o, a in it]
            w = max(w, f.cols.in_cols.size, f.cols.z_cols.size)
        if len({f.memory for f, _ in self.pairs}) > 1:
            raise ValueError("the position filters of one LiveTick share one law memory")
        if pose is not None:
            pa = pose.pa
            fl = [(None, pa.par), (None, pa.qfe), (None, pa.knots), (None, pa.vals)] + \
                [(pose, a) for a in ("mr", "an", "am", "aj", "law", "cal", "pub", "w", "qs", "out", "t")]
            it = [(pose, "fl"), (pose, "ps"), (pose, "ls"), (None, pose.cols.in_cols), (None, pose.cols.z_cols)]
            self._entries += [(True, o, a) for o, a in fl] + [(False, o, a) for o, a in it]
            w = max(w, pose.cols.in_cols.size, pose.cols.z_cols.size)
        self._w = w
        self._FU = FU
        self.ages = np.zeros(max(1, len(self.pairs)), np.int64)
        self._layout(int(capacity))  # (also ``outs``: each instrument's outputs, in the buffers)
        self._kernel = FU.live_tick

    def _layout(self, cap: int) -> None:
        """Lay every array out in new buffers (contents kept) with scratch for ``cap`` rows, and point the estimators'
        attributes at them."""
        FU, w = self._FU, self._w
        entries = self._entries + [(True, None, np.zeros(2 * cap * w)), (False, None, np.zeros(3 * cap, np.int64)),
                                   (False, self, "ages")]
        arrays = [(is_f, o, a, getattr(o, a) if o is not None else a) for is_f, o, a in entries]
        n_f = sum(x.size for is_f, _o, _a, x in arrays if is_f)
        head = FU.DIR + 4 * len(arrays)
        n_i = head + sum(x.size for is_f, _o, _a, x in arrays if not is_f)
        F, I = np.zeros(max(1, n_f)), np.zeros(n_i, np.int64)
        I[FU.H_POS], I[FU.H_POSE] = len(self.pairs), self.pose is not None
        I[FU.H_MEM] = self.pairs[0][0].memory if self.pairs else 0
        I[FU.H_PMEM] = self.pose.memory if self.pose is not None else 0
        I[FU.H_CAP], I[FU.H_W] = cap, w
        of, oi = 0, head
        for e, (is_f, o, a, x) in enumerate(arrays):
            if x.ndim > 3 or x.dtype != (np.float64 if is_f else np.int64):
                raise TypeError(f"{a if isinstance(a, str) else 'an array'}: {x.dtype}, {x.ndim} dimensions")
            buf, at = (F, of) if is_f else (I, oi)
            v = buf[at:at + x.size].reshape(x.shape)
            v[...] = x
            I[FU.DIR + 4 * e:FU.DIR + 4 * e + 4] = (at, *x.shape, *[0] * (3 - x.ndim))
            if is_f:
                of += x.size
            else:
                oi += x.size
            if o is not None:
                setattr(o, a, v)
        for f, _b in self.pairs:
            f._bind_views()
        self.F, self.I, self.cap = F, I, cap
        self.outs = [(f.out, b.zoh, b.dr) for f, b in self.pairs]

    def advance(self, step: int, arr: Arrivals) -> int:
        """Apply the rows ``arr`` holds (packed here, not cleared) and advance every estimator to ``step``; the last
        instrument's age in ticks of the newest sample (each one's in ``ages``)."""
        arr.pack()
        if arr.n > self.cap:  # a burst (after a stall): room for it, everything laid out again (outputs too)
            self._layout(max(arr.n, 2 * self.cap))
        return self._kernel(self.F, self.I, step, arr.buf, arr.n)


def warm_up(name: str, model) -> None:
    """Compile (or load from numba's cache) every kernel the live estimator calls — the position filter ``name`` and
    the baselines, one tick at a time and on whole wire rows, and the pose estimator (orientation and jaw), and for
    ``tikf`` all of them in one call (:class:`LiveTick`) — so the first real tick does not. ``model``: a
    :class:`tikf.model.Model` or a position model alone."""
    pos = model.position() if hasattr(model, "instruments") else model
    a = Arrays.of(pos)
    m, p = a.B.shape[1], a.C.shape[0]
    w = max(m, p, 1)
    cols = Columns(np.arange(m), np.arange(p), width=w)
    f = LIVE[name](pos, history=8, columns=cols)
    f.start(0, np.zeros(m), np.zeros(p))
    f.advance(2, np.array([1], np.int64), np.zeros((1, m)), np.array([1], np.int64), np.zeros((1, p)))
    arr = Arrivals(width=w)
    arr.add(0, 3, np.zeros(w))
    arr.add(1, 3, np.zeros(w), echo=2)
    f.advance_rows(4, arr)
    f.advance_loop(5, arr)
    b = Baselines(pos, history=8, columns=cols)
    b.start(0, np.zeros(m), np.zeros(p))
    b.advance(5, arr)
    f.advance_loop(6, arr, b)
    # the pose kernels, on rows whose every rotation block is the identity (the maps' values do not matter here)
    eye = np.eye(3).ravel().tolist()
    rot = OrientationMap(family="frame", F=np.eye(3).tolist(), E=np.eye(3).tolist(), q_rad2_per_tick=1e-6,
                         r_rad2=1e-6, horizon_ticks=1)
    jaw = JawMap(family="monotone", grip_rad=[0.0, 1.0], jaw_rad=[0.0, 1.0], q_rad2_per_tick=1e-6, r_rad2=1e-6,
                 horizon_ticks=1)
    pa = PoseArrays([("mtm_left", "psm_right", rot, jaw), ("mtm_right", "psm_left", rot, jaw)], history=8)
    row = np.zeros(38)
    for cols38 in (pa.mtm38, pa.psm38):
        for blk in cols38.reshape(pa.I, PS.ROW):
            row[blk[:9]] = eye
    est = PoseEstimator(pa)
    est.start(0, row, row)
    arr = Arrivals()
    arr.add(0, 1, row)
    arr.add(1, 1, row, echo=1)
    est.advance(2, arr)
    if name == "tikf":  # the live tick of every estimator in one call (LiveTick)
        cols38 = Columns(np.arange(m), np.arange(p))
        f, b = SurgeonFilter(pos, history=8, columns=cols38), Baselines(pos, history=8, columns=cols38)
        live = LiveTick([(f, b)], est)
        f.start(2, row[:m], row[:p])
        b.start(2, row[:m], row[:p])
        arr.clear()
        arr.add(0, 3, row)
        arr.add(1, 3, row, echo=2)
        live.advance(3, arr)
