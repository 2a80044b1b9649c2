"""network-shaper: applies the network model to each packet between the raw and the impaired keys, in real
time. One loop releases each packet at its delivery time (jitter can reorder; loss drops). Profiles:
``paper`` impairs the feedback (PSM) stream and forwards master commands at once; ``teleop`` impairs both.
The condition can be changed at run time on ``tikf/<session>/shaper/set``.

The draws are those of :class:`tikf.network.LinkModel` with the seeds of the offline evaluation
(:func:`tikf.evaluate.run_seed`), indexed by sample number, so a live trial and ``tikf reproduce`` on
the same trial, condition and seed impair the same samples by the same delays."""

from __future__ import annotations

import gc
import heapq
import itertools
import threading
import time
from collections import deque

import numpy as np
import zenoh
from pydantic import Field, ValidationError

from tikf.evaluate import run_seed
from tikf.network import Condition, GilbertElliott, LinkModel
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


class Path:
    """One direction's impairment for one trial: draws per sample index, extended packet by packet."""

    def __init__(self, condition: Condition, seed: int, n: int):
        self.model = LinkModel(condition, seed)
        self.lost, self.delay_ns = self.model.packets(n)

    def draw(self, seq: int) -> tuple[bool, int]:
        while seq >= len(self.lost):  # beyond the announced length: keep drawing per packet
            lost, d = self.model.packet()
            self.lost = np.append(self.lost, lost)
            self.delay_ns = np.append(self.delay_ns, d)
        return bool(self.lost[seq]), int(self.delay_ns[seq])

    def set_condition(self, condition: Condition, from_seq: int) -> None:
        """From ``from_seq`` on, draw from the new condition."""
        self.model.set_condition(condition)
        n = max(0, len(self.lost) - from_seq)
        lost, d = self.model.packets(n)
        self.lost = np.concatenate([self.lost[:from_seq], lost])
        self.delay_ns = np.concatenate([self.delay_ns[:from_seq], d])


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
    paths: dict[int, Path] = {}
    state = {"run": 0, "n": 1, "max_seq": {FEEDBACK: -1, COMMAND: -1}}
    queue = Releases()
    subs = []
    try:
        opts = dict(congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.REAL_TIME,
                    express=True)
        out = {FEEDBACK: svc.session.declare_publisher(svc.key(wire.PSM_NET), **opts),
               COMMAND: svc.session.declare_publisher(svc.key(wire.MTM_NET), **opts)}
        names = {FEEDBACK: "psm", COMMAND: "mtm"}

        def start_paths(run_no: int, n: int) -> None:
            state["run"], state["n"] = run_no, n
            for d in (FEEDBACK, COMMAND):
                paths[d] = Path(cond[d], run_seed(cfg.seed, 0, run_no, 0, d), n)

        start_paths(0, 1)

        def release(direction, payload):
            out[direction].put(payload)
            svc.counters.inc(f"forwarded_{names[direction]}")

        def on_packet(direction, msg, recv_mono):
            svc.counters.inc(f"received_{names[direction]}")
            lost, delay = paths[direction].draw(msg.seq)
            state["max_seq"][direction] = max(state["max_seq"][direction], msg.seq)
            if lost:
                svc.counters.inc(f"dropped_{names[direction]}")
                return
            # encoded now, while it waits: the release itself only puts
            payload = wire.encode(msg.model_copy(update={"injected_delay_ns": delay}))
            queue.push(recv_mono + delay, release, direction, payload)

        def on_control(msg, _recv):
            if msg.event == "end":
                # the last packets of the trial are still queued for up to the largest delay: report after them
                queue.push(time.monotonic_ns() + int(paths[FEEDBACK].delay_ns.max(initial=0)) + 1_000_000,
                           lambda: svc.maybe_publish_stats(force=True))
                return
            if state.get("trial") == (msg.trial, msg.run, msg.start_time_ns):
                return  # the console repeats its announcement during a trial
            state["trial"] = (msg.trial, msg.run, msg.start_time_ns)
            start_paths(msg.run, msg.n_samples)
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
