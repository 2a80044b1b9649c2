"""``tikf sweep``: a grid of network conditions for every task and instrument asked, every estimate scored; one
JSON and heatmaps; resumable; on a Dask cluster with ``--cluster`` (:mod:`tikf.sweep`, :mod:`tikf.cluster`)."""

from __future__ import annotations

import json
import sys
import time
from dataclasses import replace

from tikf import __version__
from tikf.errors import TikfError
from tikf.fileio import ensure_dir, write_text_atomic
from tikf_services.tools.trials import FAMILIES, Help, add_bag_flags, load_data, warn

DEFAULT_OUT = "tikf-out/sweep"


def grid_of(args):
    from tikf.sweep import Grid, parse_values

    fwd = {k: parse_values(getattr(args, k), "--" + k.replace("_", "-"), hi=1.0 if "loss" in k else 60_000.0)
           if getattr(args, k) else None for k in ("forward_delays_ms", "forward_jitters_ms", "forward_losses")}
    if args.profile != "two-way" and any(v is not None for v in fwd.values()):
        raise TikfError("--forward-*: the forward (command) link is impaired in the two-way profile only "
                        "(--profile two-way)")
    return Grid(parse_values(args.delays_ms, "--delays-ms"), parse_values(args.jitters_ms, "--jitters-ms"),
                parse_values(args.losses, "--losses", hi=1.0), **fwd)


def _trials(args, task: str) -> list:
    res = load_data(args.data, task, args)
    if not res.trials and len(res.errors) == 1:
        raise res.errors[0]
    for err in res.errors:
        warn(f"skipped a bad file: {err}")
    trials = res.trials
    if args.trials:
        want = set(args.trials.split(","))
        trials = [t for t in trials if t.name in want]
    if not trials:
        raise TikfError(f"--data {args.data}: no usable {task} trials" + (" of --trials" if args.trials else ""))
    if args.duration_s:
        n = max(2, int(round(args.duration_s * trials[0].rate_hz)))
        trials = [replace(t, kin=t.kin[:n]) for t in trials]
    return trials


def jobs_of(args, grid) -> list:
    """One :class:`tikf.sweep.Job` per task: its trials, models (identified leave-one-user-out, or ``--model``),
    context and cells."""
    from tikf import sweep
    from tikf_services.tools.reproduce import models_for

    jobs = []
    for task in args.tasks.split(","):
        trials = _trials(args, task)
        models, info = models_for(trials, args.arm, args.family, args.model)
        ctx = sweep.context(task, trials, info, args.profile, args.schedule, args.tick_phase, args.robot_phase,
                            args.arm, models)
        digest = sweep._digest(ctx)
        sh = sweep.Shared(trials, models, args.seeds, args.seed, args.schedule, args.profile, args.tick_phase,
                          args.robot_phase, args.arm, digest, task)
        cells = [(sweep.cell_key(digest, b, f, args.seed, args.seeds), b, f) for b, f in grid.cells()]
        jobs.append(sweep.Job(sh, cells))
    return jobs


def _check(args) -> None:
    if not 1 <= args.seeds <= 10_000:
        raise TikfError(f"--seeds {args.seeds}: must be between 1 and 10000")
    if not 0 <= args.robot_phase <= args.tick_phase < 1:
        raise TikfError(f"--robot-phase {args.robot_phase:g} / --tick-phase {args.tick_phase:g}: need 0 ≤ robot phase "
                        "≤ tick phase < 1")
    if args.workers < 1:
        raise TikfError(f"--workers {args.workers}: must be at least 1")
    if args.duration_s is not None and args.duration_s <= 0:
        raise TikfError(f"--duration-s {args.duration_s:g}: must be positive")
    if not args.data:
        raise TikfError("sweep: --data DIR (a JIGSAWS root, or ROS 2 bags) is needed")


def cmd_sweep(args) -> int:
    from tikf.sweep import one_blas_thread

    # one BLAS thread for everything (identification included): the numbers then do not depend on the threads BLAS
    # would use here (OpenBLAS' threaded reductions change the last bits), and equal a Dask worker's
    with one_blas_thread():
        return _sweep(args)


def _sweep(args) -> int:
    from tikf import sweep

    _check(args)
    grid = grid_of(args)
    if args.cluster:
        from tikf.cluster import parse

        parse(args.cluster)  # a bad address is one line before any work
    out = ensure_dir(args.out, "--out")
    t0 = time.perf_counter()
    sweep.warm_in_child()  # every process of the sweep then loads the same compiled kernels (tikf.sweep.warm_kernels)
    jobs = jobs_of(args, grid)
    store = sweep.CellStore.open(out / "cells.jsonl")
    for note in store.notes:
        warn(note)
    total = sum(len(j.cells) for j in jobs)
    todo = sum(1 for j in jobs for c in j.cells if c[0] not in store.cells)
    prep = time.perf_counter() - t0
    print(f"tikf sweep: {len(jobs)} task(s) × {len(grid.cells())} cells ({total} in all; {total - todo} already in "
          f"{store.path}, {todo} to compute), {args.seeds} seeds, base seed {args.seed}, profile {args.profile}"
          + (f", on {args.cluster}" if args.cluster else f", here ({args.workers} thread(s) per cell)"),
          file=sys.stderr, flush=True)
    from tqdm import tqdm

    bar = tqdm(total=todo, unit="cell", desc="sweep", disable=not sys.stderr.isatty() and not args.progress)
    t1 = time.perf_counter()
    try:
        if args.cluster:
            from tikf.cluster import connect

            with connect(args.cluster) as client:
                computed = sweep.run(jobs, store, client=client, progress=bar.update)
        else:
            computed = sweep.run(jobs, store, workers=args.workers, progress=bar.update)
    finally:
        bar.close()
    seconds = time.perf_counter() - t1
    meta = {"tikf": __version__, "command": "sweep", "profile": args.profile, "schedule": args.schedule,
            "tick_phase": args.tick_phase, "robot_phase": args.robot_phase, "seed": args.seed, "seeds": args.seeds,
            "arm": args.arm, "family": args.family, "model_file": args.model, "data": str(args.data),
            "duration_s": args.duration_s}
    doc = sweep.document(jobs, store, grid, meta)
    write_text_atomic(out / "sweep.json", json.dumps(doc, indent=1, sort_keys=True) + "\n", "--out")
    figs = [] if args.no_heatmaps else sweep.heatmaps(doc, out / "heatmaps")
    run = {"computed": computed, "stored_before": total - todo, "cells": total, "seconds": round(seconds, 3),
           "seconds_setup": round(prep, 3), "cluster": args.cluster, "workers": args.workers,
           "per_cell_s": round(seconds / computed, 4) if computed else None}
    write_text_atomic(out / "sweep-run.json", json.dumps(run, indent=1) + "\n", "--out")
    print(f"tikf sweep: {computed} cell(s) computed in {seconds:.1f} s (setup {prep:.1f} s), {total - todo} reused; "
          f"{out / 'sweep.json'}" + (f"; heatmaps in {out / 'heatmaps'} ({len(figs)})" if figs else ""))
    return 0


def add_sweep_command(sub) -> None:
    s = sub.add_parser("sweep", help="a grid of delay × jitter × loss (per link in two-way): every estimator, task "
                       "and instrument; one JSON and heatmaps; resumable; --cluster runs the cells on Dask",
                       formatter_class=Help)
    s.add_argument("--data", metavar="DIR", help="JIGSAWS root, or a ROS 2 bag or folder of bags")
    s.add_argument("--tasks", default="Suturing", help="comma-separated tasks")
    s.add_argument("--trials", default=None, metavar="NAME,…", help="only these trials")
    s.add_argument("--duration-s", type=float, default=None, help="cut every trial to its first S seconds")
    s.add_argument("--arm", default="both", choices=("right", "left", "both"), help="the instruments (both: every "
                   "instrument the data has)")
    s.add_argument("--profile", default="two-way", choices=("paper", "two-way"),
                   help="paper: only the feedback delayed; two-way: commands too")
    s.add_argument("--delays-ms", default="0,50,100,150,200", help="the feedback link's delays (a,b,c or "
                   "start:stop:step)")
    s.add_argument("--jitters-ms", default="0", help="its jitters")
    s.add_argument("--losses", default="0,0.05,0.1,0.2,0.3", help="its loss probabilities")
    s.add_argument("--forward-delays-ms", default=None, help="two-way: the command link's own delays (default: each "
                   "cell's feedback condition on both links)")
    s.add_argument("--forward-jitters-ms", default=None, help="two-way: the command link's jitters")
    s.add_argument("--forward-losses", default=None, help="two-way: the command link's losses")
    s.add_argument("--family", default="ss", choices=FAMILIES, help="model family when identifying")
    s.add_argument("--model", metavar="MODEL.json", default=None, help="one model (default: identify "
                   "leave-one-user-out)")
    s.add_argument("--seeds", type=int, default=5, help="network seeds per trial and cell")
    s.add_argument("--seed", type=int, default=0, help="base seed of every random draw (reported)")
    s.add_argument("--schedule", default="packet", choices=("packet", "paper"), help="packet: each sample a packet; "
                   "paper: Algorithm 1's per-tick index draw")
    s.add_argument("--tick-phase", type=float, default=0.0, help="the estimator's tick, a fraction of a period after "
                   "each sample")
    s.add_argument("--robot-phase", type=float, default=0.0, help="the robot's tick (≤ --tick-phase)")
    s.add_argument("--cluster", metavar="ADDRESS", default=None, help="run the cells on Dask: local:N (N worker "
                   "processes here) or a scheduler, tcp://HOST:8786")
    s.add_argument("--workers", type=int, default=1, help="without --cluster: threads per cell")
    s.add_argument("--out", default=DEFAULT_OUT, help="folder: cells.jsonl (the cells as they finish), sweep.json, "
                   "heatmaps/")
    s.add_argument("--no-heatmaps", action="store_true", help="write the JSON only")
    s.add_argument("--progress", action="store_true", help="a progress bar also when stderr is not a terminal")
    add_bag_flags(s)
    s.set_defaults(func=cmd_sweep, rate_hz=None)
