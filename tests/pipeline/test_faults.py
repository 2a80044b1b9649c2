"""Fault tolerance with real processes: kill -9 and restart each service and the router mid-trial."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time

import numpy as np

from tikf_services import wire
from tikf_services.launch import TIKF, free_port

SESSION = "f"


def _start(name, *args, log=None):
    return subprocess.Popen([*TIKF, name, *args], stdout=subprocess.DEVNULL,
                            stderr=log or subprocess.DEVNULL, start_new_session=True)


def _kill9(p):
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()


def test_kill9_and_restart_every_part_mid_trial(tmp_path):
    """Each service and the router, killed with SIGKILL and restarted mid-trial: the pipeline recovers by
    itself (clients retry the router, the console resumes the same trial, a restarted estimator or robot joins it),
    the estimate is accurate again within 1 s of measurements resuming, and the monitor reports every gap."""
    from tikf_services.config import ServiceConfig
    from tikf_services.runtime import open_session

    ep = f"tcp/127.0.0.1:{free_port()}"
    common = ["--session", SESSION, "--connect", ep]
    state = tmp_path / "console.json"
    logs = {n: open(tmp_path / f"{n}.log", "wb") for n in ("router", "shaper", "robot", "est", "mon", "con")}
    router = lambda: _start("router", "--session", SESSION, "--listen", ep, log=logs["router"])  # noqa: E731
    shaper = lambda: _start("network-shaper", *common, log=logs["shaper"])  # noqa: E731
    est = lambda: _start("patient-estimator", *common, log=logs["est"])  # noqa: E731
    robot = lambda: _start("patient-robot", *common, "--duration-s", "40", log=logs["robot"])  # noqa: E731
    console = lambda: _start("surgeon-console", *common, "--duration-s", "40", "--lead-s", "1",  # noqa: E731
                             "--state-file", str(state), log=logs["con"])
    procs = {"router": router()}
    time.sleep(1.0)
    procs.update(shaper=shaper(), est=est(), robot=robot(),
                 mon=_start("monitor", *common, "--no-display", "--report-dir", str(tmp_path), "--exit-after-trials",
                            "1", "--grace-s", "1", log=logs["mon"]))
    truth, est_pos, net_steps = {}, {}, set()
    lock = threading.Lock()
    s = open_session(ServiceConfig(session=SESSION, connect=[ep], connect_timeout_s=20))

    def on_truth(smp):
        m = wire.decode(wire.Truth, smp.payload.to_bytes())
        with lock:
            truth[m.seq] = m.psm[19:22]

    def on_net(smp):
        m = wire.decode(wire.PsmSample, smp.payload.to_bytes())
        with lock:
            net_steps.add(m.seq)

    def on_est(smp):
        e = wire.decode(wire.Estimate, smp.payload.to_bytes())
        if not e.flags & wire.NO_DATA:
            with lock:
                est_pos.setdefault(e.step, e.pos)

    subs = [s.declare_subscriber(wire.key(SESSION, wire.TRUTH), on_truth),
            s.declare_subscriber(wire.key(SESSION, wire.PSM_NET), on_net),
            s.declare_subscriber(wire.key(SESSION, wire.ESTIMATE), on_est)]
    try:
        time.sleep(3.0)
        procs["con"] = console()
        plan = [(6, "est", est), (11, "shaper", shaper), (17, "router", router), (24, "con", console),
                (31, "robot", robot)]
        t0 = time.monotonic()
        for at, name, again in plan:
            time.sleep(max(0.0, t0 + at - time.monotonic()))
            _kill9(procs[name])
            time.sleep(1.0)
            procs[name] = again()
        procs["mon"].wait(90)
        assert procs["mon"].returncode == 0
        report = json.loads((tmp_path / "report.json").read_text())
    finally:
        for x in subs:
            x.undeclare()
        s.close()
        for p in procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs.values():
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                _kill9(p)
        for f in logs.values():
            f.close()

    # the monitor saw each service go away and come back
    live = report["liveliness"]
    for svc in ("patient-estimator", "network-shaper", "surgeon-console", "patient-robot"):
        assert live[svc]["n_gaps"] >= 1 and live[svc]["alive"], (svc, live[svc])
    assert report["trial"]["name"] and report["trial"]["run"] == 0  # one trial throughout: the console resumed
    assert report["services"]["surgeon-console"]["counters"].get("resumed") == 1
    # re-convergence: 1 s (30 samples) after measurements resume after each outage, the error is back to normal
    steps = sorted(k for k in est_pos if k in truth)
    err = {k: 1000 * float(np.linalg.norm(np.subtract(est_pos[k], truth[k]))) for k in steps}
    delivered = sorted(net_steps)
    gaps = [(a, b) for a, b in zip(delivered, delivered[1:], strict=False) if b - a > 15]  # outages > 0.5 s
    assert len(gaps) >= 3, gaps  # shaper, router, robot (while the console is down the robot holds and reports)
    for _, resume in gaps:
        after = [err[k] for k in steps if resume + 30 <= k < resume + 90]
        assert after and max(after) < 1.0, (resume, max(after) if after else None)
    assert np.median(list(err.values())) < 0.2
    # the watchdog: the outages the estimator lived through (shaper, console, router) raised the STALE alarm,
    # and it was cleared when data returned
    stale = report["stale"]
    assert stale["n_intervals"] >= 2 and not stale["alarming"]
    assert all(i["end_ns"] is not None for i in stale["intervals"])
