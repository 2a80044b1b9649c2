"""The patient-estimator without Zenoh — it sits at the **surgeon side**, where the master is local: the commands
come straight from the console (``mtm/raw``), the PSM samples, with the command they had applied, over the
backward link (``psm/net``). :class:`EstimatorCore` takes decoded messages and ticks every instrument's estimators
(per instrument its position filter and baselines, and one pose estimator for all orientations and jaws, each
reading its own columns of the same rows); :class:`Lane` runs one session's trial schedule around it and publishes
every instrument's ``now``, ``commanded`` and baselines each tick."""

from __future__ import annotations

import math
import time
from typing import Literal

import numpy as np
from pydantic import Field

from tikf.filters import LIVE, Arrivals, Baselines, Columns, LiveTick, PoseArrays, PoseEstimator, SurgeonFilter
from tikf.filters import pose_kernels as PK
from tikf.model import Model
from tikf_services import wire
from tikf_services.config import WindowConfig
from tikf_services.runtime import Seen, Service, log, ticks_to_skip

MASTER, PSM = 0, 1  # the kinds of rows the estimator takes


class EstimatorConfig(WindowConfig):
    model: str | None = Field(None, description="model JSON from `tikf sysid` (default: the built-in model "
                              "for the synthetic generator, both instruments)")
    filter: Literal["tikf", "paper", "zoh"] = Field("tikf", description="position estimator (orientation and jaw: "
                                                    "tikf's, beside zoh and dr, whichever this is)")
    watchdog_ms: float = Field(100.0, gt=0, le=60_000, description="STALE when the newest measurement is older")
    history_s: float = Field(3.0, gt=0, le=60, description="how far back a late sample is still applied (both "
                             "links' delays: a sample comes back after the forward and the backward one)")
    tick_phase: float = Field(0.5, ge=0, lt=1, description="tick k runs at (k + phase) sample periods and estimates "
                              "tick k: after the robot's tick (its --robot-phase, 0.25) and the hops back")
    sessions: list[str] = Field([], description="serve several sessions from this one process (default: --session)")
    catch_up_ms: float = Field(20.0, ge=0, le=10_000, description="after a stall up to this long, run the ticks "
                               "that fell due at once (late); after a longer one, skip to the current sample")
    batch_ms: float | None = Field(None, ge=0, le=10, description="run the ticks that fall due within this window "
                                   "together and put their estimates in one burst (default: 0 for one session, "
                                   "1 for several — a lone put wakes Zenoh's sender, one in a burst is far cheaper)")
    estimator: list[str] = Field([], description="also run these estimators (tikf.estimators classes: module:Class "
                                 "or path/to/file.py:Class), fed what the built-in one is, and publish their "
                                 "estimates on estimate/given after the built-in's")
    learned: str | None = Field(None, description="also run the learned predictor of this file (`tikf learn`) as a "
                                "given estimator named learned")
    estimator_budget_ms: float | None = Field(None, gt=0, le=60_000, description="a given estimator's compute (CPU) "
                                              "per tick beyond this is counted over budget (default: one period)")
    record_given: str | None = Field(None, description="write what each given estimator was fed and what was "
                                     "published, per trial, as JSON lines into this folder (to replay it offline)")


# counter names by kind: made once, not per message
_RECEIVED = ("received_mtm", "received_psm")
_DUPLICATE = ("rejected_duplicate_mtm", "rejected_duplicate_psm")
_FUTURE = ("rejected_future_mtm", "rejected_future_psm")
_STALE = ("rejected_stale_mtm", "rejected_stale_psm")


class Instrument:
    """One instrument of the trial being followed: its side, where its values sit in the wire rows, its position
    filter and its baselines."""

    def __init__(self, side: str, ins, filt: str, history: int):
        self.side = side
        self.cols = Columns.of(ins.position)
        self.filter = LIVE[filt](ins.position, history=history, columns=self.cols)
        self.baselines = Baselines(ins.position, history=history, columns=self.cols)
        self.has_rot, self.has_jaw = ins.orientation is not None, ins.jaw is not None

    def start(self, step: int, mtm_row: np.ndarray, psm_row: np.ndarray) -> None:
        raw, z = mtm_row[self.cols.in_cols], psm_row[self.cols.z_cols]
        self.filter.start(step, raw, z)
        self.baselines.start(step, raw, z)


def _not_a_rotation(model: Model, sides, mtm_row, psm_row) -> str | None:
    """Which rotation block the instruments' orientation maps read in these 38-value rows is not a rotation
    (``the right master's``), or None when each is one."""
    pa = PoseArrays([(model.instruments[s].mtm, model.instruments[s].psm, model.instruments[s].orientation, None)
                     for s in sides], history=2)
    q = np.zeros(4)
    for i, side in enumerate(sides):
        if model.instruments[side].orientation is None:
            continue
        for row, cols, what in ((mtm_row, pa.mtm38, "master"), (psm_row, pa.psm38, "instrument")):
            blk = np.ascontiguousarray(np.asarray(row, dtype=np.float64)[cols.reshape(pa.I, PK.ROW)[i, :9]])
            if not PK.rot_quat(blk, q):
                return f"the {side} {what}'s"
    return None


class EstimatorCore:
    """The estimator without Zenoh: feed it decoded messages and call :meth:`tick`, both from the loop's thread.
    ``model``: every instrument it can estimate (:class:`tikf.model.Model`); a trial's ``arm`` picks them."""

    def __init__(self, cfg: EstimatorConfig, model: Model, counters, given_specs=()):
        self.cfg = cfg
        self.model = model
        self.counters = counters
        self.given_specs = tuple(given_specs)  # tikf.estimators.Spec of each --estimator
        self.given: list = []  # their Given objects for the current trial
        self.fed: list = []  # the rows the last tick's Arrivals held (for the given estimators)
        self.trial: wire.TrialControl | None = None
        self.pending: wire.TrialControl | None = None
        self.instruments: list[Instrument] = []
        self.pose: PoseEstimator | None = None
        self.live: LiveTick | None = None  # every estimator's tick in one compiled call (see begin)
        self.rotation_refused = 0  # the pose estimator's refused rows already counted
        # what arrived since the last tick, as whole wire rows (each reader takes its own columns)
        self.arrivals = Arrivals(width=38)
        self.done = True
        self.counted_after_end = False
        self.k = 0  # the current tick (the window's centre for sequence numbers)
        self.ahead = self.window = 1
        self.seen = (Seen(1), Seen(1))
        self.last_mtm: tuple[int, object] | None = None

    def sides_of(self, arm: str) -> tuple[str, ...]:
        """The instruments a trial's ``arm`` asks for that the model has (``both``: all of them)."""
        return self.model.sides if arm == "both" else tuple(s for s in self.model.sides if s == arm)

    # messages ---------------------------------------------------------------------------------
    def on_control(self, msg: wire.TrialControl) -> None:
        if msg.event == "start":
            sides = self.sides_of(msg.arm)
            if not sides:
                self.counters.inc("rejected_arm")
                log.error("trial %s estimates the %s instrument; the model has only %s", msg.trial, msg.arm,
                          ", ".join(self.model.sides))
                return
            if abs(msg.rate_hz - self.model.rate_hz) > 1e-6 or len(msg.initial_psm) != 38 or \
                    len(msg.initial_mtm) != 38:
                self.counters.inc("rejected_trial")
                log.error("trial %s at %g Hz cannot be estimated with a %g Hz model (or lacks its initial rows)",
                          msg.trial, msg.rate_hz, self.model.rate_hz)
                return
            cur = self.pending or self.trial
            if cur is not None and (cur.trial, cur.run, cur.start_time_ns) == (msg.trial, msg.run, msg.start_time_ns):
                return  # the console repeats its announcement during a trial (and may once more at its end)
            bad = _not_a_rotation(self.model, sides, msg.initial_mtm, msg.initial_psm)
            if bad is not None:
                self.counters.inc("rejected_trial")
                log.error("trial %s: %s rotation in its initial rows is not a rotation", msg.trial, bad)
                return
            self.pending = msg
        # an "end" changes nothing here: the loop ends the trial after its last sample's tick

    def on_sample(self, kind: int, msg) -> None:
        """A master row (kind MASTER) or a PSM sample (PSM): counted as received, or rejected — beyond the trial or
        too far ahead of this tick (future), older than the window (stale), already come (duplicate), an echo after
        its own sample (echo) — and held for the next tick while the trial runs (after its end only counted).
        Before any trial: ignored. Every check is O(1) in the numbers the message carries."""
        if self.trial is None:
            return
        seq = msg.seq
        if seq >= self.trial.n_samples or seq > self.k + self.ahead:
            self.counters.inc(_FUTURE[kind])
            return
        if seq < self.k - self.window + self.ahead + 1:
            self.counters.inc(_STALE[kind])
            return
        if kind == PSM and msg.command_seq > seq:
            self.counters.inc("rejected_echo_psm")
            return
        if not self.seen[kind].add(seq):
            self.counters.inc(_DUPLICATE[kind])
            return
        self.counters.inc(_RECEIVED[kind])
        if self.done:  # counted for the trial that ended: its accounting is to be published again
            self.counted_after_end = True
            return
        if kind == MASTER:
            self.arrivals.add(MASTER, seq, msg.mtm)
            if self.last_mtm is None or seq > self.last_mtm[0]:
                self.last_mtm = (seq, msg.mtm)
        else:
            self.arrivals.add(PSM, seq, msg.psm, echo=msg.command_seq)

    # the loop ----------------------------------------------------------------------------------
    def begin(self, msg: wire.TrialControl, first_step: int = 0) -> None:
        """Start following a trial at ``first_step``: from its initial rows when that is 0, otherwise (joining a
        trial already running, e.g. after a restart) from the first PSM measurement that arrives."""
        self.count_refused()  # the trial that ends: what its pose estimator refused
        self.trial = msg
        self.pending = None
        rate = msg.rate_hz
        H = max(8, int(np.ceil(self.cfg.history_s * rate)) + 2)
        sides = self.sides_of(msg.arm)
        self.instruments = [Instrument(s, self.model.instruments[s], self.cfg.filter, H) for s in sides]
        pa = PoseArrays([(self.model.instruments[s].mtm, self.model.instruments[s].psm,
                          self.model.instruments[s].orientation, self.model.instruments[s].jaw) for s in sides],
                        history=H)
        self.pose = PoseEstimator(pa) if pa.any else None
        # one compiled call per tick for every estimator (the delay-aware filter's); the others tick one by one
        self.live = LiveTick([(ins.filter, ins.baselines) for ins in self.instruments], self.pose) \
            if all(isinstance(ins.filter, SurgeonFilter) for ins in self.instruments) else None
        self.rotation_refused = 0
        self.ahead = int(self.cfg.max_ahead_ms * 1e-3 * rate) + 1
        self.window = H + self.ahead
        self.seen = (Seen(self.window), Seen(self.window))
        self.k = first_step
        self.started = first_step == 0
        if self.started:  # (on_control checked the rows' rotations)
            self._start(0, np.asarray(msg.initial_mtm, dtype=np.float64), np.asarray(msg.initial_psm,
                                                                                      dtype=np.float64))
        self.first_step = first_step
        self.done = False
        self.arrivals.clear()
        self.last_mtm = None
        self._begin_given(msg, sides, H)

    def _begin_given(self, msg: wire.TrialControl, sides, H: int) -> None:
        """Each given estimator for this trial (from its start only: joined mid-trial, they sit it out, counted)."""
        from tikf_services.patient_estimator.given import Given

        self.close_given()
        if not self.given_specs:
            return
        if self.first_step != 0:
            self.counters.inc("given_not_started_mid_trial", len(self.given_specs))
            return
        budget = int(1e6 * self.cfg.estimator_budget_ms) if self.cfg.estimator_budget_ms else int(1e9 / msg.rate_hz)
        pose_sides = tuple(s for s in sides if self.model.instruments[s].orientation is not None)
        self.given = [Given(spec, msg, self.model, sides, pose_sides, H, self.counters, budget, self.cfg.record_given)
                      for spec in self.given_specs]

    def close_given(self) -> None:
        for g in self.given:
            g.close()
        self.given = []

    def tick_given(self, k: int) -> list[tuple]:
        """Every given estimator's tick ``k`` on what the built-in one was fed (:meth:`tick`): (name, per side its
        fields, flags, compute ns) each."""
        fed, self.fed = self.fed, []
        return [(g.name, *g.tick(k, fed)) for g in self.given]

    def _start(self, step: int, mtm_row: np.ndarray, psm_row: np.ndarray) -> None:
        """Every estimator from these 38-value rows at ``step`` (the pose estimator first: a ValueError when a
        rotation in them is not one, nothing started)."""
        if self.pose is not None:
            self.pose.start(step, mtm_row, psm_row)
        for ins in self.instruments:
            ins.start(step, mtm_row, psm_row)

    def _join(self) -> bool:
        """Start every estimator from the newest measurement when joining a running trial (at its echo: the command
        index it measures), with the newest master row not after it. A sample whose rotation is not one is refused
        (counted): the next one may do."""
        arr = self.arrivals
        arr.pack()
        b = arr.buf[:arr.n]
        z, m = b[b[:, 0] == PSM], b[b[:, 0] == MASTER]
        if not z.shape[0]:
            return False
        zrow = z[int(np.argmax(z[:, 2]))]
        step = int(zrow[2])
        older = m[m[:, 1] <= step]
        if older.shape[0]:
            mrow = older[int(np.argmax(older[:, 1])), 3:]
        elif self.last_mtm is not None:
            mrow = np.asarray(self.last_mtm[1], dtype=np.float64)
        else:
            return False
        try:
            self._start(step, np.ascontiguousarray(mrow), np.ascontiguousarray(zrow[3:]))
        except ValueError as e:
            self.counters.inc("rejected_rotation")
            log.warning("not joining the trial at step %d yet: %s", step, e)
            return False
        self.started = True
        self.counters.inc("joined_mid_trial")
        return True

    def count_refused(self) -> None:
        """Count the rows the pose estimator refused since the last count (``rejected_rotation``)."""
        if self.pose is not None:
            n = int(self.pose.ps[PK.PS_BAD])
            if n > self.rotation_refused:
                self.counters.inc("rejected_rotation", n - self.rotation_refused)
                self.rotation_refused = n

    def tick(self, k: int):
        """Apply what arrived and advance to tick k; returns (per instrument (rows now, var now, commanded, var
        commanded — the filter's buffer —, zoh, dr), the pose outputs (I × OUT, the pose estimator's buffer; None
        without maps), age in ticks, compute ns), or Nones for the estimates before the first sample."""
        t = time.thread_time_ns()  # CPU time: the work itself, not preemption by others
        self.k = k
        if not self.started and not self._join():
            self.arrivals.clear()
            return None, None, None, time.thread_time_ns() - t
        arr = self.arrivals
        if self.live is not None:  # every estimator in one compiled call
            age = self.live.advance(k, arr)
            if self.given:
                self.fed = arr.added()
            arr.clear()
            return self.live.outs, self.pose.out if self.pose is not None else None, age, time.thread_time_ns() - t
        outs, age = [], 0
        for ins in self.instruments:  # the baselines in the position filter's compiled call
            b = ins.baselines
            out, age = ins.filter.advance_loop(max(k, ins.filter.k), arr, b, k)
            outs.append((out, b.zoh, b.dr))
        pose = self.pose.advance(k, arr) if self.pose is not None else None
        if self.given:
            self.fed = arr.added()
        arr.clear()
        return outs, pose, age, time.thread_time_ns() - t


def given_specs(estimators, learned_file: str | None) -> list:
    """The given estimators of ``--estimator`` (each checked) and the ``--learned`` predictor's, in that order."""
    from tikf.estimators import EstimatorError, learned, load_all

    specs = load_all(estimators)
    if learned_file:
        if "learned" in [s.name for s in specs]:
            raise EstimatorError("--learned: an --estimator is named learned already")
        specs.append(learned.spec(learned_file))
    return specs


def _finite(rows) -> bool:
    """Whether every number in the lists ``rows`` is finite: their sums first (finite only if every term is), then,
    when a sum is not (an overflow, or a NaN or infinity in it), each number."""
    s = 0.0
    for r in rows:
        s += sum(r)
    return math.isfinite(s) or all(math.isfinite(x) for r in rows for x in r)


FIELDS = tuple(wire.InstrumentEstimate.model_fields)  # in the order wire.encode writes them
# the pose outputs' layout (tikf.filters.pose_kernels), as the literal slices below read it
assert (PK.O_NOW_Q, PK.O_NOW_COV, PK.O_CMD_Q, PK.O_CMD_COV, PK.O_ZOH_Q, PK.O_DR_Q, PK.O_JAW, PK.O_JAW_VAR,
        PK.O_JAW_CMD, PK.O_JAW_CMD_VAR, PK.O_JAW_ZOH, PK.O_JAW_DR, PK.OUT) == (0, 4, 13, 17, 26, 30, *range(34, 41))
_ZERO = [0.0, 0.0, 0.0]


def instrument_fields(ins: Instrument, p, r) -> dict:
    """One instrument's :class:`wire.InstrumentEstimate` fields, in the order :func:`wire.encode` writes them, from
    its position rows ``p`` (now, var, commanded, var, zoh, dr as lists) and its pose outputs ``r`` (a list of OUT,
    or None)."""
    rot, jaw = r is not None and ins.has_rot, r is not None and ins.has_jaw
    return {"pos": p[0], "var": p[1], "commanded_pos": p[2], "commanded_var": p[3], "zoh_pos": p[4], "dr_pos": p[5],
            "quat": r[0:4] if rot else None, "quat_cov": r[4:13] if rot else None,
            "commanded_quat": r[13:17] if rot else None, "commanded_quat_cov": r[17:26] if rot else None,
            "zoh_quat": r[26:30] if rot else None, "dr_quat": r[30:34] if rot else None,
            "jaw": r[34] if jaw else None, "jaw_var": r[35] if jaw else None, "commanded_jaw": r[36] if jaw else None,
            "commanded_jaw_var": r[37] if jaw else None, "zoh_jaw": r[38] if jaw else None,
            "dr_jaw": r[39] if jaw else None}


class LocalService:
    """The part of a :class:`~tikf_services.runtime.Service` a :class:`Lane` uses, without Zenoh: its counters and
    gauges kept here, stats never published — for driving a Lane in-process (tests, benchmarks). ``stats_due``:
    whether each tick computes the gauges a published stats message would carry."""

    def __init__(self, stats_due: bool = False):
        from tikf_services.runtime import Counters

        self.counters, self.gauges, self._due = Counters(), {}, stats_due

    def maybe_publish_stats(self, force: bool = False) -> None:
        pass

    def stats_due(self) -> bool:
        return self._due

    def begin_trial(self, *_trial) -> None:
        self.counters.new_trial()


class Lane:
    """One session served by the estimator: its core, its Service (stats, liveliness), its publisher and the
    schedule of its current trial (tick k at start + (k + phase)·dt estimates tick k)."""

    def __init__(self, cfg: EstimatorConfig, svc: Service, core: EstimatorCore, pub, pub_given=None):
        self.cfg, self.svc, self.core, self.pub, self.pub_given = cfg, svc, core, pub, pub_given
        self.trial: wire.TrialControl | None = None
        self.counter = iter(range(2**62))

    def begin(self) -> int:
        """Start the pending trial (joining it at the current sample if it is under way); its first due time."""
        trial = self.core.pending
        period = 1e9 / trial.rate_hz
        now_step = int(np.floor((time.time_ns() - trial.start_time_ns) / period - self.cfg.tick_phase)) + 1
        self.core.begin(trial, first_step=now_step if now_step > 2 else 0)
        self.svc.begin_trial(trial.trial, trial.run)
        self.trial = trial
        self.period_ns = int(round(period))
        self.catch_up_ns = int(self.cfg.catch_up_ms * 1e6)
        # read both clocks now: building the filter above may have taken a while (numba loads its kernels)
        now_mono = time.monotonic_ns()
        self.t0 = now_mono + (trial.start_time_ns - time.time_ns()) + int(self.cfg.tick_phase * self.period_ns)
        self.k = self.core.first_step
        self.skipped = 0
        log.info("%s: trial %s run %d from sample %d, first tick in %.3f s", self.cfg.session, trial.trial, trial.run,
                 self.k, (self.t0 + self.k * self.period_ns - now_mono) / 1e9)
        return self.t0 + self.k * self.period_ns

    def _payload(self, k: int, late: int) -> tuple[bytes | None, float, int, int]:
        """Tick k's estimate of every instrument as bytes (None when a number is not finite), its age (ms), flags and
        compute time (ns)."""
        cfg, trial, core = self.cfg, self.trial, self.core
        outs, pose, age, compute = core.tick(k)
        instruments = {}
        if outs is None:  # joined mid-trial, no measurement yet: zeros and no pose, flagged
            age_ms, flags = 0.0, wire.NO_DATA | wire.STALE
            for ins in core.instruments:
                instruments[ins.side] = instrument_fields(ins, (_ZERO,) * 6, None)
        else:
            age_ms = age * 1e3 / trial.rate_hz
            flags = wire.STALE if age_ms > cfg.watchdog_ms else 0
            prows = pose.tolist() if pose is not None else None
            if prows is not None and not _finite(prows):
                return None, age_ms, flags, compute
            for i, (ins, (out, zoh, dr)) in enumerate(zip(core.instruments, outs, strict=True)):
                rows = (*out.tolist(), zoh.tolist(), dr.tolist())
                if not _finite(rows):
                    return None, age_ms, flags, compute
                instruments[ins.side] = instrument_fields(ins, rows, prows[i] if prows is not None else None)
        payload = wire.encode_fields(wire.Estimate, cfg.session, seq=next(self.counter), step=k,
                                     sample_time_ns=k * self.period_ns, publish_time_ns=time.time_ns(),
                                     filter=cfg.filter, instruments=instruments, age_ms=age_ms, flags=flags,
                                     late_ns=late, compute_ns=compute, trial=trial.trial)
        return payload, age_ms, flags, compute

    def tick(self, now_mono: int, outbox: list | None = None) -> int | None:
        """Run the due tick (skipping ahead after a stall of more than a period); the next due time or None.
        The estimate is put at once, or appended to ``outbox`` as (publisher, payload) for the caller to put."""
        svc, core, trial = self.svc, self.core, self.trial
        due = self.t0 + self.k * self.period_ns
        late = now_mono - due
        jump = ticks_to_skip(late, self.period_ns, self.catch_up_ns)
        if jump:  # a long stall: skip to the current sample
            self.skipped += jump
            svc.counters.inc("skipped", jump)
            self.k += jump
            late = now_mono - (self.t0 + self.k * self.period_ns)
        if self.k >= trial.n_samples or core.pending is not None:
            return self.finish()
        payload, age_ms, flags, compute = self._payload(self.k, late)
        if payload is None:  # a diverged filter: nothing to send, the watchdog and the monitor see the gap
            svc.counters.inc("nonfinite_estimates")
        elif outbox is None:
            self.pub.put(payload)
        else:
            outbox.append((self.pub, payload))
        if payload is not None:
            svc.counters.inc("published")
        if core.given and core.started:
            self._publish_given(outbox)
        if late > 1_000_000:
            svc.counters.inc("late")
        if flags & wire.STALE:
            svc.counters.inc("stale_ticks")
        if svc.stats_due():
            self._gauges(age_ms, compute)
        svc.maybe_publish_stats()
        self.k += 1
        if self.k >= trial.n_samples:
            return self.finish()
        return self.t0 + self.k * self.period_ns

    def _gauges(self, age_ms: float, compute: int) -> None:
        svc, core = self.svc, self.core
        svc.gauges["age_ms"] = age_ms
        svc.gauges["compute_us"] = compute / 1e3
        for ins in core.instruments:
            for name, v in ins.filter.counters().items():
                svc.gauges[f"filter_{ins.side}_{name}"] = float(v)
        if core.pose is not None:
            core.count_refused()
            for name, v in core.pose.counters().items():
                if name != "rejected_rotation":  # a counter (above), not a gauge
                    svc.gauges[f"pose_{name}"] = float(v)

    def _publish_given(self, outbox: list | None) -> None:
        """The given estimators' tick, after the built-in estimate is out (their compute does not delay it)."""
        k, core = self.k, self.core
        for name, fields, flags, compute in core.tick_given(k):
            payload = wire.encode_fields(wire.GivenEstimate, self.cfg.session, seq=k, step=k,
                                         sample_time_ns=k * self.period_ns, publish_time_ns=time.time_ns(),
                                         estimator=name, instruments=fields, flags=flags, compute_ns=compute,
                                         trial=self.trial.trial)
            if self.pub_given is None:
                continue
            if outbox is None:
                self.pub_given.put(payload)
            else:
                outbox.append((self.pub_given, payload))
            self.svc.counters.inc(f"given_published_{name}")
            self.svc.gauges[f"given_compute_us_{name}"] = compute / 1e3

    def finish(self) -> None:
        trial = self.trial
        self.core.close_given()
        self.core.done = True  # what arrives from now on is only counted
        self.core.count_refused()
        self.svc.maybe_publish_stats(force=True)
        log.info("%s: trial %s run %d done at sample %d, %d ticks skipped", self.cfg.session, trial.trial,
                 trial.run, self.k, self.skipped)
        self.trial = None
        return None
