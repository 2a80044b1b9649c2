"""The learned predictor (tikf.estimators.learned): trained leave-one-user-out, saved as numbers only and reloaded
checked, its inference equal to scikit-learn's, its per-tick path equal to its batch path, and a row beside the
built-ins in `tikf reproduce --learned`."""

from __future__ import annotations

import json

import numpy as np
import pytest
from support import ROOT
from test_cli import tikf

from tikf.data.synthetic import generate_dataset
from tikf.errors import ModelError
from tikf.estimators import learned, offline_run, run_per_tick
from tikf.loop import simulate
from tikf.model import default_full
from tikf.network import Condition

CONDS = [Condition(delay_ms=100, jitter_ms=40, loss=0.2), Condition(delay_ms=10, jitter_ms=5, loss=0.1)]
MODEL = ROOT / "shared" / "tikf" / "resources" / "default_model.json"


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    trials = generate_dataset(seed=2, users="BCD", trials_per_user=1, duration_s=12)
    f = learned.train(trials, default_full(), CONDS, ("two-way",), max_rows=20_000)
    path = tmp_path_factory.mktemp("learned") / "learned.json"
    path.write_text(f.to_json())
    return trials, f, path


def test_each_held_out_user_model_is_trained_on_the_other_users_only(trained):
    """Leave-one-user-out: the model for user U lists every user but U; the one for everyone lists all."""
    _trials, f, _path = trained
    assert set(f.by_user) == {"B", "C", "D"}
    for u, m in f.by_user.items():
        assert set(m.users) == {"B", "C", "D"} - {u} and m.rows > 0
    assert f.all.users == ("B", "C", "D")
    assert f.for_user("B") is f.by_user["B"] and f.for_user("Z") is f.all


def test_the_file_is_numbers_reloaded_and_inference_equals_scikit_learn(trained):
    """The saved file is plain JSON (no pickle) that reloads to the same arrays; the numpy inference on reloaded
    arrays equals scikit-learn's Ridge predict with those coefficients, to 1e-12."""
    from sklearn.linear_model import Ridge

    _trials, f, path = trained
    text = path.read_text()
    doc = json.loads(text)
    assert doc["schema"] == learned.SCHEMA and "pickle" not in text
    g = learned.load(path)
    for a, b in ((g.all, f.all), (g.by_user["C"], f.by_user["C"])):
        np.testing.assert_array_equal(a.coef, b.coef)
        np.testing.assert_array_equal(a.var_by_age, b.var_by_age)
    X = np.random.default_rng(0).standard_normal((50, learned.N_FEATURES))
    r = Ridge()
    r.coef_, r.intercept_, r.n_features_in_ = g.all.coef, g.all.intercept, learned.N_FEATURES
    np.testing.assert_allclose(g.all.predict(X), r.predict((X - g.all.mean) / g.all.scale), atol=1e-12, rtol=0)


@pytest.mark.parametrize(("edit", "expect"), [
    (lambda d: d.update(schema="tikf.learned/0"), "schema 'tikf.learned/0'"),
    (lambda d: d["all"].update(coef=[[1.0]]), "all.coef: shape (1, 1)"),
    (lambda d: d["all"]["scale"].__setitem__(0, 0.0), "all.scale: must be positive"),
    (lambda d: d["by_user"]["B"].update(intercept="__import__('os').system('x')"), "by_user.B.intercept: not an array"),
])
def test_a_bad_file_is_one_error_naming_it(trained, tmp_path, edit, expect):
    """Another schema, a wrong shape, a zero scale, a string where numbers belong: a ModelError naming the file and
    the field — a file only ever gives numbers, never code."""
    _t, _f, path = trained
    doc = json.loads(path.read_text())
    edit(doc)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    with pytest.raises(ModelError) as e:
        learned.load(bad)
    assert str(e.value).startswith(str(bad)) and expect in str(e.value), str(e.value)


def test_per_tick_path_equals_batch_path_and_it_learns_the_motion(trained):
    """The learned predictor through the per-tick methods gives its vectorized batch path's estimates to 1e-9, for
    a trial of a held-out user under a WAN-like two-way condition; it beats showing the newest sample."""
    trials, _f, path = trained
    cls = learned.estimator_class(path)
    model = default_full()
    t = trials[1]
    loop = simulate(len(t), int(round(1e9 / 30)), CONDS[0], (5, 6), profile="two-way")
    run = offline_run(t, loop, model, model.sides, 64)
    batch = cls().run_offline(run)
    tick = run_per_tick("learned", cls(), run)
    for side in model.sides:
        for f in ("now", "var"):
            np.testing.assert_allclose(tick[side][f], batch[side][f], atol=1e-9, rtol=0, err_msg=f"{side} {f}")
    truth = t.kin[loop.in_force][:, 57:60]
    _j, _c, ev = learned.newest_per_tick(run.n, run.z_seq, run.z_echo, run.z_tick)
    held = np.where(ev[:, None] >= 0, run.psm[np.maximum(ev, 0)][:, 19:22], t.kin[0, 57:60])
    err = lambda y: np.sqrt(np.mean(np.sum((y - truth) ** 2, axis=1)))  # noqa: E731
    assert err(batch["right"]["now"]) < 0.8 * err(held)


def test_reproduce_with_learned_shows_its_row_and_compute(trained, tmp_path):
    """`tikf reproduce --learned FILE` scores the learned predictor beside the built-ins (row `learned`, with its
    ±2σ coverage and its RMSE over zoh's and dr's) and reports its compute per tick."""
    _t, _f, path = trained
    conds = tmp_path / "c.json"
    conds.write_text(json.dumps([{"delay_ms": 100, "jitter_ms": 40, "loss": 0.2}]))
    code, out, err = tikf("reproduce", "--profile", "two-way", "--users", "B", "--model", MODEL, "--conditions",
                          conds, "--seeds", "1", "--learned", path, "--json", "--out", tmp_path / "o", cwd=ROOT)
    assert code == 0, err
    doc = json.loads(out)
    pos = doc["conditions"][0]["instruments"]["right"]["position"]
    assert "learned" in pos and 0 < pos["learned"]["coverage_2sigma"] <= 1
    assert pos["ratios"]["learned_rmse_over_zoh"] < 1.0
    assert doc["estimators"]["learned"]["us_per_tick"] > 0 and doc["estimators"]["learned"]["path"] == "batch"
    code, _o, err = tikf("reproduce", "--learned", tmp_path / "nope.json", "--out", tmp_path / "o2", cwd=ROOT)
    assert code == 2 and err.strip().splitlines()[-1].endswith("nope.json: no such learned-predictor file"), err


def test_results_with_learned_has_its_columns_in_the_summary(trained, tmp_path):
    """`tikf results --learned FILE` (leave-one-user-out models, one task, one profile and condition set) writes each
    run's JSON with the learned rows and summary.md with the learned predictor's columns beside the built-ins'."""
    _t, _f, path = trained
    data = tmp_path / "data"
    code, _o, err = tikf("synth", "--out", data, "--users", "BCD", "--trials-per-user", "1", "--duration-s", "6")
    assert code == 0, err
    conds = tmp_path / "c.json"
    conds.write_text(json.dumps([{"delay_ms": 100, "jitter_ms": 40, "loss": 0.2}]))
    code, _o, err = tikf("results", "--data", data, "--tasks", "Synthetic", "--profiles", "two-way", "--conditions",
                         conds, "--seeds", "1", "--learned", path, "--out", tmp_path / "r", cwd=ROOT)
    assert code == 0, err
    doc = json.loads(next((tmp_path / "r" / "Synthetic").rglob("reproduce.json")).read_text())
    assert "learned" in doc["conditions"][0]["instruments"]["right"]["position"]
    md = (tmp_path / "r" / "summary.md").read_text()
    assert "`learned` fit % / RMSE | ±2σ % | learned/zoh | learned/dr |" in md
