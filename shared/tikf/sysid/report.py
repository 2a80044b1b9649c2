"""The plain-text table of a comparison report."""

from __future__ import annotations

import numpy as np

from tikf.sysid.common import EXPORTABLE


def _fmt(v) -> str:
    return "   n/a" if v is None or not np.isfinite(v) else f"{v:7.3f}"


def report_table(report: dict) -> str:
    """A plain-text table of a :func:`compare` / :func:`run_sysid` report."""
    fams = report["families"]
    src = ", ".join(report["inputs"])
    lines = [f"System identification: {report['output']} <- {src}  ({report['n_trials']} trials, "
             f"{report['n_samples']} samples, users {','.join(report['users'])})"]
    if report.get("pairing"):
        pr = report["pairing"]
        if "pairs" in pr:
            for psm, mtm in pr["pairs"].items():
                lines.append(f"pairing R² for {psm}: " + ", ".join(f"{k} {v:.4f}" for k, v in pr["r2"][psm].items())
                             + f"  -> {mtm}")
        else:
            lines.append("pairing R²: " + ", ".join(f"{k} {v:.4f}" for k, v in pr["r2"].items())
                         + f"  -> {pr['mtm']}")
    lo = report.get("louo")
    if lo and lo["folds"]:
        lines += ["", f"{lo['scheme']} (mean over {len(lo['folds'])} held-out groups), fit %",
                  f"{'family':<7} {'export':<6} {'one-step':>8} {'min':>7} {'free-run':>8} {'min':>7} "
                  f"{'fit s':>6}"]
        for f in fams:
            s = lo["summary"][f]
            lines.append(f"{f:<7} {'yes' if f in EXPORTABLE else 'no':<6} {_fmt(s['one_step_pct']):>8} "
                         f"{_fmt(s['one_step_min'])} {_fmt(s['free_run_pct']):>8} {_fmt(s['free_run_min'])} "
                         f"{s['fit_s']:6.2f}")
        if lo["scheme"] == "leave-one-user-out":
            lines += ["", "per held-out user, one-step / free-run fit %",
                      f"{'user':<6}" + "".join(f"{f:>18}" for f in fams)]
            for fold in lo["folds"]:
                res = fold["families"]
                cells = "".join(f"{res[f]['one_step_pct']:>9.3f}/{res[f]['free_run_pct']:<8.2f}"
                                for f in fams)
                lines.append(f"{fold['held_out']:<6}{cells}")
    sp = report.get("split")
    if sp:
        lines += ["", f"train users {','.join(sp['train_users'])} -> test users {','.join(sp['test_users'])} "
                      f"({len(sp['test_trials'])} test trials), fit %",
                  f"{'family':<7} {'export':<6} {'one-step':>8} {'free-run':>8}"]
        for f in fams:
            s = sp["families"][f]
            lines.append(f"{f:<7} {'yes' if f in EXPORTABLE else 'no':<6} {_fmt(s['one_step_pct']):>8} "
                         f"{_fmt(s['free_run_pct']):>8}")
    ex = report.get("export")
    if ex:
        lines += ["", f"exported: {ex['family']} ({ex['selected_by']}), {ex['n_states']} states, "
                      f"R diag {', '.join(f'{v:.2e}' for v in ex['R_diag'])} m²"]
    return "\n".join(lines)
