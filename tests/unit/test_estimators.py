"""tikf.estimators: the built-ins through the protocol (per-tick path = batch path), the evaluation's figures through
it, loading a given class and every way a given class can be unusable (each a one-line error naming it)."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

from tikf.data.synthetic import generate_trial
from tikf.estimators import EstimatorError, Sample, check_tick, load, load_all, offline_run, run_per_tick
from tikf.estimators.builtin import BUILTINS
from tikf.loop import simulate
from tikf.model import default_full
from tikf.network import Condition

DT_NS = int(round(1e9 / 30))
TOL = 1e-9


@pytest.fixture(scope="module")
def model():
    return default_full()


def _run(model, profile="two-way", seed=3, duration_s=8.0):
    trial = generate_trial(seed=seed, duration_s=duration_s)
    loop = simulate(len(trial), DT_NS, Condition(delay_ms=70, jitter_ms=40, loss=0.2, reorder=0.05), (seed, seed + 1),
                    profile=profile)
    return offline_run(trial, loop, model, model.sides, 24)


@pytest.mark.parametrize("profile", ["two-way", "paper"])
@pytest.mark.parametrize("cls", BUILTINS, ids=[b.name for b in BUILTINS])
def test_builtin_per_tick_path_equals_its_batch_path(model, cls, profile):
    """Each built-in gives, through the protocol's per-tick methods fed one tick at a time, the estimates of its
    compiled whole-trial batch path (run_offline) to 1e-9 — every field of both instruments."""
    run = _run(model, profile)
    batch = cls().run_offline(run)
    tick = run_per_tick(cls.name, cls(), run, model.sides)
    for side in model.sides:
        fields = {f for f in batch[side] if f not in ("age", "counters")}
        assert fields == set(tick[side]) - {"no_estimate"}, side
        assert "now" in fields
        for f in fields:
            np.testing.assert_allclose(tick[side][f], batch[side][f], atol=TOL, rtol=0, err_msg=f"{side} {f}")
        assert tick[side]["no_estimate"] == 0


def test_builtins_give_their_documented_fields(model):
    """tikf gives now and commanded with variances for position, orientation and jaw; paper position only; zoh and
    dr no variance; dr a commanded position."""
    run = _run(model)
    got = {b.name: b().run_offline(run)["right"] for b in BUILTINS}
    assert {"now", "var", "commanded", "commanded_var", "quat", "quat_cov", "jaw", "jaw_var"} <= set(got["tikf"])
    assert set(got["paper"]) == {"now", "var"}
    assert set(got["zoh"]) == {"now", "quat", "jaw"}
    assert set(got["dr"]) == {"now", "commanded", "quat", "jaw"}


def _write(tmp_path, body: str, name="mine.py"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(body))
    return p


GOOD = """
    import numpy as np

    class Hold:
        name = "hold"

        def start(self, trial, model):
            self.sides = trial.sides
            self.row = np.asarray(trial.initial_psm)

        def on_command(self, seq, row):
            pass

        def on_sample(self, sample):
            self.row = sample.row

        def tick(self, k):
            return {s: {"now": self.row[:3] if s == "left" else self.row[19:22]} for s in self.sides}
"""


def test_a_file_class_loads_and_runs_per_tick(tmp_path, model):
    """A class in a file (path:Class) loads, gets its name, and runs through the per-tick path with the samples as
    they arrive: holding the newest-arrived row, its estimate is a PSM position that was received."""
    spec = load(f"{_write(tmp_path, GOOD)}:Hold")
    assert spec.name == "hold"
    run = _run(model)
    out = run_per_tick(spec.spec, spec.make(), run, model.sides)
    assert out["right"]["now"].shape == (run.n, 3)
    received = {tuple(r) for r in run.psm[:, 19:22]} | {tuple(run.trial.initial_psm[19:22])}
    assert all(tuple(y) in received for y in out["right"]["now"])


@pytest.mark.parametrize(("spec", "expect"), [
    ("nocolon", "expected module:Class"),
    ("no_such_module_xyz:C", "cannot import module no_such_module_xyz: ModuleNotFoundError"),
    ("missing.py:C", "cannot import missing.py: no such file"),
    ("tikf.estimators:Nope", "tikf.estimators has no Nope"),
    ("tikf.estimators:SIDES", "SIDES is a tuple, not a class"),
    ("tikf.estimators:Sample", "Sample lacks the methods start, on_command, on_sample, tick"),
    ("tikf.estimators.builtin:Tikf", "its name 'tikf' is taken"),
])
def test_unusable_specs_are_one_line_errors_naming_them(spec, expect):
    """Each way a --estimator spec can fail to load is an EstimatorError of one line that names the spec and says
    what is wrong."""
    with pytest.raises(EstimatorError) as e:
        load(spec)
    msg = str(e.value)
    assert msg.startswith(f"estimator {spec}: ") and expect in msg and "\n" not in msg, msg


def test_a_file_that_raises_on_import_is_named_with_its_message(tmp_path):
    """A file whose import raises gives the exception's type and message."""
    p = _write(tmp_path, "raise RuntimeError('no GPU here')\n", "bad.py")
    with pytest.raises(EstimatorError, match=r"cannot import .*bad.py: RuntimeError: no GPU here"):
        load(f"{p}:C")


def test_two_estimators_of_one_name_are_refused(tmp_path):
    """Two given estimators with the same name would share rows: refused."""
    p = _write(tmp_path, GOOD)
    with pytest.raises(EstimatorError, match="name 'hold' is taken"):
        load_all([f"{p}:Hold", f"{p}:Hold"])


@pytest.mark.parametrize(("got", "expect"), [
    ([1, 2, 3], "returned a list, expected a mapping"),
    ({"left": {"now": [0, 0, 0]}}, "no estimate of the right instrument"),
    ({"right": {"now": [0, 0]}}, "now has shape (2,), expected (3,)"),
    ({"right": {"now": [0, np.nan, 0]}}, "now is not finite"),
    ({"right": {"now": [0, 0, 0], "var": [1, -1, 1]}}, "var is negative"),
    ({"right": {"now": [0, 0, 0], "speed": 1}}, "unknown field 'speed'"),
    ({"right": {"var": [1, 1, 1]}}, "no `now` position"),
    ({"right": {"now": [0, 0, 0], "commanded_var": [1, 1, 1]}}, "commanded_var without commanded"),
    ({"right": {"now": "abc"}}, "now is not numbers"),
])
def test_bad_tick_answers_are_named(got, expect):
    """Each malformed answer of tick() is an EstimatorError naming the estimator, the tick, the side and the field."""
    with pytest.raises(EstimatorError) as e:
        check_tick("x.py:C", 7, got, ("right",))
    assert str(e.value).startswith("estimator x.py:C: tick 7") and expect in str(e.value), str(e.value)


def test_a_covariance_is_taken_by_its_diagonal_and_none_is_no_estimate():
    """A (3, 3) position covariance is scored by its diagonal; None is no estimate for the tick."""
    out = check_tick("c", 1, {"right": {"now": [1, 2, 3], "var": np.diag([1.0, 2.0, 3.0])}}, ("right",))
    np.testing.assert_array_equal(out["right"]["var"], [1.0, 2.0, 3.0])
    assert check_tick("c", 1, None, ("right",)) is None


class _Sometimes:
    """Gives an estimate (a fixed point, variance 1) on even ticks only."""

    name = "sometimes"

    def start(self, trial, model):
        self.sides = trial.sides

    def on_command(self, seq, row):
        pass

    def on_sample(self, sample: Sample):
        pass

    def tick(self, k):
        return None if k % 2 else {s: {"now": [1.0, 2.0, 3.0], "var": [1.0, 1.0, 1.0]} for s in self.sides}


def test_ticks_without_an_estimate_show_the_newest_sample_and_are_counted(model):
    """On a tick answered None the series holds the newest sample received (by its own tick) and the last variance
    given; such ticks are counted."""
    run = _run(model)
    out = run_per_tick("s", _Sometimes(), run, model.sides)
    r = out["right"]
    assert r["no_estimate"] == run.n // 2
    np.testing.assert_array_equal(r["now"][0], [1.0, 2.0, 3.0])
    k = 11
    arrived = [i for i in range(run.z_tick.size) if 1 <= run.z_tick[i] <= k]
    newest = max(arrived, key=lambda i: run.z_seq[i]) if arrived else None
    want = run.psm[newest, 19:22] if newest is not None else run.trial.initial_psm[19:22]
    np.testing.assert_array_equal(r["now"][k], want)
    np.testing.assert_array_equal(r["var"][k], [1.0, 1.0, 1.0])
