"""Given estimators in the live estimator's core, driven by a fake clock (no Zenoh): their published estimates equal
the offline per-tick path's on the same arrivals, and one that raises, answers a wrong shape or NaN, or overruns its
budget is counted and flagged while every tick of it and of the built-in estimator is still published."""

from __future__ import annotations

import json

import msgpack
import numpy as np
import pytest
from support import ROOT

from tikf.data.source import select_trial
from tikf.estimators import load, offline_run, run_per_tick
from tikf.loop import simulate
from tikf.model import load_full
from tikf.network import Condition
from tikf_services import wire
from tikf_services.patient_estimator import EstimatorConfig, EstimatorCore, Lane, LocalService

EXAMPLE = "examples/estimators/cv_filterpy.py:ConstantVelocity"


def _control(trial) -> wire.TrialControl:
    import time

    now = time.time_ns()
    return wire.TrialControl(session="s", event="start", trial=trial.name, rate_hz=trial.rate_hz,
                             n_samples=len(trial), start_time_ns=now + 5 * 10**9, publish_time_ns=now, arm="both",
                             initial_mtm=trial.kin[0, :38].tolist(), initial_psm=trial.kin[0, 38:].tolist())


def _live(specs, trial, run, **cfg):
    """A lane with the given estimators fed, tick by tick on a fake clock, master row k then the samples arriving at
    k (each the recording at its echo); (the decoded built-in estimates, the given ones by name, the counters)."""
    cfg = EstimatorConfig(session="s", **cfg)
    svc = LocalService()
    core = EstimatorCore(cfg, load_full(None), svc.counters, [load(s) for s in specs])
    lane = Lane(cfg, svc, core, pub=None, pub_given=None)
    core.on_control(_control(trial))
    lane.begin()
    kin = trial.kin
    builtin, given = [], {}
    for k in range(len(kin)):
        core.on_sample(0, wire.MtmSample(session="s", seq=k, sample_time_ns=0, publish_time_ns=wire.MIN_WALL_NS,
                                         mtm=kin[k, :38].tolist()))
        if k:
            for j, c, t in zip(run.z_seq, run.z_echo, run.z_tick, strict=True):
                if t == k:
                    core.on_sample(1, wire.PsmSample(session="s", seq=int(j), command_seq=int(c), sample_time_ns=0,
                                                     publish_time_ns=wire.MIN_WALL_NS, psm=kin[c, 38:].tolist()))
        box: list = []
        lane.pub_given = lane.pub = _Box(box)
        nxt = lane.tick(lane.t0 + k * lane.period_ns, box)
        for _pub, payload in box:
            doc = msgpack.unpackb(payload)
            if "estimator" in doc:
                given.setdefault(doc["estimator"], []).append(wire.decode(wire.GivenEstimate, payload))
            else:
                builtin.append(wire.decode(wire.Estimate, payload))
        if nxt is None:
            break
    return builtin, given, svc.counters


class _Box:
    def __init__(self, box):
        self.box = box

    def put(self, payload):  # not called: the lane appends to the outbox
        raise AssertionError("put outside the outbox")


@pytest.fixture(scope="module")
def trial_run():
    trial = select_trial(duration_s=6)
    run = simulate(len(trial), int(round(1e9 / trial.rate_hz)), Condition(delay_ms=70, jitter_ms=30, loss=0.2),
                   (3, 4), profile="two-way")
    return trial, run


def test_live_given_estimates_equal_the_offline_per_tick_path(trial_run):
    """The filterpy example run by the live core publishes, at every tick, the estimate (position and variance of
    both instruments) that the offline per-tick path gives on the same arrivals, to 1e-9; and the built-in
    estimates are all published beside it."""
    trial, run = trial_run
    builtin, given, counters = _live([EXAMPLE], trial, run, estimator_budget_ms=10_000)  # (a loaded machine)
    spec = load(EXAMPLE)
    model = load_full(None)
    off = run_per_tick(spec.spec, spec.make(), offline_run(trial, run, model, model.sides, 24), ())
    got = given["cv"]
    assert [g.step for g in got] == list(range(len(trial))) == [b.step for b in builtin]
    for g in got:
        assert g.flags == 0 and g.estimator == "cv"
        for side in ("right", "left"):
            e = g.instruments[side]
            np.testing.assert_allclose(e.pos, off[side]["now"][g.step], atol=1e-9, rtol=0)
            np.testing.assert_allclose(e.var, off[side]["var"][g.step], atol=1e-9, rtol=0)
            assert e.commanded_pos is None and e.quat is None
    assert counters.snapshot().get(f"given_failed_{spec.name}", 0) == 0


BAD = str(ROOT / "tests" / "bad_estimator.py")  # its classes misbehave on ticks 10–19 (Slow: every tick)


@pytest.mark.parametrize("cls", ["Bad", "BadShape", "BadNan"])
def test_a_failing_given_estimator_is_counted_and_its_ticks_published_stale(trial_run, cls):
    """An estimator raising (or answering a wrong shape, or NaN) on ticks 10–19: those 10 ticks counted failed and
    published STALE | FAILED with the newest sample received and its last variance; every tick of it and of the
    built-in estimator published, the others as it answered."""
    trial, run = trial_run
    builtin, given, counters = _live([f"{BAD}:{cls}"], trial, run, estimator_budget_ms=10_000)
    got = given["bad"]
    assert len(got) == len(builtin) == len(trial)
    assert counters["given_failed_bad"] == 10
    for g in got:
        e = g.instruments["right"]
        if 10 <= g.step < 20:
            assert g.flags == wire.STALE | wire.FAILED
            newest = max([i for i in range(run.z_seq.size) if 1 <= run.z_tick[i] <= g.step],
                         key=lambda i: run.z_seq[i])
            assert e.pos == trial.kin[run.z_echo[newest], 57:60].tolist()
            assert e.var == [1e-6] * 3
        else:
            assert g.flags == 0 and e.pos == [0.1, 0.2, 0.3]


def test_a_given_estimator_over_its_budget_is_flagged_and_counted(trial_run):
    """An estimator that spends 2 ms of CPU per tick against a 1-ms budget: every tick published as it answered,
    flagged OVER_BUDGET, counted, with its compute (≥ 2 ms) in the message."""
    trial, run = trial_run
    _b, given, counters = _live([f"{BAD}:Slow"], trial, run, estimator_budget_ms=1.0)
    got = given["bad"]
    assert len(got) == len(trial) and all(g.flags == wire.OVER_BUDGET for g in got)
    assert all(g.compute_ns >= 2_000_000 for g in got)
    assert counters["given_over_budget_bad"] == len(trial)


def test_the_record_replays_offline_to_the_published_estimates(tmp_path, trial_run):
    """With record_given, the JSON lines hold what the estimator was fed per tick; the offline driver given exactly
    that reproduces every published estimate."""
    trial, run = trial_run
    _b, given, _c = _live([EXAMPLE], trial, run, record_given=str(tmp_path / "rec"))
    (path,) = (tmp_path / "rec").glob("*-cv.jsonl")
    head, *ticks = [json.loads(line) for line in path.read_text().splitlines()]
    from tikf_services.patient_estimator.given import replay_record

    series = replay_record(head, ticks, load(EXAMPLE), load_full(None))
    for g in given["cv"]:
        for side in ("right", "left"):
            np.testing.assert_allclose(g.instruments[side].pos, series[side]["now"][g.step], atol=1e-9, rtol=0)
