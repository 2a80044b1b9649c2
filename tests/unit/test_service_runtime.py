"""The runtime's heartbeat, its publish-time check and the cut-short waits of the fixed-rate loop, without Zenoh
(a fake session records what the service declares and puts)."""

from __future__ import annotations

import time

from tikf_services import wire
from tikf_services.config import ServiceConfig
from tikf_services.runtime import Service, Stopper, run_fixed_rate

YEAR_NS = 365 * 86_400 * 10**9


class _Fake:
    """A Zenoh session as far as Service uses it: a token, a publisher that keeps what is put."""

    def __init__(self):
        self.put_payloads: list[bytes] = []

    def liveliness(self):
        return self

    def declare_token(self, _key):
        return self

    def declare_publisher(self, _key, **_opts):
        return self

    def put(self, payload):
        self.put_payloads.append(payload)

    def undeclare(self):
        pass


class _Sample:
    def __init__(self, payload: bytes):
        self.payload = self
        self._b = payload

    def to_bytes(self) -> bytes:
        return self._b


def _service(**kw) -> tuple[Service, _Fake]:
    fake = _Fake()
    return Service("patient-robot", ServiceConfig(session="u"), Stopper(install=False), session=fake, **kw), fake


def _psm(pub_ns: int) -> _Sample:
    return _Sample(wire.encode(wire.PsmSample(session="u", seq=1, command_seq=1, sample_time_ns=0,
                                              publish_time_ns=pub_ns, psm=[0.0] * 38)))


def test_a_publish_time_beyond_the_bound_is_counted_and_skipped():
    """With max_clock_offset_ms, decode refuses (rejected_clock) a message published a year ahead or behind this
    host's clock and takes one published now; without it, it takes all three."""
    svc, _ = _service(max_clock_offset_ms=60_000)
    now = time.time_ns()
    assert svc.decode(wire.PsmSample, _psm(now + YEAR_NS), "psm/raw") is None
    assert svc.decode(wire.PsmSample, _psm(now - YEAR_NS), "psm/raw") is None
    assert svc.decode(wire.PsmSample, _psm(now), "psm/raw").seq == 1
    assert svc.counters.snapshot() == {"rejected_clock": 2}
    off, _ = _service()
    assert all(off.decode(wire.PsmSample, _psm(t), "psm/raw") is not None for t in (now + YEAR_NS, now - YEAR_NS))


def test_the_heartbeat_travels_with_the_stats_and_waits_beat():
    """beat() advances the heartbeat the stats carry; wait() beats (and publishes the stats when due) while it
    waits, and returns at once, True, when the service is stopped."""
    svc, fake = _service()
    for _ in range(5):
        svc.beat()
    svc.maybe_publish_stats(force=True)
    assert wire.decode(wire.ServiceStats, fake.put_payloads[-1]).heartbeat == 5
    svc.cfg = svc.cfg.model_copy(update={"stats_period_s": 0.1})
    assert svc.wait(0.35) is False and svc.heartbeat >= 5 + 3
    assert wire.decode(wire.ServiceStats, fake.put_payloads[-1]).heartbeat > 5
    svc.stop.set()
    t = time.monotonic()
    assert svc.wait(10) is True and time.monotonic() - t < 0.5


def test_a_long_wait_for_the_first_tick_idles_and_can_be_cut_short():
    """A fixed-rate loop whose first tick is 10 s away calls idle() every 100 ms meanwhile and, once should_stop()
    says so, returns without running a tick (so a robot waiting for a trial announced far ahead takes the next
    announcement instead of sleeping through it)."""
    idles, ticks = [], []
    t = time.monotonic()
    res = run_fixed_rate(33_000_000, lambda *a: ticks.append(a), lambda: len(idles) >= 3,
                         t0_ns=time.monotonic_ns() + 10**10, idle=lambda: idles.append(time.monotonic()))
    assert ticks == [] and res["ticks"] == 0 and len(idles) == 3
    assert 0.25 < time.monotonic() - t < 1.0
