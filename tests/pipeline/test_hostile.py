"""Hostile input against a running pipeline: 10,000 random and crafted payloads on every subscribed key."""

from __future__ import annotations

import json
import math
import threading
import time

import msgpack
import numpy as np
import zenoh
from procs import Pipeline, replay_fit, until

from tikf_services import wire
from tikf_services.launch import free_port

SESSION = "x"
PER_KEY = 10_000
# every key some service subscribes to, and which services receive it
KEYS = {wire.PSM_RAW: {"network-shaper"}, wire.MTM_RAW: {"network-shaper", "patient-estimator"},
        wire.PSM_NET: {"patient-estimator", "monitor"}, wire.MTM_NET: {"patient-robot", "monitor"},
        wire.TRUTH: {"monitor"}, wire.CONTROL: {"network-shaper", "patient-robot", "patient-estimator", "monitor"},
        wire.SHAPER_SET: {"network-shaper"}, wire.ESTIMATE: {"monitor"}, f"{wire.STATS}/intruder": {"monitor"}}


def payloads(n: int, seed: int) -> list[bytes]:
    """Random bytes and crafted near-misses of every message (all must be refused)."""
    rng = np.random.default_rng(seed)
    now = time.time_ns()
    base = wire.PsmSample(session=SESSION, seq=1, command_seq=1, sample_time_ns=0, publish_time_ns=now,
                          psm=[0.0] * 38).model_dump()
    zero = [0.0] * 3
    ins = wire.InstrumentEstimate(pos=zero, var=zero, commanded_pos=zero, commanded_var=zero, zoh_pos=zero,
                                  dr_pos=zero, quat=[1.0, 0.0, 0.0, 0.0]).model_dump()
    est = wire.Estimate(session=SESSION, seq=1, step=1, sample_time_ns=0, publish_time_ns=now, filter="tikf",
                        instruments={"right": ins}, age_ms=0.0).model_dump()
    right = lambda **kw: {**est, "instruments": {"right": {**ins, **kw}}}  # noqa: E731
    crafted = [
        {**base, "v": 1}, {**base, "v": "2"}, {**base, "session": "other"}, {**base, "psm": [math.nan] * 38},
        {**base, "psm": [math.inf] * 38}, {**base, "psm": [0.0] * 39}, {**base, "psm": "x"}, {**base, "seq": -1},
        {**base, "seq": 2**60}, {**base, "seq": 1.5}, {**base, "publish_time_ns": 0},
        {**base, "publish_time_ns": 2**62},
        {**base, "sample_time_ns": -5}, {**base, "extra": 1}, {k: v for k, v in base.items() if k != "seq"},
        right(pos=[math.nan] * 3), right(quat=[2.0, 0.0, 0.0, 0.0]), right(quat=[0.0] * 4), {**est, "filter": "evil"},
        {**est, "instruments": {"middle": ins}}, {"v": 1}, {}, {"v": 1, "session": SESSION, "event": "start"},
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


def test_ten_thousand_hostile_payloads_per_key(tmp_path):
    """With a trial running, 10,000 random and crafted payloads on each of the 9 subscribed keys: no service
    crashes, every payload is counted as rejected by every service that receives it, and the live accuracy
    is within 0.5 pp of the offline replay of the same trial, condition and seed through the links the run realized
    (the stream of rejects costs CPU on a 2-core machine: ticks and hops run late, and the replay has them)."""
    from tikf.data.source import select_trial
    from tikf.model import default_model

    p = Pipeline(tmp_path, SESSION)

    def rejected(svc: str) -> int:
        return sum(v for k, v in p.counters(svc).items() if k.startswith("rejected_"))

    try:
        p.start("router", "router")  # real-time too: loops that preempt their router would wait on it
        p.start("network-shaper", "network-shaper")
        p.start("patient-robot", "patient-robot", "--duration-s", "50")
        p.start("patient-estimator", "patient-estimator")
        p.start("monitor", "monitor", "--no-display", "--report-dir", str(tmp_path), "--exit-after-trials", "1",
                rt=False)
        p.open()
        targets = ("network-shaper", "patient-robot", "patient-estimator", "monitor")
        p.wait_stats(targets)
        duration = 50
        p.start("surgeon-console", "surgeon-console", "--duration-s", str(duration), "--lead-s", "1")
        until(lambda: p.counters("patient-estimator").get("received_psm", 0) > 30, 20, "the trial did not start")
        before = {t: rejected(t) for t in targets}
        pubs = {k: p.s.declare_publisher(wire.key(SESSION, k), congestion_control=zenoh.CongestionControl.BLOCK)
                for k in KEYS}
        bad = payloads(PER_KEY, seed=7)
        t_blast = time.monotonic()
        for i, pl in enumerate(bad):
            for k in KEYS:
                pubs[k].put(pl)
            if i % 50 == 49:
                time.sleep(0.2)  # about 2,000 payloads a second in all, through most of the trial
        blast_s = time.monotonic() - t_blast
        expected = {t: PER_KEY * sum(t in rx for rx in KEYS.values()) for t in targets}
        until(lambda: {t: rejected(t) - before[t] for t in targets} == expected, 10,
              f"not every payload was counted as rejected: {({t: rejected(t) - before[t] for t in targets})}, "
              f"expected {expected}")
        p.check()  # no service crashed
        got = {t: rejected(t) - before[t] for t in targets}
        assert got == expected, (got, expected, blast_s)
        assert p.wait("monitor", duration + 30) == 0, p.logs("monitor")
        report = json.loads((tmp_path / "report.json").read_text())
    finally:
        p.close()
    replay = replay_fit(tmp_path, select_trial(duration_s=duration), default_model())
    assert abs(report["accuracy"]["fit_percent"] - replay) <= 0.5, (report["accuracy"], replay)
    assert report["accounting"]["unaccounted"] == 0


class _Shaper:
    """A network-shaper in a thread on its own router, with the test's subscriptions to its stats and output."""

    def __init__(self, **cfg):
        from tikf_services.config import ServiceConfig
        from tikf_services.network_shaper import ShaperConfig, run
        from tikf_services.runtime import Stopper, open_session

        ep = f"tcp/127.0.0.1:{free_port()}"
        self.router = open_session(ServiceConfig(mode="router", listen=[ep], connect=[]))
        self.cfg = ShaperConfig(session=SESSION, connect=[ep], delay_ms=0, jitter_ms=0, loss=0, stats_period_s=0.2,
                                connect_timeout_s=5, **cfg)
        self.stop = Stopper(install=False)
        self.thread = threading.Thread(target=run, args=(self.cfg, self.stop), daemon=True)
        self.stats, self.forwarded, self.subs, self.up = {}, [], [], threading.Event()
        self.probes = 0  # samples announce() sent

        def on_stats(smp):
            self.stats.update(wire.decode(wire.ServiceStats, smp.payload.to_bytes()).counters)
            self.up.set()

        self.subs.append(self.router.declare_subscriber(wire.key(SESSION, f"{wire.STATS}/network-shaper"), on_stats))
        self.subs.append(self.router.declare_subscriber(
            wire.key(SESSION, wire.PSM_NET), lambda smp: self.forwarded.append(wire.decode(
                wire.PsmSample, smp.payload.to_bytes()).seq)))
        self.thread.start()
        assert self.up.wait(10), "the shaper never published its stats"
        # BLOCK: Zenoh itself drops nothing, so every message is received or counted by the shaper
        self.pub = self.router.declare_publisher(wire.key(SESSION, wire.PSM_RAW),
                                                 congestion_control=zenoh.CongestionControl.BLOCK)
        self.ctl = self.router.declare_publisher(wire.key(SESSION, wire.CONTROL))

    def announce(self, rate_hz: float, start_time_ns: int, n_samples: int = 10**6) -> None:
        msg = wire.TrialControl(session=SESSION, event="start", trial="t", rate_hz=rate_hz, n_samples=n_samples,
                                start_time_ns=start_time_ns, publish_time_ns=time.time_ns(),
                                initial_mtm=[0.0] * 38, initial_psm=[0.0] * 38)
        self.ctl.put(wire.encode(msg))
        # taken once a probe at the clock's position is forwarded (delay 0, loss 0)
        deadline = time.monotonic() + 5
        while not self.forwarded:
            assert time.monotonic() < deadline, f"the announced trial was not taken: {self.stats}"
            self.pub.put(self.sample(int((time.time_ns() - start_time_ns) * rate_hz / 1e9)))
            self.probes += 1
            time.sleep(0.05)

    def sample(self, seq: int) -> bytes:
        return wire.encode(wire.PsmSample(session=SESSION, seq=seq, command_seq=seq, sample_time_ns=0,
                                          publish_time_ns=time.time_ns(),
                                          psm=[0.0] * 38))

    @staticmethod
    def wait_for(cond, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)
        return True

    def close(self) -> None:
        self.stop.set()
        self.thread.join(10)
        for s in self.subs:
            s.undeclare()
        self.router.close()


def test_shaper_survives_a_sequence_number_far_ahead():
    """Well-formed samples whose sequence numbers lie far ahead of the trial clock (999,999; 2**40) are counted as
    rejected and skipped at O(1) cost: the network-shaper keeps forwarding the real stream at its rate, with no
    gap, and stays alive (one such sample used to freeze it for the rest of the trial)."""
    sh = _Shaper()
    try:
        rate = 30.0
        t0 = time.time_ns()
        sh.announce(rate, t0)
        period = 1 / rate
        sent, forged = [], [999_999, 2**40, 2**52]
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            k = int((time.time_ns() - t0) / 1e9 / period)
            if k not in sent:
                sh.pub.put(sh.sample(k))
                sent.append(k)
                if len(sent) == 30:  # a second in: the forgeries, then the real stream goes on
                    for f in forged:
                        sh.pub.put(sh.sample(f))
            time.sleep(period / 4)
        assert sh.wait_for(lambda: set(sent) <= set(sh.forwarded), 5), \
            f"samples after the forgeries were not forwarded: missing {sorted(set(sent) - set(sh.forwarded))[:10]}"
        assert sh.wait_for(lambda: sh.stats.get("rejected_future", 0) >= len(forged), 5), sh.stats
        assert not set(forged) & set(sh.forwarded)
        assert sh.thread.is_alive()
    finally:
        sh.close()


def test_shaper_queue_is_bounded_under_a_flood():
    """A burst faster than the network-shaper decodes fills its queue only up to ``max_queued``: the rest is
    counted (dropped_overflow) and dropped, and the shaper still forwards what comes after the flood."""
    sh = _Shaper(max_queued=20)
    try:
        # a 20 kHz trial half a second old: the flood's sequence numbers are all within its clock's window
        sh.announce(20_000.0, time.time_ns() - 500_000_000)
        flood = [sh.sample(k) for k in range(1, 20_001)]
        for b in flood:
            sh.pub.put(b)
        # every sample is counted once: the probes, which came first, may be counted as received, stale, or as
        # skipped when one arrived before the shaper had taken the trial's start (a CI run: one such probe)
        counted = ("received_psm", "dropped_overflow", "rejected_stale", "skipped_no_trial_psm")
        got = lambda: sum(sh.stats.get(c, 0) for c in counted)  # noqa: E731
        sh.wait_for(lambda: got() >= len(flood) + sh.probes, 15)
        assert sh.stats.get("dropped_overflow", 0) > 0, f"no overflow counted: {sh.stats}"
        assert got() == len(flood) + sh.probes, sh.stats
        before = len(sh.forwarded)
        sh.pub.put(sh.sample(20_001))
        assert sh.wait_for(lambda: len(sh.forwarded) > before, 5), "the shaper stopped forwarding after the flood"
        assert sh.thread.is_alive()
    finally:
        sh.close()


def test_rows_whose_rotation_is_not_one_are_refused_and_counted_by_the_estimator(tmp_path):
    """A hostile console and robot (this test, on the estimator's own keys) send well-formed rows — finite, so the
    wire takes them — whose rotation blocks are zeros, scaled or not orthonormal: the running estimator refuses each
    from the orientation and jaw and counts it (``rejected_rotation`` in its stats), and keeps publishing valid
    estimates of both instruments (unit quaternions, finite) every tick."""
    from tikf.data.source import select_trial

    p = Pipeline(tmp_path, SESSION)
    estimates: dict[int, wire.Estimate] = {}

    def on_estimate(smp):
        e = wire.decode(wire.Estimate, smp.payload.to_bytes(), SESSION)  # validated: unit quaternions, finite
        estimates.setdefault(e.step, e)

    rate, n = 30.0, 150
    kin = select_trial(duration_s=n / rate).kin
    try:
        p.start("router", "router", rt=False)
        p.start("patient-estimator", "patient-estimator", rt=False)
        p.open()
        p.subscribe(wire.ESTIMATE, on_estimate)
        p.wait_alive(["patient-estimator"])
        pubs = {k: p.s.declare_publisher(wire.key(SESSION, k), congestion_control=zenoh.CongestionControl.BLOCK)
                for k in (wire.CONTROL, wire.MTM_RAW, wire.PSM_NET)}
        start = time.time_ns() + 1_500_000_000
        pubs[wire.CONTROL].put(wire.encode(wire.TrialControl(
            session=SESSION, event="start", trial="hostile", rate_hz=rate, n_samples=n, start_time_ns=start,
            publish_time_ns=time.time_ns(), initial_mtm=kin[0, :38].tolist(), initial_psm=kin[0, 38:].tolist())))
        bad_mtm = bad_psm = 0
        for k in range(1, n):
            time.sleep(max(0.0, (start + k * 1e9 / rate - time.time_ns()) / 1e9))
            m, z = kin[k, :38].copy(), kin[k, 38:].copy()
            if k % 10 == 0:
                m[3:12] = 0.0  # mtm_left's rotation: zeros
                bad_mtm += 1
            elif k % 10 == 5:
                m[22:31] *= 1.5  # mtm_right's: scaled
                bad_mtm += 1
            if k % 7 == 0:
                z[22:31] = [1.0, 0.3, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]  # psm_right's: not orthonormal
                bad_psm += 1
            now = time.time_ns()
            pubs[wire.MTM_RAW].put(wire.encode(wire.MtmSample(session=SESSION, seq=k, sample_time_ns=0,
                                                              publish_time_ns=now, mtm=m.tolist())))
            pubs[wire.PSM_NET].put(wire.encode(wire.PsmSample(session=SESSION, seq=k, command_seq=k, sample_time_ns=0,
                                                              publish_time_ns=now, psm=z.tolist())))
        until(lambda: p.counters("patient-estimator").get("rejected_rotation", 0) == bad_mtm + bad_psm, 10,
              f"rejected_rotation {p.counters('patient-estimator').get('rejected_rotation')}, sent "
              f"{bad_mtm} + {bad_psm}")
        until(lambda: len(estimates) >= n - 1, 5, f"{len(estimates)} estimates")
        p.check()
        counters = p.counters("patient-estimator")
    finally:
        p.close()
    assert counters["received_psm"] == counters["received_mtm"] == n - 1 and "nonfinite_estimates" not in counters
    assert all(set(e.instruments) == {"right", "left"} for e in estimates.values())
    assert all(e.instruments[s].quat is not None and e.instruments[s].jaw is not None
               for e in estimates.values() for s in ("right", "left") if not e.flags & wire.NO_DATA)
