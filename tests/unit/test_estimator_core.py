"""The patient-estimator's core without Zenoh: every instrument of the model from one master stream, its published
bytes, the instruments a trial asks for, rows whose rotation is not one, joining mid-trial, and its warm-up."""

from __future__ import annotations

import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest

from tikf.data.source import select_trial
from tikf.evaluate import instruments_of
from tikf.filters import Arrays, PoseArrays, run_loop, run_pose
from tikf.filters import pose_kernels as PK
from tikf.loop import simulate
from tikf.model import Model, load_full, output_column
from tikf.network import Condition
from tikf_services import wire
from tikf_services.patient_estimator import EstimatorConfig, EstimatorCore, Lane, LocalService
from tikf_services.patient_estimator.core import FIELDS

TOL = 1e-12


class _Pub:
    def __init__(self):
        self.got: list[bytes] = []

    def put(self, b):
        self.got.append(b)


def _control(trial, arm="both", start_in_s=5.0, **kw) -> wire.TrialControl:
    now = time.time_ns()
    return wire.TrialControl(session="s", event="start", trial=trial.name, rate_hz=trial.rate_hz,
                             n_samples=len(trial), start_time_ns=now + int(start_in_s * 1e9), publish_time_ns=now,
                             arm=arm, initial_mtm=trial.kin[0, :38].tolist(), initial_psm=trial.kin[0, 38:].tolist(),
                             **kw)


def _lane(model: Model | None = None, **cfg) -> tuple[Lane, LocalService, _Pub]:
    cfg = EstimatorConfig(session="s", **cfg)
    svc, pub = LocalService(stats_due=True), _Pub()
    core = EstimatorCore(cfg, model or load_full(None), svc.counters)
    return Lane(cfg, svc, core, pub), svc, pub


def _mtm(k: int, row) -> wire.MtmSample:
    return wire.MtmSample(session="s", seq=k, sample_time_ns=0, publish_time_ns=wire.MIN_WALL_NS, mtm=list(row))


def _psm(j: int, c: int, row) -> wire.PsmSample:
    return wire.PsmSample(session="s", seq=j, command_seq=c, sample_time_ns=0, publish_time_ns=wire.MIN_WALL_NS,
                          psm=list(row))


def _replay(lane: Lane, trial, run, hostile=None) -> list[dict]:
    """Feed the core each tick's arrivals of ``run`` (master row k at tick k, the PSM samples as they arrive, each
    the recording at its echo) and build tick k's payload; the decoded estimates by tick (None: not published).
    ``hostile(k, mtm_row, psm_rows)`` may spoil the rows first."""
    kin, core = trial.kin, lane.core
    out = [None]
    for k in range(1, len(kin)):
        m = kin[k, :38].copy()
        zs = [(int(j), int(c), kin[c, 38:].copy()) for j, c, t in zip(run.z_seq, run.z_echo, run.z_tick,
                                                                       strict=True) if t == k]
        if hostile is not None:
            hostile(k, m, zs)
        core.on_sample(0, _mtm(k, m))
        for j, c, z in zs:
            core.on_sample(1, _psm(j, c, z))
        payload, *_ = lane._payload(k, 0)
        out.append(None if payload is None else msgpack.unpackb(payload))
    return out


def test_every_instrument_live_equals_the_offline_run_bit_for_bit():
    """The estimates the core publishes for both instruments at each tick — position now, commanded, their variances,
    zoh (and dr to 1e-12), orientation and jaw now, commanded, their spreads, zoh and dr — are the offline evaluation's
    (run_loop per instrument, run_pose for all) on the same two-way draws."""
    trial = select_trial(duration_s=8)
    model = load_full(None)
    lane, _svc, _pub = _lane(model)
    lane.core.on_control(_control(trial))
    lane.begin()
    H = lane.core.instruments[0].filter.H
    run = simulate(len(trial), int(1e9 / trial.rate_hz), Condition(delay_ms=70, jitter_ms=30, loss=0.2), (3, 4),
                   profile="two-way")
    got = _replay(lane, trial, run)
    items = instruments_of(model)
    assert [s for s, *_ in items] == ["right", "left"] == [ins.side for ins in lane.core.instruments]
    pose = run_pose(PoseArrays([(mtm, f"psm_{s}", rot, jaw) for s, _p, mtm, rot, jaw in items], history=H), trial.kin,
                    run)["out"]
    O = PK
    for i, (side, pos, *_rest) in enumerate(items):
        ar = Arrays.of(pos)
        off = run_loop(ar, ar.raw(trial.kin), np.ascontiguousarray(trial.get(output_column(pos))), run, history=H)
        for k in range(1, len(trial)):
            e = got[k]["instruments"][side]
            for field, want in (("pos", off["tikf"]["y"]), ("var", off["tikf"]["var"]),
                                ("commanded_pos", off["tikf"]["y_commanded"]),
                                ("commanded_var", off["tikf"]["var_commanded"]), ("zoh_pos", off["zoh"]["y"])):
                assert e[field] == want[k].tolist(), (side, k, field)
            np.testing.assert_allclose(e["dr_pos"], off["dr"]["y"][k], atol=TOL, rtol=0)
            o = pose[k, i]
            for field, a, n in (("quat", O.O_NOW_Q, 4), ("quat_cov", O.O_NOW_COV, 9), ("commanded_quat", O.O_CMD_Q, 4),
                                ("commanded_quat_cov", O.O_CMD_COV, 9), ("zoh_quat", O.O_ZOH_Q, 4),
                                ("dr_quat", O.O_DR_Q, 4)):
                assert e[field] == o[a:a + n].tolist(), (side, k, field)
            for field, a in (("jaw", O.O_JAW), ("jaw_var", O.O_JAW_VAR), ("commanded_jaw", O.O_JAW_CMD),
                             ("commanded_jaw_var", O.O_JAW_CMD_VAR), ("zoh_jaw", O.O_JAW_ZOH), ("dr_jaw", O.O_JAW_DR)):
                assert e[field] == float(o[a]), (side, k, field)
        assert np.any(run.in_force < np.arange(len(trial)))  # the forward link did delay commands


@pytest.mark.parametrize("arm", ["both", "left"])
def test_one_compiled_call_per_tick_equals_the_calls_one_by_one(arm):
    """The tick of every estimator in one compiled call (``LiveTick``, the delay-aware filter's live path) gives
    exactly what each instrument's ``advance_loop`` then the pose estimator's ``advance`` give, tick by tick — also
    when more rows arrive in a tick than its scratch holds (bursts after a stall; capacity 2 here) — and leaves the
    same counters."""
    from tikf.filters import LiveTick

    trial = select_trial(duration_s=6)
    run = simulate(len(trial), int(1e9 / trial.rate_hz), Condition(delay_ms=90, jitter_ms=60, loss=0.3), (5, 6),
                   profile="two-way")
    lanes = []
    for fused in (True, False):
        lane, _svc, _pub = _lane()
        lane.core.on_control(_control(trial, arm=arm))
        lane.begin()
        core = lane.core
        assert core.live is not None
        if fused:
            core.live = LiveTick([(i.filter, i.baselines) for i in core.instruments], core.pose, capacity=2)
        else:
            core.live = None
        lanes.append(lane)
    kin = trial.kin
    # master rows 46–49 of every 50 held back and delivered with row 50: five at once, out of order
    burst = {k: [] if k % 50 > 45 else [k, 49, 46, 48, 47] if k % 50 == 0 else [k] for k in range(1, len(kin))}
    burst = {k: [m if m == k else k - 50 + m for m in ms] for k, ms in burst.items()}
    for k in range(1, len(kin)):
        got = []
        for lane in lanes:
            core = lane.core
            for m in burst[k]:
                core.on_sample(0, _mtm(m, kin[m, :38]))
            for j, c, t in zip(run.z_seq, run.z_echo, run.z_tick, strict=True):
                if t == k:
                    core.on_sample(1, _psm(int(j), int(c), kin[c, 38:]))
            outs, pose, age, _ = core.tick(k)
            got.append(([(o.copy(), z.copy(), d.copy()) for o, z, d in outs], pose.copy(), age))
        (oa, pa, aa), (ob, pb, ab) = got
        assert aa == ab, k
        for x, y in zip(oa, ob, strict=True):
            for u, v in zip(x, y, strict=True):
                np.testing.assert_array_equal(u, v)
        np.testing.assert_array_equal(pa, pb)
    a, b = (lane.core for lane in lanes)
    assert [i.filter.counters() for i in a.instruments] == [i.filter.counters() for i in b.instruments]
    assert a.pose.counters() == b.pose.counters()
    assert max(len(v) for v in burst.values()) > 2


def test_published_bytes_are_the_schema_s_own():
    """Each payload the hot path writes (``wire.encode_fields``, no validation) is exactly ``wire.encode`` of the
    validated Estimate it decodes to — unit quaternions, every field of both instruments — also for the no-data tick
    of a joined trial."""
    trial = select_trial(duration_s=3)
    kin = trial.kin
    lane, _svc, _pub = _lane()
    lane.core.on_control(_control(trial))
    lane.begin()
    payloads = []
    for k in range(2, 60):
        lane.core.on_sample(0, _mtm(k, kin[k, :38]))
        if k % 4:
            lane.core.on_sample(1, _psm(k - 1, k - 2, kin[k - 2, 38:]))
        payloads.append(lane._payload(k, 123)[0])
    lane.core.begin(lane.trial, first_step=70)  # joining: no sample yet, then one
    payloads.append(lane._payload(70, 0)[0])
    lane.core.on_sample(0, _mtm(71, kin[71, :38]))
    lane.core.on_sample(1, _psm(70, 69, kin[69, 38:]))
    payloads.append(lane._payload(71, 0)[0])
    flags = [msgpack.unpackb(p)["flags"] for p in payloads[-2:]]
    assert flags[0] & wire.NO_DATA and not flags[1] & wire.NO_DATA
    for p in payloads:
        assert wire.encode(wire.decode(wire.Estimate, p, "s")) == p
    doc = msgpack.unpackb(payloads[-1])
    assert list(doc["instruments"]) == ["right", "left"] and list(doc["instruments"]["left"]) == list(
        wire.InstrumentEstimate.model_fields)
    assert all(doc["instruments"][s]["quat"] is not None and doc["instruments"][s]["jaw"] is not None
               for s in ("right", "left"))


@pytest.mark.parametrize("arm, want", [("both", ["right", "left"]), ("left", ["left"]), ("right", ["right"])])
def test_the_trial_s_arm_picks_the_instruments(arm, want):
    """``both`` estimates every instrument the model has, ``left``/``right`` that one alone."""
    trial = select_trial(duration_s=2)
    lane, _svc, _pub = _lane()
    lane.core.on_control(_control(trial, arm=arm))
    lane.begin()
    lane.core.on_sample(0, _mtm(1, trial.kin[1, :38]))
    p, *_ = lane._payload(1, 0)
    assert list(msgpack.unpackb(p)["instruments"]) == want


def test_a_trial_naming_an_instrument_the_model_lacks_is_refused_and_counted():
    """A right-only model refuses a trial of the left instrument (counted ``rejected_arm``, nothing started) and
    serves a ``both`` trial with its one instrument; orientation and jaw are None for a position-only model."""
    full = load_full(None)
    right = Model.from_position(full.position("right"))
    trial = select_trial(duration_s=2)
    lane, svc, _pub = _lane(right)
    lane.core.on_control(_control(trial, arm="left"))
    assert lane.core.pending is None and svc.counters["rejected_arm"] == 1
    lane.core.on_control(_control(trial, arm="both"))
    lane.begin()
    assert lane.core.pose is None
    lane.core.on_sample(0, _mtm(1, trial.kin[1, :38]))
    p, *_ = lane._payload(1, 0)
    e = wire.decode(wire.Estimate, p, "s")
    assert list(e.instruments) == ["right"] and e.instruments["right"].quat is None
    assert e.instruments["right"].jaw is None


def test_rows_whose_rotation_is_not_one_are_refused_and_counted():
    """Master and PSM rows with a zero, scaled or non-orthonormal rotation block (NaN is the wire's to refuse) are
    refused by the pose estimator and counted as ``rejected_rotation``, while every estimate stays finite with unit
    quaternions and the positions, which use those rows, are those of a clean run; a trial whose initial rows hold
    such a block is refused (``rejected_trial``)."""
    trial = select_trial(duration_s=4)
    run = simulate(len(trial), int(1e9 / trial.rate_hz), Condition(delay_ms=7, jitter_ms=5, loss=0.1), (1, 2),
                   profile="two-way")
    masters, samples = set(), set()

    def hostile(k, m, zs):
        if k % 9 == 0:
            m[3:12] = 0.0  # mtm_left's rotation: zeros
            masters.add(k)
        if k % 11 == 0:
            m[22:31] *= 1.5  # mtm_right's: scaled
            masters.add(k)
        if k % 13 == 0:
            for j, _c, z in zs:
                z[22:31] = [1, 0.3, 0, 0, 1, 0, 0, 0, 1]  # psm_right's: not orthonormal
                samples.add(j)
    runs = []
    for spoil in (hostile, None):
        lane, svc, _pub = _lane()
        lane.core.on_control(_control(trial))
        lane.begin()
        runs.append(_replay(lane, trial, run, spoil))
        if spoil is not None:
            lane.finish()  # the refusals counted for the trial's stats
            hostile_lane, counters = lane, svc.counters
    assert len(masters) < counters["rejected_rotation"] <= len(masters) + len(samples)
    for e, clean in zip(runs[0][1:], runs[1][1:], strict=True):
        for side in ("right", "left"):
            ie = wire.InstrumentEstimate.model_validate(e["instruments"][side])  # unit quaternions
            assert all(np.isfinite(ie.quat_cov)) and np.isfinite(ie.jaw)
            assert {f: e["instruments"][side][f] for f in FIELDS[:6]} == {f: clean["instruments"][side][f]
                                                                          for f in FIELDS[:6]}
    bad = trial.kin[0, 38:].copy()
    bad[3:12] = 0.0
    hostile_lane.core.on_control(wire.TrialControl(**{**_control(trial).model_dump(), "run": 1,
                                                      "initial_psm": bad.tolist()}))
    assert counters["rejected_trial"] == 1 and hostile_lane.core.pending is None


def test_joining_mid_trial_starts_every_estimator_from_the_newest_sample():
    """A core that joins a running trial starts the position filters and the pose estimator at the newest sample's
    echo (with a PSM row whose rotation is not one it waits for the next), then publishes every field."""
    trial = select_trial(duration_s=6)
    kin = trial.kin
    lane, svc, _pub = _lane()
    lane.core.on_control(_control(trial, start_in_s=-3))
    lane.begin()
    k0 = lane.core.first_step
    assert k0 > 50 and not lane.core.started
    bad = kin[k0 - 2, 38:].copy()
    bad[3:12] = 0.0
    lane.core.on_sample(0, _mtm(k0 - 2, kin[k0 - 2, :38]))
    lane.core.on_sample(1, _psm(k0 - 2, k0 - 3, bad))
    p, _age, flags, _c = lane._payload(k0, 0)
    assert flags & wire.NO_DATA and svc.counters["rejected_rotation"] == 1
    lane.core.on_sample(0, _mtm(k0 + 1, kin[k0 + 1, :38]))
    lane.core.on_sample(1, _psm(k0 - 1, k0 - 3, kin[k0 - 3, 38:]))
    p, _age, flags, _c = lane._payload(k0 + 1, 0)
    e = wire.decode(wire.Estimate, p, "s")
    assert not flags & wire.NO_DATA and svc.counters["joined_mid_trial"] == 1
    assert lane.core.pose.k == k0 + 1 and all(i.filter.k == k0 + 1 for i in lane.core.instruments)
    for side, psm in (("right", 57), ("left", 38)):
        assert e.instruments[side].zoh_pos == kin[k0 - 3, psm:psm + 3].tolist()
        assert e.instruments[side].zoh_jaw == kin[k0 - 3, psm + 18]


def test_warm_up_compiles_every_kernel_a_live_tick_calls():
    """After ``warm_up`` (what the service runs before its liveliness token) a lane's live ticks — both instruments'
    position filters and baselines and the pose estimator, each filter kind — compile no new kernel signature."""
    code = """
import time
import numba
from tikf.filters import warm_up, kernels, twoway, pose_kernels, fused
from tikf.model import load_full
import test_estimator_core as T

def signatures():
    return {(m.__name__, n): len(f.signatures) for m in (kernels, twoway, pose_kernels, fused)
            for n, f in vars(m).items()
            if isinstance(f, numba.core.registry.CPUDispatcher)}

model = load_full(None)
for name in ("tikf", "paper", "zoh"):
    warm_up(name, model)
before = signatures()
assert sum(before.values()) >= 10, before  # the kernels the live path calls, compiled
trial = T.select_trial(duration_s=3)
run = T.simulate(len(trial), int(1e9 / trial.rate_hz), T.Condition(delay_ms=40, jitter_ms=20, loss=0.2), (1, 2))
for name in ("tikf", "paper", "zoh"):
    lane, _s, _p = T._lane(model, filter=name)
    lane.core.on_control(T._control(trial))
    lane.begin()
    T._replay(lane, trial, run)
after = signatures()
print({k: (before.get(k), v) for k, v in after.items() if before.get(k) != v})
"""
    from support import ROOT

    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                       cwd=ROOT / "tests" / "unit", env={**__import__("os").environ,
                                                         "PYTHONPATH": str(ROOT / "tests")})
    assert p.returncode == 0, p.stderr[-3000:]
    assert p.stdout.strip() == "{}", p.stdout


def test_a_tick_with_a_number_that_is_not_finite_is_skipped_and_counted():
    """A tick whose position or pose outputs hold a NaN or an infinity publishes nothing and is counted
    (``nonfinite_estimates``); the next finite tick is published again."""
    trial = select_trial(duration_s=2)
    lane, svc, pub = _lane()
    lane.core.on_control(_control(trial))
    lane.begin()
    real = lane.core.tick
    spoil = {"what": None}

    def tick(k):
        outs, pose, age, compute = real(k)
        if spoil["what"] == "position":
            outs[1][0][1, 2] = np.nan  # the left instrument's variance
        elif spoil["what"] == "pose":
            pose[0, PK.O_JAW] = np.inf
        return outs, pose, age, compute

    lane.core.tick = tick
    for what in ("position", "pose", None):
        spoil["what"] = what
        lane.tick(lane.t0 + lane.k * lane.period_ns)  # on time
    assert svc.counters["nonfinite_estimates"] == 2 and len(pub.got) == 1
    assert all(np.isfinite(np.array(msgpack.unpackb(pub.got[0])["instruments"]["left"]["var"])))
