"""`tikf reproduce --estimator`: a given class's rows beside the built-ins' in the table and the JSON, the
filterpy example run as a user runs it, and every way a given class can be unusable — one line naming it, exit 2."""

from __future__ import annotations

import json
import textwrap

import pytest
from support import ROOT
from test_cli import tikf

MODEL = ROOT / "shared" / "tikf" / "resources" / "default_model.json"
EXAMPLE = "examples/estimators/cv_filterpy.py:ConstantVelocity"


def _small(tmp_path, *extra):
    """A short reproduce: three synthetic trials of user B, the built-in model, two conditions, one seed."""
    conds = tmp_path / "conds.json"
    conds.write_text(json.dumps([{"delay_ms": 0}, {"delay_ms": 120, "jitter_ms": 60, "loss": 0.2}]))
    return ("reproduce", "--profile", "two-way", "--users", "B", "--model", MODEL, "--conditions", conds,
            "--seeds", "1", "--out", tmp_path / "out", *extra)


def test_the_filterpy_example_runs_offline_beside_the_builtins(tmp_path):
    """The filterpy constant-velocity example, named by its file, has its rows (position, with a ±2σ coverage) in
    every condition of both instruments beside the built-ins', its ratios to zoh and dr, and its per-tick compute;
    with no impairment it is within 0.1 mm of the truth, and the table prints its column."""
    code, out, err = tikf(*_small(tmp_path, "--estimator", EXAMPLE, "--json"), cwd=ROOT)
    assert code == 0, err
    doc = json.loads(out)
    assert doc["estimators"]["cv"] == {**doc["estimators"]["cv"], "spec": EXAMPLE, "path": "per-tick"}
    assert doc["estimators"]["cv"]["us_per_tick"] > 0
    for row in doc["conditions"]:
        for side in ("right", "left"):
            pos = row["instruments"][side]["position"]
            assert list(pos)[:7] == ["tikf", "tikf_commanded", "paper", "zoh", "dr", "dr_commanded", "cv"]
            assert 0 <= pos["cv"]["coverage_2sigma"] <= 1 and pos["cv"]["no_estimate"] == 0
            assert pos["cv"]["fit_pct"]["n"] == 3
            if row["loss"] == 0:
                assert pos["cv"]["rmse_mm"] < 0.1
            else:
                assert pos["ratios"]["cv_rmse_over_zoh"] > 0 and pos["ratios"]["cv_rmse_over_dr"] > 0
            assert "cv" not in row["instruments"][side]["orientation"]  # it gives no orientation
    code, out, err = tikf(*_small(tmp_path, "--estimator", EXAMPLE), cwd=ROOT)
    assert code == 0, err
    assert "cv fit % [95% CI] rmse max 2σ%" in out and "cv/zoh cv/dr" in out and "µs per tick" in out


BAD = {
    "import": ("import no_such_package_xyz\n", "cannot import", "ModuleNotFoundError: No module named "
               "'no_such_package_xyz'"),
    "method": ("class E:\n    def start(self, trial, model): pass\n    def tick(self, k): return None\n",
               "E lacks the methods on_command, on_sample", ""),
    "raises": ("{base}\n    def tick(self, k):\n        if k == 5:\n"
               "            raise ValueError('matrix is singular')\n"
               "        return {{s: {{'now': [0, 0, 0]}} for s in self.sides}}\n",
               "tick() raised ValueError: matrix is singular", ""),
    "shape": ("{base}\n    def tick(self, k):\n        return {{s: {{'now': [0, 0]}} for s in self.sides}}\n",
              "tick 0, right: now has shape (2,), expected (3,)", ""),
    "nan": ("{base}\n    def tick(self, k):\n        return {{s: {{'now': [0, 0, float('nan') if k > 3 else 0]}} "
            "for s in self.sides}}\n", "tick 4, right: now is not finite", ""),
}
BASE = """class E:
    def start(self, trial, model):
        self.sides = trial.sides
    def on_command(self, seq, row):
        pass
    def on_sample(self, sample):
        pass"""


@pytest.mark.parametrize("case", list(BAD))
def test_an_unusable_estimator_is_one_line_naming_it_and_exit_2(tmp_path, case):
    """A class that cannot be imported, lacks a method, raises (its message shown), returns a wrong shape or NaN:
    `tikf reproduce` says so in one line naming the class and what is wrong, exits 2, no traceback."""
    body, expect, more = BAD[case]
    f = tmp_path / "mine.py"
    f.write_text(textwrap.dedent(body.format(base=BASE)))
    code, out, err = tikf(*_small(tmp_path, "--estimator", f"{f}:E"), cwd=ROOT)
    assert code == 2, (out, err)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"tikf: error: estimator {f}:E: ") and expect in lines[0] and more in lines[0], err
