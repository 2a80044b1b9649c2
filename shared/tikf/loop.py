"""The two-way teleoperation loop as it physically is, offline (no Zenoh).

```
surgeon side                    forward link (commands)                    patient side
master (local) ─ command i at i·dt ─▶ delay, jitter, loss, reorder ─▶ robot: at each tick executes the NEWEST
estimator + display                                                         command received (by sequence
      ▲                                                                     number; an older late one is
      └─ PSM sample j: its own tick j and c_j, the command in force ◀─ backward link (delay, jitter, loss)
```

Times are ticks of the trial's period dt: command i leaves at i·dt; the robot ticks at (k + robot_phase)·dt; the
estimator ticks at (k + tick_phase)·dt. The truth is where the instrument actually is: for a recorded trial the
recording is what the robot does when every command arrives at once (PSM ≈ f(master) at zero lag), so at robot
tick k it is at the recorded PSM at c_k, the command in force: ``truth_now[k] = Z[c_k]``; once the commands
already sent are executed it will be at ``truth_commanded[k] = Z[k]``. The paper's experiment is the special case
of a perfect forward link (c_k = k).

With both phases 0 (the default, "honest" scoring) the estimate published at tick k is judged against where the
instrument is at that instant, and any delay costs: a packet is usable at the first tick at or after its arrival.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tikf.network import Condition, LinkModel, delivery_ticks, paper_index_events, run_seed

PROFILES = ("paper", "two-way")


def lag_ticks(delay_ns: np.ndarray, dt_ns: int, phase: float = 0.0) -> np.ndarray:
    """Ticks between a packet's send tick and the first tick (at ``phase`` of a period) at or after its arrival."""
    return np.maximum(0, np.ceil(delay_ns / dt_ns - phase - 1e-12)).astype(np.int64)


def commands_in_force(delay_ns: np.ndarray, lost: np.ndarray, dt_ns: int, robot_phase: float = 0.0) -> np.ndarray:
    """c_k, the command the robot executes at its tick k: the newest (by sequence number) received by then;
    command 0 (the trial's initial state) is in force from the start; a lost command never arrives."""
    N = delay_ns.shape[0]
    i = np.arange(N, dtype=np.int64)
    arrive = i + lag_ticks(delay_ns, dt_ns, robot_phase)
    ok = ~np.asarray(lost, bool) & (arrive < N)
    newest = np.full(N, -1, np.int64)
    np.maximum.at(newest, arrive[ok], i[ok])
    newest[0] = max(newest[0], 0)
    return np.maximum.accumulate(newest)


@dataclass(frozen=True)
class LoopRun:
    """One trial through the loop: the command in force at each robot tick, and the PSM samples that reach the
    estimator — own tick ``z_seq``, echo ``z_echo`` (= c at that tick), arrival tick ``z_tick`` (sorted by tick)."""

    in_force: np.ndarray
    z_seq: np.ndarray
    z_echo: np.ndarray
    z_tick: np.ndarray
    forward_lost: float  # the share of commands lost on the forward link (0 on a perfect one)
    backward_lost: float

    def truth_now(self, Z: np.ndarray) -> np.ndarray:
        return Z[self.in_force]


def realized_in_force(in_force, N: int) -> np.ndarray:
    """The commands in force a live robot reported per tick (``-1`` where a tick was not seen: the command before it
    holds), checked: N ticks, each command already sent (c_k ≤ k) and never older than the one before."""
    c = np.asarray(in_force, dtype=np.int64).copy()
    if c.shape != (N,):
        raise ValueError(f"in_force: {c.shape[0] if c.ndim == 1 else c.shape} ticks for a trial of {N}")
    c[0] = max(c[0], 0)
    c = np.maximum.accumulate(c)  # a tick not seen (-1) holds the command before it
    if np.any(c > np.arange(N)):
        raise ValueError("in_force: a command in force before it was sent")
    return c


def realized_deliveries(arrival_ns: np.ndarray, N: int, dt_ns: int, tick_phase: float,
                        tick_ns: np.ndarray | None = None,
                        newest: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Events (sample, tick) as :func:`tikf.network.delivery_ticks` gives them, from each sample's realized
    arrival as an observer beside the estimator saw it (ns after the start, −1 never): sample j is used at the
    first tick k ≥ j that ran at or after its arrival — tick k ran at ``tick_ns[k]`` (−1 or absent: on time,
    (k + tick_phase)·dt). ``newest`` (the newest sample the estimator held at each tick, −1 unknown) settles what
    the observer's clock cannot: a sample newer than it was not there yet, and one that arrived (in the observer's
    order, which the stream keeps) no later than it was."""
    nominal = np.ceil((np.arange(N) + tick_phase) * dt_ns).astype(np.int64)
    t = nominal if tick_ns is None else np.asarray(tick_ns, dtype=np.int64)
    if t.shape != (N,):
        raise ValueError(f"tick_ns: {t.shape} tick times for a trial of {N}")
    t = np.maximum.accumulate(np.where(t < 0, nominal, t))  # ticks run in order
    j = np.arange(N, dtype=np.int64)
    arrived = arrival_ns >= 0
    tick = np.maximum(j, np.searchsorted(t, arrival_ns, side="left"))  # the observer's clock
    if newest is not None:
        nw = np.asarray(newest, dtype=np.int64)
        if nw.shape != (N,):
            raise ValueError(f"newest: {nw.shape} ticks for a trial of {N}")
        nw = np.maximum.accumulate(np.minimum(nw, j))  # held is a lower bound; never a sample from the future
        pos = np.full(N, -1, np.int64)  # each sample's place in the arrival order
        got = np.flatnonzero(arrived)
        pos[got[np.lexsort((got, arrival_ns[got]))]] = np.arange(got.size)
        P = np.maximum.accumulate(np.where(nw >= 0, pos[np.maximum(nw, 0)], -1))
        by_order = np.searchsorted(P, pos, side="left")  # first tick whose newest came no earlier than j
        after_newest = np.searchsorted(nw, j, side="right")  # first tick whose newest is beyond j
        tick = np.maximum(j, np.minimum(by_order, np.maximum(tick, after_newest)))
    sel = np.flatnonzero(arrived & (tick < N))
    order = np.lexsort((arrival_ns[sel], tick[sel]))
    return sel[order].astype(np.int64), tick[sel][order].astype(np.int64)


def simulate(N: int, dt_ns: int, condition: Condition, seeds: tuple[int, int], profile: str = "two-way",
             schedule: str = "packet", tick_phase: float = 0.0, robot_phase: float = 0.0,
             latency_ns: tuple[int, int] = (0, 0), forward: Condition | None = None,
             in_force: np.ndarray | None = None, arrival_ns: np.ndarray | None = None,
             tick_ns: np.ndarray | None = None, newest: np.ndarray | None = None) -> LoopRun:
    """Draw one run of the loop: the backward link with ``seeds[0]``, the forward one with ``seeds[1]`` (both with
    ``condition``, or the forward one with ``forward`` when given; the ``paper`` profile keeps the forward link
    perfect). ``schedule`` ``paper`` replaces the backward packet draws by Algorithm 1's per-tick index draw.
    ``latency_ns`` (backward, forward): a transport latency added to every packet's drawn delay (the live pipeline's
    own hops, when a live run is to be matched). ``in_force``: the command in force at each tick as a live robot
    executed it, in place of the forward link's draws (the forward link as it was realized, hops and host included:
    how ``tikf demo`` replays its own run; with the ``paper`` profile, its perfect link's own hops). ``arrival_ns``:
    likewise the backward link as realized, each sample's arrival at the surgeon side in ns after the trial's start
    (−1: never), in place of its draws, used
    at the first estimator tick that ran at or after it: ``tick_ns`` (when each tick ran, ns after the start; −1:
    on time, at (k + tick_phase)·dt), ``newest`` (the newest sample the estimator held at each tick) settling the
    rest (:func:`realized_deliveries`)."""
    if profile not in PROFILES:
        raise ValueError(f"profile must be one of {PROFILES}, not {profile!r}")
    if profile == "two-way":
        lost_f, delay_f = LinkModel(forward or condition, seeds[1]).packets(N)
        c = commands_in_force(delay_f + int(latency_ns[1]), lost_f, dt_ns, robot_phase)
        f_lost = float(np.mean(lost_f[1:])) if N > 1 else 0.0
    else:
        c, f_lost = np.arange(N, dtype=np.int64), 0.0
    if in_force is not None:  # a live robot's: with the paper profile, the hops of its perfect link included
        c = realized_in_force(in_force, N)
    if arrival_ns is not None:
        a = np.asarray(arrival_ns, dtype=np.int64)
        if a.shape != (N,):
            raise ValueError(f"arrival_ns: {a.shape} arrivals for a trial of {N}")
        zj, zt = realized_deliveries(a, N, dt_ns, tick_phase, tick_ns, newest)
    elif schedule == "packet":
        lost_b, delay_b = LinkModel(condition, seeds[0]).packets(N)
        zj, zt = delivery_ticks(delay_b + int(latency_ns[0]), lost_b, dt_ns, phase=tick_phase - robot_phase)
    elif schedule == "paper":
        zj, zt = paper_index_events(N, condition, dt_ns / 1e9, seeds[0])
    else:
        raise ValueError(f"schedule must be 'packet' or 'paper', not {schedule!r}")
    seen = np.zeros(N, bool)
    seen[zj] = True
    return LoopRun(c, zj, c[zj], zt, f_lost, 1.0 - (int(np.count_nonzero(seen)) + 1) / N)


def run_seeds(base_seed: int, ci: int, si: int, ti: int) -> tuple[int, int]:
    """The (backward, forward) link seeds of one run: streams 0 and 1 of :func:`tikf.network.run_seed`."""
    return run_seed(base_seed, ci, si, ti, 0), run_seed(base_seed, ci, si, ti, 1)
