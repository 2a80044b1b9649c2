"""network-shaper: applies the network model to each packet of both links of the loop, in real time — the
**forward** link carries the commands (``mtm/raw`` → ``mtm/net``, to the patient-robot), the **backward** link the
PSM samples (``psm/raw`` → ``psm/net``, to the surgeon side) — each with its own condition and seed. One loop
releases each packet at its delivery time (jitter can reorder; loss drops). Profiles: ``paper`` keeps the forward
link perfect (the paper's experiment); ``two-way`` impairs it too (with ``--forward-*``, or the backward link's
condition). A condition can be changed at run time on ``tikf/<session>/shaper/set`` (per link).

The draws are those of :class:`tikf.network.LinkDraws` with the seeds of the offline evaluation
(:func:`tikf.loop.run_seeds`: stream 0 backward, 1 forward), indexed by sequence number, so a live trial and
``tikf reproduce`` on the same trial, condition and seed impair the same packets by the same delays. A packet's
delay counts from its publish time (the sender's wall clock), as a link's one-way delay does: it is released at
publish time + delay (never before it arrives), so the hop to the shaper is inside the delay rather than added
to it."""

from __future__ import annotations

import gc
import heapq
import itertools
import threading
import time
from collections import deque
from typing import Literal

import zenoh
from pydantic import Field, ValidationError

from tikf.errors import ConfigError
from tikf.network import Condition, GilbertElliott, LinkDraws, run_seed
from tikf_services import wire
from tikf_services.config import WindowConfig
from tikf_services.runtime import (
    Service,
    Stopper,
    WakeLateness,
    log,
    set_realtime,
)

BACKWARD, FORWARD = wire.BACKWARD, wire.FORWARD
NAMES = {BACKWARD: "psm", FORWARD: "mtm"}  # counters: received_psm, dropped_mtm, …
IN_KEY = {BACKWARD: wire.PSM_RAW, FORWARD: wire.MTM_RAW}
OUT_KEY = {BACKWARD: wire.PSM_NET, FORWARD: wire.MTM_NET}
PATHS = {"backward": (BACKWARD,), "forward": (FORWARD,), "both": (BACKWARD, FORWARD)}


class ShaperConfig(WindowConfig):
    profile: Literal["paper", "two-way"] = Field("paper", description="paper: a perfect forward link (the "
                         "paper's experiment); two-way: the forward link impaired too")
    delay_ms: float = Field(7.0, ge=0, le=60_000, description="backward link: mean one-way delay")
    jitter_ms: float = Field(5.0, ge=0, le=60_000, description="backward link: delay standard deviation")
    loss: float = Field(0.2, ge=0, le=1, description="backward link: Bernoulli loss probability")
    ge_p: float | None = Field(None, ge=0, le=1, description="Gilbert–Elliott p (good→bad); replaces --loss")
    ge_r: float | None = Field(None, ge=0, le=1, description="Gilbert–Elliott r (bad→good)")
    ge_loss_bad: float = Field(1.0, ge=0, le=1, description="Gilbert–Elliott 1-h")
    ge_loss_good: float = Field(0.0, ge=0, le=1, description="Gilbert–Elliott 1-k")
    reorder: float = Field(0.0, ge=0, le=1, description="probability that a packet goes without delay")
    forward_delay_ms: float | None = Field(None, ge=0, le=60_000, description="two-way: the forward link's mean "
                                           "delay (default: the backward link's condition)")
    forward_jitter_ms: float | None = Field(None, ge=0, le=60_000, description="two-way: the forward link's jitter")
    forward_loss: float | None = Field(None, ge=0, le=1, description="two-way: the forward link's loss probability")
    seed: int = Field(0, description="base seed (as tikf reproduce --seed)")
    max_queued: int = Field(65_536, ge=1, le=10_000_000, description="messages waiting to be decoded at most; "
                            "beyond, new ones are counted (dropped_overflow) and dropped, so a flood faster than "
                            "the loop cannot grow the memory without bound")
    wake_early_us: float = Field(500.0, ge=0, le=5_000, description="at most this much early, the loop wakes before a "
                                 "release by as much as its wake-ups have been late (learnt) and waits out the "
                                 "rest on the clock; 0: sleep until the release")

    def condition(self) -> Condition:
        """The backward link's condition."""
        ge = None
        if self.ge_p is not None:
            ge = GilbertElliott(p=self.ge_p, r=self.ge_r if self.ge_r is not None else 1 - self.ge_p,
                                loss_bad=self.ge_loss_bad, loss_good=self.ge_loss_good)
        return Condition(delay_ms=self.delay_ms, jitter_ms=self.jitter_ms, loss=self.loss, ge=ge,
                         reorder=self.reorder)

    def forward_condition(self) -> Condition:
        """The forward link's: perfect in the paper profile; in two-way the ``forward_*`` values over the backward
        link's condition."""
        given = {k: v for k, v in (("delay_ms", self.forward_delay_ms), ("jitter_ms", self.forward_jitter_ms),
                                   ("loss", self.forward_loss)) if v is not None}
        if self.profile == "paper":
            if given:
                raise ConfigError(f"--forward-{next(iter(given)).replace('_', '-')}: the paper profile keeps the "
                                  "forward link perfect; use --profile two-way")
            return Condition()
        base = self.condition()
        return Condition(**{**base.model_dump(), **given, "name": ""}) if given else base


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


class Shaper:
    """Both links' state: their conditions, the trial's clock and draws, the packets in flight."""

    def __init__(self, cfg: ShaperConfig, svc: Service):
        self.cfg, self.svc = cfg, svc
        self.cond = {BACKWARD: cfg.condition(), FORWARD: cfg.forward_condition()}
        self.draws: dict[int, LinkDraws] = {}
        self.max_seq = {BACKWARD: -1, FORWARD: -1}
        self.trial = None  # (trial, run, start) being shaped
        self.clock = {"start_ns": 0, "period_ns": 1, "ahead": 0, "behind": 0}  # the trial clock, in samples
        self.queue = Releases()
        opts = dict(congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.REAL_TIME,
                    express=True)
        self.out = {d: svc.publisher(OUT_KEY[d], **opts) for d in (BACKWARD, FORWARD)}

    def start_trial(self, msg: wire.TrialControl) -> None:
        """The trial's clock and its draws. How far a sequence number may be from the clock is set here, in samples,
        from this service's bounds in ms; the draws never go further (LinkDraws' own bounds)."""
        cfg = self.cfg
        period_ns = int(round(1e9 / msg.rate_hz))
        ahead = int(cfg.max_ahead_ms * 1e6 // period_ns) + 1
        behind = int(cfg.max_behind_ms * 1e6 // period_ns) + 1
        self.clock.update(start_ns=msg.start_time_ns, period_ns=period_ns, ahead=ahead, behind=behind)
        self.max_seq = {BACKWARD: -1, FORWARD: -1}
        for d in (BACKWARD, FORWARD):
            self.draws[d] = LinkDraws(self.cond[d], run_seed(cfg.seed, 0, msg.run, 0, d),
                                      max_ahead_samples=ahead + behind + 1, keep_samples=behind + 1)

    def release(self, d: int, payload: bytes) -> None:
        self.out[d].put(payload)
        self.svc.counters.inc(f"forwarded_{NAMES[d]}")

    def on_packet(self, d: int, msg, recv_mono: int) -> None:
        """A packet of link ``d``: checked against the trial clock (O(1), whatever number it carries), then dropped
        or queued for its delivery time."""
        svc, name = self.svc, NAMES[d]
        if self.trial is None:  # no trial announced yet: no seeds to draw its fate from
            svc.counters.inc(f"skipped_no_trial_{name}")
            return
        expected = (time.time_ns() - self.clock["start_ns"]) // self.clock["period_ns"]
        if msg.seq > expected + self.clock["ahead"]:
            svc.reject("future", IN_KEY[d], f"seq {msg.seq}, trial clock at {expected}")
            return
        fate = self.draws[d].draw(msg.seq) if msg.seq >= expected - self.clock["behind"] else None
        if fate is None:
            svc.reject("stale", IN_KEY[d], f"seq {msg.seq}, trial clock at {expected}")
            return
        svc.counters.inc(f"received_{name}")
        lost, delay = fate
        self.max_seq[d] = max(self.max_seq[d], msg.seq)
        if lost:
            svc.counters.inc(f"dropped_{name}")
            return
        # the link's delay counts from the packet's send time (its publish time), as a one-way delay does: the hop
        # that brought it here is part of it, not added to it (clamped: never before now, never beyond the delay)
        hop = min(max(time.time_ns() - msg.publish_time_ns, 0), delay)
        # encoded now, while it waits: the release itself only puts
        self.queue.push(recv_mono + delay - hop, self.release, d, wire.encode(msg.model_copy(
            update={"injected_delay_ns": delay})))

    def on_control(self, msg: wire.TrialControl, _recv) -> None:
        if msg.event == "end":
            if BACKWARD in self.draws:  # report after the trial's last packets, still queued for their delays
                wait = max(self.draws[d].max_delay_ns() for d in self.draws)
                self.queue.push(time.monotonic_ns() + wait + 1_000_000, lambda: self.svc.maybe_publish_stats(True))
            return
        key = (msg.trial, msg.run, msg.start_time_ns)
        if self.trial == key:
            return  # the console repeats its announcement during a trial
        self.trial = key
        self.start_trial(msg)
        self.svc.begin_trial(msg.trial, msg.run)
        for name in NAMES.values():  # zero, not unknown, for the accounting of a perfect link
            self.svc.counters.inc(f"dropped_{name}", 0)
        log.info("trial %s run %d: backward %s, forward %s", msg.trial, msg.run, self.cond[BACKWARD].name,
                 self.cond[FORWARD].name)

    def on_set(self, msg: wire.ShaperSet, _recv) -> None:
        try:
            new = Condition.model_validate(msg.condition)
        except ValidationError as e:
            self.svc.reject("schema", wire.SHAPER_SET, str(e.errors()[0]["msg"]))
            return
        for d in PATHS[msg.path]:
            self.cond[d] = new
            if d in self.draws:
                self.draws[d].set_condition(new, self.max_seq[d] + 1)
        self.svc.counters.inc("condition_changes")
        log.info("condition of the %s link set to %s", msg.path, new.name)

    def gauges(self, wake: WakeLateness) -> None:
        g = self.svc.gauges
        g["queued"] = float(len(self.queue))
        g["wake_early_us"] = wake.ns / 1e3
        for d, link in wire.LINKS.items():
            g[f"{link}_delay_ms"] = self.cond[d].delay_ms
            g[f"{link}_loss"] = self.cond[d].mean_loss


class Inbox:
    """The subscriptions' callbacks only queue the sample (bounded) and ring a bell; the loop takes them."""

    def __init__(self, svc: Service, max_queued: int):
        self.items: deque = deque()
        self.bell = threading.Event()
        self.svc, self.max_queued = svc, max_queued

    def callback(self, i: int):
        def cb(smp):
            if len(self.items) >= self.max_queued:
                self.svc.counters.inc("dropped_overflow")
                return
            self.items.append((i, smp, time.monotonic_ns()))
            self.bell.set()
        return cb


def _loop(svc: Service, shaper: Shaper, inbox: Inbox, handlers: list, wake: WakeLateness) -> None:
    """Decode what came (for at most 1 ms a round), release what is due, sleep until the next release or the bell."""
    next_gauges = 0
    while not svc.stop.is_set():
        svc.beat()
        end = time.perf_counter() + 0.001  # a flood delays the releases by at most this per round
        while inbox.items and time.perf_counter() < end:
            i, smp, recv = inbox.items.popleft()
            cls, where, handle = handlers[i]
            msg = svc.decode(cls, smp, where)
            if msg is not None:
                handle(msg, recv)
        now = time.monotonic_ns()
        shaper.queue.run_due(now)
        if now >= next_gauges:
            next_gauges = now + 100_000_000
            shaper.gauges(wake)
            svc.maybe_publish_stats()
        if inbox.items:
            continue
        due = shaper.queue.next_due()
        now = time.monotonic_ns()
        wait_ns = 10**8 if due is None else due - now
        if wait_ns > wake.ns:
            sleep_ns = min(wait_ns - wake.ns, 10**8)
            rang = inbox.bell.wait(sleep_ns / 1e9)
            if not rang and due is not None and sleep_ns == wait_ns - wake.ns:  # woke by the timer, for a release
                wake.observe(time.monotonic_ns() - (now + sleep_ns))
            inbox.bell.clear()
        elif wait_ns > 0:
            time.sleep(0)  # the last stretch before a release (the wake-ups' scatter): on the clock


def run(cfg: ShaperConfig, stop: Stopper | None = None, session=None) -> int:
    """One thread does the work (:func:`_loop`); the subscriptions' callbacks only queue (:class:`Inbox`)."""
    cfg.forward_condition()  # a bad combination of flags is refused before anything starts
    svc = Service("network-shaper", cfg, stop, session=session, max_clock_offset_ms=cfg.max_clock_offset_ms,
                  ready=False)
    subs = []
    try:
        shaper = Shaper(cfg, svc)
        inbox = Inbox(svc, cfg.max_queued)
        handlers = [(wire.PsmSample, wire.PSM_RAW, lambda m, t: shaper.on_packet(BACKWARD, m, t)),
                    (wire.MtmSample, wire.MTM_RAW, lambda m, t: shaper.on_packet(FORWARD, m, t)),
                    (wire.TrialControl, wire.CONTROL, shaper.on_control),
                    (wire.ShaperSet, wire.SHAPER_SET, shaper.on_set)]
        subs = [svc.session.declare_subscriber(svc.key(where), inbox.callback(i))
                for i, (_, where, _) in enumerate(handlers)]
        svc.ready()  # subscribed: the liveliness token says so
        sched = set_realtime(cfg.rt_priority)  # this thread only: the Zenoh threads exist already
        gc.freeze()  # what exists now lives on: a full collection would not walk it (pauses of ms at 1 kHz)
        log.info("network-shaper: profile %s, backward %s, forward %s, seed %d, %s", cfg.profile,
                 shaper.cond[BACKWARD].name, shaper.cond[FORWARD].name, cfg.seed, sched)
        _loop(svc, shaper, inbox, handlers, WakeLateness(int(cfg.wake_early_us * 1e3)))
        return 0
    finally:
        svc.stop.set()
        for sub in subs:
            sub.undeclare()
        svc.close()


def main(argv=None) -> int:
    from tikf_services.cli import service_main

    return service_main("network-shaper", ShaperConfig, run, argv, __doc__)
