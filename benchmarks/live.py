"""Live latency benchmark: the real pipeline (router + services as processes on loopback) at 30 Hz.

    python benchmarks/live.py [--duration-s 60] [--rate-hz 30] [--json]

Measured by an extra subscriber on the same host (one wall clock):
- feedback path overhead: PSM sample received after the shaper − its publish time − the injected delay
  (console → router → shaper → router → subscriber);
- estimate transport: estimate received − its publish time; estimator compute per tick;
- added latency = overhead + compute + estimate transport, per sample: what the pipeline adds to the
  network's own delay (the wait for the next tick, at most one period by design, is reported apart);
- tick lateness (estimate ``late_ns``) p50 / p99;
- the floors at the same rate: a plain loopback TCP socket's one-way latency (the added latency crosses six:
  console → router → shaper → router → subscriber, estimator → router → subscriber), and one bare Zenoh
  hop, client → router → client with Python at both ends (it crosses three).

The estimator runs on a CPU of its own, the other services on the rest (``--pin``, default with ≥ 2 CPUs);
this measuring process may run anywhere (on a saturated CPU its receive times would be late, not the pipeline).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np

from tikf_services.launch import TIKF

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
    child = subprocess.Popen([sys.executable, "-c", code])
    conn, _ = srv.accept()
    out, buf = [], b""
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
        child.wait(10)
    return out



def zenoh_hop_one_way_ms(rate_hz: float, n: int, size: int = 600, zenoh_config: str | None = None) -> list[float]:
    """The Zenoh floor: one-way latency of ``size``-byte puts from a client process through a ``tikf router``
    to a client subscriber in this process at ``rate_hz`` — one of the three such hops on the measured path
    (console → shaper, shaper → estimator, estimator → monitor), with no service work around it."""
    from tikf_services.config import ServiceConfig
    from tikf_services.launch import free_port, stop_processes
    from tikf_services.runtime import open_session

    ep = f"tcp/127.0.0.1:{free_port()}"
    zc = ["--zenoh-config", zenoh_config] if zenoh_config else []
    router = subprocess.Popen([*TIKF, "router", "--session", "floor", "--listen", ep, *zc],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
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
    s = sub = child = None
    try:
        s = open_session(ServiceConfig(session="floor", connect=[ep], connect_timeout_s=20, zenoh_config=zenoh_config))
        sub = s.declare_subscriber("tikf/floor/hop", lambda smp: out.append(
            (time.time_ns() - int.from_bytes(smp.payload.to_bytes()[:8], "little")) / 1e6))
        child = subprocess.Popen([sys.executable, "-c", code])
        child.wait(n / rate_hz + 30)
    finally:
        if child is not None and child.poll() is None:
            child.kill()
        if sub is not None:
            sub.undeclare()
        if s is not None:
            s.close()
        stop_processes({"router": router}, 5.0)
    return out[:n]


def main(argv=None) -> int:
    from tikf_services import wire
    from tikf_services.config import ServiceConfig
    from tikf_services.launch import free_port, stop_processes
    from tikf_services.runtime import open_session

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
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    zcfg = None
    if a.zenoh_config is not None:
        from tikf.errors import ConfigError
        from tikf_services.config import to_zenoh

        if not Path(a.zenoh_config).is_file():
            p.error(f"--zenoh-config {a.zenoh_config}: no such file")
        zcfg = str(Path(a.zenoh_config).resolve())
        try:
            to_zenoh(ServiceConfig(zenoh_config=zcfg))  # every process would refuse it: say so once, first
        except ConfigError as e:
            p.error(str(e))
    if a.model is not None and not Path(a.model).is_file():
        p.error(f"--model {a.model}: no such file (make one with `tikf sysid --rate-hz R --out M.json`)")
    if not 0 <= (a.rt_priority or 0) <= 96:
        p.error(f"--rt-priority {a.rt_priority}: must be 0 (off) to 96 (the router runs 3 above it)")
    if a.duration_s <= 0 or a.rate_hz <= 0:
        p.error("--duration-s and --rate-hz must be positive")
    rt = a.rt_priority if a.rt_priority is not None else (20 if os.geteuid() == 0 else 0)
    rt_args = (lambda extra: ["--rt-priority", str(rt + extra)] if rt else [])  # noqa: E731
    cpus = sorted(os.sched_getaffinity(0))
    pin = a.pin if a.pin is not None else len(cpus) >= 2
    if pin and len(cpus) < 2:
        p.error(f"--pin needs 2 CPUs or more; this process may use {len(cpus)}")
    own, rest = (cpus[-1:], cpus[:-1]) if pin else ([], [])
    cpu_args = (lambda c: ["--cpus", ",".join(map(str, c))] if c else [])  # noqa: E731
    ep = f"tcp/127.0.0.1:{free_port()}"
    session = "bench"
    zc = ["--zenoh-config", zcfg] if zcfg else []
    common = ["--session", session, "--connect", ep, *zc]
    peer = (lambda: ["--mode", "peer", "--listen", f"tcp/127.0.0.1:{free_port()}"]) if a.mode == "peer" else list
    run = lambda name, *args: subprocess.Popen([*TIKF, name, *args],  # noqa: E731
                                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                               start_new_session=True)
    procs = [run("router", "--session", session, "--listen", ep, *zc, *rt_args(3), *cpu_args(rest))]
    est_args = ["--model", a.model] if a.model else []
    procs += [run("network-shaper", *common, *peer(), *rt_args(1), *cpu_args(rest)),
              run("patient-estimator", *common, *peer(), *est_args, *rt_args(0), *cpu_args(own))]
    s = open_session(ServiceConfig(session=session, connect=[ep], connect_timeout_s=20, zenoh_config=zcfg,
                                   **({"mode": "peer", "listen": [f"tcp/127.0.0.1:{free_port()}"]}
                                      if a.mode == "peer" else {})))
    lock = threading.Lock()
    raw_pub, net = {}, {}
    est = []
    stats = {}

    got = {"raw": [], "net": [], "est": []}  # (receive time, payload): decoded after the run, so that the
    # callbacks stay light (at 1 kHz this process would otherwise compete with the pipeline for the CPU)

    def keep(where):
        box = got[where]
        return lambda smp: box.append((time.time_ns(), smp.payload.to_bytes()))

    on_raw, on_net, on_est = keep("raw"), keep("net"), keep("est")

    def on_stats(smp):
        try:
            m = wire.decode(wire.ServiceStats, smp.payload.to_bytes())
        except wire.WireError:
            return
        with lock:
            stats[m.service] = m.trial_counters

    ended = []

    def on_control(smp):
        try:
            m = wire.decode(wire.TrialControl, smp.payload.to_bytes())
        except wire.WireError:
            return
        if m.event == "end":
            ended.append(m.n_samples)

    subs = [s.declare_subscriber(wire.key(session, f"{wire.STATS}/*"), on_stats),
            s.declare_subscriber(wire.key(session, wire.CONTROL), on_control),
            s.declare_subscriber(wire.key(session, wire.PSM_RAW), on_raw),
            s.declare_subscriber(wire.key(session, wire.PSM_NET), on_net),
            s.declare_subscriber(wire.key(session, wire.ESTIMATE), on_est)]
    try:
        time.sleep(3.0)
        lead = "3" if a.mode == "peer" else "1"  # peers: time to meet each other
        procs.append(run("surgeon-console", *common, *peer(), "--duration-s", str(a.duration_s), "--rate-hz",
                         str(a.rate_hz), "--lead-s", lead, *rt_args(2), *cpu_args(rest)))
        # until the trial's end is announced (or far too late), then the shaper's last delayed packets and
        # every service's final stats
        deadline = time.monotonic() + a.duration_s + 60.0
        while time.monotonic() < deadline and not ended:
            time.sleep(0.2)
        time.sleep(2.5)
    finally:
        for x in subs:
            x.undeclare()
        s.close()
        stop_processes(dict(enumerate(procs)), 5.0)
    for t, b in got["raw"]:
        m = msgpack.unpackb(b)
        raw_pub[m["seq"]] = (m["publish_time_ns"], t)
    for t, b in got["net"]:
        m = msgpack.unpackb(b)
        net[m["seq"]] = t - m["publish_time_ns"] - m["injected_delay_ns"]
    for t, b in got["est"]:
        m = msgpack.unpackb(b)
        est.append((m["step"], t - m["publish_time_ns"], m["compute_ns"], m["late_ns"], m["publish_time_ns"]))
    n_floor = int(min(a.duration_s, 20) * a.rate_hz)
    floor_ms = raw_tcp_one_way_ms(a.rate_hz, n_floor)
    hop_ms = zenoh_hop_one_way_ms(a.rate_hz, n_floor, zenoh_config=zcfg)
    raw_ms = [(t - pub) / 1e6 for pub, t in raw_pub.values()]
    net_ms = [v / 1e6 for v in net.values()]
    est_ms = [e[1] / 1e6 for e in est]
    comp_ms = [e[2] / 1e6 for e in est]
    late_ms = [e[3] / 1e6 for e in est]
    by_step = {e[0]: e for e in est}
    added = [net[k] / 1e6 + by_step[k][2] / 1e6 + by_step[k][1] / 1e6 for k in net if k in by_step]
    pubs = sorted(pub for pub, _ in raw_pub.values())
    est_pub = sorted(e[4] for e in est)

    def rate(ts):
        return (len(ts) - 1) / ((ts[-1] - ts[0]) / 1e9) if len(ts) > 1 and ts[-1] > ts[0] else None

    con, shp, esn = (stats.get(k, {}) for k in ("surgeon-console", "network-shaper", "patient-estimator"))
    n_sched = ended[0] if ended else None  # the trial's samples: a publish and a tick each
    lost = {x: con.get(f"published_{x}", 0) - shp.get(f"dropped_{x}", 0) - esn.get(f"received_{x}", 0)
            for x in ("psm", "mtm")}
    res = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "rate_hz": a.rate_hz,
           "duration_s": a.duration_s, "samples": len(raw_pub), "estimates": len(est), "delivered": len(net),
           "condition": "delay 7 ms, jitter 5 ms, loss 0.2 (network-shaper defaults)", "rt_priority": rt,
           "cpus": {"patient-estimator": own or "any", "others": rest or "any"},
           "model": a.model or "built-in", "zenoh_config": a.zenoh_config or "default",
           "console_rate_hz": rate(pubs), "estimate_rate_hz": rate(est_pub),
           "console_skipped": con.get("skipped", 0), "estimator_skipped": esn.get("skipped", 0),
           "trial_samples": n_sched, "trial_ended": bool(ended),
           "ticks_within_1ms": sum(1 for e in est if e[3] <= 1_000_000) / n_sched if n_sched else None,
           "lost_beyond_injected": lost, "counters": {"surgeon-console": con, "network-shaper": shp,
                                                      "patient-estimator": esn}}
    for k in ("console_rate_hz", "estimate_rate_hz"):
        res[k.replace("_hz", "_error_percent")] = (100 * (res[k] - a.rate_hz) / a.rate_hz
                                                   if res[k] is not None else None)
    for name, xs in (("console_to_subscriber_ms", raw_ms), ("feedback_path_overhead_ms", net_ms),
                     ("estimate_transport_ms", est_ms), ("estimator_compute_ms", comp_ms),
                     ("added_latency_ms", added), ("tick_lateness_ms", late_ms), ("raw_tcp_one_way_ms", floor_ms),
                     ("zenoh_hop_one_way_ms", hop_ms)):
        res[name] = {"p50": pct(xs, 50), "p99": pct(xs, 99), "max": pct(xs, 100)}
    if a.json:
        print(json.dumps(res, indent=1))
        return 0
    print(f"live pipeline at {a.rate_hz:g} Hz for {a.duration_s:g} s — {res['date']}: {res['samples']} samples, "
          f"{res['delivered']} delivered, {res['estimates']} estimates ({res['condition']})")
    print(f"{'':<30} {'p50 ms':>9} {'p99 ms':>9} {'max ms':>9}")
    for k in ("console_to_subscriber_ms", "feedback_path_overhead_ms", "estimator_compute_ms",
              "estimate_transport_ms", "added_latency_ms", "tick_lateness_ms", "raw_tcp_one_way_ms",
              "zenoh_hop_one_way_ms"):
        r = res[k]
        print(f"{k:<30} {r['p50']:9.3f} {r['p99']:9.3f} {r['max']:9.3f}")
    if res["console_rate_hz"] is None or res["estimate_rate_hz"] is None:
        print(f"no rates: the pipeline delivered too little (see the services' logs); counters {res['counters']}")
        return 1
    print(f"rates: console {res['console_rate_hz']:.3f} Hz ({res['console_rate_error_percent']:+.3f} %), estimates "
          f"{res['estimate_rate_hz']:.3f} Hz ({res['estimate_rate_error_percent']:+.3f} %); ticks within 1 ms "
          f"{100 * res['ticks_within_1ms']:.2f} %; skipped: console {res['console_skipped']}, estimator "
          f"{res['estimator_skipped']}; lost beyond injected: {lost}; SCHED_FIFO {rt or 'off'}; CPUs: estimator "
          f"{own or 'any'}, others {rest or 'any'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
