"""The patient-robot as a real process on a real router: it executes the newest command the forward link delivered
(an older late one ignored, none new: hold), echoes it in every PSM sample, publishes the truth, and refuses
commands whose sequence numbers cannot be."""

from __future__ import annotations

import threading
import time

import numpy as np
from procs import Pipeline, until

from tikf.data.source import select_trial
from tikf_services import wire

S = "rb"
RATE = 30.0


def test_robot_executes_the_newest_command_and_echoes_it(tmp_path):
    """Commands 0–9 in time, then 14 before 12 and 13 (late), then none for a while, then a command 10**9 ahead and
    one far behind: every sample's echo is the newest command received by its tick (12 and 13 are never executed),
    it holds 14 through the gap, the truth is the recording at the echo and at the tick, and the implausible
    command is counted, never executed."""
    p = Pipeline(tmp_path, S)
    p.start("router", "router", rt=False)
    p.start("robot", "patient-robot", "--duration-s", "3", "--stats-period-s", "0.2", rt=False)
    p.open()
    s = p.s
    trial = select_trial(None, "Suturing", None, 1000, 3.0, None)  # what the robot loads by default
    got: dict[int, tuple] = {}
    stats: dict = {}
    up = threading.Event()
    lock = threading.Lock()

    def on_stats(smp):
        stats.update(wire.decode(wire.ServiceStats, smp.payload.to_bytes()).trial_counters)
        up.set()

    def on_psm(smp):
        m = wire.decode(wire.PsmSample, smp.payload.to_bytes())
        with lock:
            row = got.setdefault(m.seq, [m.command_seq, None, None])
            row[0], row[1] = m.command_seq, m.psm

    def on_truth(smp):
        m = wire.decode(wire.Truth, smp.payload.to_bytes())
        with lock:
            got.setdefault(m.seq, [m.command_seq, None, None])[2] = (m.command_seq, m.psm, m.psm_commanded)

    subs = [s.declare_subscriber(wire.key(S, wire.PSM_RAW), on_psm), s.declare_subscriber(wire.key(S, wire.TRUTH),
                                                                                          on_truth),
            s.declare_subscriber(wire.key(S, f"{wire.STATS}/patient-robot"), on_stats)]
    try:
        assert up.wait(20), "the robot never came up"
        ctl = s.declare_publisher(wire.key(S, wire.CONTROL))
        cmd = s.declare_publisher(wire.key(S, wire.MTM_NET))
        start = time.time_ns() + 300_000_000
        ctl.put(wire.encode(wire.TrialControl(
            session=S, event="start", trial=trial.name, rate_hz=RATE, n_samples=len(trial), start_time_ns=start,
            publish_time_ns=time.time_ns(), initial_mtm=trial.kin[0, :38].tolist(),
            initial_psm=trial.kin[0, 38:].tolist())))
        period = 1 / RATE

        def send(seq):
            row = trial.kin[min(seq, len(trial) - 1), :38].tolist()
            cmd.put(wire.encode(wire.MtmSample(session=S, seq=seq, sample_time_ns=0, publish_time_ns=time.time_ns(),
                                               mtm=row)))

        def at(k):  # just after sample instant k, before the robot's tick (phase 0.1)
            time.sleep(max(0.0, (start + k * period * 1e9) / 1e9 - time.time() + 0.001))

        for k in range(10):
            at(k)
            send(k)
        at(14)
        send(14)  # 10–13 not yet: the newest is 14 …
        at(16)
        send(12)  # … and 12, 13 arrive late: ignored
        send(13)
        at(40)
        send(10**9)  # implausible: far ahead of the robot's tick
        send(2)  # far behind the one in force
        send(50)  # 10 ticks ahead of the robot: within its window, executed at once

        def settled() -> bool:  # ticks 0–44 reported, and the robot's counters show what it refused
            with lock:
                have = all(k in got and None not in got[k][1:] for k in range(45))
            return have and stats.get("rejected_future", 0) >= 1 and stats.get("superseded_mtm", 0) >= 3

        until(settled, 10, "the robot's ticks 0-44 and its counters")
    finally:
        for x in subs:
            x.undeclare()
        p.close()
    with lock:
        rows = {k: v for k, v in got.items() if v[1] is not None and v[2] is not None}
    assert set(range(0, 45)) <= set(rows), sorted(set(range(45)) - set(rows))
    echo = {k: rows[k][0] for k in rows}
    ks = sorted(echo)
    assert all(echo[a] <= echo[b] for a, b in zip(ks, ks[1:], strict=False))  # never back to an older command
    for k in range(1, 10):  # each command by its tick, or the next (the local hops take ~1 ms of the 3.3)
        assert echo[k] in (k - 1, k)
    assert all(echo[k] == 9 for k in range(10, 14))  # hold the last while none arrives
    assert all(echo[k] == 14 for k in range(15, 40))  # 12 and 13 came late: never executed
    assert echo[42] == 50  # the window allows commands somewhat ahead
    assert 12 not in echo.values() and 13 not in echo.values() and 10**9 not in echo.values()
    kin = np.asarray(trial.kin)
    for k, (c, psm, (tc, tpsm, tcmd)) in rows.items():
        assert tc == c and psm == tpsm == kin[c, 38:].tolist() and tcmd == kin[k, 38:].tolist()
    assert stats.get("rejected_future", 0) >= 1 and stats.get("superseded_mtm", 0) >= 3
