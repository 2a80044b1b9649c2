"""The figures (matplotlib, written as PNG): the paper's PSM-vs-estimate plot, error by condition, the
identification comparison, and the orientation and jaw identification."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tikf.errors import ConfigError
from tikf.evaluate import Evaluation
from tikf.fileio import atomic_output
from tikf.model import JawMap
from tikf.sysid import EXPORTABLE

STYLES = {"zoh": ("tab:gray", "zoh (newest sample)"), "paper": ("tab:orange", "paper (Alg. 1)"),
          "dr": ("tab:green", "dr (dead reckoner)"), "tikf": ("tab:blue", "tikf (now)")}


def _save(fig, path, dpi: int) -> None:
    """``fig`` as the image ``path`` (format by its suffix, PNG without one), written atomically; closed."""
    import matplotlib.pyplot as plt

    try:
        with atomic_output(path) as f:
            fig.savefig(f, format=Path(path).suffix.lstrip(".").lower() or "png", dpi=dpi)
    finally:
        plt.close(fig)


def plot_example(ev: Evaluation, path, condition: str | None = None, seconds: float = 20.0) -> str | None:
    """The PSM-vs-estimate figure for one condition: per axis the truth (where the instrument is) and each
    estimator's ``now``, with tikf's reported ±2σ band; below, the error of each in mm."""
    if not ev.examples:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    name = condition or max(ev.examples, key=lambda n: next(c for c in ev.conditions if c.name == n).mean_loss)
    ex = ev.examples[name]
    rate = ex["rate_hz"]
    n = min(len(ex["truth"]), int(seconds * rate))
    t = np.arange(n) / rate
    fig, axes = plt.subplots(4, 1, figsize=(10, 9), sharex=True)
    for i, ax in enumerate(axes[:3]):
        ax.plot(t, 1000 * ex["truth"][:n, i], color="k", lw=2.6, label="PSM (truth, now)")
        if "tikf_sigma" in ex:
            lo, hi = (1000 * (ex["tikf"][:n, i] + s * 2 * ex["tikf_sigma"][:n, i]) for s in (-1, 1))
            ax.fill_between(t, lo, hi, color="tab:blue", alpha=0.2, lw=0, label="tikf ±2σ")
        for f in ("zoh", "paper", "dr", "tikf"):
            ax.plot(t, 1000 * ex[f][:n, i], color=STYLES[f][0], lw=1.0, ls="--" if f == "paper" else "-",
                    label=STYLES[f][1])
        ax.set_ylabel(f"{'xyz'[i]} (mm)")
        ax.grid(alpha=0.3)
    for f in ("zoh", "dr", "tikf"):
        axes[3].plot(t, 1000 * np.linalg.norm(ex[f][:n] - ex["truth"][:n], axis=1), color=STYLES[f][0], lw=1.0,
                     label=STYLES[f][1])
    axes[3].set_ylabel("error (mm)")
    axes[3].grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=7, ncol=3)
    axes[0].set_title(f"PSM position vs estimates — {ev.profile} profile, condition {name}")
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    _save(fig, path, 110)
    return name


def plot_conditions(ev: Evaluation, path) -> None:
    """Error vs condition: each estimator's RMSE (mm, log scale) and fit % per condition, with 95 % intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = ev.summary()
    names = [r["condition"] for r in rows]
    x = np.arange(len(rows))
    shown = ("zoh", "paper", "dr", "tikf")
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.2))
    for i, f in enumerate(shown):
        off = (i - 1.5) * 0.2
        a.bar(x + off, [max(r[f]["rmse_mm"], 1e-4) for r in rows], 0.2, color=STYLES[f][0], label=f)
        fit = [r[f]["fit_pct"] for r in rows]
        b.errorbar(x + off, [s["mean"] for s in fit], yerr=[[s["mean"] - s["lo"] for s in fit],
                   [s["hi"] - s["mean"] for s in fit]], fmt="o", color=STYLES[f][0], label=f, capsize=3)
    paper = [r["paper_table_pct"] for r in rows]
    if any(p is not None for p in paper):
        b.plot(x, [np.nan if p is None else p for p in paper], "k_", ms=14, mew=2, label="paper's Table I")
    a.set_yscale("log")
    a.set_ylabel("RMSE (mm, log)")
    b.set_ylabel("fit %")
    for ax in (a, b):
        ax.set_xticks(x, names, rotation=30, ha="right", fontsize=8)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    a.set_title(f"estimation error by condition ({ev.profile} profile)")
    b.set_title("fit % by condition (95 % CI)")
    fig.tight_layout()
    _save(fig, path, 110)


def _comparison_row(fig, row: int, n_rows: int, report: dict) -> None:
    """One instrument's two panels (one-step and free-run fit % per family) in row ``row`` of ``fig``."""
    fams = report["families"]
    schemes = []
    lo = report.get("louo")
    if lo and lo["folds"]:
        schemes.append((lo["scheme"], {f: lo["summary"][f] for f in fams}, True))
    if report.get("split"):
        sp = report["split"]
        schemes.append((f"test users {','.join(sp['test_users'])}", sp["families"], False))
    if not schemes:
        raise ConfigError("the report holds no validation results to plot")
    x = np.arange(len(fams))
    width = 0.8 / len(schemes)
    colours = ["#4c72b0", "#dd8452", "#55a868"]
    panels = (("one_step", "one-step-ahead"), ("free_run", "free-run simulation"))
    for ax_i, (key, title) in enumerate(panels):
        ax = fig.add_subplot(n_rows, 2, 2 * row + ax_i + 1)
        lows, tops = [], []
        for s_i, (label, res, has_range) in enumerate(schemes):
            vals = np.array([res[f][f"{key}_pct"] for f in fams], dtype=float)
            if has_range:  # whiskers: the held-out groups' min .. max
                lo_r = np.array([res[f][f"{key}_min"] for f in fams], dtype=float)
                hi_r = np.array([res[f][f"{key}_max"] for f in fams], dtype=float)
                err = np.vstack([vals - lo_r, hi_r - vals])
            else:
                lo_r = hi_r = vals
                err = None
            lows.extend(lo_r[np.isfinite(lo_r)])
            tops.extend(hi_r[np.isfinite(hi_r)])
            bars = ax.bar(x + (s_i - (len(schemes) - 1) / 2) * width, vals, width, yerr=err, capsize=3,
                          label=label, color=colours[s_i % len(colours)], ecolor="#333333")
            for b, v, top in zip(bars, vals, hi_r, strict=True):
                if np.isfinite(v):
                    ax.annotate(f"{v:.3f}" if key == "one_step" else f"{v:.2f}",
                                (b.get_x() + b.get_width() / 2, top), ha="center", va="bottom",
                                fontsize=7, xytext=(0, 2), textcoords="offset points")
        lo_v = min(lows) if lows else 0.0
        hi_v = max(max(tops) if tops else 100.0, lo_v + 0.01)
        span = hi_v - lo_v
        ax.set_ylim(max(lo_v - 0.3 * span, -100.0), hi_v + 0.15 * span)
        ax.set_xticks(x, [f + ("" if f in EXPORTABLE else "*") for f in fams])
        ax.set_title(f"{report['output']}: {title} fit %" if n_rows > 1 else f"{title} fit %", fontsize=9)
        ax.set_ylabel("best fit %")
        ax.grid(axis="y", alpha=0.3)
        if ax_i == 0:
            ax.legend(fontsize=8, loc="lower right")


def plot_comparison(report: dict, path_png) -> None:
    """Bar chart of the families' fit % (one-step and free-run; LOUO and the split when present) to a PNG: one row
    of a :func:`~tikf.sysid.compare` report, or one row per instrument of a :func:`~tikf.sysid.run_sysid` one."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    reports = ([report["instruments"][s]["position"] for s in report["sides"]] if "instruments" in report
               else [report])
    fig = Figure(figsize=(10, 4.2 * len(reports)))
    FigureCanvasAgg(fig)
    for row, rep in enumerate(reports):
        _comparison_row(fig, row, len(reports), rep)
    title = "; ".join(f"{r['output']} from {', '.join(r['inputs'])}" for r in reports)
    fig.suptitle(f"{title}  (* = comparison only)", fontsize=10)
    fig.tight_layout()
    _save(fig, path_png, 120)


POSE_STYLES = {"frame": "tab:blue", "world": "tab:cyan", "fixed": "tab:red", "hold": "tab:gray",
               "affine": "tab:orange", "monotone": "tab:blue", "dynamic": "tab:green"}


def _residual_panel(ax, rep: dict, title: str) -> None:
    h = rep["horizons"]
    for f in rep["families"]:
        ax.plot(h, rep["summary"][f], "o--" if f == "world" else "o-", ms=3, color=POSE_STYLES[f], label=f)
    ax.axvline(rep["horizon_ticks"], color="k", lw=0.6, ls=":")
    ax.set_yscale("log")
    ax.set_xlabel("h (ticks after the anchor)")
    ax.set_ylabel("RMS residual (°, log)")
    ax.set_title(f"{title} ({rep['scheme']})", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)


def plot_pose(report: dict, path_png) -> bool:
    """Per instrument of a :func:`~tikf.sysid.run_sysid` report: the orientation and jaw families' held-out residual
    vs horizon, and the jaw map (binned medians of the data, the fitted affine and monotone maps). False (nothing
    written) when no instrument has a validated orientation or jaw map."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows = [(s, report["instruments"][s]) for s in report.get("sides", [])]
    rows = [(s, r) for s, r in rows if any(r[c].get("exported") and r[c]["folds"] for c in ("orientation", "jaw"))]
    if not rows:
        return False
    fig = Figure(figsize=(14, 4.0 * len(rows)))
    FigureCanvasAgg(fig)
    for i, (side, rep) in enumerate(rows):
        psm = f"psm_{side}"
        ori, jaw = rep["orientation"], rep["jaw"]
        if ori.get("exported") and ori["folds"]:
            _residual_panel(fig.add_subplot(len(rows), 3, 3 * i + 1), ori, f"{psm} orientation from {rep['mtm']}")
        if jaw.get("exported") and jaw["folds"]:
            _residual_panel(fig.add_subplot(len(rows), 3, 3 * i + 2), jaw, f"{psm} jaw from {rep['mtm']}.grip")
            ax = fig.add_subplot(len(rows), 3, 3 * i + 3)
            b = jaw["binned"]
            ax.plot(np.degrees(b["grip_rad"]), np.degrees(b["jaw_rad"]), "ks", ms=4, label="data (binned medians)")
            lo, hi = min(b["grip_rad"]), max(b["grip_rad"])
            g = np.linspace(lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo), 200)
            for f, m in jaw["maps"].items():
                v = (JawMap(family=f, q_rad2_per_tick=0.0, r_rad2=1.0, horizon_ticks=1, **m).f(g) if f == "affine"
                     else np.interp(g, m["grip_rad"], m["jaw_rad"]))  # the static map (dynamic: its lags' sum)
                ax.plot(np.degrees(g), np.degrees(v), color=POSE_STYLES[f],
                        label=f + (" (exported)" if f == jaw["export"]["family"] else ""))
            ax.set_xlabel(f"{rep['mtm']} grip (°)")
            ax.set_ylabel(f"{psm} jaw (°)")
            ax.set_title(f"{psm} jaw map (fitted on every trial)", fontsize=9)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    fig.tight_layout()
    _save(fig, path_png, 110)
    return True
