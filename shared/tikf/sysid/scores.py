"""Fit figures of a fitted model on trials."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from tikf.metrics import error_mm, fit_percent, fit_percent_axes


class Fitted(Protocol):
    """What :func:`evaluate` needs of a fitted model (a :class:`tikf.sysid.families.base.Family`, which imports
    this module)."""

    family: str

    def outputs_of(self, trial) -> np.ndarray: ...
    def predict_one_step(self, trial) -> np.ndarray: ...
    def simulate(self, trial) -> np.ndarray: ...


def evaluate(model: Fitted, trials) -> dict:
    """Per-trial and mean fit % (one-step-ahead and free-run) of a fitted model on ``trials``."""
    rows = []
    for tr in trials:
        y = model.outputs_of(tr)
        y1 = model.predict_one_step(tr)
        ys = model.simulate(tr)
        rows.append({
            "trial": tr.name, "user": tr.user, "n": len(tr),
            "one_step_pct": fit_percent(y, y1), "free_run_pct": fit_percent(y, ys),
            "one_step_axes": [float(v) for v in fit_percent_axes(y, y1)],
            "free_run_axes": [float(v) for v in fit_percent_axes(y, ys)],
            "one_step_rmse_mm": error_mm(y, y1)[0], "free_run_rmse_mm": error_mm(y, ys)[0],
        })
    mean = lambda key: float(np.mean([r[key] for r in rows])) if rows else float("nan")  # noqa: E731
    return {"family": model.family, "trials": rows, "one_step_pct": mean("one_step_pct"),
            "free_run_pct": mean("free_run_pct"), "one_step_rmse_mm": mean("one_step_rmse_mm"),
            "free_run_rmse_mm": mean("free_run_rmse_mm")}
