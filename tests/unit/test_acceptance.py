"""The acceptance figures on real JIGSAWS Suturing (right instrument, 30 Hz), leave-one-user-out — every trial is
estimated with a model identified on the other users only — scored honestly (each estimate against the truth at
the tick it was published), every estimator on the same draws."""

from __future__ import annotations

import numpy as np
import pytest
from support import JIGSAWS as DATA  # noqa: E402

from tikf.evaluate import evaluate
from tikf.network import load_conditions

SEEDS = 3


@pytest.fixture(scope="module")
def suturing():
    if not (DATA / "Suturing").is_dir():
        pytest.skip(f"real JIGSAWS data not found at {DATA} (see README: getting the data)")
    from tikf.data.jigsaws import load_dataset
    from tikf.sysid import loo_models

    trials = load_dataset(DATA, task="Suturing").trials
    return trials, loo_models(trials, arm="right", family="ss")  # the family `tikf sysid` ranks first


def _summary(suturing, conditions: str, profile: str) -> list[dict]:
    trials, models = suturing
    return evaluate(lambda t: models[t.user], trials, load_conditions(conditions), n_seeds=SEEDS, base_seed=0,
                    profile=profile).summary()


@pytest.fixture(scope="module", params=["table1", "table1-wan"])
def paper_rows(request, suturing):
    """The paper profile (a perfect forward link), honest scoring."""
    return request.param, _summary(suturing, request.param, "paper")


@pytest.fixture(scope="module", params=["table1", "table1-wan"])
def two_way_rows(request, suturing):
    """Both links impaired with each row's condition, independent seeds, honest scoring."""
    return request.param, _summary(suturing, request.param, "two-way")


def _lossy(rows):
    return [r for r in rows if r["loss"] > 0]


def test_paper_profile_accuracy(paper_rows):
    """Paper profile: tikf ≥ 99.9 % on every condition, in ms and in WAN units."""
    name, rows = paper_rows
    for row in rows:
        assert row["tikf"]["fit_pct"]["mean"] >= 99.9, (name, row["condition"], row["tikf"]["fit_pct"])


def test_two_way_now_beats_both_baselines(two_way_rows):
    """Two-way: tikf's ``now`` RMSE is at most 0.5 × that of the newest sample (zoh) and 0.8 × that of the dead
    reckoner (dr) in every lossy condition, in ms and in WAN units."""
    name, rows = two_way_rows
    for row in _lossy(rows):
        r = row["ratios"]
        assert r["tikf_rmse_over_zoh"] <= 0.5 and r["tikf_rmse_over_dr"] <= 0.8, (name, row["condition"], r)


@pytest.mark.parametrize("profile", ["paper", "two-way"])
def test_reported_spread_is_calibrated(profile, paper_rows, two_way_rows):
    """tikf's ±2σ band holds between 90 % and 99 % of the per-axis errors in every lossy condition of both
    profiles."""
    name, rows = paper_rows if profile == "paper" else two_way_rows
    for row in _lossy(rows):
        cov = row["tikf"]["coverage_2sigma"]
        assert 0.90 <= cov <= 0.99, (name, profile, row["condition"], cov)


@pytest.fixture(scope="module", params=["table1", "table1-wan"])
def algorithm1(request, suturing):
    """The paper's own schedule: Algorithm 1's per-tick index draw, ticks half a period after each sample."""
    trials, models = suturing
    ev = evaluate(lambda t: models[t.user], trials, load_conditions(request.param), n_seeds=SEEDS, base_seed=0,
                  profile="paper", schedule="paper", tick_phase=0.5)
    return request.param, ev.summary()


def test_paper_filter_follows_table1_trend(algorithm1):
    """On the paper's own schedule its Algorithm 1 shows Table I's trend: best without impairment; with the table's
    delays in ms worse the more samples are lost, ranked like the paper's figures; with them read as samples (WAN)
    every impaired condition costs it more than 5 points, as in the paper."""
    from scipy.stats import spearmanr

    name, rows = algorithm1
    fit = np.array([r["paper"]["fit_pct"]["mean"] for r in rows])
    loss = np.array([r["loss"] for r in rows])
    paper_table = np.array([r["paper_table_pct"] for r in rows])
    assert fit[0] == fit.max()
    if name == "table1":
        assert spearmanr(loss, fit).statistic < -0.8
        assert spearmanr(paper_table, fit).statistic > 0.6
    else:
        assert np.all(fit[1:] < 95.0)


TASKS = ("Suturing", "Knot_Tying", "Needle_Passing")
POSE_LIMITS = {"position": (0.5, 0.8), "orientation": (0.5, 0.8), "jaw": (0.6, 0.8)}  # tikf now / zoh, / dr


@pytest.fixture(scope="module", params=[(t, c) for t in TASKS for c in ("table1", "table1-wan")],
                ids=lambda p: f"{p[0]}-{p[1]}")
def whole_instrument(request):
    """Every task, both instruments, the two-way profile, each condition set: position, orientation and jaw of both
    instruments in one evaluation on the same draws, models (position ss, orientation frame, jaw dynamic) identified
    leave-one-user-out."""
    task, conditions = request.param
    if not (DATA / task).is_dir():
        pytest.skip(f"real JIGSAWS {task} data not found at {DATA} (see README: getting the data)")
    from tikf.data.jigsaws import load_dataset

    trials = load_dataset(DATA, task=task).trials
    models = _whole_models(task, trials)
    ev = evaluate(lambda t: models[t.user], trials, load_conditions(conditions), n_seeds=SEEDS, base_seed=0,
                  profile="two-way")
    assert ev.sides == ("right", "left")
    return task, conditions, ev.summary()


_MODELS: dict = {}


def _whole_models(task, trials):
    """The leave-one-user-out models of a task, identified once for both condition sets."""
    from tikf.sysid import loo_full_models

    if task not in _MODELS:
        _MODELS[task] = loo_full_models(trials, arms=("right", "left"), family="ss")
    return _MODELS[task]


@pytest.mark.parametrize("component", ["position", "orientation", "jaw"])
def test_whole_instrument_now_beats_both_baselines(whole_instrument, component):
    """Two-way, every lossy condition, both instruments, every task: tikf's ``now`` RMSE is at most 0.5 × zoh's and
    0.8 × dr's for position and orientation, and 0.6 × zoh's and 0.8 × dr's for the jaw."""
    task, conditions, rows = whole_instrument
    to_zoh, to_dr = POSE_LIMITS[component]
    for row in _lossy(rows):
        for side in ("right", "left"):
            r = row["instruments"][side][component]["ratios"]
            assert r["tikf_rmse_over_zoh"] <= to_zoh and r["tikf_rmse_over_dr"] <= to_dr, \
                (task, conditions, side, component, row["condition"], r)


@pytest.mark.parametrize("component", ["position", "orientation", "jaw"])
def test_whole_instrument_spread_is_calibrated(whole_instrument, component):
    """Two-way, every lossy condition, both instruments, every task: the ±2σ band of ``now`` holds 90–99 % of the
    per-axis errors (orientation: per tangent axis) for position, orientation and jaw."""
    task, conditions, rows = whole_instrument
    for row in _lossy(rows):
        for side in ("right", "left"):
            cov = row["instruments"][side][component]["tikf"]["coverage_2sigma"]
            assert 0.90 <= cov <= 0.99, (task, conditions, side, component, row["condition"], cov)
