"""The monitor's ``/metrics``: Prometheus' conventions (``promtool check metrics`` passes). Base units in names
(seconds, metres, radians, ratios 0..1), counters as counters ending ``_total``, latencies and errors as histograms
(their quantiles are ``histogram_quantile`` away), no type words in names; labels ``session`` and ``trial`` on the
trial's figures, ``session`` and ``service`` on each service's. The accuracy families also carry ``instrument``
(``right``, ``left``) and ``estimate`` (``now``, ``commanded``, ``zoh``, ``dr``): one family per component and unit
(position in metres, orientation — the geodesic angle — and jaw in radians), and one ``tikf_coverage_2sigma_ratio``
with a ``component`` label (a ratio has no unit). Each service's own counters and gauges (its stats) become
``tikf_service_<name>_total`` and ``tikf_service_<name>`` with their units turned into base units (``age_ms`` →
``tikf_service_age_seconds``); the process figures the services publish (CPU seconds, resident memory) become
``tikf_service_process_*``; the monitor's own process metrics are prometheus-client's ``process_*``.

Every family is read at scrape time from the :class:`~tikf_services.monitor.core.MonitorCore` under its lock, in
O(services + buckets); the histograms are the core's, counted as the samples came (they restart with each trial,
which carries its own label)."""

from __future__ import annotations

import re
import time

from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily

from tikf_services.monitor.core import Hist
from tikf_services.monitor.instruments import ESTIMATES, WITH_SPREAD

RAD = 3.141592653589793 / 180.0  # the report's degrees to radians
UNITS = {"ms": ("seconds", 1e3), "us": ("seconds", 1e6), "ns": ("seconds", 1e9), "mm": ("metres", 1e3),
         "s": ("seconds", 1.0), "m": ("metres", 1.0), "percent": ("ratio", 1e2)}  # a unit: (base unit, divisor)
PROCESS = {"process_cpu_seconds": "counter", "process_resident_memory_bytes": "gauge"}  # from runtime's stats


def histogram(name: str, help_: str, labels: list[str], rows: list[tuple[list[str], Hist]]) -> HistogramMetricFamily:
    """A histogram family with one series per ``(label values, Hist)`` row."""
    h = HistogramMetricFamily(name, help_, labels=labels)
    for values, hist in rows:
        pairs = [(repr(float(edge)), c) for edge, c in hist.cumulative()]
        h.add_metric(values, pairs + [("+Inf", hist.n)], hist.sum)
    return h


def metric_name(raw: str) -> tuple[str, float]:
    """A service's counter or gauge name as a Prometheus name part in base units, and the divisor to them:
    ``age_ms`` → (``age_seconds``, 1000); ``Filter-Resets`` → (``filter_resets``, 1); type words dropped."""
    name = re.sub(r"[^a-z0-9_]+", "_", raw.lower())
    for word in ("counter", "gauge", "total"):  # the type is the metric's, not its name's
        name = re.sub(rf"(^|_){word}(?=_|$)", "_", name)
    name = re.sub(r"_+", "_", name).strip("_") or "unnamed"
    stem, _, unit = name.rpartition("_")
    if stem and unit in UNITS:
        base, factor = UNITS[unit]
        return f"{stem}_{base}", factor
    return name, 1.0


class Collector:
    """Prometheus view of a MonitorCore (read under ``lock``) for session ``session``."""

    def __init__(self, core, lock, session: str = ""):
        self.core, self.lock, self.session = core, lock, session

    def collect(self):
        with self.lock:
            snap = self.core.snapshot(time.time_ns())
            trial = self._trial_families(snap)
            services = self._service_families(snap)
        yield from trial
        yield from services

    # -- the trial's figures ------------------------------------------------------------------------------------
    def _trial_families(self, snap: dict) -> list:
        core, lab = self.core, ["session", "trial"]
        values = [self.session, snap["trial"] or ""]
        out = []

        def gauge(name, help_, v, scale=1.0):
            g = GaugeMetricFamily(name, help_, labels=lab)
            if v is not None:
                g.add_metric(values, float(v) * scale)
            out.append(g)

        def counter(name, help_, v):
            c = CounterMetricFamily(name, help_, labels=lab)
            c.add_metric(values, float(v or 0))
            out.append(c)

        info = GaugeMetricFamily("tikf_trial_info", "1 for the trial the monitor follows (its rate and length as "
                                 "labels)", labels=[*lab, "run", "rate_hz", "samples"])
        if core.trial is not None:
            t = core.trial
            info.add_metric([*values, str(t.run), repr(float(t.rate_hz)), str(t.n_samples)], 1.0)
        out.append(info)
        gauge("tikf_trial_progress_ratio", "newest sample received over the samples announced",
              None if not snap["n_samples"] else (snap["k"] + 1) / snap["n_samples"])
        counter("tikf_estimates_total", "estimates received this trial", snap["estimates"])
        counter("tikf_stale_estimates_total", "estimates flagged STALE (the newest measurement too old)",
                core.stale if core.trial else 0)
        counter("tikf_late_ticks_total", "estimator ticks that started more than 1 ms after their schedule",
                snap["late_1ms"])
        gauge("tikf_stale_alarm", "1 while the newest estimate is STALE", 1.0 if snap["stale_alarm"] else 0.0)
        gauge("tikf_measurement_age_seconds", "age of the estimator's newest measurement at its newest tick",
              snap["age_ms"], 1e-3)
        gauge("tikf_feedback_loss_ratio", "observed loss on the feedback stream (0..1)", snap["loss"])
        gauge("tikf_feedback_jitter_seconds", "feedback delay standard deviation", snap["jitter_ms"], 1e-3)
        window = GaugeMetricFamily("tikf_window_fit_ratio", "fit of the leading instrument's position estimate over "
                                   "the newest window (1: perfect)", labels=[*lab, "instrument"])
        if snap["window_fit_percent"] is not None:
            window.add_metric([*values, snap["lead"]], float(snap["window_fit_percent"]) * 1e-2)
        out.append(window)
        out += self._accuracy(snap, lab, values)
        out += self._histograms(lab, values)
        out += self._given(snap, lab, values)
        return out

    # (family, help, key in the snapshot's given.<estimator>)
    GIVEN = (("tikf_given_estimates_total", "a given estimator's (estimate/given) estimates received this trial",
              "ticks"),
             ("tikf_given_failed_ticks_total", "a given estimator's ticks that failed (raised, a wrong shape, NaN)",
              "failed"),
             ("tikf_given_no_estimate_ticks_total", "a given estimator's ticks without an estimate", "no_estimate"),
             ("tikf_given_over_budget_ticks_total", "a given estimator's ticks whose compute overran its budget",
              "over_budget"),
             ("tikf_given_stale_estimates_total", "a given estimator's estimates flagged STALE", "stale"))

    def _given(self, snap: dict, lab: list[str], values: list[str]) -> list:
        """Per given estimator (label ``estimator``) its counts and its alarm (failed or over budget at least once)
        this trial; their accuracy is in the report (scored at its end)."""
        labels = [*lab, "estimator"]
        fams = [CounterMetricFamily(name, help_, labels=labels) for name, help_, _ in self.GIVEN]
        alarm = GaugeMetricFamily("tikf_given_alarm", "1 once a given estimator failed or overran its budget this "
                                  "trial", labels=labels)
        for name, g in snap["given"].items():
            for fam, (*_, key) in zip(fams, self.GIVEN, strict=True):
                fam.add_metric([*values, name], float(g[key]))
            alarm.add_metric([*values, name], 1.0 if g["alarm"] else 0.0)
        return [*fams, alarm]

    # (family, help, component, key in the snapshot's instruments.<side>.<component>.<estimate>, scale to base units)
    GAUGES = (("tikf_fit_ratio", "fit of the position estimate over the trial so far (1: perfect)", "position",
               "fit_percent", 1e-2),
              ("tikf_rmse_metres", "root mean square position error of the trial so far", "position", "rmse_mm", 1e-3),
              ("tikf_max_error_metres", "largest position error of the trial so far", "position", "max_mm", 1e-3),
              ("tikf_orientation_rmse_radians", "root mean square orientation error (geodesic angle) of the trial so "
               "far", "orientation", "rmse_deg", RAD),
              ("tikf_orientation_max_error_radians", "largest orientation error (geodesic angle) of the trial so far",
               "orientation", "max_deg", RAD),
              ("tikf_jaw_rmse_radians", "root mean square jaw error of the trial so far", "jaw", "rmse_deg", RAD),
              ("tikf_jaw_max_error_radians", "largest jaw error of the trial so far", "jaw", "max_deg", RAD))

    def _accuracy(self, snap: dict, lab: list[str], values: list[str]) -> list:
        """Per instrument and estimate: position fit, RMSE and max error, orientation and jaw RMSE and max error,
        and the ±2σ coverage of now and commanded per component (the running figures)."""
        labels = [*lab, "instrument", "estimate"]
        fams = [GaugeMetricFamily(name, help_, labels=labels) for name, help_, *_ in self.GAUGES]
        cover = GaugeMetricFamily("tikf_coverage_2sigma_ratio", "share of per-axis errors within the estimate's ±2σ "
                                  "(orientation: per tangent axis)", labels=[*lab, "instrument", "component",
                                                                             "estimate"])
        for side, ins in snap["instruments"].items():
            for est in ESTIMATES:
                for fam, (_n, _h, comp, key, scale) in zip(fams, self.GAUGES, strict=True):
                    v = ins[comp][est][key]
                    if v is not None:
                        fam.add_metric([*values, side, est], float(v) * scale)
                if est in WITH_SPREAD:
                    for comp in ("position", "orientation", "jaw"):
                        v = ins[comp][est]["coverage_2sigma"]
                        if v is not None:
                            cover.add_metric([*values, side, comp, est], float(v))
        return [*fams, cover]

    def _histograms(self, lab: list[str], values: list[str]) -> list:
        """Feedback delay, end-to-end latency, measurement age, and each instrument's estimates' errors per sample
        (position in metres, orientation and jaw in radians): the core's histograms, kept as samples come (a scrape
        costs O(buckets), whatever the trial's length)."""
        core = self.core
        per = [*lab, "instrument", "estimate"]

        def rows(comp: str) -> list:
            return [([*values, side, e], ins.scores[comp][e].hist) for side, ins in core.ins.items() for e in ESTIMATES]

        return [
            histogram("tikf_feedback_delay_seconds", "delay of each feedback (PSM) sample, publish to receive", lab,
                      [(values, core.psm_net.delay_hist)]),
            histogram("tikf_estimate_latency_seconds", "end to end: sample published by the robot to its estimate "
                      "received", lab, [(values, core.latency_hist)]),
            histogram("tikf_tick_measurement_age_seconds", "age of the estimator's newest measurement at each tick",
                      lab, [(values, core.age_hist)]),
            histogram("tikf_position_error_metres", "distance between each position estimate and the truth, per "
                      "sample", per, rows("position")),
            histogram("tikf_orientation_error_radians", "geodesic angle between each orientation estimate and the "
                      "truth, per sample", per, rows("orientation")),
            histogram("tikf_jaw_error_radians", "absolute difference between each jaw estimate and the truth, per "
                      "sample", per, rows("jaw"))]

    # -- each service's figures ---------------------------------------------------------------------------------
    def _service_families(self, snap: dict) -> list:
        core, lab = self.core, ["session", "service"]
        alive = GaugeMetricFamily("tikf_service_alive", "1 while the service's liveliness token is present", labels=lab)
        for s, v in snap["alive"].items():
            alive.add_metric([self.session, s], 1.0 if v else 0.0)
        stuck = GaugeMetricFamily("tikf_service_stuck", "1 while the service's token is present but its loop's "
                                  "heartbeat stands", labels=lab)
        for s, v in snap["stuck"].items():
            stuck.add_metric([self.session, s], 1.0 if v else 0.0)
        beats = CounterMetricFamily("tikf_service_heartbeats_total", "passes of the service's loop (its latest stats)",
                                    labels=lab)
        fams: dict[str, object] = {}
        for s, m in sorted(core.stats.items()):
            beats.add_metric([self.session, s], float(m.heartbeat))
            for raw, v in sorted(m.counters.items()):
                name, factor = metric_name(raw)
                self._family(fams, f"tikf_service_{name}_total", "counter", raw).add_metric([self.session, s],
                                                                                           float(v) / factor)
            for raw, v in sorted(m.gauges.items()):
                if raw in PROCESS:
                    full, kind, factor = f"tikf_service_{raw}", PROCESS[raw], 1.0
                    full += "_total" if kind == "counter" else ""
                else:
                    name, factor = metric_name(raw)
                    full, kind = f"tikf_service_{name}", "gauge"
                self._family(fams, full, kind, raw).add_metric([self.session, s], float(v) / factor)
        return [alive, stuck, beats, *fams.values()]

    @staticmethod
    def _family(fams: dict, name: str, kind: str, raw: str):
        if name not in fams:
            cls = CounterMetricFamily if kind == "counter" else GaugeMetricFamily
            fams[name] = cls(name, f"a service's {raw!r} ({kind} in its stats, base units)",
                             labels=["session", "service"])
        return fams[name]
