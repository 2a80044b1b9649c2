"""Issue 2's acceptance figures on real JIGSAWS Suturing (right instrument, 30 Hz), leave-one-user-out:
every trial is estimated with a model identified on the other users only."""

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
    return trials, loo_models(trials, arm="right")


@pytest.fixture(scope="module", params=["table1", "table1-wan"])
def summary(request, suturing):
    trials, models = suturing
    ev = evaluate(lambda t: models[t.user], trials, load_conditions(request.param), n_seeds=SEEDS, base_seed=0)
    return request.param, ev.summary()


def test_tikf_meets_the_accuracy_targets(summary):
    """tikf: fit ≥ 99.0 % on every condition, ≥ 99.78 % without impairment, and its error (100 − fit) at
    most 0.6 × that of showing the newest sample (zoh) on every lossy condition — in ms and in WAN units."""
    name, rows = summary
    for row in rows:
        tikf, zoh = row["tikf"]["fit_pct"]["mean"], row["zoh"]["fit_pct"]["mean"]
        assert tikf >= 99.0, (name, row["condition"], tikf)
        if row["loss"] == 0 and row["delay_ms"] == 0:
            assert tikf >= 99.78
        else:
            assert 100 - tikf <= 0.6 * (100 - zoh), (name, row["condition"], tikf, zoh)


def test_paper_filter_follows_table1_trend(summary):
    """The paper's Algorithm 1 shows Table I's trend: best without impairment; with the table's delays in ms
    (below one sample) worse the more samples are lost, ranked like the paper's figures; with them read as
    samples (WAN) every impaired condition costs it more than 5 points, as in the paper."""
    from scipy.stats import spearmanr

    name, rows = summary
    fit = np.array([r["paper"]["fit_pct"]["mean"] for r in rows])
    loss = np.array([r["loss"] for r in rows])
    paper_table = np.array([r["paper_table_pct"] for r in rows])
    assert fit[0] == fit.max()
    if name == "table1":
        assert spearmanr(loss, fit).statistic < -0.8
        assert spearmanr(paper_table, fit).statistic > 0.6
    else:
        assert np.all(fit[1:] < 95.0)
