"""tikf soak: loops trials through the real pipeline for a bounded time and reports resident memory over
time, latency percentiles, message accounting (zero unexplained loss) and accuracy per trial.

One router; per session a network-shaper, a patient-robot, a patient-estimator, a monitor and a looping
surgeon-console, all separate processes on loopback. Mutual TLS and the default-deny ACL unless ``--insecure``: one
CA and one certificate per role for the whole run, in ``<out>/certs``."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
from pydantic import Field

from tikf.fileio import write_text_atomic
from tikf_services.config import build
from tikf_services.launch import Children, free_port, wait_alive
from tikf_services.tools.common import SecureTool, insecure_warning, local_configs, output_folder, summary_line

SERVICES = ("network-shaper", "patient-robot", "patient-estimator", "monitor")


class SoakConfig(SecureTool):
    """How long, how many sessions, which condition, and where the report goes."""

    READS_ENVIRONMENT: ClassVar[bool] = False
    FLAGS: ClassVar[dict[str, tuple[str, ...]]] = {"duration_s": ("--duration",), "json_out": ("--json",)}
    duration_s: float = Field(120.0, ge=10, le=7 * 86400, description="seconds of soak (10 s to a week)")
    sessions: int = Field(1, ge=1, le=64, description="surgeon/patient pairs sharing the router")
    trial_s: float = Field(30.0, gt=0, description="length of each looped trial")
    sample_s: float = Field(5.0, gt=0, description="how often resident memory is read")
    delay_ms: float = Field(7.0, ge=0, le=60_000, description="the network-shapers' mean delay")
    jitter_ms: float = Field(5.0, ge=0, le=60_000, description="the network-shapers' jitter")
    loss: float = Field(0.2, ge=0, le=1, description="the network-shapers' loss probability")
    profile: Literal["paper", "two-way"] = Field("two-way", description="two-way: the condition on both links "
                                               "(commands and feedback), independent seeds; paper: a perfect forward "
                                               "link, the feedback alone impaired")
    out: str = Field("tikf-out/soak", description="folder for the logs, certificates and soak.json")
    json_out: bool = Field(False, description="print the result as one JSON document (without the memory trace)")


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def growth_mb_per_hour(memory: list[dict]) -> dict[str, float]:
    """Each process's resident-memory slope over the second half of the samples, MB per hour."""
    growth = {}
    if len(memory) >= 4:
        half = len(memory) // 2
        for n in memory[0]["rss_mb"]:
            xs = [m["t_s"] for m in memory[half:] if m["rss_mb"].get(n) is not None]
            ys = [m["rss_mb"][n] for m in memory[half:] if m["rss_mb"].get(n) is not None]
            if len(xs) >= 2:
                growth[n] = float(np.polyfit(xs, ys, 1)[0] * 3600)
    return growth


def trial_rows(out: Path, session: str) -> list[dict]:
    """One row per trial the session's monitor reported in full (a trial cut off by the end is left out)."""
    rows = []
    for f in sorted((out / session).glob("report-*.json")):
        r = json.loads(f.read_text())
        if not (r.get("trial") or {}).get("ended"):
            continue
        rows.append({"session": session, "run": r["trial"]["run"], "fit_percent": r["accuracy"]["fit_percent"],
                     "rmse_mm": r["accuracy"]["rmse_mm"], "max_error_mm": r["accuracy"]["max_error_mm"],
                     "latency_p50_ms": r["latency"]["e2e_ms"]["p50"], "latency_p99_ms": r["latency"]["e2e_ms"]["p99"],
                     "late_1ms": r["timing"]["late_1ms"], "accounting": r["accounting"]})
    return rows


class Soak:
    """One soak run: its router, sessions, children and memory samples."""

    def __init__(self, cfg: SoakConfig):
        self.cfg = cfg
        self.out = output_folder(cfg.out)
        self.endpoint = f"{'tls' if cfg.secure else 'tcp'}/127.0.0.1:{free_port()}"
        self.certs = str(self.out / "certs") if cfg.secure else None
        # each role's Zenoh file (mutual TLS, the router's with the ACL): every session's children share them
        self.zconf: dict[str, str] = local_configs(self.out / "certs", self.endpoint) if cfg.secure else {}
        self.warning = None if cfg.secure else insecure_warning("soak", self.endpoint)
        self.names = [f"soak{i}" for i in range(cfg.sessions)]
        self.memory: list[dict] = []
        self.t0 = time.monotonic()

    def child(self, config_cls, service: str, /, **values):
        """A child's configuration: ``values`` and, when secure, its role's Zenoh file."""
        zc = {"zenoh_config": self.zconf[service]} if service in self.zconf else {}
        return build(config_cls, f"{service} configuration", **values, **zc)

    def start(self, kids: Children) -> None:
        """The router, each session's services, and once they are up each session's looping console."""
        from tikf_services.monitor import MonitorConfig
        from tikf_services.network_shaper import ShaperConfig
        from tikf_services.patient_estimator import EstimatorConfig
        from tikf_services.patient_robot import RobotConfig
        from tikf_services.router import RouterConfig
        from tikf_services.surgeon_console import ConsoleConfig

        cfg, ep, c = self.cfg, self.endpoint, self.child
        kids.start("router", "router", c(RouterConfig, "router", listen=[ep]))
        for s in self.names:
            common = {"session": s, "connect": [ep]}
            kids.start(f"{s}-network-shaper", "network-shaper", c(
                ShaperConfig, "network-shaper", **common, profile=cfg.profile, delay_ms=cfg.delay_ms,
                jitter_ms=cfg.jitter_ms, loss=cfg.loss))
            kids.start(f"{s}-patient-robot", "patient-robot", c(
                RobotConfig, "patient-robot", **common, duration_s=cfg.trial_s))
            kids.start(f"{s}-patient-estimator", "patient-estimator", c(
                EstimatorConfig, "patient-estimator", **common))
            kids.start(f"{s}-monitor", "monitor", c(
                MonitorConfig, "monitor", **common, display=False, report_dir=str(self.out / s), grace_s=2.5))
        for s in self.names:
            wait_alive(ep, s, SERVICES, 60, kids.check, self.zconf.get("monitor"))
        for s in self.names:
            kids.start(f"{s}-surgeon-console", "surgeon-console", c(
                ConsoleConfig, "surgeon-console", session=s, connect=[ep], loop=True, duration_s=cfg.trial_s,
                lead_s=1, gap_s=4))

    def watch(self, kids: Children) -> None:
        """Until the soak's time is up: check the children, read their memory every ``sample_s``; then let the
        running trials finish so that each report is complete."""
        cfg = self.cfg
        next_sample = time.monotonic()
        while time.monotonic() - self.t0 < cfg.duration_s:
            kids.check()
            if time.monotonic() >= next_sample:
                self.memory.append({"t_s": round(time.monotonic() - self.t0, 1),
                                    "rss_mb": {n: rss_mb(p.pid) for n, p in kids.procs.items()}})
                next_sample += cfg.sample_s
                if not cfg.json_out:
                    tot = sum(v or 0 for v in self.memory[-1]["rss_mb"].values())
                    print(f"\rsoak {self.memory[-1]['t_s']:.0f}/{cfg.duration_s:.0f} s, {len(kids.procs)} "
                          f"processes, {tot:.0f} MB resident", end="", file=sys.stderr, flush=True)
            time.sleep(0.5)
        time.sleep(cfg.trial_s + 4)

    def result(self, codes: dict) -> dict:
        """The soak's document (also written to ``<out>/soak.json``)."""
        cfg, memory = self.cfg, self.memory
        trials = [row for s in self.names for row in trial_rows(self.out, s)]
        acct = {k: sum((t["accounting"].get(k) or 0) for t in trials)
                for k in ("published", "delivered", "dropped_by_shaper", "rejected", "unaccounted")}
        fits = [t["fit_percent"] for t in trials if t["fit_percent"] is not None]
        lat = [t["latency_p99_ms"] for t in trials if t["latency_p99_ms"] is not None]
        return {"secure": cfg.secure, "endpoint": self.endpoint, "certs": self.certs,
                "warnings": [self.warning] if self.warning else [],
                "duration_s": cfg.duration_s, "sessions": cfg.sessions, "trial_s": cfg.trial_s, "trials": len(trials),
                "condition": {"delay_ms": cfg.delay_ms, "jitter_ms": cfg.jitter_ms, "loss": cfg.loss},
                "profile": cfg.profile,
                "fit_percent": {"min": min(fits) if fits else None, "mean": float(np.mean(fits)) if fits else None},
                "latency_p50_ms_median": float(np.median([t["latency_p50_ms"] for t in trials])) if trials else None,
                "latency_p99_ms_max": max(lat) if lat else None,
                "accounting": acct, "unexplained_loss": acct["unaccounted"],
                "rss_mb_first": memory[0]["rss_mb"] if memory else {},
                "rss_mb_last": memory[-1]["rss_mb"] if memory else {},
                "rss_growth_mb_per_hour_second_half": growth_mb_per_hour(memory), "memory": memory,
                "per_trial": trials, "exit_codes": codes, "wall_s": round(time.monotonic() - self.t0, 1)}


def soak(cfg: SoakConfig) -> dict:
    """Run the soak; its result (see :meth:`Soak.result`)."""
    s = Soak(cfg)
    kids = Children(s.out)
    try:
        s.start(kids)
        s.watch(kids)
    finally:
        codes = kids.stop_all()
    if not cfg.json_out:
        print(file=sys.stderr)
    res = s.result(codes)
    write_text_atomic(s.out / "soak.json", json.dumps(res, indent=1) + "\n")
    return res


def print_summary(res: dict, out: Path) -> None:
    print(f"tikf soak — {res['duration_s']:.0f} s, {res['sessions']} session(s), {res['trials']} trials of "
          f"{res['trial_s']:g} s, profile {res['profile']}")
    print(summary_line(res["secure"], res["certs"]))
    print(f"  accuracy: fit min {res['fit_percent']['min']:.3f} %, mean {res['fit_percent']['mean']:.3f} %")
    print(f"  latency (sample publish → estimate received): p50 median {res['latency_p50_ms_median']:.2f} ms, "
          f"worst trial p99 {res['latency_p99_ms_max']:.2f} ms")
    a = res["accounting"]
    print(f"  accounting: published {a['published']} = delivered {a['delivered']} + dropped "
          f"{a['dropped_by_shaper']} + rejected {a['rejected']}; unexplained {a['unaccounted']}")
    first, last = res["rss_mb_first"], res["rss_mb_last"]
    print("  resident memory MB (first → last, growth MB/h over the second half):")
    for n in sorted(last):
        print(f"    {n:<28} {first.get(n) or 0:7.1f} → {last.get(n) or 0:7.1f}   "
              f"{res['rss_growth_mb_per_hour_second_half'].get(n, float('nan')):+7.2f}")
    print(f"  report: {out / 'soak.json'}")


def run(cfg: SoakConfig) -> int:
    """Soak, print the result; 0 when every message is accounted for and some trial was reported."""
    res = soak(cfg)
    if cfg.json_out:
        print(json.dumps({k: v for k, v in res.items() if k != "memory"}, indent=1))
    else:
        print_summary(res, Path(cfg.out))
    return 0 if res["unexplained_loss"] == 0 and res["trials"] > 0 else 1


def main(argv=None) -> int:
    from tikf_services.cli import tool_main

    return tool_main("soak", SoakConfig, run, argv, __doc__.split("\n\n")[0],
                     interrupted="interrupted; every child stopped")
