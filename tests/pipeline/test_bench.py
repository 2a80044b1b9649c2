"""`tikf bench` and what it relies on: parallel evaluate, the filterpy baselines, the shared metrics."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from support import ROOT  # noqa: E402

from benchmarks import suite as bench
from benchmarks.oracles import filterpy_delay_aware, filterpy_paper
from tikf.evaluate import evaluate
from tikf.filters import Arrays, run_offline
from tikf.model import default_model, from_arrays
from tikf.network import Condition, LinkModel, delivery_ticks, load_conditions
from tikf_services.launch import TIKF

TOL = 1e-9


def test_bench_quick_json():
    """`tikf bench --quick --json` prints one JSON document with every section — filter step, offline Monte
    Carlo, and the three pipeline benchmarks (30 Hz latency, 1 kHz, sessions) run as real processes — positive
    ratios, filterpy agreement within 1e-9, and every 1 kHz sample accounted for (no timing is asserted)."""
    p = subprocess.run([*TIKF, "bench", "--quick", "--json"], capture_output=True,
                       text=True, timeout=1200)
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert {"step", "reproduce", "live", "khz", "sessions"} <= doc.keys() and doc["quick"]
    assert [s["n"] for s in doc["step"]] == [3, 6, 12]
    for s in doc["step"]:
        # the ratio is the median of the paired ratios: near the ratio of the median times, whatever the machine
        assert s["ratio"] == pytest.approx(s["filterpy_us"] / s["tikf_us"], rel=0.5) and s["max_abs_diff"] <= TOL
    r = doc["reproduce"]
    assert r["seeds"] == 3 and r["runs"] == r["trials"] * r["conditions"] * 3
    # every ratio is what the reported times give (the report's arithmetic, not a speed target)
    assert r["ratio"] == pytest.approx(r["filterpy"]["extrapolated_s"] / r["tikf"]["seconds"], rel=1e-9)
    assert r["subset"]["ratio"] == pytest.approx(r["subset"]["filterpy_s"] / r["subset"]["tikf_s"], rel=1e-9)
    assert r["threads"]["speedup"] == pytest.approx(r["threads"]["serial_s"] / r["threads"]["parallel_s"], rel=0.5)
    assert r["filterpy"]["measured_runs"] == r["subset"]["runs"] >= 2
    # the extrapolation is the measured per-step cost times the full run's steps
    fp = r["filterpy"]
    per_step_s = (fp["paper_us_per_step"] + fp["delay_aware_us_per_step"]) * 1e-6
    assert fp["extrapolated_s"] == pytest.approx(per_step_s * r["filter_steps_per_filter"], rel=0.05)
    assert r["threads"]["identical"]
    ag = r["agreement"]
    assert ag["paper_max_abs_diff"] <= TOL and ag["tikf_max_abs_diff"] <= TOL
    assert ag["replayed_steps_tikf"] == ag["replayed_steps_filterpy"]
    live, khz, ses = doc["live"], doc["khz"], doc["sessions"]
    lat = live["added_latency_ms"]
    assert live["estimates"] >= 0.9 * live["samples"] > 0
    assert 0 < lat["p50"] <= lat["p99"] and live["raw_tcp_one_way_ms"]["p50"] > 0
    assert khz["rate_hz"] == 1000.0 and khz["trial_ended"] and khz["estimates"] > 0.9 * khz["trial_samples"]
    # the losses beyond the injected ones are reported (a target of the benchmark, not asserted here: 1–2 of ~5,000
    # PSM samples were lost on this VM in some runs)
    lost = khz["lost_beyond_injected"]
    assert set(lost) == {"psm", "mtm", "mtm_local"} and all(v >= 0 for v in lost.values()) and set(khz["targets"]) == {
        "rate_within_0.1_percent", "ticks_within_1ms_at_least_99_percent", "compute_p99_under_100us",
        "compute_p99_at_most_80us", "no_loss_beyond_injected"}
    # every stage isolated: the machine recorded beside it, none of them refused
    assert set(doc["stages"]) == {"step", "reproduce", "live", "khz", "sessions"}
    assert all("not_measured" not in st and len(st["before"]["load_avg"]) == 3 for st in doc["stages"].values())
    assert doc["stages"]["khz"]["warm_up"]["ok"]
    assert [row["sessions"] for row in ses["rows"]] == [10, 50]
    assert all(row["estimates_per_session_s_min"] > 0 for row in ses["rows"])
    text = bench.format_report(doc)
    assert "filter step, n = 12" in text and "1 kHz, one session" in text and "sessions per patient-estimator" in text


def test_bench_outside_a_source_checkout(tmp_path):
    """`tikf bench` from an installed package (tikf and tikf_services with no benchmarks/ beside them) exits 2
    with one line saying it needs a source checkout, never a traceback; its --help still works."""
    for root in ("shared", "services"):
        shutil.copytree(ROOT / root, tmp_path / root, ignore=shutil.ignore_patterns("__pycache__"))
    code = ("import sys, tikf_services.cli as c; assert c.__file__.startswith(sys.argv[1]), c.__file__; "
            "sys.exit(c.main(sys.argv[2:]))")
    env = {**os.environ, "PYTHONPATH": f"{tmp_path / 'shared'}{os.pathsep}{tmp_path / 'services'}"}
    run = lambda *a: subprocess.run([sys.executable, "-c", code, str(tmp_path), *a], capture_output=True,  # noqa: E731
                                    text=True, timeout=120, env=env, cwd=tmp_path)
    p = run("bench", "--quick", "--no-live")
    assert p.returncode == 2, p.stderr
    assert "source checkout" in p.stderr and str(tmp_path) in p.stderr and "Traceback" not in p.stderr
    assert p.stderr.count("\n") == 1
    assert run("bench", "--help").returncode == 0


def test_live_section_outside_a_checkout(monkeypatch):
    """Without the benchmarks/ folder's scripts the pipeline sections are reported as skipped."""
    monkeypatch.setattr(bench, "source_root", lambda: None)
    assert bench.bench_live(True) == {"skipped": "run from a source checkout"}
    assert bench.bench_script("khz", True) == {"skipped": "run from a source checkout"}
    assert bench.bench_live(False) == {"skipped": "--no-live"}


@pytest.mark.parametrize("schedule, profile", [("packet", "paper"), ("paper", "two-way")])
def test_parallel_evaluate_equals_serial(schedule, profile):
    """evaluate on several threads gives the same runs, in the same order, and exactly the same summary
    and example traces as on one thread."""
    from tikf.data.synthetic import generate_dataset

    trials = generate_dataset(seed=3, users="BCD", trials_per_user=1, duration_s=20.0)
    conds = load_conditions("table1-wan")[:4]
    kw = dict(n_seeds=3, base_seed=7, schedule=schedule, profile=profile, keep_example=trials[1].name)
    serial = evaluate(default_model(), trials, conds, workers=1, **kw)
    for workers in (2, 5):
        par = evaluate(default_model(), trials, conds, workers=workers, **kw)
        assert par.summary() == serial.summary()
        assert par.runs == serial.runs
        assert [(r.trial, r.condition, r.seed) for r in par.runs] == [(r.trial, r.condition, r.seed)
                                                                       for r in serial.runs]
        assert par.examples.keys() == serial.examples.keys() and par.history == serial.history
        for name, ex in serial.examples.items():
            for f in ("truth", "tikf", "paper", "zoh", "dr", "tikf_commanded"):
                assert np.array_equal(par.examples[name][f], ex[f])


def test_evaluate_rejects_zero_workers():
    """workers must be at least one."""
    with pytest.raises(ValueError, match="workers"):
        evaluate(default_model(), [], [Condition()], workers=0)


def _case(n=5, N=150, seed=4):
    """A random stable model and a trial simulated through it with small noise."""
    rng = np.random.default_rng(seed)
    A = np.eye(n) * 0.9 + 0.05 * rng.standard_normal((n, n))
    B = 0.5 * rng.standard_normal((n, 3))
    C = rng.standard_normal((3, n))
    L = 0.1 * rng.standard_normal((n, n))
    model = from_arrays("test", 30.0, ["mtm_left.pos.delta"], ["x", "y", "z"], A, B, C, L @ L.T + 0.01 * np.eye(n),
                        np.diag(rng.uniform(0.01, 0.1, 3)))
    ar = Arrays.of(model)
    raw = np.cumsum(rng.standard_normal((N, 3)), axis=0)
    U = ar.inputs(raw)
    x = np.zeros(n)
    Z = np.zeros((N, 3))
    for k in range(N):
        x = ar.A @ x + ar.B @ U[k] if k else x
        Z[k] = ar.C @ x + 0.05 * rng.standard_normal(3)
    return ar, raw, U, Z


@pytest.mark.parametrize("history", [200, 6])
def test_filterpy_delay_aware_matches_run_tikf(history):
    """The filterpy delay-aware baseline (saved states, re-run from each late sample; too-old samples
    dropped) publishes the same estimate as run_tikf at every tick to 1e-9, under delay, reordering and loss,
    and re-runs the same number of steps; the filterpy paper baseline matches run_paper likewise."""
    ar, raw, U, Z = _case()
    lost, delay = LinkModel(Condition(delay_ms=90, jitter_ms=60, loss=0.25), 11).packets(len(Z))
    zs, zt = delivery_ticks(delay, lost, int(1e9 / 30))
    out = run_offline(ar, raw, Z, (zs, zt), history=history)
    y, replayed = filterpy_delay_aware(ar, U, Z, zs, zt, history)
    np.testing.assert_allclose(y, out["tikf"]["y"], atol=TOL, rtol=0)
    assert replayed == out["tikf"]["counters"]["replayed"] > 0
    if history < 10:
        assert out["tikf"]["counters"]["too_old"] > 0
    np.testing.assert_allclose(filterpy_paper(ar, U, Z, zs, zt), out["paper"]["y"], atol=TOL, rtol=0)


@pytest.mark.parametrize("args, needle", [
    (["--zenoh-config", "/nonexistent/z.json5"], "--zenoh-config /nonexistent/z.json5: no such file"),
    (["--zenoh-config", "BAD"], "--zenoh-config"),
    (["--model", "/nonexistent/m.json"], "--model /nonexistent/m.json: no such file"),
    (["--rt-priority", "200"], "--rt-priority 200"),
    (["--duration-s", "0"], "--duration-s"),
])
def test_live_benchmark_refuses_bad_flags(args, needle, tmp_path):
    """benchmarks/live.py refuses a missing or malformed file and out-of-range numbers with one line naming the
    flag, before it starts any process, and never with a traceback."""
    if args[:2] == ["--zenoh-config", "BAD"]:
        bad = tmp_path / "bad.json5"
        bad.write_text("{ transport: { unicast: { lowlatency: 'maybe' } } }")
        args = ["--zenoh-config", str(bad)]
    p = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "live.py"), *args], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 2
    assert needle in p.stderr and "Traceback" not in p.stderr


def test_a_stage_ends_what_outlived_the_stage_before_and_records_the_machine(monkeypatch):
    """A process of a stage that outlives it (here a grandchild in a session of its own, as the services are
    started) is found by its stage's mark and ended — after the grace period — by the next stage, which records it
    with the load average and busy CPU before it; a process of another run is left alone."""
    monkeypatch.setattr(bench, "GRACE_S", 0.5)
    first = bench.Stage("first")
    code = ("import subprocess, sys; subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'], "
            "start_new_session=True)")
    subprocess.run([sys.executable, "-c", code], env=first.env(), check=True)
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"],
                             env={**os.environ, bench.STAGE_ENV: "another-run:first"})
    try:
        left = bench.stage_processes(first.token)
        assert len(left) == 1 and other.pid not in bench.stage_processes()
        nxt = bench.Stage("next")
        assert nxt.failed is None and nxt.record["earlier_processes"]["found"] == left
        assert bench.stage_processes() == [] and other.poll() is None
        rec = nxt.done()
        assert len(rec["before"]["load_avg"]) == 3 and 0.0 <= rec["before"]["cpu_busy"] <= 1.0
        assert "not_measured" not in rec and "outlived" not in rec
    finally:
        other.kill()
        other.wait()


def test_a_stage_whose_preconditions_fail_reports_no_figure(monkeypatch):
    """When an earlier stage's processes cannot be ended, or the kernels could not be loaded first, the stage is
    not run: the document says why (``not_measured``), the table says NOT MEASURED, and the suite fails."""
    monkeypatch.setattr(bench, "end_stage", lambda token, grace_s=0: {"outlived_stage": [4242],
                                                                      "still_running": [4242], "waited_s": 0})
    monkeypatch.setattr(bench, "stage_processes", lambda token=None: [4242])
    st = bench.Stage("khz", warm={"ok": True, "seconds": 1.0})
    assert st.failed and "4242" in st.failed
    r = bench.bench_script("khz", True, stage=st)
    assert r == {"not_measured": st.failed}
    cold = bench.Stage("live", warm={"ok": False, "error": "boom"})
    assert "4242" in cold.failed or "boom" in cold.failed
    doc = {"date": "d", "machine": "m", "cores": 2, "python": "3", "numpy": "n", "numba": "n", "filterpy": "f",
           "quick": True, "step": [], "reproduce": {"not_measured": st.failed}, "live": {"skipped": "--no-live"},
           "khz": r, "sessions": {"skipped": "--no-live"},
           "stages": {"step": {**st.done(), "not_measured": st.failed}, "reproduce": st.record, "khz": st.record}}
    text = bench.format_report(doc)
    assert text.count("NOT MEASURED") >= 3 and "load" in text
    assert not bench.ok(doc)
