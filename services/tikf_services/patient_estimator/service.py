"""patient-estimator: a fixed-rate loop (the trial's sample rate, monotonic clock, no drift) that runs the
``tikf`` filter (or ``paper``/``zoh``) on whatever master and PSM samples have arrived, and publishes an
estimate every tick: position, covariance diagonal, age of the newest measurement, STALE flag when that
age exceeds ``watchdog_ms``, timestamps, lateness and compute time.

Tick k runs at the trial's start time + (k + ``tick_phase``) sample periods and estimates sample k,
exactly as the offline evaluation does, so both give the same numbers."""

from __future__ import annotations

import gc
import heapq
import time
from collections import deque

import zenoh

from tikf.filters import warm_up
from tikf.model import load_model
from tikf_services import wire
from tikf_services.patient_estimator.core import EstimatorConfig, EstimatorCore, Lane
from tikf_services.runtime import Service, Stopper, log, open_session, set_realtime

# how long the loop sleeps at most between looks at its subscriptions (control messages start trials)
POLL_S = 0.005
PUMP_BUDGET_S = 0.001  # time spent taking messages per stream and look


def run(cfg: EstimatorConfig, stop: Stopper | None = None, session=None) -> int:
    """Serve ``cfg.sessions`` (or just ``cfg.session``) from one process: one lane per session, one schedule
    (a heap of due ticks on the monotonic clock) for all of them.

    The subscriptions are FIFO channels that this one thread drains before each tick — no Python callbacks,
    so no thread ever waits for the interpreter lock (with hundreds of sessions, callbacks spent most of the
    time handing the lock around). Several sessions share one wildcard subscription per stream."""
    model = load_model(cfg.model)
    warm_up(cfg.filter, model)  # before the first trial, not during its first tick
    stop = stop or Stopper()
    names = cfg.sessions or [cfg.session]
    zs = session if session is not None else open_session(cfg, stop)
    lanes: list[Lane] = []
    subs = []
    starts: deque[int] = deque()  # lanes with a trial to begin
    try:
        for j, name in enumerate(names):
            scfg = cfg.model_copy(update={"session": name, "sessions": []})
            svc = Service("patient-estimator", scfg, stop, session=zs,
                          stats_offset_s=cfg.stats_period_s * j / len(names))
            core = EstimatorCore(scfg, model, svc.counters)
            # not express: an express put flushes on its own and costs more; on loopback both arrive as soon
            # (put costs: benchmarks/micro.py; throughput and latency: benchmarks/sessions.py, live.py)
            pub = zs.declare_publisher(svc.key(wire.ESTIMATE), congestion_control=zenoh.CongestionControl.DROP,
                                       priority=zenoh.Priority.REAL_TIME, express=False)
            lanes.append(Lane(scfg, svc, core, pub))
        index = {lane.cfg.session: i for i, lane in enumerate(lanes)}
        single = len(lanes) == 1
        for stream, cls, kind in ((wire.MTM_NET, wire.MtmSample, 0), (wire.PSM_NET, wire.PsmSample, 1),
                                  (wire.CONTROL, wire.TrialControl, None)):
            ke = wire.key(names[0] if single else "*", stream)
            subs.append((zs.declare_subscriber(ke, zenoh.handlers.FifoChannel(1 << 16)), cls, kind, stream))
        other = lanes[0].svc.counters

        def pump() -> None:
            """Hand what arrived to the lanes: samples to their cores, trial starts to ``starts`` — for at most
            PUMP_BUDGET_S per stream, so that a flood (hostile or not) delays the ticks by no more than that."""
            for sub, cls, kind, stream in subs:
                end = time.perf_counter() + PUMP_BUDGET_S
                while time.perf_counter() < end:
                    smp = sub.try_recv()
                    if smp is None:
                        break
                    i = 0 if single else index.get(str(smp.key_expr).split("/", 2)[1])
                    if i is None:
                        other.inc("ignored_unserved_session")
                        continue
                    lane = lanes[i]
                    msg = lane.svc.decode(cls, smp, stream)
                    if msg is None:
                        continue
                    if kind is not None:
                        lane.core.on_sample(kind, msg)
                    else:
                        lane.core.on_control(msg)
                        if lane.core.pending is not None:
                            starts.append(i)

        sched = set_realtime(cfg.rt_priority)  # this thread only: the Zenoh threads exist already
        gc.freeze()  # what exists now (modules, lanes, models) lives on: keep it out of every collection
        log.info("patient-estimator: %d session(s), filter %s, model %s (%s, %d states), watchdog %g ms, %s",
                 len(lanes), cfg.filter, cfg.model or "built-in", model.family, model.n_states, cfg.watchdog_ms, sched)
        heap: list[tuple[int, int]] = []
        scheduled: set[int] = set()
        next_sweep = 0
        batch_ns = int(1e6 * (cfg.batch_ms if cfg.batch_ms is not None else 0.0 if single else 1.0))
        outbox: list = []
        while not stop.is_set():
            pump()
            while starts:  # trials announced since the last look
                i = starts.popleft()
                if lanes[i].core.pending is not None and i not in scheduled:
                    heapq.heappush(heap, (lanes[i].begin(), i))
                    scheduled.add(i)
            now = time.monotonic_ns()
            if now >= next_sweep:  # idle lanes: keep their stats (late arrivals counted) flowing
                next_sweep = now + 100_000_000
                for i, lane in enumerate(lanes):
                    if i not in scheduled:
                        lane.svc.maybe_publish_stats()
            if not heap or heap[0][0] + batch_ns > now:
                wait_ns = heap[0][0] + batch_ns - now if heap else 10**9
                stop.wait(min(wait_ns / 1e9, POLL_S))
                continue
            if batch_ns:
                pump()  # what arrived while the window was open
            while heap and heap[0][0] <= now:  # every tick due by now (one, without a window)
                _, i = heapq.heappop(heap)
                nxt = lanes[i].tick(time.monotonic_ns(), outbox)
                if nxt is not None:
                    heapq.heappush(heap, (nxt, i))
                elif lanes[i].core.pending is not None:  # cut short by a new trial: start it now
                    heapq.heappush(heap, (lanes[i].begin(), i))
                else:
                    scheduled.discard(i)
            for pub, payload in outbox:
                pub.put(payload)
            outbox.clear()
        return 0
    finally:
        for sub, *_ in subs:
            sub.undeclare()
        for lane in lanes:
            lane.svc.close()
        if session is None:
            zs.close()


def main(argv=None) -> int:
    from tikf_services.cli import service_main

    return service_main("patient-estimator", EstimatorConfig, run, argv, __doc__)
