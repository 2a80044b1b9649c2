"""``tikf reproduce`` (one task and arm under a set of conditions, one profile) and ``tikf results`` (every task,
arm, profile and condition set, with a markdown summary): the paper's Table I and the two-way loop, every estimator
on identical draws, leave-one-user-out by default."""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path

from tikf import __version__
from tikf.errors import TikfError
from tikf.fileio import ensure_dir, ensure_parent, write_text_atomic
from tikf_services.tools.trials import FAMILIES, Help, add_bag_flags, add_data_flags, load_data, load_trials

DEFAULT_OUT = "tikf-out"
TASKS = ("Suturing", "Knot_Tying", "Needle_Passing")


def _check(args) -> None:
    if args.seeds < 1 or args.seeds > 10_000:
        raise TikfError(f"--seeds {args.seeds}: must be between 1 and 10000")
    if not 0 <= args.robot_phase <= args.tick_phase < 1:
        raise TikfError(f"--robot-phase {args.robot_phase:g} / --tick-phase {args.tick_phase:g}: need 0 ≤ robot phase "
                        "≤ tick phase < 1 (fractions of a period)")


def _sides(arm: str) -> tuple[str, ...]:
    return ("right", "left") if arm == "both" else (arm,)


def models_for(trials, arm: str, family: str, model_file: str | None = None):
    """(model or per-trial function, what it is): one model file (``tikf.model/2``, or a position-only ``/1``), or
    leave-one-user-out identification of every instrument of ``arm`` (``both``: right and left) — position (family
    ``family``), orientation (``frame``) and jaw (``dynamic``) maps."""
    from tikf.model import load_full
    from tikf.sysid import loo_full_models

    if model_file:
        model = load_full(model_file)
        return model, {"file": model_file, "sides": list(model.sides), "position_only": model.position_only,
                       "families": _families(model), "training_trials": model.training_trials}
    sides = [s for s in _sides(arm) if _has_instrument(trials, s)] if arm == "both" else list(_sides(arm))
    from tikf.sweep import ByUser

    per_user = ByUser(loo_full_models(trials, arms=sides, family=family))
    any_model = next(iter(per_user.values()))
    return per_user, {"leave_one_user_out": True, "sides": list(any_model.sides),
                                          "families": _families(any_model), "family": family,
                                          "users": sorted(per_user)}


def _families(model) -> dict:
    """Each instrument's position family and its orientation and jaw maps' (None: not identified)."""
    return {s: {"position": i.position.family, "inputs": i.position.inputs,
                "orientation": i.orientation.family if i.orientation else None,
                "jaw": i.jaw.family if i.jaw else None} for s, i in model.instruments.items()}


def _has_instrument(trials, side: str) -> bool:
    """Whether the trials record instrument ``side`` moving (a dataset of one arm leaves the other all zeros)."""
    import numpy as np

    return any(np.ptp(t.get(f"psm_{side}.pos"), axis=0).max() > 0 for t in trials)


def given_estimators(args) -> list:
    """The ``--estimator`` classes, loaded and checked (:func:`tikf.estimators.load_all`): a one-line error naming
    the one that cannot be used."""
    from tikf.estimators import learned, load_all

    specs = load_all(getattr(args, "estimator", None) or ())
    if getattr(args, "learned", None):
        if "learned" in [s.name for s in specs]:
            raise TikfError("--learned: an --estimator is named learned already")
        specs.append(learned.spec(args.learned))
    return specs


def reproduce(trials, models, model_info: dict, conditions: str, profile: str, args, out_dir: Path,
              source: str, progress: bool = False, evaluation=None, estimators=()):
    """Evaluate (or take ``evaluation``, e.g. from a cluster), draw the two figures, write ``reproduce.json`` into
    ``out_dir``; (its document, the evaluation). ``estimators``: given ones (:func:`given_estimators`), scored
    beside the built-ins."""
    from tikf.evaluate import evaluate
    from tikf.network import load_conditions
    from tikf.plots import plot_conditions, plot_example

    conds = load_conditions(conditions)
    ensure_dir(out_dir, "--out")
    example = example_trial(trials)
    ev = evaluation or evaluate(models, trials, conds, n_seeds=args.seeds, base_seed=args.seed,
                                schedule=args.schedule, profile=profile, progress=progress, keep_example=example,
                                tick_phase=args.tick_phase, robot_phase=args.robot_phase, arm=args.arm,
                                estimators=estimators)
    fig, fig_conditions = out_dir / "reproduce.png", out_dir / "conditions.png"
    shown = plot_example(ev, fig)
    plot_conditions(ev, fig_conditions)
    doc = {"tikf": __version__, "command": "reproduce", "seed": args.seed, "seeds": args.seeds,
           "schedule": args.schedule, "profile": profile, "conditions_set": conditions,
           "tick_phase": args.tick_phase, "robot_phase": args.robot_phase,
           "estimator_side": "surgeon (master local, PSM feedback delayed)",
           "data": {"source": source, "task": trials[0].task, "arm": args.arm, "instruments": list(ev.sides),
                    "rate_hz": trials[0].rate_hz, "trials": [t.name for t in trials]},
           "model": model_info, "history_steps": ev.history, "seconds": round(ev.seconds, 3),
           "estimators": ev.compute(),
           "figure": str(fig), "figure_condition": shown, "figure_conditions": str(fig_conditions),
           "conditions": ev.summary()}
    write_text_atomic(out_dir / "reproduce.json", json.dumps(doc, indent=1) + "\n")
    return doc, ev


def write_bag(trials, models, args, doc: dict) -> dict:
    """One trial × condition × seed of the evaluation (``--bag-trial``, ``--bag-condition``, ``--bag-seed``) as a ROS
    2 bag of its truth and estimates (:mod:`tikf.rosout`): the very run the evaluation scored (same seeds, same
    history). What was written."""
    from tikf.evaluate import cell_history, run_detail
    from tikf.loop import run_seeds
    from tikf.network import load_conditions
    from tikf.rosout import run_to_bag

    conds = load_conditions(args.conditions)
    names = [t.name for t in trials]
    name = args.bag_trial or example_trial(trials)
    if name not in names:
        raise TikfError(f"--bag-trial {name}: not among the trials evaluated ({', '.join(names[:6])}…)")
    ci = len(conds) - 1 if args.bag_condition is None else args.bag_condition
    if not 0 <= ci < len(conds):
        raise TikfError(f"--bag-condition {ci}: the conditions are numbered 0–{len(conds) - 1}")
    if not 0 <= args.bag_seed < args.seeds:
        raise TikfError(f"--bag-seed {args.bag_seed}: the seed indices are 0–{args.seeds - 1}")
    ti = names.index(name)
    trial = trials[ti]
    seeds = run_seeds(args.seed, ci, args.bag_seed, ti)
    model = models(trial) if callable(models) else models
    detail = run_detail(model, trial, conds[ci], seeds, args.profile, args.schedule, args.tick_phase,
                        args.robot_phase, args.arm, history=cell_history(conds, trial.rate_hz, args.profile))
    n = run_to_bag(detail, args.bag, meta={"trial": name, "condition": conds[ci].name, "profile": args.profile,
                                           "seeds": f"{seeds[0]},{seeds[1]}", "seed_index": args.bag_seed})
    return {"file": str(args.bag), "trial": name, "condition": conds[ci].name, "condition_index": ci,
            "seed_index": args.bag_seed, "seeds": list(seeds), "messages": n}


def example_trial(trials) -> str:
    """The trial whose series the figures show: the first by name."""
    return min(trials, key=lambda t: t.name).name


def _cell(shared, profile: str, conditions: str, ci: int):
    """One condition of one reproduce run, as :func:`tikf.evaluate.evaluate` computes it (its index, the history
    of the whole condition set): for a cluster."""
    from tikf.evaluate import cell_history, evaluate_cell
    from tikf.network import load_conditions
    from tikf.sweep import one_blas_thread

    trials, models, a = shared
    conds = load_conditions(conditions)
    H = cell_history(conds, trials[0].rate_hz, profile)
    with one_blas_thread():
        return evaluate_cell(models, trials, conds[ci], ci, n_seeds=a["seeds"], base_seed=a["seed"],
                             schedule=a["schedule"], profile=profile, history=H, tick_phase=a["tick_phase"],
                             robot_phase=a["robot_phase"], arm=a["arm"], keep_example=example_trial(trials),
                             estimators=given_estimators(argparse.Namespace(**a)))


def _on_cluster(client, trials, models, runs: list[tuple[str, str]], args) -> dict:
    """``{(profile, conditions): Evaluation}`` of every run, each condition a task on the cluster, merged in
    :func:`tikf.evaluate.evaluate`'s order: the same numbers."""
    from tikf import cluster
    from tikf.evaluate import merge_cells
    from tikf.network import load_conditions

    a = {k: getattr(args, k) for k in ("seeds", "seed", "schedule", "tick_phase", "robot_phase", "arm")}
    a["estimator"] = list(getattr(args, "estimator", None) or ())
    a["learned"] = getattr(args, "learned", None)
    items, got = [], {}
    for profile, conditions in runs:
        for ci in range(len(load_conditions(conditions))):
            items.append((f"{profile}|{conditions}|{ci}", (profile, conditions, ci)))
    cluster.run(client, _cell, (trials, models, a), items, lambda key, ev: got.__setitem__(key, ev),
                prefix=f"results-{trials[0].task}")
    return {(p, c): merge_cells([got[f"{p}|{c}|{ci}"] for ci in range(len(load_conditions(c)))], trials)
            for p, c in runs}


def cmd_reproduce(args) -> int:
    from tikf.evaluate import format_table

    _check(args)
    ensure_dir(args.out, "--out")  # before the work
    if args.bag:
        ensure_parent(args.bag, "--bag")
    estimators = given_estimators(args)  # before the work too: a class that cannot be used is named at once
    trials = load_trials(args)
    models, info = models_for(trials, args.arm, args.family, args.model)
    source = args.data or f"synthetic(seed={args.data_seed})"
    doc, ev = reproduce(trials, models, info, args.conditions, args.profile, args, Path(args.out), source,
                        progress=not args.json and sys.stderr.isatty(), estimators=estimators)
    if args.bag:
        doc["bag"] = write_bag(trials, models, args, doc)
    if args.json:
        print(json.dumps(doc, indent=1))
        return 0
    if args.bag:
        b = doc["bag"]
        print(f"bag: {b['file']} — {b['trial']} under {b['condition']}, seed index {b['seed_index']} (link seeds "
              f"{b['seeds']}), {b['messages']} ROS 2 messages", file=sys.stderr)
    print(f"tikf reproduce: {len(trials)} trials ({source}, {trials[0].task}, PSM {', '.join(ev.sides)}) × "
          f"{len(ev.conditions)} conditions × {args.seeds} seeds, base seed {args.seed}, schedule {args.schedule}, "
          f"profile {args.profile}, ticks at phase {args.tick_phase:g} (robot {args.robot_phase:g}); the estimator "
          "sits at the surgeon side")
    print(f"model: {info}")
    for side in ev.sides:
        print(f"\nPSM {side}: position")
        print(format_table(ev, side))
        table = pose_table(doc, side)
        if table:
            print(f"\nPSM {side}: orientation and jaw, degrees (paper is a position filter)")
            print(table)
    for name, c in doc["estimators"].items():
        if c["spec"] != "built-in":
            print(f"estimator {name} ({c['spec']}, {c['path']}): {c['us_per_tick']:.1f} µs per tick")
    print(f"{len(ev.runs)} runs in {ev.seconds:.1f} s; figures {doc['figure']} (condition {doc['figure_condition']}), "
          f"{doc['figure_conditions']}; JSON {Path(args.out) / 'reproduce.json'}")
    return 0


def _pct(x) -> str:
    return "–" if x is None else f"{100 * x:.1f}"


def summary_table(doc: dict, side: str | None = None) -> str:
    """One markdown table of a reproduce document's position of instrument ``side`` (default: the leading one): per
    condition tikf now (fit %, RMSE / max mm, ±2σ coverage), dr, zoh and paper (fit %, RMSE mm), tikf commanded (fit %,
    RMSE mm), and tikf's RMSE over zoh's and dr's."""
    given = _given(doc)
    head = ("| jitter ms | delay ms | loss | `tikf` now fit % | RMSE / max mm | ±2σ % | `dr` fit % / RMSE | "
            "`zoh` fit % / RMSE | `paper` fit % / RMSE | `tikf` commanded fit % / RMSE | tikf/zoh | tikf/dr |"
            + "".join(f" `{g}` fit % / RMSE | ±2σ % | {g}/zoh | {g}/dr |" for g in given))
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for c in doc["conditions"]:
        r = _part(c, side, "position")
        t, ratio = r["tikf"], r["ratios"]

        def cell(f, r=r) -> str:
            return f"{r[f]['fit_pct']['mean']:.2f} / {r[f]['rmse_mm']:.2f}"

        lines.append(f"| {c['jitter_ms']:.1f} | {c['delay_ms']:.1f} | {c['loss']:.2f} | {t['fit_pct']['mean']:.2f} | "
                     f"{t['rmse_mm']:.2f} / {t['max_mm']:.1f} | {_pct(t.get('coverage_2sigma'))} | {cell('dr')} | "
                     f"{cell('zoh')} | {cell('paper')} | {cell('tikf_commanded')} | "
                     f"{_rat(ratio['tikf_rmse_over_zoh'])} | {_rat(ratio['tikf_rmse_over_dr'])} |"
                     + "".join(f" {cell(g)} | {_pct(r[g].get('coverage_2sigma'))} | "
                               f"{_rat(ratio.get(f'{g}_rmse_over_zoh'))} | {_rat(ratio.get(f'{g}_rmse_over_dr'))} |"
                               for g in given))
    return "\n".join(lines)


def _given(doc: dict) -> list[str]:
    """The given estimators' names in a reproduce document (none in a document from before them)."""
    return [n for n, c in doc.get("estimators", {}).items() if c.get("spec") != "built-in"]


def pose_table(doc: dict, side: str) -> str | None:
    """One markdown table of instrument ``side``'s orientation and jaw (None without either): per condition, each
    component's tikf now RMSE / max (°), ±2σ coverage (per tangent axis for orientation), dr's and zoh's RMSE, tikf
    commanded's, and tikf's RMSE over zoh's and dr's. (``paper`` is a position filter: not here.)"""
    comps = [k for k in ("orientation", "jaw") if k in doc["conditions"][0].get("instruments", {}).get(side, {})]
    if not comps:
        return None
    c0 = doc["conditions"][0]["instruments"][side]
    given = {k: [g for g in _given(doc) if g in c0[k]] for k in comps}
    head = "| jitter ms | delay ms | loss | " + " | ".join(
        f"{k} `tikf` now RMSE / max ° | ±2σ % | `dr` ° | `zoh` ° | `tikf` commanded ° | tikf/zoh | tikf/dr"
        + "".join(f" | `{g}` ° | ±2σ % | {g}/zoh" for g in given[k]) for k in comps) + " |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for c in doc["conditions"]:
        cells = []
        for k in comps:
            r = c["instruments"][side][k]
            t = r["tikf"]
            cells.append(f"{t['rmse_deg']:.2f} / {t['max_deg']:.1f} | {_pct(t.get('coverage_2sigma'))} | "
                         f"{r['dr']['rmse_deg']:.2f} | {r['zoh']['rmse_deg']:.2f} | "
                         f"{r['tikf_commanded']['rmse_deg']:.2f} | {_rat(r['ratios']['tikf_rmse_over_zoh'])} | "
                         f"{_rat(r['ratios']['tikf_rmse_over_dr'])}"
                         + "".join(f" | {r[g]['rmse_deg']:.2f} | {_pct(r[g].get('coverage_2sigma'))} | "
                                   f"{_rat(r['ratios'].get(f'{g}_rmse_over_zoh'))}" for g in given[k]))
        lines.append(f"| {c['jitter_ms']:.1f} | {c['delay_ms']:.1f} | {c['loss']:.2f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _rat(x) -> str:
    return "–" if x is None else f"{x:.2f}"


def _part(row: dict, side: str | None, comp: str) -> dict:
    """A condition row's figures of one instrument's component (``side`` None: the leading instrument's position,
    which the row's top level also holds)."""
    if side is None:
        return row if comp == "position" else row["instruments"][next(iter(row["instruments"]))][comp]
    return row["instruments"][side][comp]


def _span(values) -> str:
    v = [x for x in values if x is not None]
    if not v:
        return "–"
    lo, hi = f"{min(v):.2f}", f"{max(v):.2f}"
    return lo if lo == hi else f"{lo}–{hi}"


def overview(docs: list[dict]) -> str:
    """One markdown table over every run: per task, instrument, profile and condition set, over its lossy conditions,
    the range of tikf's now position fit % and RMSE, of its RMSE over zoh's and dr's and of its ±2σ coverage (%); and
    the same ratios and coverage for orientation and jaw."""
    lines = ["| task | PSM | profile | conditions | `tikf` now fit % | RMSE mm | tikf/zoh | tikf/dr | ±2σ % | "
             "orientation RMSE ° | tikf/zoh | tikf/dr | ±2σ % | jaw RMSE ° | tikf/zoh | tikf/dr | ±2σ % |",
             "|" + "---|" * 17]
    for d in docs:
        rows = [r for r in d["conditions"] if r["loss"] > 0]
        for side in d["data"].get("instruments") or [d["data"]["arm"]]:
            cells = []
            for comp, unit in (("position", "mm"), ("orientation", "deg"), ("jaw", "deg")):
                parts = [r["instruments"][side].get(comp) for r in rows]
                if not all(parts):
                    cells.append("– | – | – | –" if comp != "position" else "– | – | – | – | –")
                    continue
                t = [p["tikf"] for p in parts]
                cov = [None if x.get("coverage_2sigma") is None else 100 * x["coverage_2sigma"] for x in t]
                fit = f"{_span(x['fit_pct']['mean'] for x in t)} | " if comp == "position" else ""
                cells.append(f"{fit}{_span(x[f'rmse_{unit}'] for x in t)} | "
                             f"{_span(p['ratios']['tikf_rmse_over_zoh'] for p in parts)} | "
                             f"{_span(p['ratios']['tikf_rmse_over_dr'] for p in parts)} | {_span(cov)}")
            lines.append(f"| {d['data']['task']} | {side} | {d['profile']} | {d['conditions_set']} | "
                         + " | ".join(cells) + " |")
    return "\n".join(lines)


def cmd_results(args) -> int:
    """Every task × profile × condition set, every instrument of ``--arm``: one reproduce each (models identified
    once per task), and ``summary.md`` with an overview table and the tables of every run (``--reuse``: runs already
    in ``--out`` with the same seeds and phases are read, not run again)."""
    _check(args)
    if not args.data:
        raise TikfError("results: --data DIR (a JIGSAWS root) is needed")
    out = ensure_dir(args.out, "--out")  # before the work
    from tikf.sweep import one_blas_thread, warm_in_child

    warm_in_child()  # this process and any worker load the same compiled kernels (tikf.sweep.warm_kernels)
    with contextlib.ExitStack() as stack:
        stack.enter_context(one_blas_thread())  # as a Dask worker has: the same numbers here and on a cluster
        client = None
        if args.cluster:
            from tikf.cluster import connect

            client = stack.enter_context(connect(args.cluster))
        parts, docs = _results(args, out, client)
    head = [f"# tikf results — {args.data}, {args.seeds} seeds per trial and condition, base seed {args.seed}, "
            f"family {args.family}, leave-one-user-out, ticks at phase {args.tick_phase:g} (robot "
            f"{args.robot_phase:g}); `tikf results` ({__version__})", "", "## Overview (lossy conditions)", "",
            overview(docs)]
    write_text_atomic(out / "summary.md", "\n".join(head + parts) + "\n")
    print(f"tikf results: {out / 'summary.md'}")
    return 0


def _results(args, out: Path, client) -> tuple[list, list]:
    parts, docs = [], []
    for task in args.tasks.split(","):
        res = load_data(args.data, task, args)
        for err in res.errors:
            print(f"tikf: skipped a bad file: {err}", file=sys.stderr)
        if not res.trials:
            raise TikfError(f"--data {args.data}: no usable {task} trials")
        models = info = None
        estimators = given_estimators(args)
        runs = [(p, c) for p in args.profiles.split(",") for c in args.conditions.split(",")]
        todo = [(p, c) for p, c in runs if not (args.reuse and _reused(out / task / f"{p}-{c}", args))]
        if todo:
            models, info = models_for(res.trials, args.arm, args.family)
        done = _on_cluster(client, res.trials, models, todo, args) if client is not None and todo else {}
        for profile, conditions in runs:
            where = out / task / f"{profile}-{conditions}"
            doc = _reused(where, args) if args.reuse else None
            if doc is None:
                doc, _ = reproduce(res.trials, models, info, conditions, profile, args, where, args.data,
                                   evaluation=done.get((profile, conditions)), estimators=estimators)
            docs.append(doc)
            parts.append(f"\n## {task}, {profile} profile, {conditions} ({len(res.trials)} trials, "
                         f"{len(res.trials) * len(doc['conditions']) * args.seeds} runs, {doc['seconds']:.0f} s; "
                         f"`{where}/reproduce.json`)\n")
            for side in doc["data"]["instruments"]:
                parts += [f"\n### PSM {side}: position\n", summary_table(doc, side)]
                table = pose_table(doc, side)
                if table:
                    parts += [f"\n### PSM {side}: orientation and jaw (`paper` is a position filter)\n", table]
            print(f"tikf results: {task} {profile} {conditions}: {doc['seconds']:.0f} s", file=sys.stderr,
                  flush=True)
    return parts, docs


def _reused(where: Path, args) -> dict | None:
    """A run already in ``where`` with the same seeds, base seed, schedule and phases, or None."""
    try:
        doc = json.loads((where / "reproduce.json").read_text())
    except (OSError, ValueError):
        return None
    same = all(doc.get(k) == getattr(args, k) for k in ("seeds", "seed", "schedule", "tick_phase", "robot_phase"))
    same = same and _given(doc) == [s.name for s in given_estimators(args)]
    return doc if same and doc.get("model", {}).get("family") == args.family and \
        doc.get("data", {}).get("arm") == args.arm else None


def cmd_leaderboard(args) -> int:
    """Every estimator (built-ins, ``--estimator``, ``--learned``) on one suite — tasks × profiles × condition sets,
    every instrument of ``--arm``, leave-one-user-out models, ``--seeds`` — as ``leaderboard.md`` (one table) and
    ``leaderboard.json`` (:mod:`tikf.leaderboard`)."""
    import time

    from tikf import leaderboard as LB
    from tikf.evaluate import evaluate
    from tikf.network import load_conditions
    from tikf.sweep import one_blas_thread

    _check(args)
    out = ensure_dir(args.out, "--out")  # before the work
    estimators = given_estimators(args)
    profiles, csets = args.profiles.split(","), args.conditions.split(",")
    for p in profiles:
        if p not in ("paper", "two-way"):
            raise TikfError(f"--profiles {args.profiles}: {p!r} is not paper or two-way")
    for c in csets:
        load_conditions(c)  # a bad set: its error now
    tasks = args.tasks.split(",") if args.data else [None]
    recs, computes, cells = [], [], []
    t0 = time.perf_counter()
    with one_blas_thread():  # the same numbers here and in results on a cluster
        for task in tasks:
            trials = _task_trials(args, task)
            models, _info = models_for(trials, args.arm, args.family, args.model)
            for profile in profiles:
                for cset in csets:
                    ev = evaluate(models, trials, load_conditions(cset), n_seeds=args.seeds, base_seed=args.seed,
                                  schedule=args.schedule, profile=profile, tick_phase=args.tick_phase,
                                  robot_phase=args.robot_phase, arm=args.arm, estimators=estimators,
                                  progress=not args.json and sys.stderr.isatty())
                    recs += LB.records(ev, trials[0].task, profile, cset)
                    computes.append(ev.compute())
                    cells.append({"task": trials[0].task, "profile": profile, "conditions": cset,
                                  "trials": len(trials), "runs": len(ev.runs), "seconds": round(ev.seconds, 2),
                                  "instruments": list(ev.sides)})
                    if not args.json:
                        print(f"tikf leaderboard: {trials[0].task} {profile} {cset}: {len(ev.runs)} runs, "
                              f"{ev.seconds:.0f} s", file=sys.stderr, flush=True)
    b = LB.board(recs, LB.merge_compute(computes))
    doc = {"tikf": __version__, "command": "leaderboard", "data": args.data or f"synthetic(seed={args.data_seed})",
           "tasks": sorted({c["task"] for c in cells}), "profiles": profiles, "conditions_sets": csets,
           "seeds": args.seeds, "seed": args.seed, "family": args.family, "arm": args.arm,
           "schedule": args.schedule, "tick_phase": args.tick_phase, "robot_phase": args.robot_phase,
           "leave_one_user_out": not args.model, "model": args.model,
           "given": {s.name: s.spec for s in estimators}, "cells": cells,
           "seconds": round(time.perf_counter() - t0, 1), **b}
    table = LB.markdown(b)
    write_text_atomic(out / "leaderboard.json", json.dumps(doc, indent=1) + "\n")
    title = (f"# tikf leaderboard — {doc['data']}, tasks {', '.join(doc['tasks'])}, profiles {', '.join(profiles)}, "
             f"conditions {', '.join(csets)} (lossy ones), {args.seeds} seeds, base seed {args.seed}, "
             + (f"model {args.model}" if args.model else f"leave-one-user-out ({args.family})"))
    write_text_atomic(out / "leaderboard.md", f"{title}\n\n{table}\n")
    if args.json:
        print(json.dumps(doc, indent=1))
    else:
        print(table)
        print(f"{sum(c['runs'] for c in cells)} runs in {doc['seconds']:.0f} s; {out / 'leaderboard.md'}, "
              f"{out / 'leaderboard.json'}")
    return 0


def _task_trials(args, task: str | None) -> list:
    """The trials of ``task`` in ``--data`` (each bad file a line on stderr), or the synthetic dataset."""
    if task is None:
        return load_trials(args)
    res = load_data(args.data, task, args, users=args.users, skill=args.skill)
    for err in res.errors:
        print(f"tikf: skipped a bad file: {err}", file=sys.stderr)
    if not res.trials:
        raise TikfError(f"--data {args.data}: no usable {task} trials")
    return res.trials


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


def _estimator_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--estimator", action="append", metavar="MODULE:CLASS", default=None,
                   help="also score this estimator (a tikf.estimators class: module:Class or path/to/file.py:Class; "
                   "repeatable) beside the built-ins, on the same draws")
    p.add_argument("--learned", metavar="FILE.json", default=None, help="also score the learned predictor of this "
                   "file (`tikf learn`; each trial with the model that never saw its user), row `learned`")


def add_reproduce_commands(sub) -> None:
    """``reproduce`` and ``results`` on the ``tikf`` parser's subparsers."""
    r = sub.add_parser("reproduce", help="the paper's Table I and the two-way loop: tikf (now and commanded), "
                       "paper, zoh and the dead reckoner under network conditions, on identical draws",
                       formatter_class=Help)
    add_data_flags(r, arms=("right", "left", "both"), arm="both")
    r.add_argument("--model", metavar="MODEL.json", help="model to use (default: identify leave-one-user-out)")
    r.add_argument("--conditions", default="table1",
                   help="table1 | table1-wan | bursty | FILE.json (a JSON list of conditions)")
    r.add_argument("--profile", default="paper", choices=("paper", "two-way"),
                   help="paper: a perfect forward link, only the feedback delayed (the paper's experiment); two-way: "
                   "commands and feedback both impaired with the condition, independent seeds")
    _evaluation_flags(r)
    r.add_argument("--out", default=DEFAULT_OUT, help="folder for the figure and JSON")
    r.add_argument("--json", action="store_true", help="print one JSON document")
    _estimator_flag(r)
    r.add_argument("--bag", metavar="FILE.mcap", default=None, help="also write one trial × condition × seed's truth "
                   "and estimates as a ROS 2 bag (ROS tools and Foxglove replay it)")
    r.add_argument("--bag-trial", metavar="NAME", default=None, help="--bag's trial (default: the figures' trial, "
                   "the first by name)")
    r.add_argument("--bag-condition", type=int, default=None, metavar="INDEX", help="--bag's condition, numbered "
                   "from 0 (default: the last)")
    r.add_argument("--bag-seed", type=int, default=0, metavar="INDEX", help="--bag's seed index")
    r.set_defaults(func=cmd_reproduce)

    s = sub.add_parser("results", help="reproduce for every task, arm, profile and condition set, with a markdown "
                       "summary (the README's results)", formatter_class=Help)
    s.add_argument("--data", metavar="DIR", required=True, help="JIGSAWS root, or a ROS 2 bag or folder of bags")
    s.add_argument("--tasks", default=",".join(TASKS), help="comma-separated (default: all three)")
    s.add_argument("--arm", default="both", choices=("right", "left", "both"), help="the instruments to estimate "
                   "(both: every instrument the data has, in one evaluation on the same draws)")
    s.add_argument("--profiles", default="paper,two-way", help="comma-separated (default: paper,two-way)")
    s.add_argument("--conditions", default="table1,table1-wan", help="comma-separated condition sets")
    _evaluation_flags(s)
    s.add_argument("--out", default=f"{DEFAULT_OUT}/results", help="folder for every run's JSON and figures and "
                   "summary.md")
    add_bag_flags(s)
    s.add_argument("--cluster", metavar="ADDRESS", default=None, help="run every condition of every run on Dask: "
                   "local:N (N worker processes here) or a scheduler, tcp://HOST:8786 (the same numbers)")
    _estimator_flag(s)
    s.add_argument("--reuse", action="store_true", help="read the runs already in --out (same seeds and phases) "
                   "instead of running them again")
    s.set_defaults(func=cmd_results)

    lb = sub.add_parser("leaderboard", help="every estimator, built-in and given, on one suite (tasks, profiles, "
                        "condition sets, instruments, leave-one-user-out, seeds): one markdown table and one JSON",
                        formatter_class=Help)
    add_data_flags(lb, arms=("right", "left", "both"), arm="both")
    lb.add_argument("--tasks", default=",".join(TASKS), help="with --data: comma-separated (default: all three)")
    lb.add_argument("--model", metavar="MODEL.json", help="one fixed model for every trial instead of identifying "
                    "leave-one-user-out (a smaller, quicker suite)")
    lb.add_argument("--profiles", default="paper,two-way", help="comma-separated")
    lb.add_argument("--conditions", default="table1,table1-wan,bursty", help="comma-separated condition sets")
    _evaluation_flags(lb)
    _estimator_flag(lb)
    lb.add_argument("--out", default=f"{DEFAULT_OUT}/leaderboard", help="folder for leaderboard.md and .json")
    lb.add_argument("--json", action="store_true", help="print the JSON document")
    lb.set_defaults(func=cmd_leaderboard)
