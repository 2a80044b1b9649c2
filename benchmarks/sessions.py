"""How many concurrent 30 Hz sessions one patient-estimator process serves.

    python benchmarks/sessions.py [--counts 10,50,100,200] [--seconds 20] [--json]

For each count N: a router, ONE `tikf patient-estimator --sessions s0,…,sN-1`, and a load generator (this
process) that announces a trial per session (start times spread over one period) and publishes each session's
master and PSM samples straight onto its impaired keys at 30 Hz (20 % of PSM samples withheld, as losses),
each session on its own phase (sample k of session i at its start + k periods, the starts spread over one
period), sent in 1 ms groups. Measured from every session's estimates: tick lateness p50/p99, estimates per
session and second, the estimator's resident memory (per session: the slope over N) and the CPU share of the
estimator, the router and the load generator. Run as root, the estimator's loop runs under SCHED_FIFO
(--rt-priority 10). As in ``live.py`` (``--pin``, default with ≥ 2 CPUs) the estimator runs on a CPU of its own and
the router and the load generator — the consoles and the robots of other hosts — on the rest, so that what is
measured is what one estimator process serves, not how the three share the machine. Target: p99 lateness under
5 ms.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time

import msgpack
import numpy as np
import zenoh

RATE = 30.0
GROUP_NS = 1_000_000
RT_PRIORITY = 10 if os.geteuid() == 0 else 0  # the estimator's tick loop under SCHED_FIFO where permitted


def rss_mb(pid: int) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (all its threads) so far."""
    f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


class Estimates:
    """Every session's estimates within the measured window: tick lateness and a count per session."""

    def __init__(self, n_steps: int):
        self.n_steps = n_steps
        self.late: list[int] = []
        self.counts: dict[str, int] = {}
        self._lock = threading.Lock()

    def __call__(self, smp) -> None:
        m = msgpack.unpackb(smp.payload.to_bytes())
        if m["step"] >= self.n_steps:
            return  # the trial runs on after the generator stops: count the measured window only
        with self._lock:
            self.late.append(m["late_ns"])
            self.counts[m["session"]] = self.counts.get(m["session"], 0) + 1


class Load:
    """The load generator: a trial announced per session, each session's master samples (on mtm/raw, local to the
    estimator) and PSM samples (on psm/net, as after the backward link) at 30 Hz on its own phase (the starts spread
    over one period), in 1 ms groups."""

    def __init__(self, s, names: list[str], seconds: float):
        from tikf.data.source import select_trial
        from tikf_services import wire

        self.names, self.n = names, len(names)
        self.trial = select_trial(duration_s=seconds + 5)
        self.kin = kin = self.trial.kin
        self.period = 1e9 / RATE
        self.n_steps = int(seconds * RATE)
        self.t_start, self.starts = 0, {}
        self.pubs = {nm: {k: s.declare_publisher(wire.key(nm, k), congestion_control=zenoh.CongestionControl.BLOCK)
                          for k in (wire.CONTROL, wire.MTM_RAW, wire.PSM_NET)} for nm in names}
        # a fixmap of 7 entries (master) or 8 (PSM: with the echo), then the two that differ by session
        self.heads = {nm: {n: bytes([0x80 + n]) + msgpack.packb("v") + msgpack.packb(wire.VERSION)
                           + msgpack.packb("session") + msgpack.packb(nm) for n in (7, 8)} for nm in names}
        self.mtm_b = [msgpack.packb("mtm") + msgpack.packb(kin[k, :38].tolist()) for k in range(self.n_steps)]
        self.psm_b = [msgpack.packb("psm") + msgpack.packb(kin[k, 38:].tolist()) for k in range(self.n_steps)]
        self.keep = np.random.default_rng(0).random((self.n_steps, self.n)) >= 0.2  # 20 % of PSM samples lost

    def begin(self) -> None:
        """Sample 0 two seconds from now (session i on its phase i/n of a period); announce the trials."""
        self.t_start = time.time_ns() + 2_000_000_000
        self.starts = {nm: self.t_start + int(i * self.period / self.n) for i, nm in enumerate(self.names)}
        self.announce()

    def announce(self) -> None:
        """As the console does, once a second: a start that got lost is not fatal."""
        from tikf_services import wire

        kin = self.kin
        for nm in self.names:
            self.pubs[nm][wire.CONTROL].put(wire.encode(wire.TrialControl(
                session=nm, event="start", trial=self.trial.name, rate_hz=RATE, n_samples=len(kin),
                start_time_ns=self.starts[nm], publish_time_ns=time.time_ns(), initial_mtm=kin[0, :38].tolist(),
                initial_psm=kin[0, 38:].tolist())))

    def publish(self, k: int, mono0: int, offs: list[int]) -> None:
        """Sample ``k`` of every session, each at its own phase, the ones due within a millisecond as a group."""
        from tikf_services import wire

        i, n = 0, self.n
        while i < n:
            due = mono0 + int(k * self.period) + offs[i]
            d = due - time.monotonic_ns()
            if d > 0:
                time.sleep(d / 1e9)
            limit = time.monotonic_ns() + GROUP_NS - mono0 - int(k * self.period)
            tail = {"seq": k, "sample_time_ns": int(k * self.period), "publish_time_ns": time.time_ns(),
                    "injected_delay_ns": 0}
            common = b"".join(msgpack.packb(x) for kv in tail.items() for x in kv)
            # the master local (the estimator reads mtm/raw), the PSM samples as on a perfect forward link (echo k)
            mtm, psm = common + self.mtm_b[k], common + msgpack.packb("command_seq") + msgpack.packb(k) + self.psm_b[k]
            while i < n and offs[i] <= limit:
                nm = self.names[i]
                self.pubs[nm][wire.MTM_RAW].put(self.heads[nm][7] + mtm)
                if self.keep[k, i]:
                    self.pubs[nm][wire.PSM_NET].put(self.heads[nm][8] + psm)
                i += 1

    def run(self) -> None:
        mono0 = time.monotonic_ns() + (self.t_start - time.time_ns())
        offs = [self.starts[nm] - self.t_start for nm in self.names]  # each session's own phase
        for k in range(self.n_steps):
            self.publish(k, mono0, offs)
            if k % int(RATE) == int(RATE) - 1:
                self.announce()


def wait_lanes(s, n: int, timeout_s: float = 60) -> None:
    """Until every lane of the estimator holds its liveliness token (or ``timeout_s``)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        alive = [r for r in s.liveliness().get("tikf/*/alive/patient-estimator", timeout=1.0) if r.ok]
        if len(alive) >= n:
            return
        time.sleep(0.2)


def pin_process(cpus: list[int]) -> set[int]:
    """Every thread of this process on ``cpus`` (empty: left alone); the CPUs it had before."""
    before = os.sched_getaffinity(0)
    if cpus:
        for tid in os.listdir("/proc/self/task"):
            try:
                os.sched_setaffinity(int(tid), cpus)
            except OSError:  # a thread that has just ended
                pass
    return before


def one(n: int, seconds: float, estimator: list[str] | None = None, own: list[int] | None = None,
        rest: list[int] | None = None) -> dict:
    """Measure one count: a router, one estimator serving ``n`` sessions, the load for ``seconds``; the estimator
    on CPUs ``own``, the router and this process on ``rest`` (None: anywhere)."""
    from tikf_services.config import ServiceConfig
    from tikf_services.launch import Children, free_port
    from tikf_services.patient_estimator import EstimatorConfig
    from tikf_services.router import RouterConfig
    from tikf_services.runtime import open_session

    ep = f"tcp/127.0.0.1:{free_port()}"
    names = [f"s{i}" for i in range(n)]
    kids = Children()
    s = sub = None
    before = None
    try:
        router = kids.start("router", "router", RouterConfig(listen=[ep], cpus=rest or []))
        time.sleep(1.0)
        cfg = EstimatorConfig(connect=[ep], rt_priority=RT_PRIORITY, sessions=names, estimator=list(estimator or []),
                              cpus=own or [])
        est = kids.start("estimator", "patient-estimator", cfg)
        before = pin_process(rest or [])  # this process (the load) too, once its children have their own
        s = open_session(ServiceConfig(connect=[ep], connect_timeout_s=20))
        load = Load(s, names, seconds)
        got = Estimates(load.n_steps)
        sub = s.declare_subscriber("tikf/*/estimate", got)
        wait_lanes(s, n)
        load.begin()
        rss0 = rss_mb(est.pid)
        cpu0 = {"estimator": cpu_s(est.pid), "router": cpu_s(router.pid), "load": cpu_s(os.getpid())}
        wall0 = time.monotonic()
        load.run()
        rss1 = rss_mb(est.pid)
        wall = time.monotonic() - wall0
        cpu1 = {"estimator": cpu_s(est.pid), "router": cpu_s(router.pid), "load": cpu_s(os.getpid())}
        cpu = {k: round(100 * (cpu1[k] - cpu0[k]) / wall, 1) for k in cpu0}
        time.sleep(0.5)
    finally:
        if sub is not None:
            sub.undeclare()
        if s is not None:
            s.close()
        kids.stop_all(5.0)
        if before is not None:
            pin_process(sorted(before))
    lat = np.asarray(got.late, dtype=float) / 1e6
    per = np.array([got.counts.get(nm, 0) for nm in names]) / seconds
    return {"sessions": n, "estimates": int(lat.size),
            "late_p50_ms": float(np.percentile(lat, 50)) if lat.size else None,
            "late_p99_ms": float(np.percentile(lat, 99)) if lat.size else None,
            "estimates_per_session_s_min": float(per.min()), "estimator_rss_mb": rss1, "estimator_rss_mb_start": rss0,
            "cpu_percent": cpu, "cpus": {"patient-estimator": own or "any", "others": rest or "any"}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--counts", default="10,50,100,200")
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--estimator", action="append", default=[], metavar="MODULE:CLASS",
                   help="also run this given estimator in every session (tikf.estimators; repeatable)")
    p.add_argument("--pin", action=argparse.BooleanOptionalAction, default=None, help="the estimator on a CPU of "
                   "its own, the router and the load generator on the rest (default: with 2 or more CPUs)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    from live import cpu_split  # this folder's

    own, rest = cpu_split(a.pin, p)
    rows = [one(int(c), a.seconds, a.estimator, own, rest) for c in a.counts.split(",")]
    ok = [r["sessions"] for r in rows if r["late_p99_ms"] is not None and r["late_p99_ms"] < 5.0
          and r["estimates_per_session_s_min"] > 0.9 * RATE]
    if len(rows) >= 2:
        slope = np.polyfit([r["sessions"] for r in rows], [r["estimator_rss_mb"] for r in rows], 1)[0]
    else:
        slope = None
    res = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "rate_hz": RATE, "seconds": a.seconds,
           "estimators": a.estimator, "cpus": {"patient-estimator": own or "any", "others": rest or "any"},
           "rows": rows, "largest_ok": max(ok) if ok else 0, "memory_per_session_mb": slope}
    if a.json:
        print(json.dumps(res, indent=1))
        return 0
    print(f"sessions served by one patient-estimator at {RATE:g} Hz, {a.seconds:g} s each — {res['date']}; CPUs: "
          f"estimator {res['cpus']['patient-estimator']}, router and load {res['cpus']['others']}")
    print(f"{'sessions':>8} {'late p50 ms':>12} {'late p99 ms':>12} {'min est/s':>10} {'RSS MB':>8} "
          f"{'CPU % est/router/load':>22}")
    for r in rows:
        c = r["cpu_percent"]
        print(f"{r['sessions']:>8} {r['late_p50_ms']:12.3f} {r['late_p99_ms']:12.3f} "
              f"{r['estimates_per_session_s_min']:10.1f} {r['estimator_rss_mb']:8.1f} "
              f"{c['estimator']:>8.0f}/{c['router']:.0f}/{c['load']:.0f}")
    print(f"largest count with p99 lateness < 5 ms and every session at ≥ 90 % of its rate: {res['largest_ok']}; "
          f"memory per session ≈ {slope:.2f} MB" if slope is not None else "")
    return 0


if __name__ == "__main__":
    sys.exit(main())
