"""The offline subcommands of ``tikf``: ``reproduce``, ``sysid``, ``synth`` and ``bench``, each a thin layer that
parses its flags and calls the library."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tikf import __version__
from tikf.errors import TikfError

DEFAULT_OUT = "tikf-out"


def _warn(msg: str) -> None:
    print(f"tikf: {msg}", file=sys.stderr)


# ---------------------------------------------------------------------------------------------- data
def _add_data_flags(p: argparse.ArgumentParser, arms=("right", "left")) -> None:
    p.add_argument("--data", metavar="DIR", help="JIGSAWS root or task folder (default: the embedded "
                   "synthetic dataset)")
    p.add_argument("--task", default=None, help="task to use (default: Suturing with --data)")
    p.add_argument("--users", default=None, help="users to use, e.g. BCDEF (default: all)")
    p.add_argument("--skill", default=None, choices=("N", "I", "E"), help="only trials of this skill level")
    p.add_argument("--arm", default="right", choices=arms, help="instrument (PSM) to estimate")
    p.add_argument("--rate-hz", type=float, default=None, help="resample trials to this rate (e.g. 1000)")
    p.add_argument("--data-seed", type=int, default=0, help="seed of the synthetic dataset")


def load_trials(args) -> list:
    """Trials from ``--data`` (reporting files that failed) or the synthetic generator; resampled."""
    from tikf.data.resample import resample

    if args.data:
        from tikf.data.jigsaws import load_dataset

        task = args.task or "Suturing"
        res = load_dataset(args.data, task=task, users=args.users, skill=args.skill)
        for err in res.errors:
            _warn(f"skipped a bad file: {err}")
        trials = res.trials
        if not trials:
            raise TikfError(f"--data {args.data}: no usable {task} trials"
                            + (f" for users {args.users}" if args.users else ""))
    else:
        from tikf.data.synthetic import generate_dataset

        trials = generate_dataset(seed=args.data_seed, users=args.users or "BCDEF")
    if args.rate_hz and any(abs(t.rate_hz - args.rate_hz) > 1e-9 for t in trials):
        if args.rate_hz <= 0 or args.rate_hz > 20_000:
            raise TikfError(f"--rate-hz {args.rate_hz:g}: must be in (0, 20000]")
        trials = [resample(t, args.rate_hz) for t in trials]
    return trials


# ----------------------------------------------------------------------------------------- reproduce
def cmd_reproduce(args) -> int:
    from tikf.evaluate import evaluate, format_table
    from tikf.model import StateSpaceModel
    from tikf.network import load_conditions
    from tikf.plots import plot_conditions, plot_example
    from tikf.sysid import loo_models

    if args.seeds < 1 or args.seeds > 10_000:
        raise TikfError(f"--seeds {args.seeds}: must be between 1 and 10000")
    if not 0 <= args.robot_phase <= args.tick_phase < 1:
        raise TikfError(f"--robot-phase {args.robot_phase:g} / --tick-phase {args.tick_phase:g}: need 0 ≤ robot phase "
                        "≤ tick phase < 1 (fractions of a period)")
    conditions = load_conditions(args.conditions)
    trials = load_trials(args)
    if args.model:
        model = StateSpaceModel.load(args.model)
        models = model
        model_info = {"file": args.model, "family": model.family, "training_trials": model.training_trials}
    else:
        per_user = loo_models(trials, arm=args.arm, family=args.family)
        models = lambda t: per_user[t.user]  # noqa: E731
        any_model = next(iter(per_user.values()))
        model_info = {"leave_one_user_out": True, "family": any_model.family, "inputs": any_model.inputs,
                      "users": sorted(per_user)}
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    example = min(trials, key=lambda t: t.name).name
    ev = evaluate(models, trials, conditions, n_seeds=args.seeds, base_seed=args.seed, schedule=args.schedule,
                  profile=args.profile, progress=not args.json and sys.stderr.isatty(), keep_example=example,
                  tick_phase=args.tick_phase, robot_phase=args.robot_phase)
    fig = out_dir / "reproduce.png"
    shown = plot_example(ev, fig)
    fig_conditions = out_dir / "conditions.png"
    plot_conditions(ev, fig_conditions)
    doc = {"tikf": __version__, "command": "reproduce", "seed": args.seed, "seeds": args.seeds,
           "schedule": args.schedule, "profile": args.profile, "conditions_set": args.conditions,
           "tick_phase": args.tick_phase, "robot_phase": args.robot_phase,
           "estimator_side": "surgeon (master local, PSM feedback delayed)",
           "data": {"source": args.data or f"synthetic(seed={args.data_seed})", "task": trials[0].task,
                    "arm": args.arm, "rate_hz": trials[0].rate_hz, "trials": [t.name for t in trials]},
           "model": model_info, "history_steps": ev.history, "seconds": round(ev.seconds, 3),
           "figure": str(fig), "figure_condition": shown,
           "figure_conditions": str(fig_conditions), "conditions": ev.summary()}
    (out_dir / "reproduce.json").write_text(json.dumps(doc, indent=1) + "\n")
    if args.json:
        print(json.dumps(doc, indent=1))
    else:
        print(f"tikf reproduce: {len(trials)} trials ({doc['data']['source']}, {trials[0].task}, PSM {args.arm}) × "
              f"{len(conditions)} conditions × {args.seeds} seeds, base seed {args.seed}, "
              f"schedule {args.schedule}, profile {args.profile}, ticks at phase {args.tick_phase:g} (robot "
              f"{args.robot_phase:g}); the estimator sits at the surgeon side")
        print(f"model: {model_info}")
        print(format_table(ev))
        print(f"{len(ev.runs)} runs in {ev.seconds:.1f} s; figures {fig} (condition {shown}), {fig_conditions}; "
              f"JSON {out_dir / 'reproduce.json'}")
    return 0


# --------------------------------------------------------------------------------------------- sysid
def cmd_sysid(args) -> int:
    from tikf.sysid import run_sysid

    trials = load_trials(args)
    test_users = args.test_users or None
    report, model = run_sysid(trials, arm=args.arm, families=tuple(args.families.split(",")),
                              test_users=test_users, export_family=args.export)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    model.save(out)
    fig = out.with_suffix(".png")
    from tikf.plots import plot_comparison
    from tikf.sysid import report_table

    plot_comparison(report, fig)
    if args.json:
        print(json.dumps({"report": report, "model": str(out), "figure": str(fig)}, indent=1, default=str))
    else:
        print(report_table(report))
        print(f"model ({model.family}) -> {out}; figure -> {fig}")
    return 0


# --------------------------------------------------------------------------------------------- synth
def cmd_synth(args) -> int:
    from tikf.data.synthetic import generate_dataset, write_dataset

    if args.trials_per_user < 1 or args.duration_s <= 0:
        raise TikfError("--trials-per-user must be ≥ 1 and --duration-s > 0")
    trials = generate_dataset(seed=args.seed, users=args.users, trials_per_user=args.trials_per_user,
                              duration_s=args.duration_s, rate_hz=args.rate_hz)
    write_dataset(args.out, trials)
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


def cmd_bench(args) -> int:
    root = Path(__file__).resolve().parents[3]  # the source checkout, for an editable install
    if not (root / "benchmarks" / "suite.py").is_file():
        raise TikfError(f"bench: no source checkout beside this tikf ({root} holds no benchmarks/): the "
                        "benchmarks are not part of the installed package; clone the repository, "
                        "`pip install -e .` in it and run `tikf bench` there")
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    from benchmarks.suite import run

    return run(args)


def add_commands(sub) -> None:
    """The offline subcommands (reproduce, sysid, synth, bench) on the ``tikf`` parser's subparsers."""
    r = sub.add_parser("reproduce", help="the paper's Table I and the two-way loop: tikf (now and commanded), "
                       "paper, zoh and the dead reckoner under network conditions, on identical draws")
    _add_data_flags(r)
    r.add_argument("--model", metavar="MODEL.json", help="model to use (default: identify leave-one-user-out)")
    r.add_argument("--family", default="ss", help="model family when identifying (default ss: the exportable family "
                   "`tikf sysid` ranks first)")
    r.add_argument("--conditions", default="table1",
                   help="table1 | table1-wan | bursty | FILE.json (a JSON list of conditions)")
    r.add_argument("--seeds", type=int, default=20, help="network seeds per trial and condition")
    r.add_argument("--seed", type=int, default=0, help="base seed of every random draw (reported)")
    r.add_argument("--schedule", default="packet", choices=("packet", "paper"),
                   help="packet: each sample delayed/lost as a packet (live pipeline); paper: Algorithm 1's "
                   "per-tick index draw")
    r.add_argument("--profile", default="paper", choices=("paper", "two-way"),
                   help="paper: a perfect forward link, only the feedback delayed (the paper's experiment); two-way: "
                   "commands and feedback both impaired with the condition, independent seeds")
    r.add_argument("--tick-phase", type=float, default=0.0, help="the estimator ticks at this fraction of each "
                   "period after the sample instant (default 0: scored honestly at the instant; 0.5 with --schedule "
                   "paper is the paper's schedule)")
    r.add_argument("--robot-phase", type=float, default=0.0, help="the robot executes commands at this fraction of "
                   "each period (≤ --tick-phase)")
    r.add_argument("--out", default=DEFAULT_OUT, help="folder for the figure and JSON")
    r.add_argument("--json", action="store_true", help="print one JSON document")
    r.set_defaults(func=cmd_reproduce)

    s = sub.add_parser("sysid", help="identify MTM→PSM models, compare families, export the filter model")
    _add_data_flags(s, arms=("right", "left", "both"))
    s.add_argument("--families", default="narx,arx,tf,ss")
    s.add_argument("--export", default=None, help="family to export (default: best exportable)")
    s.add_argument("--test-users", default=None, help="also report this train/test split, e.g. F")
    s.add_argument("--out", default=f"{DEFAULT_OUT}/model.json", metavar="MODEL.json")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_sysid)

    g = sub.add_parser("synth", help="write a synthetic dataset in the JIGSAWS layout")
    g.add_argument("--out", required=True, metavar="DIR")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--users", default="BCDEF")
    g.add_argument("--trials-per-user", type=int, default=3)
    g.add_argument("--duration-s", type=float, default=60.0)
    g.add_argument("--rate-hz", type=float, default=30.0)
    g.set_defaults(func=cmd_synth)

    b = sub.add_parser("bench", help=BENCH_HELP)
    add_bench_arguments(b)
    b.set_defaults(func=cmd_bench)

