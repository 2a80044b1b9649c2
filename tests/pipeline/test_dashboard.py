"""The monitor's web page in a real headless browser (Debian's chromium), /metrics and /api/report."""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import threading
import time
import urllib.parse
import urllib.request

import pytest
import yaml
from instruments import two_arm_messages
from procs import NO_PROMTOOL, PROMTOOL, check_metrics, until
from support import ROOT

from tikf_services import wire
from tikf_services.launch import free_port
from tikf_services.monitor import MonitorCore
from tikf_services.monitor.dashboard import Dashboard
from tikf_services.monitor.instruments import ANGLE_BUCKETS_RAD

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
PROMETHEUS = shutil.which("prometheus")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.fixture()
def live_dashboard():
    """A dashboard on a free loopback port over a MonitorCore fed a 30 Hz trial of both instruments by a thread."""
    core, lock = MonitorCore(), threading.RLock()
    dash = Dashboard(core, lock, "127.0.0.1", 0, session="demo").start()
    now = time.time_ns()
    with lock:
        core.on_control(wire.TrialControl(session="demo", event="start", trial="T1", rate_hz=30.0, n_samples=10**5,
                                          start_time_ns=now, publish_time_ns=now, arm="both"), now)
    stop = threading.Event()

    def feed():
        k = 0
        while not stop.is_set():
            t = time.time_ns()
            m, truth, e = two_arm_messages(k, t, age_ms=7.0 + k % 5, flags=wire.STALE if 40 <= k % 200 < 60 else 0)
            with lock:
                core.on_truth(truth, t)
                if k % 5:
                    core.on_net_psm(m.model_copy(update={"injected_delay_ns": 7_000_000}), t + 7_000_000)
                core.on_estimate(e, t + 20_000_000)
                if k % 15 == 0:  # a service's stats: counters, gauges with units, process figures
                    core.on_stats(wire.ServiceStats(
                        session="demo", service="patient-estimator", pid=1, publish_time_ns=t, heartbeat=k + 1,
                        counters={"published": k, "late": 0, "stale_ticks": k // 10},
                        gauges={"age_ms": 7.0, "compute_us": 80.0, "filter_resets": 1.0,
                                "process_cpu_seconds": 0.01 * k, "process_resident_memory_bytes": 5e7}), t)
            k += 1
            stop.wait(1 / 30)

    th = threading.Thread(target=feed, daemon=True)
    th.start()
    try:
        yield f"http://127.0.0.1:{dash.address[1]}/"
    finally:
        stop.set()
        th.join(2)
        dash.close()


def _browser(url, tmp_path, *args):
    return subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=2500",
                           *args, url], capture_output=True, text=True, timeout=90)


@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install chromium; "
                    ".ci/run installs it)")
def test_page_loads_and_plots_update_in_a_real_browser(live_dashboard, tmp_path):
    """Headless chromium loads the page with no external assets, its script polls the monitor and the
    figures advance between two loads; each position plot draws truth, estimate, zoh and commanded with a legend on a
    time axis in seconds, the x error plot its ±2σ band, and the measurement age shows; a screenshot is taken."""
    first = _browser(live_dashboard, tmp_path, "--dump-dom").stdout
    time.sleep(1.0)
    second = _browser(live_dashboard, tmp_path, "--dump-dom").stdout
    polls = [int(re.search(r'data-polls="(\d+)"', d).group(1)) for d in (first, second)]
    ks = [int(re.search(r'data-k="(\d+)"', d).group(1)) for d in (first, second)]
    assert min(polls) >= 2, "the page's script did not poll /api/live"
    assert ks[1] > ks[0], "the plotted sample did not advance"
    fit = float(re.search(r'<b id="fit">([\d.]+)</b>', second).group(1))
    assert 90 < fit < 100
    assert "http://" not in first.replace(live_dashboard, "") and "https://" not in first
    # truth, the estimate, zoh and commanded drawn on each position plot with a legend, the ±2σ band on the x error
    # plot, the measurement age, and a time axis in seconds (round ticks, increasing)
    for axis in ("px", "py", "pz"):
        canvas = re.search(rf'<canvas id="{axis}"[^>]*>', second).group(0)
        assert re.search(r'data-series="truth commanded zoh est"', canvas), canvas
        assert 'data-xlabel="trial time (s)"' in canvas
        ticks = [float(v) for v in re.search(r'data-xticks="([^"]+)"', canvas).group(1).split()]
        assert len(ticks) >= 3 and ticks == sorted(ticks) and ticks[-1] - ticks[0] >= 1.0, ticks
    assert re.search(r'<canvas id="pdev"[^>]*data-band="\d{2,}"', second)
    assert re.search(r'<canvas id="perr"[^>]*data-series="zoh_err err"', second)
    assert re.search(r'<canvas id="pdel"[^>]*data-series="age delay"', second)
    legend = re.findall(r'data-series="(\w+)"><svg', second)
    assert {"truth", "est", "band", "zoh", "commanded", "err", "zoh_err", "age", "rot_err", "rot_band", "rot_zoh_err",
            "rot_dr_err", "jaw_truth", "jaw_est", "jaw_zoh", "jaw_dr"} <= set(legend), legend
    assert 7.0 <= float(re.search(r'<b id="age">([\d.]+)</b>', second).group(1)) <= 11.0
    # the orientation error (now, zoh, dr with now's 2σ) and the jaw (truth, now ±2σ, zoh, dr) of the right
    # instrument, the leading one, chosen by default; a table row per instrument
    assert re.search(r'<canvas id="prot"[^>]*data-band="\d{2,}"[^>]*data-series="rot_dr_err rot_zoh_err rot_err"',
                     second), re.search(r'<canvas id="prot"[^>]*>', second).group(0)
    assert re.search(r'<canvas id="pjaw"[^>]*data-band="\d{2,}"[^>]*data-series="jaw_truth jaw_dr jaw_zoh jaw_est"',
                     second)
    assert re.search(r'<span id="inst"[^>]*data-names="right left"[^>]*data-shown="right"', second)
    assert re.findall(r'<tr data-instrument="(\w+)">', second) == ["right", "left"]
    shot = tmp_path / "dashboard.png"
    p = _browser(live_dashboard, tmp_path, "--window-size=1400,1000", f"--screenshot={shot}")
    assert p.returncode == 0 and shot.stat().st_size > 20_000


@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install chromium; "
                    ".ci/run installs it)")
def test_the_page_plots_the_instrument_chosen(live_dashboard, tmp_path):
    """With ``?instrument=left`` the page plots the left instrument: its button is on, and its position, orientation
    error and jaw plots are drawn with data."""
    dom = _browser(live_dashboard + "?instrument=left", tmp_path, "--dump-dom").stdout
    assert re.search(r'<span id="inst"[^>]*data-shown="left"', dom) and 'class="on">left</button>' in dom
    assert re.search(r'<canvas id="px"[^>]*data-series="truth commanded zoh est"', dom)
    assert re.search(r'<canvas id="prot"[^>]*data-series="rot_dr_err rot_zoh_err rot_err"', dom)
    assert re.search(r'<canvas id="pjaw"[^>]*data-series="jaw_truth jaw_dr jaw_zoh jaw_est"', dom)
    live = json.loads(urllib.request.urlopen(live_dashboard + "api/live?instrument=left", timeout=5).read())
    ser = live["series"]
    assert ser["instrument"] == "left" and ser["instruments"] == ["right", "left"]
    errs = [v for v in ser["rot_err"] if v is not None]
    zoh = [v for v in ser["rot_zoh_err"] if v is not None]
    jaw = [(e - t) for e, t in zip(ser["jaw"]["est"], ser["jaw"]["truth"], strict=True) if None not in (e, t)]
    assert errs and max(abs(v - 1.2) for v in errs) < 1e-3 and max(abs(v - 3.5) for v in zoh) < 1e-3
    assert jaw and max(abs(v - 0.6) for v in jaw) < 1e-3
    assert all(v == pytest.approx(2 * math.degrees(math.sqrt(9e-4)), abs=1e-3) for v in ser["rot_two_sigma"]
               if v is not None)


def test_metrics_and_report_endpoints(live_dashboard):
    """/metrics is Prometheus text with the live figures in base units per instrument (fit as a ratio, position
    errors as histograms in metres beside zoh's, orientation and jaw errors as histograms and RMSE in radians, the
    ±2σ coverage per component, a service's ``age_ms`` gauge in seconds, its counters ending ``_total``, the
    monitor's process metrics) and /api/report the monitor's report as JSON."""
    time.sleep(0.8)
    metrics = urllib.request.urlopen(live_dashboard + "metrics", timeout=5).read().decode()
    assert "# TYPE tikf_fit_ratio gauge" in metrics

    def value(name, labels, le=None):
        lab = ",".join(f'{k}="{v}"' for k, v in sorted({**labels, "session": "demo", "trial": "T1",
                                                         **({"le": le} if le else {})}.items()))
        return float(re.search(rf"^{name}\{{{re.escape(lab)}\}} (\S+)$", metrics, re.M).group(1))

    for side in ("right", "left"):
        fit, zoh = (value("tikf_fit_ratio", {"estimate": e, "instrument": side}) for e in ("now", "zoh"))
        assert 0.9 < fit < 1 and zoh < fit
        lab = {"estimate": "zoh", "instrument": side}
        n = value("tikf_position_error_metres_count", lab)
        assert n > 0 and value("tikf_position_error_metres_bucket", lab, "0.003") == n  # zoh is 2 mm off
        assert value("tikf_position_error_metres_bucket", lab, "0.0015") == 0
        for comp, off in (("orientation", {"now": 1.2, "zoh": 3.5, "dr": 2.5}), ("jaw", {"now": 0.6, "zoh": 4.2,
                                                                                         "dr": 2.4})):
            for est, deg in off.items():
                lab = {"estimate": est, "instrument": side}
                assert value(f"tikf_{comp}_rmse_radians", lab) == pytest.approx(math.radians(deg), rel=1e-6)
                assert value(f"tikf_{comp}_max_error_radians", lab) == pytest.approx(math.radians(deg), rel=1e-6)
                n = value(f"tikf_{comp}_error_radians_count", lab)
                above = next(e for e in ANGLE_BUCKETS_RAD if e > math.radians(deg))
                below = max(e for e in ANGLE_BUCKETS_RAD if e < math.radians(deg))
                assert n > 0 and value(f"tikf_{comp}_error_radians_bucket", lab, repr(above)) == n
                assert value(f"tikf_{comp}_error_radians_bucket", lab, repr(below)) == 0
            assert 0 <= value("tikf_coverage_2sigma_ratio", {"component": comp, "estimate": "now",
                                                             "instrument": side}) <= 1
    assert value("tikf_window_fit_ratio", {"instrument": "right"}) > 0.9
    assert not re.search(r"^tikf_\w*_deg", metrics, re.M)
    assert re.search(r'^tikf_stale_alarm\{session="demo",trial="T1"\} [01]\.0$', metrics, re.M)
    assert re.search(r'^tikf_service_age_seconds\{service="patient-estimator",session="demo"\} 0\.007$', metrics,
                     re.M)
    assert re.search(r'^tikf_service_compute_seconds\{service="patient-estimator",session="demo"\} 8e-05$',
                     metrics, re.M)
    assert re.search(r'^tikf_service_stale_ticks_total\{service="patient-estimator",session="demo"\} \d', metrics,
                     re.M)
    assert "# TYPE tikf_service_process_cpu_seconds_total counter" in metrics
    assert re.search(r"^process_cpu_seconds_total \S+$", metrics, re.M)
    rep = json.loads(urllib.request.urlopen(live_dashboard + "api/report", timeout=5).read())
    assert rep["trial"]["name"] == "T1" and rep["accuracy"]["aligned"] > 0
    live = json.loads(urllib.request.urlopen(live_dashboard + "api/live", timeout=5).read())
    assert len(live["series"]["truth"][0]) == len(live["series"]["step"]) > 0
    with pytest.raises(urllib.error.HTTPError):
        urllib.request.urlopen(live_dashboard + "nope", timeout=5)


@pytest.mark.skipif(PROMTOOL is None, reason=NO_PROMTOOL)
def test_metrics_pass_the_official_linter(live_dashboard):
    """``promtool check metrics`` accepts /metrics with a trial and a service's stats in it, every counter ends
    ``_total`` and no name carries ms, mm, counter or gauge."""
    time.sleep(0.8)
    check_metrics(urllib.request.urlopen(live_dashboard + "metrics", timeout=5).read().decode())


@pytest.mark.skipif(PROMETHEUS is None, reason="Debian's prometheus is not installed (apt-get install prometheus; "
                    ".ci/run installs it)")
def test_prometheus_scrapes_the_dashboard_with_the_repos_config(live_dashboard, tmp_path):
    """Prometheus itself, run with deploy/prometheus.yml (its target pointed at a live dashboard, a 1-s interval),
    scrapes /metrics: the target is up, the estimate's fit and zoh's are queryable and the median feedback delay
    from the histogram lies in the 7-ms samples' bucket."""
    cfg = yaml.safe_load((ROOT / "deploy" / "prometheus.yml").read_text())
    cfg["global"]["scrape_interval"] = "1s"
    cfg["scrape_configs"][0]["static_configs"][0]["targets"] = [live_dashboard.split("/")[2]]
    (tmp_path / "prometheus.yml").write_text(yaml.safe_dump(cfg))
    port = free_port()
    with open(tmp_path / "prometheus.log", "wb") as log:
        proc = subprocess.Popen([PROMETHEUS, f"--config.file={tmp_path / 'prometheus.yml'}",
                                 f"--storage.tsdb.path={tmp_path / 'tsdb'}", f"--web.listen-address=127.0.0.1:{port}"],
                                stdout=log, stderr=subprocess.STDOUT)

    def query(expr: str) -> list:
        url = f"http://127.0.0.1:{port}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
        try:
            return json.loads(urllib.request.urlopen(url, timeout=5).read())["data"]["result"]
        except (OSError, ValueError, KeyError):
            return []

    try:
        fit = 'tikf_fit_ratio{job="tikf-monitor",session="demo",trial="T1",instrument="right",estimate="%s"}'
        until(lambda: query(fit % "zoh"), 60, (tmp_path / "prometheus.log").read_text()[-2000:], every_s=0.5)
        assert query('up{job="tikf-monitor"}')[0]["value"][1] == "1"
        now, zoh = (float(query(fit % e)[0]["value"][1]) for e in ("now", "zoh"))
        assert 0.9 < now < 1 and zoh < now
        median = float(query("histogram_quantile(0.5, tikf_feedback_delay_seconds_bucket)")[0]["value"][1])
        assert 0.005 < median <= 0.01
    finally:
        proc.terminate()
        proc.wait(10)


def test_histograms_count_each_sample_once_as_it_comes():
    """A Hist counts values into inclusive upper bounds and skips non-finite ones; the monitor's position-error and
    feedback-delay histograms in /metrics agree with the distances and delays computed from its per-sample arrays."""
    import numpy as np
    from prometheus_client import CollectorRegistry, generate_latest

    from tikf_services.monitor.core import Hist
    from tikf_services.monitor.metrics import Collector

    h = Hist((1.0, 2.0))
    for v in (0.5, 1.0, 1.5, 3.0, float("nan")):
        h.add(v)
    assert h.cumulative() == [(1.0, 2), (2.0, 3)] and h.n == 4 and h.sum == 6.0

    core, lock = MonitorCore(), threading.RLock()
    t0 = time.time_ns()
    core.on_control(wire.TrialControl(session="demo", event="start", trial="T", rate_hz=100.0, n_samples=400,
                                      start_time_ns=t0, publish_time_ns=t0), t0)
    rng = np.random.default_rng(3)
    for k in range(300):
        t = t0 + k * 10_000_000
        psm = [0.0] * 38
        psm[19:22] = rng.normal(0, 0.01, 3).tolist()
        common = dict(session="demo", seq=k, sample_time_ns=k * 10_000_000, publish_time_ns=t)
        core.on_truth(wire.Truth(**common, command_seq=k, psm=psm, psm_commanded=psm), t)
        if k % 4:
            delay = int(rng.uniform(1e6, 60e6))
            core.on_net_psm(wire.PsmSample(**common, command_seq=k, psm=psm), t + delay)
        y = (np.array(psm[19:22]) + rng.normal(0, 0.002, 3)).tolist()
        ie = wire.InstrumentEstimate(pos=y, var=[1e-6] * 3, commanded_pos=y, commanded_var=[1e-6] * 3,
                                     zoh_pos=psm[19:22], dr_pos=y)
        core.on_estimate(wire.Estimate(**common, step=k, filter="tikf", instruments={"right": ie}, age_ms=5.0,
                                       trial="T"), t + 2_000_000)
    registry = CollectorRegistry()
    registry.register(Collector(core, lock, "demo"))
    text = generate_latest(registry).decode()

    def bucket(name, le, extra=""):
        pat = rf'^{name}_bucket\{{{extra}le="{re.escape(le)}",session="demo",trial="T"\}} (\S+)$'
        return float(re.search(pat, text, re.M).group(1))

    idx = np.flatnonzero(core.truth_has & core.est_has)
    right = core.ins["right"]
    err = np.linalg.norm(right.truth["now"][idx] - right.pos["now"][idx], axis=1)
    for le in ("0.001", "0.003", "0.005"):
        assert bucket("tikf_position_error_metres", le, 'estimate="now",instrument="right",') == int(
            (err <= float(le)).sum())
    delays = core.psm_net.delay_ms[core.psm_net.seen] / 1e3
    for le in ("0.01", "0.035"):
        assert bucket("tikf_feedback_delay_seconds", le) == int((delays <= float(le)).sum())
    assert bucket("tikf_feedback_delay_seconds", "+Inf") == delays.size == 225


def test_service_names_become_base_units():
    """A service's counter and gauge names become Prometheus name parts in base units with the divisor to them, and
    lose type words."""
    from tikf_services.monitor.metrics import metric_name

    assert metric_name("age_ms") == ("age_seconds", 1e3)
    assert metric_name("compute_us") == ("compute_seconds", 1e6)
    assert metric_name("error_mm") == ("error_metres", 1e3)
    assert metric_name("Filter-Resets") == ("filter_resets", 1.0)
    assert metric_name("msg_counter") == ("msg", 1.0)
    assert metric_name("gauge") == ("unnamed", 1.0)


def test_a_stuck_service_shows_in_metrics_the_live_api_and_the_page(tmp_path):
    """A service whose token is there but whose heartbeat stands is 1 in ``tikf_service_stuck``, stuck in
    /api/live and STUCK in the page's services table (headless chromium, when installed); a beating one is not."""
    from tikf_services.monitor.core import MonitorLimits

    core, lock = MonitorCore(limits=MonitorLimits(stuck_after_s=0.5)), threading.RLock()
    dash = Dashboard(core, lock, "127.0.0.1", 0, session="demo").start()
    try:
        t0 = time.time_ns()
        with lock:
            for svc in ("patient-estimator", "network-shaper"):
                core.on_alive(svc, True, t0)
            for i in range(8):  # the shaper beats for 0.8 s; the estimator's heartbeat stands at 7
                t = t0 + i * 100_000_000
                for svc, hb in (("network-shaper", 10 * i + 1), ("patient-estimator", 7)):
                    core.on_stats(wire.ServiceStats(session="demo", service=svc, pid=1, publish_time_ns=t,
                                                    heartbeat=hb), t)
                core.poll(t, 10**9)
        url = f"http://127.0.0.1:{dash.address[1]}/"
        metrics = urllib.request.urlopen(url + "metrics", timeout=5).read().decode()
        assert re.search(r'^tikf_service_stuck\{service="patient-estimator",session="demo"\} 1\.0$', metrics, re.M)
        assert re.search(r'^tikf_service_stuck\{service="network-shaper",session="demo"\} 0\.0$', metrics, re.M)
        assert re.search(r'^tikf_service_heartbeats_total\{service="network-shaper",session="demo"\} 71\.0$', metrics,
                         re.M)
        live = json.loads(urllib.request.urlopen(url + "api/live", timeout=5).read())
        assert live["stuck"] == {**live["stuck"], "patient-estimator": True, "network-shaper": False}
        assert live["services"]["patient-estimator"]["heartbeat"] == 7
        if CHROMIUM is not None:
            dom = _browser(url, tmp_path, "--dump-dom").stdout
            assert re.search(r'data-service="patient-estimator" data-state="STUCK"', dom), dom[-2000:]
            assert re.search(r'data-service="network-shaper" data-state="alive"', dom)
    finally:
        dash.close()
