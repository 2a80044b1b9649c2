"""Fault tolerance with real processes: kill -9 and restart each service and the router mid-trial."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
from procs import Pipeline

from tikf_services import wire

SESSION = "f"


def test_kill9_and_restart_every_part_mid_trial(tmp_path):
    """Each service and the router, killed with SIGKILL and restarted mid-trial: the pipeline recovers by
    itself (clients retry the router, the console resumes the same trial, a restarted estimator or robot joins it),
    the estimate is as accurate as away from the outages within 2 s of measurements resuming, and the monitor reports
    every gap."""
    p = Pipeline(tmp_path, SESSION)
    state = tmp_path / "console.json"
    again = {"router": lambda: p.start("router", "router"),
             "shaper": lambda: p.start("shaper", "network-shaper"),
             "est": lambda: p.start("est", "patient-estimator"),
             "robot": lambda: p.start("robot", "patient-robot", "--duration-s", "40"),
             "con": lambda: p.start("con", "surgeon-console", "--duration-s", "40", "--lead-s", "1",
                                    "--state-file", str(state))}
    truth, est_pos, net_steps = {}, {}, set()
    lock = threading.Lock()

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
                est_pos.setdefault(e.step, e.instruments["right"].pos)

    try:
        for name in ("router", "shaper", "est", "robot"):
            again[name]()
        p.start("mon", "monitor", "--no-display", "--report-dir", str(tmp_path), "--exit-after-trials", "1",
                "--grace-s", "1", rt=False)
        p.open()
        p.subscribe(wire.TRUTH, on_truth)
        p.subscribe(wire.PSM_NET, on_net)
        p.subscribe(wire.ESTIMATE, on_est)
        p.wait_stats(("network-shaper", "patient-estimator", "patient-robot", "monitor"))
        again["con"]()
        plan = [(6, "est"), (11, "shaper"), (17, "router"), (24, "con"), (31, "robot")]
        t0 = time.monotonic()
        for at, name in plan:
            time.sleep(max(0.0, t0 + at - time.monotonic()))  # the fault schedule, in trial time
            p.kill9(name)
            time.sleep(1.0)  # the outage
            again[name]()
        assert p.wait("mon", 90) == 0, p.logs("mon")
        report = json.loads((tmp_path / "report.json").read_text())
    finally:
        p.close()

    # the monitor saw each service go away and come back
    live = report["liveliness"]
    for svc in ("patient-estimator", "network-shaper", "surgeon-console", "patient-robot"):
        assert live[svc]["n_gaps"] >= 1 and live[svc]["alive"], (svc, live[svc])
    assert report["trial"]["name"] and report["trial"]["run"] == 0  # one trial throughout: the console resumed
    assert report["services"]["surgeon-console"]["counters"].get("resumed") == 1
    # re-convergence: 2 s (60 samples) after measurements resume after each outage, the error is back to normal (a
    # long outage looks like a long forward delay to the echo-learnt law until newer echoes outweigh it)
    steps = sorted(k for k in est_pos if k in truth)
    err = {k: 1000 * float(np.linalg.norm(np.subtract(est_pos[k], truth[k]))) for k in steps}
    delivered = sorted(net_steps)
    gaps = [(a, b) for a, b in zip(delivered, delivered[1:], strict=False) if b - a > 15]  # outages > 0.5 s
    assert len(gaps) >= 3, gaps  # shaper, router, robot (while the console is down the robot holds and reports)
    # "normal": the error at the ticks away from every outage and its 4 s after (fast motion makes it a few mm at
    # times in the two-way loop, with or without faults): 2–4 s after each resumption its RMSE is within 3 × that
    # of those ticks and no error is beyond 2 mm or the largest of them
    steady = np.array([err[k] for k in steps if not any(a <= k < b + 120 for a, b in gaps)])
    rms = lambda v: float(np.sqrt(np.mean(np.square(v))))  # noqa: E731
    for _, resume in gaps:
        after = np.array([err[k] for k in steps if resume + 60 <= k < resume + 120])
        assert after.size and rms(after) <= 3 * rms(steady) + 0.1, (resume, rms(after), rms(steady))
        assert after.max() <= max(2.0, steady.max()), (resume, after.max(), steady.max())
    assert np.median(list(err.values())) < 0.2
    # the watchdog: the outages the estimator lived through (shaper, console, router) raised the STALE alarm,
    # and it was cleared when data returned
    stale = report["stale"]
    assert stale["n_intervals"] >= 2 and not stale["alarming"]
    assert all(i["end_ns"] is not None for i in stale["intervals"])
