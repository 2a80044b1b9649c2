"""tikf report FILE.mcap: the monitor's report of a recording — the same figures the live monitor computed —
written as report.json / report.md into ``--out``, with a summary on stdout (or the whole report with --json)."""

from __future__ import annotations

import argparse
import json
import sys

from tikf.errors import TikfError
from tikf_services.monitor.recorder import reports_from_recording
from tikf_services.monitor.report import fmt, write_report

DEFAULT_OUT = "tikf-out/report"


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
             f"feedback: loss {fmt(loss, ' %')}, delay p50 {fmt(fb['delay_ms']['p50'], ' ms')}, "
             f"jitter {fmt(fb['jitter_ms'], ' ms')}, reordered {fb['reordered']}, duplicates {fb['duplicates']}",
             "accounting: " + ", ".join(f"{k} {fmt(v)}" for k, v in acct.items()),
             f"report: {paths[0]}, {paths[1]}"]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="tikf report", description=__doc__)
    p.add_argument("file", metavar="FILE.mcap", help="a recording (tikf monitor --record)")
    p.add_argument("--out", default=DEFAULT_OUT, metavar="DIR", help=f"folder for the report (default {DEFAULT_OUT})")
    p.add_argument("--json", action="store_true", help="print the whole report as JSON")
    p.add_argument("--window-s", type=float, default=5.0, help="window of the windowed fit %% (the monitor's)")
    p.add_argument("--grace-s", type=float, default=1.0, help="the monitor's grace after a trial's end, seconds")
    args = p.parse_args(argv)
    try:
        if not (args.window_s > 0 and args.grace_s >= 0):
            raise TikfError("--window-s must be > 0 and --grace-s ≥ 0")
        info: dict = {}
        report = reports_from_recording(args.file, window_s=args.window_s, grace_s=args.grace_s, info=info)[-1]
        try:
            paths = write_report(report, args.out)
        except OSError as e:
            raise TikfError(f"--out {args.out}: cannot write the report ({e.strerror or e})") from None
    except TikfError as e:
        print(f"tikf report: error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        print(summary(report, info, paths))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
