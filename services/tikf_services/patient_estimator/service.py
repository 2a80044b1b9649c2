"""patient-estimator: the estimator of the two-way loop, at the surgeon side (the master is local; the PSM samples
come back over the backward link with the command they had applied). A fixed-rate loop (the trial's sample rate,
monotonic clock, no drift) estimates every instrument of the model the trial asks for (``arm``: left, right or
both) on whatever master rows and PSM samples have arrived — the position with the ``tikf`` filter (or
``paper``/``zoh``), the orientation and the jaw with tikf's pose estimator — and publishes every tick, per
instrument: ``now`` (where it is, the commands sent since still in flight) with its calibrated spread,
``commanded`` (where it will be once they are executed), the baselines beside them (``zoh``: the newest sample;
``dr``: it composed with the master's motion since); and the age of the newest sample, STALE when that age exceeds
``watchdog_ms``, timestamps, lateness and compute time.

Tick k runs at the trial's start time + (k + ``tick_phase``) sample periods and estimates tick k, as the offline
evaluation does with the same phases, so both give the same numbers."""

from __future__ import annotations

import gc
import heapq
import time
from collections import deque

import zenoh

from tikf.filters import warm_up
from tikf.model import load_full
from tikf_services import wire
from tikf_services.patient_estimator.core import MASTER, PSM, EstimatorConfig, EstimatorCore, Lane, given_specs
from tikf_services.runtime import Service, Stopper, log, open_session, set_realtime
from tikf_services.status import COMPILING

# how long the loop sleeps at most between looks at its subscriptions (control messages start trials)
POLL_S = 0.005
PUMP_BUDGET_S = 0.001  # time spent taking messages per stream and look
# what the estimator subscribes to: the local master, the samples after the backward link, the trials
STREAMS = ((wire.MTM_RAW, wire.MtmSample, MASTER), (wire.PSM_NET, wire.PsmSample, PSM),
           (wire.CONTROL, wire.TrialControl, None))


class Estimator:
    """The lanes of one process and their one schedule (a heap of due ticks on the monotonic clock)."""

    def __init__(self, cfg: EstimatorConfig, model, zs, stop: Stopper, given_specs=()):
        self.cfg, self.stop = cfg, stop
        names = cfg.sessions or [cfg.session]
        self.lanes: list[Lane] = []
        for j, name in enumerate(names):
            scfg = cfg.model_copy(update={"session": name, "sessions": []})
            svc = Service("patient-estimator", scfg, stop, session=zs, max_clock_offset_ms=cfg.max_clock_offset_ms,
                          stats_offset_s=cfg.stats_period_s * j / len(names), ready=False)
            core = EstimatorCore(scfg, model, svc.counters, given_specs)
            # not express: an express put flushes on its own and costs more; on loopback both arrive as soon
            # (put costs: benchmarks/micro.py; throughput and latency: benchmarks/sessions.py, live.py)
            pub = svc.publisher(wire.ESTIMATE, congestion_control=zenoh.CongestionControl.DROP,
                                       priority=zenoh.Priority.REAL_TIME, express=False)
            given = svc.publisher(wire.GIVEN_ESTIMATE, congestion_control=zenoh.CongestionControl.DROP,
                                  express=False) if given_specs else None
            self.lanes.append(Lane(scfg, svc, core, pub, given))
        self.index = {lane.cfg.session: i for i, lane in enumerate(self.lanes)}
        self.single = len(self.lanes) == 1
        self.subs = [(zs.declare_subscriber(wire.key(names[0] if self.single else "*", stream),
                                            zenoh.handlers.FifoChannel(1 << 16)), cls, kind, stream)
                     for stream, cls, kind in STREAMS]
        for lane in self.lanes:  # subscribed (and the kernels compiled, in run): the liveliness tokens say so
            lane.svc.ready()
        self.starts: deque[int] = deque()  # lanes with a trial to begin
        self.heap: list[tuple[int, int]] = []
        self.scheduled: set[int] = set()
        self.batch_ns = int(1e6 * (cfg.batch_ms if cfg.batch_ms is not None else 0.0 if self.single else 1.0))
        self.outbox: list = []

    def pump(self) -> None:
        """Hand what arrived to the lanes: samples to their cores, trial starts to ``starts`` — for at most
        PUMP_BUDGET_S per stream, so that a flood (hostile or not) delays the ticks by no more than that."""
        other = self.lanes[0].svc.counters
        for sub, cls, kind, stream in self.subs:
            end = time.perf_counter() + PUMP_BUDGET_S
            while time.perf_counter() < end:
                smp = sub.try_recv()
                if smp is None:
                    break
                i = 0 if self.single else self.index.get(str(smp.key_expr).split("/", 2)[1])
                if i is None:
                    other.inc("ignored_unserved_session")
                    continue
                lane = self.lanes[i]
                msg = lane.svc.decode(cls, smp, stream)
                if msg is None:
                    continue
                if kind is not None:
                    lane.core.on_sample(kind, msg)
                else:
                    lane.core.on_control(msg)
                    if lane.core.pending is not None:
                        self.starts.append(i)

    def schedule_starts(self) -> None:
        while self.starts:  # trials announced since the last look
            i = self.starts.popleft()
            if self.lanes[i].core.pending is not None and i not in self.scheduled:
                heapq.heappush(self.heap, (self.lanes[i].begin(), i))
                self.scheduled.add(i)

    def run_due(self, now: int) -> None:
        """Every tick due by ``now`` (one, without a window); their estimates put in one burst."""
        while self.heap and self.heap[0][0] <= now:
            _, i = heapq.heappop(self.heap)
            nxt = self.lanes[i].tick(time.monotonic_ns(), self.outbox)
            if nxt is not None:
                heapq.heappush(self.heap, (nxt, i))
            elif self.lanes[i].core.pending is not None:  # cut short by a new trial: start it now
                heapq.heappush(self.heap, (self.lanes[i].begin(), i))
            else:
                self.scheduled.discard(i)
        for pub, payload in self.outbox:
            pub.put(payload)
        self.outbox.clear()

    def loop(self) -> None:
        next_sweep = 0
        while not self.stop.is_set():
            self.pump()
            self.schedule_starts()
            now = time.monotonic_ns()
            if now >= next_sweep:  # idle lanes: keep their stats (late arrivals counted) flowing
                next_sweep = now + 100_000_000
                for i, lane in enumerate(self.lanes):
                    lane.svc.beat()  # every lane's heartbeat: this loop serves them all
                    if i not in self.scheduled:
                        late = lane.core.counted_after_end  # samples of the trial that ended, still arriving
                        lane.core.counted_after_end = False
                        lane.svc.maybe_publish_stats(force=late)
            if not self.heap or self.heap[0][0] + self.batch_ns > now:
                wait_ns = self.heap[0][0] + self.batch_ns - now if self.heap else 10**9
                self.stop.wait(min(wait_ns / 1e9, POLL_S))
                continue
            if self.batch_ns:
                self.pump()  # what arrived while the window was open
            self.run_due(now)

    def close(self) -> None:
        for sub, *_ in self.subs:
            sub.undeclare()
        for lane in self.lanes:
            lane.svc.close()


def run(cfg: EstimatorConfig, stop: Stopper | None = None, session=None) -> int:
    """Serve ``cfg.sessions`` (or just ``cfg.session``) from one process: one lane per session, one schedule.

    The subscriptions are FIFO channels that this one thread drains before each tick — no Python callbacks,
    so no thread ever waits for the interpreter lock (with hundreds of sessions, callbacks spent most of the
    time handing the lock around). Several sessions share one wildcard subscription per stream."""
    model = load_full(cfg.model)
    given = given_specs(cfg.estimator, cfg.learned)  # a class that cannot be used: one line naming it, at once
    t0 = time.perf_counter()
    log.info("patient-estimator: %s (filter %s; from numba's cache after the first run)", COMPILING, cfg.filter)
    warm_up(cfg.filter, model)  # before the first trial (and the liveliness token), not during its first tick
    log.info("patient-estimator: kernels ready in %.1f s", time.perf_counter() - t0)
    stop = stop or Stopper()
    zs = session if session is not None else open_session(cfg, stop)
    est = None
    try:
        est = Estimator(cfg, model, zs, stop, given)
        sched = set_realtime(cfg.rt_priority)  # this thread only: the Zenoh threads exist already
        gc.freeze()  # what exists now (modules, lanes, models) lives on: keep it out of every collection
        what = "; ".join(f"{s}: position {i.position.family} ({i.position.n_states} states), orientation "
                         f"{i.orientation.family if i.orientation else 'none'}, jaw {i.jaw.family if i.jaw else 'none'}"
                         for s, i in ((s, model.instruments[s]) for s in model.sides))
        log.info("patient-estimator (surgeon side): %d session(s), filter %s, model %s (%s), watchdog %g ms, %s%s",
                 len(est.lanes), cfg.filter, cfg.model or "built-in", what, cfg.watchdog_ms, sched,
                 "".join(f"; given estimator {g.name} ({g.spec})" for g in given))
        est.loop()
        return 0
    finally:
        if est is not None:
            est.close()
        if session is None:
            zs.close()


def main(argv=None) -> int:
    from tikf_services.cli import service_main

    return service_main("patient-estimator", EstimatorConfig, run, argv, __doc__)
