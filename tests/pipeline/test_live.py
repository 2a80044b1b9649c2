"""The live pipeline as users run it: a real Zenoh router and the services as real processes on loopback."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time

import msgpack
import pytest
from procs import PROMTOOL, Pipeline, check_metrics, until
from support import jigsaws_task

from tikf_services import wire
from tikf_services.launch import TIKF, free_port


def _ps_args() -> list[str]:
    return subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout.splitlines()


def _agreement(doc: dict) -> str:
    """The demo's comparisons in one line, for an assertion's message."""
    return "; ".join(f"{side} {comp} {a.get('difference_pp', a.get('relative_difference'))}"
                     for side, comps in doc["agreement"]["instruments"].items() for comp, a in comps.items())


def _check_demo(doc: dict, out) -> None:
    """What every demo run must show: live agrees with offline for every instrument the model has (position fit
    within 0.5 points, orientation and jaw RMSE within the demo's relative limit), every PSM sample and every command
    is accounted for (published = delivered + injected losses + rejected), every tick gives an estimate or is
    counted as skipped, and no child process is left behind."""
    ag = doc["agreement"]
    assert ag["ok"] and abs(ag["difference_pp"]) <= 0.5, _agreement(doc)
    assert set(ag["instruments"]) == set(doc["offline"]["instruments"]) and all(
        a["ok"] for comps in ag["instruments"].values() for a in comps.values())
    live = doc["live"]
    counters = {s: v["counters"] for s, v in live["services"].items()}
    acct = live["accounting"]
    # every robot tick published, or skipped after a stall of over a period (counted; see below)
    robot_skipped = counters["patient-robot"].get("skipped", 0)
    assert acct["published"] + robot_skipped == doc["samples"] and robot_skipped <= 0.02 * doc["samples"]
    assert acct["published"] == acct["delivered"] + acct["dropped_by_shaper"] + acct["rejected"]
    assert acct["dropped_by_shaper"] > 0 and acct["unaccounted"] == 0
    fw = acct["forward"]
    console_skipped = counters["surgeon-console"].get("skipped", 0)
    assert fw["published"] + console_skipped == doc["samples"] and fw["unaccounted"] == 0
    # one estimate per tick, except ticks the estimator skipped after a stall of over a period (counted; a shared
    # 2-core machine can stall every process for tens of ms)
    skipped = counters["patient-estimator"].get("skipped", 0)
    assert live["samples"]["estimates"] + skipped == doc["samples"] and skipped <= 0.02 * doc["samples"]
    assert doc["children_left"] == [] and set(doc["children_exit_codes"].values()) <= {0}
    assert (out / "report.md").is_file()
    assert not [a for a in _ps_args() if str(out) in a]


# for the demo tests whose matter is not orientation and jaw against offline (that is the 60-s default demo's and
# the WAN demo's): a few commands executed a tick late on a loaded machine move an RMSE near zero (the paper profile's
# 0.005°) or a short trial's jaw by more than 5 %
POSITION_ONLY = ("--agree-rel", "10", "--agree-deg", "10")


def _demo(out, *args) -> dict:
    # as root, the real-time loops run under SCHED_FIFO (as a deployment would): on a shared 2-core machine the
    # rest of the load then cannot make measurements miss their ticks, which the offline run cannot model
    rt = ["--rt-priority", "10"] if os.geteuid() == 0 else []
    p = subprocess.run([*TIKF, "demo", "--json", "--out", str(out), *rt, *args], capture_output=True, text=True,
                       timeout=240)
    assert p.stdout, p.stderr[-3000:]
    doc = json.loads(p.stdout)
    assert p.returncode == (0 if doc["agreement"]["ok"] and not doc["children_left"] else 1), p.stderr[-3000:]
    return doc


def _figures(doc: dict, side: str, comp: str, key: str) -> dict:
    """An instrument's live figure ``key`` of a component by estimate."""
    return {e: v.get(key) for e, v in doc["live"]["instruments"][side][comp].items()}


def test_demo_end_to_end(tmp_path):
    """`tikf demo --json --profile paper` with no security flag (a perfect forward link) runs router + five
    services as processes over mutual TLS with the ACL, certificates made in <out>/certs, and passes every check of
    :func:`_check_demo` for both instruments; tikf beats zoh and the dead reckoner is beside it."""
    out = tmp_path / "demo"
    doc = _demo(out, "--profile", "paper", "--duration-s", "12", *POSITION_ONLY)
    _check_demo(doc, out)
    assert doc["secure"] is True and doc["endpoint"].startswith("tls/127.0.0.1:") and doc["warnings"] == []
    assert doc["certs"] == str(out / "certs") and (out / "certs" / "ca.pem").is_file()
    router = json.loads((out / "router.config.json").read_text())
    assert router["listen"] == [doc["endpoint"]] and router["zenoh_config"] == str(out / "certs" / "router.json5")
    for name in ("network-shaper", "patient-robot", "patient-estimator", "monitor", "surgeon-console"):
        child = json.loads((out / f"{name}.config.json").read_text())
        assert child["zenoh_config"] == str(out / "certs" / f"{name}.json5"), name
    live = doc["live"]
    assert doc["profile"] == "paper" and live["accuracy"]["fit_percent"] > 99.0
    assert doc["offline"]["fit_percent"]["tikf"] > doc["offline"]["fit_percent"]["zoh"]
    assert live["loop"]["ticks_behind"]["p50"] == 0  # the robot executes each command at its own tick
    assert live["accounting"]["forward"]["dropped_by_shaper"] == 0
    assert set(live["instruments"]) == {"right", "left"}


def test_demo_by_default_runs_the_two_way_loop_and_agrees_for_every_instrument(tmp_path):
    """`tikf demo` with no flags (the synthetic trial, 60 s, both links impaired) estimates both instruments, and per
    instrument live agrees with the run replayed offline (both links as realized): position fit within 0.5 points,
    orientation and jaw RMSE within 5 %; beside the offline draws the position fit still within 0.5 points; tikf's
    orientation and jaw now beat zoh's, live as offline."""
    out = tmp_path / "demo"
    doc = _demo(out)
    _check_demo(doc, out)
    assert doc["profile"] == "two-way" and doc["arm"] == "both" and doc["agreement"]["limit_relative"] == 0.05
    assert doc["offline"]["links"].startswith("realized") and doc["offline_drawn"]["links"] == "drawn"
    # the replay is the live run tick for tick (the same code on the same arrivals), within the limits
    for comps in doc["agreement"]["instruments"].values():
        assert abs(comps["position"]["difference_pp"]) <= 0.5, _agreement(doc)
        assert all(abs(comps[c]["relative_difference"]) <= 0.05 for c in ("orientation", "jaw")), _agreement(doc)
    for side, comps in doc["agreement_drawn"]["instruments"].items():
        assert abs(comps["position"]["difference_pp"]) <= 0.5, (side, comps)
    assert doc["live"]["accounting"]["forward"]["dropped_by_shaper"] > 0
    for side in ("right", "left"):
        comps = doc["agreement"]["instruments"][side]
        assert set(comps) == {"position", "orientation", "jaw"}, comps
        for comp in ("orientation", "jaw"):
            assert abs(comps[comp]["relative_difference"]) <= 0.05, _agreement(doc)
            rmse = _figures(doc, side, comp, "rmse_deg")
            off = doc["offline"]["instruments"][side][comp]
            assert rmse["now"] < rmse["zoh"] and off["tikf"]["rmse_deg"] < off["zoh"]["rmse_deg"], (side, comp)


def test_demo_two_way(tmp_path):
    """`tikf demo --profile two-way` impairs both links (a WAN condition, independent seeds): the robot runs
    behind the commands, every check of :func:`_check_demo` holds for both instruments (position, orientation, jaw
    live against offline), and live tikf's position now is at most half zoh's RMSE and 0.8 × the dead reckoner's,
    its orientation and jaw now at most 0.8 × zoh's and below dr's, their ±2σ bands holding 85–100 %."""
    out = tmp_path / "demo"
    doc = _demo(out, "--profile", "two-way", "--duration-s", "20", "--delay-ms", "100", "--jitter-ms", "30",
                "--loss", "0.15")
    _check_demo(doc, out)
    acc = doc["live"]["accuracy"]
    assert doc["live"]["loop"]["ticks_behind"]["mean"] > 2
    assert doc["live"]["accounting"]["forward"]["dropped_by_shaper"] > 0
    assert acc["rmse_mm"] <= 0.5 * acc["zoh"]["rmse_mm"] and acc["rmse_mm"] <= 0.8 * acc["dr"]["rmse_mm"], acc
    assert 0.90 <= acc["coverage_2sigma"] <= 0.99
    for side in ("right", "left"):  # orientation and jaw: now well below what a display without tikf shows
        for comp in ("orientation", "jaw"):
            rmse = _figures(doc, side, comp, "rmse_deg")
            assert rmse["now"] <= 0.8 * rmse["zoh"] and rmse["now"] <= rmse["dr"], (side, comp, rmse)
            assert 0.85 <= doc["live"]["instruments"][side][comp]["now"]["coverage_2sigma"] <= 1.0


def test_demo_with_a_sysid_model_on_a_real_trial(tmp_path):
    """`tikf demo --data DIR --trial NAME --model FILE --profile two-way`, the model made by `tikf sysid` on the other
    users (both instruments, position, orientation and jaw), runs (no collision of the `model` setting) and agrees
    with its offline evaluation for every instrument."""
    data = jigsaws_task("Suturing").parent
    model = tmp_path / "m.json"
    p = subprocess.run([*TIKF, "sysid", "--data", str(data), "--task", "Suturing", "--test-users", "F",
                        "--families", "arx,ss", "--out", str(model)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    out = tmp_path / "demo"
    doc = _demo(out, "--data", str(data), "--trial", "Suturing_F001", "--model", str(model), "--profile", "two-way",
                "--duration-s", "15", *POSITION_ONLY)
    _check_demo(doc, out)
    est = json.loads((out / "patient-estimator.config.json").read_text())
    assert est["model"] == str(model)
    assert doc["trial"] == "Suturing_F001" and doc["offline"]["fit_percent"]["tikf"] > 90


SERVICES = ("network-shaper", "patient-robot", "patient-estimator", "monitor", "surgeon-console")


@pytest.fixture()
def pipeline(tmp_path):
    """A router and the services (session h) on a free loopback port, the monitor serving HTTP at ``p.http``,
    and the test's client session; stopped afterwards."""
    p = Pipeline(tmp_path, "h")
    p.http = f"127.0.0.1:{free_port()}"
    try:
        p.start("router", "router", rt=False)
        p.start("network-shaper", "network-shaper", rt=False)
        p.start("patient-robot", "patient-robot", "--duration-s", "4", rt=False)
        p.start("patient-estimator", "patient-estimator", rt=False)
        p.start("monitor", "monitor", "--no-display", "--report-dir", str(tmp_path / "report"), "--http", p.http,
                rt=False)
        p.start("surgeon-console", "surgeon-console", "--duration-s", "4", "--lead-s", "0.5", rt=False)
        p.open()
        p.wait_alive(SERVICES)
        yield p
    finally:
        p.close()


def test_sigterm_stops_each_service_within_a_second(pipeline):
    """SIGTERM makes every service (and the router) exit 0 within 1 s, its session closed."""
    labels = [*SERVICES, "router"]
    assert set(labels) == set(pipeline.procs)
    for label in labels:
        proc = pipeline.procs[label]
        t = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(5)
        assert code == 0, pipeline.logs(label)
        assert time.monotonic() - t < 1.0


def test_hostile_payloads_are_counted_not_fatal(pipeline):
    """Garbage and crafted payloads on every subscribed key are counted as rejected by every service that
    receives them, and no service crashes."""
    s = pipeline.s
    now = time.time_ns()
    good = wire.PsmSample(session="h", seq=1, command_seq=1, sample_time_ns=0, publish_time_ns=now,
                          psm=[0.0] * 38).model_dump()
    payloads = [b"", b"\xc1", os.urandom(64), msgpack.packb([1, 2]), msgpack.packb({**good, "v": 9}),
                msgpack.packb({**good, "psm": [float("nan")] * 38}), msgpack.packb({**good, "publish_time_ns": 1}),
                msgpack.packb({**good, "extra": True}), msgpack.packb({**good, "session": "other"})]
    keys = [wire.PSM_RAW, wire.MTM_RAW, wire.PSM_NET, wire.MTM_NET, wire.TRUTH, wire.CONTROL, wire.SHAPER_SET,
            wire.ESTIMATE, f"{wire.STATS}/x"]
    pubs = {k: s.declare_publisher(wire.key("h", k)) for k in keys}
    rounds = 20
    for _ in range(rounds):
        for k in keys:
            for pl in payloads:
                pubs[k].put(pl)
        time.sleep(0.01)

    def rejected(svc):
        return sum(v for c, v in pipeline.counters(svc).items() if c.startswith("rejected_"))
    n = rounds * len(payloads)
    # psm/raw, mtm/raw, control, shaper/set; mtm/net, control; mtm/raw, psm/net, control; truth, psm/net,
    # mtm/net, control, estimate, stats
    want = {"network-shaper": 4 * n, "patient-robot": 2 * n, "patient-estimator": 3 * n, "monitor": 6 * n}
    until(lambda: all(rejected(svc) >= w for svc, w in want.items()), 10,
          f"not all counted as rejected: {({svc: rejected(svc) for svc in want})}, want at least {want}")
    pipeline.check()  # and no service crashed


def test_condition_changes_at_run_time_and_sessions_are_isolated(pipeline):
    """A ShaperSet message changes the shaper's condition without a restart, and a second session on the
    same router sees nothing of the first."""
    p = pipeline
    p.start("other", "patient-estimator", session="other", rt=False)
    got = {"h": 0, "other": 0}
    p.subs += [p.s.declare_subscriber("tikf/h/estimate", lambda _: got.__setitem__("h", got["h"] + 1)),
               p.s.declare_subscriber("tikf/other/estimate", lambda _: got.__setitem__("other", got["other"] + 1))]
    p.wait_alive(["patient-estimator"], sessions=["other"])
    msg = wire.ShaperSet(session="h", path="backward", condition={"delay_ms": 42.0, "loss": 0.05},
                         publish_time_ns=time.time_ns())
    p.s.put("tikf/h/shaper/set", wire.encode(msg))

    def gauges() -> dict:
        with p.lock:
            m = p.stats.get("network-shaper")
            return dict(m.gauges) if m is not None else {}
    until(lambda: gauges().get("backward_delay_ms") == 42.0, 10, f"the condition did not change: {gauges()}")
    g = gauges()
    assert g["backward_delay_ms"] == 42.0 and g["backward_loss"] == 0.05 and g["forward_delay_ms"] == 0.0
    assert p.counters("network-shaper").get("condition_changes") == 1
    time.sleep(1.0)  # a second more of session h's estimates: none reaches session other
    assert got["other"] == 0


def test_demo_stay_keeps_the_dashboard_and_metrics_after_the_report_until_ctrl_c(tmp_path):
    """`tikf demo --stay --http` prints its summary once the report is written, keeps serving /metrics with the
    trial's figures, and on Ctrl-C stops every child and exits 0 (live and offline agreeing)."""
    import urllib.request

    out, port = tmp_path / "demo", free_port()
    # (--agree-pp 5: live against offline is the other demo tests' matter; a 4-s trial varies more)
    p = subprocess.Popen([*TIKF, "demo", "--insecure", "--stay", "--duration-s", "4", "--http", f"127.0.0.1:{port}",
                          "--agree-pp", "5", "--agree-rel", "1", "--out", str(out)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:  # the line that says the trial is over and the services stay
            line = p.stderr.readline()
            assert line or p.poll() is None, "the demo ended before staying"
            if "until Ctrl-C" in line:
                break
        assert (out / "report.json").is_file()
        time.sleep(1.5)  # past the monitor's grace: it would have exited by now without --stay
        metrics = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
        assert re.search(r"^tikf_fit_ratio\{.*\} 0\.9\d+", metrics, re.M), metrics[:2000]
        p.send_signal(signal.SIGINT)
        stdout, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0 and "Traceback" not in err, err
    assert "right instrument:" in stdout and "left instrument:" in stdout and "orientation:" in stdout
    assert "agreement with the run replayed offline (" in stdout
    doc = json.loads((out / "demo.json").read_text())
    assert doc["agreement"]["ok"] and not doc["children_left"]
    pids = json.loads((out / "children.json").read_text())
    for pid in pids.values():
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


def test_demo_ctrl_c_stops_every_child(tmp_path):
    """Ctrl-C (SIGINT) on `tikf demo` stops every child process and exits without a traceback."""
    out = tmp_path / "demo"
    p = subprocess.Popen([*TIKF, "demo", "--duration", "30", "--out", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # mid-trial: the console has announced it (its log says so)
    until(lambda: (out / "surgeon-console.log").exists() and "commands at" in (out / "surgeon-console.log").read_text(),
          60, "the console never announced its trial")
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=30)
    assert p.returncode == 130 and "Traceback" not in err
    pids = json.loads((out / "children.json").read_text())
    assert set(pids) == {"router", "network-shaper", "patient-robot", "patient-estimator", "monitor",
                         "surgeon-console"}
    for pid in pids.values():
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


def test_monitor_serves_dashboard_and_metrics(pipeline):
    """The monitor process serves its page, /metrics (Prometheus text that promtool accepts, where installed, with
    every service's process figures) and /api/report while a trial runs."""
    import urllib.request

    base = f"http://{pipeline.http}"
    deadline = time.monotonic() + 20
    metrics = ""
    # a value line
    sample = re.compile(r'^tikf_fit_ratio\{estimate="now",instrument="\w+",session="h",trial="\S+"\} \S+$', re.M)
    while time.monotonic() < deadline and not sample.search(metrics):
        metrics = urllib.request.urlopen(base + "/metrics", timeout=5).read().decode()
        time.sleep(0.5)
    assert sample.search(metrics) and 'tikf_service_alive{service="patient-estimator",session="h"} 1.0' in metrics
    assert re.search(r'^tikf_service_process_cpu_seconds_total\{service="patient-estimator",session="h"\} \S+$',
                     metrics, re.M)
    if PROMTOOL is not None:  # the official linter on the running services' /metrics (skipped where absent)
        check_metrics(metrics)
    page = urllib.request.urlopen(base + "/", timeout=5).read().decode()
    assert "<canvas" in page and "https://" not in page and "http://" not in page
    rep = json.loads(urllib.request.urlopen(base + "/api/report", timeout=5).read())
    assert rep["samples"]["estimates"] > 0


def test_demo_insecure_says_so(tmp_path):
    """`tikf demo --insecure` runs over plain TCP with no certificates, passes every check of :func:`_check_demo`,
    and says it is insecure: a warning line on stderr, its printed summary and ``"secure": false`` with the warning
    in the document."""
    out = tmp_path / "demo"
    rt = ["--rt-priority", "10"] if os.geteuid() == 0 else []
    p = subprocess.run([*TIKF, "demo", "--insecure", "--duration", "12", "--out", str(out), *rt, *POSITION_ONLY],
                       capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr[-3000:]
    warning = [line for line in p.stderr.splitlines() if line.startswith("tikf demo: WARNING: insecure run")]
    assert len(warning) == 1 and "no TLS and no access control" in warning[0]
    assert "security: INSECURE (--insecure)" in p.stdout
    doc = json.loads((out / "demo.json").read_text())
    _check_demo(doc, out)
    assert doc["secure"] is False and doc["endpoint"].startswith("tcp/") and doc["warnings"] == warning
    assert doc["certs"] is None and not (out / "certs").exists()
    assert "zenoh_config" not in json.loads((out / "monitor.config.json").read_text())


def test_demo_reuses_its_certificates_and_names_bad_ones(tmp_path):
    """A secure demo's certificates are reused from <out>/certs when valid (same CA, same files); an unusable CA
    there, or an --out that is a file, stops the demo with one line naming the input."""
    from tikf_services.tools.common import local_configs

    certs = tmp_path / "ok" / "certs"
    first = local_configs(certs, "tls/127.0.0.1:7447")
    ca, router = (certs / "ca.pem").read_bytes(), (certs / "router.pem").read_bytes()
    assert local_configs(certs, "tls/127.0.0.1:7448") == first
    assert (certs / "ca.pem").read_bytes() == ca and (certs / "router.pem").read_bytes() == router
    bad = tmp_path / "bad"
    (bad / "certs").mkdir(parents=True)
    (bad / "certs" / "ca.pem").write_text("not a certificate\n")
    (bad / "certs" / "ca-key.pem").write_text("not a key\n")
    (tmp_path / "file").write_text("")
    for args, needle in ((["--out", str(bad)], f"{bad / 'certs' / 'ca.pem'}: not a PEM certificate (remove "
                                                 f"{bad / 'certs'} to make new certificates)"),
                         (["--out", str(tmp_path / "file")], f"--out {tmp_path / 'file'}: cannot create it")):
        p = subprocess.run([*TIKF, "demo", *args], capture_output=True, text=True, timeout=120)
        assert p.returncode == 2 and needle in p.stderr and "Traceback" not in p.stderr, p.stderr
        assert len(p.stderr.strip().splitlines()) == 1, p.stderr


def test_one_estimator_serves_several_sessions(tmp_path):
    """One patient-estimator process with --sessions serves two surgeon/patient pairs at once: each session
    gets its own estimates (and liveliness token), accurate against its own ground truth."""
    import numpy as np

    from tikf.metrics import fit_percent

    p = Pipeline(tmp_path, "m1")
    truth: dict = {"m1": {}, "m2": {}}
    est: dict = {"m1": {}, "m2": {}}

    def on_truth(smp):
        m = wire.decode(wire.Truth, smp.payload.to_bytes())
        truth[m.session][m.seq] = m.psm[19:22]

    def on_est(smp):
        e = wire.decode(wire.Estimate, smp.payload.to_bytes())
        est[e.session].setdefault(e.step, e.instruments["right"].pos)

    try:
        p.start("router", "router", rt=False)
        p.start("estimator", "patient-estimator", "--sessions", "m1,m2", rt=False)
        for name, seed in (("m1", "11"), ("m2", "12")):
            p.start(f"shaper-{name}", "network-shaper", session=name, rt=False)
            p.start(f"robot-{name}", "patient-robot", "--seed", seed, "--duration-s", "6", session=name, rt=False)
        p.open()
        p.subs += [p.s.declare_subscriber("tikf/*/truth", on_truth), p.s.declare_subscriber("tikf/*/estimate", on_est)]
        p.wait_alive(("patient-estimator", "network-shaper", "patient-robot"), sessions=["m1", "m2"])
        for name, seed in (("m1", "11"), ("m2", "12")):
            p.start(f"console-{name}", "surgeon-console", "--seed", seed, "--duration-s", "6", "--lead-s", "1",
                    session=name, rt=False)
        # the consoles stay up (their final statistics); the trial is over once both sessions' last step is estimated
        until(lambda: all(179 in est[name] for name in ("m1", "m2")), 30, "both sessions' last estimate")
    finally:
        p.close()
    for name in ("m1", "m2"):
        steps = sorted(k for k in est[name] if k in truth[name])
        assert len(steps) >= 170, (name, len(steps))
        y = np.array([truth[name][k] for k in steps])
        yh = np.array([est[name][k] for k in steps])
        # (offline 99.6 % for both 6-s trials; live gave 97.4–99.6 % on this VM; mixed-up sessions are far below)
        assert fit_percent(y, yh) > 95.0, name
    assert not np.allclose(truth["m1"][10], truth["m2"][10])  # two different trials, kept apart
