"""A 2-minute soak through the real pipeline (CI's version of `tikf soak`)."""

from __future__ import annotations

import json
import subprocess

from tikf_services.launch import TIKF


def test_two_minute_soak_two_sessions(tmp_path):
    """Two sessions looping trials for 2 minutes: every trial reported, zero unexplained loss in the message
    accounting, accurate estimates throughout, memory read over time, every child stopped."""
    p = subprocess.run([*TIKF, "soak", "--duration", "120", "--sessions", "2", "--trial-s",
                        "20", "--sample-s", "10", "--out", str(tmp_path), "--json"], capture_output=True, text=True,
                       timeout=400)
    assert p.returncode == 0, (p.stderr[-2000:], p.stdout[-4000:])
    res = json.loads(p.stdout)
    assert res["trials"] >= 8
    assert res["unexplained_loss"] == 0
    a = res["accounting"]
    assert a["published"] == a["delivered"] + a["dropped_by_shaper"] + a["rejected"] > 0
    # every trial accurate, the run as a whole as accurate as the hour-long soak (docs/soak-1h.json: mean 99.61 %,
    # worst trial 98.92 % — one trial of a fresh-clone CI run on this loaded 2-core VM gave 98.95 %)
    assert res["fit_percent"]["min"] > 98.5
    assert res["fit_percent"]["mean"] > 99.3
    mem = json.loads((tmp_path / "soak.json").read_text())["memory"]
    assert len(mem) >= 10 and all(v is not None for v in mem[-1]["rss_mb"].values())
    assert set(res["exit_codes"].values()) <= {0}
