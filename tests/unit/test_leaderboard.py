"""`tikf leaderboard`: every estimator, built-in and given, on one suite as one markdown table and one JSON — its
ratios are per-run ratios to zoh and dr, coverage only where a variance is given, compute per tick for each."""

from __future__ import annotations

import json

import numpy as np
from support import ROOT
from test_cli import tikf

from tikf import leaderboard as LB
from tikf.data.synthetic import generate_dataset
from tikf.evaluate import evaluate
from tikf.metrics import summarize
from tikf.model import default_full
from tikf.network import Condition

MODEL = ROOT / "shared" / "tikf" / "resources" / "default_model.json"
EXAMPLE = "examples/estimators/cv_filterpy.py:ConstantVelocity"


def test_board_figures_are_the_runs_own():
    """A row's RMSE and its ratio to zoh are the mean (with the t-interval) over the lossy runs and instruments of
    that run's own figures; the no-impairment condition is left out; zoh over zoh is 1."""
    trials = generate_dataset(seed=1, users="B", trials_per_user=2, duration_s=6)
    conds = [Condition(delay_ms=0), Condition(delay_ms=150, jitter_ms=50, loss=0.2)]
    ev = evaluate(default_full(), trials, conds, n_seeds=2, profile="two-way", workers=1)
    b = LB.board(LB.records(ev, "Synthetic", "two-way", "x"), ev.compute())
    row = next(r for r in b["rows"] if r["estimate"] == "tikf")
    lossy = [r for r in ev.runs if r.condition == conds[1].name]
    ratios = [r.scores[s]["position"]["tikf"]["rmse_mm"] / r.scores[s]["position"]["zoh"]["rmse_mm"]
              for r in lossy for s in ("right", "left")]
    assert row["runs"] == len(ratios) == 8
    assert row["position"]["over_zoh"] == {k: v for k, v in summarize(ratios).items() if k in ("mean", "lo", "hi", "n")}
    zoh = next(r for r in b["rows"] if r["estimate"] == "zoh")
    assert np.isclose(zoh["position"]["over_zoh"]["mean"], 1.0) and zoh["position"]["coverage_2sigma"] is None
    assert 0.5 < row["position"]["coverage_2sigma"]["mean"] <= 1 and row["compute_us_per_tick"] > 0


def test_leaderboard_command_lists_builtins_and_a_given_estimator(tmp_path):
    """`tikf leaderboard` with the filterpy example on a small suite writes leaderboard.md (one table, a row per
    profile and estimate) and leaderboard.json (every row with ratios to zoh and dr, 95 % intervals, ±2σ coverage
    where a variance is given, compute per tick and path), the given estimator's rows after the built-ins'."""
    conds = tmp_path / "c.json"
    conds.write_text(json.dumps([{"delay_ms": 0}, {"delay_ms": 120, "jitter_ms": 60, "loss": 0.2}]))
    code, out, err = tikf("leaderboard", "--users", "B", "--model", MODEL, "--conditions", conds, "--seeds", "1",
                          "--estimator", EXAMPLE, "--json", "--out", tmp_path / "lb", cwd=ROOT)
    assert code == 0, err
    doc = json.loads(out)
    names = [(r["profile"], r["estimate"]) for r in doc["rows"]]
    for p in ("paper", "two-way"):
        assert [n for q, n in names if q == p] == ["tikf", "tikf_commanded", "paper", "zoh", "dr", "dr_commanded",
                                                   "cv"]
    cv = next(r for r in doc["rows"] if r["estimate"] == "cv" and r["profile"] == "two-way")
    pos = cv["position"]
    assert pos["over_zoh"]["lo"] <= pos["over_zoh"]["mean"] <= pos["over_zoh"]["hi"] and pos["over_dr"]["n"] == 6
    assert pos["coverage_2sigma"] is not None and cv["path"] == "per-tick" and cv["compute_us_per_tick"] > 0
    assert "orientation" not in cv  # it gives no orientation
    md = (tmp_path / "lb" / "leaderboard.md").read_text()
    assert md.count("| two-way | `") == 7 and "RMSE / zoh [95 % CI]" in md and "| two-way | `cv` | 6 |" in md
    assert json.loads((tmp_path / "lb" / "leaderboard.json").read_text())["rows"] == doc["rows"]
