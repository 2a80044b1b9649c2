"""What every service needs around its own logic: a session, a clean stop, counters, statistics with a heartbeat
of the service's loop, a liveliness token, rate-limited logging, a plausibility check of every message's publish
time against this host's clock, and a fixed-rate loop that a test drives with a fake clock."""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from collections import Counter
from collections.abc import Callable

import numpy as np

from tikf.errors import TikfError
from tikf_services import wire
from tikf_services.config import ServiceConfig, to_zenoh

log = logging.getLogger("tikf")


def setup_logging(level: str = "info") -> None:
    logging.basicConfig(level=getattr(logging, level.upper()), format="%(asctime)s %(name)s %(levelname)s %(message)s")



def _process() -> dict[str, float]:
    """This process's CPU seconds (user + system) and resident memory in bytes (Linux' /proc; absent elsewhere),
    published in each service's stats for the monitor's /metrics."""
    out = {"process_cpu_seconds": time.process_time()}
    try:
        with open("/proc/self/statm", "rb") as f:
            out["process_resident_memory_bytes"] = float(int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE"))
    except (OSError, ValueError, IndexError):
        pass
    return out

class Stopper:
    """SIGTERM/SIGINT set an event; loops wait on it (``while not stop.wait(period)``)."""

    def __init__(self, install: bool = True):
        self.event = threading.Event()
        if install and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                signal.signal(sig, self._handle)

    def _handle(self, signum, _frame):
        self.event.set()

    def set(self) -> None:
        self.event.set()

    def is_set(self) -> bool:
        return self.event.is_set()

    def wait(self, timeout: float) -> bool:
        return self.event.wait(timeout)


class Counters:
    """Thread-safe named counters (received, published, rejected_<reason>, late, …)."""

    def __init__(self):
        self._c: Counter = Counter()
        self._t: Counter = Counter()  # since the current trial started
        self._lock = threading.Lock()

    def inc(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._c[name] += n
            self._t[name] += n

    def new_trial(self) -> None:
        with self._lock:
            self._t.clear()

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._c)

    def trial_snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._t)

    def __getitem__(self, name: str) -> int:
        with self._lock:
            return self._c[name]


class Seen:
    """Which sequence numbers of one stream arrived, over the newest ``window`` of them: O(1) per message and a
    memory fixed by the window, whatever numbers come (a ring holding the number last seen in each slot)."""

    def __init__(self, window: int):
        self.ring = np.full(window, -1, np.int64)

    def add(self, seq: int) -> bool:
        """Mark ``seq``; False when it had already come."""
        i = seq % self.ring.size
        if self.ring[i] == seq:
            return False
        self.ring[i] = seq
        return True


class RateLimitedLog:
    """At most one message per key per ``period_s``; says how many were suppressed."""

    def __init__(self, period_s: float = 5.0):
        self.period_s = period_s
        self._last: dict[str, float] = {}
        self._suppressed: Counter = Counter()
        self._lock = threading.Lock()

    def warning(self, key: str, msg: str) -> None:
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(key, -1e9) < self.period_s:
                self._suppressed[key] += 1
                return
            n = self._suppressed.pop(key, 0)
            self._last[key] = now
        log.warning("%s%s", msg, f" ({n} similar suppressed)" if n else "")


def open_session(cfg: ServiceConfig, stop: Stopper | None = None):
    """Open the Zenoh session, retrying the router for ``connect_timeout_s`` (it may start after us)."""
    import zenoh

    if cfg.cpus:
        log.info("pinned to %s", set_affinity(cfg.cpus))  # before Zenoh starts its threads: they inherit it
    deadline = time.monotonic() + cfg.connect_timeout_s
    while True:
        try:
            return zenoh.open(to_zenoh(cfg))
        except zenoh.ZError as e:
            if time.monotonic() >= deadline or (stop is not None and stop.is_set()):
                raise TikfError(f"cannot open a Zenoh session (mode {cfg.mode}, connect {cfg.connect}, "
                                f"listen {cfg.listen}): {e}") from None
            time.sleep(0.2)


def publisher(session, key: str, cls: type, **opts):
    """``session.declare_publisher(key, **opts)`` whose puts carry :func:`wire.encoding` of ``cls`` (msgpack, the
    message type and its schema version), so that an outside subscriber knows what it got."""
    import zenoh

    return session.declare_publisher(key, encoding=zenoh.Encoding(wire.encoding(cls)), **opts)


def set_affinity(cpus: list[int]) -> str:
    """Pin the calling thread, and the threads it starts from now on, to ``cpus`` (empty: leave it alone).
    Returns what was done; a CPU this process may not use is a TikfError naming the flag (nothing changed)."""
    if not cpus:
        return "any CPU"
    want, before = set(cpus), os.sched_getaffinity(0)
    try:
        os.sched_setaffinity(0, want)
        got = os.sched_getaffinity(0)
    except OSError:  # none of them exists or is allowed here (a container's cpuset, say)
        got = set()
    if got != want:  # the kernel keeps only the allowed ones
        os.sched_setaffinity(0, before)
        n = os.cpu_count() or 1
        raise TikfError(f"--cpus {','.join(map(str, cpus))}: CPU {','.join(map(str, sorted(want - got)))} is not "
                        f"available to this process (this machine has CPUs 0–{n - 1}; a container's cpuset may "
                        "allow fewer)")
    return f"CPUs {','.join(map(str, sorted(want)))}"


def set_realtime(priority: int) -> str:
    """Put the calling thread (only it: call after the Zenoh session exists, or its threads inherit the policy)
    under SCHED_FIFO at ``priority``; 0 leaves it alone. Returns what was done; a refusal is a TikfError."""
    if priority <= 0:
        return "normal scheduling"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError) as e:
        raise TikfError(f"--rt-priority {priority}: cannot switch to SCHED_FIFO ({e.strerror or e}); run as root, "
                        "grant CAP_SYS_NICE (docker: cap_add: [SYS_NICE]) or use --rt-priority 0") from None
    return f"SCHED_FIFO priority {priority}"


IDLE_SLICE_NS = 100_000_000  # a loop waiting longer than this wakes every so often to beat and publish its stats


def alive_services(session, session_name: str, timeout_s: float = 1.0) -> set[str]:
    """The names of the services of ``session_name`` whose liveliness token the network holds now (one
    liveliness query through ``session``, answered within ``timeout_s``)."""
    prefix = wire.key(session_name, wire.ALIVE) + "/"
    return {str(r.ok.key_expr)[len(prefix):] for r in session.liveliness().get(prefix + "*", timeout=timeout_s)
            if r.ok}


def wait_for_services(session, session_name: str, names, timeout_s: float, check: Callable[[], None] | None = None,
                      stop: Stopper | None = None, progress: Callable[[list[str]], None] | None = None) -> float:
    """Wait until every service in ``names`` holds its liveliness token (a service declares it once it is ready:
    its subscriptions made, its kernels compiled); returns the seconds waited. ``check`` runs between polls (to
    fail fast), ``progress(missing)`` with the services still missing, in the order of ``names``; still missing
    after ``timeout_s`` is a TikfError naming them; ``stop`` set: returns at once."""
    t0 = time.monotonic()
    deadline = t0 + timeout_s
    want = set(names)
    while True:
        alive = alive_services(session, session_name)
        if want <= alive or (stop is not None and stop.is_set()):
            return time.monotonic() - t0
        if progress is not None:
            progress([n for n in names if n not in alive])
        if check is not None:
            check()
        if time.monotonic() > deadline:
            raise TikfError(f"services not ready after {timeout_s:g} s: {', '.join(sorted(want - alive))} "
                            f"(no liveliness token in session {session_name})")
        if stop is not None:
            stop.wait(0.1)
        else:
            time.sleep(0.1)


class Service:
    """A service's shared runtime: session, liveliness token, counters, periodic stats, heartbeat.

    The liveliness token says the service is ready: made at once, or with ``ready=False`` by :meth:`ready`, which
    a service calls once its subscriptions exist (so that whoever waits for the token misses none of its input).
    ``max_clock_offset_ms`` (None or 0: off): a decoded message whose ``publish_time_ns`` is further than this from
    this host's wall clock is counted (``rejected_clock``) and skipped by :meth:`decode`."""

    def __init__(self, name: str, cfg: ServiceConfig, stop: Stopper | None = None, session=None,
                 stats_offset_s: float = 0.0, max_clock_offset_ms: float | None = None, ready: bool = True):
        self.name = name
        self.heartbeat = 0  # advanced by the real-time loop (beat), published with the stats
        self.max_clock_offset_ns = int(max_clock_offset_ms * 1e6) if max_clock_offset_ms else 0
        self.cfg = cfg
        self.stop = stop or Stopper()
        self.counters = Counters()
        self.gauges: dict[str, float] = {}
        self.rlog = RateLimitedLog()
        self.session = session if session is not None else open_session(cfg, self.stop)
        self._owns_session = session is None
        self._token = None
        if ready:
            self.ready()
        self._stats_pub = self.publisher(f"{wire.STATS}/{name}")
        self._stats_seq = 0
        # (one process serving many sessions spreads their stats over the period: no burst once a second)
        self._next_stats = time.monotonic() + stats_offset_s
        self.trial, self.run = "", -1
        self._stats_lock = threading.Lock()

    def ready(self) -> None:
        """Declare the liveliness token (once): from now on the service takes its input."""
        if self._token is None:
            self._token = self.session.liveliness().declare_token(self.key(f"{wire.ALIVE}/{self.name}"))

    def begin_trial(self, trial: str, run: int) -> None:
        """Count per trial from here (the monitor's accounting uses these counters)."""
        self.trial, self.run = trial, run
        self.counters.new_trial()
        self.maybe_publish_stats(force=True)

    def key(self, stream: str) -> str:
        return wire.key(self.cfg.session, stream)

    def publisher(self, stream: str, **opts):
        """A publisher on this session's ``stream`` whose puts carry the encoding of its message type."""
        return publisher(self.session, self.key(stream), wire.message_of(stream), **opts)

    def beat(self) -> None:
        """One more iteration of the real-time loop (the monitor tells a stuck loop by a heartbeat that stands)."""
        self.heartbeat += 1

    def idle(self) -> None:
        """What a loop does while it waits: beat and publish the stats when due."""
        self.heartbeat += 1
        self.maybe_publish_stats()

    def wait(self, seconds: float) -> bool:
        """Wait ``seconds`` (True when stopped meanwhile), beating and publishing the stats on the way."""
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            if self.stop.wait(min(left, IDLE_SLICE_NS / 1e9)):
                return True
            self.idle()
        return self.stop.is_set()

    def reject(self, reason: str, where: str, detail: str = "") -> None:
        """Count a bad message by reason and log it at a limited rate."""
        self.counters.inc(f"rejected_{reason}")
        self.rlog.warning(f"{where}:{reason}", f"{self.name}: rejected a message on {where}: {reason} {detail}")

    def decode(self, cls, sample, where: str):
        """Decode a Zenoh sample as ``cls`` or count the rejection and return None."""
        try:
            payload = sample.payload.to_bytes()
        except Exception:  # a payload that cannot be read as bytes
            self.reject("not_msgpack", where)
            return None
        try:
            msg = wire.decode(cls, payload, self.cfg.session)
        except wire.WireError as e:
            self.reject(e.reason, where, str(e))
            return None
        if self.max_clock_offset_ns:
            off = msg.publish_time_ns - time.time_ns()
            if abs(off) > self.max_clock_offset_ns:
                self.reject("clock", where, f"published {off / 1e9:+.3f} s from this host's clock")
                return None
        return msg

    def stats_due(self) -> bool:
        """True when the next :meth:`maybe_publish_stats` will publish (refresh costly gauges only then)."""
        return time.monotonic() >= self._next_stats

    def maybe_publish_stats(self, force: bool = False) -> None:
        """Publish the stats when they are due (every ``stats_period_s``, on a fixed phase) or when forced."""
        now = time.monotonic()
        if not force:
            if now < self._next_stats:
                return
            period = self.cfg.stats_period_s
            self._next_stats += period * max(1, int((now - self._next_stats) // period) + 1)
        with self._stats_lock:
            msg = wire.ServiceStats(session=self.cfg.session, service=self.name, pid=os.getpid(),
                                    publish_time_ns=time.time_ns(), counters=self.counters.snapshot(),
                                    gauges={**{k: float(v) for k, v in dict(self.gauges).items()}, **_process()},
                                    trial=self.trial,
                                    run=self.run, trial_counters=self.counters.trial_snapshot(),
                                    heartbeat=self.heartbeat, seq=self._stats_seq)
            self._stats_seq += 1
            self._stats_pub.put(wire.encode(msg))

    def close(self) -> None:
        try:
            self.maybe_publish_stats(force=True)
        except Exception:  # the session may already be gone
            pass
        for obj in (self._token, self._stats_pub):
            if obj is None:
                continue
            try:
                obj.undeclare()
            except Exception:
                pass
        if self._owns_session:
            self.session.close()


class WakeLateness:
    """How late this thread's timed waits return, learnt as they happen (a running mean, between 0 and
    ``cap_ns``): a loop waits until ``due - ns`` and spends the rest on the clock, so its releases are on time
    while the spin stays as short as the wake-ups' scatter (a timer wake-up comes ~0.2 ms late on a VM)."""

    def __init__(self, cap_ns: int, gain: float = 0.125):
        self.cap_ns, self.gain = int(cap_ns), gain
        self.ns = 0

    def observe(self, late_ns: int) -> None:
        """A timed wait meant to end at some time ended ``late_ns`` after it (negative: before)."""
        self.ns = int(min(self.cap_ns, max(0, self.ns + self.gain * (late_ns - self.ns))))


def ticks_to_skip(late_ns: int, period_ns: int, catch_up_ns: int = 0) -> int:
    """How many ticks a loop running ``late_ns`` behind skips: none while it is at most one period (or at most
    ``catch_up_ns``) late — those ticks run at once, late — otherwise every whole period it is behind."""
    return int(late_ns // period_ns) if late_ns > period_ns and late_ns > catch_up_ns else 0


def run_fixed_rate(period_ns: int, on_tick: Callable[[int, int, int], None], should_stop: Callable[[], bool],
                   clock: Callable[[], int] = time.monotonic_ns,
                   sleep_until: Callable[[int], None] | None = None, t0_ns: int | None = None,
                   max_ticks: int | None = None, catch_up_ns: int = 0,
                   idle: Callable[[], None] | None = None) -> dict:
    """Call ``on_tick(k, due_ns, late_ns)`` at ``t0 + k·period`` on a monotonic clock, without drift.

    A tick that starts more than one period late, and more than ``catch_up_ns`` late, skips ahead to the
    current period (the skipped ticks are counted), so a long stall never makes the loop run in a burst; up to
    ``catch_up_ns`` late, the ticks run at once, each told its lateness (a short stall loses nothing).
    A wait longer than IDLE_SLICE_NS (a trial announced ahead) is cut into slices: ``idle()`` runs between them
    and ``should_stop()`` ends the wait. Returns counters."""
    if sleep_until is None:
        def sleep_until(due):
            while (d := due - clock()) > 0:
                if d <= IDLE_SLICE_NS:
                    time.sleep(d / 1e9)
                    return
                time.sleep(IDLE_SLICE_NS / 1e9)
                if idle is not None:
                    idle()
                if should_stop():
                    return
    t0 = clock() if t0_ns is None else t0_ns
    k = 0
    stats = {"ticks": 0, "skipped": 0, "late_1ms": 0}
    while not should_stop() and (max_ticks is None or stats["ticks"] < max_ticks):
        due = t0 + k * period_ns
        now = clock()
        if now < due:
            sleep_until(due)
            now = clock()
            if now < due and should_stop():  # the wait was cut short
                break
        late = now - due
        jump = ticks_to_skip(late, period_ns, catch_up_ns)
        if jump:
            stats["skipped"] += jump
            k += jump
            due = t0 + k * period_ns
            late = now - due
        if late > 1_000_000:
            stats["late_1ms"] += 1
        on_tick(k, due, late)
        stats["ticks"] += 1
        k += 1
    return stats
