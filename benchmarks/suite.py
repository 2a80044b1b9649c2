"""The benchmark suite of ``tikf bench`` (and ``python benchmarks/run.py``), each figure beside its baseline
measured in the same run; the filterpy baselines are in :mod:`benchmarks.oracles`.

Ratios measured in one run hold on a noisy machine; absolute times do not, so every timing here is paired
with its baseline, interleaved where the two are short.

1. **Filter step**: ``TikfFilter.step`` (one compiled call: predict + 3-D update) against filterpy's
   ``predict()`` + ``update()`` on the same inputs, state sizes 3, 6 and 12. Every step of a separate,
   untimed pass must agree with filterpy to 1e-9. Target ≥ 10×.
2. **Offline Monte Carlo**: ``evaluate`` over table1 × every Suturing trial × N seeds, all three filters
   (tikf, paper, zoh), on every core, against filterpy loops doing the same filtering work: the paper's
   Algorithm 1 and a delay-aware filter written on filterpy (:class:`~benchmarks.oracles.FilterpyDelayAware`:
   saved filterpy states, re-run from each late sample). filterpy is timed on a subset of the very same runs
   (same network draws), per filter step, and scaled to the full run's steps; the subset also gives a one-thread
   ratio on identical work, interleaved run by run. Targets: ≥ 30× and the full run under 60 s.
3. **Pipeline** (unless ``--no-live``): ``benchmarks/live.py`` (30 Hz end-to-end
   latency beside a raw TCP socket), ``benchmarks/khz.py`` (one session at 1 kHz) and
   ``benchmarks/sessions.py`` (sessions per patient-estimator), each ``--json`` in a subprocess.

**Stages are isolated** (``stages`` in the JSON document, a line under each section of the table): before a stage the
processes of the stages before it must be gone — every process a stage starts carries ``TIKF_BENCH_STAGE`` in its
environment, so what outlives its stage is found (and, after a grace period, ended) by that mark alone; the kernels
are compiled and loaded before anything is timed (each stage warms up first; before the pipeline stages the live
kernels are loaded into numba's cache in a process of their own, timed); and the machine's load average and the share
of its CPU that was busy just before are recorded beside the stage's figures. A stage whose preconditions do not hold
is reported as ``not_measured`` with the reason, never with a figure.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import filterpy
import numba
import numpy as np

from benchmarks.oracles import filterpy_delay_aware, filterpy_kf, filterpy_paper
from tikf import __version__
from tikf.data.jigsaws import load_dataset
from tikf.data.synthetic import generate_dataset
from tikf.errors import TikfError
from tikf.evaluate import default_workers, evaluate
from tikf.filters import Arrays, TikfFilter, run_offline
from tikf.metrics import fit_percent
from tikf.model import from_arrays, output_column
from tikf.network import LinkModel, delivery_ticks, history_for, load_conditions, run_seed
from tikf.sysid import loo_models
from tikf_services.tools.offline import BENCH_HELP, add_bench_arguments

STEP_SIZES = (3, 6, 12)
STEP_TARGET = 10.0
REPRODUCE_TARGET = 30.0
REPRODUCE_LIMIT_S = 60.0
TOL = 1e-9


def source_root() -> Path | None:
    """The project checkout holding this ``benchmarks/`` folder, or None."""
    root = Path(__file__).resolve().parents[1]
    return root if (root / "benchmarks").is_dir() and (root / "pyproject.toml").is_file() else None


def default_data() -> Path | None:
    """The shared JIGSAWS copy, ``../shared/jigsaws`` beside the project root (or the working directory)."""
    bases = [r for r in (source_root(), Path.cwd()) if r is not None]
    for base in bases:
        d = (base.parent / "shared" / "jigsaws").resolve()
        if d.is_dir():
            return d
    return None


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


# ------------------------------------------------------------------------------------------- stages
STAGE_ENV = "TIKF_BENCH_STAGE"  # marks every process a stage starts (inherited by its children and theirs)
RUN = f"{os.getpid()}.{time.time_ns()}"  # this suite run: its stages' marks are RUN:name; another run's are not ours
GRACE_S = 10.0  # how long a stage's processes may take to end after it before they are ended


def stage_processes(token: str | None = None) -> list[int]:
    """The live processes (other than this one) whose environment carries ``TIKF_BENCH_STAGE`` — of stage ``token``
    (exactly), or of any stage of this run when None. Empty where /proc cannot be read."""
    mark = (f"{STAGE_ENV}={RUN}:" if token is None else f"{STAGE_ENV}={token}").encode()
    pids = []
    for d in Path("/proc").glob("[0-9]*"):
        pid = int(d.name)
        if pid == os.getpid():
            continue
        try:
            env = (d / "environ").read_bytes()
            state = (d / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue  # gone, or not ours to read
        if state != "Z" and any(v == mark or (token is None and v.startswith(mark)) for v in env.split(b"\0")):
            pids.append(pid)
    return sorted(pids)


def end_stage(token: str, grace_s: float | None = None) -> dict:
    """Wait up to ``grace_s`` (default :data:`GRACE_S`) for stage ``token``'s processes to end, then end what is left
    (SIGTERM, then SIGKILL): the pids that outlived the stage and any that could not be ended."""
    import signal

    grace_s = GRACE_S if grace_s is None else grace_s
    t0 = time.monotonic()
    left = stage_processes(token)
    while left and time.monotonic() - t0 < grace_s:
        time.sleep(0.2)
        left = stage_processes(token)
    outlived = list(left)
    for sig, wait_s in ((signal.SIGTERM, 3.0), (signal.SIGKILL, 2.0)):
        for pid in left:
            try:
                os.kill(pid, sig)
            except OSError:
                pass
        t1 = time.monotonic()
        while left and time.monotonic() - t1 < wait_s:
            time.sleep(0.1)
            left = stage_processes(token)
        if not left:
            break
    return {"outlived_stage": outlived, "still_running": left, "waited_s": round(time.monotonic() - t0, 2)}


def cpu_busy(seconds: float = 1.0) -> float | None:
    """The share of all CPUs' time that was busy over the next ``seconds`` (/proc/stat), or None."""
    def read():
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
        idle = v[3] + (v[4] if len(v) > 4 else 0)
        return sum(v), idle

    try:
        t0, i0 = read()
        time.sleep(seconds)
        t1, i1 = read()
    except (OSError, ValueError, IndexError):
        return None
    return 1.0 - (i1 - i0) / (t1 - t0) if t1 > t0 else None


def machine_state() -> dict:
    """The load average (1, 5, 15 min) and the CPU's busy share over the last second: recorded beside a figure."""
    return {"load_avg": [round(x, 2) for x in os.getloadavg()], "cpu_busy": cpu_busy()}


class Stage:
    """One stage of the suite: its preconditions checked first (no process of an earlier stage left, the kernels
    warm), the machine's state before and after, and what outlived it ended. ``record`` is the stage's entry of the
    document's ``stages``; ``failed`` says which precondition did not hold (None: the figures stand)."""

    def __init__(self, name: str, warm: dict | None = None):
        self.name, self.token = name, f"{RUN}:{name}"
        self.record: dict = {"name": name}
        self.failed: str | None = None
        left = stage_processes()
        if left:  # an earlier stage's processes (this run's only): given the grace period, then ended
            tokens = {}
            for pid in left:
                try:
                    env = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
                    tokens[pid] = next(v.decode()[len(STAGE_ENV) + 1:] for v in env if v.startswith(STAGE_ENV.encode()))
                except (OSError, StopIteration):
                    continue
            ended = [end_stage(t) for t in sorted(set(tokens.values()))]
            self.record["earlier_processes"] = {"found": left, "ended": ended}
            still = stage_processes()
            if still:
                self.failed = f"processes of an earlier stage still running (pids {', '.join(map(str, still))})"
        if warm is not None:
            self.record["warm_up"] = warm
            if not warm.get("ok"):
                self.failed = self.failed or f"the kernels could not be loaded first: {warm.get('error', '?')}"
        self.record["before"] = machine_state()

    def env(self) -> dict:
        """The environment for this stage's processes (marked)."""
        return {**os.environ, STAGE_ENV: self.token}

    def done(self) -> dict:
        """After the stage: the machine's state and what of its processes had to be ended."""
        self.record["after"] = {"load_avg": [round(x, 2) for x in os.getloadavg()]}
        left = end_stage(self.token)
        if left["outlived_stage"] or left["still_running"]:
            self.record["outlived"] = left
        if self.failed:
            self.record["not_measured"] = self.failed
        return self.record


def warm_live_kernels() -> dict:
    """Compile (or load from numba's cache) every kernel the live services call, in a process of its own, before
    the pipeline stages: their services then load them from the cache instead of compiling at start. How long it
    took (a second or two when the cache already held them)."""
    code = ("from tikf.filters import warm_up\nfrom tikf.model import load_full\nm = load_full(None)\n"
            "for f in ('tikf', 'paper', 'zoh'):\n    warm_up(f, m)\n")
    t = time.perf_counter()
    try:
        p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    except subprocess.TimeoutExpired:
        return {"ok": False, "error": "no result within 600 s"}
    out = {"ok": p.returncode == 0, "seconds": round(time.perf_counter() - t, 2)}
    if p.returncode != 0:
        out["error"] = (p.stderr.strip().splitlines() or ["(no output)"])[-1]
    return out


# ------------------------------------------------------------------------------------------- filter step
def _random_model(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    A = np.eye(n) * 0.95 + 0.01 * rng.standard_normal((n, n))
    B = 0.1 * rng.standard_normal((n, 3))
    C = rng.standard_normal((3, n))
    Q = 1e-4 * np.eye(n)
    R = 1e-3 * np.eye(3)
    return from_arrays("bench", 30.0, ["mtm_left.pos.delta"], ["x", "y", "z"], A, B, C, Q, R)


def bench_step(n: int, steps: int = 10_000, repeats: int = 7, verify_steps: int = 2_000) -> dict:
    """Median of ``repeats`` interleaved (tikf, filterpy) timings of ``steps`` steps; agreement of every step
    of an untimed pass (each 5th measurement lost: predict only) to 1e-9."""
    model = _random_model(n)
    ar = Arrays.of(model)
    rng = np.random.default_rng(1)
    raw = np.cumsum(rng.standard_normal((steps, 3)), axis=0)
    Z = rng.standard_normal((steps, 3))
    U = ar.inputs(raw)
    Ucol, Zcol = U[:, :, None], Z[:, :, None]  # filterpy wants columns: views, made outside the timing
    f = TikfFilter(model, history=64)

    # agreement first (untimed): every step's position and output variance
    f.start(0, raw[0], Z[0])
    kf = filterpy_kf(ar, Z[0])
    err = 0.0
    for k in range(1, min(steps, verify_steps)):
        z = None if k % 5 == 0 else Z[k]
        f.step(raw[k], z)
        kf.predict(u=Ucol[k])
        if z is not None:
            kf.update(Zcol[k])
        y, v, _age = f.estimate()
        err = max(err, float(np.max(np.abs(y - (ar.C @ kf.x).ravel()))),
                  float(np.max(np.abs(v - np.diag(ar.C @ kf.P @ ar.C.T)))))

    def run_tikf():
        f.start(0, raw[0], Z[0])
        step = f.step
        t = time.perf_counter()
        for k in range(1, steps):
            step(raw[k], Z[k])
        return time.perf_counter() - t

    def run_fp():
        kf = filterpy_kf(ar, Z[0])
        predict, update = kf.predict, kf.update
        t = time.perf_counter()
        for k in range(1, steps):
            predict(u=Ucol[k])
            update(Zcol[k])
        return time.perf_counter() - t

    run_tikf()  # warm up (compiled kernels load from numba's cache)
    pairs = [(run_tikf(), run_fp()) for _ in range(repeats)]
    per = 1e6 / (steps - 1)
    return {"n": n, "steps": steps - 1, "repeats": repeats,
            "tikf_us": per * float(np.median([a for a, _ in pairs])),
            "filterpy_us": per * float(np.median([b for _, b in pairs])),
            "ratio": float(np.median([b / a for a, b in pairs])),
            "verified_steps": min(steps, verify_steps) - 1, "max_abs_diff": err,
            "target_ratio": STEP_TARGET}


# ------------------------------------------------------------------------------------- offline Monte Carlo
def _load_trials(data: Path | None):
    if data is not None:
        res = load_dataset(data, task="Suturing")
        if not res.trials:
            raise TikfError(f"--data {data}: no usable Suturing trials")
        return res.trials, str(data), len(res.errors)
    return generate_dataset(seed=0, users="BCDEF", trials_per_user=5), "synthetic (seed 0, 25 trials)", 0


def _subset_run(tr, model, ci: int, cond, seed: int, conds) -> dict:
    """One run of the full Monte Carlo (same network draw), filtered by tikf (``run_offline``: tikf, paper,
    zoh) and by the two filterpy loops, interleaved; their times and outputs."""
    ar = Arrays.of(model)
    raw = ar.raw(tr.kin)
    U = ar.inputs(raw)
    Z = np.ascontiguousarray(tr.get(output_column(model)))
    N = len(Z)
    H = history_for(conds, 1.0 / model.rate_hz)
    lost, delay = LinkModel(cond, seed).packets(N)
    zs, zt = delivery_ticks(delay, lost, int(round(1e9 / model.rate_hz)))
    t0 = time.perf_counter()
    out = run_offline(ar, raw, Z, (zs, zt), history=H)
    t1 = time.perf_counter()
    y_paper = filterpy_paper(ar, U, Z, zs, zt)
    t2 = time.perf_counter()
    y_tikf, replayed = filterpy_delay_aware(ar, U, Z, zs, zt, H)
    t3 = time.perf_counter()
    return {"ours_s": t1 - t0, "paper_s": t2 - t1, "delay_s": t3 - t2, "steps": N - 1, "replayed": replayed,
            "replayed_ours": out["tikf"]["counters"]["replayed"], "Z": Z, "y_tikf": out["tikf"]["y"],
            "err_paper": float(np.max(np.abs(y_paper - out["paper"]["y"]))),
            "err_tikf": float(np.max(np.abs(y_tikf - out["tikf"]["y"])))}


def bench_reproduce(data: Path | None, seeds: int, quick: bool = False, workers: int | None = None) -> dict:
    """The whole offline Monte Carlo on every core, and the same work (by filter step) done by filterpy."""
    trials, source, bad_files = _load_trials(data)
    conds = load_conditions("table1")
    workers = default_workers() if workers is None else workers
    base_seed = 0
    t0 = time.perf_counter()
    models = loo_models(trials, arm="right")
    t_sysid = time.perf_counter() - t0
    get = lambda t: models[t.user]  # noqa: E731
    evaluate(get, trials[:1], conds[:2], n_seeds=1, workers=1)  # load the compiled kernels outside the timing

    # the filterpy subset: a few trials × every condition × the first seeds, evaluate's own seeds and draws;
    # half of it is timed before the full run and half after, so that a drifting machine load affects both
    sub_ti = [0] if quick else sorted({0, len(trials) // 2})
    subset = [(ti, ci, si) for ti in sub_ti for ci in range(len(conds)) for si in range(1 if quick else min(2, seeds))]
    done = {}

    def run_subset(part):
        for ti, ci, si in part:
            done[ti, ci, si] = _subset_run(trials[ti], models[trials[ti].user], ci, conds[ci],
                                           run_seed(base_seed, ci, si, ti), conds)

    run_subset(subset[0::2])
    ev = evaluate(get, trials, conds, n_seeds=seeds, base_seed=base_seed, workers=workers)
    run_subset(subset[1::2])
    steps = sum(len(t) - 1 for t in trials) * len(conds) * seeds  # filter steps per filter (tick 0 is the start)
    err_fit = 0.0
    for (ti, ci, si), d in done.items():  # the subset is the full run's own work: it scores what evaluate did
        r = ev.runs[(ti * len(conds) + ci) * seeds + si]
        if (r.trial, r.condition, r.seed) != (trials[ti].name, conds[ci].name, run_seed(base_seed, ci, si, ti)):
            raise RuntimeError(f"subset run {ti}/{ci}/{si} is not evaluate's run {r.trial}/{r.condition}/{r.seed}")
        err_fit = max(err_fit, abs(fit_percent(d["Z"], d["y_tikf"]) - r.fit["tikf"]))
    tot = {k: sum(d[k] for d in done.values()) for k in ("ours_s", "paper_s", "delay_s", "steps", "replayed",
                                                          "replayed_ours")}
    fp_s = tot["paper_s"] + tot["delay_s"]
    fp_total = fp_s / tot["steps"] * steps

    # threads against one thread: the same runs (every trial, one seed), alternated so both see the same machine
    few = trials[:: max(1, len(trials) // 5)][:5] if quick else trials
    par_seeds = 1
    pairs, identical = [], True
    for _ in range(2 if quick else 3):
        e1 = evaluate(get, few, conds, n_seeds=par_seeds, workers=1)
        en = evaluate(get, few, conds, n_seeds=par_seeds, workers=workers)
        pairs.append((e1.seconds, en.seconds))
        identical &= e1.runs == en.runs  # every figure of every run (RunResult leaves its timings out)
    return {
        "data": source, "bad_files_skipped": bad_files, "trials": len(trials), "conditions": len(conds),
        "seeds": seeds, "base_seed": base_seed, "runs": len(ev.runs), "filter_steps_per_filter": steps,
        "sysid_s": t_sysid,
        "tikf": {"seconds": ev.seconds, "workers": workers, "filters": ["tikf", "paper", "zoh"],
                 "includes": "network draws, all three filters, metrics (the whole evaluate call)"},
        "filterpy": {"filters": ["paper (Algorithm 1)", "delay-aware (saved states, re-run from late samples)"],
                     "measured_runs": len(done), "measured_trials": [trials[i].name for i in sub_ti],
                     "measured_seeds": len({si for _, _, si in subset}), "measured_steps_per_filter": tot["steps"],
                     "measured_s": fp_s, "paper_us_per_step": 1e6 * tot["paper_s"] / tot["steps"],
                     "delay_aware_us_per_step": 1e6 * tot["delay_s"] / tot["steps"],
                     "replayed_steps": tot["replayed"], "extrapolated_s": fp_total, "threads": 1,
                     "includes": "the filter loops only (network draws made outside the timing; no zoh, no "
                                 "metrics); half of the runs timed before the full run, half after"},
        "ratio": fp_total / ev.seconds,
        "subset": {"runs": len(done), "tikf_s": tot["ours_s"], "filterpy_s": fp_s, "ratio": fp_s / tot["ours_s"],
                   "threads": 1, "what": "the same runs, interleaved run by run, one thread: run_offline "
                                         "(tikf+paper+zoh) vs the two filterpy loops"},
        "threads": {"workers": workers, "runs": len(e1.runs), "trials": [t.name for t in few], "seeds": par_seeds,
                    "pairs": len(pairs), "serial_s": float(np.median([a for a, _ in pairs])),
                    "parallel_s": float(np.median([b for _, b in pairs])),
                    "speedup": float(np.median([a / b for a, b in pairs])), "identical": identical,
                    "what": "evaluate(workers=1) vs evaluate(workers=N) on the same runs, alternated"},
        "agreement": {"paper_max_abs_diff": max(d["err_paper"] for d in done.values()),
                      "tikf_max_abs_diff": max(d["err_tikf"] for d in done.values()),
                      "replayed_steps_tikf": tot["replayed_ours"], "replayed_steps_filterpy": tot["replayed"],
                      "subset_fit_vs_evaluate_max_diff": err_fit, "tolerance": TOL},
        "target_ratio": REPRODUCE_TARGET, "limit_s": REPRODUCE_LIMIT_S,
    }


# ---------------------------------------------------------------------------------------------------- live
# The pipeline benchmarks start a router and the services as processes and print one JSON document each.
LIVE = {
    "live": ("live.py", ["--duration-s", "60"], ["--duration-s", "5"], 60.0),
    # (khz.py identifies its 1 kHz model first, not timed: 1.5–4 min on the shared 2-core machine; --quick on users
    # B and C only)
    "khz": ("khz.py", ["--duration-s", "60"], ["--duration-s", "5", "--users", "BC"], 400.0),
    "sessions": ("sessions.py", ["--counts", "50,100,200,300,400", "--seconds", "20"],
                 ["--counts", "10,50", "--seconds", "3"], 200.0),
}


def bench_script(name: str, enabled: bool, quick: bool = False, stage: Stage | None = None) -> dict:
    """One pipeline benchmark (``benchmarks/<script> --json``) in a subprocess, from a source checkout; with a
    ``stage``, its processes marked as that stage's, and not run at all when the stage's preconditions failed."""
    if not enabled:
        return {"skipped": "--no-live"}
    root = source_root()
    script_name, full, short, seconds = LIVE[name]
    script = root / "benchmarks" / script_name if root is not None else None
    if script is None or not script.is_file():
        return {"skipped": "run from a source checkout"}
    if stage is not None and stage.failed:
        return {"not_measured": stage.failed}
    cmd = [sys.executable, str(script), "--json"] + (short if quick else full)
    limit = (seconds / 4 if quick else seconds) + 180
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, cwd=root, timeout=limit,
                           env=stage.env() if stage is not None else None)
    except subprocess.TimeoutExpired:
        return {"error": f"{' '.join(cmd[1:])} did not finish within {limit:g} s"}
    if p.returncode != 0:
        tail = (p.stderr.strip().splitlines() or ["(no output)"])[-1]
        return {"error": f"{' '.join(cmd[1:])} exited {p.returncode}: {tail}"}
    try:
        return json.loads(p.stdout)
    except ValueError:
        return {"error": f"{' '.join(cmd[1:])} printed no JSON document"}


def bench_live(enabled: bool, quick: bool = False) -> dict:
    """The 30 Hz latency benchmark (``benchmarks/live.py``)."""
    return bench_script("live", enabled, quick)


# ------------------------------------------------------------------------------------------------ all
def run(args) -> int:
    """Run every benchmark for parsed ``args`` and print the table (or JSON); 1 if a check failed."""
    seeds = args.seeds if args.seeds is not None else (3 if args.quick else 20)
    if not 1 <= seeds <= 10_000:
        raise TikfError(f"--seeds {seeds}: must be between 1 and 10000")
    if args.data is not None:
        data = Path(args.data)
        if not data.is_dir():
            raise TikfError(f"--data {args.data}: not a directory")
    else:
        data = default_data()
    res = {"tikf": __version__, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "machine": platform.processor() or platform.machine(), "cores": _cores(),
           "python": platform.python_version(), "numpy": np.__version__, "numba": numba.__version__,
           "filterpy": filterpy.__version__, "quick": bool(args.quick)}
    kw = {"steps": 2_000, "repeats": 3, "verify_steps": 500} if args.quick else {}
    stages = res["stages"] = {}
    st = Stage("step")
    res["step"] = [] if st.failed else [bench_step(n, **kw) for n in STEP_SIZES]  # each warms up first
    stages["step"] = st.done()
    st = Stage("reproduce")
    res["reproduce"] = {"not_measured": st.failed} if st.failed else bench_reproduce(data, seeds, quick=args.quick)
    stages["reproduce"] = st.done()
    warm = warm_live_kernels() if not args.no_live and source_root() is not None else None
    for name in LIVE:
        st = Stage(name, warm)
        res[name] = bench_script(name, not args.no_live, quick=args.quick, stage=st)
        stages[name] = st.done()
    if args.json:
        print(json.dumps(res, indent=1))
    else:
        print(format_report(res))
    return 0 if ok(res) else 1


def ok(res: dict) -> bool:
    """Every agreement check held (filterpy to 1e-9, threads identical to one thread) and no section failed."""
    if any("not_measured" in v for v in res.get("stages", {}).values()) or "not_measured" in res["reproduce"] \
            or not res["step"]:
        return False
    r = res["reproduce"]
    return (all(s["max_abs_diff"] <= TOL for s in res["step"])
            and max(r["agreement"]["paper_max_abs_diff"], r["agreement"]["tikf_max_abs_diff"]) <= TOL
            and r["agreement"]["replayed_steps_tikf"] == r["agreement"]["replayed_steps_filterpy"]
            and r["threads"]["identical"] and not any("error" in res.get(k, {}) for k in LIVE))


def _yes(flag) -> str:
    return "yes" if flag else "NO"


def _stage_line(res: dict, name: str) -> list[str]:
    """The machine beside a stage's figures: load average and busy CPU just before it, load after it, and what
    of an earlier stage had to be ended first or outlived it."""
    st = res.get("stages", {}).get(name)
    if not st or "before" not in st:
        return []
    b = st["before"]
    busy = f", CPU {100 * b['cpu_busy']:.0f} % busy" if b.get("cpu_busy") is not None else ""
    line = (f"  machine: load {'/'.join(f'{x:.2f}' for x in b['load_avg'])} (1/5/15 min){busy} before; load "
            f"{st['after']['load_avg'][0]:.2f} after")
    if st.get("warm_up", {}).get("seconds") is not None:
        line += f"; kernels loaded first in {st['warm_up']['seconds']:.1f} s"
    if st.get("earlier_processes"):
        line += f"; ended {len(st['earlier_processes']['found'])} process(es) of an earlier stage first"
    if st.get("outlived"):
        line += f"; {len(st['outlived']['outlived_stage'])} of its processes outlived it (ended)"
    return [line]


def _live_lines(res: dict, w: int) -> list[str]:
    """The pipeline rows: 30 Hz latency beside the raw-socket floor, 1 kHz targets, sessions per estimator."""
    lines = []
    for name, title in (("live", "end to end at 30 Hz"), ("khz", "1 kHz, one session"),
                        ("sessions", "sessions per patient-estimator")):
        r = res.get(name, {"skipped": "not run"})
        if "skipped" in r or "error" in r or "not_measured" in r:
            lines.append(f"{title:<{w}} " + (f"skipped ({r['skipped']})" if "skipped" in r else
                                             f"NOT MEASURED: {r['not_measured']}" if "not_measured" in r else
                                             f"ERROR: {r['error']}"))
            lines += _stage_line(res, name)
            continue
        if name == "live":
            a, f = r["added_latency_ms"], r["raw_tcp_one_way_ms"]
            if a["p50"] is None:
                lines.append(f"{title:<{w}} (no samples)")
                continue
            lines.append(f"{title + ': added latency p50':<{w}} {a['p50']:11.3f} ms {f['p50']:16.3f} ms raw TCP "
                         f"{a['p50'] / f['p50']:6.1f}×  p99 {a['p99']:.2f} ms; under 1 ms: {_yes(a['p50'] < 1.0)}")
            lines.append("  (patient-robot → router → shaper → router → estimator → router → subscriber; raw TCP: "
                         "one hop)")
            h = r.get("zenoh_hop_one_way_ms") or {}
            if h.get("p50"):
                lines.append(f"{'  one bare Zenoh hop (client → router → client)':<{w}} {h['p50']:11.3f} ms"
                             f"{'':>31}  the path crosses three: {3 * h['p50']:.2f} ms")
        elif name == "khz":
            c, t = r["estimator_compute_ms"], r["targets"]
            lines.append(f"{title + ': rate error console / estimates':<{w}} {r['console_rate_error_percent']:+9.3f} % "
                         f"{r['estimate_rate_error_percent']:+17.3f} % {'':>8}  within 0.1 %: "
                         f"{_yes(t['rate_within_0.1_percent'])}")
            lines.append(f"{'  ticks within 1 ms of schedule':<{w}} {100 * r['ticks_within_1ms']:11.2f} %"
                         f"{'':>31}  ≥ 99 %: {_yes(t['ticks_within_1ms_at_least_99_percent'])}")
            lines.append(f"{'  estimator compute per tick (CPU) p50 / p99':<{w}} {1000 * c['p50']:11.1f} µs "
                         f"{1000 * c['p99']:16.1f} µs {'':>8}  p99 < 100 µs: {_yes(t['compute_p99_under_100us'])}"
                         + (f", ≤ 80 µs: {_yes(t['compute_p99_at_most_80us'])}" if "compute_p99_at_most_80us" in t
                            else ""))
            lines.append(f"{'  lost beyond the injected losses':<{w}} {str(r['lost_beyond_injected']):>14}"
                         f"{'':>31}  none: {_yes(t['no_loss_beyond_injected'])}")
        else:
            lines.append(f"{title + ': largest N with p99 lateness < 5 ms':<{w}} {r['largest_ok']:14d} "
                         f"{'':>22} {'':>8}  ≥ 200: {_yes(r['largest_ok'] >= 200)}; memory per session "
                         + (f"{r['memory_per_session_mb']:.2f} MB" if r["memory_per_session_mb"] is not None else "–"))
            for row in r["rows"]:
                c = row.get("cpu_percent", {})
                lines.append(f"{'  N = ' + str(row['sessions']):<{w}} lateness p50 {row['late_p50_ms']:.2f} ms, "
                             f"p99 {row['late_p99_ms']:.2f} ms, min {row['estimates_per_session_s_min']:.1f} "
                             f"estimates/s per session, CPU % estimator/router/load "
                             f"{c.get('estimator', 0):.0f}/{c.get('router', 0):.0f}/{c.get('load', 0):.0f}")
        lines += _stage_line(res, name)
    return lines


def format_report(res: dict) -> str:
    """One table: each figure beside its baseline from the same run, then what was timed and extrapolated."""
    w = 44
    lines = [f"tikf bench — {res['date']}, {res['machine']}, {res['cores']} cores, Python {res['python']}, "
             f"numpy {res['numpy']}, numba {res['numba']}, filterpy {res['filterpy']}"
             + (" (--quick)" if res["quick"] else ""),
             f"{'benchmark':<{w}} {'tikf':>14} {'baseline (filterpy)':>22} {'ratio':>8}  check"]
    for s in res["step"]:
        ok = "OK" if s["max_abs_diff"] <= TOL else "DIFFERS"
        lines.append(f"{'filter step, n = ' + str(s['n']) + ' (predict + 3-D update)':<{w}} "
                     f"{s['tikf_us']:11.2f} µs {s['filterpy_us']:19.2f} µs {s['ratio']:7.1f}×  "
                     f"max |Δ| {s['max_abs_diff']:.1e} over {s['verified_steps']:,} steps: {ok}")
    if not res["step"]:
        lines.append(f"{'filter step':<{w}} NOT MEASURED: {res['stages']['step'].get('not_measured', '?')}")
    lines += _stage_line(res, "step")
    r = res["reproduce"]
    if "not_measured" in r:
        lines.append(f"{'offline Monte Carlo':<{w}} NOT MEASURED: {r['not_measured']}")
        lines += _stage_line(res, "reproduce")
        lines += _live_lines(res, w)
        return "\n".join(lines)
    t, fp, sub, ag, th = r["tikf"], r["filterpy"], r["subset"], r["agreement"], r["threads"]
    ok = "OK" if max(ag["paper_max_abs_diff"], ag["tikf_max_abs_diff"]) <= TOL else "DIFFERS"
    lines += [
        f"{'offline Monte Carlo, whole run (wall clock)':<{w}} {t['seconds']:12.1f} s {fp['extrapolated_s']:20.1f} s "
        f"{r['ratio']:7.1f}×  under {r['limit_s']:g} s: {'yes' if t['seconds'] < r['limit_s'] else 'NO'}",
        f"{'  same ' + format(sub['runs'], ',') + ' runs, one thread, interleaved':<{w}} {sub['tikf_s']:12.2f} s "
        f"{sub['filterpy_s']:20.2f} s {sub['ratio']:7.1f}×  filterpy vs tikf max |Δ| paper "
        f"{ag['paper_max_abs_diff']:.1e}, delay-aware {ag['tikf_max_abs_diff']:.1e}: {ok}",
        f"{'  evaluate, ' + str(th['workers']) + ' threads vs 1, same ' + str(th['runs']) + ' runs':<{w}} "
        f"{th['parallel_s']:12.2f} s {th['serial_s']:10.2f} s, 1 thread {th['speedup']:7.2f}×  runs identical: "
        f"{'yes' if th['identical'] else 'NO'}",
    ]
    lines += _stage_line(res, "reproduce")
    lines += _live_lines(res, w)
    lines += [
        "",
        f"offline Monte Carlo: table1 × {r['trials']} Suturing trials ({r['data']}) × {r['conditions']} conditions × "
        f"{r['seeds']} seeds = {r['runs']:,} runs, {r['filter_steps_per_filter']:,} steps per filter; leave-one-user-"
        f"out models identified first ({r['sysid_s']:.1f} s, not counted).",
        f"  tikf timed in full: the whole evaluate call ({t['includes'].split('(')[0].strip()}), "
        f"{t['workers']} threads.",
        f"  filterpy timed on {fp['measured_runs']} of those runs ({', '.join(fp['measured_trials'])} × every "
        f"condition × {fp['measured_seeds']} seed{'s' if fp['measured_seeds'] > 1 else ''}, the same network draws): "
        f"paper filter {fp['paper_us_per_step']:.1f} µs/step + delay-aware filter {fp['delay_aware_us_per_step']:.1f} "
        f"µs/step over {fp['measured_steps_per_filter']:,} steps each ({fp['measured_s']:.1f} s, "
        f"{fp['replayed_steps']:,} steps re-run for late samples), one thread, filter loops only, half of the runs "
        "before the full run and half after;",
        f"  extrapolated per step to the full run's {r['filter_steps_per_filter']:,} steps per filter: "
        f"{fp['extrapolated_s']:.1f} s. Nothing of tikf's time is extrapolated. tikf also runs zoh; filterpy's "
        "time leaves out the network draws and metrics.",
        f"  threads: evaluate(workers={th['workers']}) against evaluate(workers=1) on "
        + (f"all {len(th['trials'])} trials" if len(th["trials"]) == r["trials"] else ", ".join(th["trials"]))
        + f" × every condition × {th['seeds']} seed{'s' if th['seeds'] > 1 else ''}, medians of {th['pairs']} "
        "alternated pairs.",
        f"  targets: filter step ≥ {STEP_TARGET:g}×; whole run ≥ {r['target_ratio']:g}× and under "
        f"{r['limit_s']:g} s.",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``python benchmarks/run.py``: the same as ``tikf bench``, with the same flags."""
    p = argparse.ArgumentParser(prog="benchmarks/run.py", description=BENCH_HELP)
    add_bench_arguments(p)
    args = p.parse_args(argv)
    try:
        return run(args)
    except TikfError as e:
        print(f"tikf: error: {e}", file=sys.stderr)
        return 2
