"""The patient-estimator's tick in-process, without Zenoh: ``python benchmarks/ticks.py [--model M.json] [--arm both]
[--position-only] [--seconds 20] [--passes 5] [--parts] [--callgrind] [--json]``.

A trial (synthetic, resampled to the model's rate) goes through the two-way loop offline (``tikf.loop.simulate``,
the network-shaper's default condition on both links: 7 ms delay, 5 ms jitter, 20 % loss), and its arrivals are fed
to an :class:`~tikf_services.patient_estimator.EstimatorCore` tick by tick exactly as the live loop does
(``on_sample`` then ``tick``). What is measured is the core's own ``compute_ns`` per tick (its thread's CPU time: what
the live estimate reports and ``benchmarks/khz.py`` summarises), the same trial replayed ``--passes`` times: p50 and
p99 of each pass, and their medians. ``--parts`` times each compiled call of a tick apart (per instrument the position
filter with its baselines, then the pose estimator). ``--callgrind`` re-runs this script under
``valgrind --tool=callgrind`` with the instrumentation on only around the ticks and reports instructions per tick: a
count that the machine's load does not change (the figure to compare two versions by on a shared machine).

A 1 kHz model: ``tikf sysid --rate-hz 1000 --families arx --out M.json`` (what ``benchmarks/khz.py`` runs).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SHIM = r"""
#include <valgrind/callgrind.h>
void tikf_cg_start(void) { CALLGRIND_ZERO_STATS; CALLGRIND_START_INSTRUMENTATION; }
void tikf_cg_stop(void) { CALLGRIND_STOP_INSTRUMENTATION; CALLGRIND_DUMP_STATS_AT("ticks"); }
"""


def _shim(tmp: Path):
    """The callgrind client requests as a tiny shared library (the macros are inline code, not a library call)."""
    src, lib = tmp / "cg.c", tmp / "cg.so"
    src.write_text(SHIM)
    subprocess.run(["gcc", "-O1", "-shared", "-fPIC", "-o", str(lib), str(src)], check=True)
    return ctypes.CDLL(str(lib))


def position_only(model):
    """``model`` without its orientation and jaw maps."""
    from tikf.model import Model

    return Model(rate_hz=model.rate_hz, instruments={s: i.model_copy(update={"orientation": None, "jaw": None})
                                                     for s, i in model.instruments.items()})


def setup(a):
    """The lane's core, started on the trial, and each tick's decoded messages."""
    from tikf.data.source import select_trial
    from tikf.loop import simulate
    from tikf.model import load_full
    from tikf.network import Condition
    from tikf_services import wire
    from tikf_services.patient_estimator import EstimatorConfig
    from tikf_services.runtime import Counters

    model = load_full(a.model)
    if a.position_only:
        model = position_only(model)
    trial = select_trial(duration_s=a.seconds, rate_hz=model.rate_hz)
    kin = trial.kin
    N = len(kin)
    dt_ns = int(round(1e9 / model.rate_hz))
    run = simulate(N, dt_ns, Condition(delay_ms=7, jitter_ms=5, loss=0.2), (3, 4), profile="two-way",
                   tick_phase=0.5, robot_phase=0.25)
    wall = wire.MIN_WALL_NS
    ticks: list[list] = [[] for _ in range(N)]
    for k in range(1, N):
        ticks[k].append((0, wire.MtmSample(session="s", seq=k, sample_time_ns=k * dt_ns, publish_time_ns=wall,
                                           mtm=kin[k, :38].tolist())))
    for j, c, t in zip(run.z_seq, run.z_echo, run.z_tick, strict=True):
        if 0 < t < N:
            ticks[int(t)].append((1, wire.PsmSample(session="s", seq=int(j), command_seq=int(c), sample_time_ns=0,
                                                    publish_time_ns=wall, psm=kin[int(c), 38:].tolist())))
    cfg = EstimatorConfig(session="s")
    control = wire.TrialControl(session="s", event="start", trial=trial.name, rate_hz=model.rate_hz, n_samples=N,
                                start_time_ns=wall, publish_time_ns=wall, arm=a.arm,
                                initial_mtm=kin[0, :38].tolist(), initial_psm=kin[0, 38:].tolist())
    return model, cfg, control, ticks, Counters


def one_pass(model, cfg, control, ticks, Counters, parts: bool = False, cg=None) -> dict:
    """Replay the trial once through a fresh core; each tick's compute_ns (and, with ``parts``, each call's)."""
    from tikf_services.patient_estimator import EstimatorCore

    core = EstimatorCore(cfg, model, Counters())
    core.on_control(control)
    core.begin(core.pending)
    N = len(ticks)
    comp = np.zeros(N, np.int64)
    part = np.zeros((N, len(core.instruments) + 1), np.int64) if parts else None
    clock = time.thread_time_ns
    if cg is not None:
        cg.tikf_cg_start()
    for k in range(1, N):
        for kind, msg in ticks[k]:
            core.on_sample(kind, msg)
        if parts:  # core.tick's calls, one by one
            arr = core.arrivals
            for i, ins in enumerate(core.instruments):
                t = clock()
                ins.filter.advance_loop(max(k, ins.filter.k), arr, ins.baselines, k)
                part[k, i] = clock() - t
            t = clock()
            if core.pose is not None:
                core.pose.advance(k, arr)
            part[k, -1] = clock() - t
            arr.clear()
            core.k = k
        else:
            comp[k] = core.tick(k)[3]
    if cg is not None:
        cg.tikf_cg_stop()
    return {"compute": comp[1:], "parts": None if part is None else part[1:],
            "sides": [ins.side for ins in core.instruments], "pose": core.pose is not None}


def measure(a) -> dict:
    """``--passes`` replays after one untimed warm-up pass (the kernels loaded from numba's cache)."""
    setup_ = setup(a)
    one_pass(*setup_)
    per = [one_pass(*setup_) for _ in range(a.passes)]
    p50 = [float(np.percentile(r["compute"], 50)) / 1e3 for r in per]
    p99 = [float(np.percentile(r["compute"], 99)) / 1e3 for r in per]
    res = {"ticks": int(per[0]["compute"].size), "passes": a.passes, "rate_hz": setup_[0].rate_hz,
           "instruments": per[0]["sides"], "pose": per[0]["pose"], "position_only": bool(a.position_only),
           "compute_us": {"p50": float(np.median(p50)), "p99": float(np.median(p99)), "p50_passes": p50,
                          "p99_passes": p99}, "load_before_after": None}
    if a.parts:
        pp = [one_pass(*setup_, parts=True)["parts"] for _ in range(a.passes)]
        names = [f"position+baselines {s}" for s in per[0]["sides"]] + ["pose (orientation, jaw)"]
        res["parts_us_p50"] = {n: float(np.median([np.percentile(p[:, i], 50) for p in pp])) / 1e3
                               for i, n in enumerate(names)}
    return res


def callgrind(a) -> dict:
    """This script under callgrind, instrumented only around one pass's ticks: instructions per tick."""
    with tempfile.TemporaryDirectory(prefix="tikf-cg-") as tmp:
        out = Path(tmp) / "cg.out"
        argv = [a_ for a_ in sys.argv[1:] if a_ not in ("--callgrind", "--json")]
        cmd = ["valgrind", "--tool=callgrind", "--instr-atstart=no", f"--callgrind-out-file={out}",
               sys.executable, __file__, "--inner-callgrind", *argv]
        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode != 0:
            raise SystemExit(f"callgrind run failed: {p.stderr[-2000:]}")
        inner = json.loads(p.stdout.strip().splitlines()[-1])
        files = sorted(Path(tmp).glob("cg.out*"))
        counts = []
        for f in files:
            text = f.read_text(errors="replace")
            if not re.search(r"^desc: Trigger: Client Request: ticks", text, re.M):
                continue
            m = re.search(r"^totals:\s+(\d+)", text, re.M)
            if m:
                counts.append(int(m.group(1)))
        if not counts:
            raise SystemExit("callgrind wrote no dump for the ticks")
    return {"ticks": inner["ticks"], "instructions": max(counts), "instructions_per_tick": max(counts) / inner["ticks"]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=None, help="model JSON (default: the built-in 30 Hz model)")
    p.add_argument("--arm", choices=("both", "right", "left"), default="both")
    p.add_argument("--position-only", action="store_true", help="the model's position filters only (no orientation "
                   "and jaw maps)")
    p.add_argument("--seconds", type=float, default=20.0, help="trial length")
    p.add_argument("--passes", type=int, default=5)
    p.add_argument("--parts", action="store_true", help="also time each compiled call of a tick apart")
    p.add_argument("--callgrind", action="store_true", help="instructions per tick under valgrind instead of times")
    p.add_argument("--inner-callgrind", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if a.inner_callgrind:
        setup_ = setup(a)
        one_pass(*setup_)  # numba's kernels loaded, every path run once
        with tempfile.TemporaryDirectory() as tmp:
            r = one_pass(*setup_, cg=_shim(Path(tmp)))
        print(json.dumps({"ticks": int(r["compute"].size)}))
        return 0
    load0 = os.getloadavg()
    res = callgrind(a) if a.callgrind else measure(a)
    res["load_before_after"] = [load0[0], os.getloadavg()[0]]
    res["model"] = a.model or "built-in"
    res["arm"] = a.arm
    if a.json:
        print(json.dumps(res, indent=1))
        return 0
    what = f"{a.model or 'built-in model'}, arm {a.arm}{', position only' if a.position_only else ''}"
    if a.callgrind:
        print(f"estimator tick under callgrind ({what}): {res['instructions_per_tick']:,.0f} instructions per tick "
              f"over {res['ticks']:,} ticks")
    else:
        c = res["compute_us"]
        print(f"estimator tick in-process ({what}, {res['rate_hz']:g} Hz, {res['ticks']:,} ticks × {a.passes} passes): "
              f"compute p50 {c['p50']:.1f} µs, p99 {c['p99']:.1f} µs (medians over passes; p99 per pass "
              + ", ".join(f"{x:.0f}" for x in c["p99_passes"]) + ")")
        for n, v in (res.get("parts_us_p50") or {}).items():
            print(f"  {n}: p50 {v:.1f} µs")
    print(f"  load average before/after: {res['load_before_after'][0]:.2f} / {res['load_before_after'][1]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
