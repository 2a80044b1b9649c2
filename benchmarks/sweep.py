"""The speed-up of ``tikf sweep --cluster local:2`` over one process, and the cluster's overhead per cell.

    python benchmarks/sweep.py [--data ../shared/jigsaws] [--seeds 2] [--duration-s 30] [--repeats 1]

The same sweep (Suturing, every trial cut to its first ``--duration-s``, 4 delays × 3 losses, two-way, both
instruments) computed: in this process with one thread; in this process with two threads per cell (the trials of a
cell in parallel, as ``tikf sweep --workers 2``); on a LocalCluster of 2 worker processes (``--cluster local:2``),
new workers for each timing (restarted), the cluster's start timed apart. Models identified once, before any timing.
Every way gives the same document (checked). Overhead per cell: the workers' wall time beyond half the one-thread
time, (2 × T_cluster − T_1) / cells, and their CPU time on the cells beyond this process's; beside it the round trip
of an empty task. The load average before and after says whether the machine was shared. Prints one table;
``--json`` one document.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _jobs(data: str | None, seeds: int, duration_s: float):
    from tikf import sweep
    from tikf.data.jigsaws import load_dataset
    from tikf.data.synthetic import generate_dataset
    from tikf_services.tools.reproduce import models_for

    if data and Path(data).is_dir():
        trials, source = load_dataset(data, task="Suturing").trials, f"{data} (Suturing)"
    else:
        trials, source = generate_dataset(seed=0), "synthetic (seed 0)"
    n = int(round(duration_s * trials[0].rate_hz))
    trials = [replace(t, kin=t.kin[:n]) for t in trials]
    models, info = models_for(trials, "both", "ss")
    ctx = sweep.context("Suturing", trials, info, "two-way", "packet", 0.0, 0.0, "both")
    digest = sweep._digest(ctx)
    sh = sweep.Shared(trials, models, seeds, 0, "packet", "two-way", 0.0, 0.0, "both", digest, "Suturing")
    grid = sweep.Grid((0.0, 100.0, 200.0, 300.0), (20.0,), (0.0, 0.1, 0.3))
    cells = [(sweep.cell_key(digest, b, f, 0, seeds), b, f) for b, f in grid.cells()]
    return [sweep.Job(sh, cells)], grid, source, len(trials)


def _once(jobs, grid, workers=1) -> tuple[float, float, str]:
    """(wall s, CPU s of this process, document) of the sweep here."""
    from tikf import sweep

    with tempfile.TemporaryDirectory() as d:
        store = sweep.CellStore.open(Path(d) / "cells.jsonl")
        sweep._PREPARED.clear()
        t0, c0 = time.perf_counter(), time.process_time()
        sweep.run(jobs, store, workers=workers)
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        doc = json.dumps(sweep.document(jobs, store, grid, {}), sort_keys=True)
    return dt, cpu, doc


def _timed_cell(sh, key, backward, forward):
    """A cell on a worker, with the CPU seconds its worker spent on it."""
    from tikf import sweep

    c0 = time.process_time()
    rec = sweep._remote_cell(sh, key, backward, forward)
    return rec, time.process_time() - c0


def _on_cluster(client, jobs, grid) -> tuple[float, float, str]:
    """(wall s, the workers' CPU s on the cells, document) of the sweep on ``client``'s cluster (its workers new)."""
    from tikf import cluster, sweep

    client.restart()  # new worker processes: each prepares its trials afresh, as in a sweep of its own
    job = jobs[0]
    items = [(key, (key, sweep._params(b) | {"name": b.name}, None)) for key, b, _f in job.cells]
    cpu = []
    with tempfile.TemporaryDirectory() as d:
        store = sweep.CellStore.open(Path(d) / "cells.jsonl")
        t0 = time.perf_counter()
        cluster.run(client, _timed_cell, job.shared, items, lambda k, r: (store.add(r[0]), cpu.append(r[1])),
                    prefix="cell-bench")
        dt = time.perf_counter() - t0
        doc = json.dumps(sweep.document(jobs, store, grid, {}), sort_keys=True)
    return dt, sum(cpu), doc


def _noop(_shared, i):
    return i


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "jigsaws"), help="JIGSAWS root (else synthetic)")
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--duration-s", type=float, default=30.0)
    p.add_argument("--repeats", type=int, default=1, help="timings per way (the best is kept)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)

    from tikf import cluster
    from tikf.sweep import warm_in_child

    warm = warm_in_child()  # this process and the workers load the same kernels from numba's cache
    t0 = time.perf_counter()
    jobs, grid, source, n_trials = _jobs(args.data, args.seeds, args.duration_s)
    setup = time.perf_counter() - t0
    n_cells = len(jobs[0].cells)
    load0 = os.getloadavg()[0]
    best = lambda f: min((f() for _ in range(args.repeats)), key=lambda r: r[0])  # noqa: E731
    t1, c1, doc1 = best(lambda: _once(jobs, grid, workers=1))
    t2, _c2, doc2 = best(lambda: _once(jobs, grid, workers=2))
    t_start = time.perf_counter()
    with cluster.connect("local:2") as client:
        started = time.perf_counter() - t_start
        tc, cc, docc = best(lambda: _on_cluster(client, jobs, grid))
        n_noop = 40
        t_n = time.perf_counter()
        cluster.run(client, _noop, None, [(f"noop{i}", (i,)) for i in range(n_noop)], lambda *_: None,
                    prefix="bench")
        noop_ms = 1e3 * (time.perf_counter() - t_n) / n_noop
    load1 = os.getloadavg()[0]
    same = doc1 == doc2 == docc
    res = {"source": source, "trials": n_trials, "duration_s": args.duration_s, "seeds": args.seeds,
           "cells": n_cells, "runs": n_cells * n_trials * args.seeds, "cpus": os.cpu_count(),
           "load_before": load0, "load_after": load1, "warm_s": round(warm, 2), "setup_s": round(setup, 2),
           "one_process_1_thread_s": round(t1, 3), "one_process_1_thread_cpu_s": round(c1, 3),
           "one_process_2_threads_s": round(t2, 3), "local2_s": round(tc, 3), "local2_workers_cpu_s": round(cc, 3),
           "local2_start_s": round(started, 2), "speedup_vs_1_thread": round(t1 / tc, 3),
           "speedup_vs_2_threads": round(t2 / tc, 3), "speedup_incl_start": round(t1 / (tc + started), 3),
           "overhead_per_cell_wall_ms": round(1e3 * (2 * tc - t1) / n_cells, 1),
           "overhead_per_cell_cpu_ms": round(1e3 * (cc - c1) / n_cells, 1), "empty_task_ms": round(noop_ms, 2),
           "identical": same}
    if args.json:
        print(json.dumps(res, indent=1))
    else:
        print(f"tikf sweep on {source}: {n_trials} trials × {args.duration_s:g} s, {n_cells} cells × {args.seeds} "
              f"seeds = {res['runs']} runs (two-way, both instruments); {res['cpus']} CPUs, load average "
              f"{load0:.1f} before, {load1:.1f} after")
        print(f"  one process, 1 thread            {t1:8.2f} s   (CPU {c1:.2f} s)")
        print(f"  one process, 2 threads per cell  {t2:8.2f} s   ({t1 / t2:.2f}× the 1-thread run)")
        print(f"  --cluster local:2                {tc:8.2f} s   speed-up {t1 / tc:.2f}× over 1 thread, {t2 / tc:.2f}× "
              f"over 2 threads (workers' CPU on the cells {cc:.2f} s); the cluster's start {started:.1f} s apart "
              f"({t1 / (tc + started):.2f}× with it)")
        print(f"  overhead per cell on the cluster {res['overhead_per_cell_wall_ms']:8.1f} ms of worker wall time "
              f"((2·T_cluster − T_1) / cells), {res['overhead_per_cell_cpu_ms']:.1f} ms of CPU (the workers' CPU on "
              f"the cells beyond this process's, per cell); an empty task's round trip {noop_ms:.1f} ms")
        print(f"  the same document every way: {'yes' if same else 'NO'}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
