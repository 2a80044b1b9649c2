"""tikf demo: the whole two-way loop on this machine — a Zenoh router and the five services (surgeon-console,
network-shaper, patient-robot, patient-estimator at the surgeon side, monitor) as separate OS processes on loopback
(a free port) — replaying one trial under one network condition (on both links; ``--profile paper``: the feedback
alone), every instrument estimated (position, orientation, jaw). Mutual TLS and the default-deny ACL unless
``--insecure`` (certificates made in, or reused from, ``<out>/certs``). Prints the monitor's final report beside
the offline evaluation of the same trial, condition, seeds and tick phases; per instrument the two must agree —
position fit within ``agree_pp`` percentage points, orientation and jaw RMSE within ``agree_rel`` of the offline
figure (or ``agree_deg`` degrees, for an offline RMSE near zero). Ctrl-C stops every child."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import ClassVar, Literal

from pydantic import Field

from tikf.errors import TikfError
from tikf.fileio import write_text_atomic
from tikf_services.config import build
from tikf_services.launch import Children, wait_alive
from tikf_services.status import COMPILING, StatusLine, waiting_for
from tikf_services.tools.common import (
    SecureTool,
    insecure_warning,
    local_configs,
    output_folder,
    router_endpoints,
    summary_line,
)

SERVICE_ORDER = ("network-shaper", "patient-robot", "patient-estimator", "monitor")


class DemoConfig(SecureTool):
    """What to replay, under which condition, and where the output goes."""

    READS_ENVIRONMENT: ClassVar[bool] = False
    FLAGS: ClassVar[dict[str, tuple[str, ...]]] = {"duration_s": ("--duration-s", "--duration"),
                                                   "json_out": ("--json",)}
    data: str | None = Field(None, description="JIGSAWS folder, or a ROS 2 bag (.mcap) or folder of bags (default: "
                              "the synthetic generator)")
    task: str = Field("Suturing", description="with --data: the task")
    trial: str | None = Field(None, description="with --data: the trial (default: the first)")
    seed: int = Field(1000, description="seed of the synthetic trial")
    duration_s: float | None = Field(None, gt=0, le=36_000, description="replay only the first S seconds")
    rate_hz: float | None = Field(None, gt=0, le=20_000, description="resample the trial to this rate (default: "
                                  "its own)")
    delay_ms: float = Field(7.0, ge=0, le=60_000, description="the network's mean one-way delay")
    jitter_ms: float = Field(5.0, ge=0, le=60_000, description="the delay's standard deviation")
    loss: float = Field(0.2, ge=0, le=1, description="the probability that a packet is lost")
    profile: Literal["paper", "two-way"] = Field("two-way", description="two-way: the condition on both links "
                                               "(commands and feedback), independent seeds; paper: a perfect forward "
                                               "link, the feedback alone impaired")
    forward_delay_ms: float | None = Field(None, ge=0, le=60_000, description="two-way: the forward link's delay "
                                           "(default: the condition's)")
    forward_jitter_ms: float | None = Field(None, ge=0, le=60_000, description="two-way: the forward link's jitter "
                                            "(default: the condition's)")
    forward_loss: float | None = Field(None, ge=0, le=1, description="two-way: the forward link's loss (default: "
                                       "the condition's)")
    filter: Literal["tikf", "paper", "zoh"] = Field("tikf", description="the estimator's position filter")
    estimator: list[str] = Field([], description="also run these estimators (tikf.estimators classes, module:Class "
                                 "or path/to/file.py:Class) live and offline; what each was fed is recorded in "
                                 "<out>/given and replayed offline")
    learned: str | None = Field(None, description="also run the learned predictor of this file (`tikf learn`) live "
                                "and offline, as a given estimator named learned")
    arm: Literal["left", "right", "both"] = Field("both", description="the instruments the console announces for "
                                                  "estimation (both: every one the model has)")
    model: str | None = Field(None, description="the estimator's model, a `tikf sysid` file (default: the "
                              "built-in one)")
    net_seed: int = Field(0, description="base seed of the network draws")
    watchdog_ms: float = Field(100.0, gt=0, description="the estimate is STALE once the newest sample is older")
    out: str = Field("tikf-out/demo", description="folder for the logs, configurations, certificates and report")
    session: str = Field("demo", pattern=r"^[A-Za-z0-9_-]{1,64}$", description="session name in tikf/<session>/…")
    agree_pp: float = Field(0.5, description="live and offline position fit % must agree within this many points")
    agree_rel: float = Field(0.05, gt=0, description="live and offline orientation and jaw RMSE must agree within "
                             "this share of the offline figure, or within --agree-deg")
    agree_deg: float = Field(0.05, ge=0, description="… or within this many degrees (an offline RMSE near zero — the "
                             "paper profile's 0.005° — moves by that much when a few commands reach the live robot a "
                             "tick late)")
    json_out: bool = Field(False, description="print the final report as one JSON document")
    http: str | None = Field(None, description="the monitor serves its dashboard on HOST:PORT, e.g. 127.0.0.1:8050")
    listen: str | None = Field(None, max_length=300, description="the router listens on HOST:PORT (or tcp/HOST:PORT, "
                               "tls/HOST:PORT), a fixed endpoint for outside Zenoh clients (default: a free port "
                               "on 127.0.0.1; it is in the log and the summary)")
    record: str | None = Field(None, description="the monitor records the session (the tikf messages and Foxglove's "
                               "poses, transforms and logs) into this new MCAP file")
    foxglove: str | None = Field(None, description="the monitor serves Foxglove's WebSocket protocol on HOST:PORT, "
                                 "e.g. 127.0.0.1:8765 (no authentication)")
    stay: bool = Field(False, description="after the report, keep every service up — the dashboard, /metrics and the "
                       "Foxglove server with them — until Ctrl-C (which then ends the demo normally)")
    startup_timeout_s: float = Field(30.0, description="how long the services may take to be ready")
    rt_priority: int = Field(0, ge=0, le=99, description="SCHED_FIFO priority for the real-time loops of the "
                             "console, shaper and estimator (0: normal scheduling; needs root or CAP_SYS_NICE)")


# live (the monitor's report) and offline (tikf.evaluate) names of the estimates compared, per component
LIVE_OFFLINE = {"position": "filter", "orientation": "tikf", "jaw": "tikf"}  # "filter": the estimator's --filter
COMPONENTS = ("position", "orientation", "jaw")


def transport_ms(report: dict) -> tuple[float, float]:
    """(backward, forward) transport latency the live run had beyond the shaper's delays: the median, over each
    link's packets, of their arrival at the monitor minus their publish time and injected delay (0 when unknown) —
    the hop after the shaper, which the robot and the estimator cross as the monitor does."""
    net = report.get("network", {})
    out = []
    for link in ("feedback", "command"):
        v = (net.get(link, {}).get("transport_ms") or {}).get("p50")
        out.append(max(0.0, float(v)) if v is not None else 0.0)
    return out[0], out[1]


def realized_of(path: Path, n: int) -> dict | None:
    """The loop as the live run realized it, from the monitor's ``in-force.json`` beside its report: ``in_force``
    (the command in force per robot tick, -1 unseen: held), ``arrival_ns`` (each feedback sample's arrival after
    the trial's start, -1 never), ``tick_ns`` (when the estimator ran each tick, -1 unseen: on time) and ``newest``
    (the newest sample it held at each tick, -1 unknown), ``n`` ticks each; None when absent or not plausible."""
    try:
        doc = json.loads(path.read_text())
        c, a, t, nw = (doc[k] for k in ("in_force", "feedback_arrival_ns", "estimate_tick_ns", "estimate_newest"))
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if not (all(isinstance(x, list) and len(x) <= n for x in (c, a, t, nw))
            and all(isinstance(v, int) and -1 <= v <= i for x in (c, nw) for i, v in enumerate(x))
            and all(isinstance(v, int) and v >= -1 for v in (*a, *t))):
        return None
    return {k: (v + [-1] * n)[:n] for k, v in (("in_force", c), ("arrival_ns", a), ("tick_ns", t), ("newest", nw))}


def offline(cfg: DemoConfig, trial, model, tick_phase: float, robot_phase: float,
            latency_ms: tuple[float, float] = (0.0, 0.0), realized: dict | None = None, given: bool = True) -> dict:
    """The offline evaluation of the same trial, condition, seeds, tick phases and instruments as the live
    children's: each link drawn from the same seed as the live shaper's, its packets delayed by the transport
    latency the live run measured too (``latency_ms``) — or, given ``realized`` (:func:`realized_of`), both links
    as the live run realized them (the robot's commands in force, the feedback's arrivals: the hops' and the host's
    latency tails included, which move a packet across a tick), which replays the live run offline:
    the leading instrument's position figures by estimate (``fit_percent``, ``rmse_mm``, …) and
    ``instruments.<side>.{position,orientation,jaw}.<estimate>`` (:meth:`tikf.evaluate.Evaluation.summary`);
    ``given``: the given estimators (``--estimator``, ``--learned``) beside the built-ins."""
    from tikf.evaluate import evaluate
    from tikf.network import Condition

    if any(v is not None for v in (cfg.forward_delay_ms, cfg.forward_jitter_ms, cfg.forward_loss)):
        return {"condition": "forward link set apart: no offline counterpart", "fit_percent": {}, "rmse_mm": {},
                "max_error_mm": {}, "instruments": {}}
    cond = Condition(delay_ms=cfg.delay_ms, jitter_ms=cfg.jitter_ms, loss=cfg.loss)
    from tikf.estimators import EstimatorError
    from tikf_services.patient_estimator.core import given_specs

    rz = realized or {}
    specs, errors = given_specs(cfg.estimator, cfg.learned) if given else [], {}
    while True:  # a given estimator that fails offline is left out of it, its error kept (live, it is counted)
        try:
            ev = evaluate(model, [trial], [cond], n_seeds=1, base_seed=cfg.net_seed, profile=cfg.profile,
                          tick_phase=tick_phase, robot_phase=robot_phase, arm=cfg.arm, latency_ms=latency_ms,
                          estimators=specs, in_force=rz.get("in_force"),
                          arrival_ns=rz.get("arrival_ns"), tick_ns=rz.get("tick_ns"), newest=rz.get("newest"))
            break
        except EstimatorError as e:
            bad = next((sp for sp in specs if str(e).startswith(f"estimator {sp.spec}: ")), None)
            if bad is None:
                raise
            errors[bad.name] = str(e)
            specs = [sp for sp in specs if sp is not bad]
    r = ev.runs[0]
    return {"fit_percent": r.fit, "rmse_mm": r.rmse_mm, "max_error_mm": r.max_mm, "coverage_2sigma": r.coverage,
            "condition": cond.name, "tick_phase": tick_phase, "robot_phase": robot_phase,
            "transport_latency_ms": {"backward": latency_ms[0], "forward": latency_ms[1]},
            "links": "realized (the live run's)" if realized else "drawn",
            "instruments": ev.summary()[0]["instruments"], "given_errors": errors}


def _figure(comp: str, doc: dict | None, estimate: str, live: bool):
    """The figure compared: position fit % (``fit_percent`` live, ``fit_pct``'s mean offline), else the RMSE in
    degrees; None when absent."""
    e = (doc or {}).get(comp, {}).get(estimate) or {}
    if comp == "position":
        f = e.get("fit_percent") if live else (e.get("fit_pct") or {}).get("mean")
    else:
        f = e.get("rmse_deg")
    return None if f is None else float(f)


def agreement(cfg: DemoConfig, report: dict, off: dict) -> dict:
    """Live against offline per instrument the offline evaluation scored: position fit within ``agree_pp`` points,
    orientation and jaw RMSE within ``agree_rel`` of offline (or ``agree_deg``); ``ok`` when every one holds (a
    figure the live report lacks fails). Without an offline counterpart, ``ok`` when the live report has the leading
    position fit. The leading instrument's position figures stay at the top (``live_fit_percent``, …)."""
    live_fit = report["accuracy"]["fit_percent"]
    off_fit = off["fit_percent"].get(cfg.filter)
    doc = {"live_fit_percent": live_fit, "offline_fit_percent": off_fit,
           "difference_pp": None if None in (live_fit, off_fit) else live_fit - off_fit, "limit_pp": cfg.agree_pp,
           "limit_relative": cfg.agree_rel, "limit_deg": cfg.agree_deg, "instruments": {}}
    oks = [live_fit is not None]
    for side, comps in off.get("instruments", {}).items():
        row = doc["instruments"][side] = {}
        for comp in COMPONENTS:
            if comp not in comps:
                continue
            name = cfg.filter if LIVE_OFFLINE[comp] == "filter" else LIVE_OFFLINE[comp]
            lv = _figure(comp, report.get("instruments", {}).get(side), "now", live=True)
            of = _figure(comp, comps, name, live=False)
            if comp == "position":
                d = None if None in (lv, of) else lv - of
                ok = d is not None and abs(d) <= cfg.agree_pp
                row[comp] = {"live_fit_percent": lv, "offline_fit_percent": of, "difference_pp": d, "ok": ok}
            else:
                d = None if None in (lv, of) or of == 0 else (lv - of) / of
                ok = None not in (lv, of) and abs(lv - of) <= max(cfg.agree_rel * of, cfg.agree_deg)
                row[comp] = {"live_rmse_deg": lv, "offline_rmse_deg": of, "relative_difference": d, "ok": ok}
            oks.append(ok)
    doc["ok"] = bool(all(oks))
    return doc


def startup_line(missing, logs: Path) -> str:
    """What the demo waits for: the services not ready yet, each noted with what its log (``logs/<name>.log``)
    says it is doing — the estimator compiling its kernels (about 13 s on a fresh install)."""
    def doing(name: str) -> str | None:
        try:
            return COMPILING if COMPILING in (logs / f"{name}.log").read_text(errors="replace") else None
        except OSError:
            return None

    return f"tikf demo: waiting for {waiting_for(missing, {m: doing(m) for m in missing})}"


def _given(**values) -> dict:
    """The values that are set (a child's defaults stand for the others)."""
    return {k: v for k, v in values.items() if v is not None}


class Demo:
    """One demo run: the trial, the router's endpoint, the children's configurations, the result."""

    def __init__(self, cfg: DemoConfig):
        from tikf.data.source import select_trial
        from tikf.model import load_full
        from tikf.recording import check_new

        self.cfg = cfg
        self.endpoint, self.connect = router_endpoints(cfg.listen, cfg.secure)  # the router's; its dialled one
        self.out = output_folder(cfg.out)
        self.record = str(Path(cfg.record).resolve()) if cfg.record else None
        if self.record:
            try:
                check_new(self.record)  # said now, not by the monitor once the pipeline is up
            except TikfError as e:
                raise TikfError(f"--record {e}") from None
        self.trial = select_trial(cfg.data, cfg.task, cfg.trial, cfg.seed, cfg.duration_s, cfg.rate_hz)
        self.model = load_full(cfg.model)
        if cfg.arm != "both":
            self.model.instrument(cfg.arm)  # a ModelError naming what the model has, before anything starts
        self.certs = str(self.out / "certs") if cfg.secure else None
        # each service's Zenoh file (mutual TLS, the router's with the ACL), by service; none when insecure
        self.zconf: dict[str, str] = (local_configs(self.out / "certs", self.endpoint, self.connect) if cfg.secure
                                      else {})
        self.warning = None if cfg.secure else insecure_warning("demo", self.endpoint)
        self.report_path = self.out / "report.json"
        self.report_path.unlink(missing_ok=True)
        (self.out / "in-force.json").unlink(missing_ok=True)
        if cfg.foxglove:
            from tikf_services.monitor.dashboard import parse_http

            self.foxglove = "ws://{}:{}".format(*parse_http(cfg.foxglove, "--foxglove", 8765))
        else:
            self.foxglove = None

    def say(self, msg: str) -> None:
        if not self.cfg.json_out:
            print(msg, file=sys.stderr, flush=True)

    def child_config(self, service: str, config_cls, /, realtime: bool = True, **values):
        """A service's configuration: the session, the router (listen for the router itself, else connect), its
        Zenoh file when secure, the real-time priority, and ``values``."""
        cfg = self.cfg
        where = {"listen": [self.endpoint]} if service == "router" else {"connect": [self.connect]}
        return build(config_cls, f"{service} configuration", session=cfg.session, **where, **values,
                     **_given(rt_priority=(cfg.rt_priority or None) if realtime else None,
                              zenoh_config=self.zconf.get(service)))

    def configs(self) -> dict:
        """Each child's (service, configuration), in start order; the console comes last."""
        from tikf_services.monitor import MonitorConfig
        from tikf_services.network_shaper import ShaperConfig
        from tikf_services.patient_estimator import EstimatorConfig
        from tikf_services.patient_robot import RobotConfig
        from tikf_services.router import RouterConfig
        from tikf_services.surgeon_console import ConsoleConfig

        cfg, c = self.cfg, self.child_config
        trial = _given(data=cfg.data, task=cfg.task if cfg.data else None, trial=cfg.trial, duration_s=cfg.duration_s,
                       rate_hz=cfg.rate_hz)
        return {
            "router": c("router", RouterConfig),
            "network-shaper": c("network-shaper", ShaperConfig, profile=cfg.profile, delay_ms=cfg.delay_ms,
                                jitter_ms=cfg.jitter_ms, loss=cfg.loss, seed=cfg.net_seed, **_given(
                                    forward_delay_ms=cfg.forward_delay_ms, forward_jitter_ms=cfg.forward_jitter_ms,
                                    forward_loss=cfg.forward_loss)),
            "patient-robot": c("patient-robot", RobotConfig, seed=cfg.seed, **trial),
            "patient-estimator": c("patient-estimator", EstimatorConfig, filter=cfg.filter,
                                   watchdog_ms=cfg.watchdog_ms, **_given(model=cfg.model),
                                   **({"estimator": list(cfg.estimator), "record_given": str(self.out / "given"),
                                       **_given(learned=cfg.learned)} if cfg.estimator or cfg.learned else {})),
            # the report waits for the trial's last packets: twice the longest delay either link may give them
            "monitor": c("monitor", MonitorConfig, realtime=False, report_dir=str(self.out),
                         exit_after_trials=0 if cfg.stay else 1,
                         display=not cfg.json_out, grace_s=1.0 + 2 * (cfg.delay_ms + 4 * cfg.jitter_ms) / 1000,
                         **_given(http=cfg.http, record=self.record, foxglove=cfg.foxglove)),
            "surgeon-console": c("surgeon-console", ConsoleConfig, seed=cfg.seed, arm=cfg.arm, **trial),
        }

    def run_pipeline(self, kids: Children) -> None:
        """Start the router and the services, then the console once they are up; wait for the monitor's report."""
        cfg, trial = self.cfg, self.trial
        security = "mutual TLS, default-deny ACL" if cfg.secure else "INSECURE: plain TCP"
        self.say(f"tikf demo: router on {self.endpoint} ({security}); trial {trial.name} ({len(trial)} samples at "
                 f"{trial.rate_hz:g} Hz, {trial.source}); network delay {cfg.delay_ms:g} ms, jitter "
                 f"{cfg.jitter_ms:g} ms, loss {cfg.loss:g}, profile {cfg.profile}, seed {cfg.net_seed}; filter "
                 f"{cfg.filter}, instruments {cfg.arm}; logs in {self.out}/")
        if self.foxglove:
            self.say(f"tikf demo: Foxglove WebSocket on {self.foxglove} (no authentication): in Foxglove, Open "
                     f"connection → Foxglove WebSocket → {self.foxglove}; layout deploy/foxglove-layout.json")
        configs = self.configs()
        self.phases = (configs["patient-estimator"].tick_phase, configs["patient-robot"].robot_phase)
        console = configs.pop("surgeon-console")
        t0 = time.monotonic()
        for label, config in configs.items():
            kids.start(label, label, config, show=label == "monitor" and not cfg.json_out)
        status = StatusLine(sys.stderr)  # one line, rewritten in place on a terminal, else printed on each change
        try:
            wait_alive(self.connect, cfg.session, SERVICE_ORDER, cfg.startup_timeout_s, kids.check,
                       self.zconf.get("monitor"), progress=None if cfg.json_out else
                       lambda missing: status.show(startup_line(missing, self.out)))
        except BaseException:
            status.end()
            raise
        status.end(None if cfg.json_out else f"tikf demo: every service ready after {time.monotonic() - t0:.1f} s; "
                   "starting the trial")
        kids.start("surgeon-console", "surgeon-console", console)
        limit = len(trial) / trial.rate_hz + cfg.startup_timeout_s + 10
        code = self.wait_report(kids, limit) if cfg.stay else kids.wait("monitor", limit)
        if code is None:
            raise TikfError(f"no report from the monitor within {limit:.0f} s (see {self.out}/monitor.log)")
        if code != 0 or not self.report_path.is_file():
            raise TikfError(f"the monitor ended with {code} and no report (see {self.out}/monitor.log)")

    def wait_report(self, kids: Children, limit_s: float) -> int | None:
        """With ``--stay``: until the monitor has written its report (0), it ended (its code) or ``limit_s`` (None)."""
        deadline = time.monotonic() + limit_s
        while time.monotonic() < deadline:
            if self.report_path.is_file():
                return 0
            code = kids.procs["monitor"].poll()
            if code is not None:
                return code
            kids.check()
            time.sleep(0.2)
        return None

    def recording(self) -> str | None:
        """The recording's file: ``--record``'s path, or ``<path>.partial`` while (or if) it is not complete."""
        from tikf.recording import partial_path

        if self.record and not Path(self.record).exists() and partial_path(self.record).exists():
            return str(partial_path(self.record))
        return self.record

    def result(self, codes: dict, left: list[str], wall_s: float) -> dict:
        """The demo's document: the live report beside the offline evaluation, and how the children ended."""
        cfg, trial = self.cfg, self.trial
        report = json.loads(self.report_path.read_text())
        lat = transport_ms(report)
        rz = realized_of(self.report_path.parent / "in-force.json", len(trial))
        # the given estimators offline once: on the replay when there is one (the draws' figures are informative)
        drawn = offline(cfg, trial, self.model, *self.phases, latency_ms=lat, given=not rz)
        off = offline(cfg, trial, self.model, *self.phases, latency_ms=lat, realized=rz) if rz else drawn
        given = given_results(cfg, self.model, report, off, self.out / "given")
        return {"tikf_demo": 1, "endpoint": self.endpoint, "session": cfg.session, "secure": cfg.secure,
                "certs": self.certs, "warnings": [self.warning] if self.warning else [], "trial": trial.name,
                "samples": len(trial), "rate_hz": trial.rate_hz, "condition": off["condition"],
                "profile": cfg.profile, "filter": cfg.filter, "arm": cfg.arm, "net_seed": cfg.net_seed,
                "trial_seed": cfg.seed, "live": report, "offline": off, "agreement": agreement(cfg, report, off),
                "given": given, "offline_drawn": drawn, "agreement_drawn": agreement(cfg, report, drawn),
                "recording": self.recording(), "foxglove": self.foxglove,
                "children_exit_codes": codes, "children_left": left, "wall_s": round(wall_s, 2),
                "report_files": [str(self.report_path), str(self.out / "report.md")]}


def given_results(cfg: DemoConfig, model, report: dict, off: dict, where: Path) -> dict:
    """Per given estimator: its live figures (the monitor's) beside its offline ones on the demo's draws (its RMSE of
    each instrument's position now), its counts and compute; and live = offline per tick: the offline per-tick path
    (:func:`tikf.estimators.drive`) fed exactly the arrivals the live one recorded, against what it published
    (``replay_max_abs``, m; None when nothing was recorded)."""
    from tikf_services.patient_estimator.core import given_specs
    from tikf_services.patient_estimator.given import replay_record

    out = {}
    for spec in given_specs(cfg.estimator, cfg.learned):
        live = (report.get("given") or {}).get(spec.name) or {}
        doc = {"spec": spec.spec, "live": live, "offline": {}, "replay_max_abs": None, "replayed_ticks": 0,
               "offline_error": (off.get("given_errors") or {}).get(spec.name)}
        for side, ins in (off.get("instruments") or {}).items():
            o = ins.get("position", {}).get(spec.name)
            if o is not None:
                doc["offline"][side] = {"rmse_mm": o["rmse_mm"], "fit_percent": o["fit_pct"]["mean"],
                                        "coverage_2sigma": o.get("coverage_2sigma")}
        for path in sorted(where.glob(f"*-{spec.name}.jsonl")) if where.is_dir() and not doc["offline_error"] else []:
            head, *ticks = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
            import numpy as np

            series = replay_record(head, ticks, spec, model)
            worst = 0.0
            for t in ticks:
                for side, est in t["out"].items():
                    worst = max(worst, float(np.max(np.abs(np.asarray(est["pos"]) - series[side]["now"][t["k"]]))))
            doc["replay_max_abs"] = max(doc["replay_max_abs"] or 0.0, worst)
            doc["replayed_ticks"] += len(ticks)
        out[spec.name] = doc
    return out


def given_lines(given: dict) -> list[str]:
    lines = []
    for name, g in given.items():
        lv = g["live"]
        per = []
        for side, ins in (lv.get("instruments") or {}).items():
            now = (ins.get("position") or {}).get("now") or {}
            of = g["offline"].get(side, {})
            per.append(f"{side} position live now RMSE {_f(now.get('rmse_mm'), 3)} mm, ±2σ "
                       f"{_f(None if now.get('coverage_2sigma') is None else 100 * now['coverage_2sigma'], 1)} % | "
                       f"offline {_f(of.get('rmse_mm'), 3)} mm")
        c = lv.get("compute_us") or {}
        rep = "–" if g["replay_max_abs"] is None else f"{g['replay_max_abs']:.1e}"
        lines.append(f"  given {name} ({g['spec']}): " + "; ".join(per))
        if g.get("offline_error"):
            lines.append(f"    offline: {g['offline_error']}")
        lines.append(f"    ticks {lv.get('ticks', 0)}, failed {lv.get('failed', 0)}, no estimate "
                     f"{lv.get('no_estimate', 0)}, over budget {lv.get('over_budget', 0)}"
                     f"{' -> ALARM' if lv.get('alarm') else ''}; compute p50 / p99 {_f(c.get('p50'), 1)} / "
                     f"{_f(c.get('p99'), 1)} µs; the offline per-tick path on the arrivals it saw: "
                     f"{g['replayed_ticks']} ticks, max |Δ| {rep} m")
    return lines


def _f(x, d: int = 2) -> str:
    return "–" if x is None else f"{x:.{d}f}"


def instrument_lines(side: str, live: dict, off: dict, filt: str) -> list[str]:
    """One instrument's figures, a line per component: live now (with its ±2σ coverage) beside offline now, then
    live commanded, zoh and dr — position fit % and RMSE (mm), orientation (geodesic) and jaw RMSE (degrees)."""
    lines = [f"  {side} instrument:"]
    for comp in COMPONENTS:
        lv, of = live.get(comp) or {}, off.get(comp) or {}
        if not lv and not of:
            continue
        now, cov = lv.get("now") or {}, (lv.get("now") or {}).get("coverage_2sigma")
        o = of.get(filt if comp == "position" else "tikf") or {}
        if comp == "position":
            head = (f"live now fit {_f(now.get('fit_percent'), 3)} %  RMSE {_f(now.get('rmse_mm'), 3)} mm  max "
                    f"{_f(now.get('max_mm'), 3)} mm")
            offl = f"offline now fit {_f((o.get('fit_pct') or {}).get('mean'), 3)} %  RMSE {_f(o.get('rmse_mm'), 3)} mm"
            rest = ", ".join(f"{b} {_f((lv.get(b) or {}).get('fit_percent'), 3)} %" for b in ("commanded", "zoh", "dr"))
        else:
            head = f"live now RMSE {_f(now.get('rmse_deg'), 3)}°  max {_f(now.get('max_deg'), 2)}°"
            offl = f"offline now RMSE {_f(o.get('rmse_deg'), 3)}°"
            rest = ", ".join(f"{b} {_f((lv.get(b) or {}).get('rmse_deg'), 3)}°" for b in ("commanded", "zoh", "dr"))
        lines.append(f"    {comp + ':':<12} {head}  ±2σ holds {_f(None if cov is None else 100 * cov, 1)} % | {offl} "
                     f"| live {rest}")
    return lines


def agreement_line(ag: dict, what: str = "agreement", verdict: tuple[str, str] = ("OK", "FAIL")) -> str:
    """Every comparison of :func:`agreement` and the verdict."""
    parts = []
    for side, comps in ag["instruments"].items():
        one = []
        for comp, a in comps.items():
            if comp == "position":
                d = a["difference_pp"]
                one.append(f"position {'–' if d is None else f'{d:+.3f}'} pp")
            else:
                d = a["relative_difference"]
                one.append(f"{comp} {'–' if d is None else f'{100 * d:+.1f}'} %")
        parts.append(f"{side} " + ", ".join(one))
    return (f"  {what} (position fit within ±{ag['limit_pp']:g} pp, orientation and jaw RMSE within "
            f"±{100 * ag['limit_relative']:g} % or ±{ag['limit_deg']:g}°): "
            f"{'; '.join(parts) or 'no offline counterpart'} -> {verdict[0] if ag['ok'] else verdict[1]}")


def print_summary(doc: dict, out: Path) -> None:
    """The demo's result as a few lines of text: per instrument its position, orientation and jaw, live beside
    offline; the agreement; the network, latency and accounting."""
    report, off, filt = doc["live"], doc["offline"], doc["filter"]
    acct = report["accounting"]
    fb, lat = report["network"]["feedback"], report["latency"]["e2e_ms"]
    f = _f
    print(f"\ntikf demo — {doc['trial']}, {doc['samples']} samples, {off['condition']}, profile {doc['profile']}, "
          f"seed {doc['net_seed']}, filter {filt}; the estimator at the surgeon side")
    print(summary_line(doc["secure"], doc["certs"]))
    print(f"  router: {doc['endpoint']} (session {doc['session']}; README \"The wire\" for outside clients)")
    live_ins, off_ins = report.get("instruments") or {}, off.get("instruments") or {}
    for side in [s for s in ("right", "left") if s in live_ins or s in off_ins]:
        for line in instrument_lines(side, live_ins.get(side) or {}, off_ins.get(side) or {}, filt):
            print(line)
    print(agreement_line(doc["agreement"], "agreement with the run replayed offline"))
    if doc["offline"] is not doc["offline_drawn"] and doc.get("agreement_drawn"):
        print(agreement_line(doc["agreement_drawn"], "beside the offline draws instead (informative: the hosts' "
                                                      "latency tails move packets across ticks)",
                             ("within those limits", "outside those limits")))
    for line in given_lines(doc.get("given") or {}):
        print(line)
    print(f"  network: feedback loss {f(fb.get('loss'), 3)}, delay p50 {f(fb['delay_ms'].get('p50'))} ms, jitter "
          f"{f(fb.get('jitter_ms'))} ms; commands: robot {f(report['loop']['ticks_behind']['mean'])} ticks behind on "
          f"average; sample publish → estimate received p50 {f(lat.get('p50'))} ms, p99 {f(lat.get('p99'))} ms")
    fw = acct["forward"]
    print(f"  accounting: PSM published {acct['published']} = delivered {acct['delivered']} + dropped "
          f"{acct['dropped_by_shaper']} + rejected {acct['rejected']} + unaccounted {acct['unaccounted']}; commands "
          f"published {fw['published']} = delivered {fw['delivered']} + dropped {fw['dropped_by_shaper']} + rejected "
          f"{fw['rejected']} + unaccounted {fw['unaccounted']}")
    print(f"  report: {doc['report_files'][0]}, {doc['report_files'][1]}; {out / 'demo.json'}")
    if doc.get("recording"):
        print(f"  recording: {doc['recording']} (open it in Foxglove with deploy/foxglove-layout.json; `tikf report` "
              "recomputes the report from it)")


def stay(demo: Demo, wall_s: float) -> None:
    """``--stay``: the summary now, then every service stays up until Ctrl-C (the normal end of such a demo)."""
    if not demo.cfg.json_out:
        print_summary(demo.result({}, [], wall_s), demo.out)
        sys.stdout.flush()
    where = ", ".join(x for x in (demo.cfg.http and f"dashboard and /metrics on http://{demo.cfg.http}/",
                                  demo.foxglove and f"Foxglove on {demo.foxglove}") if x)
    demo.say(f"tikf demo: the trial is over; every service stays up{f' ({where})' if where else ''} until Ctrl-C")
    try:
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass


def run(cfg: DemoConfig) -> int:
    """Run the demo; 0 when live and offline agree and no child is left running."""
    from tikf_services.patient_estimator.core import given_specs

    given_specs(cfg.estimator, cfg.learned)  # a class that cannot be used: one line naming it, before anything starts
    demo = Demo(cfg)
    kids = Children(demo.out)
    t_start = time.monotonic()
    try:
        demo.run_pipeline(kids)
        if cfg.stay:
            stay(demo, time.monotonic() - t_start)
    finally:
        codes = kids.stop_all()
    doc = demo.result(codes, kids.left(), time.monotonic() - t_start)
    write_text_atomic(demo.out / "demo.json", json.dumps(doc, indent=1) + "\n")
    if cfg.json_out:
        print(json.dumps(doc, indent=1))
    elif not cfg.stay:  # (with --stay the summary came before the wait)
        print_summary(doc, demo.out)
    return 0 if doc["agreement"]["ok"] and not doc["children_left"] else 1


def main(argv=None) -> int:
    from tikf_services.cli import tool_main

    return tool_main("demo", DemoConfig, run, argv, __doc__, interrupted="interrupted; every child stopped")
