"""surgeon-console: the surgeon's side of the loop — replays a trial's master (MTM) samples in real time as the
commands to the robot, each with its sequence number, sample time and publish time, and announces each trial's
start (metadata and the initial rows) and end on the control key. The patient-robot executes the commands as the
forward link delivers them; the patient-estimator, beside the console, reads them at once (the master is local)."""

from __future__ import annotations

import gc
import json
import time
from pathlib import Path
from typing import Literal

import numpy as np
import zenoh
from pydantic import Field

from tikf.data.columns import column_names
from tikf.data.source import DEFAULT_SYNTH_SEED, select_trial
from tikf.fileio import write_text_atomic
from tikf_services import wire
from tikf_services.config import ServiceConfig
from tikf_services.runtime import Service, Stopper, log, run_fixed_rate, set_realtime, wait_for_services

NAMES = column_names()  # the rows' names, sent with the trial's start


class ConsoleConfig(ServiceConfig):
    data: str | None = Field(None, description="JIGSAWS folder (default: the synthetic generator)")
    task: str = Field("Suturing", description="task of --trial")
    trial: str | None = Field(None, description="trial name, e.g. Suturing_B001 (default: the first)")
    seed: int = Field(DEFAULT_SYNTH_SEED, description="seed of the synthetic trial")
    arm: Literal["left", "right", "both"] = Field("both", description="the instruments to estimate, announced with "
                                                  "the trial (both: every one the estimator's model has)")
    rate_hz: float | None = Field(None, gt=0, le=20_000, description="replay rate (default: the trial's)")
    duration_s: float | None = Field(None, gt=0, description="replay only the first S seconds")
    loop: bool = Field(False, description="replay again and again (soak runs)")
    loops: int = Field(0, ge=0, description="with --loop: stop after N trials (0: until stopped)")
    lead_s: float = Field(1.0, ge=0, le=60, description="time between the start announcement and sample 0")
    wait_for: list[Literal[wire.SERVICES]] = Field(
        [], description="announce the first trial only once these services are ready (hold their liveliness tokens), "
        "e.g. network-shaper,patient-robot,patient-estimator,monitor; --lead-s then counts from there")
    wait_timeout_s: float = Field(300.0, gt=0, le=3600, description="with --wait-for: give up (exit 2, naming the "
                                  "services missing) after this long")
    catch_up_ms: float = Field(20.0, ge=0, le=10_000, description="after a stall up to this long, publish the "
                               "samples that fell due at once (late, each with its own sample time); after a longer "
                               "one, skip them (counted as skipped)")
    announce_period_s: float = Field(1.0, gt=0, le=60, description="repeat the start announcement this often, "
                                     "so that a service (re)started mid-trial joins it")
    state_file: str | None = Field(None, description="progress file: a console restarted mid-trial resumes the "
                                   "trial where the wall clock says it is")
    gap_s: float = Field(2.0, ge=0, le=600, description="with --loop: pause between trials (lets every service "
                         "report the trial that ended before the next is announced)")


def _load_state(path: str | None, trial, rate: float) -> dict | None:
    """The saved progress of this trial, if it is still running by the wall clock."""
    if not path:
        return None
    try:
        st = json.loads(Path(path).read_text())
        end = st["start_time_ns"] + int(st["n_samples"] * 1e9 / rate)
        if st["trial"] == trial.name and st["n_samples"] == len(trial) and st["rate_hz"] == rate \
                and time.time_ns() < end:
            return st
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return None


def _save_state(path: str | None, st: dict | None) -> None:
    if not path:
        return
    p = Path(path)
    if st is None:
        p.unlink(missing_ok=True)
        return
    write_text_atomic(p, json.dumps(st))


class Console:
    """One console: its trial, its publishers and the trials it plays (run by :func:`run`)."""

    def __init__(self, cfg: ConsoleConfig, svc: Service):
        self.cfg, self.svc = cfg, svc
        self.trial = select_trial(cfg.data, cfg.task, cfg.trial, cfg.seed, cfg.duration_s, cfg.rate_hz)
        self.kin = np.ascontiguousarray(self.trial.kin)
        self.rate = self.trial.rate_hz
        self.period_ns = int(round(1e9 / self.rate))
        opts = dict(congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.REAL_TIME,
                    express=True)
        self.pub = svc.publisher(wire.MTM_RAW, **opts)
        self.pub_ctl = svc.publisher(wire.CONTROL)

    def publish(self, k: int) -> None:
        """Command k: master sample k, stamped with the publish time."""
        self.pub.put(wire.encode(wire.MtmSample(session=self.cfg.session, seq=k, sample_time_ns=k * self.period_ns,
                                                publish_time_ns=time.time_ns(), mtm=self.kin[k, :38].tolist())))
        self.svc.counters.inc("published_mtm")

    def control(self, run_no: int, start_wall: int) -> dict:
        """The trial's announcement fields (without the event)."""
        t = self.trial
        return dict(session=self.cfg.session, trial=t.name, rate_hz=self.rate, n_samples=len(self.kin),
                    start_time_ns=start_wall, arm=self.cfg.arm, seed=self.cfg.seed, source=t.source[:256], run=run_no)

    def announce(self, ctl: dict) -> None:
        self.pub_ctl.put(wire.encode(wire.TrialControl(event="start", publish_time_ns=time.time_ns(), **ctl,
                                                       initial_mtm=self.kin[0, :38].tolist(),
                                                       initial_psm=self.kin[0, 38:].tolist(),
                                                       mtm_columns=list(NAMES[:38]), psm_columns=list(NAMES[38:]))))

    def play(self, run_no: int, start_wall: int, k0: int) -> bool:
        """Announce and play one trial from sample ``k0``; False when stopped mid-trial."""
        cfg, svc, n = self.cfg, self.svc, len(self.kin)
        ctl = self.control(run_no, start_wall)
        if k0 == 0:
            svc.begin_trial(self.trial.name, run_no)
        else:  # resumed: counting restarts with this process
            svc.trial, svc.run = self.trial.name, run_no
        self.announce(ctl)
        _save_state(cfg.state_file, {"trial": self.trial.name, "run": run_no, "start_time_ns": start_wall,
                                     "n_samples": n, "rate_hz": self.rate})
        log.info("trial %s run %d: %d commands at %g Hz from %s", self.trial.name, run_no, n, self.rate,
                 self.trial.source)
        t0 = time.monotonic_ns() + (start_wall - time.time_ns()) + k0 * self.period_ns
        every = max(1, int(round(cfg.announce_period_s * self.rate)))

        def tick(i, due, late):
            k = i + k0
            svc.beat()
            if k >= n:
                return
            self.publish(k)
            if late > 1_000_000:
                svc.counters.inc("late")
            if k % every == every - 1:
                self.announce(ctl)
            svc.maybe_publish_stats()

        res = run_fixed_rate(self.period_ns, tick, svc.stop.is_set, t0_ns=t0, max_ticks=n - k0,
                             catch_up_ns=int(cfg.catch_up_ms * 1e6), idle=svc.idle)
        svc.counters.inc("skipped", res["skipped"])
        if svc.stop.is_set():
            return False  # stopped mid-trial: the state file lets a restart resume
        self.pub_ctl.put(wire.encode(wire.TrialControl(event="end", publish_time_ns=time.time_ns(), **ctl)))
        _save_state(cfg.state_file, None)
        svc.maybe_publish_stats(force=True)
        return True

    def run(self) -> None:
        """Every trial to play (one, or a loop), resuming a trial in progress from the state file."""
        cfg, svc = self.cfg, self.svc
        run_no = 0
        resume = _load_state(cfg.state_file, self.trial, self.rate)
        while not svc.stop.is_set():
            k0 = 0
            if resume is not None:
                run_no, start_wall = resume["run"], resume["start_time_ns"]
                k0 = max(0, int(np.ceil((time.time_ns() - start_wall) / self.period_ns)))
                svc.counters.inc("resumed")
                log.info("resuming trial %s run %d at sample %d", self.trial.name, run_no, k0)
                resume = None
            else:
                start_wall = time.time_ns() + int(cfg.lead_s * 1e9)
            if not self.play(run_no, start_wall, k0):
                break
            run_no += 1
            if not cfg.loop or (cfg.loops and run_no >= cfg.loops) or svc.wait(cfg.gap_s):
                break
        # stay until stopped, so that late subscribers still see this service's final statistics
        while not cfg.loop and not svc.stop.wait(0.5):
            svc.idle()


def run(cfg: ConsoleConfig, stop: Stopper | None = None, session=None) -> int:
    svc = Service("surgeon-console", cfg, stop, session=session)
    try:
        console = Console(cfg, svc)
        if cfg.wait_for:  # beating and publishing its stats meanwhile: waiting is not being stuck
            waited = wait_for_services(svc.session, cfg.session, cfg.wait_for, cfg.wait_timeout_s, svc.idle, svc.stop)
            log.info("surgeon-console: %s ready after %.1f s", ", ".join(cfg.wait_for), waited)
        log.info("surgeon-console: %s", set_realtime(cfg.rt_priority))  # this thread: the Zenoh ones exist
        gc.freeze()  # what exists now lives on: a full collection would not walk it (pauses of ms at 1 kHz)
        console.run()
        return 0
    finally:
        svc.close()


def main(argv=None) -> int:
    from tikf_services.cli import service_main

    return service_main("surgeon-console", ConsoleConfig, run, argv, __doc__)
