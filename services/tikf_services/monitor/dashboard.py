"""The monitor's web dashboard: a self-contained page (no CDN, no external assets) with live plots, for the
instrument chosen (``?instrument=right|left``), of true vs estimated PSM position per axis, the error in mm, the
orientation error and the jaw in degrees; the network's observed delay and loss, end-to-end latency, each
instrument's headline errors, each service's liveliness, health (stuck: its token is there, its loop's heartbeat
stands) and counters and the STALE alarm; ``/api/live`` (what the page polls; ``?instrument=`` chooses the series),
``/api/report`` (the report so far) and ``/metrics`` (Prometheus text format, via prometheus-client; the families
are :mod:`tikf_services.monitor.metrics`)."""

from __future__ import annotations

import json
import threading
import time
import urllib.parse
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
from prometheus_client import CollectorRegistry, ProcessCollector, generate_latest

from tikf import pose
from tikf.errors import ConfigError
from tikf_services.monitor.instruments import J_BIT, JVAR_BIT, Q_BIT, QCOV_BIT
from tikf_services.monitor.metrics import Collector

SERIES_N = 600  # samples of each plotted series (20 s at 30 Hz)


def _clean(a) -> list:
    """Values rounded to 4 decimals, None where not finite (JSON's null: a gap in the plot)."""
    r = np.round(np.asarray(a, dtype=np.float64), 4)
    out = r.tolist()
    for i in np.flatnonzero(~np.isfinite(r)).tolist():
        out[i] = None
    return out


def _axes(a) -> list:
    return [_clean(a[:, i]) for i in range(3)]


def _quats(q: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Rotations of the quaternions where ``ok`` (the identity elsewhere: no division by a zero quaternion)."""
    return pose.quat_to_rot(np.where(ok[:, None], q, [1.0, 0.0, 0.0, 0.0]))


def series(core, n: int = SERIES_N, side: str | None = None) -> dict:
    """The newest ``n`` ticks of instrument ``side`` (default: the leading one): time (s), truth (where the
    instrument is), the estimate ``now`` with its ±2σ band, ``commanded`` and zoh (mm), the errors of now and zoh (mm:
    distances, and per axis signed, with the estimate's 2σ per axis), the orientation error (geodesic angle, degrees)
    of now — with its 2σ, 2·sqrt(trace Σ) —, zoh and dr, the jaw of the truth, now (±2σ), zoh and dr (degrees), the
    feedback delay and the age of the estimator's newest measurement at each tick (ms)."""
    ins = core.ins.get(side) or core.ins.get(core.lead)
    empty, none = [[], [], []], []
    if core.trial is None or core.truth_max < 0 or ins is None:
        return {"instrument": None, "instruments": list(core.ins), "step": [], "t_s": [], "truth": empty,
                "est": empty, "lo": empty, "hi": empty, "commanded": empty, "zoh": empty, "err": none,
                "zoh_err": none, "delay": none, "age": none, "dev": empty, "zoh_dev": empty, "two_sigma": empty,
                "rot_err": none, "rot_zoh_err": none, "rot_dr_err": none, "rot_two_sigma": none,
                "jaw": {k: none for k in ("truth", "est", "lo", "hi", "zoh", "dr")}}
    hi = max(core.truth_max, core.est_max) + 1
    lo = max(0, hi - n)
    idx = np.arange(lo, hi)
    has_t, has_e = core.truth_has[lo:hi], ins.has[lo:hi]
    both = has_t & has_e
    t = np.where(has_t[:, None], ins.truth["now"][lo:hi] * 1000, np.nan)
    e = np.where(has_e[:, None], ins.pos["now"][lo:hi] * 1000, np.nan)
    band = np.where(has_e[:, None], 2000 * np.sqrt(np.maximum(ins.var["now"][lo:hi], 0.0)), np.nan)
    z = np.where(has_e[:, None], ins.pos["zoh"][lo:hi] * 1000, np.nan)
    c = np.where(has_e[:, None], ins.pos["commanded"][lo:hi] * 1000, np.nan)
    d = np.where(core.psm_net.seen[lo:hi], core.psm_net.delay_ms[lo:hi], np.nan)
    age = np.where(core.est_has[lo:hi], core.est_age_ms[lo:hi], np.nan)
    bits = ins.present[lo:hi]
    q_ok = has_t & ins.truth_q_ok["now"][lo:hi]
    R = _quats(ins.truth_q["now"][lo:hi], q_ok)

    def rot_err(est: str) -> list:
        ok = both & q_ok & ((bits & Q_BIT[est]) != 0)
        return _clean(np.where(ok, pose.geodesic_deg(_quats(ins.quat[est][lo:hi], ok), R), np.nan))

    cov_ok = both & q_ok & ((bits & Q_BIT["now"]) != 0) & ((bits & QCOV_BIT["now"]) != 0)
    trace = ins.quat_cov["now"][lo:hi][:, [0, 4, 8]].sum(axis=1)
    jaw = {}
    for est in ("now", "zoh", "dr"):
        jaw["est" if est == "now" else est] = _clean(np.where(has_e & ((bits & J_BIT[est]) != 0),
                                                              np.degrees(ins.jaw[est][lo:hi]), np.nan))
    j_sd = np.where(has_e & ((bits & J_BIT["now"]) != 0) & ((bits & JVAR_BIT["now"]) != 0),
                    2 * np.degrees(np.sqrt(np.maximum(ins.jaw_var["now"][lo:hi], 0.0))), np.nan)
    j_now = np.degrees(ins.jaw["now"][lo:hi])
    jaw.update(truth=_clean(np.where(has_t, np.degrees(ins.truth_jaw["now"][lo:hi]), np.nan)),
               lo=_clean(j_now - j_sd), hi=_clean(j_now + j_sd))
    return {"instrument": ins.side, "instruments": list(core.ins), "step": idx.tolist(),
            "rate_hz": core.trial.rate_hz, "t_s": _clean(idx / core.trial.rate_hz),
            "truth": _axes(t), "est": _axes(e), "lo": _axes(e - band), "hi": _axes(e + band), "commanded": _axes(c),
            "zoh": _axes(z), "err": _clean(np.where(both, np.linalg.norm(t - e, axis=1), np.nan)),
            "zoh_err": _clean(np.where(both, np.linalg.norm(t - z, axis=1), np.nan)), "delay": _clean(d),
            "age": _clean(age), "dev": _axes(e - t), "zoh_dev": _axes(z - t), "two_sigma": _axes(band),
            "rot_err": rot_err("now"), "rot_zoh_err": rot_err("zoh"), "rot_dr_err": rot_err("dr"),
            "rot_two_sigma": _clean(np.where(cov_ok, 2 * np.degrees(np.sqrt(np.maximum(trace, 0.0))), np.nan)),
            "jaw": jaw}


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
                        query = urllib.parse.parse_qs(self.path.partition("?")[2])
                        side = (query.get("instrument") or [None])[0]
                        self._send(200, json.dumps(dash.live(side)).encode(), "application/json")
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

    def live(self, side: str | None = None) -> dict:
        """What the page polls: the snapshot, the series of instrument ``side`` (default, or unknown: the leading
        one), each service's stats and state."""
        with self.lock:
            snap = self.core.snapshot(time.time_ns())
            ser = series(self.core, side=side)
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
