"""The monitor's web dashboard: a self-contained page (no CDN, no external assets) with live plots of true
vs estimated PSM position per axis, the error in mm, the network's observed delay and loss, end-to-end
latency, each service's liveliness, health (stuck: its token is there, its loop's heartbeat stands) and counters and
the STALE alarm; ``/api/live`` (what the page polls),
``/api/report`` (the report so far) and ``/metrics`` (Prometheus text format, via prometheus-client; the families
are :mod:`tikf_services.monitor.metrics`)."""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
from prometheus_client import CollectorRegistry, ProcessCollector, generate_latest

from tikf.errors import ConfigError
from tikf_services.monitor.metrics import Collector

SERIES_N = 600  # samples of each plotted series (20 s at 30 Hz)


def series(core, n: int = SERIES_N) -> dict:
    """The newest ``n`` ticks: time (s), truth (where the instrument is), the estimate ``now`` with its ±2σ band,
    ``commanded`` and zoh (mm), the errors of now and zoh (mm: distances, and per axis signed, with the estimate's
    2σ per axis), the feedback delay and the age of the estimator's newest measurement at each tick (ms)."""
    empty = [[], [], []]
    if core.trial is None or core.truth_max < 0:
        return {"step": [], "t_s": [], "truth": empty, "est": empty, "lo": empty, "hi": empty, "commanded": empty,
                "zoh": empty, "err": [], "zoh_err": [], "delay": [], "age": [], "dev": empty, "zoh_dev": empty,
                "two_sigma": empty}
    hi = max(core.truth_max, core.est_max) + 1
    lo = max(0, hi - n)
    idx = np.arange(lo, hi)
    both = core.truth_has[lo:hi] & core.est_has[lo:hi]
    est_has = core.est_has[lo:hi, None]
    t = np.where(core.truth_has[lo:hi, None], core.truth_pos[lo:hi] * 1000, np.nan)
    e = np.where(est_has, core.est_pos[lo:hi] * 1000, np.nan)
    band = np.where(est_has, 2000 * np.sqrt(np.maximum(core.est_var[lo:hi], 0.0)), np.nan)
    z = np.where(est_has, core.other["zoh"][lo:hi] * 1000, np.nan)
    c = np.where(est_has, core.other["commanded"][lo:hi] * 1000, np.nan)
    d = np.where(core.psm_net.seen[lo:hi], core.psm_net.delay_ms[lo:hi], np.nan)
    age = np.where(core.est_has[lo:hi], core.est_age_ms[lo:hi], np.nan)

    def clean(a):
        return [None if not np.isfinite(v) else round(float(v), 4) for v in a]

    axes = lambda a: [clean(a[:, i]) for i in range(3)]  # noqa: E731
    return {"step": idx.tolist(), "rate_hz": core.trial.rate_hz, "t_s": clean(idx / core.trial.rate_hz),
            "truth": axes(t), "est": axes(e), "lo": axes(e - band), "hi": axes(e + band), "commanded": axes(c),
            "zoh": axes(z), "err": clean(np.where(both, np.linalg.norm(t - e, axis=1), np.nan)),
            "zoh_err": clean(np.where(both, np.linalg.norm(t - z, axis=1), np.nan)), "delay": clean(d),
            "age": clean(age), "dev": axes(e - t), "zoh_dev": axes(z - t), "two_sigma": axes(band)}


class Dashboard:
    """An HTTP server in a thread, reading a MonitorCore under its lock."""

    def __init__(self, core, lock, host: str = "127.0.0.1", port: int = 8050, session: str = ""):
        self.core, self.lock = core, lock
        self.registry = CollectorRegistry()
        self.registry.register(Collector(core, lock, session))
        ProcessCollector(registry=self.registry)  # the monitor's own process_* (CPU, memory, open files)
        dash = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):  # quiet
                pass

            def _send(self, code, body: bytes, ctype: str):
                self.send_response(code)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                self.wfile.write(body)

            def do_GET(self):
                path = self.path.split("?", 1)[0]
                try:
                    if path in ("/", "/index.html"):
                        self._send(200, PAGE.encode(), "text/html; charset=utf-8")
                    elif path == "/api/live":
                        self._send(200, json.dumps(dash.live()).encode(), "application/json")
                    elif path == "/api/report":
                        with dash.lock:
                            rep = dash.core.report()
                        self._send(200, json.dumps(rep).encode(), "application/json")
                    elif path == "/metrics":
                        self._send(200, generate_latest(dash.registry), "text/plain; version=0.0.4; charset=utf-8")
                    else:
                        self._send(404, b"not found\n", "text/plain")
                except BrokenPipeError:
                    pass

        try:
            self.server = ThreadingHTTPServer((host, port), Handler)
        except OSError as e:
            raise ConfigError(f"--http {host}:{port}: cannot listen ({e.strerror or e})") from None
        self.server.daemon_threads = True
        self.address = self.server.server_address
        self.thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.1},
                                       name="dashboard", daemon=True)

    def live(self) -> dict:
        with self.lock:
            snap = self.core.snapshot(time.time_ns())
            ser = series(self.core)
            services = {s: {"counters": dict(m.counters), "gauges": dict(m.gauges), "heartbeat": m.heartbeat}
                        for s, m in sorted(self.core.stats.items())}
            lv = self.core._liveliness()
        alive = {s: r["alive"] for s, r in lv.items()}
        stuck = {s: r["stuck"] for s, r in lv.items()}
        return {"snapshot": snap, "series": ser, "services": services, "alive": alive, "stuck": stuck,
                "time_ns": time.time_ns()}

    def start(self) -> Dashboard:
        self.thread.start()
        return self

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


def parse_http(spec: str, flag: str = "--http", example_port: int = 8050) -> tuple[str, int]:
    """``127.0.0.1:8050`` -> (host, port); a missing host is 127.0.0.1."""
    host, _, port = spec.rpartition(":")
    try:
        p = int(port)
        if not 0 <= p < 65536:
            raise ValueError
    except ValueError:
        raise ConfigError(f"{flag} {spec!r}: expected HOST:PORT, e.g. 127.0.0.1:{example_port}") from None
    return host or "127.0.0.1", p


PAGE = (Path(__file__).resolve().parent / "static" / "monitor.html").read_text(encoding="utf-8")
