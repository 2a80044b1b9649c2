"""Well-formed forgeries of every message type on the insecure pipeline (router + the five services as processes):
one packet must not freeze, end or falsify a session.

What is sent, in a burst in the middle of a 40-s trial: on every sample stream (``mtm/raw``, ``psm/raw``,
``mtm/net``, ``psm/net``, ``truth``) a sequence number 10 s ahead of the trial clock, one beyond the trial, one 18 s
behind, a repeat of one that was delivered, and two with a publish time a year ahead and a year behind; estimates 10 s
ahead, beyond the trial, 18 s behind, repeated and with those publish times; an ``end`` of the running trial; starts
of another trial and stats and a ``shaper/set``, each with an absurd publish time. Every one can be told from the
genuine stream by an O(1) check at each service that receives it.

What is NOT sent, because on an insecure router it cannot be told from the genuine message: a sample or an estimate
with a plausible sequence number and publish time that comes before the genuine one (for the next few ticks, say) —
the receiver takes it and counts the genuine one as a duplicate; a plausible late arrival of a packet the link lost;
a start of a new trial or a new run (a restarted console sends one); stats of a service with plausible counters and
heartbeat (they would mask a stuck service or skew the accounting until its next stats); a ``shaper/set`` (the
operator's). On the insecure pipeline anyone on the router may publish anything; that is what the secured pipeline
(mutual TLS and the default-deny ACL, ``tests/pipeline/test_security.py``: a wrong-role certificate reaches no one)
is for.
"""

from __future__ import annotations

import json
import threading
import time
from collections import Counter

import zenoh
from procs import Pipeline, replay_fit, until

from tikf_services import wire

SESSION = "fg"
TRIAL_S = 40
AT_S = 20  # the forgeries come at this point of the trial
RATE = 30.0
YEAR_NS = 365 * 86_400 * 10**9
ZERO = [0.0] * 3

# what each service counts for them (counter deltas), and the monitor's refusals by stream:reason
EXPECTED = {
    "network-shaper": {"rejected_future": 4, "rejected_stale": 2, "rejected_clock": 7},
    "patient-estimator": {"rejected_future_mtm": 2, "rejected_stale_mtm": 1, "rejected_duplicate_mtm": 1,
                          "rejected_future_psm": 2, "rejected_stale_psm": 1, "rejected_duplicate_psm": 2,
                          "rejected_clock": 6},
    "patient-robot": {"rejected_future": 2, "rejected_stale_mtm": 1, "rejected_duplicate_mtm": 2,
                      "rejected_clock": 4},
}
MONITOR = {f"{s}:{r}": n for s in (wire.TRUTH, wire.PSM_NET, wire.MTM_NET, wire.ESTIMATE)
           for r, n in (("future", 1), ("beyond_trial", 1), ("stale", 1), ("clock", 2),
                        ("duplicate", 2 if s in (wire.PSM_NET, wire.MTM_NET) else 1))}
MONITOR |= {"control:early_end": 1, "control:clock": 2, "stats:clock": 1}
# the raw repeats the shaper forwards (it is the network: it does not drop copies) reach the receivers as duplicates


class Watch:
    """What the test sees of the genuine streams: the trial, the sequence numbers delivered, estimate arrivals."""

    def __init__(self, p: Pipeline):
        self.start: wire.TrialControl | None = None
        self.seen: dict[str, set[int]] = {k: set() for k in (wire.MTM_NET, wire.PSM_NET, wire.TRUTH, wire.ESTIMATE)}
        self.arrivals: list[float] = []
        self.lock = threading.Lock()
        cls = {wire.MTM_NET: wire.MtmSample, wire.PSM_NET: wire.PsmSample, wire.TRUTH: wire.Truth,
               wire.ESTIMATE: wire.Estimate}
        for stream, model in cls.items():
            p.subscribe(stream, self._on(stream, model))
        p.subscribe(wire.CONTROL, self._on_control)

    def _on(self, stream, model):
        def cb(smp):
            m = wire.decode(model, smp.payload.to_bytes())
            if stream == wire.ESTIMATE and m.instruments["right"].pos == [1.0] * 3:
                return  # one of ours
            with self.lock:
                self.seen[stream].add(m.step if stream == wire.ESTIMATE else m.seq)
                if stream == wire.ESTIMATE:
                    self.arrivals.append(time.monotonic())
        return cb

    def _on_control(self, smp):
        m = wire.decode(wire.TrialControl, smp.payload.to_bytes())
        if m.event == "start" and self.start is None:
            self.start = m

    def clock(self) -> int:
        return int((time.time_ns() - self.start.start_time_ns) * RATE / 1e9)

    def delivered(self, stream: str, skip: int) -> int:
        """A recent sequence number delivered on ``stream`` (the ``skip``-th newest)."""
        with self.lock:
            return sorted(self.seen[stream])[-3 - skip]


def forgeries(w: Watch) -> list[tuple[str, bytes]]:
    """(stream, payload) of every forgery, made from the trial as it stands."""
    k, now, t = w.clock(), time.time_ns(), w.start
    n = t.n_samples
    row = [0.5] * 38
    seqs = [("ahead", k + 300, now), ("beyond", n + 10**5, now), ("behind", k - 540, now),
            ("future", k + 5, now + YEAR_NS), ("past", k + 5, now - YEAR_NS)]
    out = []

    def sample(stream, seq, pub):
        common = dict(session=SESSION, seq=seq, sample_time_ns=0, publish_time_ns=pub)
        if stream in (wire.MTM_RAW, wire.MTM_NET):
            return wire.MtmSample(**common, mtm=row)
        if stream == wire.TRUTH:
            return wire.Truth(**common, command_seq=seq, psm=row, psm_commanded=row)
        return wire.PsmSample(**common, command_seq=seq, psm=row)

    repeats = {wire.MTM_RAW: w.delivered(wire.MTM_NET, 1), wire.PSM_RAW: w.delivered(wire.PSM_NET, 1),
               wire.MTM_NET: w.delivered(wire.MTM_NET, 0), wire.PSM_NET: w.delivered(wire.PSM_NET, 0),
               wire.TRUTH: w.delivered(wire.TRUTH, 0)}
    for stream, rep in repeats.items():
        out += [(stream, wire.encode(sample(stream, seq, pub))) for _, seq, pub in seqs + [("repeat", rep, now)]]
    for _, step, pub in seqs + [("repeat", w.delivered(wire.ESTIMATE, 0), now)]:
        out.append((wire.ESTIMATE, wire.encode(wire.Estimate(
            session=SESSION, seq=0, step=step, sample_time_ns=0, publish_time_ns=pub, filter="tikf",
            instruments={"right": wire.InstrumentEstimate(pos=[1.0] * 3, var=ZERO, commanded_pos=[1.0] * 3,
                                                          commanded_var=ZERO, zoh_pos=ZERO, dr_pos=ZERO)},
            age_ms=0.0, trial=t.trial))))
    out.append((wire.CONTROL, wire.encode(t.model_copy(update={"event": "end", "publish_time_ns": now,
                                                               "initial_mtm": [], "initial_psm": []}))))
    for pub in (now + YEAR_NS, now - YEAR_NS):
        out.append((wire.CONTROL, wire.encode(t.model_copy(update={"trial": "forged", "run": 7, "start_time_ns": now,
                                                                   "publish_time_ns": pub}))))
    out.append((f"{wire.STATS}/patient-estimator", wire.encode(wire.ServiceStats(
        session=SESSION, service="patient-estimator", pid=1, publish_time_ns=now + YEAR_NS,
        counters={"received_psm": 10**6}, heartbeat=1))))
    out.append((wire.SHAPER_SET, wire.encode(wire.ShaperSet(session=SESSION, condition={"loss": 1.0},
                                                            publish_time_ns=now + YEAR_NS))))
    return out


def _deltas(p: Pipeline, before: dict, timeout_s: float = 8.0) -> dict:
    """Each service's counter deltas for the EXPECTED names, once they reach their totals (or the timeout)."""
    deadline = time.monotonic() + timeout_s
    while True:
        got = {svc: {c: p.counters(svc).get(c, 0) - before[svc].get(c, 0) for c in want}
               for svc, want in EXPECTED.items()}
        if got == EXPECTED or time.monotonic() > deadline:
            return got
        time.sleep(0.2)


def test_well_formed_forgeries_are_counted_by_their_receivers_and_change_nothing(tmp_path):
    """During a trial, well-formed forgeries of every message type (see the module's docstring): no service
    freezes (estimates keep coming at ~30 Hz, every heartbeat advances, none is stuck), the trial runs to its last
    sample (the forged end is refused), every forgery is counted by reason by each service that received it, the
    accounting shows them as excess and duplicates (nothing negative), and the accuracy is within 0.5 pp of the
    offline replay of the same trial, seeds and tick phases through the links the run realized (a CI run on a
    saturated machine: transport p99 41 ms, 2.3 pp from the draws)."""
    p = Pipeline(tmp_path, SESSION)
    try:
        p.start("router", "router")
        for name, *args in (("network-shaper",), ("patient-robot", "--duration-s", str(TRIAL_S)),
                            ("patient-estimator",)):
            p.start(name, name, *args)
        p.start("monitor", "monitor", "--no-display", "--report-dir", str(tmp_path), "--exit-after-trials", "1",
                rt=False)
        p.open()
        w = Watch(p)
        p.wait_stats(("network-shaper", "patient-robot", "patient-estimator", "monitor"))
        p.start("surgeon-console", "surgeon-console", "--duration-s", str(TRIAL_S), "--lead-s", "1")
        deadline = time.monotonic() + 60
        while w.start is None or w.clock() < AT_S * RATE:
            assert time.monotonic() < deadline, p.logs()
            time.sleep(0.1)
        before = {svc: p.counters(svc) for svc in (*EXPECTED, "monitor")}
        beats = {svc: p.stats[svc].heartbeat for svc in before}
        sent = forgeries(w)
        pubs = {k: p.s.declare_publisher(wire.key(SESSION, k), congestion_control=zenoh.CongestionControl.BLOCK)
                for k in {k for k, _ in sent}}
        t_forge = time.monotonic()
        for stream, payload in sent:
            pubs[stream].put(payload)
        deltas = _deltas(p, before)
        p.check()
        # each service's next stats (the monitor's may come after the others' deltas: a CI run) show its loop on
        until(lambda: all(p.stats[svc].heartbeat > beats[svc] for svc in beats), 10,
              f"a service's loop stopped (heartbeats before the forgeries: {beats})")
        assert p.wait("monitor", TRIAL_S + 30) == 0, p.logs("monitor")
        report = json.loads((tmp_path / "report.json").read_text())
    finally:
        p.close()
    assert Counter(k for k, _ in sent)[wire.ESTIMATE] == 6
    assert deltas == EXPECTED
    assert report["samples"]["rejected"] == MONITOR
    with w.lock:
        after = [t for t in w.arrivals if t_forge <= t < t_forge + 5]
        gaps = [b - a for a, b in zip(w.arrivals, w.arrivals[1:], strict=False)]
    assert len(after) >= 140 and max(gaps) < 0.3, (len(after), max(gaps))  # ~30 Hz right through
    t = report["trial"]
    assert t["ended"] and t["end_step"] >= t["n_samples"] - 1, t
    assert not any(v["n_stuck"] for v in report["liveliness"].values())
    fb, fw = report["accounting"], report["accounting"]["forward"]
    assert (fb["unaccounted"], fb["excess"], fb["duplicates"]) == (0, 3, 2), fb
    assert (fw["unaccounted"], fw["excess"], fw["duplicates"]) == (0, 1, 2), fw
    from tikf.data.source import select_trial
    from tikf.model import default_model

    replay = replay_fit(tmp_path, select_trial(duration_s=TRIAL_S), default_model())
    assert abs(report["accuracy"]["fit_percent"] - replay) <= 0.5, (report["accuracy"], replay)
