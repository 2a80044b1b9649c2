"""tikf soak: loops trials through the real pipeline for a bounded time and reports resident memory over
time, latency percentiles, message accounting (zero unexplained loss) and accuracy per trial.

One router; per session a network-shaper, a patient-estimator, a monitor and a looping surgeon-console, all
separate processes on loopback."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from tikf.errors import TikfError
from tikf_services.launch import Children, free_port, wait_alive


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def run(duration_s: float, sessions: int, trial_s: float, out: Path, sample_s: float = 5.0,
        delay_ms: float = 7.0, jitter_ms: float = 5.0, loss: float = 0.2, quiet: bool = False) -> dict:
    if not 10 <= duration_s <= 7 * 86400:
        raise TikfError(f"--duration {duration_s:g}: between 10 s and a week")
    if not 1 <= sessions <= 64:
        raise TikfError(f"--sessions {sessions}: between 1 and 64")
    out.mkdir(parents=True, exist_ok=True)
    ep = f"tcp/127.0.0.1:{free_port()}"
    kids = Children(out)
    names = [f"soak{i}" for i in range(sessions)]
    memory: list[dict] = []
    t0 = time.monotonic()
    try:
        kids.start("router", ["--listen", ep])
        for s in names:
            common = ["--session", s, "--connect", ep]
            kids.start_as(f"{s}-network-shaper", "network-shaper", common + ["--delay-ms", str(delay_ms), "--jitter-ms",
                          str(jitter_ms), "--loss", str(loss)])
            kids.start_as(f"{s}-patient-estimator", "patient-estimator", common)
            kids.start_as(f"{s}-monitor", "monitor", common + ["--no-display", "--report-dir", str(out / s),
                                                              "--grace-s", "2.5"])
        for s in names:
            wait_alive(ep, s, ("network-shaper", "patient-estimator", "monitor"), 60, kids.check)
        for s in names:
            kids.start_as(f"{s}-surgeon-console", "surgeon-console", ["--session", s, "--connect", ep, "--loop",
                          "--duration-s", str(trial_s), "--lead-s", "1", "--gap-s", "4"])
        next_sample = time.monotonic()
        while time.monotonic() - t0 < duration_s:
            kids.check()
            if time.monotonic() >= next_sample:
                memory.append({"t_s": round(time.monotonic() - t0, 1),
                               "rss_mb": {n: rss_mb(p.pid) for n, p in kids.procs.items()}})
                next_sample += sample_s
                if not quiet:
                    tot = sum(v or 0 for v in memory[-1]["rss_mb"].values())
                    print(f"\rsoak {memory[-1]['t_s']:.0f}/{duration_s:.0f} s, {len(kids.procs)} processes, "
                          f"{tot:.0f} MB resident", end="", file=sys.stderr, flush=True)
            time.sleep(0.5)
        # let the running trials finish so that each report is complete
        time.sleep(trial_s + 4)
    finally:
        codes = kids.stop_all()
    if not quiet:
        print(file=sys.stderr)
    trials = []
    for s in names:
        for f in sorted((out / s).glob("report-*.json")):
            r = json.loads(f.read_text())
            if not (r.get("trial") or {}).get("ended"):
                continue  # cut off by the end of the soak
            acct = r["accounting"]
            trials.append({"session": s, "run": r["trial"]["run"], "fit_percent": r["accuracy"]["fit_percent"],
                           "rmse_mm": r["accuracy"]["rmse_mm"], "max_error_mm": r["accuracy"]["max_error_mm"],
                           "latency_p50_ms": r["latency"]["e2e_ms"]["p50"],
                           "latency_p99_ms": r["latency"]["e2e_ms"]["p99"], "late_1ms": r["timing"]["late_1ms"],
                           "accounting": acct})
    growth = {}
    if len(memory) >= 4:
        half = len(memory) // 2
        for n in memory[0]["rss_mb"]:
            xs = [m["t_s"] for m in memory[half:] if m["rss_mb"].get(n) is not None]
            ys = [m["rss_mb"][n] for m in memory[half:] if m["rss_mb"].get(n) is not None]
            if len(xs) >= 2:
                growth[n] = float(np.polyfit(xs, ys, 1)[0] * 3600)  # MB per hour over the second half
    acct_tot = {k: sum((t["accounting"].get(k) or 0) for t in trials)
                for k in ("published", "delivered", "dropped_by_shaper", "rejected", "unaccounted")}
    fits = [t["fit_percent"] for t in trials if t["fit_percent"] is not None]
    lat = [t["latency_p99_ms"] for t in trials if t["latency_p99_ms"] is not None]
    res = {"duration_s": duration_s, "sessions": sessions, "trial_s": trial_s, "trials": len(trials),
           "condition": {"delay_ms": delay_ms, "jitter_ms": jitter_ms, "loss": loss},
           "fit_percent": {"min": min(fits) if fits else None, "mean": float(np.mean(fits)) if fits else None},
           "latency_p50_ms_median": float(np.median([t["latency_p50_ms"] for t in trials])) if trials else None,
           "latency_p99_ms_max": max(lat) if lat else None,
           "accounting": acct_tot, "unexplained_loss": acct_tot["unaccounted"],
           "rss_mb_first": memory[0]["rss_mb"] if memory else {}, "rss_mb_last": memory[-1]["rss_mb"] if memory else {},
           "rss_growth_mb_per_hour_second_half": growth, "memory": memory, "per_trial": trials,
           "exit_codes": codes, "wall_s": round(time.monotonic() - t0, 1)}
    (out / "soak.json").write_text(json.dumps(res, indent=1) + "\n")
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="tikf soak", description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=120.0, help="seconds of soak (bounded)")
    p.add_argument("--sessions", type=int, default=1, help="surgeon/patient pairs sharing the router")
    p.add_argument("--trial-s", type=float, default=30.0, help="length of each looped trial")
    p.add_argument("--sample-s", type=float, default=5.0, help="how often resident memory is read")
    p.add_argument("--out", default="tikf-out/soak")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    try:
        res = run(a.duration, a.sessions, a.trial_s, Path(a.out), a.sample_s, quiet=a.json)
    except TikfError as e:
        print(f"tikf soak: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("tikf soak: interrupted; every child stopped", file=sys.stderr)
        return 130
    if a.json:
        print(json.dumps({k: v for k, v in res.items() if k != "memory"}, indent=1))
    else:
        print(f"tikf soak — {res['duration_s']:.0f} s, {res['sessions']} session(s), {res['trials']} trials of "
              f"{res['trial_s']:g} s")
        print(f"  accuracy: fit min {res['fit_percent']['min']:.3f} %, mean {res['fit_percent']['mean']:.3f} %")
        print(f"  latency (sample publish → estimate received): p50 median {res['latency_p50_ms_median']:.2f} ms, "
              f"worst trial p99 {res['latency_p99_ms_max']:.2f} ms")
        a_ = res["accounting"]
        print(f"  accounting: published {a_['published']} = delivered {a_['delivered']} + dropped "
              f"{a_['dropped_by_shaper']} + rejected {a_['rejected']}; unexplained {a_['unaccounted']}")
        first, last = res["rss_mb_first"], res["rss_mb_last"]
        print("  resident memory MB (first → last, growth MB/h over the second half):")
        for n in sorted(last):
            print(f"    {n:<28} {first.get(n) or 0:7.1f} → {last.get(n) or 0:7.1f}   "
                  f"{res['rss_growth_mb_per_hour_second_half'].get(n, float('nan')):+7.2f}")
        print(f"  report: {Path(a.out) / 'soak.json'}")
    return 0 if res["unexplained_loss"] == 0 and res["trials"] > 0 else 1
