"""The network model: seeded, per packet equal to per array, statistics as specified, netem export."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tikf.errors import ConfigError
from tikf.network import (
    Condition,
    GilbertElliott,
    LinkDraws,
    LinkModel,
    delivery_ticks,
    load_conditions,
    netem_args,
    paper_index_events,
)

DT_NS = int(1e9 / 30)


def test_per_packet_equals_array():
    """Drawing packet by packet gives exactly the same losses and delays as drawing an array (same seed),
    so the live shaper and the offline runs impair identically."""
    for cond in (Condition(delay_ms=7, jitter_ms=5, loss=0.2, reorder=0.1),
                 Condition(delay_ms=50, jitter_ms=10, ge=GilbertElliott(p=0.05, r=0.3))):
        lost, d = LinkModel(cond, 42).packets(500)
        m = LinkModel(cond, 42)
        one = [m.packet() for _ in range(500)]
        assert [x[0] for x in one] == list(lost)
        assert [x[1] for x in one] == list(d)


def test_link_draws_by_sequence_equal_the_offline_arrays():
    """LinkDraws gives packet ``seq`` the ``seq``-th draw of the offline arrays, in any order of arrival (GE
    bursts included), so the live shaper impairs a trial as ``tikf reproduce`` does."""
    rng = np.random.default_rng(5)
    for cond in (Condition(delay_ms=7, jitter_ms=5, loss=0.2, reorder=0.1),
                 Condition(delay_ms=50, jitter_ms=10, ge=GilbertElliott(p=0.05, r=0.3))):
        lost, d = LinkModel(cond, 42).packets(3000)
        draws = LinkDraws(cond, 42, chunk_samples=64, keep_samples=4000)
        order = np.arange(3000)
        for a in range(0, 3000, 50):  # arrival order scrambled within windows of 50
            rng.shuffle(order[a:a + 50])
        for s in order:
            assert draws.draw(int(s)) == (bool(lost[s]), int(d[s]))


def test_link_draws_are_bounded_whatever_the_sequence_number():
    """A sequence number far beyond the draws made (999,999; 2**62) is refused at once without drawing up to it,
    and only ``keep_samples`` draws behind the newest are held: work and memory follow the bounds, not the wire."""
    draws = LinkDraws(Condition(delay_ms=5, jitter_ms=2, loss=0.1), 1, max_ahead_samples=100, keep_samples=50,
                      chunk_samples=10)
    assert draws.draw(999_999) is None and draws.draw(2**62) is None
    assert draws.end == 0  # nothing was drawn for them
    for s in range(10_000):
        assert draws.draw(s) is not None
    assert draws.lost.size <= 3 * 50 + 2 * 10
    assert draws.draw(0) is None  # long gone: refused, not redrawn
    assert draws.draw(draws.end + 99) is not None  # 100 new draws: within the bound
    assert draws.draw(draws.end + 100) is None  # 101: beyond it


def test_seed_reproduces_and_differs():
    """The same seed gives the same draws; another seed other draws."""
    c = Condition(delay_ms=5, jitter_ms=2, loss=0.1)
    a, b, o = (LinkModel(c, s).packets(1000) for s in (1, 1, 2))
    assert np.array_equal(a[1], b[1]) and np.array_equal(a[0], b[0])
    assert not np.array_equal(a[1], o[1])


def test_bernoulli_loss_and_delay_statistics():
    """Bernoulli loss occurs at its probability and the delay has the configured mean and spread."""
    lost, d = LinkModel(Condition(delay_ms=100, jitter_ms=10, loss=0.2), 7).packets(200_000)
    assert abs(lost.mean() - 0.2) < 0.005
    assert abs(d.mean() / 1e6 - 100) < 0.1 and abs(d.std() / 1e6 - 10) < 0.1


def test_gilbert_elliott_is_bursty():
    """Gilbert–Elliott loss matches its stationary loss rate and its bursts last 1/r packets on average."""
    ge = GilbertElliott(p=0.02, r=0.25)
    lost, _ = LinkModel(Condition(ge=ge), 3).packets(400_000)
    assert abs(lost.mean() - ge.mean_loss) < 0.01
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, lost.astype(int), 0])))[::2]
    assert abs(runs.mean() - 1 / ge.r) < 0.3


def test_reorder_sends_immediately():
    """With reorder probability q, about a fraction q of the packets have no delay."""
    _, d = LinkModel(Condition(delay_ms=50, reorder=0.3), 1).packets(50_000)
    assert abs((d == 0).mean() - 0.3) < 0.01


def test_delivery_ticks_round_like_the_paper():
    """With ticks half a period after the samples, a delay becomes round(delay/dt) samples of lag, as in
    the paper's Algorithm 1; lost packets have no delivery; events are sorted by tick."""
    delays = np.array([0, 10, 16, 17, 40, 49, 51, 100]) * 1_000_000
    lost = np.zeros(8, bool)
    lost[3] = True
    s, t = delivery_ticks(delays, lost, DT_NS, n_ticks=100)
    lag = dict(zip(s.tolist(), (t - s).tolist(), strict=True))
    expect = {0: 0, 1: 0, 2: 0, 4: 1, 5: 1, 6: 2, 7: 3}
    assert lag == expect
    assert np.all(np.diff(t) >= 0)


def test_paper_index_events():
    """The paper's per-tick schedule uses sample k − round(delay/dt + randn·jitter/dt), never a future one,
    and drops a tick's sample with the loss probability."""
    n = 20_000
    s, t = paper_index_events(n, Condition(delay_ms=100, jitter_ms=0, loss=0.1), 1 / 30, seed=1)
    assert np.all(t - s == 3) and abs(1 - len(t) / n - 0.1) < 0.01
    s, t = paper_index_events(n, Condition(delay_ms=10, jitter_ms=200, loss=0), 1 / 30, seed=1)
    assert np.all(s <= t)


def test_netem_export():
    """The same condition exports to tc netem arguments (ms, percent, gemodel p r 1-h 1-k)."""
    assert netem_args(Condition(delay_ms=7, jitter_ms=5, loss=0.2)) == [
        "delay", "7ms", "5ms", "distribution", "normal", "loss", "random", "20%"]
    ge = Condition(delay_ms=30, ge=GilbertElliott(p=0.01, r=0.3, loss_bad=1, loss_good=0))
    assert netem_args(ge) == ["delay", "30ms", "loss", "gemodel", "1%", "30%", "100%", "0%"]


def test_condition_sets_and_bad_files(tmp_path):
    """table1 and table1-wan hold the paper's seven conditions (WAN in 1/30-s samples); a conditions file
    loads, and a bad one fails with a message naming it."""
    t1, wan = load_conditions("table1"), load_conditions("table1-wan")
    assert len(t1) == len(wan) == 7 and t1[2].delay_ms == 7 and wan[2].delay_ms == pytest.approx(7000 / 30)
    good = tmp_path / "c.json"
    good.write_text(json.dumps([{"name": "x", "delay_ms": 10, "loss": 0.1}]))
    assert load_conditions(str(good))[0].name == "x"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps([{"delay_ms": -3}]))
    with pytest.raises(ConfigError, match="bad.json"):
        load_conditions(str(bad))
    with pytest.raises(ConfigError, match="nope"):
        load_conditions("nope")
