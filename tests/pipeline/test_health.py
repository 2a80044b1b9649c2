"""Health, not just liveliness: a service frozen with SIGSTOP keeps its liveliness token for seconds; the monitor
tells it from its heartbeat."""

from __future__ import annotations

import json
import os
import re
import signal
import time
import urllib.request

from procs import Pipeline, get_json, until

from tikf_services.launch import free_port

SESSION = "h"
BOUND_S = 2.0  # the monitor's --stuck-after-s
TRIAL_S = 20


def test_a_frozen_estimator_is_stuck_within_the_bound_and_recovers(tmp_path):
    """SIGSTOP of the patient-estimator mid-trial: within stuck_after_s the monitor shows it stuck (/api/live, the
    dashboard's source, and /metrics) while its liveliness token is still there; after SIGCONT it is no longer
    stuck; the report gives it one closed stuck interval and no liveliness gap, and no other service was stuck."""
    p = Pipeline(tmp_path, SESSION)
    url = f"http://127.0.0.1:{free_port()}/"
    try:
        p.start("router", "router")
        p.start("network-shaper", "network-shaper")
        p.start("patient-robot", "patient-robot", "--duration-s", str(TRIAL_S))
        est = p.start("patient-estimator", "patient-estimator")
        p.start("monitor", "monitor", "--no-display", "--report-dir", str(tmp_path), "--exit-after-trials", "1",
                "--stuck-after-s", str(BOUND_S), "--http", url[7:-1], rt=False)
        p.open()
        p.wait_stats(("network-shaper", "patient-robot", "patient-estimator", "monitor"))
        p.start("surgeon-console", "surgeon-console", "--duration-s", str(TRIAL_S), "--lead-s", "1")
        live = lambda: get_json(url + "api/live")  # noqa: E731
        until(lambda: (live()["snapshot"]["k"] or 0) > 120, 30, "the trial did not start")
        assert not any(live()["stuck"].values()), live()["stuck"]

        os.kill(est.pid, signal.SIGSTOP)
        t_stop = time.monotonic()
        t_stuck = until(lambda: live()["stuck"].get("patient-estimator"), BOUND_S + 5, "never marked stuck")
        snap = live()
        assert t_stuck - t_stop <= BOUND_S + 0.5, t_stuck - t_stop
        assert snap["alive"]["patient-estimator"], "the token should outlive the bound (a ~10 s lease)"
        metrics = urllib.request.urlopen(url + "metrics", timeout=5).read().decode()
        assert re.search(r'^tikf_service_stuck\{service="patient-estimator",session="h"\} 1\.0$', metrics, re.M)
        assert re.search(r'^tikf_service_alive\{service="patient-estimator",session="h"\} 1\.0$', metrics, re.M)
        assert re.search(r'^tikf_service_stuck\{service="network-shaper",session="h"\} 0\.0$', metrics, re.M)
        time.sleep(max(0.0, t_stop + 5 - time.monotonic()))

        os.kill(est.pid, signal.SIGCONT)
        t_cont = time.monotonic()
        t_back = until(lambda: not live()["stuck"].get("patient-estimator"), 5, "still stuck after SIGCONT")
        assert t_back - t_cont <= 2.5  # its next stats, a period later at most
        assert p.wait("monitor", TRIAL_S + 30) == 0, p.logs("monitor")
        report = json.loads((tmp_path / "report.json").read_text())
    finally:
        p.close()
    lv = report["liveliness"]
    est_lv = lv["patient-estimator"]
    assert est_lv["n_stuck"] == 1 and not est_lv["stuck"] and est_lv["n_gaps"] == 0, est_lv
    (iv,) = est_lv["stuck_intervals"]
    assert iv["to_ns"] is not None and iv["detected_ns"] - iv["since_ns"] >= BOUND_S * 1e9
    assert iv["to_ns"] - iv["since_ns"] >= 4.5e9  # the freeze lasted 5 s
    assert {s: v["n_stuck"] for s, v in lv.items() if s != "patient-estimator"} == {
        s: 0 for s in lv if s != "patient-estimator"}


def test_tikf_health_and_the_console_waiting_for_readiness(tmp_path):
    """`tikf health` answers 0 for a service holding its liveliness token and 1 naming the one that does not; a
    console with --wait-for announces nothing while the service it waits for is absent (beating meanwhile, so it is
    not stuck), announces once that service is ready, and gives up with a one-line error naming a service that never
    comes."""
    import subprocess

    from tikf_services import wire
    from tikf_services.launch import TIKF

    p = Pipeline(tmp_path, SESSION)
    health = [*TIKF, "health", "--session", SESSION, "--connect", p.ep]
    try:
        p.start("router", "router")
        ok = subprocess.run([*health, "router"], capture_output=True, text=True, timeout=30)
        assert ok.returncode == 0 and "router ready" in ok.stdout, ok
        no = subprocess.run([*health, "router", "monitor", "--timeout-s", "0.5"], capture_output=True, text=True,
                            timeout=30)
        assert no.returncode == 1 and no.stderr.strip().endswith(f"monitor (no liveliness token in session {SESSION})")
        p.open()
        starts = []
        p.subscribe(wire.CONTROL, lambda s: starts.append(time.monotonic()))
        p.start("surgeon-console", "surgeon-console", "--wait-for", "monitor", "--lead-s", "0.2", "--duration-s", "2",
                rt=False)
        p.wait_stats(["surgeon-console"])
        beat0 = p.stats["surgeon-console"].heartbeat
        until(lambda: p.stats["surgeon-console"].heartbeat >= beat0 + 20, 10, "the waiting console does not beat")
        assert starts == []  # two seconds of waiting, and no announcement
        t_mon = time.monotonic()
        p.start("monitor", "monitor", "--no-display", "--report-dir", str(tmp_path), rt=False)
        until(lambda: starts, 30, "no announcement once the monitor was ready")
        assert starts[0] > t_mon
        assert subprocess.run([*health, "monitor"], capture_output=True, timeout=30).returncode == 0
        assert "surgeon-console: monitor ready after" in (tmp_path / "surgeon-console.log").read_text()
        gone = subprocess.run([*TIKF, "surgeon-console", *p.common, "--wait-for", "patient-robot", "--wait-timeout-s",
                               "1"], capture_output=True, text=True, timeout=60)
        assert gone.returncode == 2, gone
        assert gone.stderr.strip().splitlines()[-1] == (
            f"tikf surgeon-console: error: services not ready after 1 s: patient-robot (no liveliness token in "
            f"session {SESSION})")
    finally:
        p.close()
