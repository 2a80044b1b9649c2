"""The two-way loop offline: the robot's newest-command-wins rule, the surgeon-side estimator against filterpy
and plain-Python references (to 1e-9), the paper profile as its special case, the learnt forward law, bounds."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from reference import PyLaw as _PyLaw

from tikf.filters import Arrays, run_loop, run_offline
from tikf.filters import twoway as TW
from tikf.loop import commands_in_force, simulate
from tikf.model import from_arrays
from tikf.network import Condition, LinkModel, delivery_ticks

TOL = 1e-9
DT_NS = int(round(1e9 / 30))


def _model(n=4, seed=1):
    """A random stable model, inputs: master position increments (3)."""
    rng = np.random.default_rng(seed)
    A = np.eye(n) * 0.9 + 0.05 * rng.standard_normal((n, n))
    B = 0.5 * rng.standard_normal((n, 3))
    C = rng.standard_normal((3, n))
    L = 0.1 * rng.standard_normal((n, n))
    return from_arrays("test", 30.0, ["mtm_left.pos.delta"], ["x", "y", "z"], A, B, C, L @ L.T + 0.01 * np.eye(n),
                       np.diag(rng.uniform(0.01, 0.1, 3)))


def _trial(model, N=150, seed=2):
    """Raw master columns (a random walk) and the model's outputs along them, with small noise."""
    rng = np.random.default_rng(seed)
    ar = Arrays.of(model)
    raw = np.cumsum(rng.standard_normal((N, 3)), axis=0)
    U = ar.inputs(raw)
    x = np.zeros(ar.A.shape[0])
    Z = np.zeros((N, 3))
    for k in range(N):
        x = ar.A @ x + ar.B @ U[k] if k else x
        Z[k] = ar.C @ x + 0.05 * rng.standard_normal(3)
    return ar, raw, Z


def test_robot_executes_the_newest_command_received():
    """c_k is the newest command (by sequence number) that has arrived by robot tick k: a late older one is
    ignored, a lost one is never executed, the last one is held; a perfect link executes each command at once."""
    dt = 10
    delay = np.array([0, 25, 5, 0, 0, 0, 0, 31]) * 1.0  # command 1 overtaken by 2; 7 arrives after the trial
    lost = np.array([False, False, False, False, True, False, False, False])
    c = commands_in_force(delay, lost, dt)
    # arrivals: 0@0, 1@3.5→4, 2@2.5→3, 3@3, 5@5, 6@6
    assert c.tolist() == [0, 0, 0, 3, 3, 5, 6, 6]
    assert commands_in_force(np.zeros(6), np.zeros(6, bool), dt).tolist() == list(range(6))


def test_loop_against_a_plain_python_robot():
    """On random draws the in-force rule equals a tick-by-tick simulation of the robot's inbox."""
    cond = Condition(delay_ms=80, jitter_ms=60, loss=0.3)
    lost, delay = LinkModel(cond, 3).packets(400)
    c = commands_in_force(delay, lost, DT_NS, robot_phase=0.25)
    newest = 0
    for k in range(400):
        for i in range(k + 1):
            if not lost[i] and i * DT_NS + delay[i] <= (k + 0.25) * DT_NS + 1e-3 and i > newest:
                newest = i
        assert c[k] == newest


def test_paper_profile_is_the_old_pipeline():
    """With a perfect forward link (the paper profile) and the old tick phase ½, the loop's tikf ``now`` and
    ``commanded``, paper and zoh equal the previous feedback-only run exactly (today's numbers)."""
    model = _model()
    ar, raw, Z = _trial(model)
    cond = Condition(delay_ms=70, jitter_ms=30, loss=0.2)
    run = simulate(len(Z), DT_NS, cond, (8, 9), profile="paper", tick_phase=0.5)
    lost, delay = LinkModel(cond, 8).packets(len(Z))
    old = run_offline(ar, raw, Z, delivery_ticks(delay, lost, DT_NS), history=16)
    new = run_loop(ar, raw, Z, run, history=16)
    for got, want in ((new["tikf"]["y"], old["tikf"]["y"]), (new["tikf"]["y_commanded"], old["tikf"]["y"]),
                      (new["paper"]["y"], old["paper"]["y"]), (new["zoh"]["y"], old["zoh"]["y"])):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(new["tikf"]["var_commanded"], old["tikf"]["var"])


def _reference(ar, raw, Z, run, H, memory):
    """filterpy in command-index order over the measurements that had arrived by each tick, the mixture over the
    command in force from the Python law, and the ±2σ calibration — tick by tick."""
    N, p = Z.shape
    U = ar.inputs(raw)
    law = _PyLaw(H - 1, memory)
    meas: dict[int, np.ndarray] = {}
    pub: dict[int, tuple] = {}
    log_lam = 0.0
    out = {k: np.zeros((N, p)) for k in ("y", "var", "y_commanded", "var_commanded")}
    out["y"][0] = out["y_commanded"][0] = ar.C @ np.linalg.pinv(ar.C) @ Z[0]
    out["var"][0] = out["var_commanded"][0] = np.diag(ar.C @ ar.P0 @ ar.C.T)
    for k in range(1, N):
        ev = [(int(j), int(c)) for j, c, t in zip(run.z_seq, run.z_echo, run.z_tick, strict=True) if t == k]
        for j, c in ev:  # the spread's calibration against what was published for tick j
            if 1 <= j < k and j > k - H:
                y, v = pub[j]
                miss = np.mean((Z[c] - y) ** 2 > 4 * (np.exp(log_lam) * v + ar.Rd))
                log_lam = float(np.clip(log_lam + TW.CAL_GAIN * (miss - TW.CAL_MISS), TW.CAL_LOG_MIN, TW.CAL_LOG_MAX))
        for j, c in ev:
            law.learn(j, c, k)
        if ev:
            law.G = law._law()
        for _, c in ev:
            if 0 < c <= k and c >= k - H + 2 and c not in meas:
                meas[c] = Z[c]
        kf = KalmanFilter(dim_x=ar.A.shape[0], dim_z=p, dim_u=3)
        kf.F, kf.B, kf.H, kf.Q, kf.R = ar.A, ar.B, ar.C, ar.Q, np.diag(ar.Rd)
        kf.x, kf.P = (np.linalg.pinv(ar.C) @ Z[0]).reshape(-1, 1), ar.P0.copy()
        states = {0: (kf.x.ravel().copy(), kf.P.copy())}
        for i in range(1, k + 1):
            kf.predict(u=U[i].reshape(-1, 1))
            if i in meas:
                kf.update(meas[i].reshape(-1, 1))
            states[i] = (kf.x.ravel().copy(), kf.P.copy())
        out["y_commanded"][k] = ar.C @ states[k][0]
        out["var_commanded"][k] = np.diag(ar.C @ states[k][1] @ ar.C.T)
        lo = min(k, max(law.c, k - H + 1))
        w = {m: x for m, x in law.weights(k, lo).items() if x >= TW.W_MIN}
        ys = {m: ar.C @ states[m][0] for m in w}
        mean = sum(w[m] * ys[m] for m in w)
        var = sum(w[m] * (np.diag(ar.C @ states[m][1] @ ar.C.T) + (ys[m] - mean) ** 2) for m in w)
        pub[k] = (mean, var)
        out["y"][k], out["var"][k] = mean, np.exp(log_lam) * var
    return out


@pytest.mark.parametrize("cond", [Condition(delay_ms=90, jitter_ms=60, loss=0.25),
                                  Condition(delay_ms=5, jitter_ms=4, loss=0.2, reorder=0.1)])
def test_surgeon_side_estimator_matches_filterpy(cond):
    """Both links impaired: at every tick ``commanded`` equals filterpy run in command-index order over exactly the
    samples that had arrived (each applied at its echoed command), and ``now`` (and its calibrated variance) equals
    the mixture over the command in force with the forward law learnt in plain Python — to 1e-9."""
    model = _model()
    ar, raw, Z = _trial(model, N=90)
    run = simulate(len(Z), DT_NS, cond, (5, 6), profile="two-way")
    assert np.any(run.in_force < np.arange(len(Z)))  # the forward link really lags
    got = run_loop(ar, raw, Z, run, history=40, which=("tikf",), memory=64)["tikf"]
    want = _reference(ar, raw, Z, run, H=40, memory=64)
    for key in ("y_commanded", "var_commanded", "y", "var"):
        np.testing.assert_allclose(got[key], want[key], atol=TOL, rtol=0, err_msg=key)
    assert got["age"][-1] == len(Z) - 1 - max(int(j) for j, t in zip(run.z_seq, run.z_tick, strict=True)
                                              if t <= len(Z) - 1)


def test_known_law_collapses_the_mixture_on_a_fixed_delay():
    """With a forward link that always takes exactly 2 ticks (law known), all the weight of the command in force at
    tick k goes to k − 2, whatever the newest echo; with G ≡ 1 (a perfect link) all of it goes to k."""
    lost, delay = np.zeros(50, bool), np.full(50, 2.5 * DT_NS)
    assert (commands_in_force(delay, lost, DT_NS, robot_phase=0.5)[2:] == np.arange(2, 50) - 2).all()
    law = TW.known_law(delay, lost, DT_NS, 20, phase=0.5)
    assert law[TW.G].tolist() == [0.0, 0.0] + [1.0] * 19
    w = np.zeros(21)
    for j_star, c_star in ((27, 25), (25, 22), (20, 15)):  # the newest sample and its echo, k = 30
        n = TW.in_force_weights(law, 20, j_star, c_star, 30, c_star, w)
        want = np.zeros(n)
        want[28 - c_star] = 1.0
        np.testing.assert_array_equal(w[:n], want)
    law[TW.G] = 1.0
    n = TW.in_force_weights(law, 20, 27, 25, 30, 25, w)
    assert w[:n].tolist() == [0, 0, 0, 0, 0, 1]


def test_learnt_law_approaches_the_true_one():
    """Over a long run the forward law learnt from the echoes alone is a distribution function whose median lag is
    within one tick of the draws' own, and the estimate it gives is as accurate as with the law known (RMSE within
    5 %)."""
    model = _model()
    ar, raw, Z = _trial(model, N=3000, seed=4)
    cond = Condition(delay_ms=120, jitter_ms=60, loss=0.15)
    run = simulate(len(Z), DT_NS, cond, (3, 4), profile="two-way")
    lost, delay = LinkModel(cond, 4).packets(len(Z))
    known = TW.known_law(delay, lost, DT_NS, 29)
    learnt = run_loop(ar, raw, Z, run, history=30, which=("tikf",))["tikf"]
    with_known = run_loop(ar, raw, Z, run, history=30, which=("tikf",), law=known)["tikf"]
    G = learnt["law"]
    assert np.all(np.diff(G) >= 0) and 0 <= G[0] and G[-1] <= 1
    median = lambda g: int(np.argmax(g >= 0.5 * g[-1]))  # noqa: E731
    assert abs(median(G) - median(known[TW.G])) <= 1, (G[:12], known[TW.G][:12])
    truth = run.truth_now(Z)
    rmse = lambda y: np.sqrt(np.mean((y[100:] - truth[100:]) ** 2))  # noqa: E731
    assert rmse(learnt["y"]) <= 1.05 * rmse(with_known["y"])


def test_now_beats_the_baselines_and_its_band_is_calibrated():
    """On a long two-way run ``now`` is closer to where the instrument is than the newest sample (zoh) and the dead
    reckoner, and its reported ±2σ band holds 90–99 % of the per-axis errors."""
    model = _model()
    ar, raw, Z = _trial(model, N=3000, seed=5)
    run = simulate(len(Z), DT_NS, Condition(delay_ms=100, jitter_ms=50, loss=0.2), (7, 8), profile="two-way")
    out = run_loop(ar, raw, Z, run, history=30)
    truth = run.truth_now(Z)
    rmse = {f: np.sqrt(np.mean((out[f]["y"][1:] - truth[1:]) ** 2)) for f in ("tikf", "zoh", "dr")}
    assert rmse["tikf"] < 0.8 * rmse["dr"] and rmse["tikf"] < 0.5 * rmse["zoh"], rmse
    cover = np.mean(np.abs(out["tikf"]["y"][100:] - truth[100:]) <= 2 * np.sqrt(out["tikf"]["var"][100:]))
    assert 0.90 <= cover <= 0.99, cover


def test_dead_reckoner_is_newest_sample_plus_motion_since():
    """dr = the newest sample received (by its own tick) + the model's static gain × the master's motion since
    that tick (``now``) or since its echo (``commanded``), written out in Python."""
    model = _model()
    ar, raw, Z = _trial(model, N=80)
    run = simulate(len(Z), DT_NS, Condition(delay_ms=60, jitter_ms=40, loss=0.2), (1, 2), profile="two-way")
    out = run_loop(ar, raw, Z, run, history=30, which=("dr",))["dr"]
    gain = ar.static_gain()
    j = c = 0
    for k in range(1, len(Z)):
        for jj, cc, t in zip(run.z_seq, run.z_echo, run.z_tick, strict=True):
            if t == k and jj > j:
                j, c = int(jj), int(cc)
        np.testing.assert_allclose(out["y"][k], Z[c] + gain @ (raw[k] - raw[j]), atol=TOL, rtol=0)
        np.testing.assert_allclose(out["y_commanded"][k], Z[c] + gain @ (raw[k] - raw[c]), atol=TOL, rtol=0)


def test_static_gain_is_the_settled_step_response():
    """The dead reckoner's gain is where the output settles after a unit step of the master, C A^N B."""
    ar = Arrays.of(_model())
    x = ar.B @ np.eye(3)
    for _ in range(300):
        x = ar.A @ x
    np.testing.assert_allclose(ar.static_gain(), ar.C @ x, atol=1e-12)


def test_impossible_echoes_are_ignored_in_bounded_work():
    """Echoes that cannot be (a command after its sample, a sample from the future, sequence numbers of 2**62) leave
    the law and the newest sample untouched, with work bounded by the law's length, not by the numbers; a command the
    surgeon side never sent (the console was down) is not counted at risk."""
    law, ls, fl = np.zeros((3, 11)), np.zeros(TW.LS_LEN, np.int64), np.zeros(256, np.int64)
    fl[:] = TW.IN_KNOWN
    TW.law_reset(law, ls)
    before = law.copy()
    for j, c in ((5, 6), (2**62, 0), (50, -1), (2**62, 2**62)):
        assert not TW.law_learn(law, ls, fl, j, c, 100, 64)
    np.testing.assert_array_equal(law, before)
    assert ls[TW.LS_J] == 0 and ls[TW.LS_C] == 0
    assert TW.law_learn(law, ls, fl, 40, 0, 100, 64)  # the robot held command 0 up to tick 40: nothing resolved
    assert law[TW.AT_RISK].sum() == 0 and ls[TW.LS_J] == 40
    fl[10:30] = 0  # commands 10–29 were never sent
    assert TW.law_learn(law, ls, fl, 41, 41, 100, 64)  # 41 arrives at once: 1–40 superseded, not by tick 40
    assert law[TW.ARRIVED, 0] == 1 + 1
    # at risk: the sent ones among the last 10 (the law's length) before 41, i.e. 30–40, each once
    assert law[TW.AT_RISK].sum() == 11 and law[TW.AT_RISK, 0] == 1 and law[TW.AT_RISK, 10] == 1
    assert not TW.law_learn(law, ls, fl, 41, 41, 100, 64)  # the same sample again: nothing new


def test_a_long_hold_does_not_bias_the_law():
    """A robot that holds for 60 ticks because no command was sent (the console was down), then follows again:
    the law learnt still says commands arrive at once (G(0) above 0.95), so ``now`` follows the robot."""
    law, ls, fl = np.zeros((3, 31)), np.zeros(TW.LS_LEN, np.int64), np.zeros(512, np.int64)
    TW.law_reset(law, ls)
    fl[:] = TW.IN_KNOWN
    for j in range(1, 200):
        TW.law_learn(law, ls, fl, j, j, j, 4096)
    fl[200:260] = 0  # not sent
    for j in range(200, 260):
        TW.law_learn(law, ls, fl, j, 199, j, 4096)
    for j in range(260, 280):
        TW.law_learn(law, ls, fl, j, j, j, 4096)
    TW.law_update(law, ls)
    assert law[TW.G, 0] > 0.95, law[TW.G, :5]


def test_live_surgeon_filter_and_baselines_equal_the_offline_run():
    """The per-tick objects the live estimator runs on whole wire rows (SurgeonFilter, Baselines) give the offline
    run's now, commanded, variances, zoh and dr exactly — the master row anywhere among the PSM rows (which come in
    their order of arrival, with their echoes) — two instruments' readers, each on its own columns, sharing one
    Arrivals, the baselines advanced apart or in the filter's compiled call."""
    from tikf.filters import Arrivals, Baselines, Columns, SurgeonFilter

    model = _model()
    ar, raw, Z = _trial(model, N=200)
    run = simulate(len(Z), DT_NS, Condition(delay_ms=70, jitter_ms=40, loss=0.2), (3, 4), profile="two-way")
    off = run_loop(ar, raw, Z, run, history=24)
    rng = np.random.default_rng(1)
    in_cols, z_cols = np.array([30, 2, 17]), np.array([9, 0, 37])
    in2, z2 = np.array([1, 20, 5]), np.array([3, 22, 11])  # the other instrument: the same trial mirrored
    wide_in, wide_z = rng.standard_normal((len(Z), 38)), rng.standard_normal((len(Z), 38))
    wide_in[:, in_cols], wide_z[:, z_cols] = raw, Z
    wide_in[:, in2], wide_z[:, z2] = -raw, -Z
    readers = []
    for ic, zc, sign in ((in_cols, z_cols, 1.0), (in2, z2, -1.0)):
        cols = Columns(ic, zc)
        f, b = SurgeonFilter(model, history=24, columns=cols), Baselines(model, history=24, columns=cols)
        f.start(0, sign * raw[0], sign * Z[0])
        b.start(0, sign * raw[0], sign * Z[0])
        readers.append((f, b))
    off2 = run_loop(ar, -raw, -Z, run, history=24)
    arr = Arrivals(capacity=2)
    for k in range(1, len(Z)):
        rows = [(1, int(j), int(c), wide_z[c]) for j, c, t in zip(run.z_seq, run.z_echo, run.z_tick, strict=True)
                if t == k]
        rows.insert(int(rng.integers(0, len(rows) + 1)), (0, k, k, wide_in[k]))
        for kind, step, echo, row in rows:
            arr.add(kind, step, row.tolist(), echo=echo)
        for i, ((f, b), o) in enumerate(zip(readers, (off, off2), strict=True)):
            if i == 0:  # the baselines apart, and in the filter's compiled call
                out, age = f.advance_loop(k, arr)
                zoh, dr = b.advance(k, arr)
            else:
                out, age = f.advance_loop(k, arr, b)
                zoh, dr = b.zoh, b.dr
            for got, want in ((out[0], o["tikf"]["y"][k]), (out[1], o["tikf"]["var"][k]),
                              (out[2], o["tikf"]["y_commanded"][k]), (out[3], o["tikf"]["var_commanded"][k]),
                              (zoh, o["zoh"]["y"][k])):
                np.testing.assert_array_equal(got, want)
            np.testing.assert_allclose(dr, o["dr"]["y"][k], atol=TOL, rtol=0)
            assert age == o["tikf"]["age"][k]
        arr.clear()



def _realized(N: int, dt: int, cond: Condition, seeds: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The commands in force and the feedback arrivals (ns after the start; −1 lost) of a drawn two-way run (robot
    phase ¼): what a live monitor records."""
    run = simulate(N, dt, cond, seeds, "two-way", tick_phase=0.5, robot_phase=0.25)
    lost, delay = LinkModel(cond, seeds[0]).packets(N)
    return run.in_force, np.where(lost, -1, np.round((np.arange(N) + 0.25) * dt + delay)).astype(np.int64)


def test_a_live_run_replayed_through_its_realized_links_is_the_drawn_run():
    """Fed the commands in force and the feedback arrivals that a drawn run realized, ``simulate`` and ``evaluate``
    give that run back exactly, whatever their own seeds (so ``tikf demo`` can replay its live run offline); a tick
    not seen holds the command before it, a late tick takes what arrived before it ran, and implausible replays are
    refused."""
    from tikf.data.source import select_trial
    from tikf.evaluate import evaluate
    from tikf.loop import run_seeds
    from tikf.model import default_full

    cond = Condition(delay_ms=7, jitter_ms=5, loss=0.2)
    N, seeds = 300, (11, 12)
    run = simulate(N, DT_NS, cond, seeds, "two-way", tick_phase=0.5, robot_phase=0.25)
    c, arrival = _realized(N, DT_NS, cond, seeds)
    newest = np.full(N, -1)
    np.maximum.at(newest, run.z_tick, run.z_seq)
    newest = np.maximum.accumulate(newest)
    again = simulate(N, DT_NS, cond, (99, 98), "two-way", tick_phase=0.5, robot_phase=0.25, in_force=c,
                     arrival_ns=arrival, newest=newest)
    for f in ("in_force", "z_seq", "z_echo", "z_tick"):
        assert np.array_equal(getattr(again, f), getattr(run, f)), f
    unseen = c.copy()
    unseen[7] = -1
    held = simulate(N, DT_NS, cond, seeds, "two-way", tick_phase=0.5, robot_phase=0.25, in_force=unseen).in_force
    assert held[7] == c[6] and np.array_equal(np.delete(held, 7), np.delete(c, 7))

    trial = select_trial(duration_s=10)
    n, dt = len(trial), int(round(1e9 / trial.rate_hz))
    kw = dict(n_seeds=1, profile="two-way", tick_phase=0.5, robot_phase=0.25, workers=1)
    drawn = evaluate(default_full(), [trial], [cond], **kw)
    c, arrival = _realized(n, dt, cond, run_seeds(0, 0, 0, 0))
    replay = evaluate(default_full(), [trial], [cond], base_seed=7, in_force=c, arrival_ns=arrival, **kw)
    assert replay.summary()[0]["instruments"] == drawn.summary()[0]["instruments"]
    # a tick that ran late uses what arrived before it ran; an early arrival waits for its own tick
    from tikf.loop import realized_deliveries
    dt = 1000
    arrival = np.array([100, 1600, 2400, -1, 4900])  # ticks at 500, 1500, 2500, 3500, 4500 (phase ½); 4 too late
    assert [x.tolist() for x in realized_deliveries(arrival, 5, dt, 0.5)] == [[0, 1, 2], [0, 2, 2]]
    late = np.array([-1, 1700, -1, -1, -1])  # tick 1 ran at 1700
    assert [x.tolist() for x in realized_deliveries(arrival, 5, dt, 0.5, late)] == [[0, 1, 2], [0, 1, 2]]
    # the estimator's newest sample settles what the observer's clock cannot: sample 1, seen 100 ns before tick 1
    # ran, was not there (tick 1's newest is 0); sample 2, seen after tick 2 ran, was (tick 2's newest is 2)
    seen = np.array([100, 1400, 2600, -1, -1])
    assert [x.tolist() for x in realized_deliveries(seen, 5, dt, 0.5, None, np.array([0, 0, 2, 2, 2]))] == [
        [0, 1, 2], [0, 2, 2]]
    with pytest.raises(ValueError, match="in_force"):
        simulate(4, DT_NS, cond, seeds, "two-way", in_force=np.array([0, 2, 2, 3]))  # 2 in force before it was sent
    with pytest.raises(ValueError, match="one live run"):
        evaluate(default_full(), [trial, trial], [cond], in_force=c, **kw)
