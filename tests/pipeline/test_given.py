"""Given estimators live (`tikf demo --estimator`): real processes on loopback; what a client receives on
estimate/given equals the offline per-tick path fed the arrivals the live estimator recorded; a failing one is
counted and flagged while both estimators publish every tick and the built-in still agrees with offline."""

from __future__ import annotations

import json
import subprocess
import threading

from procs import wait_listening
from support import ROOT

from tikf.estimators import load
from tikf.model import load_full
from tikf_services import wire
from tikf_services.launch import TIKF, free_port
from tikf_services.patient_estimator.given import replay_record

EXAMPLE = "examples/estimators/cv_filterpy.py:ConstantVelocity"
BAD = f"{ROOT / 'tests' / 'bad_estimator.py'}:Bad"  # raises on ticks 10–19


def test_demo_given_estimators_live_equal_offline_per_tick_and_a_failing_one_is_counted(tmp_path):
    """`tikf demo --estimator … --learned FILE` with the filterpy example, a class raising on ticks 10–19 and the
    learned predictor: a Zenoh client receives every estimator's estimate of every tick; the example's and the
    learned predictor's received estimates equal, to 1e-9, their offline per-tick path fed the arrivals the live
    ones recorded, and their live RMSE is within 25 % of offline's on the same draws; the failing one's 10 ticks come
    STALE | FAILED, counted and alarmed in the report; the built-in estimator still agrees with offline and no
    sample is unaccounted; the session's recording holds estimate/given, and its report scores every given
    estimator exactly as the live monitor did."""
    from tikf.data.synthetic import generate_dataset
    from tikf.estimators import learned
    from tikf.network import Condition

    lf = tmp_path / "learned.json"
    lf.write_text(learned.train(generate_dataset(seed=2, users="BC", trials_per_user=1, duration_s=10),
                                load_full(None), [Condition(delay_ms=7, jitter_ms=5, loss=0.2)], ("two-way",),
                                max_rows=20_000).to_json())
    port, out = free_port(), tmp_path / "demo"
    demo = subprocess.Popen([*TIKF, "demo", "--insecure", "--json", "--listen", f"127.0.0.1:{port}", "--duration-s",
                             "8", "--out", str(out), "--record", str(tmp_path / "d.mcap"), "--estimator", EXAMPLE,
                             "--estimator", BAD,
                             "--learned", str(lf),
                             "--agree-rel", "10", "--agree-deg", "10"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    got: dict[str, dict[int, wire.GivenEstimate]] = {"cv": {}, "bad": {}, "learned": {}}
    lock = threading.Lock()
    try:
        wait_listening(f"tcp/127.0.0.1:{port}", demo, timeout_s=60)
        import zenoh

        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')

        def on_sample(smp):
            m = wire.decode(wire.GivenEstimate, smp.payload.to_bytes())
            with lock:
                got[m.estimator].setdefault(m.step, m)

        with zenoh.open(conf) as s:
            sub = s.declare_subscriber(wire.key("demo", wire.GIVEN_ESTIMATE), on_sample)
            stdout, stderr = demo.communicate(timeout=150)
            sub.undeclare()
    finally:
        if demo.poll() is None:
            demo.kill()
    doc = json.loads(stdout)
    assert demo.returncode == 0, stderr[-3000:]
    n = doc["samples"]
    assert doc["agreement"]["ok"] and doc["live"]["accounting"]["unaccounted"] == 0
    assert sorted(got["cv"]) == sorted(got["bad"]) == sorted(got["learned"]) == list(range(n))  # all, on the wire

    for name, spec in (("cv", load(EXAMPLE, ())), ("learned", learned.spec(lf))):
        g = doc["given"][name]
        assert g["live"]["ticks"] == n and g["live"]["failed"] == 0  # (over budget: a loaded machine may)
        (rec,) = (out / "given").glob(f"*-{name}.jsonl")
        head, *ticks = [json.loads(line) for line in rec.read_text().splitlines()]
        series = replay_record(head, ticks, spec, load_full(None))
        worst = max(abs(a - b) for k, m in got[name].items() for side, e in m.instruments.items()
                    for a, b in zip(e.pos, series[side]["now"][k], strict=True))
        assert worst <= 1e-9, (name, worst)
        assert g["replay_max_abs"] <= 1e-9 and g["replayed_ticks"] == n
        for side in ("right", "left"):
            live, off = g["live"]["instruments"][side]["position"]["now"]["rmse_mm"], g["offline"][side]["rmse_mm"]
            assert abs(live - off) <= 0.25 * off, (name, side, live, off)

    b = doc["given"]["bad"]["live"]
    assert b["ticks"] == n and b["failed"] == 10 and b["alarm"]
    flagged = sorted(k for k, m in got["bad"].items() if m.flags & wire.FAILED)
    assert flagged == list(range(10, 20)) and all(got["bad"][k].flags & wire.STALE for k in flagged)
    counters = doc["live"]["services"]["patient-estimator"]["counters"]
    assert counters["given_failed_bad"] == 10 and counters.get("given_failed_cv", 0) == 0
    assert "**ALARM**" in (out / "report.md").read_text()

    from tikf_services.monitor.recorder import report_from_recording

    replayed = report_from_recording(tmp_path / "d.mcap")["given"]
    assert sorted(replayed) == ["bad", "cv", "learned"]
    for name, g in replayed.items():
        assert g == doc["given"][name]["live"], name


def test_demo_refuses_an_estimator_it_cannot_import_in_one_line():
    """`tikf demo --estimator` naming a module that is not there: one line naming it, exit 2, nothing started."""
    p = subprocess.run([*TIKF, "demo", "--insecure", "--estimator", "no_such_module_xyz:E"], capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.strip().splitlines() == [
        "tikf demo: error: estimator no_such_module_xyz:E: cannot import module no_such_module_xyz: "
        "ModuleNotFoundError: No module named 'no_such_module_xyz'"], p.stderr
