"""The network impairment model: delay, jitter, Bernoulli or Gilbert–Elliott loss, reordering — seeded.

One :class:`Condition` describes a link. :class:`LinkModel` draws, packet by packet or for whole arrays
(the same numbers either way for the same seed), whether each packet is lost and its one-way delay. The
live network-shaper calls :meth:`LinkModel.packet`; offline runs call :meth:`LinkModel.packets` and
:func:`delivery_ticks`. :func:`netem_args` exports the same condition to Linux ``tc netem``.

Delay: ``delay_ms + jitter_ms · N(0, 1)``, clipped at 0 (the paper's model; jitter can reorder packets).
Loss: Bernoulli with probability ``loss``, or Gilbert–Elliott with netem's ``gemodel p r 1-h 1-k``
parameters (p = P(good→bad), r = P(bad→good), 1-h = loss probability in bad, 1-k = loss probability in
good). Reordering (netem's ``reorder``): with probability ``reorder`` a packet is sent without delay.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from numba import njit
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from tikf.errors import ConfigError


class GilbertElliott(BaseModel):
    """netem ``loss gemodel p r 1-h 1-k`` as probabilities in [0, 1]."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    p: float = Field(ge=0, le=1)  # good → bad per packet
    r: float = Field(ge=0, le=1)  # bad → good per packet
    loss_bad: float = Field(1.0, ge=0, le=1)  # 1-h
    loss_good: float = Field(0.0, ge=0, le=1)  # 1-k

    @property
    def mean_loss(self) -> float:
        if self.p + self.r == 0:
            return self.loss_good
        bad = self.p / (self.p + self.r)
        return bad * self.loss_bad + (1 - bad) * self.loss_good


class Condition(BaseModel):
    """One link condition. ``paper_fit_pct`` is the paper's Table I figure, where it has one."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str = ""
    delay_ms: float = Field(0.0, ge=0, le=60_000)
    jitter_ms: float = Field(0.0, ge=0, le=60_000)
    loss: float = Field(0.0, ge=0, le=1)  # Bernoulli loss probability (ignored when `ge` is set)
    ge: GilbertElliott | None = None
    reorder: float = Field(0.0, ge=0, le=1)
    paper_fit_pct: float | None = None

    @model_validator(mode="after")
    def _name(self):
        if not self.name:
            object.__setattr__(self, "name", self.label())
        return self

    def label(self) -> str:
        loss = f"GE(p={self.ge.p:g},r={self.ge.r:g})" if self.ge else f"{self.loss:.2f}"
        return f"j{self.jitter_ms:g}/d{self.delay_ms:g}ms/loss{loss}"

    @property
    def mean_loss(self) -> float:
        return self.ge.mean_loss if self.ge else self.loss

    @property
    def lossy(self) -> bool:
        return self.mean_loss > 0


# The paper's Table I: (jitter ms, delay ms, loss, estimation %)
TABLE1 = [(0, 0, 0.00, 99.78), (2, 5, 0.10, 92.29), (5, 7, 0.20, 83.47), (6, 3, 0.18, 86.90),
          (4, 8, 0.13, 88.86), (4, 5, 0.20, 84.17), (6, 5, 0.15, 86.26)]


def table1(scale_ms: float = 1.0, suffix: str = "") -> list[Condition]:
    """The paper's seven conditions; ``scale_ms`` multiplies delay and jitter (1000/30 reads them as samples)."""
    return [Condition(name=f"j{j}/d{d}/p{p:.2f}{suffix}", delay_ms=d * scale_ms, jitter_ms=j * scale_ms,
                      loss=p, paper_fit_pct=f) for j, d, p, f in TABLE1]


def bursty() -> list[Condition]:
    """Gilbert–Elliott (bursty) loss at long-distance delays: mean bursts of 2, 4 and 8 packets."""
    return [Condition(name=f"ge-burst{b}/d100/j30", delay_ms=100, jitter_ms=30,
                      ge=GilbertElliott(p=round(0.15 / b / 0.85, 4), r=1 / b)) for b in (2, 4, 8)]


CONDITION_SETS = {"table1": table1, "table1-wan": lambda: table1(1000.0 / 30.0, suffix="-wan"), "bursty": bursty}


def load_conditions(spec: str) -> list[Condition]:
    """``table1``, ``table1-wan``, ``bursty`` or a JSON file holding a list of conditions."""
    if spec in CONDITION_SETS:
        return CONDITION_SETS[spec]()
    path = Path(spec)
    if not path.is_file():
        raise ConfigError(f"--conditions {spec!r}: neither one of {', '.join(CONDITION_SETS)} nor an existing "
                          "JSON file")
    try:
        doc = json.loads(path.read_text())
        if not isinstance(doc, list) or not doc:
            raise ValueError("expected a non-empty JSON list of conditions")
        return [Condition.model_validate(c) for c in doc]
    except (ValueError, ValidationError) as e:
        msg = e.errors()[0]["msg"] if isinstance(e, ValidationError) else str(e)
        raise ConfigError(f"{path}: not a valid conditions file: {msg}") from None


@njit(cache=True)
def _ge_losses(u_trans, u_loss, p, r, loss_bad, loss_good, bad0):
    n = u_trans.shape[0]
    lost = np.zeros(n, np.bool_)
    bad = bad0
    for i in range(n):
        # as netem's loss_gilb_ell(): the packet is lost with its state's probability, then the state moves
        lost[i] = u_loss[i] < (loss_bad if bad else loss_good)
        if bad:
            if u_trans[i] < r:
                bad = False
        elif u_trans[i] < p:
            bad = True
    return lost, bad


class LinkModel:
    """Seeded impairment of one direction of a link; per packet or for arrays, with identical draws."""

    def __init__(self, condition: Condition, seed: int):
        self.condition = condition
        self.seed = int(seed)
        ss = np.random.SeedSequence(self.seed)
        d, l, t, o = ss.spawn(4)
        self._rng_delay = np.random.default_rng(d)
        self._rng_loss = np.random.default_rng(l)
        self._rng_trans = np.random.default_rng(t)
        self._rng_reorder = np.random.default_rng(o)
        self._bad = False

    def set_condition(self, condition: Condition) -> None:
        """Change the parameters at run time; the random streams carry on."""
        self.condition = condition

    def packets(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(lost[n] bool, delay_ns[n] int64) for the next n packets."""
        c = self.condition
        z = self._rng_delay.standard_normal(n)
        u_loss = self._rng_loss.random(n)
        u_trans = self._rng_trans.random(n)
        u_re = self._rng_reorder.random(n)
        delay_ms = np.maximum(0.0, c.delay_ms + c.jitter_ms * z)
        if c.reorder > 0:
            delay_ms = np.where(u_re < c.reorder, 0.0, delay_ms)
        if c.ge is not None:
            lost, self._bad = _ge_losses(u_trans, u_loss, c.ge.p, c.ge.r, c.ge.loss_bad, c.ge.loss_good,
                                         self._bad)
        else:
            lost = u_loss < c.loss
        return lost, np.round(delay_ms * 1e6).astype(np.int64)

    def packet(self) -> tuple[bool, int]:
        """(lost, delay_ns) for the next packet."""
        lost, d = self.packets(1)
        return bool(lost[0]), int(d[0])


def run_seed(base_seed: int, ci: int, si: int, ti: int, stream: int = 0) -> int:
    """The seed of one run's link draws: from the base seed, the condition, seed and trial indices and the
    stream (0: feedback path, 1: command path)."""
    return int(np.random.SeedSequence([base_seed, ci, si, ti, stream]).generate_state(1)[0])


class LinkDraws:
    """Each packet's fate on one direction of a link by its sequence number: packet ``seq`` gets the
    ``seq``-th draw of ``LinkModel(condition, seed)`` — the numbers :meth:`LinkModel.packets` gives offline —
    whatever order the packets come in (the live network-shaper's per-sequence draw).

    Work and memory are bounded by the configuration, never by a number a packet carries: draws are made in
    chunks as sequence numbers advance, a sequence number more than ``max_ahead_samples`` beyond the draws made
    so far is refused (None), and only ``keep_samples`` draws behind the newest are kept (older ones: None)."""

    def __init__(self, condition: Condition, seed: int, max_ahead_samples: int = 65_536,
                 keep_samples: int = 65_536, chunk_samples: int = 256):
        if min(max_ahead_samples, keep_samples, chunk_samples) < 1:
            raise ValueError("LinkDraws bounds must be at least 1 sample")
        self.model = LinkModel(condition, seed)
        self.max_ahead_samples, self.keep_samples, self.chunk_samples = max_ahead_samples, keep_samples, chunk_samples
        self.first = 0  # sequence number of lost[0] / delay_ns[0]
        self.lost = np.zeros(0, np.bool_)
        self.delay_ns = np.zeros(0, np.int64)

    @property
    def end(self) -> int:
        """One past the newest sequence number drawn."""
        return self.first + self.lost.size

    def draw(self, seq: int) -> tuple[bool, int] | None:
        """(lost, delay_ns) of packet ``seq``, or None when it is beyond ``max_ahead_samples`` of the draws made
        or older than the draws kept."""
        if seq < self.first:
            return None
        if seq >= self.end:
            need = seq + 1 - self.end
            if need > self.max_ahead_samples:
                return None
            self._extend(max(need, self.chunk_samples))
        i = seq - self.first
        return bool(self.lost[i]), int(self.delay_ns[i])

    def _extend(self, n: int) -> None:
        lost, d = self.model.packets(n)
        self.lost = np.concatenate([self.lost, lost])
        self.delay_ns = np.concatenate([self.delay_ns, d])
        drop = self.lost.size - self.keep_samples - self.chunk_samples
        if drop > self.keep_samples:  # trim rarely (amortised O(1) per packet)
            self.lost, self.delay_ns = self.lost[drop:].copy(), self.delay_ns[drop:].copy()
            self.first += drop

    def set_condition(self, condition: Condition, from_seq: int) -> None:
        """From ``from_seq`` on, draw from ``condition`` (the random streams carry on)."""
        self.model.set_condition(condition)
        keep = max(0, min(self.lost.size, from_seq - self.first))
        self.lost, self.delay_ns = self.lost[:keep].copy(), self.delay_ns[:keep].copy()

    def max_delay_ns(self) -> int:
        """The largest delay among the draws held (0 when none)."""
        return int(self.delay_ns.max(initial=0))


def delivery_ticks(delay_ns: np.ndarray, lost: np.ndarray, dt_ns: int, phase: float = 0.5,
                   n_ticks: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Events (sample, tick) sorted by tick then arrival, for sample j sent at j·dt.

    The estimator ticks at (k + phase)·dt and uses what has arrived by then, so sample j is first usable
    at tick k = j + ceil(delay/dt − phase) (phase ½ reproduces the paper's round(delay/dt)). Lost samples
    and those arriving after the last tick have no event.
    """
    n = delay_ns.shape[0]
    n_ticks = n if n_ticks is None else n_ticks
    j = np.arange(n, dtype=np.int64)
    lag = np.maximum(0, np.ceil(delay_ns / dt_ns - phase - 1e-12)).astype(np.int64)
    tick = j + lag
    ok = (~lost) & (tick < n_ticks)
    arrival = j * dt_ns + delay_ns
    sel = np.nonzero(ok)[0]
    order = np.lexsort((arrival[sel], tick[sel]))
    return sel[order].astype(np.int64), tick[sel][order].astype(np.int64)


def paper_index_events(n: int, condition: Condition, dt_s: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The paper's Algorithm 1 schedule: at tick k the sample max(0, k − round(nd/dt + randn·nj/dt)), or
    nothing when lost (probability ``loss``). Negative draws are clipped to 0 (no sample from the future)."""
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(5)[4])
    z = rng.standard_normal(n)
    u = rng.random(n)
    c = condition
    d = np.maximum(0, np.round(c.delay_ms / 1e3 / dt_s + z * c.jitter_ms / 1e3 / dt_s)).astype(np.int64)
    k = np.arange(n, dtype=np.int64)
    idx = np.maximum(0, k - d)
    keep = u >= c.mean_loss
    keep[0] = False  # tick 0 starts from the known first sample
    return idx[keep], k[keep]


def netem_args(condition: Condition, rate_limit: str | None = None) -> list[str]:
    """``tc qdisc ... netem`` arguments for the same condition (delay and jitter in ms, normal distribution)."""
    c = condition
    args = ["delay", f"{c.delay_ms:g}ms"]
    if c.jitter_ms > 0:
        args += [f"{c.jitter_ms:g}ms", "distribution", "normal"]
    if c.ge is not None:
        g = c.ge
        args += ["loss", "gemodel", f"{100 * g.p:g}%", f"{100 * g.r:g}%", f"{100 * g.loss_bad:g}%",
                 f"{100 * g.loss_good:g}%"]
    elif c.loss > 0:
        args += ["loss", "random", f"{100 * c.loss:g}%"]
    if c.reorder > 0:
        args += ["reorder", f"{100 * c.reorder:g}%"]
    if rate_limit:
        args += ["rate", rate_limit]
    return args


def expected_lag_samples(condition: Condition, dt_s: float) -> float:
    """Mean delay in sample periods (for sizing the filter's history)."""
    return condition.delay_ms / 1e3 / dt_s


def history_for(conditions: list[Condition], dt_s: float, min_steps: int = 32) -> int:
    """A history long enough for the worst condition (delay + 6 jitter sigmas), at least ``min_steps``."""
    worst = max((c.delay_ms + 6 * c.jitter_ms for c in conditions), default=0.0)
    return max(min_steps, int(math.ceil(worst / 1e3 / dt_s)) + 4)
