"""patient-robot: the patient side of the loop. At each of its control ticks it executes the newest command the
forward link has delivered (by sequence number: an older one arriving late is ignored; none new means it holds the
last) and publishes a PSM sample — its own tick and time, and the sequence number of the command in force, as
teleoperation stacks echo — into the backward link, and the instrument's true position on ``truth``, outside the
shaped path, for the monitor only.

For a recorded trial the recording is what the robot does when every command arrives at once (the PSM follows the
master at zero lag), so with command c in force the instrument is at the recorded PSM at c. The robot loads the
same trial as the console (``--data``/``--trial``/``--seed``) and follows the trials the console announces."""

from __future__ import annotations

import gc
import threading
import time

import numpy as np
import zenoh
from pydantic import Field

from tikf.data.source import DEFAULT_SYNTH_SEED, select_trial
from tikf_services import wire
from tikf_services.config import WindowConfig
from tikf_services.runtime import (
    Seen,
    Service,
    Stopper,
    log,
    run_fixed_rate,
    set_realtime,
)

PUMP_BUDGET_S = 0.001  # at most this long taking commands per tick: a flood delays a tick by no more


class RobotConfig(WindowConfig):
    data: str | None = Field(None, description="JIGSAWS folder of the trial to execute (default: the synthetic "
                             "generator) — the same as the console's")
    task: str = Field("Suturing", description="task of --trial")
    trial: str | None = Field(None, description="trial name, e.g. Suturing_B001 (default: the first)")
    seed: int = Field(DEFAULT_SYNTH_SEED, description="seed of the synthetic trial")
    rate_hz: float | None = Field(None, gt=0, le=20_000, description="control rate (default: the trial's)")
    duration_s: float | None = Field(None, gt=0, description="only the first S seconds of the trial")
    robot_phase: float = Field(0.25, ge=0, lt=1, description="the robot ticks this fraction of a period after each "
                               "sample instant and executes the newest command received by then (the commands cross "
                               "two hops and the shaper first: 8.3 ms at 30 Hz covers that on a loaded machine)")
    catch_up_ms: float = Field(20.0, ge=0, le=10_000, description="after a stall up to this long, run the ticks that "
                               "fell due at once (late); after a longer one, skip to the current tick")


class Robot:
    """One robot: the trial it executes, the command in force, its publishers and subscriptions."""

    def __init__(self, cfg: RobotConfig, svc: Service, trial):
        self.cfg, self.svc = cfg, svc
        self.trial = trial
        self.kin = np.ascontiguousarray(self.trial.kin)
        self.psm_rows = [row.tolist() for row in self.kin[:, 38:]]  # made once: a tick only looks them up
        opts = dict(congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.REAL_TIME,
                    express=True)
        self.pub_psm = svc.publisher(wire.PSM_RAW, **opts)
        self.pub_truth = svc.publisher(wire.TRUTH, **opts)
        self.commands = svc.session.declare_subscriber(svc.key(wire.MTM_NET), zenoh.handlers.FifoChannel(1 << 16))
        self.pending: list[wire.TrialControl] = []
        self.wake = threading.Event()
        self.current = None  # (trial, run, start) being executed
        self.ctl = svc.session.declare_subscriber(svc.key(wire.CONTROL), self._on_control)
        self.c: int | None = None  # the command in force (None: none known yet, joining a running trial)
        self.n = len(self.kin)
        self.behind = 1
        self.seen = Seen(1)  # the commands received, over the window a command may be in

    def _on_control(self, sample) -> None:
        msg = self.svc.decode(wire.TrialControl, sample, wire.CONTROL)
        if msg is not None and msg.event == "start" and (msg.trial, msg.run, msg.start_time_ns) != self.current:
            self.pending.append(msg)
            self.wake.set()

    def close(self) -> None:
        for sub in (self.commands, self.ctl):
            sub.undeclare()

    def _fits(self, msg: wire.TrialControl) -> bool:
        if msg.trial == self.trial.name and msg.n_samples == self.n and abs(msg.rate_hz - self.trial.rate_hz) < 1e-9:
            return True
        self.svc.counters.inc("rejected_trial")
        log.error("announced trial %s (%d samples at %g Hz) is not the one loaded here (%s, %d at %g Hz)", msg.trial,
                  msg.n_samples, msg.rate_hz, self.trial.name, self.n, self.trial.rate_hz)
        return False

    def take_commands(self, k: int, ahead: int) -> None:
        """Every command delivered since the last tick: the newest by sequence number wins; one beyond the trial,
        more than ``ahead`` ticks ahead of this one or more than ``behind`` behind is counted and skipped, never
        executed, and a command that came already is counted as a duplicate (not as received)."""
        svc = self.svc
        end = time.perf_counter() + PUMP_BUDGET_S
        while time.perf_counter() < end:
            smp = self.commands.try_recv()
            if smp is None:
                return
            msg = svc.decode(wire.MtmSample, smp, wire.MTM_NET)
            if msg is None:
                continue
            if msg.seq >= self.n or msg.seq > k + ahead:
                svc.reject("future", wire.MTM_NET, f"command {msg.seq} at robot tick {k}")
                continue
            if msg.seq < k - self.behind:
                svc.reject("stale_mtm", wire.MTM_NET, f"command {msg.seq} at robot tick {k}")
                continue
            if self.c is None or msg.seq > self.c:
                self.c = msg.seq
                self.seen.add(msg.seq)
                svc.counters.inc("received_mtm")
                continue
            svc.counters.inc("superseded_mtm")  # older than the one in force: ignored
            if self.seen.add(msg.seq):
                svc.counters.inc("received_mtm")
            else:
                svc.reject("duplicate_mtm", wire.MTM_NET, f"command {msg.seq} came already")

    def tick(self, k: int, period_ns: int, ahead: int) -> None:
        """Robot tick k: take the commands delivered, execute the newest, publish the sample and the truth."""
        self.svc.beat()
        if k >= self.n:  # skipped past the trial's end after a stall (max_ticks counts the ticks run, not skipped)
            return
        self.take_commands(k, ahead)
        c = self.c
        if c is None:  # joined mid-trial: no command known yet
            self.svc.counters.inc("ticks_without_command")
            return
        now = time.time_ns()
        session = self.cfg.session
        self.pub_psm.put(wire.encode_fields(wire.PsmSample, session, seq=k, command_seq=c,
                                            sample_time_ns=k * period_ns, publish_time_ns=now, psm=self.psm_rows[c]))
        self.pub_truth.put(wire.encode_fields(wire.Truth, session, seq=k, command_seq=c, sample_time_ns=k * period_ns,
                                              publish_time_ns=now, psm=self.psm_rows[c],
                                              psm_commanded=self.psm_rows[k]))
        self.svc.counters.inc("published_psm")
        if c < k:
            self.svc.counters.inc("ticks_behind")
        self.svc.maybe_publish_stats()

    def follow(self, msg: wire.TrialControl) -> None:
        """Execute one announced trial from the current tick (from its start, or joining it after a restart)."""
        cfg, svc = self.cfg, self.svc
        self.current = (msg.trial, msg.run, msg.start_time_ns)
        if not self._fits(msg):
            return
        period_ns = int(round(1e9 / msg.rate_hz))
        k0 = max(0, int(np.ceil((time.time_ns() - msg.start_time_ns) / period_ns - cfg.robot_phase)))
        self.c = 0 if k0 == 0 else None  # at the start the initial state is in force
        svc.begin_trial(msg.trial, msg.run)
        if k0:
            svc.counters.inc("joined_mid_trial")
        ahead = int(cfg.max_ahead_ms * 1e6 // period_ns) + 1
        self.behind = int(cfg.max_behind_ms * 1e6 // period_ns) + 1
        self.seen = Seen(ahead + self.behind + 1)
        t0 = time.monotonic_ns() + (msg.start_time_ns - time.time_ns()) + int(cfg.robot_phase * period_ns)
        log.info("trial %s run %d: executing from tick %d, phase %g", msg.trial, msg.run, k0, cfg.robot_phase)
        res = run_fixed_rate(period_ns, lambda i, due, late: self.tick(i + k0, period_ns, ahead),
                             lambda: svc.stop.is_set() or bool(self.pending), t0_ns=t0 + k0 * period_ns,
                             max_ticks=self.n - k0, catch_up_ns=int(cfg.catch_up_ms * 1e6), idle=svc.idle)
        svc.counters.inc("skipped", res["skipped"])
        svc.maybe_publish_stats(force=True)

    def run(self) -> None:
        svc = self.svc
        while not svc.stop.is_set():
            svc.idle()
            late = 0
            while (smp := self.commands.try_recv()) is not None:  # between trials nothing is executed (the last
                late += svc.decode(wire.MtmSample, smp, wire.MTM_NET) is not None  # trial's in flight end here)
            if late:
                svc.counters.inc("arrived_after_end_mtm", late)
                svc.maybe_publish_stats(force=True)  # the accounting of the trial that ended is complete now
            if not self.pending:
                self.wake.wait(0.2)
                self.wake.clear()
                continue
            msg = self.pending[-1]
            self.pending.clear()
            if (msg.trial, msg.run, msg.start_time_ns) != self.current:
                self.follow(msg)


def run(cfg: RobotConfig, stop: Stopper | None = None, session=None) -> int:
    trial = select_trial(cfg.data, cfg.task, cfg.trial, cfg.seed, cfg.duration_s, cfg.rate_hz)
    svc = Service("patient-robot", cfg, stop, session=session, max_clock_offset_ms=cfg.max_clock_offset_ms,
                  ready=False)
    robot = None
    try:
        robot = Robot(cfg, svc, trial)
        svc.ready()  # subscribed: the liveliness token says so
        log.info("patient-robot: %s, trial %s (%d ticks)", set_realtime(cfg.rt_priority), robot.trial.name, robot.n)
        gc.freeze()
        robot.run()
        return 0
    finally:
        if robot is not None:
            robot.close()
        svc.close()


def main(argv=None) -> int:
    from tikf_services.cli import service_main

    return service_main("patient-robot", RobotConfig, run, argv, __doc__)
