"""The filters against filterpy (to 1e-9) and against plain-Python references."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from tikf.filters import Arrays, TikfFilter, run_offline
from tikf.model import from_arrays
from tikf.network import Condition, LinkModel, delivery_ticks

TOL = 1e-9


def _model(n=4, seed=1, delta=(True, True, False)):
    """A random stable model with numbers of order one; inputs: two increment features and one value."""
    rng = np.random.default_rng(seed)
    A = np.eye(n) * 0.9 + 0.05 * rng.standard_normal((n, n))
    B = 0.5 * rng.standard_normal((n, 3))
    C = rng.standard_normal((3, n))
    L = 0.1 * rng.standard_normal((n, n))
    Q = L @ L.T + 0.01 * np.eye(n)
    R = np.diag(rng.uniform(0.01, 0.1, 3))
    # input names: x/y of mtm_left as increments, gripper as a value
    names = ["mtm_left.pos.delta"] if all(delta) else ["mtm_left.linvel.delta", "mtm_left.grip"]
    if not all(delta):
        B = 0.5 * rng.standard_normal((n, 4))
    return from_arrays("test", 30.0, names, ["x", "y", "z"], A, B, C, Q, R)


def _trial(model, N=120, seed=2):
    """Raw master columns (a random walk) and true outputs (the model simulated with small noise)."""
    rng = np.random.default_rng(seed)
    ar = Arrays.of(model)
    raw = np.cumsum(rng.standard_normal((N, ar.B.shape[1])), axis=0)
    U = ar.inputs(raw)
    x = np.zeros(ar.A.shape[0])
    Z = np.zeros((N, 3))
    for k in range(N):
        x = ar.A @ x + ar.B @ U[k] if k else x
        Z[k] = ar.C @ x + 0.05 * rng.standard_normal(3)
    return ar, raw, Z


def _kf(ar, z0):
    kf = KalmanFilter(dim_x=ar.A.shape[0], dim_z=3, dim_u=ar.B.shape[1])
    kf.F, kf.B, kf.H, kf.Q, kf.R = ar.A, ar.B, ar.C, ar.Q, np.diag(ar.Rd)
    kf.x = (np.linalg.pinv(ar.C) @ z0).reshape(-1, 1)
    kf.P = ar.P0.copy()
    return kf


def _events(N, cond, seed):
    lost, d = LinkModel(cond, seed).packets(N)
    return delivery_ticks(d, lost, int(1e9 / 30))


def _effective_inputs(ar, raw, known):
    """u[i] as the filter must see it when only the master rows in ``known`` (bool per step) arrived."""
    U = np.zeros_like(raw)
    last = raw[0].copy()
    for i in range(1, raw.shape[0]):
        if known[i]:
            U[i] = np.where(ar.is_delta, raw[i] - last, raw[i])
            last = raw[i].copy()
        else:
            U[i] = np.where(ar.is_delta, 0.0, last)
    return U


@pytest.mark.parametrize("delta", [(True, True, True), (True, False, True)])
def test_paper_filter_matches_filterpy(delta):
    """The paper's Algorithm 1 (hold the last sample on loss, sequential scalar updates) equals filterpy's
    predict/update fed the same held measurements, to 1e-9."""
    model = _model(delta=delta)
    ar, raw, Z = _trial(model)
    ev = _events(len(Z), Condition(delay_ms=20, jitter_ms=15, loss=0.3), seed=3)
    out = run_offline(ar, raw, Z, ev, which=("paper",))["paper"]
    U = ar.inputs(raw)
    kf = _kf(ar, Z[0])
    z = Z[0].copy()
    ref = [ar.C @ kf.x.ravel()]
    for k in range(1, len(Z)):
        for j in ev[0][ev[1] == k]:
            z = Z[j]
        kf.predict(u=U[k].reshape(-1, 1))
        kf.update(z.reshape(-1, 1))
        ref.append(ar.C @ kf.x.ravel())
    np.testing.assert_allclose(out["y"], np.array(ref), atol=TOL, rtol=0)


def test_tikf_without_impairment_matches_filterpy():
    """With every sample on time, the tikf filter is the textbook Kalman filter (filterpy) to 1e-9,
    including the output variance diag(C P Cᵀ)."""
    model = _model()
    ar, raw, Z = _trial(model)
    out = run_offline(ar, raw, Z, _events(len(Z), Condition(), 0), which=("tikf",))["tikf"]
    U = ar.inputs(raw)
    kf = _kf(ar, Z[0])
    for k in range(1, len(Z)):
        kf.predict(u=U[k].reshape(-1, 1))
        kf.update(Z[k].reshape(-1, 1))
        np.testing.assert_allclose(out["y"][k], ar.C @ kf.x.ravel(), atol=TOL, rtol=0)
        np.testing.assert_allclose(out["var"][k], np.diag(ar.C @ kf.P @ ar.C.T), atol=TOL, rtol=0)
    assert (out["age"] == 0).all()


@pytest.mark.parametrize("cmd_impaired", [False, True])
def test_tikf_is_out_of_sequence_correct(cmd_impaired):
    """Under delay, jitter (reordering) and loss on the feedback path — and optionally on the command
    path — the estimate published at each tick equals filterpy run in sample order over exactly the data
    that had arrived by that tick (late samples applied at the time they were taken), to 1e-9."""
    model = _model(delta=(True, False, True))
    ar, raw, Z = _trial(model, N=90)
    N = len(Z)
    zev = _events(N, Condition(delay_ms=90, jitter_ms=60, loss=0.25), seed=5)
    iev = _events(N, Condition(delay_ms=40, jitter_ms=40, loss=0.2), seed=6) if cmd_impaired else None
    out = run_offline(ar, raw, Z, zev, in_events=iev, history=N + 2, which=("tikf",))["tikf"]
    z_tick = np.full(N, N + 10)
    z_tick[zev[0]] = zev[1]
    in_tick = np.arange(N)
    if iev is not None:
        in_tick = np.full(N, N + 10)
        in_tick[iev[0]] = iev[1]
        in_tick[0] = 0
    for k in range(1, N):
        U = _effective_inputs(ar, raw, in_tick <= k)
        kf = _kf(ar, Z[0])
        for i in range(1, k + 1):
            kf.predict(u=U[i].reshape(-1, 1))
            if z_tick[i] <= k:
                kf.update(Z[i].reshape(-1, 1))
        np.testing.assert_allclose(out["y"][k], ar.C @ kf.x.ravel(), atol=TOL, rtol=0)
        newest = max([i for i in range(k + 1) if z_tick[i] <= k] + [0])
        assert out["age"][k] == k - newest
    assert out["counters"]["replayed"] > 0


def test_lost_sample_is_predict_only():
    """A lost sample leads to prediction only — never an update with a stale measurement — so the output
    variance grows through a gap and shrinks when data returns."""
    model = _model()
    ar, raw, Z = _trial(model, N=40)
    keep = np.array([j for j in range(40) if not 10 <= j < 20])
    out = run_offline(ar, raw, Z, (keep, keep), which=("tikf",))["tikf"]
    v = out["var"].sum(axis=1)
    assert np.all(np.diff(v[10:20]) > 0)
    assert v[20] < v[19]
    assert list(out["age"][10:20]) == list(range(1, 11))


def test_live_filter_equals_offline_batch():
    """The per-tick object the live estimator uses gives the same estimates as the offline batch run."""
    model = _model(delta=(True, False, True))
    ar, raw, Z = _trial(model, N=150)
    zev = _events(len(Z), Condition(delay_ms=70, jitter_ms=30, loss=0.2), seed=8)
    out = run_offline(ar, raw, Z, zev, history=16, which=("tikf",))["tikf"]
    f = TikfFilter(model, history=16)
    f.start(0, raw[0], Z[0])
    for k in range(1, len(Z)):
        js = zev[0][zev[1] == k]
        f.tick(k, [k], raw[k], js, Z[js])
        y, var, age = f.estimate()
        np.testing.assert_allclose(y, out["y"][k], atol=TOL, rtol=0)
        assert age == out["age"][k]
    assert f.counters()["too_old"] == out["counters"]["too_old"]


def test_step_equals_tick():
    """The one-call common path (next master row plus its own measurement, or none) equals the general
    tick."""
    model = _model()
    ar, raw, Z = _trial(model, N=60)
    a, b = TikfFilter(model), TikfFilter(model)
    a.start(0, raw[0], Z[0])
    b.start(0, raw[0], Z[0])
    for k in range(1, 60):
        lost = k % 7 == 0
        a.step(raw[k], None if lost else Z[k])
        b.tick(k, [k], raw[k], [] if lost else [k], None if lost else Z[k])
        np.testing.assert_allclose(a.estimate()[0], b.estimate()[0], atol=TOL, rtol=0)


def test_history_bounds_and_bad_steps_are_counted():
    """Measurements older than the history, for future steps, or duplicated are counted and dropped,
    leaving the estimate as if they had never come."""
    model = _model()
    ar, raw, Z = _trial(model, N=40)
    f, g = TikfFilter(model, history=8), TikfFilter(model, history=8)
    for h in (f, g):
        h.start(0, raw[0], Z[0])
    for k in range(1, 30):
        f.tick(k, [k], raw[k])
        g.tick(k, [k], raw[k])
    f.tick(30, [30], raw[30], [5, 31, 29, 29], Z[[5, 31, 29, 29]])
    g.tick(30, [30], raw[30], [29], Z[[29]])
    assert f.counters()["too_old"] == 1 and f.counters()["future"] == 1 and f.counters()["duplicate"] == 1
    np.testing.assert_allclose(f.estimate()[0], g.estimate()[0], atol=TOL, rtol=0)


def test_zoh_shows_newest_received():
    """The no-model baseline shows the newest sample (by index) received so far, ignoring older late ones."""
    Z = np.arange(30, dtype=float).reshape(10, 3)
    ev = (np.array([1, 3, 2, 5, 4]), np.array([1, 3, 4, 6, 7]))
    ar = Arrays.of(_model())
    y = run_offline(ar, np.zeros((10, 3)), Z, ev, which=("zoh",))["zoh"]["y"]
    shown = [0, 1, 1, 3, 3, 3, 5, 5, 5, 5]
    np.testing.assert_array_equal(y, Z[shown])


@pytest.mark.parametrize("name", ["tikf", "paper", "zoh"])
def test_live_objects_equal_offline_runs(name):
    """Each estimator's per-tick object (what the live service runs) gives the offline run's estimates."""
    from tikf.filters import LIVE

    model = _model(delta=(True, False, True))
    ar, raw, Z = _trial(model, N=150)
    zev = _events(len(Z), Condition(delay_ms=70, jitter_ms=30, loss=0.2), seed=8)
    out = run_offline(ar, raw, Z, zev, history=16, which=(name,))[name]
    f = LIVE[name](model, history=16)
    f.start(0, raw[0], Z[0])
    for k in range(1, len(Z)):
        js = zev[0][zev[1] == k]
        f.tick(k, [k], raw[k], js, Z[js])
        np.testing.assert_allclose(f.estimate()[0], out["y"][k], atol=TOL, rtol=0)


@pytest.mark.parametrize("name", ["tikf", "paper", "zoh"])
def test_advance_equals_tick_then_estimate(name):
    """``advance`` (the live hot path, one compiled call for tikf) gives exactly tick + estimate, also for
    Fortran-ordered row blocks, several rows per tick and out-of-order measurements."""
    from tikf.filters import LIVE

    model = _model(delta=(True, False, True))
    ar, raw, Z = _trial(model, N=120)
    zev = _events(len(Z), Condition(delay_ms=70, jitter_ms=30, loss=0.2), seed=3)
    a, b = LIVE[name](model, history=16), LIVE[name](model, history=16)
    a.start(0, raw[0], Z[0])
    b.start(0, raw[0], Z[0])
    for k in range(2, len(Z), 2):  # two master rows per tick
        js = zev[0][zev[1] == k]
        ins = np.array([k - 1, k], np.int64)
        rows = np.asfortranarray(raw[ins])
        zs = np.asfortranarray(Z[js]) if js.size else np.zeros((0, 3))
        b.tick(k, ins, rows, js, zs)
        want = b.estimate()
        got = a.advance(k, ins, rows, js.astype(np.int64), zs)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])
        assert got[2] == want[2]


@pytest.mark.parametrize("name", ["tikf", "paper", "zoh"])
def test_advance_rows_equals_advance(name):
    """``advance_rows`` on whole 38-value wire rows (the live estimator's path: one buffer copy, the columns read
    inside the kernel) gives exactly ``advance`` on the model's columns — with master and PSM rows interleaved,
    several per tick, out of order, and more rows than the buffers first hold."""
    from tikf.filters import LIVE, Arrivals, Columns

    model = _model(delta=(True, False, True))
    ar, raw, Z = _trial(model, N=150)
    rng = np.random.default_rng(7)
    in_cols = np.array([30, 2, 17, 5])[:ar.B.shape[1]]  # where the model's columns sit in a wire row
    z_cols = np.array([9, 0, 37])
    wide_in, wide_z = rng.standard_normal((len(Z), 38)), rng.standard_normal((len(Z), 38))
    wide_in[:, in_cols], wide_z[:, z_cols] = raw, Z
    zev = _events(len(Z), Condition(delay_ms=70, jitter_ms=30, loss=0.2), seed=3)
    a, b = LIVE[name](model, history=16, columns=Columns(in_cols, z_cols)), LIVE[name](model, history=16)
    a.start(0, raw[0], Z[0])
    b.start(0, raw[0], Z[0])
    arr = Arrivals(capacity=2)
    for k in range(3, len(Z), 3):  # three master rows per tick, with the PSM rows between them
        js = zev[0][zev[1] == k]
        ins = np.array([k - 1, k - 2, k], np.int64)
        order = [(0, int(i)) for i in ins] + [(1, int(j)) for j in js]
        order = [order[i] for i in rng.permutation(len(order))]
        for kind, step in order:
            arr.add(kind, step, (wide_in if kind == 0 else wide_z)[step].tolist())
        ins = np.array([s for kd, s in order if kd == 0], np.int64)  # in arrival order (the paper's filter
        js = np.array([s for kd, s in order if kd == 1], np.int64)  # uses the last PSM row to arrive)
        want = b.advance(k, ins, raw[ins], js, Z[js] if js.size else np.zeros((0, 3)))
        got = a.advance_rows(k, arr)
        arr.clear()
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])
        assert got[2] == want[2]
    assert arr.buf.shape[0] >= 3, "the buffer did not grow past its first capacity"
    assert a.cols.in_steps.shape[0] >= arr.buf.shape[0], "the reader's scratch did not grow with the rows"


def test_columns_refuse_columns_outside_a_row():
    """A reader's columns beyond the wire row's width are refused when its scratch is made, not read out of bounds;
    a model naming no wire columns gets a filter that says so when asked to read rows."""
    from tikf.filters import LIVE, Arrivals, Columns

    with pytest.raises(ValueError, match="outside a 38-value row"):
        Columns([0, 38], [1])
    with pytest.raises(ValueError, match="outside"):
        Columns([0], [-1])
    f = LIVE["tikf"](_model(), history=8)  # outputs x, y, z: no instrument's position
    with pytest.raises(ValueError, match="name no wire columns"):
        f.advance_rows(1, Arrivals())


def test_arrivals_pack_twice_and_add_after_pack():
    """A second pack with nothing added leaves the packed rows as they were, and a row added after a pack is
    packed by the next one (the estimator packs once per reader in a tick)."""
    from tikf.filters import Arrivals

    arr = Arrivals(width=3, capacity=1)
    arr.add(0, 4, [1.0, 2.0, 3.0])
    arr.pack()
    first = arr.buf[:arr.n].copy()
    arr.pack()
    np.testing.assert_array_equal(arr.buf[:arr.n], first)
    arr.add(1, 5, [4.0, 5.0, 6.0], echo=3)
    arr.pack()
    assert arr.n == 2 and arr.buf[1].tolist()[:3] == [1.0, 5.0, 3.0]
    arr.clear()
    arr.pack()
    assert arr.n == 0
