"""Hostile input against a running pipeline: 10,000 random and crafted payloads on every subscribed key."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import zenoh

from tikf_services import wire
from tikf_services.demo import free_port

SESSION = "x"
PER_KEY = 10_000
# every key some service subscribes to, and which services receive it
KEYS = {wire.PSM_RAW: {"network-shaper", "monitor"}, wire.MTM_RAW: {"network-shaper"},
        wire.PSM_NET: {"patient-estimator", "monitor"}, wire.MTM_NET: {"patient-estimator", "monitor"},
        wire.CONTROL: {"network-shaper", "patient-estimator", "monitor"}, wire.SHAPER_SET: {"network-shaper"},
        wire.ESTIMATE: {"monitor"}, f"{wire.STATS}/intruder": {"monitor"}}


def payloads(n: int, seed: int) -> list[bytes]:
    """Random bytes and crafted near-misses of every message (all must be refused)."""
    rng = np.random.default_rng(seed)
    now = time.time_ns()
    base = wire.PsmSample(session=SESSION, seq=1, sample_time_ns=0, publish_time_ns=now, psm=[0.0] * 38).model_dump()
    est = wire.Estimate(session=SESSION, seq=1, step=1, sample_time_ns=0, publish_time_ns=now, filter="tikf",
                        pos=[0.0] * 3, var=[0.0] * 3, age_ms=0.0).model_dump()
    crafted = [
        {**base, "v": 2}, {**base, "v": "1"}, {**base, "session": "other"}, {**base, "psm": [math.nan] * 38},
        {**base, "psm": [math.inf] * 38}, {**base, "psm": [0.0] * 39}, {**base, "psm": "x"}, {**base, "seq": -1},
        {**base, "seq": 2**60}, {**base, "seq": 1.5}, {**base, "publish_time_ns": 0},
        {**base, "publish_time_ns": 2**62},
        {**base, "sample_time_ns": -5}, {**base, "extra": 1}, {k: v for k, v in base.items() if k != "seq"},
        {**est, "pos": [math.nan] * 3}, {**est, "filter": "evil"}, {"v": 1}, {}, {"v": 1, "session": SESSION,
                                                                                  "event": "start"},
    ]
    out = []
    for i in range(n):
        r = i % 4
        if r == 0:
            out.append(rng.bytes(int(rng.integers(0, 600))))
        elif r == 1:
            out.append(msgpack.packb(crafted[i // 4 % len(crafted)]))
        elif r == 2:
            out.append(msgpack.packb([int(x) for x in rng.integers(0, 100, 5)]) if i % 8 == 2
                       else msgpack.packb({"v": 1, "session": SESSION, "a": {"b": [1] * 10}}))
        else:
            doc = dict(base)
            doc[str(rng.choice(list(base)))] = None
            out.append(msgpack.packb(doc))
    return out


RT = ["--rt-priority", "10"] if os.geteuid() == 0 else []  # SCHED_FIFO loops as root (see test_live)


def _start(name, *args, log_dir=None):
    """A service process; its log goes to a file (a pipe nobody reads would fill and block its writer)."""
    err = open(log_dir / f"{name}.log", "w") if log_dir is not None else subprocess.DEVNULL
    return subprocess.Popen([sys.executable, "-m", "tikf.cli", name, *args], stdout=subprocess.DEVNULL,
                            stderr=err, text=True, start_new_session=True)


def test_ten_thousand_hostile_payloads_per_key(tmp_path):
    """With a trial running, 10,000 random and crafted payloads on each of the 8 subscribed keys: no service
    crashes, every payload is counted as rejected by every service that receives it, and the live accuracy
    still matches the offline evaluation of the same trial, condition and seed."""
    from tikf.data.source import select_trial
    from tikf.evaluate import evaluate
    from tikf.model import default_model
    from tikf.network import Condition
    from tikf_services.config import ServiceConfig
    from tikf_services.runtime import open_session

    ep = f"tcp/127.0.0.1:{free_port()}"
    common = ["--session", SESSION, "--connect", ep]
    # the router too: loops that preempt the router they depend on would wait on it (priority inversion)
    procs = [_start("router", "--session", SESSION, "--listen", ep, *RT, log_dir=tmp_path)]
    time.sleep(0.5)
    procs += [_start("network-shaper", *common, *RT, log_dir=tmp_path),
              _start("patient-estimator", *common, *RT, log_dir=tmp_path),
              _start("monitor", *common, "--no-display", "--report-dir", str(tmp_path), "--exit-after-trials", "1",
                     log_dir=tmp_path)]
    s = open_session(ServiceConfig(session=SESSION, connect=[ep], connect_timeout_s=20))
    stats: dict[str, wire.ServiceStats] = {}
    lock = threading.Lock()

    def on_stats(smp):
        try:
            m = wire.decode(wire.ServiceStats, smp.payload.to_bytes())
        except wire.WireError:
            return
        with lock:
            stats[m.service] = m

    def rejected(svc: str) -> int:
        with lock:
            return sum(v for k, v in stats[svc].counters.items() if k.startswith("rejected_"))

    sub = s.declare_subscriber(wire.key(SESSION, f"{wire.STATS}/*"), on_stats)
    try:
        deadline = time.monotonic() + 60
        targets = ("network-shaper", "patient-estimator", "monitor")
        while time.monotonic() < deadline and not all(t in stats for t in targets):
            time.sleep(0.2)
        duration = 50
        procs.append(_start("surgeon-console", *common, "--duration-s", str(duration), "--lead-s", "1", *RT,
                            log_dir=tmp_path))
        time.sleep(4.0)
        before = {t: rejected(t) for t in targets}
        pubs = {k: s.declare_publisher(wire.key(SESSION, k), congestion_control=zenoh.CongestionControl.BLOCK)
                for k in KEYS}
        bad = payloads(PER_KEY, seed=7)
        t_blast = time.monotonic()
        for i, pl in enumerate(bad):
            for k in KEYS:
                pubs[k].put(pl)
            if i % 50 == 49:
                time.sleep(0.2)  # about 2,000 payloads a second in all, through most of the trial
        blast_s = time.monotonic() - t_blast
        time.sleep(3.0)
        for p in procs:
            assert p.poll() is None, [f.name for f in tmp_path.glob("*.log")]
        expected = {t: PER_KEY * sum(t in rx for rx in KEYS.values()) for t in targets}
        got = {t: rejected(t) - before[t] for t in targets}
        assert got == expected, (got, expected, blast_s)
        procs[3].wait(duration + 30)
        report = json.loads((tmp_path / "report.json").read_text())
    finally:
        sub.undeclare()
        s.close()
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
    trial = select_trial(duration_s=duration)
    off = evaluate(default_model(), [trial], [Condition(delay_ms=7, jitter_ms=5, loss=0.2)], n_seeds=1, base_seed=0)
    # the stream of rejects costs CPU on a 2-core machine (ticks run a little late), not accuracy
    assert report["accuracy"]["fit_percent"] > 99.0
    assert abs(report["accuracy"]["fit_percent"] - off.runs[0].fit["tikf"]) <= 0.5
    assert report["accounting"]["unaccounted"] == 0


def test_shaper_queue_is_bounded_under_a_flood():
    """A burst faster than the network-shaper decodes fills its queue only up to ``max_queued``: the rest is
    counted (dropped_overflow) and dropped, and the shaper still forwards what comes after the flood."""
    from tikf_services.config import ServiceConfig
    from tikf_services.network_shaper import ShaperConfig, run
    from tikf_services.runtime import Stopper, open_session

    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(ServiceConfig(mode="router", listen=[ep], connect=[]))
    cfg = ShaperConfig(session=SESSION, connect=[ep], delay_ms=0, jitter_ms=0, loss=0, max_queued=20,
                       stats_period_s=0.2, connect_timeout_s=5)
    stop = Stopper(install=False)
    th = threading.Thread(target=run, args=(cfg, stop), daemon=True)
    stats, forwarded, subs, up = {}, [], [], threading.Event()

    def on_stats(smp):
        stats.update(wire.decode(wire.ServiceStats, smp.payload.to_bytes()).counters)
        up.set()

    try:
        subs.append(router.declare_subscriber(wire.key(SESSION, f"{wire.STATS}/network-shaper"), on_stats))
        subs.append(router.declare_subscriber(wire.key(SESSION, wire.PSM_NET), lambda s: forwarded.append(1)))
        th.start()
        assert up.wait(10), "the shaper never published its stats"
        now = time.time_ns()
        row = [0.0] * 38
        flood = [wire.encode(wire.PsmSample(session=SESSION, seq=k, sample_time_ns=0, publish_time_ns=now, psm=row))
                 for k in range(20_000)]
        # BLOCK: Zenoh itself drops nothing of the burst, so every message is received or counted as overflow
        pub = router.declare_publisher(wire.key(SESSION, wire.PSM_RAW),
                                       congestion_control=zenoh.CongestionControl.BLOCK)
        for b in flood:
            pub.put(b)
        deadline = time.monotonic() + 15
        while stats.get("received_psm", 0) + stats.get("dropped_overflow", 0) < len(flood) and \
                time.monotonic() < deadline:
            time.sleep(0.1)
        assert stats.get("dropped_overflow", 0) > 0, f"no overflow counted: {stats}"
        assert stats["received_psm"] + stats["dropped_overflow"] == len(flood), stats
        before = len(forwarded)
        pub.put(wire.encode(wire.PsmSample(session=SESSION, seq=20_001, sample_time_ns=0, publish_time_ns=now,
                                           psm=row)))
        deadline = time.monotonic() + 5
        while len(forwarded) == before and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(forwarded) == before + 1, "the shaper stopped forwarding after the flood"
        assert th.is_alive()
    finally:
        stop.set()
        th.join(10)
        for s in subs:
            s.undeclare()
        router.close()
