"""The patient-estimator without Zenoh — it sits at the **surgeon side**, where the master is local: the commands
come straight from the console (``mtm/raw``), the PSM samples, with the command they had applied, over the
backward link (``psm/net``). :class:`EstimatorCore` takes decoded messages and ticks the filter; :class:`Lane`
runs one session's trial schedule around it and publishes ``now``, ``commanded`` and the baselines each tick."""

from __future__ import annotations

import time
from typing import Literal

import numpy as np
from pydantic import Field

from tikf.data.columns import column_slice
from tikf.filters import LIVE, Arrays, Arrivals, Baselines
from tikf.model import StateSpaceModel, output_column
from tikf_services import wire
from tikf_services.config import WindowConfig
from tikf_services.runtime import Seen, Service, log, ticks_to_skip

MASTER, PSM = 0, 1  # the kinds of rows the estimator takes


class EstimatorConfig(WindowConfig):
    model: str | None = Field(None, description="model JSON from `tikf sysid` (default: the built-in model "
                              "for the synthetic generator)")
    filter: Literal["tikf", "paper", "zoh"] = Field("tikf", description="estimator")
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


# counter names by kind: made once, not per message
_RECEIVED = ("received_mtm", "received_psm")
_DUPLICATE = ("rejected_duplicate_mtm", "rejected_duplicate_psm")
_FUTURE = ("rejected_future_mtm", "rejected_future_psm")
_STALE = ("rejected_stale_mtm", "rejected_stale_psm")


class EstimatorCore:
    """The estimator without Zenoh: feed it decoded messages and call :meth:`tick`, both from the loop's thread."""

    def __init__(self, cfg: EstimatorConfig, model: StateSpaceModel, counters):
        self.cfg = cfg
        self.model = model
        self.ar = Arrays.of(model)
        self.counters = counters
        self.trial: wire.TrialControl | None = None
        self.pending: wire.TrialControl | None = None
        self.filter = self.baselines = None
        self._mtm_cols = self.ar.columns  # raw master columns, all < 38
        out = output_column(model)  # "psm_right.pos"
        sl = column_slice(out)
        self._psm_cols = np.arange(sl.start, sl.stop) - 38
        self.arm = out.split(".")[0].split("_")[1]
        # what arrived since the last tick, as whole wire rows (the filter reads its columns)
        self.arrivals = Arrivals(self._mtm_cols, self._psm_cols, width=38)
        self.done = True
        self.counted_after_end = False
        self.k = 0  # the current tick (the window's centre for sequence numbers)
        self.ahead = self.window = 1
        self.seen = (Seen(1), Seen(1))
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
        self.trial = msg
        self.pending = None
        rate = msg.rate_hz
        H = max(8, int(np.ceil(self.cfg.history_s * rate)) + 2)
        self.filter = LIVE[self.cfg.filter](self.model, history=H)
        self.baselines = Baselines(self.model, history=H)
        self.ahead = int(self.cfg.max_ahead_ms * 1e-3 * rate) + 1
        self.window = H + self.ahead
        self.seen = (Seen(self.window), Seen(self.window))
        self.k = first_step
        self.started = first_step == 0
        if self.started:
            raw0 = np.asarray(msg.initial_mtm, dtype=np.float64)[self._mtm_cols]
            z0 = np.asarray(msg.initial_psm, dtype=np.float64)[self._psm_cols]
            self.filter.start(0, raw0, z0)
            self.baselines.start(0, raw0, z0)
        self.first_step = first_step
        self.done = False
        self.arrivals.clear()
        self.last_mtm = None

    def _join(self) -> bool:
        """Start the filter from the newest measurement when joining a running trial (at its echo: the command
        index it measures)."""
        (in_s, in_v), (z_s, z_v) = self.arrivals.held(MASTER), self.arrivals.held(PSM)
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
        self.baselines.start(step, raw, z_v[j])
        self.started = True
        self.counters.inc("joined_mid_trial")
        return True

    def tick(self, k: int):
        """Apply what arrived and advance to tick k; returns (rows now, var now, commanded, var commanded — the
        filter's buffer —, zoh, dr, age in ticks, compute ns), or None for the estimates before the first sample."""
        t = time.thread_time_ns()  # CPU time: the work itself, not preemption by others
        self.k = k
        if not self.started and not self._join():
            self.arrivals.clear()
            return None, None, None, None, time.thread_time_ns() - t
        out, age = self.filter.advance_loop(max(k, self.filter.k), self.arrivals)
        zoh, dr = self.baselines.advance(k, self.arrivals)
        self.arrivals.clear()
        return out, zoh, dr, age, time.thread_time_ns() - t


class Lane:
    """One session served by the estimator: its core, its Service (stats, liveliness), its publisher and the
    schedule of its current trial (tick k at start + (k + phase)·dt estimates tick k)."""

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

    def _payload(self, k: int, late: int) -> tuple[bytes | None, float, int, int]:
        """Tick k's estimate as bytes (None when not finite), its age (ms), flags and compute time (ns)."""
        cfg, trial = self.cfg, self.trial
        out, zoh, dr, age, compute = self.core.tick(k)
        if out is None:  # joined mid-trial, no measurement yet
            zero = [0.0, 0.0, 0.0]
            rows, age_ms, flags = (zero, zero, zero, zero, zero, zero), 0.0, wire.NO_DATA | wire.STALE
        else:
            age_ms = age * 1e3 / trial.rate_hz
            flags = wire.STALE if age_ms > cfg.watchdog_ms else 0
            rows = (*out.tolist(), zoh.tolist(), dr.tolist())
        if not all(wire.finite(r) for r in rows):
            return None, age_ms, flags, compute
        pos, var, cpos, cvar, zpos, dpos = rows
        payload = wire.encode_fields(wire.Estimate, cfg.session, seq=next(self.counter), step=k,
                                     sample_time_ns=k * self.period_ns, publish_time_ns=time.time_ns(),
                                     filter=cfg.filter, pos=pos, var=var, commanded_pos=cpos, commanded_var=cvar,
                                     zoh_pos=zpos, dr_pos=dpos, age_ms=age_ms, flags=flags, late_ns=late,
                                     compute_ns=compute, trial=trial.trial)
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
