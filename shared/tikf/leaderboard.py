"""The leaderboard: every estimator — built-in and given — on one suite (tasks × profiles × condition sets, every
instrument, leave-one-user-out, the seeds), as one table and one document.

Per profile and estimator row (``now`` estimates; ``*_commanded`` rows where an estimator gives one), over every
run of the suite's lossy conditions (trial × condition × seed, each instrument): position RMSE (mm) and fit % with
their 95 % intervals (t, over runs), the RMSE over zoh's and over dr's of the same run (mean and 95 % interval of
the per-run ratios), the ±2σ coverage where the estimator gives a variance, the orientation and jaw RMSE (degrees)
and their ratio to zoh where it gives them, and its compute per tick (µs: the built-ins' compiled batch kernels, a
given estimator's own path; wall time, with the evaluation's threads).
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from tikf.metrics import summarize

BUILTIN_ORDER = ("tikf", "tikf_commanded", "paper", "zoh", "dr", "dr_commanded")


def records(ev, task: str, profile: str, conditions: str) -> list[dict]:
    """One record per run, instrument, component and estimate row of an :class:`tikf.evaluate.Evaluation`'s lossy
    conditions: its RMSE, fit % (position), coverage, and its RMSE over zoh's and dr's in the same run."""
    lossy = {c.name for c in ev.conditions if c.mean_loss > 0}
    out = []
    for r in ev.runs:
        if r.condition not in lossy:
            continue
        for side, comps in r.scores.items():
            for comp, rows in comps.items():
                if not rows:
                    continue
                unit = "rmse_mm" if comp == "position" else "rmse_deg"
                for name, v in rows.items():
                    base = "dr_commanded" if name.endswith("_commanded") else "dr"
                    zoh = rows.get("zoh", {}).get(unit)
                    dr = rows.get(base, {}).get(unit)
                    out.append({"task": task, "profile": profile, "conditions": conditions, "condition": r.condition,
                                "trial": r.trial, "seed": r.seed, "side": side, "component": comp, "estimate": name,
                                "rmse": v[unit], "fit_pct": v.get("fit_pct"),
                                "coverage_2sigma": v.get("coverage_2sigma"),
                                "over_zoh": v[unit] / zoh if zoh else None, "over_dr": v[unit] / dr if dr else None})
    return out


def _stat(values) -> dict | None:
    v = [x for x in values if x is not None and np.isfinite(x)]
    if not v:
        return None
    s = summarize(v)
    return {"mean": s["mean"], "lo": s["lo"], "hi": s["hi"], "n": s["n"]}


def board(recs: list[dict], compute: dict[str, dict]) -> dict:
    """``{"rows": [...], "compute": ...}``: per profile and estimate row its figures (module docstring)."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in recs:
        groups[(r["profile"], r["estimate"], r["component"])].append(r)
    names = sorted({r["estimate"] for r in recs}, key=_order)
    rows = []
    for profile in sorted({r["profile"] for r in recs}, key=lambda p: (p != "paper", p)):
        for name in names:
            pos = groups.get((profile, name, "position"))
            if not pos:
                continue
            row = {"profile": profile, "estimate": name, "runs": len(pos),
                   "position": {"rmse_mm": _stat(r["rmse"] for r in pos), "fit_pct": _stat(r["fit_pct"] for r in pos),
                                "over_zoh": _stat(r["over_zoh"] for r in pos),
                                "over_dr": _stat(r["over_dr"] for r in pos),
                                "coverage_2sigma": _stat(r["coverage_2sigma"] for r in pos)}}
            for comp in ("orientation", "jaw"):
                g = groups.get((profile, name, comp))
                if g:
                    row[comp] = {"rmse_deg": _stat(r["rmse"] for r in g), "over_zoh": _stat(r["over_zoh"] for r in g),
                                 "coverage_2sigma": _stat(r["coverage_2sigma"] for r in g)}
            c = compute.get(name.removesuffix("_commanded"))
            row["compute_us_per_tick"] = c["us_per_tick"] if c else None
            row["path"] = c["path"] if c else None
            rows.append(row)
    return {"rows": rows, "compute": compute}


def _order(name: str):
    base = name.removesuffix("_commanded")
    i = BUILTIN_ORDER.index(name) if name in BUILTIN_ORDER else len(BUILTIN_ORDER)
    return (i, base, name.endswith("_commanded"))


def merge_compute(parts: list[dict]) -> dict:
    """Per estimator, the compute of several evaluations (``Evaluation.compute()``) weighted by their ticks."""
    out: dict[str, dict] = {}
    for p in parts:
        for name, c in p.items():
            o = out.setdefault(name, {"spec": c["spec"], "path": c["path"], "seconds": 0.0, "ticks": 0})
            o["seconds"] += c["seconds"]
            o["ticks"] += c.get("ticks", 0)
    for o in out.values():
        o["us_per_tick"] = round(1e6 * o["seconds"] / o["ticks"], 3) if o["ticks"] else None
        o["seconds"] = round(o["seconds"], 3)
    return out


def _ci(s: dict | None, d: int = 2, scale: float = 1.0) -> str:
    if s is None:
        return "–"
    return f"{scale * s['mean']:.{d}f} [{scale * s['lo']:.{d}f}, {scale * s['hi']:.{d}f}]"


def markdown(b: dict) -> str:
    """The leaderboard as one markdown table."""
    head = ("| profile | estimate | runs | position RMSE mm [95 % CI] | fit % [95 % CI] | RMSE / zoh [95 % CI] | "
            "RMSE / dr [95 % CI] | ±2σ % | orientation RMSE ° | / zoh | jaw RMSE ° | / zoh | µs per tick |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in b["rows"]:
        p = r["position"]
        o, j = r.get("orientation"), r.get("jaw")
        cov = p["coverage_2sigma"]
        cov_s = "–" if cov is None else f"{100 * cov['mean']:.1f}"
        us = r["compute_us_per_tick"]
        us_s = "–" if us is None else f"{us:.1f} ({r['path']})"
        lines.append(f"| {r['profile']} | `{r['estimate']}` | {r['runs']} | {_ci(p['rmse_mm'], 3)} | "
                     f"{_ci(p['fit_pct'])} | {_ci(p['over_zoh'])} | {_ci(p['over_dr'])} | {cov_s} | "
                     f"{_ci(o['rmse_deg']) if o else '–'} | {_ci(o['over_zoh']) if o else '–'} | "
                     f"{_ci(j['rmse_deg']) if j else '–'} | {_ci(j['over_zoh']) if j else '–'} | {us_s} |")
    return "\n".join(lines)
