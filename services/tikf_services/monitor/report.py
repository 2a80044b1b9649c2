"""The monitor's report files: ``report.json`` and ``report.md`` per trial, written atomically."""

from __future__ import annotations

import json
from pathlib import Path

from tikf.fileio import ensure_dir, write_text_atomic


def fmt(x, unit: str = "", digits: int = 2) -> str:
    if x is None:
        return "–"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return f"{x:.{digits}f}{unit}"
    return f"{x}{unit}"


def _pct(x) -> str:
    return fmt(None if x is None else 100 * x, " %", 1)


def _instrument(side: str, ins: dict) -> list[str]:
    """One instrument's table: per estimate its position, orientation and jaw figures (±2σ: now and commanded)."""
    pos, rot, jaw = ins["position"], ins["orientation"], ins["jaw"]
    lines = [f"### {side} instrument ({pos['now']['n']} ticks; orientation {rot['now']['n']}, jaw {jaw['now']['n']})",
             "", "| estimate | position fit % | RMSE | max | ±2σ | orientation RMSE | max | ±2σ | jaw RMSE | max "
             "| ±2σ |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for e in pos:
        p, o, j = pos[e], rot[e], jaw[e]
        lines.append(f"| {e} | {fmt(p['fit_percent'])} | {fmt(p['rmse_mm'], ' mm', 3)} | {fmt(p['max_mm'], ' mm', 3)} "
                     f"| {_pct(p.get('coverage_2sigma')) if 'coverage_2sigma' in p else ''} "
                     f"| {fmt(o['rmse_deg'], '°')} | {fmt(o['max_deg'], '°')} "
                     f"| {_pct(o.get('coverage_2sigma')) if 'coverage_2sigma' in o else ''} "
                     f"| {fmt(j['rmse_deg'], '°')} | {fmt(j['max_deg'], '°')} "
                     f"| {_pct(j.get('coverage_2sigma')) if 'coverage_2sigma' in j else ''} |")
    return lines + [""]


def _given(given: dict) -> list[str]:
    """The given estimators' section: per estimator its counts (failed, no estimate, over budget: an alarm) and
    compute, and per instrument its figures."""
    if not given:
        return []
    lines = ["## Given estimators (`--estimator`; estimate/given)", ""]
    for name, g in given.items():
        c = g["compute_us"]
        alarm = "**ALARM** — " if g["alarm"] else ""
        lines += [f"### {name}: {alarm}{g['ticks']} ticks ({g['scored']} scored), failed {g['failed']}, no estimate "
                  f"{g['no_estimate']}, over budget {g['over_budget']}, STALE {g['stale']}; compute p50 / p99 / max "
                  f"{fmt(c['p50'], ' µs', 1)} / {fmt(c['p99'], ' µs', 1)} / {fmt(c['max'], ' µs', 1)}", "",
                  "| instrument | estimate | position fit % | RMSE | max | ±2σ | orientation RMSE | jaw RMSE |",
                  "|---|---|---|---|---|---|---|---|"]
        for side, ins in g["instruments"].items():
            for e, p in ins["position"].items():
                o, j = ins["orientation"].get(e, {}), ins["jaw"].get(e, {})
                lines.append(f"| {side} | {e} | {fmt(p['fit_percent'])} | {fmt(p['rmse_mm'], ' mm', 3)} | "
                             f"{fmt(p['max_mm'], ' mm', 3)} | {_pct(p.get('coverage_2sigma'))} | "
                             f"{fmt(o.get('rmse_deg'), '°')} | {fmt(j.get('rmse_deg'), '°')} |")
        lines.append("")
    return lines


def _markdown(r: dict) -> str:
    t = r.get("trial") or {}
    acc, fb, cmd = r["accuracy"], r["network"]["feedback"], r["network"]["command"]
    lat, tim, st, acct = r["latency"]["e2e_ms"], r["timing"], r["stale"], r["accounting"]
    pct = None if fb.get("loss") is None else 100 * fb["loss"]
    lines = [f"# tikf monitor report — trial {t.get('name', '–')} (run {t.get('run', '–')})", "",
             f"arm {t.get('arm', '–')}, {fmt(t.get('rate_hz'), ' Hz', 1)}, {t.get('n_samples', '–')} samples, "
             f"ended: {fmt(t.get('ended'))}, filters: {t.get('filters', {})}", "",
             f"## Accuracy of the {r.get('lead') or 'right'} instrument's position (each estimate published at a tick "
             "against the truth at that tick)", "",
             "| estimate | fit % | RMSE | max error |", "|---|---|---|---|",
             f"| now (where the instrument is; {acc['aligned']} ticks) | {fmt(acc['fit_percent'])} | "
             f"{fmt(acc['rmse_mm'], ' mm', 3)} | {fmt(acc['max_error_mm'], ' mm', 3)} |",
             *(f"| {label} | {fmt(acc[b]['fit_percent'])} | {fmt(acc[b]['rmse_mm'], ' mm', 3)} | "
               f"{fmt(acc[b]['max_error_mm'], ' mm', 3)} |" for b, label in
               (("commanded", "commanded (once the commands sent arrive)"), ("zoh", "zoh (newest sample)"),
                ("dr", "dr (dead reckoner)"))), "",
             f"now: fit % over the last {acc['window_s']:g} s {fmt(acc['window_fit_percent'])}; ±2σ coverage "
             f"{fmt(None if acc.get('coverage_2sigma') is None else 100 * acc['coverage_2sigma'], ' %', 1)}, "
             f"mean NEES {fmt(acc.get('nees'))}; end-to-end latency p50 / p99 {fmt(lat['p50'], ' ms')} / "
             f"{fmt(lat['p99'], ' ms')}", "",
             *(["## Every instrument (now and commanded against where the instrument is and will be; zoh and dr: a "
                "display without estimator; ±2σ: share of per-axis errors within the estimate's ±2σ, orientation per "
                "tangent axis)", ""] if r.get("instruments") else []),
             *(line for side, ins in (r.get("instruments") or {}).items() for line in _instrument(side, ins)),
             *([f"Truth rows whose rotation block is not a rotation (orientation not scored): "
                f"{r['samples']['rejected_rotation_truth']}", ""]
               if any((r["samples"].get("rejected_rotation_truth") or {}).values()) else []),
             *_given(r.get("given") or {}),
             "## Network", "", "| stream | received | distinct | loss | delay mean / p50 / p99 | jitter | reordered "
             "| duplicates |", "|---|---|---|---|---|---|---|---|"]
    cpct = None if cmd.get("loss") is None else 100 * cmd["loss"]
    for name, s, loss in (("feedback (psm/net)", fb, fmt(pct, " %")), ("command (mtm/net)", cmd, fmt(cpct, " %"))):
        d = s["delay_ms"]
        lines.append(f"| {name} | {s['received']} | {s['distinct']} | {loss} | {fmt(d['mean'])} / {fmt(d['p50'])} "
                     f"/ {fmt(d['p99'])} ms | {fmt(s['jitter_ms'], ' ms')} | {s['reordered']} | {s['duplicates']} |")
    lines += ["", "## Estimator timing and STALE", "", "| figure | value |", "|---|---|",
              f"| ticks | {tim['ticks']} |", f"| late > 1 ms | {tim['late_1ms']} |",
              f"| late p99 | {fmt(tim['late_p99_ms'], ' ms', 3)} |",
              f"| compute p50 / p99 | {fmt(tim['compute_p50_ms'], ' ms', 3)} / "
              f"{fmt(tim['compute_p99_ms'], ' ms', 3)} |",
              f"| STALE fraction | {fmt(None if st['fraction'] is None else 100 * st['fraction'], ' %')} |",
              f"| STALE alarm at the end | {fmt(st['alarming'])} |", f"| STALE intervals | {st['n_intervals']} |"]
    if st["intervals"]:
        lines += ["", "| STALE from step | to step |", "|---|---|"]
        lines += [f"| {i['start_step']} | {i['end_step']} |" for i in st["intervals"][:50]]
    cols = ("published", "delivered", "dropped_by_shaper", "rejected", "unaccounted", "excess", "duplicates")
    lines += ["", "## Accounting (since the trial started; excess: counted beyond what was published — forgeries, "
              "replays)", "", "| link | " + " | ".join(c.replace("_", " ") for c in cols) + " |",
              "|---|" + "---|" * len(cols)]
    for name, a in (("feedback (PSM samples)", acct), ("commands", acct.get("forward", {}))):
        lines.append(f"| {name} | " + " | ".join(fmt(a.get(c)) for c in cols) + " |")
    lines += ["", "## Services", "", "| service | alive | gaps | stuck | counters |", "|---|---|---|---|---|"]
    for svc, lv in r["liveliness"].items():
        counters = r["services"].get(svc, {}).get("counters", {})
        stuck = f"{'STUCK now, ' if lv.get('stuck') else ''}{lv.get('n_stuck', 0)}"
        lines.append(f"| {svc} | {fmt(lv['alive']) if lv['seen'] else 'never seen'} | {lv['n_gaps']} | {stuck} | "
                     + ", ".join(f"{k}={v}" for k, v in sorted(counters.items())) + " |")
    if r["samples"].get("rejected"):
        lines += ["", f"Refused as implausible this trial (stream:reason): {r['samples']['rejected']}"]
    if r["rejects"]["monitor"]:
        lines += ["", f"Monitor rejected: {r['rejects']['monitor']} on {r['rejects']['monitor_by_stream']}"]
    return "\n".join(lines) + "\n"


def write_report(report: dict, dir) -> tuple[Path, Path]:
    """Write ``report.json``, ``report.md`` and their ``report-<run>`` copies into ``dir``, each atomically; the
    report's ``in_force`` (the loop as realized: the command in force at each robot tick and each feedback sample's
    arrival) goes to ``in-force.json`` (and ``in-force-<run>.json``) beside them, one line, not into the report."""
    d = ensure_dir(dir)
    report = dict(report)
    in_force = report.pop("in_force", None)
    doc = json.dumps(report, indent=2, allow_nan=False) + "\n"
    md = _markdown(report)
    run = (report.get("trial") or {}).get("run", 0)
    for stem in (f"report-{run}", "report"):
        write_text_atomic(d / f"{stem}.json", doc)
        write_text_atomic(d / f"{stem}.md", md)
    if in_force is not None:
        side = json.dumps({"trial": (report.get("trial") or {}).get("name"), "run": run, **in_force})
        for stem in (f"in-force-{run}", "in-force"):
            write_text_atomic(d / f"{stem}.json", side + "\n")
    return d / "report.json", d / "report.md"


