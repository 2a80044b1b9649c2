"""The plain-text tables of a comparison report (position) and of a :func:`run_sysid` report (per instrument:
position, orientation, jaw)."""

from __future__ import annotations

import numpy as np

from tikf.sysid.common import EXPORTABLE
from tikf.sysid.pose import CURVE_HORIZONS, TABLE_HORIZONS


def _fmt(v) -> str:
    return "   n/a" if v is None or not np.isfinite(v) else f"{v:7.3f}"


def report_table(report: dict) -> str:
    """A plain-text table of a :func:`compare` report, or the tables of a :func:`run_sysid` report."""
    if "instruments" in report:
        return _instruments_table(report)
    return _position_table(report)


def _position_table(report: dict) -> str:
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


def _pose_table(name: str, rep: dict, psm: str, mtm: str) -> list[str]:
    """The families' residuals (degrees) at the table horizons — mean over the held-out groups, and the test-user
    split — and the exported map."""
    if not rep.get("exported"):
        return ["", f"{name} of {psm}: none exported ({rep.get('reason', '')})"]
    what = "geodesic angle" if name == "orientation" else "jaw error"
    idx = [CURVE_HORIZONS.index(h) for h in TABLE_HORIZONS]
    short = {"leave-one-user-out": "LOUO", "leave-one-trial-out": "leave-one-trial-out"}
    blocks = [(f"{short[rep['scheme']]}, mean of {len(rep['folds'])}", rep["summary"])] if rep["folds"] else []
    if rep.get("split"):
        blocks.append((f"test users {','.join(rep['split']['test_users'])}", rep["split"]["residual_deg"]))
    ex = rep["export"]
    frame = f", F {ex['F_angle_deg']:.3f}° from I" if "F_angle_deg" in ex else ""
    exported = (f"exported: {ex['family']} ({ex['selected_by']}){frame}; variance r + q·h: "
                f"r {ex['r_rad2']:.3g} rad², q {ex['q_rad2_per_tick']:.3g} rad²/tick")
    if not blocks:
        return ["", f"{name} of {psm} from {mtm}: not validated (a single trial)", exported]
    width = 8 * len(idx)
    lines = ["", f"{name} of {psm} from {mtm}: RMS {what} (°) h ticks after the anchor",
             f"{'':<16}" + " | ".join(f"{label:>{max(width, len(label))}}" for label, _ in blocks),
             f"{'family':<9} {'export':<6}" + " | ".join("".join(f"{f'h={h}':>8}" for h in TABLE_HORIZONS)
                                                        for _ in blocks)]
    for f in rep["families"]:
        cells = " | ".join("".join(f"{res[f][i]:8.3f}" for i in idx) for _, res in blocks)
        lines.append(f"{f:<9} {'no' if f == 'hold' else 'yes':<6}" + cells)
    return [*lines, exported]


def _instruments_table(report: dict) -> str:
    lines = []
    for side in report["sides"]:
        rep = report["instruments"][side]
        psm = f"psm_{side}"
        lines += ["" if lines else "", f"=== {psm} (driven by {rep['mtm']}) ===", _position_table(rep["position"])]
        lines += _pose_table("orientation", rep["orientation"], psm, rep["mtm"])
        lines += _pose_table("jaw", rep["jaw"], psm, rep["mtm"])
    return "\n".join(lines[1:] if lines and lines[0] == "" else lines)
