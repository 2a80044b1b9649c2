"""The patient-estimator without Zenoh: :class:`EstimatorCore` takes decoded messages and ticks the filter;
:class:`Lane` runs one session's trial schedule around it."""

from __future__ import annotations

import time

import numpy as np
from pydantic import Field

from tikf.data.columns import column_slice
from tikf.evaluate import output_column
from tikf.filters import LIVE, Arrays, Arrivals
from tikf.model import StateSpaceModel
from tikf_services import wire
from tikf_services.config import ServiceConfig
from tikf_services.runtime import Service, log, ticks_to_skip


class EstimatorConfig(ServiceConfig):
    model: str | None = Field(None, description="model JSON from `tikf sysid` (default: the built-in model "
                              "for the synthetic generator)")
    filter: str = Field("tikf", pattern=r"^(tikf|paper|zoh)$", description="estimator")
    watchdog_ms: float = Field(100.0, gt=0, le=60_000, description="STALE when the newest measurement is older")
    history_s: float = Field(1.0, gt=0, le=60, description="how far back a late sample is still applied")
    tick_phase: float = Field(0.5, ge=0, lt=1, description="tick k runs at (k + phase) sample periods")
    sessions: list[str] = Field([], description="serve several sessions from this one process (default: --session)")
    catch_up_ms: float = Field(20.0, ge=0, le=10_000, description="after a stall up to this long, run the ticks "
                               "that fell due at once (late); after a longer one, skip to the current sample")
    batch_ms: float | None = Field(None, ge=0, le=10, description="run the ticks that fall due within this window "
                                   "together and put their estimates in one burst (default: 0 for one session, "
                                   "1 for several — a lone put wakes Zenoh's sender, one in a burst is far cheaper)")


# counter names by kind (0 master, 1 PSM): made once, not per message
_RECEIVED = ("received_mtm", "received_psm")
_REJECTED = (("rejected_duplicate_mtm", "rejected_future_mtm"), ("rejected_duplicate_psm", "rejected_future_psm"))


class EstimatorCore:
    """The estimator without Zenoh: feed it decoded messages and call :meth:`tick`, both from the loop's thread."""

    def __init__(self, cfg: EstimatorConfig, model: StateSpaceModel, counters):
        self.cfg = cfg
        self.model = model
        self.ar = Arrays.of(model)
        self.counters = counters
        self.trial: wire.TrialControl | None = None
        self.pending: wire.TrialControl | None = None
        self.filter = None
        self.seen: dict[int, set] = {0: set(), 1: set()}
        self._mtm_cols = self.ar.columns  # raw master columns, all < 38
        out = output_column(model)  # "psm_right.pos"
        sl = column_slice(out)
        self._psm_cols = np.arange(sl.start, sl.stop) - 38
        self.arm = out.split(".")[0].split("_")[1]
        # what arrived since the last tick, as whole wire rows (the filter reads its columns)
        self.arrivals = Arrivals(self._mtm_cols, self._psm_cols, width=38)
        self.done = True
        self.last_mtm: tuple[int, object] | None = None

    # messages ---------------------------------------------------------------------------------
    def on_control(self, msg: wire.TrialControl) -> None:
        if msg.event == "start":
            if msg.arm != self.arm:
                self.counters.inc("rejected_arm")
                log.error("trial %s estimates the %s arm; the model is for the %s arm", msg.trial, msg.arm,
                          self.arm)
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
            self.pending = msg
        # an "end" changes nothing here: the loop ends the trial after its last sample's tick

    def on_sample(self, kind: int, msg) -> None:
        """kind 0: master, 1: PSM. Counted as received, or rejected as a duplicate or beyond the trial; held
        for the next tick while the trial runs (after its end only counted). Before any trial: ignored."""
        if self.trial is None:
            return
        seq = msg.seq
        seen = self.seen[kind]
        if seq >= self.trial.n_samples or seq in seen:
            self.counters.inc(_REJECTED[kind][seq >= self.trial.n_samples])
            return
        seen.add(seq)
        self.counters.inc(_RECEIVED[kind])
        if self.done:
            return
        if kind == 0:
            self.arrivals.add(0, seq, msg.mtm)
            if self.last_mtm is None or seq > self.last_mtm[0]:
                self.last_mtm = (seq, msg.mtm)
        else:
            self.arrivals.add(1, seq, msg.psm)

    # the loop ----------------------------------------------------------------------------------
    def begin(self, msg: wire.TrialControl, first_step: int = 0) -> None:
        """Start following a trial at ``first_step``: from its initial rows when that is 0, otherwise (joining a
        trial already running, e.g. after a restart) from the first PSM measurement that arrives."""
        self.trial = msg
        self.pending = None
        rate = msg.rate_hz
        self.filter = LIVE[self.cfg.filter](self.model, history=max(8, int(np.ceil(self.cfg.history_s * rate)) + 2))
        self.started = first_step == 0
        if self.started:
            raw0 = np.asarray(msg.initial_mtm, dtype=np.float64)[self._mtm_cols]
            z0 = np.asarray(msg.initial_psm, dtype=np.float64)[self._psm_cols]
            self.filter.start(0, raw0, z0)
        self.first_step = first_step
        self.seen = {0: set(), 1: set()}
        self.done = False
        self.arrivals.clear()
        self.last_mtm = None

    def _join(self) -> bool:
        """Start the filter from the newest measurement when joining a running trial."""
        (in_s, in_v), (z_s, z_v) = self.arrivals.held(0), self.arrivals.held(1)
        if not z_s.size:
            return False
        j = int(np.argmax(z_s))
        step = int(z_s[j])
        older = np.flatnonzero(in_s <= step)
        if older.size:
            raw = in_v[older[np.argmax(in_s[older])]]
        elif self.last_mtm is not None:
            raw = np.asarray(self.last_mtm[1], dtype=np.float64)[self._mtm_cols]
        else:
            return False
        self.filter.start(step, raw, z_v[j])
        self.started = True
        self.counters.inc("joined_mid_trial")
        return True

    def tick(self, k: int) -> tuple[np.ndarray, np.ndarray, int, int]:
        """Apply what arrived and advance to sample k; returns (pos, var, age_steps, compute_ns) — pos and var
        are the filter's buffers, valid until the next tick."""
        t = time.thread_time_ns()  # CPU time: the work itself, not preemption by others
        if not self.started and not self._join():
            self.arrivals.clear()
            return None, None, None, time.thread_time_ns() - t
        pos, var, age = self.filter.advance_rows(max(k, self.filter.k), self.arrivals)
        self.arrivals.clear()
        return pos, var, age, time.thread_time_ns() - t


class Lane:
    """One session served by the estimator: its core, its Service (stats, liveliness), its publisher and the
    schedule of its current trial (tick k at start + (k + phase)·dt estimates sample k)."""

    def __init__(self, cfg: EstimatorConfig, svc: Service, core: EstimatorCore, pub):
        self.cfg, self.svc, self.core, self.pub = cfg, svc, core, pub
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

    def tick(self, now_mono: int, outbox: list | None = None) -> int | None:
        """Run the due tick (skipping ahead after a stall of more than a period); the next due time or None.
        The estimate is put at once, or appended to ``outbox`` as (publisher, payload) for the caller to put."""
        cfg, svc, core, trial = self.cfg, self.svc, self.core, self.trial
        due = self.t0 + self.k * self.period_ns
        late = now_mono - due
        jump = ticks_to_skip(late, self.period_ns, self.catch_up_ns)
        if jump:  # a long stall: skip to the current sample
            self.skipped += jump
            svc.counters.inc("skipped", jump)
            self.k += jump
            due = self.t0 + self.k * self.period_ns
            late = now_mono - due
        k = self.k
        if k >= trial.n_samples or core.pending is not None:
            return self.finish()
        pos, var, age, compute = core.tick(k)
        if pos is None:  # joined mid-trial, no measurement yet
            pos, var, age_ms, flags = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0, wire.NO_DATA | wire.STALE
        else:
            age_ms = age * 1e3 / trial.rate_hz
            flags = wire.STALE if age_ms > cfg.watchdog_ms else 0
            pos, var = pos.tolist(), var.tolist()
        if wire.finite(pos) and wire.finite(var):
            payload = wire.encode_estimate(cfg.session, next(self.counter), k, k * self.period_ns, time.time_ns(),
                                           cfg.filter, pos, var, age_ms, flags, late, compute, trial.trial)
            if outbox is None:
                self.pub.put(payload)
            else:
                outbox.append((self.pub, payload))
            svc.counters.inc("published")
        else:  # a diverged filter: nothing to send, the watchdog and the monitor see the gap
            svc.counters.inc("nonfinite_estimates")
        if late > 1_000_000:
            svc.counters.inc("late")
        if flags & wire.STALE:
            svc.counters.inc("stale_ticks")
        if svc.stats_due():
            svc.gauges["age_ms"] = age_ms
            svc.gauges["compute_us"] = compute / 1e3
            for name, v in core.filter.counters().items():
                svc.gauges[f"filter_{name}"] = float(v)
        svc.maybe_publish_stats()
        self.k += 1
        if self.k >= trial.n_samples:
            return self.finish()
        return self.t0 + self.k * self.period_ns

    def finish(self) -> None:
        trial = self.trial
        self.core.done = True  # what arrives from now on is only counted
        self.svc.maybe_publish_stats(force=True)
        log.info("%s: trial %s run %d done at sample %d, %d ticks skipped", self.cfg.session, trial.trial,
                 trial.run, self.k, self.skipped)
        self.trial = None
        return None


