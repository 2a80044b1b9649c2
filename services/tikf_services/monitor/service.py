"""The monitor service: follows trials on the wire, prints a live line about once a second, writes a report per
trial, and optionally records the session (MCAP) and serves the dashboard. :class:`MonitorCore` does the
scoring; this is the wiring around it."""

from __future__ import annotations

import logging
import os
import sys
import threading
import time

from pydantic import Field

from tikf.errors import TikfError
from tikf.fileio import ensure_dir
from tikf_services import wire
from tikf_services.config import ServiceConfig
from tikf_services.monitor.core import EXPECT, NAME, MonitorCore, MonitorLimits, limits_of
from tikf_services.monitor.report import fmt, write_report
from tikf_services.runtime import Service, Stopper
from tikf_services.status import StatusLine, services_line

log = logging.getLogger("tikf.monitor")


class MonitorConfig(ServiceConfig, MonitorLimits):
    """The monitor's settings (plus the shared transport settings and the plausibility bounds)."""

    window_s: float = Field(5.0, gt=0, le=3600, description="window of the windowed fit %, seconds")
    report_dir: str = Field("tikf-out/monitor", description="directory for report.json / report.md")
    display: bool = Field(True, description="print a live line about once a second on stderr")
    exit_after_trials: int = Field(0, ge=0, description="exit 0 after this many trial reports (0: until SIGTERM)")
    expect_services: list[str] = Field(EXPECT, description="services whose liveliness is watched")
    grace_s: float = Field(1.0, ge=0, le=600, description="wait after a trial's end for late estimates, seconds")
    record: str | None = Field(None, description="also record every message of the session into this new MCAP file")
    http: str | None = Field(None, description="serve the live dashboard, /metrics and /api/report on HOST:PORT, "
                             "e.g. 127.0.0.1:8050")
    foxglove: str | None = Field(None, description="serve Foxglove's WebSocket protocol (poses, transforms, logs, "
                                 "the tikf messages) on HOST:PORT, e.g. 127.0.0.1:8765; no authentication")


def _instruments_line(s: dict) -> str:
    """Each instrument's ``now`` RMSE in brief: ``R 0.52 mm 1.9° jaw 2.3°, L …`` (orientation and jaw when
    estimated)."""
    parts = []
    for side, ins in (s.get("instruments") or {}).items():
        rot, jaw = ins["orientation"]["now"]["rmse_deg"], ins["jaw"]["now"]["rmse_deg"]
        parts.append(f"{side[0].upper()} {fmt(ins['position']['now']['rmse_mm'], ' mm')}"
                     + ("" if rot is None else f" {fmt(rot, '°', 1)}")
                     + ("" if jaw is None else f" jaw {fmt(jaw, '°', 1)}"))
    return ", ".join(parts)


def _live_line(s: dict, seen=()) -> str:
    alive = s["alive"]
    down = [k for k, v in alive.items() if not v]
    stuck = [k for k, v in s.get("stuck", {}).items() if v]
    tail = f"alive {len(alive) - len(down)}/{len(alive)}" + (f" (down: {', '.join(down)})" if down else "") + (
        f" STUCK: {', '.join(stuck)}" if stuck else "")
    if s["trial"] is None:  # which services are still starting (never seen) and which went down
        return f"[idle] {services_line(alive, seen)}" + (f" STUCK: {', '.join(stuck)}" if stuck else "")
    return (f"[{s['trial']} run {s['run']} {s['state']}] k {s['k']}/{s['n_samples']} "
            f"fit {fmt(s['fit_percent'], '%')} (win {fmt(s['window_fit_percent'], '%')}) "
            f"rmse {_instruments_line(s) or fmt(s['rmse_mm'], ' mm')} "
            f"loss {fmt(None if s['loss'] is None else 100 * s['loss'], '%', 1)} "
            f"delay {fmt(s['delay_mean_ms'], '', 1)}±{fmt(s['jitter_ms'], ' ms', 1)} "
            f"lat p50 {fmt(s['latency_p50_ms'], ' ms', 1)} STALE {'ALARM' if s['stale_alarm'] else 'ok'} {tail}")


class _MonitorService(Service):
    """A :class:`Service` whose rejects are also counted by the core."""

    def __init__(self, *a, on_reject, **kw):
        self._on_reject = on_reject
        super().__init__(*a, **kw)

    def reject(self, reason: str, where: str, detail: str = "") -> None:
        super().reject(reason, where, detail)
        self._on_reject(reason, where)


class Monitor:
    """The monitor's wiring: its subscriptions feed the core under one lock (and the recorder), its loop writes the
    reports that fall due and the live line."""

    def __init__(self, cfg: MonitorConfig, stop: Stopper, session=None):
        self.cfg = cfg
        self.core = MonitorCore(cfg.window_s, cfg.expect_services, settle_s=max(cfg.grace_s, 0.5),
                                limits=limits_of(cfg))
        self.lock = threading.RLock()
        self.subs: list = []
        self.svc = self.recorder = self.dash = self.view = self.live = None
        self.reports = self.failures = 0
        self.status = StatusLine(sys.stderr)  # in place on a terminal, else a line when it changes
        self.svc = _MonitorService(NAME, cfg, stop, session, on_reject=self._on_reject, ready=False)
        self.core.count = lambda reason: self.svc.counters.inc(f"rejected_{reason}")  # what the core refused
        try:
            if cfg.http:
                from tikf_services.monitor.dashboard import Dashboard, parse_http

                self.dash = Dashboard(self.core, self.lock, *parse_http(cfg.http), session=cfg.session).start()
                log.info("monitor: dashboard on http://%s:%d/", *self.dash.address[:2])
            if cfg.record or cfg.foxglove:
                from tikf_services.monitor.foxglove_view import FoxgloveView

                self.view = FoxgloveView(cfg.session)
            if cfg.foxglove:  # every topic known now declared before a client can connect (LiveServer.declare)
                from tikf_services.monitor.dashboard import parse_http
                from tikf_services.monitor.foxglove_live import LiveServer
                from tikf_services.monitor.recorder import json_schema, model_for, schema_name

                streams = (wire.CONTROL, wire.TRUTH, wire.ESTIMATE, wire.PSM_NET, wire.MTM_NET)
                self.live = LiveServer(*parse_http(cfg.foxglove, "--foxglove", 8765), channels=self.view.channels(),
                                       wire_channels=[(wire.key(cfg.session, s), schema_name(model_for(s)),
                                                       json_schema(model_for(s))) for s in streams])
                log.info("monitor: Foxglove WebSocket on ws://%s:%d (no authentication)", self.live.host,
                         self.live.port)
            if cfg.record:  # created once connected: a failed start leaves no file behind
                from tikf.recording import Recorder

                self.recorder = Recorder(cfg.record)
        except BaseException:
            self.close()
            raise

    def _on_reject(self, reason, where) -> None:
        with self.lock:
            self.core.on_reject(reason, where)

    def subscribe(self, stream: str, cls, handler) -> None:
        """Decode ``stream``'s messages as ``cls`` and hand them to ``handler`` (and the recorder) under the lock."""
        from tikf_services.monitor.recorder import record_message

        svc, counter = self.svc, "received_" + stream.replace("/", "_").replace("*", "").strip("_")

        def callback(sample):
            recv_ns = time.time_ns()
            msg = svc.decode(cls, sample, stream)
            if msg is not None:
                svc.counters.inc(counter)
                with self.lock:
                    handler(msg, recv_ns)
                    if self.recorder is not None and record_message(self.recorder, str(sample.key_expr), msg,
                                                                    recv_ns):
                        svc.counters.inc("recorded")
                    if self.view is not None:
                        self.foxglove(str(sample.key_expr), msg, recv_ns)

        self.subs.append(svc.session.declare_subscriber(svc.key(stream), callback))

    def foxglove(self, key: str, msg, recv_ns: int) -> None:
        """(Under the lock.) ``msg``'s Foxglove messages into the recording and to the live server, and ``msg``
        itself to the live server (as JSON on its key)."""
        self.send_views(self.view.on(msg, recv_ns), recv_ns)
        if self.live is not None:
            from tikf_services.monitor.recorder import json_schema, schema_name

            self.live.log_wire(key, msg, recv_ns, schema_name(type(msg)), json_schema(type(msg)))

    def send_views(self, outs, recv_ns: int) -> None:
        from tikf_services.monitor.recorder import record_foxglove

        for o in outs:
            if self.recorder is not None and record_foxglove(self.recorder, o, recv_ns):
                self.svc.counters.inc("recorded_foxglove")
            if self.live is not None:
                self.live.log(o.topic, o.schema, o.message_encoding, o.data, recv_ns)

    def subscribe_all(self) -> None:
        import zenoh

        core = self.core
        self.subscribe(wire.TRUTH, wire.Truth, core.on_truth)
        self.subscribe(wire.PSM_NET, wire.PsmSample, core.on_net_psm)
        self.subscribe(wire.MTM_NET, wire.MtmSample, core.on_net_mtm)
        self.subscribe(wire.ESTIMATE, wire.Estimate, core.on_estimate)
        self.subscribe(wire.GIVEN_ESTIMATE, wire.GivenEstimate, core.on_given)
        self.subscribe(wire.CONTROL, wire.TrialControl, core.on_control)
        self.subscribe(f"{wire.STATS}/**", wire.ServiceStats, core.on_stats)
        if self.recorder is not None:  # recorded only: the monitor computes nothing from these
            for stream, cls in ((wire.MTM_RAW, wire.MtmSample), (wire.PSM_RAW, wire.PsmSample),
                                (wire.SHAPER_SET, wire.ShaperSet)):
                self.subscribe(stream, cls, lambda _m, _t: None)

        def on_alive(sample):
            name = str(sample.key_expr).split(f"/{wire.ALIVE}/", 1)[-1]
            alive, now = sample.kind != zenoh.SampleKind.DELETE, time.time_ns()
            with self.lock:
                core.on_alive(name, alive, now)
                if self.view is not None:
                    self.send_views(self.view.on_alive(name, alive, now), now)

        self.subs.append(self.svc.session.liveliness().declare_subscriber(self.svc.key(f"{wire.ALIVE}/**"), on_alive,
                                                                           history=True))
        with self.lock:
            core.on_alive(NAME, True, time.time_ns())

    def write(self, rep: dict) -> bool:
        """Write one trial's report; True when that was the last one asked for (``exit_after_trials``)."""
        cfg, svc = self.cfg, self.svc
        self.status.end()  # the log line below on a line of its own
        try:
            paths = write_report(rep, cfg.report_dir)
            svc.counters.inc("reports_written")
            log.info("monitor: trial %s report written to %s", (rep["trial"] or {}).get("name"), paths[0])
        except (OSError, ValueError, TikfError) as e:
            self.failures += 1
            svc.counters.inc("report_errors")
            log.error("monitor: cannot write the report into %s: %s", cfg.report_dir, e)
        self.reports += 1
        return bool(cfg.exit_after_trials and self.reports >= cfg.exit_after_trials)

    def show(self, snap: dict, tty: bool) -> None:
        self.svc.gauges = {k: float(snap[k]) for k in ("fit_percent", "window_fit_percent", "rmse_mm", "loss",
                                                       "delay_p50_ms", "latency_p50_ms", "stale_alarm")
                           if snap[k] is not None}
        if self.cfg.display:
            with self.lock:
                seen = [k for k, r in self.core.alive.items() if r["seen"]]
            self.status.tty = tty
            self.status.show(_live_line(snap, seen))

    def loop(self, stop: Stopper) -> int:
        tty = sys.stderr.isatty()
        grace_ns = int(self.cfg.grace_s * 1e9)
        next_live = time.monotonic()
        while not stop.wait(0.1):
            self.svc.beat()
            now = time.time_ns()
            with self.lock:
                due = self.core.poll(now, grace_ns)
                snap = self.core.snapshot(now) if time.monotonic() >= next_live else None
            for rep in due:
                if self.write(rep):
                    return 1 if self.failures else 0
            if snap is not None:
                next_live = time.monotonic() + 1.0
                self.show(snap, tty)
            self.svc.maybe_publish_stats()
        return 1 if self.failures else 0

    def close(self) -> None:
        if self.dash is not None:
            self.dash.close()
        if self.live is not None:
            with self.lock:
                self.live.close()
                self.live = None
        for s in self.subs:
            try:
                s.undeclare()
            except Exception:  # the session may already be gone
                pass
        try:
            if self.svc is not None:
                self.svc.close()
        finally:
            if self.recorder is not None:
                with self.lock:  # after the last callback that got the lock
                    self.recorder.close()
                log.info("monitor: recording %s closed (%s)", self.recorder.file, dict(self.recorder.counters))


def run(cfg: MonitorConfig, stop: Stopper | None = None, session=None) -> int:
    """Follow trials until ``stop`` (or the ``exit_after_trials``-th report); 0 on success, 1 if a report failed."""
    stop = stop or Stopper()
    ensure_dir(cfg.report_dir, "--report-dir")
    if cfg.record:  # said now, not once connected
        from tikf.recording import check_new

        try:
            check_new(cfg.record)
        except TikfError as e:
            raise TikfError(f"--record {e}") from None
    if not os.access(cfg.report_dir, os.W_OK | os.X_OK):  # said now, not after the first trial
        raise TikfError(f"--report-dir {cfg.report_dir}: not writable by this user (uid {os.getuid()})")
    mon = None
    try:
        mon = Monitor(cfg, stop, session)
        mon.subscribe_all()
        mon.svc.ready()  # subscribed: the liveliness token says so
        return mon.loop(stop)
    finally:
        if mon is not None:
            mon.close()


def main(argv=None) -> int:
    from tikf_services.cli import service_main

    return service_main("monitor", MonitorConfig, run, argv, "Follow trials on the wire; report accuracy, network "
                        "figures, latency, STALE alarms and liveliness.")


if __name__ == "__main__":
    raise SystemExit(main())
