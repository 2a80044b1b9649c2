"""network-shaper: applies the network model to each packet between the raw and the impaired keys, in real
time. One loop releases each packet at its delivery time (jitter can reorder; loss drops). Profiles:
``paper`` impairs the feedback (PSM) stream and forwards master commands at once; ``teleop`` impairs both.
The condition can be changed at run time on ``tikf/<session>/shaper/set``.

The draws are those of :class:`tikf.network.LinkModel` with the seeds of the offline evaluation
(:func:`tikf.network.run_seed`), indexed by sample number, so a live trial and ``tikf reproduce`` on
the same trial, condition and seed impair the same samples by the same delays."""

from __future__ import annotations

import gc
import heapq
import itertools
import threading
import time
from collections import deque

import zenoh
from pydantic import Field, ValidationError

from tikf.network import Condition, GilbertElliott, LinkDraws, run_seed
from tikf_services import wire
from tikf_services.config import ServiceConfig
from tikf_services.runtime import Service, Stopper, WakeLateness, log, set_realtime

FEEDBACK, COMMAND = 0, 1


class ShaperConfig(ServiceConfig):
    profile: str = Field("paper", pattern=r"^(paper|teleop)$", description="paper: PSM impaired; teleop: both")
    delay_ms: float = Field(7.0, ge=0, le=60_000, description="mean one-way delay")
    jitter_ms: float = Field(5.0, ge=0, le=60_000, description="delay standard deviation")
    loss: float = Field(0.2, ge=0, le=1, description="Bernoulli loss probability")
    ge_p: float | None = Field(None, ge=0, le=1, description="Gilbert–Elliott p (good→bad); replaces --loss")
    ge_r: float | None = Field(None, ge=0, le=1, description="Gilbert–Elliott r (bad→good)")
    ge_loss_bad: float = Field(1.0, ge=0, le=1, description="Gilbert–Elliott 1-h")
    ge_loss_good: float = Field(0.0, ge=0, le=1, description="Gilbert–Elliott 1-k")
    reorder: float = Field(0.0, ge=0, le=1, description="probability that a packet goes without delay")
    seed: int = Field(0, description="base seed (as tikf reproduce --seed)")
    max_queued: int = Field(65_536, ge=1, le=10_000_000, description="messages waiting to be decoded at most; "
                            "beyond, new ones are counted (dropped_overflow) and dropped, so a flood faster than "
                            "the loop cannot grow the memory without bound")
    max_ahead_ms: float = Field(2_000.0, gt=0, le=600_000, description="a sample whose sequence number puts it "
                                "more than this ahead of the trial's clock (its start time and rate as announced, "
                                "read on this host's clock) is counted (rejected_future) and not forwarded")
    max_behind_ms: float = Field(10_000.0, gt=0, le=600_000, description="a sample more than this behind the "
                                 "trial's clock is counted (rejected_stale) and not forwarded")
    wake_early_us: float = Field(500.0, ge=0, le=5_000, description="at most this much early, the loop wakes before a "
                                 "release by as much as its wake-ups have been late (learnt) and waits out the "
                                 "rest on the clock; 0: sleep until the release")

    def condition(self) -> Condition:
        ge = None
        if self.ge_p is not None:
            ge = GilbertElliott(p=self.ge_p, r=self.ge_r if self.ge_r is not None else 1 - self.ge_p,
                                loss_bad=self.ge_loss_bad, loss_good=self.ge_loss_good)
        return Condition(delay_ms=self.delay_ms, jitter_ms=self.jitter_ms, loss=self.loss, ge=ge,
                         reorder=self.reorder)


class Releases:
    """Packets waiting for their delivery time (monotonic ns), earliest first."""

    def __init__(self):
        self._heap: list = []
        self._ids = itertools.count()

    def push(self, due_ns: int, fn, *args) -> None:
        heapq.heappush(self._heap, (due_ns, next(self._ids), fn, args))

    def next_due(self) -> int | None:
        return self._heap[0][0] if self._heap else None

    def run_due(self, now_ns: int) -> int:
        """Release everything due by ``now_ns``; how many."""
        n = 0
        while self._heap and self._heap[0][0] <= now_ns:
            _, _, fn, args = heapq.heappop(self._heap)
            fn(*args)
            n += 1
        return n

    def __len__(self) -> int:
        return len(self._heap)


def run(cfg: ShaperConfig, stop: Stopper | None = None, session=None) -> int:
    """One thread does the work: the subscriptions' callbacks only queue the sample and ring a bell; the loop
    decodes, draws each packet's fate and releases the packets that are due, sleeping until the next release or
    the bell (no polling: an idle shaper costs nothing)."""
    svc = Service("network-shaper", cfg, stop, session=session)
    cond = {FEEDBACK: cfg.condition(), COMMAND: cfg.condition() if cfg.profile == "teleop" else Condition()}
    paths: dict[int, LinkDraws] = {}
    state = {"run": 0, "trial": None, "max_seq": {FEEDBACK: -1, COMMAND: -1}}
    window = {"start_ns": 0, "period_ns": 1, "ahead": 0, "behind": 0}  # the trial clock, in samples
    queue = Releases()
    subs = []
    try:
        opts = dict(congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.REAL_TIME,
                    express=True)
        out = {FEEDBACK: svc.session.declare_publisher(svc.key(wire.PSM_NET), **opts),
               COMMAND: svc.session.declare_publisher(svc.key(wire.MTM_NET), **opts)}
        names = {FEEDBACK: "psm", COMMAND: "mtm"}
        where = {FEEDBACK: wire.PSM_RAW, COMMAND: wire.MTM_RAW}

        def start_paths(msg: wire.TrialControl) -> None:
            """The trial's clock and its draws. How far a sequence number may be from the clock is set here, in
            samples, from this service's bounds in ms; the draws never go further (LinkDraws' own bounds)."""
            period_ns = int(round(1e9 / msg.rate_hz))
            ahead = int(cfg.max_ahead_ms * 1e6 // period_ns) + 1
            behind = int(cfg.max_behind_ms * 1e6 // period_ns) + 1
            window.update(start_ns=msg.start_time_ns, period_ns=period_ns, ahead=ahead, behind=behind)
            state["run"] = msg.run
            state["max_seq"] = {FEEDBACK: -1, COMMAND: -1}
            for d in (FEEDBACK, COMMAND):
                paths[d] = LinkDraws(cond[d], run_seed(cfg.seed, 0, msg.run, 0, d),
                                     max_ahead_samples=ahead + behind + 1, keep_samples=behind + 1)

        def release(direction, payload):
            out[direction].put(payload)
            svc.counters.inc(f"forwarded_{names[direction]}")

        def on_packet(direction, msg, recv_mono):
            name = names[direction]
            if state["trial"] is None:  # no trial announced yet: no seeds to draw its fate from
                svc.counters.inc(f"skipped_no_trial_{name}")
                return
            # the sample's place against the trial clock (this host's): O(1), whatever number it carries
            expected = (time.time_ns() - window["start_ns"]) // window["period_ns"]
            if msg.seq > expected + window["ahead"]:
                svc.reject("future", where[direction], f"seq {msg.seq}, trial clock at {expected}")
                return
            fate = paths[direction].draw(msg.seq) if msg.seq >= expected - window["behind"] else None
            if fate is None:
                svc.reject("stale", where[direction], f"seq {msg.seq}, trial clock at {expected}")
                return
            svc.counters.inc(f"received_{name}")
            lost, delay = fate
            state["max_seq"][direction] = max(state["max_seq"][direction], msg.seq)
            if lost:
                svc.counters.inc(f"dropped_{names[direction]}")
                return
            # encoded now, while it waits: the release itself only puts
            payload = wire.encode(msg.model_copy(update={"injected_delay_ns": delay}))
            queue.push(recv_mono + delay, release, direction, payload)

        def on_control(msg, _recv):
            if msg.event == "end":
                if FEEDBACK not in paths:
                    return
                # the last packets of the trial are still queued for up to the largest delay: report after them
                queue.push(time.monotonic_ns() + paths[FEEDBACK].max_delay_ns() + 1_000_000,
                           lambda: svc.maybe_publish_stats(force=True))
                return
            if state.get("trial") == (msg.trial, msg.run, msg.start_time_ns):
                return  # the console repeats its announcement during a trial
            state["trial"] = (msg.trial, msg.run, msg.start_time_ns)
            start_paths(msg)
            svc.begin_trial(msg.trial, msg.run)
            log.info("trial %s run %d: feedback %s, command %s", msg.trial, msg.run, cond[FEEDBACK].name,
                     cond[COMMAND].name)

        def on_set(msg, _recv):
            try:
                new = Condition.model_validate(msg.condition)
            except ValidationError as e:
                svc.reject("schema", wire.SHAPER_SET, str(e.errors()[0]["msg"]))
                return
            dirs = {"feedback": (FEEDBACK,), "command": (COMMAND,), "both": (FEEDBACK, COMMAND)}[msg.path]
            for d in dirs:
                cond[d] = new
                if d in paths:
                    paths[d].set_condition(new, state["max_seq"][d] + 1)
            svc.counters.inc("condition_changes")
            log.info("condition of %s set to %s", msg.path, new.name)

        inbox: deque = deque()  # (handler index, sample) in arrival order
        bell = threading.Event()

        def doorbell(i):  # the callback only queues and rings: the loop does the work, in its own thread
            def cb(smp):
                if len(inbox) >= cfg.max_queued:
                    svc.counters.inc("dropped_overflow")
                    return
                inbox.append((i, smp, time.monotonic_ns()))
                bell.set()
            return cb

        handlers = [(wire.PsmSample, wire.PSM_RAW, lambda m, t: on_packet(FEEDBACK, m, t)),
                    (wire.MtmSample, wire.MTM_RAW, lambda m, t: on_packet(COMMAND, m, t)),
                    (wire.TrialControl, wire.CONTROL, on_control),
                    (wire.ShaperSet, wire.SHAPER_SET, on_set)]
        subs = [svc.session.declare_subscriber(svc.key(where), doorbell(i))
                for i, (_, where, _) in enumerate(handlers)]
        sched = set_realtime(cfg.rt_priority)  # this thread only: the Zenoh threads exist already
        gc.freeze()  # what exists now lives on: a full collection would not walk it (pauses of ms at 1 kHz)
        log.info("network-shaper: profile %s, feedback %s, command %s, seed %d, %s", cfg.profile,
                 cond[FEEDBACK].name, cond[COMMAND].name, cfg.seed, sched)
        next_gauges = 0
        wake = WakeLateness(int(cfg.wake_early_us * 1e3))
        while not svc.stop.is_set():
            end = time.perf_counter() + 0.001  # a flood delays the releases by at most this per round
            while inbox and time.perf_counter() < end:
                i, smp, recv = inbox.popleft()
                cls, where, handle = handlers[i]
                msg = svc.decode(cls, smp, where)
                if msg is not None:
                    handle(msg, recv)
            now = time.monotonic_ns()
            queue.run_due(now)
            if now >= next_gauges:
                next_gauges = now + 100_000_000
                svc.gauges["queued"] = float(len(queue))
                svc.gauges["wake_early_us"] = wake.ns / 1e3
                svc.gauges["feedback_delay_ms"] = cond[FEEDBACK].delay_ms
                svc.gauges["feedback_loss"] = cond[FEEDBACK].mean_loss
                svc.maybe_publish_stats()
            if inbox:
                continue
            due = queue.next_due()
            now = time.monotonic_ns()
            wait_ns = 10**8 if due is None else due - now
            if wait_ns > wake.ns and not inbox:
                sleep_ns = min(wait_ns - wake.ns, 10**8)
                rang = bell.wait(sleep_ns / 1e9)
                if not rang and due is not None and sleep_ns == wait_ns - wake.ns:  # woke by the timer, for a release
                    wake.observe(time.monotonic_ns() - (now + sleep_ns))
                bell.clear()
            elif wait_ns > 0:
                time.sleep(0)  # the last stretch before a release (the wake-ups' scatter): on the clock
        return 0
    finally:
        svc.stop.set()
        for sub in subs:
            sub.undeclare()
        svc.close()


def main(argv=None) -> int:
    from tikf_services.cli import service_main

    return service_main("network-shaper", ShaperConfig, run, argv, __doc__)
