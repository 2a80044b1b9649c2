"""``tikf reproduce`` (one task and arm under a set of conditions, one profile) and ``tikf results`` (every task,
arm, profile and condition set, with a markdown summary): the paper's Table I and the two-way loop, every estimator
on identical draws, leave-one-user-out by default."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tikf import __version__
from tikf.errors import TikfError
from tikf.fileio import ensure_dir, write_text_atomic
from tikf_services.tools.trials import FAMILIES, Help, add_data_flags, load_trials

DEFAULT_OUT = "tikf-out"
TASKS = ("Suturing", "Knot_Tying", "Needle_Passing")


def _check(args) -> None:
    if args.seeds < 1 or args.seeds > 10_000:
        raise TikfError(f"--seeds {args.seeds}: must be between 1 and 10000")
    if not 0 <= args.robot_phase <= args.tick_phase < 1:
        raise TikfError(f"--robot-phase {args.robot_phase:g} / --tick-phase {args.tick_phase:g}: need 0 ≤ robot phase "
                        "≤ tick phase < 1 (fractions of a period)")


def models_for(trials, arm: str, family: str, model_file: str | None = None):
    """(model or per-trial function, what it is): one model file, or leave-one-user-out identification."""
    from tikf.model import load_model
    from tikf.sysid import loo_models

    if model_file:
        model = load_model(model_file, arm)  # tikf.model/2 (this arm's instrument) or /1
        return model, {"file": model_file, "family": model.family, "training_trials": model.training_trials}
    per_user = loo_models(trials, arm=arm, family=family)
    any_model = next(iter(per_user.values()))
    return (lambda t: per_user[t.user]), {"leave_one_user_out": True, "family": any_model.family,
                                          "inputs": any_model.inputs, "users": sorted(per_user)}


def reproduce(trials, models, model_info: dict, conditions: str, profile: str, args, out_dir: Path,
              source: str, progress: bool = False):
    """Evaluate, draw the two figures, write ``reproduce.json`` into ``out_dir``; (its document, the evaluation)."""
    from tikf.evaluate import evaluate
    from tikf.network import load_conditions
    from tikf.plots import plot_conditions, plot_example

    conds = load_conditions(conditions)
    ensure_dir(out_dir, "--out")
    example = min(trials, key=lambda t: t.name).name
    ev = evaluate(models, trials, conds, n_seeds=args.seeds, base_seed=args.seed, schedule=args.schedule,
                  profile=profile, progress=progress, keep_example=example, tick_phase=args.tick_phase,
                  robot_phase=args.robot_phase)
    fig, fig_conditions = out_dir / "reproduce.png", out_dir / "conditions.png"
    shown = plot_example(ev, fig)
    plot_conditions(ev, fig_conditions)
    doc = {"tikf": __version__, "command": "reproduce", "seed": args.seed, "seeds": args.seeds,
           "schedule": args.schedule, "profile": profile, "conditions_set": conditions,
           "tick_phase": args.tick_phase, "robot_phase": args.robot_phase,
           "estimator_side": "surgeon (master local, PSM feedback delayed)",
           "data": {"source": source, "task": trials[0].task, "arm": args.arm, "rate_hz": trials[0].rate_hz,
                    "trials": [t.name for t in trials]},
           "model": model_info, "history_steps": ev.history, "seconds": round(ev.seconds, 3),
           "figure": str(fig), "figure_condition": shown, "figure_conditions": str(fig_conditions),
           "conditions": ev.summary()}
    write_text_atomic(out_dir / "reproduce.json", json.dumps(doc, indent=1) + "\n")
    return doc, ev


def cmd_reproduce(args) -> int:
    from tikf.evaluate import format_table

    _check(args)
    ensure_dir(args.out, "--out")  # before the work
    trials = load_trials(args)
    models, info = models_for(trials, args.arm, args.family, args.model)
    source = args.data or f"synthetic(seed={args.data_seed})"
    doc, ev = reproduce(trials, models, info, args.conditions, args.profile, args, Path(args.out), source,
                        progress=not args.json and sys.stderr.isatty())
    if args.json:
        print(json.dumps(doc, indent=1))
        return 0
    print(f"tikf reproduce: {len(trials)} trials ({source}, {trials[0].task}, PSM {args.arm}) × "
          f"{len(ev.conditions)} conditions × {args.seeds} seeds, base seed {args.seed}, schedule {args.schedule}, "
          f"profile {args.profile}, ticks at phase {args.tick_phase:g} (robot {args.robot_phase:g}); the estimator "
          "sits at the surgeon side")
    print(f"model: {info}")
    print(format_table(ev))
    print(f"{len(ev.runs)} runs in {ev.seconds:.1f} s; figures {doc['figure']} (condition {doc['figure_condition']}), "
          f"{doc['figure_conditions']}; JSON {Path(args.out) / 'reproduce.json'}")
    return 0


def _pct(x) -> str:
    return "–" if x is None else f"{100 * x:.1f}"


def summary_table(doc: dict) -> str:
    """One markdown table of a reproduce document: per condition tikf now (fit %, RMSE / max mm, ±2σ coverage), dr,
    zoh and paper (fit %, RMSE mm), tikf commanded (fit %, RMSE mm), and tikf's RMSE over zoh's and dr's."""
    head = ("| jitter ms | delay ms | loss | `tikf` now fit % | RMSE / max mm | ±2σ % | `dr` fit % / RMSE | "
            "`zoh` fit % / RMSE | `paper` fit % / RMSE | `tikf` commanded fit % / RMSE | tikf/zoh | tikf/dr |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]

    def rat(x) -> str:
        return "–" if x is None else f"{x:.2f}"

    for r in doc["conditions"]:
        t, ratio = r["tikf"], r["ratios"]

        def cell(f, r=r) -> str:
            return f"{r[f]['fit_pct']['mean']:.2f} / {r[f]['rmse_mm']:.2f}"

        lines.append(f"| {r['jitter_ms']:g} | {r['delay_ms']:g} | {r['loss']:.2f} | {t['fit_pct']['mean']:.2f} | "
                     f"{t['rmse_mm']:.2f} / {t['max_mm']:.1f} | {_pct(t.get('coverage_2sigma'))} | {cell('dr')} | "
                     f"{cell('zoh')} | {cell('paper')} | {cell('tikf_commanded')} | "
                     f"{rat(ratio['tikf_rmse_over_zoh'])} | {rat(ratio['tikf_rmse_over_dr'])} |")
    return "\n".join(lines)


def _span(values) -> str:
    v = [x for x in values if x is not None]
    if not v:
        return "–"
    lo, hi = f"{min(v):.2f}", f"{max(v):.2f}"
    return lo if lo == hi else f"{lo}–{hi}"


def overview(docs: list[dict]) -> str:
    """One markdown table over every run: per task, arm, profile and condition set, over its lossy conditions, the
    range of tikf's now fit % and RMSE, of its RMSE over zoh's and dr's, and of its ±2σ coverage (%)."""
    lines = ["| task | PSM | profile | conditions | `tikf` now fit % | RMSE mm | tikf/zoh RMSE | tikf/dr RMSE | "
             "±2σ coverage % | `tikf` commanded fit % |", "|---|---|---|---|---|---|---|---|---|---|"]
    for d in docs:
        rows = [r for r in d["conditions"] if r["loss"] > 0]
        cov = [None if r["tikf"].get("coverage_2sigma") is None else 100 * r["tikf"]["coverage_2sigma"] for r in rows]
        lines.append(f"| {d['data']['task']} | {d['data']['arm']} | {d['profile']} | {d['conditions_set']} | "
                     f"{_span(r['tikf']['fit_pct']['mean'] for r in rows)} | "
                     f"{_span(r['tikf']['rmse_mm'] for r in rows)} | "
                     f"{_span(r['ratios']['tikf_rmse_over_zoh'] for r in rows)} | "
                     f"{_span(r['ratios']['tikf_rmse_over_dr'] for r in rows)} | {_span(cov)} | "
                     f"{_span(r['tikf_commanded']['fit_pct']['mean'] for r in rows)} |")
    return "\n".join(lines)


def cmd_results(args) -> int:
    """Every task × arm × profile × condition set: one reproduce each (models identified once per task and arm),
    and ``summary.md`` with an overview table and a table per run (``--reuse``: runs already in ``--out`` with the
    same seeds and phases are read, not run again)."""
    from tikf.data.jigsaws import load_dataset

    _check(args)
    if not args.data:
        raise TikfError("results: --data DIR (a JIGSAWS root) is needed")
    out = ensure_dir(args.out, "--out")  # before the work
    parts, docs = [], []
    for task in args.tasks.split(","):
        res = load_dataset(args.data, task=task)
        for err in res.errors:
            print(f"tikf: skipped a bad file: {err}", file=sys.stderr)
        if not res.trials:
            raise TikfError(f"--data {args.data}: no usable {task} trials")
        for arm in args.arms.split(","):
            args.arm = arm
            models = info = None
            for profile in args.profiles.split(","):
                for conditions in args.conditions.split(","):
                    where = out / f"{task}-{arm}" / f"{profile}-{conditions}"
                    doc = _reused(where, args) if args.reuse else None
                    if doc is None:
                        if models is None:
                            models, info = models_for(res.trials, arm, args.family)
                        doc, _ = reproduce(res.trials, models, info, conditions, profile, args, where, args.data)
                    docs.append(doc)
                    parts += [f"\n## {task}, PSM {arm}, {profile} profile, {conditions} ({len(res.trials)} trials, "
                              f"{len(res.trials) * len(doc['conditions']) * args.seeds} runs, {doc['seconds']:.0f} s; "
                              f"`{where}/reproduce.json`)\n", summary_table(doc)]
                    print(f"tikf results: {task} {arm} {profile} {conditions}: {doc['seconds']:.0f} s",
                          file=sys.stderr, flush=True)
    head = [f"# tikf results — {args.data}, {args.seeds} seeds per trial and condition, base seed {args.seed}, "
            f"family {args.family}, leave-one-user-out, ticks at phase {args.tick_phase:g} (robot "
            f"{args.robot_phase:g}); `tikf results` ({__version__})", "", "## Overview (lossy conditions)", "",
            overview(docs)]
    write_text_atomic(out / "summary.md", "\n".join(head + parts) + "\n")
    print(f"tikf results: {out / 'summary.md'}")
    return 0


def _reused(where: Path, args) -> dict | None:
    """A run already in ``where`` with the same seeds, base seed, schedule and phases, or None."""
    try:
        doc = json.loads((where / "reproduce.json").read_text())
    except (OSError, ValueError):
        return None
    same = all(doc.get(k) == getattr(args, k) for k in ("seeds", "seed", "schedule", "tick_phase", "robot_phase"))
    return doc if same and doc.get("model", {}).get("family") == args.family else None


def _evaluation_flags(r: argparse.ArgumentParser) -> None:
    r.add_argument("--family", default="ss", choices=FAMILIES, help="model family when identifying (default ss: "
                   "the exportable family `tikf sysid` ranks first)")
    r.add_argument("--seeds", type=int, default=20, help="network seeds per trial and condition")
    r.add_argument("--seed", type=int, default=0, help="base seed of every random draw (reported)")
    r.add_argument("--schedule", default="packet", choices=("packet", "paper"),
                   help="packet: each sample delayed/lost as a packet (live pipeline); paper: Algorithm 1's "
                   "per-tick index draw")
    r.add_argument("--tick-phase", type=float, default=0.0, help="the estimator ticks at this fraction of each "
                   "period after the sample instant (default 0: scored honestly at the instant; 0.5 with --schedule "
                   "paper is the paper's schedule)")
    r.add_argument("--robot-phase", type=float, default=0.0, help="the robot executes commands at this fraction of "
                   "each period (≤ --tick-phase)")


def add_reproduce_commands(sub) -> None:
    """``reproduce`` and ``results`` on the ``tikf`` parser's subparsers."""
    r = sub.add_parser("reproduce", help="the paper's Table I and the two-way loop: tikf (now and commanded), "
                       "paper, zoh and the dead reckoner under network conditions, on identical draws",
                       formatter_class=Help)
    add_data_flags(r)
    r.add_argument("--model", metavar="MODEL.json", help="model to use (default: identify leave-one-user-out)")
    r.add_argument("--conditions", default="table1",
                   help="table1 | table1-wan | bursty | FILE.json (a JSON list of conditions)")
    r.add_argument("--profile", default="paper", choices=("paper", "two-way"),
                   help="paper: a perfect forward link, only the feedback delayed (the paper's experiment); two-way: "
                   "commands and feedback both impaired with the condition, independent seeds")
    _evaluation_flags(r)
    r.add_argument("--out", default=DEFAULT_OUT, help="folder for the figure and JSON")
    r.add_argument("--json", action="store_true", help="print one JSON document")
    r.set_defaults(func=cmd_reproduce)

    s = sub.add_parser("results", help="reproduce for every task, arm, profile and condition set, with a markdown "
                       "summary (the README's results)", formatter_class=Help)
    s.add_argument("--data", metavar="DIR", required=True, help="JIGSAWS root")
    s.add_argument("--tasks", default=",".join(TASKS), help="comma-separated (default: all three)")
    s.add_argument("--arms", default="right,left", help="comma-separated (default: right,left)")
    s.add_argument("--profiles", default="paper,two-way", help="comma-separated (default: paper,two-way)")
    s.add_argument("--conditions", default="table1,table1-wan", help="comma-separated condition sets")
    _evaluation_flags(s)
    s.add_argument("--out", default=f"{DEFAULT_OUT}/results", help="folder for every run's JSON and figures and "
                   "summary.md")
    s.add_argument("--reuse", action="store_true", help="read the runs already in --out (same seeds and phases) "
                   "instead of running them again")
    s.set_defaults(func=cmd_results, arm="right")
