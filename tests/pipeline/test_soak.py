"""A 90-s soak through the real pipeline (CI's version of `tikf soak`)."""

from __future__ import annotations

import json
import subprocess

from procs import replay_fit

from tikf_services.launch import TIKF


def test_soak_of_two_sessions(tmp_path):
    """Two sessions looping trials for 90 s, secured by default (one CA for the run, every child over mutual
    TLS), the two-way loop by default (its shapers impair the commands too): every trial reported, zero unexplained
    loss in the message accounting, accurate estimates throughout, memory read over time, every child stopped."""
    p = subprocess.run([*TIKF, "soak", "--duration", "90", "--sessions", "2", "--trial-s",
                        "15", "--sample-s", "8", "--out", str(tmp_path), "--json"], capture_output=True, text=True,
                       timeout=400)
    assert p.returncode == 0, (p.stderr[-2000:], p.stdout[-4000:])
    res = json.loads(p.stdout)
    assert res["secure"] is True and res["endpoint"].startswith("tls/127.0.0.1:") and res["warnings"] == []
    assert res["certs"] == str(tmp_path / "certs") and (tmp_path / "certs" / "ca.pem").is_file()
    zenoh_files = {json.loads(f.read_text()).get("zenoh_config") for f in tmp_path.glob("*.config.json")}
    assert len(list(tmp_path.glob("*.config.json"))) == 11  # the router and 5 children per session
    assert zenoh_files == {str(tmp_path / "certs" / f"{r}.json5") for r in (
        "router", "network-shaper", "patient-robot", "patient-estimator", "monitor", "surgeon-console")}
    assert res["trials"] >= 8 and res["profile"] == "two-way"
    assert json.loads((tmp_path / "soak0-network-shaper.config.json").read_text())["profile"] == "two-way"
    assert res["unexplained_loss"] == 0
    assert sum(t["accounting"]["forward"]["dropped_by_shaper"] for t in res["per_trial"]) > 0
    a = res["accounting"]
    assert a["published"] == a["delivered"] + a["dropped_by_shaper"] + a["rejected"] > 0
    # every trial accurate (two-way: now lags the commands in flight; the hour-long soak's worst trial,
    # docs/soak-1h.json: 95.61 %), and each as accurate as the offline replay of the same trial through the links it
    # realized (the monitor's in-force-<run>.json), as the demo is
    assert res["fit_percent"]["min"] > 95.0
    from tikf.data.source import select_trial
    from tikf.model import load_full
    from tikf_services.patient_robot import RobotConfig

    robot, model = RobotConfig(), load_full(None)
    trial = select_trial(None, robot.task, None, robot.seed, 15.0, None)
    gaps = [t["fit_percent"] - replay_fit(tmp_path / t["session"] / f"in-force-{t['run']}.json", trial, model,
                                          "two-way") for t in res["per_trial"]]
    assert all(abs(g) <= 0.5 for g in gaps), gaps
    mem = json.loads((tmp_path / "soak.json").read_text())["memory"]
    assert len(mem) >= 10 and all(v is not None for v in mem[-1]["rss_mb"].values())
    assert set(res["exit_codes"].values()) <= {0}


def test_short_insecure_soak_says_so(tmp_path):
    """`tikf soak --insecure --profile paper` runs over plain TCP with no certificates, the commands' link perfect,
    and says it is insecure: one warning line on stderr, a line in its printed summary and ``"secure": false`` with
    the warning in its document."""
    p = subprocess.run([*TIKF, "soak", "--insecure", "--profile", "paper", "--duration", "10", "--trial-s", "4",
                        "--sample-s", "2", "--out", str(tmp_path)], capture_output=True, text=True, timeout=200)
    assert p.returncode == 0, (p.stderr[-2000:], p.stdout[-2000:])
    warning = [line for line in p.stderr.splitlines() if line.startswith("tikf soak: WARNING: insecure run")]
    assert len(warning) == 1 and "security: INSECURE (--insecure)" in p.stdout
    res = json.loads((tmp_path / "soak.json").read_text())
    assert res["secure"] is False and res["endpoint"].startswith("tcp/") and res["warnings"] == warning
    assert res["trials"] >= 1 and res["unexplained_loss"] == 0 and not (tmp_path / "certs").exists()
    assert res["profile"] == "paper" and "profile paper" in p.stdout
    assert json.loads((tmp_path / "soak0-network-shaper.config.json").read_text())["profile"] == "paper"
