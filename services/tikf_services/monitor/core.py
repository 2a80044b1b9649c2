"""The monitor's scoring core: :class:`MonitorCore` follows each trial from decoded messages — the truth, the
impaired streams, the estimates, every service's stats and liveliness — and computes the live figures and the
report; each instrument of the trial (its ``arm``: right, left or both) is kept and scored — position, orientation,
jaw of every estimate — by an :class:`~tikf_services.monitor.instruments.Instrument`. It knows nothing of Zenoh (a
test feeds it messages). Times: ``recv_ns`` arguments are wall-clock
receive times (``time.time_ns()``), comparable with the messages' ``publish_time_ns``.

Every message is checked before it is used, in O(1) and against :class:`MonitorLimits` (bounds with their units):
a publish time too far from the receive time, a sequence number beyond the trial or too far from the trial's clock
(its announced start and rate, read on the receive time), a repeat, an end announced before the trial's last sample
are counted by stream and reason (``samples.rejected``, ``rejects``) and skipped. The per-trial arrays grow with the
trial clock, never beyond ``max_trial_samples``, whatever ``n_samples`` a start announces. A service whose
heartbeat stands (or whose stats stop) for ``stuck_after_s`` while its liveliness token is there is ``stuck``.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter

import numpy as np
from pydantic import Field

from tikf.metrics import error_mm, fit_percent
from tikf_services import wire
from tikf_services.config import Window
from tikf_services.monitor.instruments import (
    GivenTrack,
    Hist,
    Instrument,
    PositionScore,
    grown,
    truth_of,
    truth_quaternions,
)

log = logging.getLogger("tikf.monitor")

NAME = "monitor"
SCHEMA = "tikf-monitor-report/1"
MIN_CAPACITY = 1024  # per-trial arrays start this long and double as the trial clock advances
MAX_LIST = 1000  # STALE intervals / liveliness gaps kept (all are counted)
MAX_SERVICES = 256  # services followed (stats, tokens); names beyond are counted, never kept
MAX_GIVEN = 16  # given estimators followed; names beyond are counted, never kept
LIVE_TAIL = 100_000  # the live latency percentiles look at the newest this many steps
LATE_NS = 1_000_000  # a tick that starts more than 1 ms after its schedule is late
EXPECT = [s for s in wire.SERVICES if s != "router"]
# the histograms' bucket bounds (Prometheus ``le``): delays, latencies and measurement ages (s)
DELAY_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.02, 0.035, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0, 2.5)


class MonitorLimits(Window):
    """The monitor's plausibility bounds and health bound (also settings of ``tikf monitor`` and ``tikf report``)."""

    stuck_after_s: float = Field(3.0, gt=0, le=3600, description="a service whose liveliness token is there but whose "
                                 "heartbeat has not advanced (or whose stats have not come) for this long is stuck")
    end_slack_ms: float = Field(1_000.0, ge=0, le=3_600_000, description="an end announced earlier than this before "
                                "the trial's last sample time is counted (early_end) and ignored")
    max_trial_samples: int = Field(2_000_000, ge=1, le=100_000_000, description="the per-trial arrays never grow "
                                   "beyond this many samples (what lies beyond is counted)")


def limits_of(cfg) -> MonitorLimits:
    """The :class:`MonitorLimits` of a configuration that has their fields (MonitorConfig, ReportConfig)."""
    return MonitorLimits(**{k: getattr(cfg, k) for k in MonitorLimits.model_fields})


def _num(x) -> float | None:
    """A plain float, or None when missing or not finite."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _plain(obj):
    """The same structure in plain JSON types (no numpy scalars, no NaN/inf)."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        return _num(obj)
    return obj


def _dist(v: np.ndarray) -> dict:
    """n, mean, p50, p99, max and std of the finite values."""
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    if not v.size:
        return {"n": 0, "mean": None, "p50": None, "p99": None, "max": None, "std": None}
    p50, p99 = np.percentile(v, [50, 99])
    return {"n": int(v.size), "mean": _num(v.mean()), "p50": _num(p50), "p99": _num(p99), "max": _num(v.max()),
            "std": _num(v.std())}


class _Stream:
    """What arrived of one impaired stream: which seqs, first-arrival delay, reorders, duplicates."""

    def __init__(self, n: int):
        self.seen = np.zeros(n, bool)
        self.delay_ms = np.zeros(n, np.float64)
        self.transport_ms = np.zeros(n, np.float64)  # the delay beyond the shaper's: the pipeline's own hops
        self.recv_ns = np.full(n, -1, np.int64)  # first arrival, wall clock
        self.received = self.distinct = self.reordered = self.duplicates = self.out_of_range = 0
        self.max_seq = -1
        self.max_delay_ns = 0
        self.delay_hist = Hist(DELAY_BUCKETS_S)  # first-arrival delays (s)

    def grow(self, n: int) -> None:
        self.seen, self.delay_ms = grown(self.seen, n), grown(self.delay_ms, n)
        self.transport_ms = grown(self.transport_ms, n)
        self.recv_ns = np.concatenate([self.recv_ns[:n], np.full(max(0, n - self.recv_ns.size), -1, np.int64)])

    def add(self, seq: int, publish_ns: int, recv_ns: int, injected_ns: int = 0) -> bool:
        """Count one arrival (``injected_ns``: the delay the shaper gave it); False for a duplicate."""
        self.received += 1
        if seq >= self.seen.size:
            self.out_of_range += 1
            return True
        if self.seen[seq]:
            self.duplicates += 1
            return False
        if seq < self.max_seq:
            self.reordered += 1
        self.max_seq = max(self.max_seq, seq)
        self.seen[seq] = True
        self.distinct += 1
        self.delay_ms[seq] = (recv_ns - publish_ns) / 1e6
        self.recv_ns[seq] = recv_ns
        self.transport_ms[seq] = (recv_ns - publish_ns - injected_ns) / 1e6
        self.delay_hist.add((recv_ns - publish_ns) / 1e9)
        self.max_delay_ns = max(self.max_delay_ns, recv_ns - publish_ns)
        return True

    def figures(self, eligible: np.ndarray | None = None) -> dict:
        hi = self.max_seq + 1
        d = _dist(self.delay_ms[:hi][self.seen[:hi]])
        t = _dist(self.transport_ms[:hi][self.seen[:hi]])
        out = {"received": self.received, "distinct": self.distinct, "reordered": self.reordered,
               "duplicates": self.duplicates, "out_of_range": self.out_of_range,
               "delay_ms": {k: d[k] for k in ("mean", "p50", "p99", "max")}, "jitter_ms": d["std"],
               "transport_ms": {k: t[k] for k in ("p50", "p99")}}
        if eligible is not None:
            n = int(eligible.sum())
            got = int((self.seen & eligible).sum())
            out["loss"] = 1.0 - got / n if n else None
            out["loss_basis"] = n
        return out


BASELINES = ("commanded", "zoh", "dr")  # scored beside ``now``


class MonitorCore:
    """The monitor's state and figures for the current trial (pure logic: feed it decoded messages).

    ``count(reason)``, when set, is called for every message the core refuses (the service counts it too, as
    ``rejected_<reason>``), and with ``rotation_truth`` for every instrument of a truth message whose rotation
    block (``psm`` or ``psm_commanded``) is not a rotation: the message is used, that orientation is not scored."""

    def __init__(self, window_s: float = 5.0, expect_services=EXPECT, settle_s: float = 1.0,
                 limits: MonitorLimits | None = None):
        self.window_s = window_s
        self.expect = list(expect_services)
        self.settle_ns = int(settle_s * 1e9)  # a truth sample this old should have arrived on psm/net
        self.limits = limits or MonitorLimits()
        lim = self.limits
        self.clock_ns = int(lim.max_clock_offset_ms * 1e6)
        self.stuck_ns = int(lim.stuck_after_s * 1e9)
        self.alive: dict[str, dict] = {}
        self.health: dict[str, dict] = {}  # by service: heartbeat, when it last advanced, stuck intervals
        self.stats: dict[str, wire.ServiceStats] = {}
        self.rejects: Counter = Counter()  # the monitor's own rejects since it started, by reason
        self.rejects_where: Counter = Counter()
        self.count = None
        self._ready: list[dict] = []
        self._reset(None, None)

    # --- per-trial state -------------------------------------------------------------------------
    def _reset(self, trial: wire.TrialControl | None, recv_ns: int | None) -> None:
        self.trial = trial
        self.trial_stats: dict[str, wire.ServiceStats] = {}
        self.start_recv_ns = recv_ns
        self.end_recv_ns: int | None = None
        self.reported = False
        lim = self.limits
        self.n = trial.n_samples if trial else 0  # as announced: nothing is sized by it
        self.limit = min(self.n, lim.max_trial_samples)  # the arrays never grow beyond this
        self.cap = 0
        if trial:
            rate = trial.rate_hz
            self.ahead = int(lim.max_ahead_ms * 1e-3 * rate) + 1
            self.behind = int(lim.max_behind_ms * 1e-3 * rate) + 1
            self.last_sample_ns = trial.start_time_ns + int((trial.n_samples - 1) * 1e9 / rate)
        sides = () if trial is None else wire.SIDES if trial.arm == "both" else (trial.arm,)
        self.ins = {s: Instrument(s) for s in sides}  # every instrument's truth, estimates and scores
        self.lead = sides[0] if sides else "right"  # the instrument of ``accuracy``: the right one if there
        self.truth_echo = np.zeros(0, np.int64)
        self.truth_pub = np.zeros(0, np.int64)
        self.truth_recv = np.zeros(0, np.int64)
        self.truth_has = np.zeros(0, bool)
        self.truth_count = self.truth_dup = 0
        self.truth_max = -1
        self.psm_net = _Stream(0)
        self.mtm_net = _Stream(0)
        self.est_recv = np.zeros(0, np.int64)
        self.est_pub = np.zeros(0, np.int64)  # when the estimator ran each tick (its estimate's publish time)
        self.est_has = np.zeros(0, bool)
        self.est_age_ms = np.zeros(0)  # the age of the estimator's newest measurement at each tick
        self.age_hist = Hist(DELAY_BUCKETS_S)  # those ages (s), per estimate
        self.latency_hist = Hist(DELAY_BUCKETS_S)  # robot's sample published → its estimate received (s)
        self.est_max = -1
        self.al_max = -1
        self.ticks = self.late = self.stale = self.no_data = 0
        self.late_ns = np.zeros(0, np.int64)  # per estimate received (grown as they come)
        self.compute_ns = np.zeros(0, np.int64)
        self.alarming = False
        self.intervals: list[dict] = []
        self.n_intervals = 0
        self._open: dict = {}
        self.filters: Counter = Counter()
        self.given: dict[str, GivenTrack] = {}  # the given estimators' estimates (estimate/given), by name
        self.ignored: Counter = Counter()
        self.refused: Counter = Counter()  # this trial's messages refused, by "stream:reason"
        self._baseline = {s: (m.pid, dict(m.counters)) for s, m in self.stats.items()}

    _PER_SAMPLE = ("truth_echo", "truth_pub", "truth_recv", "truth_has", "est_recv", "est_pub", "est_has",
                   "est_age_ms")

    def _ensure(self, seq: int) -> None:
        """Room for sample ``seq`` (< ``limit``): the arrays double, so growing costs O(1) per sample."""
        if seq < self.cap:
            return
        n = min(self.limit, max(seq + 1, 2 * self.cap, MIN_CAPACITY))
        for name in self._PER_SAMPLE:
            setattr(self, name, grown(getattr(self, name), n))
        for ins in self.ins.values():
            ins.grow(n)
        self.psm_net.grow(n)
        self.mtm_net.grow(n)
        self.cap = n

    def _finish(self) -> None:
        self._ready.append(self.report())
        self.reported = True

    # --- plausibility (O(1) per message) ------------------------------------------------------------
    def _refuse(self, stream: str, reason: str) -> None:
        self.refused[f"{stream}:{reason}"] += 1
        self.on_reject(reason, stream)
        if self.count is not None:
            self.count(reason)

    def _clock_ok(self, stream: str, publish_ns: int, recv_ns: int | None) -> bool:
        """The publish time is within ``max_clock_offset_ms`` of the receive time (or there is none to compare)."""
        if recv_ns is None or not self.clock_ns or abs(publish_ns - recv_ns) <= self.clock_ns:
            return True
        self._refuse(stream, "clock")
        return False

    def _step(self, recv_ns: int) -> int:
        """The trial's clock at ``recv_ns``: the sample due then by the announced start and rate."""
        return math.floor((recv_ns - self.trial.start_time_ns) * self.trial.rate_hz / 1e9)

    def _plausible(self, stream: str, what: str, seq: int, publish_ns: int, recv_ns: int) -> bool:
        """A sample or estimate of the trial that can be used: publish time, beyond the trial, ahead of or behind
        its clock (refused, by reason); beyond ``max_trial_samples`` (ignored, counted). Grows the arrays to it."""
        if not self._clock_ok(stream, publish_ns, recv_ns):
            return False
        if self.trial is None:
            self.ignored[f"{what}_no_trial"] += 1
            return False
        if seq >= self.n:
            self._refuse(stream, "beyond_trial")
            return False
        k = self._step(recv_ns)
        if seq > k + self.ahead:
            self._refuse(stream, "future")
            return False
        if seq < k - self.behind:
            self._refuse(stream, "stale")
            return False
        if seq >= self.limit:
            self.ignored[f"{what}_beyond_max_trial_samples"] += 1
            return False
        self._ensure(seq)
        return True

    # --- inputs ----------------------------------------------------------------------------------
    def on_control(self, msg: wire.TrialControl, recv_ns: int) -> None:
        if not self._clock_ok(wire.CONTROL, msg.publish_time_ns, recv_ns):
            return
        cur = self.trial
        same = cur is not None and (msg.trial, msg.run) == (cur.trial, cur.run)
        if msg.event == "start":
            if same and msg.start_time_ns == cur.start_time_ns:
                return  # a repeated start of the running trial
            if cur is not None and not self.reported:
                self._finish()  # a new trial began before the last one's report: report it as it stands
            self._reset(msg, recv_ns)
        elif not same or self.end_recv_ns is not None or self.reported:
            self.ignored["control_end_of_other_trial"] += 1
        elif recv_ns < self.last_sample_ns - self.limits.end_slack_ms * 1e6:
            self._refuse(wire.CONTROL, "early_end")  # before the trial's last sample: forged, or another clock
        else:
            self.end_recv_ns = recv_ns

    def on_truth(self, m: wire.Truth, recv_ns: int) -> None:
        if not self._plausible(wire.TRUTH, "truth", m.seq, m.publish_time_ns, recv_ns):
            return
        if self.truth_has[m.seq]:
            self.truth_dup += 1
            self._refuse(wire.TRUTH, "duplicate")
            return
        self._truth_rows(m)
        self.truth_echo[m.seq] = m.command_seq
        self.truth_pub[m.seq] = m.publish_time_ns
        self.truth_recv[m.seq] = recv_ns
        self.truth_has[m.seq] = True
        self.truth_count += 1
        self.truth_max = max(self.truth_max, m.seq)
        if self.est_has[m.seq]:
            self._align(m.seq)

    def _truth_rows(self, m: wire.Truth) -> None:
        """Every instrument's truth of the tick; a rotation block that is not a rotation is counted
        (``rotation_truth``) and leaves that orientation unscored."""
        if not self.ins:
            return
        blocks = np.array([row[i.rot_sl] for i in self.ins.values() for row in (m.psm, m.psm_commanded)],
                          np.float64).reshape(-1, 3, 3)
        quats, oks = truth_quaternions(blocks)
        for j, ins in enumerate(self.ins.values()):
            ins.on_truth(m.seq, m.psm, m.psm_commanded, quats[2 * j:2 * j + 2], oks[2 * j:2 * j + 2])
            if not (oks[2 * j] and oks[2 * j + 1]) and self.count is not None:
                self.count("rotation_truth")

    def _on_net(self, stream: str, link: _Stream, m, recv_ns: int) -> None:
        if self._plausible(stream, stream.replace("/", "_"), m.seq, m.publish_time_ns, recv_ns) and \
                not link.add(m.seq, m.publish_time_ns, recv_ns, m.injected_delay_ns):
            self._refuse(stream, "duplicate")

    def on_net_psm(self, m: wire.PsmSample, recv_ns: int) -> None:
        self._on_net(wire.PSM_NET, self.psm_net, m, recv_ns)

    def on_net_mtm(self, m: wire.MtmSample, recv_ns: int) -> None:
        self._on_net(wire.MTM_NET, self.mtm_net, m, recv_ns)

    def on_estimate(self, e: wire.Estimate, recv_ns: int) -> None:
        if e.trial and self.trial is not None and e.trial != self.trial.trial:
            self.ignored["estimate_other_trial"] += 1
            return
        if not self._plausible(wire.ESTIMATE, "estimate", e.step, e.publish_time_ns, recv_ns):
            return
        if self.est_has[e.step]:
            self._refuse(wire.ESTIMATE, "duplicate")  # the first estimate of a step is the one scored
            return
        if e.flags & wire.NO_DATA:
            self.no_data += 1
            return
        i = self.ticks
        self.ticks += 1
        self.late += e.late_ns > LATE_NS
        if i < self.limit + 10_000:
            if i >= self.late_ns.size:
                n = min(self.limit + 10_000, max(2 * self.late_ns.size, MIN_CAPACITY))
                self.late_ns, self.compute_ns = grown(self.late_ns, n), grown(self.compute_ns, n)
            self.late_ns[i] = e.late_ns
            self.compute_ns[i] = e.compute_ns
        self.filters[e.filter] += 1
        self._alarm(e, recv_ns)
        for side, ie in e.instruments.items():
            ins = self.ins.get(side)
            if ins is None:
                self.ignored["estimate_instrument_not_in_trial"] += 1  # the trial's arm does not name it
            else:
                ins.on_estimate(e.step, ie)
        self.est_recv[e.step] = recv_ns
        self.est_pub[e.step] = e.publish_time_ns
        self.est_age_ms[e.step] = e.age_ms
        self.age_hist.add(e.age_ms / 1e3)
        self.est_has[e.step] = True
        self.est_max = max(self.est_max, e.step)
        if self.truth_has[e.step]:
            self._align(e.step)

    def on_given(self, e: wire.GivenEstimate, recv_ns: int) -> None:
        """A given estimator's estimate (``estimate/given``): kept per estimator, scored in the report."""
        if e.trial and self.trial is not None and e.trial != self.trial.trial:
            self.ignored["given_other_trial"] += 1
            return
        if not self._plausible(wire.GIVEN_ESTIMATE, "given", e.step, e.publish_time_ns, recv_ns):
            return
        track = self.given.get(e.estimator)
        if track is None:
            if len(self.given) >= MAX_GIVEN:
                self.ignored["given_too_many_estimators"] += 1
                return
            track = self.given[e.estimator] = GivenTrack(e.estimator)
        if not track.add(e):
            self._refuse(wire.GIVEN_ESTIMATE, "duplicate")

    def _alarm(self, e: wire.Estimate, recv_ns: int) -> None:
        """STALE runs of estimates become alarm intervals."""
        if e.flags & wire.STALE:
            self.stale += 1
            if not self.alarming:
                self.alarming = True
                self.n_intervals += 1
                self._open = {"start_step": e.step, "end_step": e.step, "start_ns": recv_ns, "end_ns": None}
                if len(self.intervals) < MAX_LIST:
                    self.intervals.append(self._open)
            self._open["end_step"] = e.step
        elif self.alarming:
            self.alarming = False
            self._open["end_ns"] = recv_ns

    def _align(self, k: int) -> None:
        """Tick k has its truth and its estimate: score every instrument's estimates of it."""
        self.al_max = max(self.al_max, k)
        self.latency_hist.add((int(self.est_recv[k]) - int(self.truth_pub[k])) / 1e9)
        for ins in self.ins.values():
            if ins.has[k]:
                ins.align(k)

    def on_stats(self, s: wire.ServiceStats, recv_ns: int | None = None) -> None:
        if not self._clock_ok(wire.STATS, s.publish_time_ns, recv_ns):
            return
        if s.service not in self.stats and len(self.stats) >= MAX_SERVICES:
            self._refuse(wire.STATS, "too_many_services")
            return
        self.stats[s.service] = s
        t = self.trial
        if t is not None and (s.trial, s.run) == (t.trial, t.run):
            self.trial_stats[s.service] = s  # the service's own per-trial counters for this trial
        if recv_ns is not None:
            self._beat(s, recv_ns)

    def _beat(self, s: wire.ServiceStats, recv_ns: int) -> None:
        """A service's stats came: its heartbeat advanced (or it restarted, or reports none: 0) — or not."""
        h = self.health.setdefault(s.service, {"heartbeat": None, "pid": None, "advanced_ns": None, "stuck": False,
                                               "n_stuck": 0, "stuck_intervals": []})
        if s.heartbeat != h["heartbeat"] or s.pid != h["pid"] or not s.heartbeat:
            h.update(heartbeat=s.heartbeat, pid=s.pid, advanced_ns=recv_ns)
            self._unstick(h, recv_ns)

    def _unstick(self, h: dict, t_ns: int) -> None:
        if h["stuck"]:
            h["stuck"] = False
            h["stuck_intervals"][-1]["to_ns"] = t_ns

    def check_health(self, now_ns: int) -> None:
        """Mark stuck every service whose token is there but whose heartbeat has not advanced (or whose stats have
        not come since the token appeared) for ``stuck_after_s``."""
        for svc, r in self.alive.items():
            if not r["alive"]:
                continue
            h = self.health.setdefault(svc, {"heartbeat": None, "pid": None, "advanced_ns": None, "stuck": False,
                                             "n_stuck": 0, "stuck_intervals": []})
            since = max(h["advanced_ns"] or 0, r["since_ns"] or 0)
            if not h["stuck"] and now_ns - since > self.stuck_ns:
                h["stuck"] = True
                h["n_stuck"] += 1
                if len(h["stuck_intervals"]) < MAX_LIST:
                    h["stuck_intervals"].append({"since_ns": since, "detected_ns": now_ns, "to_ns": None})
                else:  # counted; the newest interval is the one kept open
                    h["stuck_intervals"][-1] = {"since_ns": since, "detected_ns": now_ns, "to_ns": None}

    def on_alive(self, service: str, alive: bool, t_ns: int) -> None:
        if service not in self.alive and len(self.alive) >= MAX_SERVICES:
            self.on_reject("too_many_services", wire.ALIVE)
            return
        r = self.alive.setdefault(service, {"alive": False, "seen": False, "since_ns": None, "gaps": [], "n_gaps": 0})
        if alive and not r["alive"]:
            if r["gaps"] and r["gaps"][-1]["came_back_ns"] is None:
                r["gaps"][-1]["came_back_ns"] = t_ns
            r.update(alive=True, seen=True, since_ns=t_ns)
        elif not alive and r["alive"]:
            r.update(alive=False, since_ns=t_ns)
            r["n_gaps"] += 1
            if len(r["gaps"]) < MAX_LIST:
                r["gaps"].append({"went_away_ns": t_ns, "came_back_ns": None})
            if service in self.health:  # gone: no longer stuck, down
                self._unstick(self.health[service], t_ns)

    def on_reject(self, reason: str, where: str = "") -> None:
        self.rejects[reason] += 1
        if where:
            self.rejects_where[where] += 1

    # --- outputs ---------------------------------------------------------------------------------
    def poll(self, now_ns: int, grace_ns: int) -> list[dict]:
        """The reports that are due: a trial whose end is ``grace_ns`` old, or one cut short by a new start (and
        the services' health at ``now_ns``)."""
        self.check_health(now_ns)
        if self.end_recv_ns is not None and not self.reported and now_ns - self.end_recv_ns >= grace_ns:
            self._finish()
        out, self._ready = self._ready, []
        return out

    def _aligned_idx(self, lo: int = 0) -> np.ndarray:
        hi = self.al_max + 1
        return lo + np.flatnonzero(self.truth_has[lo:hi] & self.est_has[lo:hi])

    def _accuracy(self, live: bool = False) -> dict:
        """The leading instrument's position (right if the trial has it): ``now`` (the headline): fit %, windowed
        fit %, RMSE / max error, 2σ coverage, NEES, and the end-to-end latency over the aligned ticks; the same for
        ``commanded`` (against where the instrument will be), ``zoh`` and ``dr`` (against where it is). ``live``: the
        running figures from the running sums and the latency over the newest LIVE_TAIL ticks (cheap)."""
        ins = self.ins.get(self.lead)
        scores = ins.scores["position"] if ins is not None else {b: PositionScore() for b in ("now", *BASELINES)}
        now = scores["now"]
        out = {"aligned": now.n, "fit_percent": None, "window_fit_percent": None, "window_s": self.window_s,
               "rmse_mm": None, "max_error_mm": None, **now.calibration(), "latency_ms": _dist([]),
               **{b: scores[b].live() for b in BASELINES}}
        if not now.n:
            return out
        win = max(0, self.al_max + 1 - max(2, round(self.window_s * self.trial.rate_hz)))
        ticks = self._aligned_idx(min(win, max(0, self.al_max + 1 - LIVE_TAIL)) if live else 0)
        idx = ticks[ins.has[ticks]]
        y, yhat = ins.truth["now"], ins.pos["now"]
        if live:
            out.update(now.live())
        else:
            out["rmse_mm"], out["max_error_mm"] = error_mm(y[idx], yhat[idx])
            if idx.size >= 2:
                out["fit_percent"] = fit_percent(y[idx], yhat[idx])
                for b in BASELINES:
                    truth, est = ins.truth[truth_of(b)], ins.pos[b]
                    out[b] = {"fit_percent": fit_percent(truth[idx], est[idx]),
                              **dict(zip(("rmse_mm", "max_error_mm"), error_mm(truth[idx], est[idx]), strict=True))}
        w = idx[idx >= win]
        if w.size >= 2:
            out["window_fit_percent"] = fit_percent(y[w], yhat[w])
        out["latency_ms"] = _dist((self.est_recv[ticks] - self.truth_pub[ticks]) / 1e6)
        return out

    def _instruments(self, live: bool = False) -> dict:
        """Per instrument (right first) ``{position, orientation, jaw}.<estimate>``: from the running sums (``live``)
        or from the arrays over every aligned tick, with :mod:`tikf.metrics`."""
        if live:
            return {s: ins.live() for s, ins in self.ins.items()}
        idx = self._aligned_idx()
        return {s: ins.report(idx) for s, ins in self.ins.items()}

    def _eligible(self, now_ns: int | None) -> np.ndarray:
        """Truth seqs that should have arrived on psm/net by ``now_ns`` (all of them when None)."""
        if now_ns is None:
            return self.truth_has
        settle = max(self.settle_ns, int(1.5 * self.psm_net.max_delay_ns))
        return self.truth_has & (self.truth_recv <= now_ns - settle)

    def _counter(self, service: str, name: str) -> int | None:
        """A service's counter since the trial started, None when unknown: the service's own per-trial
        counters when it reports them for this trial, else its latest counters minus their value at the start."""
        ts = self.trial_stats.get(service)
        if ts is not None:
            return ts.trial_counters.get(name, 0) if name in ts.counters else None
        s = self.stats.get(service)
        if s is None or name not in s.counters:
            return None
        base = self._baseline.get(service)
        return s.counters[name] - (base[1].get(name, 0) if base and base[0] == s.pid else 0)

    def _rejected(self, service: str, suffix: str, duplicates: bool = False) -> int:
        """Well-formed messages of the trial a service refused (``rejected_…<suffix>``: out of range, implausible;
        with ``duplicates`` only its ``rejected_duplicate<suffix>``, else all but those); garbage on the wire is
        counted apart, by reason, in each service's counters."""
        st = self.trial_stats.get(service) or self.stats.get(service)
        names = set(st.counters) if st is not None else set()
        dup = f"rejected_duplicate{suffix}"
        return sum(self._counter(service, c) or 0 for c in names
                   if c.startswith("rejected_") and c.endswith(suffix) and (c == dup) == duplicates)

    def _link_accounting(self, published: int | None, receiver: str, kind: str) -> dict:
        """published = delivered + dropped + rejected + unaccounted − excess, neither of the last two below 0:
        ``excess`` is what the receiver and the shaper counted beyond what was published (forgeries, replays); the
        copies the receiver (or the shaper) recognised are ``duplicates``, outside the balance. A forgery counted in
        the balance can hide a loss: excess and unaccounted are what the counts leave over, not per message."""
        delivered = self._counter(receiver, f"received_{kind}")
        late = self._counter(receiver, f"arrived_after_end_{kind}")  # the robot's: commands after its last tick
        if delivered is not None and late:
            delivered += late
        dropped = self._counter("network-shaper", f"dropped_{kind}")
        rejected = self._rejected(receiver, f"_{kind}")
        duplicates = self._rejected(receiver, f"_{kind}", True) + self._rejected("network-shaper", f"_{kind}", True)
        known = None not in (published, delivered, dropped)
        balance = published - delivered - dropped - rejected if known else None
        return {"published": published, "delivered": delivered, "dropped_by_shaper": dropped, "rejected": rejected,
                "unaccounted": None if balance is None else max(0, balance),
                "excess": None if balance is None else max(0, -balance), "duplicates": duplicates}

    def _accounting(self) -> dict:
        """The feedback (backward link) stream's published / delivered / dropped / rejected / unaccounted / excess /
        duplicates since the trial started (top level), and the same for the commands on the forward link
        (``forward``)."""
        pubs = [c for c in (self._counter(svc, "published_psm") for svc in set(self.stats) | set(self.trial_stats))
                if c is not None]
        out = self._link_accounting(sum(pubs) if pubs else None, "patient-estimator", "psm")
        out["forward"] = self._link_accounting(self._counter("surgeon-console", "published_mtm"), "patient-robot",
                                               "mtm")
        return out

    def _loop(self) -> dict:
        """How far behind the commands sent the robot ran: ticks between each robot tick and the command it
        executed (0 on a perfect forward link)."""
        k = np.flatnonzero(self.truth_has)
        return {"robot_ticks": int(k.size), "ticks_behind": _dist(k - self.truth_echo[k])}

    def _in_force(self) -> dict:
        """The loop as this run realized it, for an offline replay: the command in force at each robot tick seen
        (-1 where no truth came), each feedback sample's first arrival here and when the estimator ran each tick
        (its estimate's publish time), ns after the trial's start (-1: never), and the newest sample the estimator
        held at each tick (from its estimate's age; -1 unknown), up to the last tick seen."""
        n = self.truth_max + 1
        start = self.trial.start_time_ns if self.trial is not None else 0
        a = self.psm_net.recv_ns[:n]
        return {"in_force": np.where(self.truth_has[:n], self.truth_echo[:n], -1).tolist(),
                "feedback_arrival_ns": np.where(a >= 0, a - start, -1).tolist(),
                "estimate_tick_ns": np.where(self.est_has[:n], self.est_pub[:n] - start, -1).tolist(),
                "estimate_newest": self._newest(n).tolist()}

    def _newest(self, n: int) -> np.ndarray:
        """The newest sample the estimator held at each tick below ``n``: the tick less its estimate's age in
        periods (-1 where no estimate came or its age is no whole number of periods)."""
        if self.trial is None or not n:
            return np.full(n, -1, np.int64)
        lag = self.est_age_ms[:n] * self.trial.rate_hz / 1000.0
        with np.errstate(invalid="ignore"):
            whole = np.isfinite(lag) & (np.abs(lag - np.round(lag)) < 1e-3) & (lag >= 0) & (lag < n)
        k = np.arange(n)
        return np.where(self.est_has[:n] & whole, k - np.round(np.where(whole, lag, 0)).astype(np.int64), -1)

    def _liveliness(self) -> dict:
        """Per service: its token (alive, gaps) and its health (stuck, stuck intervals, the last heartbeat)."""
        out = {}
        for svc in sorted(set(self.expect) | set(self.alive)):
            r = self.alive.get(svc, {"alive": False, "seen": False, "since_ns": None, "gaps": [], "n_gaps": 0})
            h = self.health.get(svc, {"heartbeat": None, "advanced_ns": None, "stuck": False, "n_stuck": 0,
                                      "stuck_intervals": []})
            out[svc] = {**r, "gaps": [dict(g) for g in r["gaps"]], "expected": svc in self.expect,
                        "stuck": h["stuck"], "n_stuck": h["n_stuck"],
                        "stuck_intervals": [dict(i) for i in h["stuck_intervals"]], "heartbeat": h["heartbeat"],
                        "heartbeat_advanced_ns": h["advanced_ns"]}
        return out

    def _stale(self) -> dict:
        return {"fraction": self.stale / self.ticks if self.ticks else None, "count": self.stale,
                "alarming": self.alarming, "n_intervals": self.n_intervals,
                "intervals": [dict(i) for i in self.intervals]}

    def _state(self) -> str:
        if self.trial is None:
            return "idle"
        return "reported" if self.reported else "ending" if self.end_recv_ns is not None else "running"

    def snapshot(self, now_ns: int) -> dict:
        """The live figures: flat for the leading instrument's position (``lead``), and every instrument's in
        ``instruments`` (the report's keys, from the running sums)."""
        acc = self._accuracy(live=True)
        net = self.psm_net.figures(self._eligible(now_ns))
        t = self.trial
        return _plain({
            "trial": t.trial if t else None, "run": t.run if t else None, "state": self._state(),
            "k": self.truth_max, "n_samples": t.n_samples if t else None, "estimates": self.ticks,
            "fit_percent": acc["fit_percent"], "window_fit_percent": acc["window_fit_percent"],
            "rmse_mm": acc["rmse_mm"], "max_error_mm": acc["max_error_mm"],
            "coverage_2sigma": acc["coverage_2sigma"],
            **{f"{b}_{key}": acc[b][key] for b in BASELINES for key in ("fit_percent", "rmse_mm", "max_error_mm")},
            "loss": net["loss"],
            "delay_mean_ms": net["delay_ms"]["mean"], "delay_p50_ms": net["delay_ms"]["p50"],
            "delay_p99_ms": net["delay_ms"]["p99"], "jitter_ms": net["jitter_ms"],
            "latency_p50_ms": acc["latency_ms"]["p50"], "latency_p99_ms": acc["latency_ms"]["p99"],
            "age_ms": float(self.est_age_ms[self.est_max]) if self.est_max >= 0 else None,
            "late_1ms": self.late, "stale_fraction": self._stale()["fraction"], "stale_alarm": self.alarming,
            "alive": {s: r["alive"] for s, r in self._liveliness().items() if r["expected"]},
            "stuck": {s: r["stuck"] for s, r in self._liveliness().items() if r["expected"] or r["stuck"]},
            "lead": self.lead if self.ins else None, "instruments": self._instruments(live=True),
            "given": {name: g.counts() for name, g in sorted(self.given.items())},
        })

    def report(self) -> dict:
        """The figures of the current trial in plain JSON types: ``trial`` (what was run), ``samples`` (counts),
        ``accuracy`` (the leading instrument's position — the right one if the trial has it — as before: of
        ``now``: fit %, windowed fit %, RMSE / max mm, 2σ coverage, NEES; and of ``commanded``, ``zoh`` and ``dr``),
        ``instruments`` (per instrument ``{position, orientation, jaw}.<estimate>``: ``n`` ticks scored, position
        ``fit_percent``, ``rmse_mm``, ``max_mm``, orientation (geodesic) and jaw ``rmse_deg``, ``max_deg``; ``now``
        and ``commanded`` also ``coverage_2sigma`` and ``nees``), ``network`` (feedback and command streams: loss,
        delay, jitter, reorders, duplicates), ``latency`` (end to end), ``timing`` (late ticks), ``stale`` (alarm
        intervals), ``liveliness`` (alive, gaps, stuck and stuck intervals), ``services`` (latest stats),
        ``accounting`` (each link's published / delivered / dropped / rejected / unaccounted / excess / duplicates
        since the start), ``rejects`` (the monitor's own since it started, garbage and implausible messages alike;
        this trial's implausible ones by stream and reason are ``samples.rejected``)."""
        t = self.trial
        with np.errstate(all="ignore"):  # absurd (finite) values overflow to inf: null figures, not warnings
            acc, instruments = self._accuracy(), self._instruments()
        lat = acc.pop("latency_ms")
        ticks = min(self.ticks, self.late_ns.size)
        late = _dist(self.late_ns[:ticks] / 1e6)
        comp = _dist(self.compute_ns[:ticks] / 1e6)
        return _plain({
            "schema": SCHEMA,
            "generated_ns": time.time_ns(),
            "trial": None if t is None else {
                "name": t.trial, "run": t.run, "arm": t.arm, "rate_hz": t.rate_hz, "n_samples": t.n_samples,
                "seed": t.seed, "source": t.source, "start_time_ns": t.start_time_ns,
                "start_recv_ns": self.start_recv_ns, "end_recv_ns": self.end_recv_ns,
                "ended": self.end_recv_ns is not None,
                "end_step": None if self.end_recv_ns is None else self._step(self.end_recv_ns),
                "filters": dict(self.filters)},
            "samples": {"truth": self.truth_count, "truth_duplicates": self.truth_dup, "estimates": self.ticks,
                        "no_data_estimates": self.no_data, "aligned": acc["aligned"], "ignored": dict(self.ignored),
                        "rejected": dict(self.refused),
                        "rejected_rotation_truth": {s: i.rejected_rotation for s, i in self.ins.items()}},
            "accuracy": acc,
            "lead": self.lead if self.ins else None,
            "instruments": instruments,
            "given": {name: g.report(self.ins, self.truth_has) for name, g in sorted(self.given.items())},
            "network": {"feedback": self.psm_net.figures(self._eligible(None)),
                        "command": self.mtm_net.figures(self._eligible(None))},
            "loop": self._loop(),
            "latency": {"e2e_ms": lat},
            "timing": {"ticks": self.ticks, "late_1ms": self.late, "late_p99_ms": late["p99"],
                       "late_max_ms": late["max"], "compute_p50_ms": comp["p50"], "compute_p99_ms": comp["p99"]},
            "stale": self._stale(),
            "liveliness": self._liveliness(),
            "services": {s: {"pid": m.pid, "publish_time_ns": m.publish_time_ns, "heartbeat": m.heartbeat,
                             "counters": dict(m.counters), "gauges": dict(m.gauges)}
                         for s, m in sorted(self.stats.items())},
            "accounting": self._accounting(),
            "in_force": self._in_force(),
            "rejects": {"monitor": dict(self.rejects), "monitor_by_stream": dict(self.rejects_where)},
        })


