"""The patient-estimator's tick in-process, without Zenoh: ``python benchmarks/ticks.py [--model M.json] [--arm both]
[--position-only] [--filter tikf] [--seconds 20] [--passes 5] [--parts] [--callgrind [--functions]] [--json]``.

A trial (synthetic, resampled to the model's rate) goes through the two-way loop offline (``tikf.loop.simulate``, the
network-shaper's default condition on both links: 7 ms delay, 5 ms jitter, 20 % loss), and its arrivals are fed to an
:class:`~tikf_services.patient_estimator.EstimatorCore` tick by tick exactly as the live loop does (``on_sample`` then
``tick``). What is measured is the core's own ``compute_ns`` per tick (its thread's CPU time: what the live estimate
reports and ``benchmarks/khz.py`` summarises), the same trial replayed ``--passes`` times: p50 and p99 of each pass,
and their medians. ``--parts`` times the parts of a tick apart: packing the rows that arrived and the one compiled call
of every estimator (``core.live``), or, where each estimator has its own call (filters paper and zoh), per instrument
the position filter with its baselines, then the pose estimator. ``--callgrind`` re-runs this script under ``valgrind
--tool=callgrind`` with the instrumentation on only around the ticks and reports instructions per tick: a count that
the machine's load does not change (the figure to compare two versions by on a shared machine); with ``--functions``
also the functions that cost the most per tick (self cost; numba's kernels named from its cache). The count covers the
whole replay loop: the messages' ``on_sample`` as well as ``tick``.

A 1 kHz model: ``tikf sysid --rate-hz 1000 --families arx --out M.json`` (what ``benchmarks/khz.py`` runs).
"""

from __future__ import annotations

import argparse
import ctypes
import gc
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
    cfg = EstimatorConfig(session="s", filter=getattr(a, "filter", "tikf"))
    control = wire.TrialControl(session="s", event="start", trial=trial.name, rate_hz=model.rate_hz, n_samples=N,
                                start_time_ns=wall, publish_time_ns=wall, arm=a.arm,
                                initial_mtm=kin[0, :38].tolist(), initial_psm=kin[0, 38:].tolist())
    gc.collect()
    gc.freeze()  # as the live estimator does after start: the trial's messages stay out of every collection (here
    # they all exist at once; live each is decoded, used and freed)
    return model, cfg, control, ticks, Counters


def one_pass(model, cfg, control, ticks, Counters, parts: bool = False, cg=None) -> dict:
    """Replay the trial once through a fresh core; each tick's compute_ns (and, with ``parts``, each part's: with the
    one-call tick (``core.live``) packing the rows and the compiled call; otherwise each compiled call)."""
    from tikf_services.patient_estimator import EstimatorCore

    core = EstimatorCore(cfg, model, Counters())
    core.on_control(control)
    core.begin(core.pending)
    N = len(ticks)
    comp = np.zeros(N, np.int64)
    live = core.live
    names = (["pack the rows (Arrivals.pack)", "the one compiled call (LiveTick)"] if live is not None else
             [f"position+baselines {ins.side}" for ins in core.instruments] + ["pose (orientation, jaw)"])
    part = np.zeros((N, len(names)), np.int64) if parts else None
    clock = time.thread_time_ns
    if cg is not None:
        cg.tikf_cg_start()
    for k in range(1, N):
        for kind, msg in ticks[k]:
            core.on_sample(kind, msg)
        if parts and live is not None:  # core.tick's two parts
            arr = core.arrivals
            t = clock()
            arr.pack()
            t1 = clock()
            live.advance(k, arr)  # (packed already: what is left is the call, and room made for a burst)
            t2 = clock()
            part[k] = t1 - t, t2 - t1
            arr.clear()
            core.k = k
        elif parts:  # core.tick's calls, one by one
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
    return {"compute": comp[1:], "parts": None if part is None else part[1:], "part_names": names,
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
        pp = [one_pass(*setup_, parts=True) for _ in range(a.passes)]
        res["parts_us_p50"] = {n: float(np.median([np.percentile(p["parts"][:, i], 50) for p in pp])) / 1e3
                               for i, n in enumerate(pp[0]["part_names"])}
        res["parts_us_p99"] = {n: float(np.median([np.percentile(p["parts"][:, i], 99) for p in pp])) / 1e3
                               for i, n in enumerate(pp[0]["part_names"])}
    return res


def jit_symbols() -> dict[str, str]:
    """Address (as callgrind prints it) → name of every compiled function of tikf's kernels loaded in this process
    (numba's JIT code has no symbols valgrind can read; the names are read from numba's cache files)."""
    from numba.core.registry import CPUDispatcher

    import tikf.filters as TF
    from tikf.filters import fused, kernels, pose_kernels, twoway

    names: set[str] = set()
    for f in (Path(TF.__file__).parent / "__pycache__").glob("*.nbc"):
        names |= {x.decode() for x in re.findall(rb"_ZN[0-9A-Za-z_$]+", f.read_bytes())}
    out = {}
    for mod in (kernels, twoway, pose_kernels, fused):
        for d in vars(mod).values():
            if not isinstance(d, CPUDispatcher):
                continue
            for cres in d.overloads.values():
                for name in names:
                    try:
                        addr = cres.library.get_pointer_to_function(name)
                    except Exception:  # noqa: BLE001 (a name of another library)
                        addr = None
                    if addr:
                        out[f"0x{addr:016x}"] = _demangle(name)
    return out


def _demangle(name: str) -> str:
    """``module.function`` of a numba symbol (its length-prefixed parts)."""
    i, parts = 3, []
    while i < len(name) and name[i].isdigit():
        j = i
        while name[j].isdigit():
            j += 1
        n = int(name[i:j])
        parts.append(name[j:j + n])
        i = j + n
    return ".".join(parts[-2:]) or name


def functions(dump: Path, symbols: dict[str, str], ticks: int, top: int = 25) -> list[tuple[str, float]]:
    """Instructions per tick of the functions that executed the most (self cost), tikf's kernels by name."""
    text = subprocess.run(["callgrind_annotate", "--threshold=100", str(dump)], capture_output=True,
                          text=True).stdout
    rows = []
    for line in text.splitlines():
        m = re.match(r"\s*([\d,]+) \(\s*[\d.]+%\)\s+(.*)", line)
        if not m or "PROGRAM TOTALS" in m.group(2):
            continue
        fn = m.group(2)
        addr = re.match(r"\?\?\?:(0x[0-9a-f]+)", fn)
        if addr:
            fn = "numba: " + symbols.get(f"0x{int(addr.group(1), 16):016x}", addr.group(1))
        else:
            fn = re.sub(r"^.*/", "", fn.split(" [")[0])
        rows.append((fn, int(m.group(1).replace(",", "")) / ticks))
    return rows[:top]


def callgrind(a) -> dict:
    """This script under callgrind, instrumented only around one pass's ticks: instructions per tick (and, with
    ``--functions``, per function)."""
    with tempfile.TemporaryDirectory(prefix="tikf-cg-") as tmp:
        out = Path(tmp) / "cg.out"
        argv = [a_ for a_ in sys.argv[1:] if a_ not in ("--callgrind", "--json", "--functions")]
        cmd = ["valgrind", "--tool=callgrind", "--instr-atstart=no", f"--callgrind-out-file={out}",
               sys.executable, __file__, "--inner-callgrind", *argv]
        if a.functions:
            cmd += ["--symbols-to", str(Path(tmp) / "symbols.json")]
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
                counts.append((int(m.group(1)), f))
        if not counts:
            raise SystemExit("callgrind wrote no dump for the ticks")
        total, dump = max(counts)
        res = {"ticks": inner["ticks"], "instructions": total, "instructions_per_tick": total / inner["ticks"]}
        if a.functions:
            symbols = json.loads((Path(tmp) / "symbols.json").read_text())
            res["functions_per_tick"] = functions(dump, symbols, inner["ticks"])
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=None, help="model JSON (default: the built-in 30 Hz model)")
    p.add_argument("--arm", choices=("both", "right", "left"), default="both")
    p.add_argument("--position-only", action="store_true", help="the model's position filters only (no orientation "
                   "and jaw maps)")
    p.add_argument("--filter", choices=("tikf", "paper", "zoh"), default="tikf", help="the position estimator")
    p.add_argument("--seconds", type=float, default=20.0, help="trial length")
    p.add_argument("--passes", type=int, default=5)
    p.add_argument("--parts", action="store_true", help="also time each compiled call of a tick apart")
    p.add_argument("--callgrind", action="store_true", help="instructions per tick under valgrind instead of times")
    p.add_argument("--functions", action="store_true", help="with --callgrind: instructions per tick of the "
                   "functions that cost the most (tikf's compiled kernels by name)")
    p.add_argument("--inner-callgrind", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--symbols-to", default=None, help=argparse.SUPPRESS)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if a.inner_callgrind:
        setup_ = setup(a)
        one_pass(*setup_)  # numba's kernels loaded, every path run once
        if a.symbols_to:
            Path(a.symbols_to).write_text(json.dumps(jit_symbols()))
        with tempfile.TemporaryDirectory() as tmp:
            r = one_pass(*setup_, cg=_shim(Path(tmp)))
        print(json.dumps({"ticks": int(r["compute"].size)}))
        return 0
    load0 = os.getloadavg()
    res = callgrind(a) if a.callgrind else measure(a)
    res["load_before_after"] = [load0[0], os.getloadavg()[0]]
    res["model"] = a.model or "built-in"
    res["arm"] = a.arm
    res["filter"] = a.filter
    if a.json:
        print(json.dumps(res, indent=1))
        return 0
    what = (f"{a.model or 'built-in model'}, arm {a.arm}{', position only' if a.position_only else ''}"
            + ("" if a.filter == "tikf" else f", filter {a.filter}"))
    if a.callgrind:
        print(f"estimator tick under callgrind ({what}): {res['instructions_per_tick']:,.0f} instructions per tick "
              f"over {res['ticks']:,} ticks")
        for fn, n in res.get("functions_per_tick") or []:
            print(f"  {n:10,.0f}  {fn[:110]}")
    else:
        c = res["compute_us"]
        print(f"estimator tick in-process ({what}, {res['rate_hz']:g} Hz, {res['ticks']:,} ticks × {a.passes} passes): "
              f"compute p50 {c['p50']:.1f} µs, p99 {c['p99']:.1f} µs (medians over passes; p99 per pass "
              + ", ".join(f"{x:.0f}" for x in c["p99_passes"]) + ")")
        for n, v in (res.get("parts_us_p50") or {}).items():
            print(f"  {n}: p50 {v:.1f} µs, p99 {res['parts_us_p99'][n]:.1f} µs")
    print(f"  load average before/after: {res['load_before_after'][0]:.2f} / {res['load_before_after'][1]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
