"""The monitor's scoring of given estimators (estimate/given): against the same truth as the built-in, their counts
and alarm in the live snapshot (the dashboard's) and the report."""

from __future__ import annotations

import numpy as np
import pytest

from tikf_services import wire
from tikf_services.monitor.core import MonitorCore
from tikf_services.monitor.report import _markdown

S, MS = "s", 1_000_000
T0 = 1_800_000_000 * 10**9


def _row(pos) -> list[float]:
    vals = [9.0, 9.0, 9.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1] * 2
    vals[19:22] = pos
    return vals


def _truth(k) -> list[float]:
    return [0.01 * k, 0.002 * k, -0.001 * k]


def _core(n=50, flags=lambda k: 0, offset=(0.003, 0.004, 0.0)) -> MonitorCore:
    core = MonitorCore()
    core.on_control(wire.TrialControl(session=S, event="start", trial="t1", rate_hz=100.0, n_samples=n,
                                      start_time_ns=T0, publish_time_ns=T0, arm="right"), T0)
    for k in range(n):
        pub = T0 + k * 10 * MS
        vals = _row(_truth(k))
        core.on_truth(wire.Truth(session=S, seq=k, command_seq=k, sample_time_ns=k * 10 * MS, publish_time_ns=pub,
                                 psm=vals, psm_commanded=vals), pub)
        ie = wire.GivenInstrumentEstimate(pos=list(np.add(_truth(k), offset)), var=[1e-4] * 3)
        core.on_given(wire.GivenEstimate(session=S, seq=k, step=k, sample_time_ns=k * 10 * MS, publish_time_ns=pub,
                                         estimator="mine", instruments={"right": ie}, flags=flags(k),
                                         compute_ns=1000 * (k + 1), trial="t1"), pub)
    return core


def test_a_given_estimate_is_scored_against_the_truth():
    """A constant (3, 4, 0) mm offset gives the given estimator RMSE = max = 5 mm on every tick, its band (σ 10 mm)
    holding every axis, its compute's percentiles in µs; no alarm."""
    r = _core().report()["given"]["mine"]
    p = r["instruments"]["right"]["position"]["now"]
    assert r["ticks"] == r["scored"] == p["n"] == 50 and not r["alarm"]
    assert p["rmse_mm"] == pytest.approx(5.0) and p["max_mm"] == pytest.approx(5.0) and p["coverage_2sigma"] == 1.0
    assert "commanded" not in r["instruments"]["right"]["position"] and r["compute_us"]["max"] == pytest.approx(50.0)


def test_failed_ticks_raise_the_alarm_in_the_snapshot_and_the_report():
    """Ticks flagged FAILED are counted; the live snapshot (the dashboard's) and report.md say ALARM; a repeated
    tick is refused as a duplicate, the first one kept."""
    core = _core(flags=lambda k: wire.STALE | wire.FAILED if 10 <= k < 13 else 0)
    snap = core.snapshot(T0 + 10**9)["given"]["mine"]
    assert snap == {"ticks": 50, "failed": 3, "no_estimate": 0, "over_budget": 0, "stale": 3, "alarm": True}
    core.on_given(wire.GivenEstimate(session=S, seq=5, step=5, sample_time_ns=50 * MS, publish_time_ns=T0 + 50 * MS,
                                     estimator="mine", instruments={"right": wire.GivenInstrumentEstimate(
                                         pos=[1.0, 1.0, 1.0])}, trial="t1"), T0 + 50 * MS)
    rep = core.report()
    assert rep["given"]["mine"]["ticks"] == 50 and rep["samples"]["rejected"].get("estimate/given:duplicate") == 1
    assert "### mine: **ALARM** — 50 ticks (50 scored), failed 3" in _markdown(rep)


def test_metrics_carry_each_given_estimators_counts_and_alarm():
    """/metrics has, per given estimator (label ``estimator``), its estimates, failed, no-estimate, over-budget and
    STALE counters and its alarm, with the snapshot's values; promtool accepts the page where it is installed."""
    import threading

    from procs import PROMTOOL, check_metrics
    from prometheus_client import CollectorRegistry, generate_latest
    from prometheus_client.parser import text_string_to_metric_families

    from tikf_services.monitor.metrics import Collector

    registry = CollectorRegistry()
    registry.register(Collector(_core(flags=lambda k: wire.STALE | wire.FAILED if k < 4 else 0), threading.Lock(), S))
    text = generate_latest(registry).decode()
    got = {(s.name, s.labels.get("estimator")): s.value for f in text_string_to_metric_families(text)
           for s in f.samples if s.name.startswith("tikf_given_")}
    assert got == {("tikf_given_estimates_total", "mine"): 50.0, ("tikf_given_failed_ticks_total", "mine"): 4.0,
                   ("tikf_given_no_estimate_ticks_total", "mine"): 0.0,
                   ("tikf_given_over_budget_ticks_total", "mine"): 0.0,
                   ("tikf_given_stale_estimates_total", "mine"): 4.0, ("tikf_given_alarm", "mine"): 1.0}
    if PROMTOOL is not None:
        check_metrics(text)
