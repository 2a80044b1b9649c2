"""Live latency benchmark: the real pipeline (router + services as processes on loopback) at 30 Hz.

    python benchmarks/live.py [--duration-s 60] [--rate-hz 30] [--json]

Measured by an extra subscriber on the same host (one wall clock):
- feedback path overhead: PSM sample received after the shaper − its publish time − the injected delay
  (patient-robot → router → shaper → router → subscriber);
- estimate transport: estimate received − its publish time; estimator compute per tick;
- added latency = overhead + compute + estimate transport, per sample: what the pipeline adds to the
  network's own delay (the wait for the next tick, at most one period by design, is reported apart);
- tick lateness (estimate ``late_ns``) p50 / p99;
- the floors at the same rate: a plain loopback TCP socket's one-way latency (the added latency crosses six:
  patient-robot → router → shaper → router → subscriber, estimator → router → subscriber), and one bare Zenoh
  hop, client → router → client with Python at both ends (it crosses three).

The estimator runs on a CPU of its own, the other services on the rest (``--pin``, default with ≥ 2 CPUs);
this measuring process may run anywhere (on a saturated CPU its receive times would be late, not the pipeline).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np

from tikf_services.launch import Children, free_port

ROOT = Path(__file__).resolve().parents[1]


def pct(a, q):
    a = np.asarray(a, dtype=float)
    return float(np.percentile(a, q)) if a.size else None


def raw_tcp_one_way_ms(rate_hz: float, n: int, size: int = 600) -> list[float]:
    """The floor: one-way latency of ``size``-byte messages over a plain loopback TCP socket at ``rate_hz``
    (sender and receiver in two processes, one wall clock)."""
    import socket
    import struct

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    port = srv.getsockname()[1]
    code = ("import socket,struct,time,sys\n"
            f"s=socket.create_connection(('127.0.0.1',{port}));s.setsockopt(socket.IPPROTO_TCP,socket.TCP_NODELAY,1)\n"
            f"pad=b'x'*{size - 8}\n"
            f"for i in range({n}):\n"
            "    s.sendall(struct.pack('<q',time.time_ns())+pad)\n"
            f"    time.sleep({1.0 / rate_hz})\n"
            "s.close()\n")
    out, buf = [], b""
    with Children() as kids:
        kids.start_command("sender", [sys.executable, "-c", code], show=True)
        conn, _ = srv.accept()
        try:
            while len(out) < n:
                chunk = conn.recv(65536)
                if not chunk:
                    break
                t = time.time_ns()
                buf += chunk
                while len(buf) >= size:
                    sent = struct.unpack("<q", buf[:8])[0]
                    out.append((t - sent) / 1e6)
                    buf = buf[size:]
        finally:
            conn.close()
            srv.close()
            kids.wait("sender", 10, check=False)
    return out


def zenoh_hop_one_way_ms(rate_hz: float, n: int, size: int = 600, zenoh_config: str | None = None) -> list[float]:
    """The Zenoh floor: one-way latency of ``size``-byte puts from a client process through a ``tikf router``
    to a client subscriber in this process at ``rate_hz`` — one of the three such hops on the measured path
    (console → shaper, shaper → estimator, estimator → monitor), with no service work around it."""
    from tikf_services.config import ServiceConfig
    from tikf_services.router import RouterConfig
    from tikf_services.runtime import open_session

    ep = f"tcp/127.0.0.1:{free_port()}"
    code = ("import time,zenoh,json\n"
            f"c=zenoh.Config.from_file({zenoh_config!r}) if {zenoh_config!r} else zenoh.Config()\n"
            "c.insert_json5('mode','\"client\"');c.insert_json5('scouting/multicast/enabled','false')\n"
            f"c.insert_json5('connect/endpoints', json.dumps([{ep!r}]))\n"
            "s=zenoh.open(c)\n"
            "p=s.declare_publisher('tikf/floor/hop',congestion_control=zenoh.CongestionControl.BLOCK,"
            "priority=zenoh.Priority.REAL_TIME,express=True)\n"
            f"pad=b'x'*{size - 8}\ntime.sleep(1.0)\n"
            f"for i in range({n}):\n"
            "    p.put(time.time_ns().to_bytes(8,'little')+pad)\n"
            f"    time.sleep({1.0 / rate_hz})\n"
            "time.sleep(0.5)\ns.close()\n")
    out: list[float] = []
    zc = {"zenoh_config": zenoh_config} if zenoh_config else {}
    kids = Children()
    s = sub = None
    try:
        kids.start("router", "router", RouterConfig(session="floor", listen=[ep], **zc))
        s = open_session(ServiceConfig(session="floor", connect=[ep], connect_timeout_s=20, zenoh_config=zenoh_config))
        sub = s.declare_subscriber("tikf/floor/hop", lambda smp: out.append(
            (time.time_ns() - int.from_bytes(smp.payload.to_bytes()[:8], "little")) / 1e6))
        kids.start_command("publisher", [sys.executable, "-c", code], show=True)
        kids.wait("publisher", n / rate_hz + 30, check=False)
    finally:
        if sub is not None:
            sub.undeclare()
        if s is not None:
            s.close()
        kids.stop_all(5.0)
    return out[:n]


def parse(argv=None) -> argparse.Namespace:
    """The flags, checked (a wrong one exits 2 with one line naming it, before any process starts)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration-s", type=float, default=60.0)
    p.add_argument("--rate-hz", type=float, default=30.0)
    p.add_argument("--model", default=None, help="model JSON for the estimator (needed away from 30 Hz: "
                   "`tikf sysid --rate-hz R --out M.json`)")
    p.add_argument("--rt-priority", type=int, default=None, help="SCHED_FIFO priority of the real-time loops "
                   "(router +3, console +2, shaper +1, estimator; default 20 as root, else 0)")
    p.add_argument("--mode", choices=("client", "peer"), default="client", help="client: every message through "
                   "the router (the secured topology); peer: the services connect to each other directly, the "
                   "router only introduces them (lower latency, but the router's ACL does not apply)")
    p.add_argument("--pin", action=argparse.BooleanOptionalAction, default=None, help="the estimator on a CPU of "
                   "its own (--cpus), the other services on the rest, this process anywhere (default: with 2 or more "
                   "CPUs)")
    p.add_argument("--zenoh-config", default=None, help="a Zenoh JSON5 file for the router, every service and the "
                   "measuring sessions (e.g. deploy/zenoh-lowlatency.json5)")
    p.add_argument("--profile", choices=("paper", "two-way"), default="paper", help="paper: a perfect forward link; "
                   "two-way: the shaper's condition on the commands too")
    p.add_argument("--estimator", action="append", default=[], metavar="MODULE:CLASS",
                   help="also run this given estimator in the patient-estimator (tikf.estimators; repeatable)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    a.zcfg = None
    if a.zenoh_config is not None:
        from tikf.errors import ConfigError
        from tikf_services.config import ServiceConfig, to_zenoh

        if not Path(a.zenoh_config).is_file():
            p.error(f"--zenoh-config {a.zenoh_config}: no such file")
        a.zcfg = str(Path(a.zenoh_config).resolve())
        try:
            to_zenoh(ServiceConfig(zenoh_config=a.zcfg))  # every process would refuse it: say so once, first
        except ConfigError as e:
            p.error(str(e))
    if a.model is not None and not Path(a.model).is_file():
        p.error(f"--model {a.model}: no such file (make one with `tikf sysid --rate-hz R --out M.json`)")
    if not 0 <= (a.rt_priority or 0) <= 96:
        p.error(f"--rt-priority {a.rt_priority}: must be 0 (off) to 96 (the router runs 3 above it)")
    if a.duration_s <= 0 or a.rate_hz <= 0:
        p.error("--duration-s and --rate-hz must be positive")
    a.rt = a.rt_priority if a.rt_priority is not None else (20 if os.geteuid() == 0 else 0)
    a.own, a.rest = cpu_split(a.pin, p)
    return a


def cpu_split(pin: bool | None, p: argparse.ArgumentParser) -> tuple[list[int], list[int]]:
    """``--pin``'s CPUs: (the estimator's own, the rest), both empty when not pinning (None: pin with ≥ 2 CPUs)."""
    cpus = sorted(os.sched_getaffinity(0))
    pin = pin if pin is not None else len(cpus) >= 2
    if pin and len(cpus) < 2:
        p.error(f"--pin needs 2 CPUs or more; this process may use {len(cpus)}")
    return (cpus[-1:], cpus[:-1]) if pin else ([], [])


class Pipeline:
    """The router, network-shaper, patient-robot, patient-estimator and (started last) surgeon-console, each
    with its real-time priority (relative to ``--rt-priority``), CPUs and, in peer mode, a listener of its own."""

    SESSION = "bench"

    def __init__(self, a: argparse.Namespace):
        self.a = a
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.kids = Children()

    def config(self, cls, rt_offset: int, cpus: list[int], **values):
        """A child's configuration: the session, Zenoh file, real-time priority and CPUs, and ``values``."""
        a = self.a
        extra = {"zenoh_config": a.zcfg} if a.zcfg else {}
        extra.update({"rt_priority": a.rt + rt_offset} if a.rt else {})
        extra.update({"cpus": cpus} if cpus else {})
        return cls(session=self.SESSION, **extra, **values)

    def client(self) -> dict:
        """How a service reaches the others: through the router, or as a peer listening on a port of its own."""
        peer = {"mode": "peer", "listen": [f"tcp/127.0.0.1:{free_port()}"]} if self.a.mode == "peer" else {}
        return {"connect": [self.endpoint], **peer}

    def start(self) -> None:
        from tikf_services.network_shaper import ShaperConfig
        from tikf_services.patient_estimator import EstimatorConfig
        from tikf_services.patient_robot import RobotConfig
        from tikf_services.router import RouterConfig

        a, k = self.a, self.kids
        k.start("router", "router", self.config(RouterConfig, 3, a.rest, listen=[self.endpoint]))
        k.start("network-shaper", "network-shaper", self.config(ShaperConfig, 1, a.rest, **self.client(),
                                                                profile=a.profile))
        k.start("patient-robot", "patient-robot", self.config(RobotConfig, 2, a.rest, **self.client(),
                                                              duration_s=a.duration_s, rate_hz=a.rate_hz))
        model = {"model": a.model} if a.model else {}
        if a.estimator:  # given estimators beside the built-in (their compute is not in the built-in's)
            model["estimator"] = list(a.estimator)
        k.start("patient-estimator", "patient-estimator", self.config(EstimatorConfig, 0, a.own, **self.client(),
                                                                      **model))

    def wait_ready(self, timeout_s: float = 120.0) -> None:
        """Until every service holds its liveliness token (each declares it once ready: the estimator after its
        kernels are compiled, which takes ~13 s on a fresh checkout with numba's cache still empty)."""
        from tikf_services.launch import wait_alive

        wait_alive(self.endpoint, self.SESSION, ("network-shaper", "patient-robot", "patient-estimator"), timeout_s,
                   check=self.kids.check, zenoh_config=self.a.zcfg)

    def start_console(self) -> None:
        from tikf_services.surgeon_console import ConsoleConfig

        a = self.a
        lead = 3 if a.mode == "peer" else 1  # peers: time to meet each other
        self.kids.start("surgeon-console", "surgeon-console", self.config(
            ConsoleConfig, 2, a.rest, **self.client(), duration_s=a.duration_s, rate_hz=a.rate_hz, lead_s=lead))


class Probe:
    """The measuring session: raw PSM samples, impaired ones and estimates (kept with their receive times and
    decoded after the run, so that the callbacks stay light — at 1 kHz this process would otherwise compete with
    the pipeline for the CPU), the services' last per-trial counters and the trial's end."""

    def __init__(self, pipeline: Pipeline):
        from tikf_services import wire
        from tikf_services.config import ServiceConfig
        from tikf_services.runtime import open_session

        a, session = pipeline.a, pipeline.SESSION
        self.got: dict[str, list] = {"raw": [], "net": [], "est": []}
        self.stats: dict[str, dict] = {}
        self.ended: list[int] = []
        self._lock = threading.Lock()
        self.session = open_session(ServiceConfig(session=session, connect=[pipeline.endpoint], connect_timeout_s=20,
                                                  zenoh_config=a.zcfg, **({"mode": "peer", "listen": [
                                                      f"tcp/127.0.0.1:{free_port()}"]} if a.mode == "peer" else {})))
        key = lambda stream: wire.key(session, stream)  # noqa: E731
        self.subs = [self.session.declare_subscriber(key(f"{wire.STATS}/*"), self.on_stats),
                     self.session.declare_subscriber(key(wire.CONTROL), self.on_control),
                     *(self.session.declare_subscriber(key(stream), self.keep(where))
                       for where, stream in (("raw", wire.PSM_RAW), ("net", wire.PSM_NET), ("est", wire.ESTIMATE)))]

    def keep(self, where: str):
        box = self.got[where]
        return lambda smp: box.append((time.time_ns(), smp.payload.to_bytes()))

    def on_stats(self, smp) -> None:
        from tikf_services import wire

        try:
            m = wire.decode(wire.ServiceStats, smp.payload.to_bytes())
        except wire.WireError:
            return
        with self._lock:
            self.stats[m.service] = m.trial_counters

    def on_control(self, smp) -> None:
        from tikf_services import wire

        try:
            m = wire.decode(wire.TrialControl, smp.payload.to_bytes())
        except wire.WireError:
            return
        if m.event == "end":
            self.ended.append(m.n_samples)

    def close(self) -> None:
        for x in self.subs:
            x.undeclare()
        self.session.close()


def measure(a: argparse.Namespace) -> Probe:
    """Run the pipeline for one trial with the probe listening; every process is stopped afterwards."""
    pipeline = Pipeline(a)
    probe = None
    try:
        pipeline.start()
        probe = Probe(pipeline)
        pipeline.wait_ready()
        pipeline.start_console()
        # until the trial's end is announced (or far too late), then the shaper's last delayed packets and
        # every service's final stats
        deadline = time.monotonic() + a.duration_s + 60.0
        while time.monotonic() < deadline and not probe.ended:
            time.sleep(0.2)
        time.sleep(2.5)
    finally:
        if probe is not None:
            probe.close()
        pipeline.kids.stop_all(5.0)
    return probe


def _rate(ts):
    return (len(ts) - 1) / ((ts[-1] - ts[0]) / 1e9) if len(ts) > 1 and ts[-1] > ts[0] else None


def latencies(probe: Probe) -> dict:
    """The per-message figures (ms) and the publish times, from what the probe kept."""
    raw_pub, net, est = {}, {}, []
    for t, b in probe.got["raw"]:
        m = msgpack.unpackb(b)
        raw_pub[m["seq"]] = (m["publish_time_ns"], t)
    for t, b in probe.got["net"]:
        m = msgpack.unpackb(b)
        net[m["seq"]] = t - m["publish_time_ns"] - m["injected_delay_ns"]
    for t, b in probe.got["est"]:
        m = msgpack.unpackb(b)
        est.append((m["step"], t - m["publish_time_ns"], m["compute_ns"], m["late_ns"], m["publish_time_ns"]))
    by_step = {e[0]: e for e in est}
    return {"raw_pub": raw_pub, "net": net, "est": est,
            "console_to_subscriber_ms": [(t - pub) / 1e6 for pub, t in raw_pub.values()],
            "feedback_path_overhead_ms": [v / 1e6 for v in net.values()],
            "estimate_transport_ms": [e[1] / 1e6 for e in est], "estimator_compute_ms": [e[2] / 1e6 for e in est],
            "added_latency_ms": [net[k] / 1e6 + by_step[k][2] / 1e6 + by_step[k][1] / 1e6 for k in net
                                 if k in by_step],
            "tick_lateness_ms": [e[3] / 1e6 for e in est]}


def result(a: argparse.Namespace, probe: Probe, floor_ms: list[float], hop_ms: list[float]) -> dict:
    """The benchmark's document."""
    lat = latencies(probe)
    raw_pub, est = lat["raw_pub"], lat["est"]
    con, shp, rob, esn = (probe.stats.get(k, {}) for k in ("surgeon-console", "network-shaper", "patient-robot",
                                                           "patient-estimator"))
    n_sched = probe.ended[0] if probe.ended else None  # the trial's samples: a publish and a tick each
    # what the shaper did not drop must have reached its receiver: the PSM samples the estimator, the commands the
    # robot (or arrived after its last tick) and, locally, the estimator
    lost = {"psm": rob.get("published_psm", 0) - shp.get("dropped_psm", 0) - esn.get("received_psm", 0),
            "mtm": con.get("published_mtm", 0) - shp.get("dropped_mtm", 0) - rob.get("received_mtm", 0)
            - rob.get("arrived_after_end_mtm", 0),
            "mtm_local": con.get("published_mtm", 0) - esn.get("received_mtm", 0)}
    res = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "rate_hz": a.rate_hz,
           "duration_s": a.duration_s, "samples": len(raw_pub), "estimates": len(est), "delivered": len(lat["net"]),
           "condition": f"delay 7 ms, jitter 5 ms, loss 0.2 (network-shaper defaults), profile {a.profile}",
           "profile": a.profile, "rt_priority": a.rt,
           "cpus": {"patient-estimator": a.own or "any", "others": a.rest or "any"},
           "model": a.model or "built-in", "zenoh_config": a.zenoh_config or "default",
           "console_rate_hz": _rate(sorted(pub for pub, _ in raw_pub.values())),
           "estimate_rate_hz": _rate(sorted(e[4] for e in est)),
           "console_skipped": con.get("skipped", 0), "estimator_skipped": esn.get("skipped", 0),
           "trial_samples": n_sched, "trial_ended": bool(probe.ended),
           "ticks_within_1ms": sum(1 for e in est if e[3] <= 1_000_000) / n_sched if n_sched else None,
           "lost_beyond_injected": lost, "counters": {"surgeon-console": con, "network-shaper": shp,
                                                      "patient-robot": rob, "patient-estimator": esn}}
    for k in ("console_rate_hz", "estimate_rate_hz"):
        res[k.replace("_hz", "_error_percent")] = (100 * (res[k] - a.rate_hz) / a.rate_hz
                                                   if res[k] is not None else None)
    lat["raw_tcp_one_way_ms"], lat["zenoh_hop_one_way_ms"] = floor_ms, hop_ms
    for name in FIGURES:
        res[name] = {"p50": pct(lat[name], 50), "p99": pct(lat[name], 99), "max": pct(lat[name], 100)}
    return res


FIGURES = ("console_to_subscriber_ms", "feedback_path_overhead_ms", "estimate_transport_ms", "estimator_compute_ms",
           "added_latency_ms", "tick_lateness_ms", "raw_tcp_one_way_ms", "zenoh_hop_one_way_ms")


def print_report(res: dict) -> int:
    """The document as a table; 1 when the pipeline delivered too little to give rates."""
    print(f"live pipeline at {res['rate_hz']:g} Hz for {res['duration_s']:g} s — {res['date']}: {res['samples']} "
          f"samples, {res['delivered']} delivered, {res['estimates']} estimates ({res['condition']})")
    print(f"{'':<30} {'p50 ms':>9} {'p99 ms':>9} {'max ms':>9}")
    for k in ("console_to_subscriber_ms", "feedback_path_overhead_ms", "estimator_compute_ms",
              "estimate_transport_ms", "added_latency_ms", "tick_lateness_ms", "raw_tcp_one_way_ms",
              "zenoh_hop_one_way_ms"):
        r = res[k]
        print(f"{k:<30} {r['p50']:9.3f} {r['p99']:9.3f} {r['max']:9.3f}")
    if res["console_rate_hz"] is None or res["estimate_rate_hz"] is None:
        print(f"no rates: the pipeline delivered too little (see the services' logs); counters {res['counters']}")
        return 1
    cpus = res["cpus"]
    print(f"rates: console {res['console_rate_hz']:.3f} Hz ({res['console_rate_error_percent']:+.3f} %), estimates "
          f"{res['estimate_rate_hz']:.3f} Hz ({res['estimate_rate_error_percent']:+.3f} %); ticks within 1 ms "
          f"{100 * res['ticks_within_1ms']:.2f} %; skipped: console {res['console_skipped']}, estimator "
          f"{res['estimator_skipped']}; lost beyond injected: {res['lost_beyond_injected']}; SCHED_FIFO "
          f"{res['rt_priority'] or 'off'}; CPUs: estimator {cpus['patient-estimator']}, others {cpus['others']}")
    return 0


def main(argv=None) -> int:
    a = parse(argv)
    probe = measure(a)
    n_floor = int(min(a.duration_s, 20) * a.rate_hz)
    floor_ms = raw_tcp_one_way_ms(a.rate_hz, n_floor)
    hop_ms = zenoh_hop_one_way_ms(a.rate_hz, n_floor, zenoh_config=a.zcfg)
    res = result(a, probe, floor_ms, hop_ms)
    if a.json:
        print(json.dumps(res, indent=1))
        return 0
    return print_report(res)


if __name__ == "__main__":
    sys.exit(main())
