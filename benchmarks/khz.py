"""One session end to end at 1 kHz: ``python benchmarks/khz.py [--duration-s 60] [--json]``.

Identifies a 1 kHz model first (``tikf sysid --rate-hz 1000 --families arx`` on the synthetic dataset, into a
temporary folder; its time is not counted), then runs ``benchmarks/live.py --rate-hz 1000`` with it: router,
network-shaper, patient-robot, patient-estimator and surgeon-console as processes (``--profile two-way``: both
links impaired), their real-time loops under SCHED_FIFO
where permitted, the estimator on a CPU of its own (live.py's ``--pin``). Targets: mean rate within 0.1 %,
≥ 99 % of ticks within 1 ms of schedule, estimator compute per tick p99 under 100 µs (and at most 80 µs: the margin
for a full instrument state), zero lost messages beyond the injected ones.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
import time
from pathlib import Path

from tikf_services.launch import TIKF, run_to_end

HERE = Path(__file__).resolve().parent
RATE = 1000.0


def targets(res: dict) -> dict:
    """Each target of the issue against the measured figure."""
    lost = res["lost_beyond_injected"]
    return {
        "rate_within_0.1_percent": res["console_rate_error_percent"] is not None
        and abs(res["console_rate_error_percent"]) <= 0.1 and abs(res["estimate_rate_error_percent"]) <= 0.1,
        "ticks_within_1ms_at_least_99_percent": (res["ticks_within_1ms"] or 0) >= 0.99,
        "compute_p99_under_100us": res["estimator_compute_ms"]["p99"] is not None
        and res["estimator_compute_ms"]["p99"] < 0.1,
        "compute_p99_at_most_80us": res["estimator_compute_ms"]["p99"] is not None  # issue 19's margin
        and res["estimator_compute_ms"]["p99"] <= 0.08,
        "no_loss_beyond_injected": res["trial_ended"] and not any(lost.values()),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration-s", type=float, default=60.0)
    p.add_argument("--profile", choices=("paper", "two-way"), default="two-way", help="two-way (default): the shaper "
                   "impairs the commands too; paper: the feedback only")
    p.add_argument("--estimator", action="append", default=[], metavar="MODULE:CLASS",
                   help="also run this given estimator in the patient-estimator (tikf.estimators; repeatable)")
    p.add_argument("--users", default=None, help="identify the 1 kHz model on these users of the synthetic dataset "
                   "only, e.g. BC (default: all; --quick's suite passes BC: at 1 kHz the identification is most of "
                   "the stage's time)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if a.duration_s <= 0:
        p.error(f"--duration-s {a.duration_s}: must be positive")
    sys.path.insert(0, str(HERE))
    import live

    with tempfile.TemporaryDirectory(prefix="tikf-khz-") as tmp:
        model = Path(tmp) / "model-1000hz.json"
        t = time.monotonic()
        users = ["--users", a.users] if a.users else []
        sysid = run_to_end([*TIKF, "sysid", "--rate-hz", str(RATE), "--families", "arx", *users, "--out", str(model)])
        if sysid.returncode != 0:
            tail = (sysid.stderr.strip().splitlines() or ["(no output)"])[-1]
            print(f"khz: cannot identify the 1 kHz model (tikf sysid exited {sysid.returncode}): {tail}",
                  file=sys.stderr)
            return 1
        sysid_s = time.monotonic() - t
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            code = live.main(["--duration-s", str(a.duration_s), "--rate-hz", str(RATE), "--model", str(model),
                              "--profile", a.profile, "--json", *[x for e in a.estimator for x in ("--estimator", e)]])
    res = json.loads(buf.getvalue()) if code == 0 else None
    if res is None or res["console_rate_hz"] is None or res["estimate_rate_hz"] is None:
        print("khz: the 1 kHz pipeline delivered too little to measure (run benchmarks/live.py --rate-hz 1000 "
              "--model M.json for its output)", file=sys.stderr)
        return 1
    res["model"] = ("tikf sysid --rate-hz 1000 --families arx" + (f" --users {a.users}" if a.users else "")
                    + " (synthetic dataset)")
    res["sysid_s"] = sysid_s
    res["targets"] = targets(res)
    if a.json:
        print(json.dumps(res, indent=1))
        return 0
    c = res["estimator_compute_ms"]
    print(f"1 kHz end to end for {a.duration_s:g} s — {res['date']}: {res['trial_samples']} samples, "
          f"{res['delivered']} delivered, {res['estimates']} estimates; SCHED_FIFO {res['rt_priority'] or 'off'}")
    print(f"  rate: console {res['console_rate_hz']:.3f} Hz ({res['console_rate_error_percent']:+.3f} %), estimates "
          f"{res['estimate_rate_hz']:.3f} Hz ({res['estimate_rate_error_percent']:+.3f} %)")
    print(f"  ticks within 1 ms of schedule: {100 * res['ticks_within_1ms']:.2f} %  (skipped: console "
          f"{res['console_skipped']}, estimator {res['estimator_skipped']})")
    print(f"  estimator compute per tick: p50 {1000 * c['p50']:.1f} µs, p99 {1000 * c['p99']:.1f} µs")
    print(f"  lost beyond the injected losses: {res['lost_beyond_injected']}")
    print("  targets: " + ", ".join(f"{k} {'yes' if v else 'NO'}" for k, v in res["targets"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
