"""The small costs the real-time design rests on: ``python benchmarks/micro.py``.

- a Zenoh put through a local router, alone (200 µs apart) and in a burst (back to back);
- one full garbage collection of what a service process holds after start (numba, scipy, Zenoh, pydantic);
- one estimator tick in a tight loop (decode two samples, arrays, the compiled tick, encode the estimate), alone and
  with a given estimator of the built-in's cost beside it (``examples/estimators/tikf_again.py``: its per-tick path,
  checks and estimate/given message); alone: ``python benchmarks/micro.py tick``;
- how late a timed wait of 7 ms returns, 30 times a second (what the network-shaper's early wake learns);
- after a killed router restarts, how soon two services' sessions deliver again (tikf's ``reconnect_max_ms``
  against Zenoh's default retry); alone: ``python benchmarks/micro.py reconnect``;
- the monitor's Foxglove views of one tick (a truth and an estimate of both instruments, position, orientation and
  jaw → fifteen Foxglove messages, with --record or --foxglove); alone: ``python benchmarks/micro.py foxglove``.
"""

from __future__ import annotations

import gc
import sys
import time

PAYLOAD = b"x" * 200
TIKF_AGAIN = str(__import__("pathlib").Path(__file__).resolve().parents[1] / "examples/estimators/tikf_again.py") \
    + ":TikfAgain"  # the built-in run again as a given estimator


def put_costs(n: int = 3000) -> dict:
    import zenoh

    from tikf_services.config import ServiceConfig
    from tikf_services.launch import Children, free_port
    from tikf_services.router import RouterConfig
    from tikf_services.runtime import open_session

    ep = f"tcp/127.0.0.1:{free_port()}"
    kids = Children()
    out = {}
    s = s2 = None
    try:
        kids.start("router", "router", RouterConfig(listen=[ep]))
        s = open_session(ServiceConfig(connect=[ep], connect_timeout_s=20))
        s2 = open_session(ServiceConfig(connect=[ep], connect_timeout_s=20))
        sub = s2.declare_subscriber("m/**", zenoh.handlers.FifoChannel(1 << 20))
        pub = s.declare_publisher("m/x", congestion_control=zenoh.CongestionControl.DROP,
                                  priority=zenoh.Priority.REAL_TIME)
        time.sleep(0.5)
        for name, gap in (("lone_put_us", 0.0002), ("burst_put_us", 0.0)):
            tot = 0
            for _ in range(n):
                t = time.perf_counter_ns()
                pub.put(PAYLOAD)
                tot += time.perf_counter_ns() - t
                if gap:
                    time.sleep(gap)
            out[name] = tot / n / 1e3
            time.sleep(0.3)
            while sub.try_recv() is not None:
                pass
        sub.undeclare()
        pub.undeclare()
    finally:
        for x in (s, s2):
            if x is not None:
                x.close()
        kids.stop_all(10.0)
    return out


def gc_pause_ms() -> float:
    import tikf_services.patient_estimator  # noqa: F401  (what a service imports)
    from tikf.data.source import select_trial

    select_trial(duration_s=10)
    t = time.perf_counter()
    gc.collect()
    return (time.perf_counter() - t) * 1e3


def tick_us(n: int = 3000, estimators: tuple[str, ...] = ()) -> float:
    """Wall time per tick (µs) of the estimator's lane over ``n`` ticks, with the given ``estimators`` beside it."""
    import msgpack

    from tikf.data.source import select_trial
    from tikf.estimators import load
    from tikf.model import load_full
    from tikf_services import wire
    from tikf_services.patient_estimator import EstimatorConfig, EstimatorCore, Lane, LocalService

    class Pub:
        def put(self, b):
            pass

    trial = select_trial(duration_s=n / 30 + 5)
    kin, now = trial.kin, time.time_ns()
    cfg, svc = EstimatorConfig(session="s"), LocalService()
    # both instruments, position, orientation, jaw
    core = EstimatorCore(cfg, load_full(None), svc.counters, [load(e) for e in estimators])
    lane = Lane(cfg, svc, core, Pub(), Pub())
    core.on_control(wire.TrialControl(session="s", event="start", trial=trial.name, rate_hz=30.0, n_samples=len(kin),
                                      start_time_ns=now, publish_time_ns=now, initial_mtm=kin[0, :38].tolist(),
                                      initial_psm=kin[0, 38:].tolist()))
    lane.begin()
    msgs = [(msgpack.packb({"v": wire.VERSION, "session": "s", "seq": k, "sample_time_ns": 0, "publish_time_ns": now,
                            "mtm": kin[k, :38].tolist()}),
             msgpack.packb({"v": wire.VERSION, "session": "s", "seq": k, "command_seq": k, "sample_time_ns": 0,
                            "publish_time_ns": now, "psm": kin[k, 38:].tolist()})) for k in range(1, n + 1)]
    t = time.perf_counter()
    for a, b in msgs:
        core.on_sample(0, wire.decode(wire.MtmSample, a, "s"))
        core.on_sample(1, wire.decode(wire.PsmSample, b, "s"))
        lane.tick(time.monotonic_ns())
    return (time.perf_counter() - t) / n * 1e6


def timer_late_us(n: int = 150) -> float:
    """Median lateness of ``threading.Event.wait(7 ms)``, one every 33 ms (an idle machine, as at 30 Hz)."""
    import threading

    import numpy as np

    ev, late = threading.Event(), []
    for _ in range(n):
        t = time.monotonic_ns()
        ev.wait(0.007)
        late.append(time.monotonic_ns() - t - 7_000_000)
        time.sleep(0.026)
    return float(np.median(late)) / 1e3


def foxglove_tick_us(n: int = 3000) -> float:
    """CPU time of FoxgloveView.on for one tick's truth and estimate of both instruments (poses, odometry,
    transforms, the error and the jaw of each)."""
    from tikf_services import wire
    from tikf_services.monitor.foxglove_view import FoxgloveView

    t0, ms = 1_700_000_000 * 10**9, 1_000_000
    view = FoxgloveView("s")
    view.on(wire.TrialControl(session="s", event="start", trial="T", rate_hz=30.0, n_samples=n, start_time_ns=t0,
                              publish_time_ns=t0), t0)
    psm = [0.0] * 38
    for b in (0, 19):
        psm[b + 3], psm[b + 7], psm[b + 11] = 1.0, 1.0, 1.0  # identity rotations
    q, cov = [0.9998, 0.02, 0.0, 0.0], [1e-4, 0.0, 0.0, 0.0, 1e-4, 0.0, 0.0, 0.0, 1e-4]
    q = [c / sum(x * x for x in q) ** 0.5 for c in q]
    ie = wire.InstrumentEstimate(pos=[0.1, 0.2, 0.3], var=[1e-8] * 3, commanded_pos=[0.1, 0.2, 0.3],
                                 commanded_var=[1e-8] * 3, zoh_pos=[0.1, 0.2, 0.3], dr_pos=[0.1, 0.2, 0.3], quat=q,
                                 quat_cov=cov, commanded_quat=q, commanded_quat_cov=cov, zoh_quat=q, dr_quat=q,
                                 jaw=0.1, jaw_var=1e-4, commanded_jaw=0.1, commanded_jaw_var=1e-4, zoh_jaw=0.1,
                                 dr_jaw=0.1)
    msgs = [(wire.Truth(session="s", seq=k, command_seq=k, sample_time_ns=k * ms, publish_time_ns=t0 + k * ms,
                        psm=psm, psm_commanded=psm),
             wire.Estimate(session="s", seq=k, step=k, sample_time_ns=k * ms, publish_time_ns=t0 + k * ms,
                           filter="tikf", instruments={"right": ie, "left": ie}, age_ms=10.0))
            for k in range(n)]
    t = time.process_time()
    for a, b in msgs:
        view.on(a, t0)
        view.on(b, t0)
    return (time.process_time() - t) / n * 1e6


def reconnect_s(reconnect_max_ms: float | None, outage_s: float = 1.0, timeout_s: float = 20.0) -> float:
    """Seconds from a killed router's restart (after ``outage_s``) to the first sample delivered between two client
    sessions of a service's configuration (``reconnect_max_ms``; None: Zenoh's default retry)."""
    import zenoh

    from tikf_services.config import ServiceConfig, to_zenoh
    from tikf_services.launch import Children, free_port
    from tikf_services.router import RouterConfig

    ep = f"tcp/127.0.0.1:{free_port()}"
    kids = Children()
    got: list[float] = []

    def client():
        zc = to_zenoh(ServiceConfig(connect=[ep], **({} if reconnect_max_ms is None else
                                                      {"reconnect_max_ms": reconnect_max_ms})))
        if reconnect_max_ms is None:  # back to Zenoh's own default
            zc.insert_json5("connect/retry", '{"period_init_ms": 1000, "period_max_ms": 4000, '
                                             '"period_increase_factor": 2}')
        return zenoh.open(zc)

    try:
        kids.start("router", "router", RouterConfig(listen=[ep]))
        deadline = time.monotonic() + timeout_s
        a = b = None
        while a is None and time.monotonic() < deadline:
            try:
                a, b = client(), client()
            except zenoh.ZError:
                time.sleep(0.1)
        sub = b.declare_subscriber("bench/reconnect", lambda _s: got.append(time.monotonic()))
        pub = a.declare_publisher("bench/reconnect")
        while not got and time.monotonic() < deadline:
            pub.put(PAYLOAD)
            time.sleep(0.01)
        kids.procs["router"].kill()
        kids.procs["router"].wait()
        time.sleep(outage_s)
        got.clear()
        t0 = time.monotonic()
        kids.start("router-again", "router", RouterConfig(listen=[ep]))
        while not got and time.monotonic() < t0 + timeout_s:
            pub.put(PAYLOAD)
            time.sleep(0.01)
        sub.undeclare()
        a.close()
        b.close()
        return got[0] - t0 if got else float("nan")
    finally:
        kids.stop_all(3.0)


def main() -> int:
    if sys.argv[1:] == ["foxglove"]:
        print(f"foxglove_view_tick_us {foxglove_tick_us():8.2f}")
        return 0
    if sys.argv[1:] == ["tick"]:
        tick_us(300)  # warm
        for _ in range(3):
            alone, given = tick_us(), tick_us(estimators=(TIKF_AGAIN,))
            print(f"estimator_tick_us {alone:8.2f}   with tikf_again beside it {given:8.2f}")
        return 0
    if sys.argv[1:] == ["reconnect"]:  # tikf's reconnect_max_ms default against Zenoh's own retry
        for label, ms in (("tikf (reconnect_max_ms 500)", 500.0), ("Zenoh default (1 s, doubling to 4 s)", None)):
            runs = [reconnect_s(ms) for _ in range(3)]
            print(f"router restarted after a 1-s outage, first delivery: {label}: "
                  + ", ".join(f"{r:.2f}" for r in runs) + " s")
        return 0
    res = {**put_costs(), "full_gc_ms": gc_pause_ms(), "estimator_tick_us": tick_us(),
           "estimator_tick_with_given_us": tick_us(estimators=(TIKF_AGAIN,)),
           "timer_wake_late_us": timer_late_us(), "foxglove_view_tick_us": foxglove_tick_us()}
    print(f"micro costs — {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")
    for k, v in res.items():
        print(f"  {k:<20} {v:8.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
