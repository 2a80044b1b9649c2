"""tikf report FILE.mcap: the monitor's report of a recording — the same figures the live monitor computed —
written as report.json / report.md into ``--out``, with a summary on stdout (or the whole report with --json)."""

from __future__ import annotations

import json
from typing import ClassVar

from pydantic import Field

from tikf.fileio import ensure_dir
from tikf_services.config import Settings
from tikf_services.monitor.core import MonitorLimits, limits_of
from tikf_services.monitor.recorder import reports_from_recording
from tikf_services.monitor.report import fmt, write_report

DEFAULT_OUT = "tikf-out/report"


def _instrument_line(side: str, ins: dict) -> str:
    """``left: position RMSE 0.512 mm (zoh 1.903), orientation 1.94° (zoh 6.90°), jaw 2.31° (zoh 8.20°)``."""
    def pair(comp: str, key: str, unit: str, digits: int) -> str:
        c = ins[comp]
        return f"{fmt(c['now'][key], unit, digits)} (zoh {fmt(c['zoh'][key], unit, digits)})"

    return (f"{side}: position RMSE {pair('position', 'rmse_mm', ' mm', 3)}, orientation "
            f"{pair('orientation', 'rmse_deg', '°', 2)}, jaw {pair('jaw', 'rmse_deg', '°', 2)}")


def summary(r: dict, info: dict, paths) -> str:
    t = r.get("trial") or {}
    acc, fb, acct = r["accuracy"], r["network"]["feedback"], r["accounting"]
    loss = None if fb.get("loss") is None else 100 * fb["loss"]
    lines = [f"tikf report: {info['messages']} messages"
             + (" (truncated recording: its complete part)" if info["truncated"] else "")
             + (f", skipped {info['skipped']}" if info["skipped"] else ""),
             f"trial {t.get('name', '–')} run {t.get('run', '–')}: {r['samples']['truth']} truth samples, "
             f"{r['samples']['estimates']} estimates, {acc['aligned']} aligned, ended {fmt(t.get('ended'))}",
             f"fit {fmt(acc['fit_percent'], ' %')} "
             f"(last {acc['window_s']:g} s {fmt(acc['window_fit_percent'], ' %')}), "
             f"RMSE {fmt(acc['rmse_mm'], ' mm', 3)}, max {fmt(acc['max_error_mm'], ' mm', 3)}",
             *(_instrument_line(side, ins) for side, ins in (r.get("instruments") or {}).items()),
             f"feedback: loss {fmt(loss, ' %')}, delay p50 {fmt(fb['delay_ms']['p50'], ' ms')}, "
             f"jitter {fmt(fb['jitter_ms'], ' ms')}, reordered {fb['reordered']}, duplicates {fb['duplicates']}",
             "accounting (feedback): " + ", ".join(f"{k} {fmt(v)}" for k, v in acct.items() if k != "forward"),
             "accounting (commands): " + ", ".join(f"{k} {fmt(v)}" for k, v in acct["forward"].items()),
             f"report: {paths[0]}, {paths[1]}"]
    return "\n".join(lines)


class ReportConfig(Settings, MonitorLimits):
    """Which recording, where the report goes, and the monitor's scoring settings and bounds."""

    READS_ENVIRONMENT: ClassVar[bool] = False
    POSITIONAL: ClassVar[tuple[str, ...]] = ("file",)
    FLAGS: ClassVar[dict[str, tuple[str, ...]]] = {"file": ("FILE.mcap",), "json_out": ("--json",)}
    file: str = Field(..., description="a recording (tikf monitor --record)")
    out: str = Field(DEFAULT_OUT, description="folder for the report")
    json_out: bool = Field(False, description="print the whole report as JSON")
    window_s: float = Field(5.0, gt=0, description="window of the windowed fit % (the monitor's)")
    grace_s: float = Field(1.0, ge=0, description="the monitor's grace after a trial's end, seconds")


def run(cfg: ReportConfig) -> int:
    """Recompute the report of ``cfg.file``, write it into ``cfg.out``, print a summary (or the report)."""
    out = ensure_dir(cfg.out, "--out")  # before the work: a folder that cannot be made is said at once
    info: dict = {}
    report = reports_from_recording(cfg.file, window_s=cfg.window_s, grace_s=cfg.grace_s, info=info,
                                    limits=limits_of(cfg))[-1]
    paths = write_report(report, out)
    print(json.dumps(report, indent=1) if cfg.json_out else summary(report, info, paths))
    return 0


def main(argv=None) -> int:
    from tikf_services.cli import tool_main

    return tool_main("report", ReportConfig, run, argv, __doc__)


if __name__ == "__main__":
    raise SystemExit(main())
