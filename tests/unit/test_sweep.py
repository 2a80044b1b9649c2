"""tikf.sweep in one process: cells seeded as tikf.evaluate seeds conditions, a cell recomputed alone gives its
numbers again, the store resumes and never counts a cell twice, the grid and the flags."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tikf import sweep
from tikf.data.synthetic import generate_trial
from tikf.errors import ConfigError
from tikf.evaluate import cell_history, evaluate, evaluate_cell, merge_cells, run_detail
from tikf.loop import run_seeds
from tikf.model import default_full
from tikf.network import Condition


@pytest.fixture(scope="module")
def trials():
    return [generate_trial(40 + i, user=u, trial_no=1, duration_s=4.0) for i, u in enumerate("BCD")]


def _shared(trials, n_seeds=2, profile="two-way"):
    ctx = sweep.context("Synthetic", trials, {"model": "default"}, profile, "packet", 0.0, 0.0, "both")
    return sweep.Shared(trials, default_full(), n_seeds, 3, "packet", profile, 0.0, 0.0, "both", sweep._digest(ctx),
                        "Synthetic")


def test_cells_are_seeded_as_evaluate_seeds_its_conditions(trials):
    """evaluate_cell at condition index i, with evaluate's history, gives evaluate's runs for condition i; merged, the
    cells are evaluate's Evaluation (its summary, bit for bit)."""
    conds = [Condition(delay_ms=0), Condition(delay_ms=120, jitter_ms=30, loss=0.1),
             Condition(delay_ms=200, loss=0.2)]
    H = cell_history(conds, 30.0, "two-way")
    ev = evaluate(default_full(), trials, conds, n_seeds=2, base_seed=5, profile="two-way", workers=1,
                  keep_example=trials[0].name)
    cells = [evaluate_cell(default_full(), trials, c, ci, n_seeds=2, base_seed=5, profile="two-way", history=H,
                           keep_example=trials[0].name) for ci, c in enumerate(conds)]
    merged = merge_cells(cells, trials)
    assert json.dumps(merged.summary()) == json.dumps(ev.summary())
    assert [r.scores for r in merged.runs] == [r.scores for r in ev.runs]
    ex = run_detail(default_full(), trials[0], conds[1], run_seeds(5, 1, 0, 0), "two-way", history=H)
    np.testing.assert_array_equal(ex["right"]["tikf"]["pos"], ev.examples[conds[1].name]["tikf"])


def test_a_cell_recomputed_alone_gives_the_same_record(trials, tmp_path):
    """Every cell of a 2 × 2 grid computed through the store, then one of them alone (no cache): the same record; its
    numbers do not depend on the grid around it (a cell id from its conditions only)."""
    sh = _shared(trials)
    grid = sweep.Grid((0.0, 100.0), (10.0,), (0.0, 0.2))
    cells = [(sweep.cell_key(sh.context, b, f, sh.base_seed, sh.n_seeds), b, f) for b, f in grid.cells()]
    store = sweep.CellStore.open(tmp_path / "cells.jsonl")
    assert sweep.run([sweep.Job(sh, cells)], store) == 4
    sweep._PREPARED.clear()
    key, b, f = cells[3]
    assert sweep.compute_cell(sh, key, b, f) == store.cells[key]
    other = sweep.Grid((100.0, 300.0), (10.0,), (0.2, 0.5)).cells()
    assert other[0][0] == b and sweep.cell_id(*other[0]) == sweep.cell_id(b, f)


def test_the_store_resumes_and_counts_nothing_twice(trials, tmp_path):
    """A sweep cut short (a last line half-written) and started again computes only the cells it lacks; the store then
    holds each cell once and the document equals an uninterrupted sweep's."""
    sh = _shared(trials, n_seeds=1)
    grid = sweep.Grid((0.0, 150.0), (0.0,), (0.0, 0.1, 0.3))
    cells = [(sweep.cell_key(sh.context, b, f, sh.base_seed, sh.n_seeds), b, f) for b, f in grid.cells()]
    whole = sweep.CellStore.open(tmp_path / "whole.jsonl")
    sweep.run([sweep.Job(sh, cells)], whole)
    path = tmp_path / "cut.jsonl"
    lines = (tmp_path / "whole.jsonl").read_text().splitlines()
    path.write_text("\n".join(lines[:2]) + "\n" + lines[2][: len(lines[2]) // 2])
    cut = sweep.CellStore.open(path)
    assert len(cut.cells) == 2 and "unfinished last line" in cut.notes[0]
    assert sweep.run([sweep.Job(sh, cells)], cut) == 4
    again = sweep.CellStore.open(path)
    assert len(path.read_text().splitlines()) == 6 == len(again.cells)
    assert not again.add(whole.cells[cells[0][0]])  # a cell already stored is not stored again
    meta = {"seeds": 1}
    assert json.dumps(sweep.document([sweep.Job(sh, cells)], again, grid, meta), sort_keys=True) == \
        json.dumps(sweep.document([sweep.Job(sh, cells)], whole, grid, meta), sort_keys=True)


def test_the_heatmaps_are_drawn_for_each_instrument_and_component(trials, tmp_path):
    """One PNG per instrument and component of a task, with a row of panels per jitter."""
    sh = _shared(trials, n_seeds=1)
    grid = sweep.Grid((0.0, 100.0), (0.0, 20.0), (0.0, 0.2))
    cells = [(sweep.cell_key(sh.context, b, f, sh.base_seed, sh.n_seeds), b, f) for b, f in grid.cells()]
    store = sweep.CellStore.open(tmp_path / "c.jsonl")
    sweep.run([sweep.Job(sh, cells)], store)
    doc = sweep.document([sweep.Job(sh, cells)], store, grid, {"profile": "two-way", "seeds": 1, "seed": 3})
    files = sweep.heatmaps(doc, tmp_path / "h")
    assert sorted(f.name for f in files) == sorted(f"Synthetic-{s}-{c}.png" for s in ("right", "left")
                                                   for c in ("position", "orientation", "jaw"))
    assert all(f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for f in files)
    assert sweep.value(doc["tasks"]["Synthetic"]["cells"][1], "right", "position", "ratio_zoh") == \
        store.cells[cells[1][0]]["row"]["instruments"]["right"]["position"]["ratios"]["tikf_rmse_over_zoh"]


def test_the_grid_per_link_and_its_flags():
    """Forward grids make the product of both links' conditions; values parse as lists or ranges; bad ones are one
    ConfigError naming the flag."""
    g = sweep.Grid((0.0, 50.0), (0.0,), (0.1,), forward_delays_ms=(10.0, 20.0, 30.0))
    cells = g.cells()
    assert len(cells) == 6 and {f.delay_ms for _b, f in cells} == {10.0, 20.0, 30.0}
    assert all(f.loss == 0.1 for _b, f in cells)
    assert sweep.parse_values("0:200:50", "--delays-ms") == (0.0, 50.0, 100.0, 150.0, 200.0)
    for bad, words in (("a,b", "not a list"), ("1.5", "outside"), ("0,0", "repeated")):
        with pytest.raises(ConfigError, match=f"--losses .*{words}"):
            sweep.parse_values(bad, "--losses", hi=1.0)
    from tikf.cluster import parse

    assert parse("local:2") == ("local", 2) and parse("tcp://10.1.2.3:8786") == ("remote", "tcp://10.1.2.3:8786")
    with pytest.raises(ConfigError, match="--cluster 'lokal:2': give local:N"):
        parse("lokal:2")


def test_the_command_link_takes_its_own_condition(trials):
    """In the two-way profile a cell's forward condition drives the command link: equal to the feedback one it gives
    the cell without one, bit for bit; a perfect command link loses no command and changes the estimates."""
    c = Condition(delay_ms=150, jitter_ms=30, loss=0.2)
    args = dict(n_seeds=1, base_seed=2, profile="two-way")
    same = evaluate_cell(default_full(), trials, c, 9, forward=c, **args).summary()
    plain = evaluate_cell(default_full(), trials, c, 9, **args).summary()
    perfect = evaluate_cell(default_full(), trials, c, 9, forward=Condition(), **args).summary()
    assert json.dumps(same) == json.dumps(plain)
    assert plain[0]["forward_loss"] > 0.1 and perfect[0]["forward_loss"] == 0.0
    assert perfect[0]["tikf"]["rmse_mm"] != plain[0]["tikf"]["rmse_mm"]
