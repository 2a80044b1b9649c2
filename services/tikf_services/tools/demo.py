"""tikf demo: the whole pipeline on this machine — a Zenoh router and the four services as separate OS
processes on loopback (a free port) — replaying one trial under one network condition. Prints the
monitor's final report beside the offline evaluation of the same trial, condition and seed; the two must
agree within ``agree_pp`` percentage points. Ctrl-C stops every child."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from tikf.errors import TikfError
from tikf_services.launch import Children, free_port, wait_alive

SERVICE_ORDER = ("network-shaper", "patient-estimator", "monitor")


class DemoConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    data: str | None = Field(None, description="JIGSAWS folder (default: the synthetic generator)")
    task: str = "Suturing"
    trial: str | None = None
    seed: int = Field(1000, description="seed of the synthetic trial")
    duration_s: float | None = Field(None, gt=0, le=36_000, description="replay only the first S seconds")
    rate_hz: float | None = Field(None, gt=0, le=20_000)
    delay_ms: float = Field(7.0, ge=0, le=60_000)
    jitter_ms: float = Field(5.0, ge=0, le=60_000)
    loss: float = Field(0.2, ge=0, le=1)
    profile: str = Field("paper", pattern=r"^(paper|teleop)$")
    filter: str = Field("tikf", pattern=r"^(tikf|paper|zoh)$")
    model: str | None = None
    net_seed: int = Field(0, description="base seed of the network draws")
    watchdog_ms: float = Field(100.0, gt=0)
    out: str = "tikf-out/demo"
    session: str = Field("demo", pattern=r"^[A-Za-z0-9_-]{1,64}$")
    agree_pp: float = 0.5
    json_out: bool = False
    secure: bool = Field(False, description="mutual TLS and the default-deny ACL: a CA and one certificate per "
                         "service are made in <out>/certs")
    http: str | None = Field(None, description="the monitor serves its dashboard on HOST:PORT, e.g. 127.0.0.1:8050")
    startup_timeout_s: float = 30.0
    rt_priority: int = Field(0, ge=0, le=99, description="SCHED_FIFO priority for the real-time loops of the "
                             "console, shaper and estimator (0: normal scheduling; needs root or CAP_SYS_NICE)")


def offline(cfg: DemoConfig, trial, model) -> dict:
    """The offline evaluation of the same trial, condition and seed."""
    from tikf.evaluate import evaluate
    from tikf.network import Condition

    cond = Condition(delay_ms=cfg.delay_ms, jitter_ms=cfg.jitter_ms, loss=cfg.loss)
    ev = evaluate(model, [trial], [cond], n_seeds=1, base_seed=cfg.net_seed, profile=cfg.profile)
    r = ev.runs[0]
    return {"fit_percent": r.fit, "rmse_mm": r.rmse_mm, "max_error_mm": r.max_mm, "condition": cond.name}


def run(cfg: DemoConfig) -> int:
    from tikf.data.source import select_trial
    from tikf.model import load_model

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    trial = select_trial(cfg.data, cfg.task, cfg.trial, cfg.seed, cfg.duration_s, cfg.rate_hz)
    model = load_model(cfg.model)
    port = free_port()
    endpoint = f"{'tls' if cfg.secure else 'tcp'}/127.0.0.1:{port}"
    zconf: dict[str, str] = {}
    if cfg.secure:
        from tikf_services.security import make_certs, write_configs

        certs = out / "certs"
        make_certs(certs, sans=("IP:127.0.0.1", "DNS:localhost"))
        zconf = {k: str(v) for k, v in write_configs(certs, endpoint, endpoint, certs).items()}
    common = ["--session", cfg.session, "--connect", endpoint]
    rt = ["--rt-priority", str(cfg.rt_priority)] if cfg.rt_priority else []
    zc = lambda name: ["--zenoh-config", zconf[name]] if name in zconf else []  # noqa: E731
    report_path = out / "report.json"
    report_path.unlink(missing_ok=True)
    children = Children(out)
    say = (lambda *a: None) if cfg.json_out else (lambda *a: print(*a, file=sys.stderr, flush=True))
    t_start = time.monotonic()
    try:
        say(f"tikf demo: router on {endpoint}; trial {trial.name} ({len(trial)} samples at {trial.rate_hz:g} Hz, "
            f"{trial.source}); network delay {cfg.delay_ms:g} ms, jitter {cfg.jitter_ms:g} ms, loss {cfg.loss:g}, "
            f"profile {cfg.profile}, seed {cfg.net_seed}; filter {cfg.filter}; logs in {out}/")
        children.start("router", ["--session", cfg.session, "--listen", endpoint, *rt, *zc("router")])
        shaper = ["--profile", cfg.profile, "--delay-ms", str(cfg.delay_ms), "--jitter-ms", str(cfg.jitter_ms),
                  "--loss", str(cfg.loss), "--seed", str(cfg.net_seed)]
        est = ["--filter", cfg.filter, "--watchdog-ms", str(cfg.watchdog_ms)]
        est += ["--model", cfg.model] if cfg.model else []
        mon = ["--report-dir", str(out), "--exit-after-trials", "1"]
        mon += ["--no-display"] if cfg.json_out else ["--display"]
        mon += ["--http", cfg.http] if cfg.http else []
        children.start("network-shaper", common + shaper + rt + zc("network-shaper"))
        children.start("patient-estimator", common + est + rt + zc("patient-estimator"))
        children.start("monitor", common + mon + zc("monitor"), show=not cfg.json_out)
        wait_alive(endpoint, cfg.session, SERVICE_ORDER, cfg.startup_timeout_s, children.check, zconf.get("monitor"))
        console = ["--seed", str(cfg.seed)]
        for flag, v in (("--data", cfg.data), ("--task", cfg.task if cfg.data else None), ("--trial", cfg.trial),
                        ("--duration-s", cfg.duration_s), ("--rate-hz", cfg.rate_hz)):
            if v is not None:
                console += [flag, str(v)]
        children.start("surgeon-console", common + console + rt + zc("surgeon-console"))
        limit = len(trial) / trial.rate_hz + cfg.startup_timeout_s + 10
        deadline = time.monotonic() + limit
        mon_p = children.procs["monitor"]
        while mon_p.poll() is None:
            children.check()
            if time.monotonic() > deadline:
                raise TikfError(f"no report from the monitor within {limit:.0f} s (see {out}/monitor.log)")
            time.sleep(0.2)
        if mon_p.returncode != 0 or not report_path.is_file():
            raise TikfError(f"the monitor ended with {mon_p.returncode} and no report (see {out}/monitor.log)")
    finally:
        codes = children.stop_all()
    report = json.loads(report_path.read_text())
    off = offline(cfg, trial, model)
    live_fit = report["accuracy"]["fit_percent"]
    off_fit = off["fit_percent"][cfg.filter]
    agree = live_fit is not None and abs(live_fit - off_fit) <= cfg.agree_pp
    left = [n for n, p in children.procs.items() if p.poll() is None]
    doc = {"tikf_demo": 1, "endpoint": endpoint, "secure": cfg.secure, "trial": trial.name, "samples": len(trial),
           "rate_hz": trial.rate_hz,
           "condition": off["condition"], "profile": cfg.profile, "filter": cfg.filter, "net_seed": cfg.net_seed,
           "trial_seed": cfg.seed, "live": report, "offline": off,
           "agreement": {"live_fit_percent": live_fit, "offline_fit_percent": off_fit,
                         "difference_pp": None if live_fit is None else live_fit - off_fit,
                         "limit_pp": cfg.agree_pp, "ok": bool(agree)},
           "children_exit_codes": codes, "children_left": left,
           "wall_s": round(time.monotonic() - t_start, 2), "report_files": [str(report_path),
                                                                             str(out / "report.md")]}
    (out / "demo.json").write_text(json.dumps(doc, indent=1) + "\n")
    if cfg.json_out:
        print(json.dumps(doc, indent=1))
    else:
        acc, acct = report["accuracy"], report["accounting"]
        fb = report["network"]["feedback"]
        lat = report["latency"]["e2e_ms"]
        print(f"\ntikf demo — {trial.name}, {len(trial)} samples, {off['condition']}, profile {cfg.profile}, "
              f"seed {cfg.net_seed}, filter {cfg.filter}")
        print(f"  live:    fit {live_fit:.3f} %   RMSE {acc['rmse_mm']:.3f} mm   max {acc['max_error_mm']:.3f} mm")
        print(f"  offline: fit {off_fit:.3f} %   RMSE {off['rmse_mm'][cfg.filter]:.3f} mm   max "
              f"{off['max_error_mm'][cfg.filter]:.3f} mm   (paper {off['fit_percent']['paper']:.3f} %, zoh "
              f"{off['fit_percent']['zoh']:.3f} %)")
        print(f"  agreement: {doc['agreement']['difference_pp']:+.3f} pp (limit ±{cfg.agree_pp}) -> "
              f"{'OK' if agree else 'FAIL'}")
        f = lambda x, d=2: "–" if x is None else f"{x:.{d}f}"  # noqa: E731
        print(f"  network: observed loss {f(fb.get('loss'), 3)}, delay p50 {f(fb['delay_ms'].get('p50'))} ms, "
              f"jitter {f(fb.get('jitter_ms'))} ms; sample publish → estimate received p50 {f(lat.get('p50'))} ms, "
              f"p99 {f(lat.get('p99'))} ms (includes the tick phase)")
        print(f"  accounting (PSM stream): published {acct['published']} = delivered {acct['delivered']} + dropped "
              f"{acct['dropped_by_shaper']} + rejected {acct['rejected']} + unaccounted {acct['unaccounted']}")
        print(f"  report: {report_path}, {out / 'report.md'}; {out / 'demo.json'}")
    return 0 if agree and not left else 1


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="tikf demo", description=__doc__)
    for name, f in DemoConfig.model_fields.items():
        if name in ("json_out", "secure"):
            continue
        flags = ["--" + name.replace("_", "-")] + (["--duration"] if name == "duration_s" else [])
        p.add_argument(*flags, dest=name, default=None, help=f.description or None)
    p.add_argument("--json", dest="json_out", action="store_true", help="print the final report as one JSON document")
    p.add_argument("--secure", action="store_true", default=None, help=DemoConfig.model_fields["secure"].description)
    args = p.parse_args(argv)
    from tikf_services.config import resolve

    # Ctrl-C stops every child even when started where SIGINT is ignored (a shell's background job inherits that)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        cfg = resolve(DemoConfig, args, env={})
        return run(cfg)
    except TikfError as e:
        print(f"tikf demo: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("tikf demo: interrupted; every child stopped", file=sys.stderr)
        return 130
