"""Given estimators in the live estimator (``--estimator module:Class``): each one fed, every tick, what arrived —
the same calls, in the same order, as the estimator's own — after the built-in estimate of the tick is out, and its
answer published on ``estimate/given``.

A given estimator never stops the loop or loses a tick: one that raises, or answers with a wrong shape, an unknown
field or a number that is not finite, is counted (``given_failed_<name>``) and logged (at a limited rate), and its
tick published as STALE | FAILED with the newest sample received (its last variances); one that answers None is
published as STALE | NO_ESTIMATE the same way; one whose compute (thread CPU time) exceeds the budget is published
as it answered with OVER_BUDGET and counted (``given_over_budget_<name>``). ``record`` writes, per trial and
estimator, what it was fed and what was published (JSON lines), so that the offline per-tick path
(:func:`tikf.estimators.drive`) can be given exactly what the live one saw.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from tikf.data.columns import column_names
from tikf.estimators import Driver, EstimatorError, Sample, TrialInfo, drive, hold, wire_columns
from tikf_services import wire
from tikf_services.runtime import log

MASTER = 0
_LOG_EVERY_NS = 5_000_000_000  # a failing estimator's message at most this often


def trial_info(msg: wire.TrialControl, sides: tuple[str, ...], history: int) -> TrialInfo:
    names = column_names()
    return TrialInfo(name=msg.trial, rate_hz=float(msg.rate_hz), n_samples=int(msg.n_samples), sides=tuple(sides),
                     initial_mtm=np.asarray(msg.initial_mtm, dtype=np.float64),
                     initial_psm=np.asarray(msg.initial_psm, dtype=np.float64),
                     mtm_columns=tuple(msg.mtm_columns or names[:38]), psm_columns=tuple(msg.psm_columns or names[38:]),
                     history=int(history), seed=int(msg.seed))


class Given:
    """One given estimator following one trial: its :class:`tikf.estimators.Driver`, its counters, the answers it
    gave last (for a tick without one), its record."""

    def __init__(self, spec, msg: wire.TrialControl, model, sides, pose_sides, history: int, counters,
                 budget_ns: int, record: str | None):
        self.spec, self.name, self.counters, self.budget_ns = spec, spec.name, counters, budget_ns
        self.trial = trial_info(msg, sides, history)
        self.sides = tuple(sides)
        self.last = {s: {} for s in sides}
        self.error: str | None = None
        self._logged_ns = 0
        self.drv = None
        self.file = None
        self.newest = (-1, self.trial.initial_psm)  # for an estimator that never started
        if record:
            d = Path(record)
            d.mkdir(parents=True, exist_ok=True)
            self.file = open(d / f"{msg.trial}-run{msg.run}-{self.name}.jsonl", "w")  # noqa: SIM115 (closed at end)
            t = self.trial
            self.file.write(json.dumps({"estimator": self.name, "spec": spec.spec, "trial": t.name,
                                        "rate_hz": t.rate_hz, "n_samples": t.n_samples, "sides": list(t.sides),
                                        "history": t.history, "seed": t.seed, "initial_mtm": t.initial_mtm.tolist(),
                                        "initial_psm": t.initial_psm.tolist()}) + "\n")
        try:
            self.drv = Driver(spec.spec, spec.make(), self.trial, model, tuple(pose_sides))
        except EstimatorError as e:
            self._failed(str(e))

    def _failed(self, msg: str) -> None:
        self.counters.inc(f"given_failed_{self.name}")
        self.error = msg
        now = time.monotonic_ns()
        if now - self._logged_ns >= _LOG_EVERY_NS:
            self._logged_ns = now
            log.error("%s (the tick is published STALE with the newest sample)", msg)

    def tick(self, k: int, fed: list) -> tuple[dict, int, int]:
        """Tick ``k`` after ``fed`` (the (kind, step, echo, *row) tuples the tick's Arrivals held, in order): (per
        side its GivenInstrumentEstimate fields, flags, compute ns)."""
        t0 = time.thread_time_ns()
        drv, flags, got, given = self.drv, 0, None, False
        if drv is not None:
            failed = False
            for kind, step, echo, *row in fed:
                try:
                    if kind == MASTER:
                        drv.command(int(step), np.asarray(row, dtype=np.float64))
                    else:
                        drv.sample(Sample(int(step), int(echo), k, np.asarray(row, dtype=np.float64)))
                except EstimatorError as e:
                    if not failed:
                        self._failed(str(e))
                    failed = True
            try:
                got, given = drv.tick(k)
            except EstimatorError as e:
                if not failed:
                    self._failed(str(e))
                failed = True
            if failed:
                flags, got, given = wire.STALE | wire.FAILED, None, False
        else:
            self._failed(self.error or f"estimator {self.spec.spec}: not started")
            flags = wire.STALE | wire.FAILED
        if got is None:
            got = drv.fallback() if drv is not None else self._newest_rows(fed)
        if not given:
            flags |= wire.STALE if flags else wire.STALE | wire.NO_ESTIMATE
            keys = drv.fields_of if drv is not None and drv.fields_of else ()
            got = {s: hold(got[s], self.last[s], keys[i] if keys else ()) for i, s in enumerate(self.sides)}
            if flags & wire.NO_ESTIMATE:
                self.counters.inc(f"given_no_estimate_{self.name}")
        else:
            self.last = got
        compute = time.thread_time_ns() - t0
        if compute > self.budget_ns:
            flags |= wire.OVER_BUDGET
            self.counters.inc(f"given_over_budget_{self.name}")
        out = {s: _wire_fields(got[s]) for s in self.sides}
        if self.file is not None:
            self.file.write(json.dumps({"k": k, "fed": [[int(kind), int(step), int(echo), list(row)]
                                                        for kind, step, echo, *row in fed],
                                        "out": out, "flags": flags}) + "\n")
        return out, flags, compute

    def _newest_rows(self, fed: list) -> dict:
        """The newest sample's position, for an estimator that never started."""
        for kind, step, _echo, *row in fed:
            if kind != MASTER and step > self.newest[0]:
                self.newest = (step, np.asarray(row, dtype=np.float64))
        return {s: {"now": self.newest[1][wire_columns(s)[0]]} for s in self.sides}

    def close(self) -> None:
        if self.file is not None:
            self.file.close()
            self.file = None


_WIRE = {"now": "pos", "commanded": "commanded_pos"}


def _wire_fields(d: dict) -> dict:
    """An estimate's fields as GivenInstrumentEstimate's (lists and floats)."""
    out = {}
    for f, v in d.items():  # the checked answer's float arrays (held ones too); anything else converted
        a = v if type(v) is np.ndarray and v.dtype == np.float64 else np.asarray(v, dtype=np.float64)
        out[_WIRE.get(f, f)] = (a.tolist() if a.ndim == 1 else a.ravel().tolist()) if a.ndim else float(a)
    return out


def replay_record(head: dict, ticks: list[dict], spec, model) -> dict:
    """The offline per-tick path (:func:`tikf.estimators.drive`) of a fresh ``spec`` instance fed exactly what a
    record (``record_given``: its first line ``head``, then one line per tick) says the live one was fed; ``model``
    the live estimator's. Its series, to compare with what was published."""
    t = TrialInfo(name=head["trial"], rate_hz=head["rate_hz"], n_samples=head["n_samples"], sides=tuple(head["sides"]),
                  initial_mtm=np.asarray(head["initial_mtm"]), initial_psm=np.asarray(head["initial_psm"]),
                  mtm_columns=tuple(column_names()[:38]), psm_columns=tuple(column_names()[38:]),
                  history=head["history"], seed=head["seed"])
    feed = ((d["k"], [(kind, step, echo, row) for kind, step, echo, row in d["fed"]]) for d in ticks)
    return drive(Driver(spec.spec, spec.make(), t, model), feed, t.n_samples)
