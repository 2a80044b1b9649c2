"""The monitor: MonitorCore's figures on synthetic message sequences, the report files, the command line,
and run() live against an in-process Zenoh router on loopback."""

from __future__ import annotations

import json
import math
import threading
import time

import numpy as np
import pytest
import zenoh
from procs import zenoh_config

from tikf_services import wire
from tikf_services.monitor import MonitorConfig, MonitorCore, main, run, write_report
from tikf_services.runtime import Stopper

T0 = 1_700_000_000 * 10**9
MS = 1_000_000
S = "mt"


def truth_pos(k: int) -> list[float]:
    return [0.01 * math.sin(k / 10), 0.02 * math.cos(k / 7), 0.001 * k]


def ctl(event="start", n=100, rate=100.0, arm="right", trial="t1", run_=0, start=T0):
    return wire.TrialControl(session=S, event=event, trial=trial, rate_hz=rate, n_samples=n, start_time_ns=start,
                             publish_time_ns=start, arm=arm, run=run_)


def row(pos=None, arm="right", k=0) -> list[float]:
    """38 values of both arms: identity rotations, grip 0.1 rad, ``pos`` (default truth_pos(k)) in ``arm``'s block."""
    vals = [9.0, 9.0, 9.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1] * 2
    sl = slice(0, 3) if arm == "left" else slice(19, 22)
    vals[sl] = truth_pos(k) if pos is None else pos
    return vals


def psm(k, pub, pos=None, arm="right", cls=wire.Truth):
    """Sample k as ``cls``: the truth (default; the command in force is k, as on a perfect forward link), a PSM
    sample or a master sample."""
    vals = row(pos, arm, k)
    common = dict(session=S, seq=k, sample_time_ns=k * 10 * MS, publish_time_ns=pub)
    if cls is wire.MtmSample:
        return cls(**common, mtm=vals)
    if cls is wire.Truth:
        return cls(**common, command_seq=k, psm=vals, psm_commanded=vals)
    return cls(**common, command_seq=k, psm=vals)


def est(k, pos, flags=0, late_ns=0, trial="t1", var=(0.0,) * 3, zoh=None, pub_ns=None, side="right", **pose):
    """The estimate of tick k of instrument ``side``: ``pos`` now and commanded, ``zoh`` (default: pos) as zoh and
    dr, ``pose`` the orientation and jaw fields (default none), published at ``pub_ns`` (default: sample k's time on
    the T0 clock)."""
    z = pos if zoh is None else zoh
    ie = wire.InstrumentEstimate(pos=pos, var=list(var), commanded_pos=pos, commanded_var=list(var), zoh_pos=z,
                                 dr_pos=z, **pose)
    return wire.Estimate(session=S, seq=k, step=k, sample_time_ns=k * 10 * MS,
                         publish_time_ns=T0 + k * 10 * MS if pub_ns is None else pub_ns,
                         filter="tikf", instruments={side: ie}, age_ms=0.0, flags=flags, late_ns=late_ns, trial=trial)


def pub(k):
    return T0 + k * 10 * MS


def trial_core(n=100, offset=(0.0, 0.0, 0.0), arm="right", window_s=5.0, est_delay_ms=0, **kw) -> MonitorCore:
    core = MonitorCore(window_s=window_s, **kw)
    core.on_control(ctl(n=n, arm=arm), T0)
    for k in range(n):
        core.on_truth(psm(k, pub(k), arm=arm), pub(k))
        core.on_estimate(est(k, list(np.add(truth_pos(k), offset)), side=arm), pub(k) + est_delay_ms * MS)
    return core


def test_perfect_estimates_fit_100_zero_error():
    """Estimates equal to the truth give fit 100 %, windowed fit 100 % and zero RMSE / max error."""
    acc = trial_core().report()["accuracy"]
    assert acc["aligned"] == 100 and acc["fit_percent"] == 100.0 and acc["window_fit_percent"] == 100.0
    assert acc["rmse_mm"] == 0.0 and acc["max_error_mm"] == 0.0


def test_constant_offset_gives_known_rmse():
    """A constant (3, 4, 0) mm offset gives RMSE = max error = 5 mm and a fit below 100 %."""
    acc = trial_core(offset=(0.003, 0.004, 0.0)).report()["accuracy"]
    assert acc["rmse_mm"] == pytest.approx(5.0) and acc["max_error_mm"] == pytest.approx(5.0)
    assert acc["fit_percent"] < 100.0


def test_live_figures_agree_with_the_report():
    """The live snapshot's running fit / RMSE / max error (from running sums) equal the report's (from
    tikf.metrics over the arrays), also when truth arrives after its estimate and a step is estimated twice."""
    core = MonitorCore()
    core.on_control(ctl(), T0)
    rng = np.random.default_rng(0)
    for k in range(100):
        e = est(k, list(np.add(truth_pos(k), rng.normal(0, 0.002, 3))))
        if k % 3:
            core.on_estimate(e, pub(k))
            core.on_truth(psm(k, pub(k)), pub(k))
        else:
            core.on_truth(psm(k, pub(k)), pub(k))
            core.on_estimate(e, pub(k))
    core.on_estimate(est(7, [1.0, 1.0, 1.0]), pub(8))  # a repeated step: only the first is scored
    snap, acc = core.snapshot(pub(100)), core.report()["accuracy"]
    for k in ("fit_percent", "window_fit_percent", "rmse_mm", "max_error_mm"):
        assert snap[k] == pytest.approx(acc[k], rel=1e-9), k
    samples = core.report()["samples"]
    assert acc["aligned"] == 100 and samples["ignored"] == {} and samples["rejected"] == {"estimate:duplicate": 1}


def test_left_arm_uses_the_first_three_psm_values():
    """With arm "left" the truth is taken from PSM values 0:3, so perfect left-arm estimates fit 100 %."""
    assert trial_core(arm="left").report()["accuracy"]["fit_percent"] == 100.0


# --- both instruments: position, orientation, jaw ----------------------------------------------------------------
def _two_arm_trial(n=120, seed=1, bad_left_rot=()):
    """(rows, commanded rows, estimates) of a trial of both instruments: smooth rotations (blocks off orthonormal by
    ~1e-6, as in the files), grips; estimates of both with noise, a tangent covariance and jaw variances; the left
    one without orientation and jaw on every fifth tick; ``bad_left_rot``: ticks whose left rotation block is none."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    rows, cmds, ests = [], [], []
    for k in range(n):
        r, c = row(k=k), row(k=k)
        for b in (19, 0):
            base = Rotation.from_rotvec([0.3 * math.sin(k / 20 + b), 0.2 * math.cos(k / 15), 0.01 * k])
            for vals, lag in ((r, 0), (c, 0.05)):
                m = (base * Rotation.from_rotvec([lag, 0, 0])).as_matrix() + rng.normal(0, 1e-6, (3, 3))
                vals[b + 3:b + 12] = m.reshape(9).tolist()
                vals[b + 18] = 0.5 * math.sin(k / 9 + b) + (lag if vals is c else 0.0)
                vals[b:b + 3] = (np.array(truth_pos(k)) + (b / 100 + lag)).tolist()
        rows.append(r)
        cmds.append(c)
    good = [list(r) for r in rows]  # what the estimates are made from
    for k in bad_left_rot:
        rows[k][3:12] = [0.0] * 9 if k % 2 else (2 * np.eye(3)).reshape(9).tolist()
    for k in range(n):
        inst = {}
        for b, side in ((19, "right"), (0, "left")):
            def q_near(vals, sd, b=b):
                rot = Rotation.from_matrix(np.reshape(vals[b + 3:b + 12], (3, 3))) * Rotation.from_rotvec(
                    rng.normal(0, sd, 3))
                x, y, z, w = rot.as_quat()
                return list(np.array([w, x, y, z]) / np.linalg.norm([w, x, y, z]))

            def p(vals, sd=0.002, b=b):
                return (np.array(vals[b:b + 3]) + rng.normal(0, sd, 3)).tolist()

            prev, now = good[max(0, k - 3)], good[k]
            fields = dict(pos=p(now), var=[4e-6] * 3, commanded_pos=p(cmds[k]), commanded_var=[4e-6] * 3,
                          zoh_pos=p(prev, 0.0), dr_pos=p(now, 0.004))
            if not (side == "left" and k % 5 == 0):
                cov = np.diag([1e-4, 4e-4, 2e-4]) + 2e-5
                fields.update(quat=q_near(now, 0.015), quat_cov=cov.reshape(9).tolist(),
                              commanded_quat=q_near(cmds[k], 0.02), commanded_quat_cov=(2 * cov).reshape(9).tolist(),
                              zoh_quat=q_near(prev, 0.0), dr_quat=q_near(now, 0.03),
                              jaw=now[b + 18] + rng.normal(0, 0.02), jaw_var=4e-4,
                              commanded_jaw=cmds[k][b + 18] + rng.normal(0, 0.03), commanded_jaw_var=4e-4,
                              zoh_jaw=prev[b + 18], dr_jaw=now[b + 18] + rng.normal(0, 0.05))
            inst[side] = wire.InstrumentEstimate(**fields)
        ests.append(wire.Estimate(session=S, seq=k, step=k, sample_time_ns=k * 10 * MS, publish_time_ns=pub(k),
                                  filter="tikf", instruments=inst, age_ms=5.0, trial="t1"))
    return rows, cmds, ests


def _feed_two_arm(rows, cmds, ests, count=None):
    core = MonitorCore()
    core.count = count
    core.on_control(ctl(n=len(rows), arm="both"), T0)
    for k, (r, c, e) in enumerate(zip(rows, cmds, ests, strict=True)):
        truth = wire.Truth(session=S, seq=k, command_seq=k, sample_time_ns=k * 10 * MS, publish_time_ns=pub(k),
                           psm=r, psm_commanded=c)
        for m in ((truth, e) if k % 3 else (e, truth)):  # either may come first
            (core.on_truth if m is truth else core.on_estimate)(m, pub(k))
    return core


def _reference(rows, cmds, ests, side, skip=()):
    """The figures of instrument ``side`` from tikf.metrics on the arrays of the messages (as tikf.evaluate scores)."""
    from tikf import metrics as M
    from tikf import pose

    b = 19 if side == "right" else 0
    truth = {"now": np.array(rows), "commanded": np.array(cmds)}
    ie = [e.instruments[side] for e in ests]
    out = {"position": {}, "orientation": {}, "jaw": {}}
    for est, pf, vf, qf, cf, jf, jvf in (("now", "pos", "var", "quat", "quat_cov", "jaw", "jaw_var"),
                                         ("commanded", "commanded_pos", "commanded_var", "commanded_quat",
                                          "commanded_quat_cov", "commanded_jaw", "commanded_jaw_var"),
                                         ("zoh", "zoh_pos", None, "zoh_quat", None, "zoh_jaw", None),
                                         ("dr", "dr_pos", None, "dr_quat", None, "dr_jaw", None)):
        T = truth["commanded" if est == "commanded" else "now"]
        y, yhat = T[:, b:b + 3], np.array([getattr(i, pf) for i in ie])
        rmse, mx = M.error_mm(y, yhat)
        out["position"][est] = {"fit_percent": M.fit_percent(y, yhat), "rmse_mm": rmse, "max_mm": mx}
        if vf:
            out["position"][est]["coverage_2sigma"], out["position"][est]["nees"] = M.calibration(
                y, yhat, np.array([getattr(i, vf) for i in ie]))
        k = np.array([j for j, i in enumerate(ie)
                      if getattr(i, qf) is not None and (j not in skip or est == "commanded")])
        R = pose.project(T[k, b + 3:b + 12].reshape(-1, 3, 3))
        q = np.array([getattr(ie[j], qf) for j in k])
        rmse, mx = M.orientation_scores(R, q)
        out["orientation"][est] = {"n": k.size, "rmse_deg": rmse, "max_deg": mx}
        if cf:
            C = np.array([getattr(ie[j], cf) for j in k]).reshape(-1, 3, 3)
            out["orientation"][est]["coverage_2sigma"], out["orientation"][est]["nees"] = M.orientation_calibration(
                R, q, C)
        k = np.array([j for j, i in enumerate(ie) if getattr(i, jf) is not None])
        yj, oj = T[k, b + 18], np.array([getattr(ie[j], jf) for j in k])
        rmse, mx = M.scalar_scores(yj, oj, 180 / np.pi)
        out["jaw"][est] = {"n": k.size, "rmse_deg": rmse, "max_deg": mx}
        if jvf:
            out["jaw"][est]["coverage_2sigma"], out["jaw"][est]["nees"] = M.calibration(
                yj[:, None], oj[:, None], np.array([getattr(ie[j], jvf) for j in k])[:, None])
    return out


def _assert_figures(got: dict, want: dict, rel: float) -> None:
    for comp, by_est in want.items():
        for est, figs in by_est.items():
            for key, v in figs.items():
                assert got[comp][est][key] == pytest.approx(v, rel=rel, abs=1e-12), (comp, est, key)


def test_every_instrument_and_component_equals_tikf_metrics():
    """The report's instruments.<side>.{position,orientation,jaw}.<estimate> of a two-instrument trial (truth and
    estimates in either order, the left one without orientation and jaw on some ticks) equal tikf.metrics on the
    messages' arrays (orientation: the projected rotation blocks, geodesic degrees, coverage per tangent axis and
    NEES), the live snapshot's running figures equal the report's, and ``accuracy`` stays the right instrument's."""
    rows, cmds, ests = _two_arm_trial()
    core = _feed_two_arm(rows, cmds, ests)
    rep, snap = core.report(), core.snapshot(pub(120))
    assert list(rep["instruments"]) == ["right", "left"] and rep["lead"] == "right"
    for side in ("right", "left"):
        want = _reference(rows, cmds, ests, side)
        _assert_figures(rep["instruments"][side], want, 1e-9)
        _assert_figures(snap["instruments"][side], want, 1e-7)
        assert rep["instruments"][side]["position"]["now"]["n"] == 120
    assert rep["instruments"]["left"]["orientation"]["now"]["n"] == 96
    assert 0 < rep["instruments"]["right"]["orientation"]["now"]["coverage_2sigma"] < 1
    right = rep["instruments"]["right"]["position"]
    acc = rep["accuracy"]
    assert (acc["fit_percent"], acc["rmse_mm"], acc["max_error_mm"], acc["coverage_2sigma"]) == pytest.approx(
        (right["now"]["fit_percent"], right["now"]["rmse_mm"], right["now"]["max_mm"], right["now"]["coverage_2sigma"]))
    assert acc["zoh"]["rmse_mm"] == pytest.approx(right["zoh"]["rmse_mm"]) and acc["aligned"] == 120
    assert rep["samples"]["rejected_rotation_truth"] == {"right": 0, "left": 0}
    assert json.loads(json.dumps(rep, allow_nan=False)) == rep


def test_a_truth_row_whose_rotation_is_not_one_is_counted_and_its_orientation_not_scored():
    """Truth rows whose left rotation block is no rotation (zeros, twice the identity) are counted
    (rejected_rotation_truth, the service's counter by core.count) and their ticks' left orientation is not scored;
    the position and jaw of those ticks, and the right instrument, are scored as usual; nothing raises."""
    bad = (11, 12, 40)
    rows, cmds, ests = _two_arm_trial(bad_left_rot=bad)
    counted = []
    rep = _feed_two_arm(rows, cmds, ests, counted.append).report()
    assert rep["samples"]["rejected_rotation_truth"] == {"right": 0, "left": 3}
    assert counted == ["rotation_truth"] * 3 and rep["samples"]["rejected"] == {}
    left = rep["instruments"]["left"]
    assert left["orientation"]["now"]["n"] == 96 - 2 and left["orientation"]["commanded"]["n"] == 96  # 40 % 5 == 0
    _assert_figures(left, _reference(rows, cmds, ests, "left", skip=bad), 1e-9)
    assert left["position"]["now"]["n"] == left["jaw"]["dr"]["n"] + 24 == 120


def test_hostile_spreads_and_unknown_instruments_are_counted_never_a_crash():
    """A singular or negative orientation covariance and a zero jaw variance (well-formed, absurd) are scored by
    tikf.metrics' rule (an axis is within ±2σ only if e² ≤ 4σ²: here the two axes without error under the zero
    covariance) with an infinite NEES (null in the report, never NaN), an estimate of an instrument the trial's arm
    does not name is ignored and counted, and absurd finite values (1e200 m, a rotation block of 1e300) give null
    figures, never an exception."""
    core = MonitorCore()
    core.on_control(ctl(n=10, arm="right"), T0)
    for k in range(10):
        core.on_truth(psm(k, pub(k)), pub(k))
        cov = [0.0] * 9 if k % 2 else [-1e-4, 0, 0, 0, -1e-4, 0, 0, 0, -1e-4]
        e = est(k, truth_pos(k), quat=[math.cos(0.05), math.sin(0.05), 0.0, 0.0], quat_cov=cov,
                jaw=0.2, jaw_var=0.0)
        e = e.model_copy(update={"instruments": {**e.instruments, "left": e.instruments["right"]}})
        core.on_estimate(e, pub(k))
    rep = core.report()
    o, j = rep["instruments"]["right"]["orientation"]["now"], rep["instruments"]["right"]["jaw"]["now"]
    assert o["n"] == 10 and o["rmse_deg"] == pytest.approx(5.729578, rel=1e-6)
    assert o["coverage_2sigma"] == pytest.approx(1 / 3)
    assert o["nees"] is None and j["coverage_2sigma"] == 0.0 and j["rmse_deg"] == pytest.approx(5.729578, rel=1e-6)
    assert rep["samples"]["ignored"] == {"estimate_instrument_not_in_trial": 10} and list(rep["instruments"]) == [
        "right"]
    snap = core.snapshot(pub(10))
    assert snap["instruments"]["right"]["orientation"]["now"]["nees"] is None
    json.dumps(snap, allow_nan=False)
    # absurd but finite: a position of 1e200 m, a rotation block of 1e300 (no OverflowError, no SVD of it)
    core.on_control(ctl(n=10, arm="right", run_=1), T0)
    huge = row(k=0)
    huge[22:31] = [1e300] * 9
    core.on_truth(wire.Truth(session=S, seq=0, command_seq=0, sample_time_ns=0, publish_time_ns=T0, psm=huge,
                             psm_commanded=row(k=0)), T0)
    core.on_estimate(est(0, [1e200, 0.0, 0.0], quat=[1.0, 0.0, 0.0, 0.0], jaw=1e300, jaw_var=1e300), T0)
    r = core.report()
    assert r["samples"]["rejected_rotation_truth"] == {"right": 1} and r["instruments"]["right"]["orientation"][
        "now"]["n"] == 0
    assert r["accuracy"]["rmse_mm"] is None and r["instruments"]["right"]["jaw"]["now"]["rmse_deg"] is None
    json.dumps([r, core.snapshot(T0)], allow_nan=False)


def test_windowed_fit_sees_only_the_last_window():
    """Bad estimates early and perfect ones in the last window_s give windowed fit 100 % and running fit below."""
    core = MonitorCore(window_s=0.3)  # 30 samples at 100 Hz
    core.on_control(ctl(), T0)
    for k in range(100):
        core.on_truth(psm(k, pub(k)), pub(k))
        core.on_estimate(est(k, list(np.add(truth_pos(k), 0.005 if k < 50 else 0.0))), pub(k))
    snap = core.snapshot(pub(100))
    assert snap["window_fit_percent"] == 100.0 and snap["fit_percent"] < 90.0


def test_network_loss_delay_reorder_duplicates():
    """Two dropped seqs, one swapped pair, one duplicate and delays alternating 10/30 ms give loss 2 %,
    1 reorder, 1 duplicate, mean delay 20 ms and jitter 10 ms."""
    core = MonitorCore()
    core.on_control(ctl(), T0)
    order = [k for k in range(100) if k not in (10, 21)]  # one 30 ms, one 10 ms
    i, j = order.index(30), order.index(31)
    order[i], order[j] = 31, 30
    for k in range(100):
        core.on_truth(psm(k, pub(k)), pub(k))
    for k in order + [50]:
        core.on_net_psm(psm(k, pub(k), cls=wire.PsmSample), pub(k) + (10 if k % 2 else 30) * MS)
    fb = core.report()["network"]["feedback"]
    assert fb["loss"] == pytest.approx(0.02) and fb["loss_basis"] == 100
    assert (fb["received"], fb["distinct"], fb["reordered"], fb["duplicates"]) == (99, 98, 1, 1)
    assert fb["delay_ms"]["mean"] == pytest.approx(20.0) and fb["jitter_ms"] == pytest.approx(10.0)
    assert fb["delay_ms"]["p99"] == pytest.approx(30.0)


def test_live_loss_counts_only_seqs_old_enough():
    """In the live snapshot, truth samples younger than the settle time are not yet counted as lost."""
    core = MonitorCore(settle_s=0.5)
    core.on_control(ctl(), T0)
    for k in range(100):  # truth every 10 ms; net arrives for the first 50 only
        core.on_truth(psm(k, pub(k)), pub(k))
        if k < 50:
            core.on_net_psm(psm(k, pub(k), cls=wire.PsmSample), pub(k) + MS)
    assert core.snapshot(pub(99))["loss"] == 0.0  # seqs 0..49 are old enough, all arrived
    assert core.snapshot(pub(99) + 10**9)["loss"] == pytest.approx(0.5)


def test_latency_and_late_ticks():
    """End-to-end latency is estimate receive minus truth publish time; ticks with late_ns > 1 ms are counted."""
    core = MonitorCore()
    core.on_control(ctl(), T0)
    for k in range(100):
        core.on_truth(psm(k, pub(k)), pub(k))
        core.on_estimate(est(k, truth_pos(k), late_ns=3 * MS if k % 10 == 0 else 0), pub(k) + 35 * MS)
    r = core.report()
    assert r["latency"]["e2e_ms"]["p50"] == pytest.approx(35.0) and r["latency"]["e2e_ms"]["p99"] == pytest.approx(35)
    assert r["timing"]["late_1ms"] == 10 and r["timing"]["late_p99_ms"] == pytest.approx(3.0)


def test_stale_alarm_intervals():
    """STALE runs become alarm intervals (start/end step); the alarm is on while the newest estimate is STALE."""
    core = MonitorCore()
    core.on_control(ctl(n=30), T0)
    stale = set(range(5, 10)) | set(range(20, 30))
    for k in range(30):
        core.on_estimate(est(k, truth_pos(k), flags=wire.STALE if k in stale else 0), pub(k))
        if k == 12:
            assert not core.snapshot(pub(k))["stale_alarm"]
    st = core.report()["stale"]
    assert st["alarming"] and core.snapshot(pub(30))["stale_alarm"]
    assert st["fraction"] == pytest.approx(15 / 30) and st["n_intervals"] == 2
    assert [(i["start_step"], i["end_step"]) for i in st["intervals"]] == [(5, 9), (20, 29)]
    assert st["intervals"][0]["end_ns"] == pub(10) and st["intervals"][1]["end_ns"] is None


def test_liveliness_gaps():
    """A token that goes away and comes back is one gap with both times; a never-seen expected service is down."""
    core = MonitorCore(expect_services=["surgeon-console", "network-shaper"])
    core.on_alive("surgeon-console", True, 1)
    core.on_alive("surgeon-console", False, 5)
    core.on_alive("surgeon-console", True, 9)
    core.on_alive("surgeon-console", False, 12)
    lv = core.report()["liveliness"]
    assert lv["surgeon-console"]["gaps"] == [{"went_away_ns": 5, "came_back_ns": 9},
                                             {"went_away_ns": 12, "came_back_ns": None}]
    assert not lv["surgeon-console"]["alive"] and lv["surgeon-console"]["n_gaps"] == 2
    assert lv["network-shaper"] == {**lv["network-shaper"], "alive": False, "seen": False}
    assert core.snapshot(0)["alive"] == {"surgeon-console": False, "network-shaper": False}


def stats(service, pid=1, pub_ns=T0, heartbeat=0, **counters):
    return wire.ServiceStats(session=S, service=service, pid=pid, publish_time_ns=pub_ns, counters=counters,
                             heartbeat=heartbeat)


def test_accounting_counts_since_trial_start():
    """Accounting takes the robot/shaper/estimator counters (feedback) and the console/shaper/robot counters
    (commands, ``forward``) minus their values at the trial's start (a new pid means a restarted service, counted
    from zero); only the receiver's refusals of well-formed samples count as rejected (garbage on the wire is not
    part of the stream); duplicates the receiver counted are shown apart."""
    core = MonitorCore()
    core.on_stats(stats("patient-robot", published_psm=100, received_mtm=90))
    core.on_stats(stats("network-shaper", dropped_psm=7, dropped_mtm=3))
    core.on_stats(stats("surgeon-console", published_mtm=100))
    core.on_control(ctl(), T0)
    core.on_stats(stats("patient-robot", published_psm=200, received_mtm=185, rejected_future_mtm=1))
    core.on_stats(stats("network-shaper", dropped_psm=12, dropped_mtm=7))
    core.on_stats(stats("surgeon-console", published_mtm=200))
    core.on_stats(stats("patient-estimator", pid=2, received_psm=93, rejected_schema=5, rejected_duplicate_psm=1,
                        rejected_future_psm=1, rejected_future_mtm=4))
    acct = core.report()["accounting"]
    assert {k: v for k, v in acct.items() if k != "forward"} == {"published": 100, "delivered": 93,
                                                                 "dropped_by_shaper": 5, "rejected": 1,
                                                                 "unaccounted": 1, "excess": 0, "duplicates": 1}
    assert acct["forward"] == {"published": 100, "delivered": 95, "dropped_by_shaper": 4, "rejected": 1,
                               "unaccounted": 0, "excess": 0, "duplicates": 0}
    assert core.report()["services"]["network-shaper"]["counters"] == {"dropped_psm": 12, "dropped_mtm": 7}


def test_accounting_is_never_negative_and_counts_excess_and_duplicates():
    """When the receivers count more than was published (forgeries, a replay on top of the live stream), unaccounted
    stays 0 and the surplus is ``excess``; copies the receiver or the shaper recognised are ``duplicates``, outside
    the balance, on both links."""
    core = MonitorCore()
    core.on_control(ctl(), T0)
    core.on_stats(stats("patient-robot", published_psm=50, received_mtm=48, rejected_stale_mtm=3,
                        rejected_duplicate_mtm=2))
    core.on_stats(stats("network-shaper", dropped_psm=10, dropped_mtm=0, rejected_duplicate_psm=1))
    core.on_stats(stats("surgeon-console", published_mtm=50))
    core.on_stats(stats("patient-estimator", received_psm=45, rejected_future_psm=2, rejected_duplicate_psm=4))
    acct = core.report()["accounting"]
    assert {k: v for k, v in acct.items() if k != "forward"} == {"published": 50, "delivered": 45,
                                                                 "dropped_by_shaper": 10, "rejected": 2,
                                                                 "unaccounted": 0, "excess": 7, "duplicates": 5}
    assert acct["forward"] == {"published": 50, "delivered": 48, "dropped_by_shaper": 0, "rejected": 3,
                               "unaccounted": 0, "excess": 1, "duplicates": 2}


def test_implausible_messages_are_counted_by_reason_and_skipped():
    """Well-formed messages that cannot be genuine are refused in O(1), counted by stream and reason, and change no
    figure: publish times years ahead (they made the jitter 1.6e10 ms and the mean delay negative) or in the past,
    sequence numbers beyond the trial or far ahead of / behind the trial clock, repeats; and stats with an absurd
    publish time never replace a service's counters."""
    counted = []
    core = trial_core(n=100)
    core.count = counted.append
    for k in range(100):
        core.on_net_psm(psm(k, pub(k), cls=wire.PsmSample), pub(k) + 10 * MS)
    clean = core.report()
    now = pub(99)
    year = 365 * 86400 * 10**9
    for i in range(3):  # the three samples of the issue
        core.on_net_psm(psm(90 + i, now + year, cls=wire.PsmSample), now)
    core.on_truth(psm(95, now - year), now)
    core.on_estimate(est(95, truth_pos(95), pub_ns=now + year), now)
    core.on_net_mtm(psm(10**5, now, cls=wire.MtmSample), now)  # beyond the trial's 100 samples
    core.on_control(ctl(n=10_000, run_=1), T0)  # the next trial, longer: the clock bounds (100 Hz, ±2 s / 10 s)
    later = T0 + 20 * 10**9  # the trial clock at sample 2000
    core.on_truth(psm(2000, later), later)
    core.on_truth(psm(2000, later), later)  # a repeat
    core.on_truth(psm(999, later), later)  # 10 s behind: still plausible
    core.on_estimate(est(2000, truth_pos(2000), pub_ns=later), later)
    core.on_estimate(est(2000, truth_pos(2000), pub_ns=later), later)
    core.on_net_psm(psm(999, later, cls=wire.PsmSample), later)
    core.on_net_psm(psm(998, later, cls=wire.PsmSample), later)
    mid = T0 + 5 * 10**9
    core.on_net_mtm(psm(800, mid, cls=wire.MtmSample), mid)  # 3 s ahead of sample 500
    core.on_estimate(est(702, truth_pos(702), pub_ns=mid), mid)  # 202 ahead: one too many
    core.on_stats(stats("patient-estimator", pub_ns=mid + year, received_psm=10**6), mid)
    assert "patient-estimator" not in core.stats
    first = core._ready[0]  # the 100-sample trial, reported when the next one started
    for part in ("accuracy", "network"):
        assert first[part] == clean[part], part
    assert first["samples"]["rejected"] == {"psm/net:clock": 3, "truth:clock": 1, "estimate:clock": 1,
                                            "mtm/net:beyond_trial": 1}
    r = core.report()
    assert r["samples"]["rejected"] == {"truth:duplicate": 1, "estimate:duplicate": 1, "psm/net:stale": 1,
                                        "mtm/net:future": 1, "estimate:future": 1, "stats:clock": 1}
    assert r["samples"]["truth"] == 2 and r["network"]["feedback"]["distinct"] == 1
    assert sorted(counted) == sorted(["clock"] * 6 + ["beyond_trial", "duplicate", "duplicate", "stale", "future",
                                                      "future"])
    assert core.rejects["clock"] == 6 and core.rejects_where[wire.PSM_NET] == 4


def test_an_end_before_the_last_sample_is_refused():
    """An end announced well before the trial's last sample time (a forged one) is counted (early_end) and ignored:
    the trial goes on and ends at the genuine end, whose clock step the report gives."""
    core = MonitorCore()
    core.on_control(ctl(n=1000), T0)  # 10 s at 100 Hz: the last sample is due at T0 + 9.99 s
    core.on_control(ctl("end", n=1000), T0 + 3 * 10**9)
    assert core.report()["samples"]["rejected"] == {"control:early_end": 1}
    assert core.poll(T0 + 9 * 10**9, 10**9) == [] and core.snapshot(T0)["state"] == "running"
    core.on_control(ctl("end", n=1000), T0 + 9 * 10**9 + 500 * MS)  # within the 1 s slack: genuine
    (rep,) = core.poll(T0 + 11 * 10**9, 10**9)
    assert rep["trial"]["ended"] and rep["trial"]["end_step"] == 950


def test_a_huge_announced_trial_allocates_as_its_clock_advances():
    """A start announcing 2**39 samples allocates nothing up front (it used to allocate ~200 MB at once): the arrays
    grow with the samples the trial clock allows, never beyond max_trial_samples, and what lies beyond is counted."""
    from tikf_services.monitor.core import MonitorLimits

    core = MonitorCore(limits=MonitorLimits(max_trial_samples=5500))
    core.on_control(ctl(n=2**39), T0)
    assert core.cap == 0 and core.truth_has.nbytes == 0 and core.ins["right"].truth["now"].nbytes == 0
    core.on_truth(psm(10**7, T0), T0)  # far ahead of the clock: refused, nothing allocated
    assert core.cap == 0
    core.on_truth(psm(500, T0 + 5 * 10**9), T0 + 5 * 10**9)
    assert core.cap == 1024
    t = T0 + 60 * 10**9  # the clock at sample 6000
    for k in (4999, 5400, 5499, 5500, 6000):
        core.on_truth(psm(k, t), t)
    r = core.report()
    assert core.cap == 5500 and r["samples"]["truth"] == 4
    assert r["samples"]["ignored"] == {"truth_beyond_max_trial_samples": 2}
    assert r["samples"]["rejected"] == {"truth:future": 1}


def test_names_of_services_are_bounded():
    """Stats and tokens under ever new service names (a flood of forgeries) keep at most MAX_SERVICES of them; the
    rest are counted, and a known service's stats still count."""
    from tikf_services.monitor.core import MAX_SERVICES

    core = MonitorCore()
    for i in range(MAX_SERVICES + 10):
        core.on_stats(stats(f"svc{i}"), T0)
        core.on_alive(f"svc{i}", True, T0)
    core.on_stats(stats("svc0", received_psm=1), T0)
    assert len(core.stats) == len(core.alive) == MAX_SERVICES and core.stats["svc0"].counters == {"received_psm": 1}
    assert core.rejects["too_many_services"] == 20 and core.rejects_where == {"stats": 10, "alive": 10}


def test_a_service_whose_heartbeat_stands_is_stuck_while_its_token_lasts():
    """A service whose token is there but whose heartbeat stands (or whose stats stop) for stuck_after_s is stuck
    — in the snapshot, the report (with its interval) — until the heartbeat advances again; a restart (new pid)
    and stats that report no heartbeat count as advancing; a token that goes away ends the stuck interval."""
    from tikf_services.monitor.core import MonitorLimits

    S_ = 10**9
    core = MonitorCore(expect_services=["patient-estimator", "network-shaper"],
                       limits=MonitorLimits(stuck_after_s=2.0))
    for svc in ("patient-estimator", "network-shaper", "patient-robot"):
        core.on_alive(svc, True, T0)
    for i in range(4):  # both beat until T0 + 3 s; then the estimator's heartbeat stands at 40
        core.on_stats(stats("network-shaper", pub_ns=T0 + i * S_, heartbeat=100 * (i + 1)), T0 + i * S_)
        core.on_stats(stats("patient-estimator", pub_ns=T0 + i * S_, heartbeat=10 * (i + 1)), T0 + i * S_)
        core.poll(T0 + i * S_, S_)
    for i in range(4, 8):
        core.on_stats(stats("network-shaper", pub_ns=T0 + i * S_, heartbeat=100 * (i + 1)), T0 + i * S_)
        core.on_stats(stats("patient-estimator", pub_ns=T0 + i * S_, heartbeat=40), T0 + i * S_)
        core.poll(T0 + i * S_ + 1, S_)
    snap = core.snapshot(T0 + 8 * S_)
    assert snap["stuck"] == {"patient-estimator": True, "network-shaper": False, "patient-robot": True}
    lv = core.report()["liveliness"]
    assert lv["patient-estimator"]["stuck_intervals"] == [{"since_ns": T0 + 3 * S_, "detected_ns": T0 + 5 * S_ + 1,
                                                           "to_ns": None}]
    assert lv["patient-robot"]["stuck_intervals"][0]["since_ns"] == T0  # a token and never any stats
    core.on_stats(stats("patient-estimator", pub_ns=T0 + 8 * S_, heartbeat=41), T0 + 8 * S_)
    core.on_alive("patient-robot", False, T0 + 8 * S_)
    lv = core.report()["liveliness"]
    assert not lv["patient-estimator"]["stuck"] and lv["patient-estimator"]["n_stuck"] == 1
    assert lv["patient-estimator"]["stuck_intervals"][0]["to_ns"] == T0 + 8 * S_
    assert not lv["patient-robot"]["stuck"] and lv["patient-robot"]["stuck_intervals"][0]["to_ns"] == T0 + 8 * S_
    for i in range(9, 15):  # restarted (pid 2, heartbeat from 1), then an older service that reports none (0)
        core.on_stats(stats("patient-estimator", pid=2, pub_ns=T0 + i * S_, heartbeat=1 if i == 9 else 0),
                      T0 + i * S_)
        core.poll(T0 + i * S_, S_)
    assert core.report()["liveliness"]["patient-estimator"]["n_stuck"] == 1


def test_trials_in_a_row():
    """A report is due grace after a trial's end; a new start resets the figures, and a start that cuts a
    trial short reports the old one first; estimates of another trial are ignored."""
    core = MonitorCore()
    core.on_control(ctl(n=10, trial="a"), T0)
    for k in range(10):
        core.on_truth(psm(k, pub(k)), pub(k))
        core.on_estimate(est(k, truth_pos(k), trial="a"), pub(k))
    core.on_control(ctl("end", n=10, trial="a"), T0 + 10**9)
    assert core.poll(T0 + 10**9 + 10, 10**9) == []
    (rep,) = core.poll(T0 + 2 * 10**9, 10**9)
    assert rep["trial"]["name"] == "a" and rep["trial"]["ended"] and rep["accuracy"]["aligned"] == 10
    assert core.poll(T0 + 3 * 10**9, 10**9) == []
    core.on_control(ctl(n=20, trial="b", run_=1), T0 + 4 * 10**9)
    core.on_estimate(est(3, truth_pos(3), trial="a"), T0)
    core.on_truth(psm(0, pub(0)), pub(0))
    core.on_control(ctl(n=5, trial="c", run_=2), T0 + 5 * 10**9)
    (rep,) = core.poll(T0 + 5 * 10**9, 10**9)
    assert rep["trial"]["name"] == "b" and not rep["trial"]["ended"] and rep["samples"]["truth"] == 1
    assert rep["samples"]["ignored"] == {"estimate_other_trial": 1}
    assert core.report()["samples"]["truth"] == 0 and core.snapshot(T0)["trial"] == "c"


def test_report_is_plain_json_even_without_data():
    """Reports with no trial, and with a trial but no data, serialise as strict JSON (missing figures are null)."""
    core = MonitorCore()
    for _ in range(2):
        r = core.report()
        assert json.loads(json.dumps(r, allow_nan=False)) == r
        json.dumps(core.snapshot(T0), allow_nan=False)
        core.on_control(ctl(), T0)
    r = trial_core().report()
    assert json.loads(json.dumps(r, allow_nan=False)) == r
    assert r["accuracy"]["fit_percent"] is None or isinstance(r["accuracy"]["fit_percent"], float)


def test_write_report_writes_both_files_atomically(tmp_path):
    """write_report writes report.json/.md and report-<run> copies, the loop as realized into in-force.json beside
    them (not into the report); a failing write keeps the old files whole and leaves no temporary file behind."""
    r = trial_core(offset=(0.003, 0.004, 0.0)).report()
    j, m = write_report(r, tmp_path / "out")
    rest = {k: v for k, v in r.items() if k != "in_force"}
    assert json.loads(j.read_text()) == rest and "| 5.000 mm | 5.000 mm |" in m.read_text()
    side = json.loads((tmp_path / "out" / "in-force.json").read_text())
    assert {k: side[k] for k in r["in_force"]} == r["in_force"] and side["run"] == 0
    assert len(side["in_force"]) == len(side["feedback_arrival_ns"]) == len(side["estimate_newest"]) > 0
    assert (tmp_path / "out" / "report-0.json").is_file() and (tmp_path / "out" / "report-0.md").is_file()
    before = j.read_text()
    with pytest.raises(ValueError):
        write_report({**r, "accuracy": {**r["accuracy"], "rmse_mm": float("nan")}}, tmp_path / "out")
    assert j.read_text() == before
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["in-force-0.json", "in-force.json",
                                                                    "report-0.json", "report-0.md", "report.json",
                                                                    "report.md"]


def test_report_md_and_the_live_line_show_both_instruments(tmp_path):
    """report.md holds one table per instrument (position, orientation and jaw of every estimate, the rotation
    rows refused) and the terminal line each instrument's RMSE of position, orientation and jaw."""
    from tikf_services.monitor.service import _live_line

    rows, cmds, ests = _two_arm_trial(bad_left_rot=(11,))
    core = _feed_two_arm(rows, cmds, ests)
    r = core.report()
    md = write_report(r, tmp_path)[1].read_text()
    assert "### right instrument (120 ticks; orientation 120, jaw 120)" in md
    assert "### left instrument (120 ticks; orientation 95, jaw 96)" in md
    now = r["instruments"]["left"]["orientation"]["now"]
    assert f"| {now['rmse_deg']:.2f}° | {now['max_deg']:.2f}° | {100 * now['coverage_2sigma']:.1f} % |" in md
    assert "not a rotation (orientation not scored): {'right': 0, 'left': 1}" in md
    line = _live_line(core.snapshot(pub(120)))
    ins = core.snapshot(pub(120))["instruments"]
    assert f"rmse R {ins['right']['position']['now']['rmse_mm']:.2f} mm " \
           f"{ins['right']['orientation']['now']['rmse_deg']:.1f}° jaw " in line and ", L " in line


def test_main_print_config_and_bad_value(capsys):
    """`--print-config` prints the resolved config as JSON and returns 0; a bad value returns 2 with one line."""
    assert main(["--print-config", "--window-s", "2.5", "--no-display", "--expect-services", "a,b"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["window_s"] == 2.5 and doc["display"] is False and doc["expect_services"] == ["a", "b"]
    assert main(["--window-s", "-1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tikf monitor: error: --window-s") and "Traceback" not in err


# --- live, against an in-process router ------------------------------------------------------------------
def live_trial(ep, tmp_path, before=None, n=60):  # n > 50: the trial drops 10/20/30, swaps 40/41, repeats 50
    """Start run() in a thread, wait until it publishes stats, call ``before(session)``, publish a trial of
    ``n`` samples and return (run's return code, the report)."""
    cfg = MonitorConfig(session=S, connect=[ep], report_dir=str(tmp_path), display=False, exit_after_trials=1,
                        grace_s=0.3, stats_period_s=0.2, connect_timeout_s=5)
    stop = Stopper(install=False)
    result = {}
    th = threading.Thread(target=lambda: result.setdefault("rc", run(cfg, stop)), daemon=True)
    sess = zenoh.open(zenoh_config("client", ep))
    try:
        up = threading.Event()
        sub = sess.declare_subscriber(wire.key(S, f"{wire.STATS}/monitor"), lambda _s: up.set())
        tokens = [sess.liveliness().declare_token(wire.key(S, f"{wire.ALIVE}/{name}"))
                  for name in ("surgeon-console", "network-shaper", "patient-robot", "patient-estimator")]
        th.start()
        assert up.wait(10), "the monitor never published its stats"
        if before:
            before(sess)
        put = lambda stream, msg: sess.put(wire.key(S, stream), wire.encode(msg))  # noqa: E731
        now = time.time_ns()
        put(wire.CONTROL, ctl(n=n, trial="live", start=now))
        time.sleep(0.2)
        pubs = [time.time_ns() for _ in range(n)]
        for k in range(n):
            put(wire.TRUTH, psm(k, pubs[k]))
        net = [k for k in range(n) if k not in (10, 20, 30)]
        if n > 41:
            i, j = net.index(40), net.index(41)
            net[i], net[j] = 41, 40
        for k in net + [50]:
            put(wire.PSM_NET, psm(k, pubs[k] - 20 * MS, cls=wire.PsmSample))
            put(wire.MTM_NET, psm(k, pubs[k] - 20 * MS, cls=wire.MtmSample))
        for k in range(n):
            put(wire.ESTIMATE, est(k, list(np.add(truth_pos(k), (0.001, 0, 0))), trial="live",
                                   flags=wire.STALE if 5 <= k < 10 else 0, pub_ns=time.time_ns()))
        for svc, counters in (("patient-robot", {"published_psm": n}), ("network-shaper", {"dropped_psm": 3}),
                              ("patient-estimator", {"received_psm": n - 3})):
            put(f"{wire.STATS}/{svc}", stats(svc, pub_ns=time.time_ns(), **counters))
        time.sleep(0.3)
        put(wire.CONTROL, ctl("end", n=n, trial="live", start=now))
        th.join(20)
        assert not th.is_alive(), "run() did not return after the trial's report"
        sub.undeclare()
        for t in tokens:
            t.undeclare()
    finally:
        stop.set()
        if th.is_alive():
            th.join(10)
        sess.close()
    return result.get("rc"), json.loads((tmp_path / "report.json").read_text())


def test_run_live_trial_writes_report_and_exits(router_ep, tmp_path):
    """run() follows a fake trial through a real router, writes a report with the right figures and returns 0
    after exit_after_trials=1."""
    rc, r = live_trial(router_ep, tmp_path)
    assert rc == 0 and (tmp_path / "report.md").is_file() and (tmp_path / "report-0.json").is_file()
    assert r["trial"]["name"] == "live" and r["trial"]["ended"] and r["samples"]["truth"] == 60
    assert r["accuracy"]["aligned"] == 60 and r["accuracy"]["rmse_mm"] == pytest.approx(1.0)
    fb = r["network"]["feedback"]
    assert fb["loss"] == pytest.approx(3 / 60) and (fb["reordered"], fb["duplicates"]) == (1, 1)
    assert 20.0 <= fb["delay_ms"]["p50"] < 500.0 and r["network"]["command"]["distinct"] == 57
    assert [(i["start_step"], i["end_step"]) for i in r["stale"]["intervals"]] == [(5, 9)]
    assert {k: v for k, v in r["accounting"].items() if k != "forward"} == {
        "published": 60, "delivered": 57, "dropped_by_shaper": 3, "rejected": 0, "unaccounted": 0, "excess": 0,
        "duplicates": 0}
    assert all(r["liveliness"][s]["alive"] for s in MonitorConfig().expect_services)


def test_run_counts_garbage_as_rejected(router_ep, tmp_path):
    """Garbage bytes on every subscribed key are counted as rejected (by reason and stream) and do not stop
    the monitor, which still reports the trial that follows."""
    streams = [wire.TRUTH, wire.PSM_NET, wire.MTM_NET, wire.ESTIMATE, wire.CONTROL, f"{wire.STATS}/x"]

    def garbage(sess):
        for stream in streams:
            sess.put(wire.key(S, stream), b"\xc1 not msgpack")
        time.sleep(0.2)

    rc, r = live_trial(router_ep, tmp_path, before=garbage)
    assert rc == 0 and r["samples"]["truth"] == 60 and r["accuracy"]["aligned"] == 60
    # the trial repeats seq 50 on psm/net and mtm/net: refused as duplicates, beside the garbage
    assert r["rejects"]["monitor"] == {"not_msgpack": len(streams), "duplicate": 2}
    assert r["rejects"]["monitor_by_stream"] == {s: 1 for s in streams[:5]} | {f"{wire.STATS}/**": 1} | {
        wire.PSM_NET: 2, wire.MTM_NET: 2}
    assert r["samples"]["rejected"] == {"psm/net:duplicate": 1, "mtm/net:duplicate": 1}
