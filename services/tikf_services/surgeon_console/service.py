"""surgeon-console: replays a trial in real time — each master (MTM) sample, and the trial's recorded
PSM kinematics as the patient-side robot's sensor stream — with sequence number, sample and publish time.
Announces each trial's start (metadata and the initial rows) and end on the control key."""

from __future__ import annotations

import gc
import json
import os
import threading
import time
from pathlib import Path

import numpy as np
import zenoh
from pydantic import Field

from tikf.data.source import DEFAULT_SYNTH_SEED, select_trial
from tikf.errors import ConfigError
from tikf_services import wire
from tikf_services.config import ServiceConfig
from tikf_services.runtime import Service, Stopper, log, run_fixed_rate, set_realtime


class ConsoleConfig(ServiceConfig):
    data: str | None = Field(None, description="JIGSAWS folder (default: the synthetic generator)")
    task: str = Field("Suturing", description="task of --trial")
    trial: str | None = Field(None, description="trial name, e.g. Suturing_B001 (default: the first)")
    seed: int = Field(DEFAULT_SYNTH_SEED, description="seed of the synthetic trial")
    arm: str = Field("right", pattern=r"^(left|right)$", description="instrument being estimated")
    rate_hz: float | None = Field(None, gt=0, le=20_000, description="replay rate (default: the trial's)")
    duration_s: float | None = Field(None, gt=0, description="replay only the first S seconds")
    loop: bool = Field(False, description="replay again and again (soak runs)")
    loops: int = Field(0, ge=0, description="with --loop: stop after N trials (0: until stopped)")
    lead_s: float = Field(1.0, ge=0, le=60, description="time between the start announcement and sample 0")
    catch_up_ms: float = Field(20.0, ge=0, le=10_000, description="after a stall up to this long, publish the "
                               "samples that fell due at once (late, each with its own sample time); after a longer "
                               "one, skip them (counted as skipped)")
    announce_period_s: float = Field(1.0, gt=0, le=60, description="repeat the start announcement this often, "
                                     "so that a service (re)started mid-trial joins it")
    state_file: str | None = Field(None, description="progress file: a console restarted mid-trial resumes the "
                                   "trial where the wall clock says it is")
    gap_s: float = Field(2.0, ge=0, le=600, description="with --loop: pause between trials (lets every service "
                         "report the trial that ended before the next is announced)")
    streams: list[str] = Field(["mtm", "psm"], description="what to publish: mtm, psm or both")
    follow: bool = Field(False, description="patient-side sensor mode: announce nothing, replay the chosen streams "
                         "of the trial another console announces (run it on the patient host with --streams psm)")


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
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(".tmp")
    tmp.write_text(json.dumps(st))
    os.replace(tmp, p)


def publish_sample(cfg: ConsoleConfig, svc: Service, pubs: dict, kin: np.ndarray, k: int, period_ns: int) -> None:
    """Publish sample k of the chosen streams, stamped with the publish time."""
    now = time.time_ns()
    if "mtm" in cfg.streams:
        pubs["mtm"].put(wire.encode(wire.MtmSample(session=cfg.session, seq=k, sample_time_ns=k * period_ns,
                                                   publish_time_ns=now, mtm=kin[k, :38].tolist())))
        svc.counters.inc("published_mtm")
    if "psm" in cfg.streams:
        pubs["psm"].put(wire.encode(wire.PsmSample(session=cfg.session, seq=k, sample_time_ns=k * period_ns,
                                                   publish_time_ns=now, psm=kin[k, 38:].tolist())))
        svc.counters.inc("published_psm")


def run_follower(cfg: ConsoleConfig, stop: Stopper | None = None, session=None) -> int:
    """Sensor mode: replay the chosen streams of each trial another console announces, in step with it."""
    trial = select_trial(cfg.data, cfg.task, cfg.trial, cfg.seed, cfg.duration_s, cfg.rate_hz)
    kin = np.ascontiguousarray(trial.kin)
    svc = Service("patient-sensor", cfg, stop, session=session)
    pending: list = []
    wake = threading.Event()
    state = {"current": None}

    def on_control(sample):
        msg = svc.decode(wire.TrialControl, sample, wire.CONTROL)
        if msg is not None and msg.event == "start" and (msg.trial, msg.run, msg.start_time_ns) != state["current"]:
            pending.append(msg)
            wake.set()

    sub = None
    try:
        opts = dict(congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.REAL_TIME,
                    express=True)
        pubs = {"mtm": svc.session.declare_publisher(svc.key(wire.MTM_RAW), **opts),
                "psm": svc.session.declare_publisher(svc.key(wire.PSM_RAW), **opts)}
        sub = svc.session.declare_subscriber(svc.key(wire.CONTROL), on_control)
        while not svc.stop.is_set():
            svc.maybe_publish_stats()
            if not pending:
                wake.wait(0.2)
                wake.clear()
                continue
            msg = pending.pop()
            pending.clear()
            key = (msg.trial, msg.run, msg.start_time_ns)
            if key == state["current"]:
                continue
            state["current"] = key
            if msg.trial != trial.name or msg.n_samples != len(kin) or abs(msg.rate_hz - trial.rate_hz) > 1e-9:
                svc.counters.inc("rejected_trial")
                log.error("announced trial %s (%d samples at %g Hz) is not the one loaded here (%s, %d at %g Hz)",
                          msg.trial, msg.n_samples, msg.rate_hz, trial.name, len(kin), trial.rate_hz)
                continue
            period_ns = int(round(1e9 / msg.rate_hz))
            k0 = max(0, int(np.ceil((time.time_ns() - msg.start_time_ns) / period_ns)))
            svc.begin_trial(msg.trial, msg.run)
            t0 = time.monotonic_ns() + (msg.start_time_ns - time.time_ns()) + k0 * period_ns

            def tick(i, due, late, k0=k0, period_ns=period_ns):
                if i + k0 < len(kin):
                    publish_sample(cfg, svc, pubs, kin, i + k0, period_ns)
                svc.maybe_publish_stats()

            run_fixed_rate(period_ns, tick, lambda: svc.stop.is_set() or bool(pending), t0_ns=t0,
                           max_ticks=len(kin) - k0)
            svc.maybe_publish_stats(force=True)
        return 0
    finally:
        if sub is not None:
            sub.undeclare()
        svc.close()


def run(cfg: ConsoleConfig, stop: Stopper | None = None, session=None) -> int:
    if not set(cfg.streams) <= {"mtm", "psm"} or not cfg.streams:
        raise ConfigError(f"--streams {','.join(cfg.streams)}: expected mtm, psm or mtm,psm")
    if cfg.follow:
        return run_follower(cfg, stop, session)
    trial = select_trial(cfg.data, cfg.task, cfg.trial, cfg.seed, cfg.duration_s, cfg.rate_hz)
    kin = np.ascontiguousarray(trial.kin)
    rate = trial.rate_hz
    period_ns = int(round(1e9 / rate))
    svc = Service("surgeon-console", cfg, stop, session=session)
    try:
        opts = dict(congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.REAL_TIME,
                    express=True)
        pubs = {"mtm": svc.session.declare_publisher(svc.key(wire.MTM_RAW), **opts),
                "psm": svc.session.declare_publisher(svc.key(wire.PSM_RAW), **opts)}
        pub_ctl = svc.session.declare_publisher(svc.key(wire.CONTROL))
        log.info("surgeon-console: %s", set_realtime(cfg.rt_priority))  # this thread: the Zenoh ones exist
        gc.freeze()  # what exists now lives on: a full collection would not walk it (pauses of ms at 1 kHz)
        run_no = 0
        resume = _load_state(cfg.state_file, trial, rate)
        while not svc.stop.is_set():
            k0 = 0
            if resume is not None:
                run_no, start_wall = resume["run"], resume["start_time_ns"]
                k0 = max(0, int(np.ceil((time.time_ns() - start_wall) / period_ns)))
                svc.counters.inc("resumed")
                log.info("resuming trial %s run %d at sample %d", trial.name, run_no, k0)
                resume = None
            else:
                start_wall = time.time_ns() + int(cfg.lead_s * 1e9)
            ctl = dict(session=cfg.session, trial=trial.name, rate_hz=rate, n_samples=len(kin),
                       start_time_ns=start_wall, arm=cfg.arm, seed=cfg.seed, source=trial.source[:256], run=run_no)
            start_msg = dict(**ctl, initial_mtm=kin[0, :38].tolist(), initial_psm=kin[0, 38:].tolist())

            def announce(start_msg=start_msg):
                pub_ctl.put(wire.encode(wire.TrialControl(event="start", publish_time_ns=time.time_ns(), **start_msg)))

            if k0 == 0:
                svc.begin_trial(trial.name, run_no)
            else:  # resumed: counting restarts with this process
                svc.trial, svc.run = trial.name, run_no
            announce()
            _save_state(cfg.state_file, {"trial": trial.name, "run": run_no, "start_time_ns": start_wall,
                                         "n_samples": len(kin), "rate_hz": rate})
            log.info("trial %s run %d: %d samples at %g Hz from %s", trial.name, run_no, len(kin), rate,
                     trial.source)
            t0 = time.monotonic_ns() + (start_wall - time.time_ns()) + k0 * period_ns
            every = max(1, int(round(cfg.announce_period_s * rate)))

            def tick(i, due, late, k0=k0, announce=announce, every=every):
                k = i + k0
                if k >= len(kin):
                    return
                publish_sample(cfg, svc, pubs, kin, k, period_ns)
                if late > 1_000_000:
                    svc.counters.inc("late")
                if k % every == every - 1:
                    announce()
                svc.maybe_publish_stats()

            res = run_fixed_rate(period_ns, tick, svc.stop.is_set, t0_ns=t0, max_ticks=len(kin) - k0,
                                 catch_up_ns=int(cfg.catch_up_ms * 1e6))
            svc.counters.inc("skipped", res["skipped"])
            if svc.stop.is_set():
                break  # stopped mid-trial: the state file lets a restart resume
            pub_ctl.put(wire.encode(wire.TrialControl(event="end", publish_time_ns=time.time_ns(), **ctl)))
            _save_state(cfg.state_file, None)
            svc.maybe_publish_stats(force=True)
            run_no += 1
            if not cfg.loop or (cfg.loops and run_no >= cfg.loops) or svc.stop.wait(cfg.gap_s):
                break
        # stay until stopped, so that late subscribers still see this service's final statistics
        while not cfg.loop and not svc.stop.wait(0.5):
            svc.maybe_publish_stats()
        return 0
    finally:
        svc.close()


def main(argv=None) -> int:
    from tikf_services.cli import service_main

    return service_main("surgeon-console", ConsoleConfig, run, argv, __doc__)
