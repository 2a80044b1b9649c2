"""The offline subcommands of ``tikf``: ``sysid``, ``synth`` and ``bench`` (``reproduce`` and ``results`` are in
:mod:`.reproduce`), each a thin layer that parses its flags and calls the library."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tikf.errors import TikfError
from tikf.fileio import ensure_dir, ensure_parent, write_text_atomic
from tikf_services.tools.trials import EXPORTABLE, FAMILIES, Help, add_data_flags, load_trials

DEFAULT_OUT = "tikf-out"


def _warn(msg: str) -> None:
    print(f"tikf: {msg}", file=sys.stderr)


# --------------------------------------------------------------------------------------------- sysid
def cmd_sysid(args) -> int:
    from tikf.sysid import run_sysid

    ensure_parent(args.out, "--out")  # before the work
    trials = load_trials(args)
    test_users = args.test_users or None
    report, model = run_sysid(trials, arm=args.arm, families=tuple(args.families.split(",")),
                              test_users=test_users, export_family=args.export, pose=args.pose)
    for w in report["warnings"]:
        _warn(w)
    out = write_text_atomic(args.out, model.to_json() + "\n", "--out")
    fig, fig_pose = out.with_suffix(".png"), out.with_name(f"{out.stem}-pose.png")
    from tikf.plots import plot_comparison, plot_pose
    from tikf.sysid import report_table

    plot_comparison(report, fig)
    if not plot_pose(report, fig_pose):
        fig_pose = None
    if args.json:
        print(json.dumps({"report": report, "model": str(out), "figure": str(fig),
                          "figure_pose": fig_pose and str(fig_pose)}, indent=1, default=str))
    else:
        print(report_table(report))
        print(f"model ({model.schema_}: {model.description}) -> {out}; figures -> {fig}"
              + (f", {fig_pose}" if fig_pose else ""))
    return 0


# --------------------------------------------------------------------------------------------- synth
def cmd_synth(args) -> int:
    from tikf.data.synthetic import generate_dataset, write_dataset

    if args.trials_per_user < 1 or args.duration_s <= 0:
        raise TikfError("--trials-per-user must be ≥ 1 and --duration-s > 0")
    trials = generate_dataset(seed=args.seed, users=args.users, trials_per_user=args.trials_per_user,
                              duration_s=args.duration_s, rate_hz=args.rate_hz)
    write_dataset(ensure_dir(args.out, "--out"), trials)
    print(f"wrote {len(trials)} synthetic trials (seed {args.seed}) to {args.out}")
    return 0


# --------------------------------------------------------------------------------------------- bench
BENCH_HELP = ("benchmarks: filter step and offline Monte Carlo vs filterpy (ratios from one run), then the live "
              "pipeline at 30 Hz and 1 kHz and sessions per estimator (--no-live skips those); from a source checkout")


def add_bench_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of ``tikf bench`` (and ``python benchmarks/run.py``)."""
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.add_argument("--seeds", type=int, default=None, help="network seeds per trial and condition (default 20; "
                   "3 with --quick)")
    p.add_argument("--data", metavar="DIR", default=None, help="JIGSAWS root (default: ../shared/jigsaws beside "
                   "the project, else the synthetic dataset)")
    p.add_argument("--no-live", action="store_true", help="skip the pipeline benchmarks (30 Hz latency, 1 kHz, "
                   "sessions per estimator: benchmarks/live.py, khz.py, sessions.py)")
    p.add_argument("--quick", action="store_true", help="smoke run: 3 seeds, fewer steps and repeats")


def bench_argv(args) -> list[str]:
    """The flags of parsed ``tikf bench`` arguments, for ``benchmarks/run.py``."""
    argv = [f for f, on in (("--json", args.json), ("--no-live", args.no_live), ("--quick", args.quick)) if on]
    for flag, value in (("--seeds", args.seeds), ("--data", args.data)):
        if value is not None:
            argv += [flag, str(value)]
    return argv


def cmd_bench(args) -> int:
    """``benchmarks/run.py`` of the source checkout beside this tikf, as a subprocess (the package never imports
    ``benchmarks``); its exit code."""
    import subprocess

    root = Path(__file__).resolve().parents[3]  # the source checkout, for an editable install
    script = root / "benchmarks" / "run.py"
    if not script.is_file():
        raise TikfError(f"bench: no source checkout beside this tikf ({root} holds no benchmarks/): the "
                        "benchmarks are not part of the installed package; clone the repository, "
                        "`pip install -e .` in it and run `tikf bench` there")
    return subprocess.run([sys.executable, str(script), *bench_argv(args)], cwd=root).returncode


# --------------------------------------------------------------------------------------------- learn
def cmd_learn(args) -> int:
    """Train the learned predictor leave-one-user-out (:mod:`tikf.estimators.learned`) and write its file."""
    from tikf.estimators import learned
    from tikf.network import load_conditions
    from tikf_services.tools.reproduce import models_for

    ensure_parent(args.out, "--out")  # before the work
    if args.max_rows < 1000:
        raise TikfError(f"--max-rows {args.max_rows}: at least 1000")
    if args.data and args.task and "," in args.task:  # several tasks: one file for all (still by held-out user)
        from tikf_services.tools.reproduce import _task_trials

        trials = [t for task in args.task.split(",") for t in _task_trials(args, task)]
    else:
        trials = load_trials(args)
    models, info = models_for(trials, args.arm, args.family, args.model)
    conds = [c for name in args.conditions.split(",") for c in load_conditions(name)]
    profiles = tuple(args.profiles.split(","))
    bad = [p for p in profiles if p not in ("paper", "two-way")]
    if bad:
        raise TikfError(f"--profiles {args.profiles}: {bad[0]!r} is not paper or two-way")
    f = learned.train(trials, models, conds, profiles, max_rows=args.max_rows)
    f.extra.update({"model": info, "source": args.data or f"synthetic(seed={args.data_seed})",
                    "conditions_sets": args.conditions})
    write_text_atomic(args.out, f.to_json() + "\n", "--out")
    per = {u: {"rows": m.rows, "alpha": m.alpha, "seconds": m.seconds, "users": list(m.users)}
           for u, m in [("all", f.all), *sorted(f.by_user.items())]}
    doc = {"file": str(args.out), "schema": learned.SCHEMA, "trials": len(trials), "conditions": len(conds),
           "profiles": list(profiles), "rows_seconds": f.extra["rows_seconds"], "models": per}
    if args.json:
        print(json.dumps(doc, indent=1))
        return 0
    print(f"tikf learn: {len(trials)} trials × {len(conds)} conditions × {len(profiles)} profiles, training rows "
          f"made in {f.extra['rows_seconds']:.1f} s (stride {f.extra['stride']})")
    for u, m in per.items():
        held = "every user" if u == "all" else f"held-out user {u}"
        print(f"  {held}: trained on {''.join(m['users'])}, {m['rows']:,} rows, alpha {m['alpha']:g}, "
              f"{m['seconds']:.2f} s")
    print(f"-> {args.out} ({learned.SCHEMA}; JSON arrays, no pickle)")
    return 0


def add_commands(sub) -> None:
    """The offline subcommands (reproduce, results, sysid, synth, bench) on the ``tikf`` parser's subparsers."""
    from tikf_services.tools.convert import add_convert_command
    from tikf_services.tools.reproduce import add_reproduce_commands

    add_reproduce_commands(sub)
    add_convert_command(sub)
    from tikf_services.tools.sweep import add_sweep_command

    add_sweep_command(sub)

    s = sub.add_parser("sysid", help="identify how each instrument (position, orientation, jaw) follows its master, "
                       "compare families, export the model file (tikf.model/2)", formatter_class=Help)
    add_data_flags(s, arms=("right", "left", "both"), arm="both")
    s.add_argument("--families", default=",".join(FAMILIES), metavar="FAMILY,…",
                   help=f"the position families to compare, comma-separated, of {', '.join(FAMILIES)}")
    s.add_argument("--export", default=None, choices=EXPORTABLE, help="position family to export (default: the best "
                   "exportable one)")
    s.add_argument("--test-users", default=None, help="also report this train/test split, e.g. F")
    s.add_argument("--pose", default="auto", choices=("auto", "require", "off"),
                   help="orientation and jaw maps: auto (trials without usable rotation or grip columns are left out, "
                   "an instrument with none left is exported position-only, each said on stderr), require (fail "
                   "instead), off (positions only)")
    s.add_argument("--out", default=f"{DEFAULT_OUT}/model.json", metavar="MODEL.json",
                   help="the exported model; its figures beside it as MODEL.png and MODEL-pose.png")
    s.add_argument("--json", action="store_true", help="print one JSON document")
    s.set_defaults(func=cmd_sysid)

    g = sub.add_parser("synth", help="write a synthetic dataset in the JIGSAWS layout", formatter_class=Help)
    g.add_argument("--out", required=True, metavar="DIR", help="the dataset's root folder (made if need be)")
    g.add_argument("--seed", type=int, default=0, help="seed of the generator")
    g.add_argument("--users", default="BCDEF", help="one trial set per user letter")
    g.add_argument("--trials-per-user", type=int, default=3, help="trials per user")
    g.add_argument("--duration-s", type=float, default=60.0, help="length of each trial, seconds")
    g.add_argument("--rate-hz", type=float, default=30.0, help="sample rate")
    g.set_defaults(func=cmd_synth)

    ln = sub.add_parser("learn", help="train the learned predictor (a ridge regression, scikit-learn) "
                        "leave-one-user-out and write its file (tikf.learned/1, JSON: no pickle)", formatter_class=Help)
    add_data_flags(ln, arms=("right", "left", "both"), arm="both")
    ln.add_argument("--family", default="ss", choices=FAMILIES, help="model family identified for each trial's "
                    "master pairing")
    ln.add_argument("--model", metavar="MODEL.json", help="model whose pairing to use (default: identify "
                    "leave-one-user-out)")
    ln.add_argument("--conditions", default="table1,table1-wan,bursty", help="condition sets of the training runs, "
                    "comma-separated")
    ln.add_argument("--profiles", default="paper,two-way", help="profiles of the training runs, comma-separated")
    ln.add_argument("--max-rows", type=int, default=300_000, help="training rows per model at most (ticks "
                    "subsampled evenly)")
    ln.add_argument("--out", default=f"{DEFAULT_OUT}/learned.json", metavar="FILE.json", help="the file written")
    ln.add_argument("--json", action="store_true", help="print one JSON document")
    ln.set_defaults(func=cmd_learn)

    b = sub.add_parser("bench", help=BENCH_HELP, formatter_class=Help)
    add_bench_arguments(b)
    b.set_defaults(func=cmd_bench)

