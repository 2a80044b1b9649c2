"""Offline Monte-Carlo evaluation: trials × conditions × seeds through the two-way loop and the estimators.

Every run is seeded from (base seed, condition index, seed index, trial index) — one stream per link — so any
single run can be repeated; the base seed is reported. The live pipeline calls the same filter and network code.

Profiles (:mod:`tikf.loop`): ``paper`` — the paper's experiment, a perfect forward link (the robot executes each
command at once), only the feedback delayed; ``two-way`` — both links impaired with the row's condition,
independent seeds. Every estimate published at tick k is scored against the truth at that tick: ``now`` estimates
(``tikf``, ``paper``, ``zoh``, ``dr``) against where the instrument is (the recorded PSM at the command in force),
``*_commanded`` against where it will be once the commands sent are executed (the recorded PSM at k).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field

import numpy as np

from tikf import pose
from tikf.data.trial import Trial
from tikf.errors import ModelError
from tikf.estimators import EstimatorError, check_series, offline_run, run_per_tick
from tikf.estimators.builtin import BUILTINS, as_model
from tikf.filters import Arrays, PoseArrays, run_loop, run_pose
from tikf.filters import pose_kernels as PK
from tikf.loop import PROFILES, run_seeds, simulate
from tikf.metrics import calibration, orientation_calibration, orientation_scores, scalar_scores, scores, summarize
from tikf.model import StateSpaceModel, output_column
from tikf.network import Condition, history_for

SCHEDULES = ("packet", "paper")
# every estimate scored: (name, estimator, its output key, judged against the commanded truth?)
ESTIMATES = (("tikf", "tikf", "y", False), ("tikf_commanded", "tikf", "y_commanded", True),
             ("paper", "paper", "y", False), ("zoh", "zoh", "y", False), ("dr", "dr", "y", False),
             ("dr_commanded", "dr", "y_commanded", True))
NAMES = tuple(e[0] for e in ESTIMATES)
WITH_SPREAD = {"tikf": "var", "tikf_commanded": "var_commanded", "paper": "var"}  # estimates with a variance
COMPONENTS = ("position", "orientation", "jaw")
# orientation and jaw (no `paper`: Algorithm 1 is a position filter): (name, output offset, covariance offset or
# None, judged against the commanded truth?) in :mod:`tikf.filters.pose_kernels`' layout
POSE_ESTIMATES = {
    "orientation": (("tikf", PK.O_NOW_Q, PK.O_NOW_COV, False), ("tikf_commanded", PK.O_CMD_Q, PK.O_CMD_COV, True),
                    ("zoh", PK.O_ZOH_Q, None, False), ("dr", PK.O_DR_Q, None, False)),
    "jaw": (("tikf", PK.O_JAW, PK.O_JAW_VAR, False), ("tikf_commanded", PK.O_JAW_CMD, PK.O_JAW_CMD_VAR, True),
            ("zoh", PK.O_JAW_ZOH, None, False), ("dr", PK.O_JAW_DR, None, False)),
}
SIDES = ("right", "left")  # the order instruments are reported in; the first one present leads the tables
_BUILTINS = tuple(B() for B in BUILTINS)  # their run_offline keeps no state: one instance serves every run
BUILTIN_ROWS = frozenset(NAMES)  # the built-ins' rows; any other row is a given estimator's


@dataclass
class RunResult:
    """One trial under one condition and seed pair: ``scores[side][component][estimate][metric]`` — position
    ``fit_pct``, ``rmse_mm``, ``max_mm``; orientation and jaw ``rmse_deg``, ``max_deg``; and for estimates with a
    spread ``coverage_2sigma`` (share of per-axis errors within ±2σ; orientation: per tangent axis) and ``nees``.
    ``fit``, ``rmse_mm``, … are the leading instrument's position figures by estimate."""

    trial: str
    condition: str
    seed: int
    scores: dict
    observed_loss: float  # backward (feedback) link, distinct samples
    forward_loss: float
    mean_age_steps: float
    replayed_steps: int
    # per estimator, the wall time of its estimates of this run (a measurement, not a result: not compared)
    seconds: dict = field(default_factory=dict, compare=False)
    ticks: int = 0

    @property
    def primary(self) -> str:
        return next(s for s in SIDES if s in self.scores)

    def _position(self, metric: str) -> dict[str, float]:
        return {f: v[metric] for f, v in self.scores[self.primary]["position"].items() if metric in v}

    fit = property(lambda self: self._position("fit_pct"))
    rmse_mm = property(lambda self: self._position("rmse_mm"))
    max_mm = property(lambda self: self._position("max_mm"))
    coverage = property(lambda self: self._position("coverage_2sigma"))
    nees = property(lambda self: self._position("nees"))


@dataclass
class Evaluation:
    conditions: list[Condition]
    runs: list[RunResult] = field(default_factory=list)
    base_seed: int = 0
    n_seeds: int = 0
    schedule: str = "packet"
    profile: str = "paper"
    tick_phase: float = 0.0
    robot_phase: float = 0.0
    seconds: float = 0.0
    history: int = 0
    sides: tuple[str, ...] = ()  # the instruments evaluated, leading one first
    estimators: tuple = ()  # the given estimators (tikf.estimators.Spec), after the built-ins
    examples: dict = field(default_factory=dict)  # condition -> {"truth", "truth_commanded", name -> y} for figures

    def summary(self) -> list[dict]:
        """Per condition: the paper's figure, the observed losses, per estimate of the leading instrument's position
        fit % (mean, 95 % CI), RMSE and max error, and for those with a variance the 2σ coverage and mean NEES;
        ``ratios``: tikf's RMSE over zoh's and dr's; and ``instruments``: the same for every instrument and
        component (:func:`_component`)."""
        return [self._row(c, [r for r in self.runs if r.condition == c.name]) for c in self.conditions]

    def compute(self) -> dict:
        """Per estimator (built-ins, then the given ones): how its estimates were computed (``batch``:
        ``run_offline`` over the whole trial; ``per-tick``) and their wall time per tick over every run (µs; the
        built-ins' compiled batch kernels, a given estimator's own path)."""
        out = {}
        ticks = sum(r.ticks for r in self.runs)
        given = {s.name: s for s in self.estimators}
        for name in [b.name for b in _BUILTINS] + list(given):
            secs = sum(r.seconds.get(name, 0.0) for r in self.runs)
            spec = given.get(name)
            path = "batch" if spec is None or callable(getattr(spec.cls, "run_offline", None)) else "per-tick"
            out[name] = {"spec": spec.spec if spec else "built-in", "path": path, "seconds": round(secs, 4),
                         "ticks": ticks, "us_per_tick": round(1e6 * secs / ticks, 3) if ticks else None}
        return out

    def _row(self, c: Condition, rs: list[RunResult]) -> dict:
        mean = lambda xs: float(np.mean(xs)) if rs else None  # noqa: E731
        row = {"condition": c.name, "jitter_ms": c.jitter_ms, "delay_ms": c.delay_ms, "loss": c.mean_loss,
               "paper_table_pct": c.paper_fit_pct, "runs": len(rs),
               "observed_loss": mean([r.observed_loss for r in rs]),
               "forward_loss": mean([r.forward_loss for r in rs]),
               "mean_age_steps": mean([r.mean_age_steps for r in rs])}
        sides = [s for s in self.sides if rs and s in rs[0].scores]
        inst = {s: {comp: _component(comp, [r.scores[s][comp] for r in rs]) for comp in COMPONENTS
                    if rs[0].scores[s].get(comp)} for s in sides}
        if sides:
            row.update(inst[sides[0]]["position"])
        row["instruments"] = inst
        return row


def _component(comp: str, per_run: list[dict]) -> dict:
    """One component's figures over runs: per estimate the mean of each metric (fit % with its 95 % interval, the
    maximum of the max errors), and ``ratios`` of tikf's RMSE over zoh's and dr's (and, for the position, tikf
    commanded's over dr commanded's)."""
    unit = "mm" if comp == "position" else "deg"
    out = {}
    for f in per_run[0]:
        vals = [r[f] for r in per_run]
        e = {"fit_pct": summarize(v["fit_pct"] for v in vals)} if comp == "position" else {}
        e[f"rmse_{unit}"] = float(np.mean([v[f"rmse_{unit}"] for v in vals]))
        e[f"max_{unit}"] = float(np.max([v[f"max_{unit}"] for v in vals]))
        for m in ("coverage_2sigma", "nees", "no_estimate"):
            if m in vals[0]:
                e[m] = float(np.mean([v[m] for v in vals]))
        out[f] = e
    ratio = lambda a, b: out[a][f"rmse_{unit}"] / out[b][f"rmse_{unit}"] if out[b][f"rmse_{unit}"] else None  # noqa
    out["ratios"] = {"tikf_rmse_over_zoh": ratio("tikf", "zoh"), "tikf_rmse_over_dr": ratio("tikf", "dr")}
    if comp == "position":
        out["ratios"]["tikf_commanded_rmse_over_dr_commanded"] = ratio("tikf_commanded", "dr_commanded")
    for f in [f for f in out if f not in BUILTIN_ROWS and f != "ratios"]:  # a given estimator's rows
        if f.endswith("_commanded"):
            if "dr_commanded" in out:
                out["ratios"][f"{f}_rmse_over_dr_commanded"] = ratio(f, "dr_commanded")
        else:
            out["ratios"][f"{f}_rmse_over_zoh"] = ratio(f, "zoh")
            out["ratios"][f"{f}_rmse_over_dr"] = ratio(f, "dr")
    return out


def default_workers() -> int:
    """Threads for :func:`evaluate`: the cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def instruments_of(model, arm: str | None = None) -> list[tuple]:
    """(side, position model, its master arm, orientation map, jaw map) of each instrument of ``model`` to evaluate:
    ``arm`` ``left``/``right``, or ``both``/None for every instrument the model has (right first). A position model
    alone (a :class:`tikf.model.StateSpaceModel`, e.g. a ``tikf.model/1`` file) is one instrument without maps."""
    if hasattr(model, "instruments"):
        items = [(s, model.instruments[s].position, model.instruments[s].mtm, model.instruments[s].orientation,
                  model.instruments[s].jaw) for s in SIDES if s in model.instruments]
    else:
        side = output_column(model).split(".")[0].split("_")[1]
        items = [(side, model, model.inputs[0].split(".")[0], None, None)]
    if arm in (None, "both"):
        return items
    pick = [it for it in items if it[0] == arm]
    if not pick:
        raise ModelError(f"the model has no {arm} instrument (it has {', '.join(it[0] for it in items)})")
    return pick


@dataclass(frozen=True)
class _Instrument:
    """One instrument of a trial ready to run: its position model's arrays, its master's raw columns, its recorded
    position, orientation and jaw."""

    side: str
    ar: Arrays
    raw: np.ndarray
    Z: np.ndarray
    den: np.ndarray  # ‖y − mean(y)‖ per axis of the commanded truth (the paper profile's only truth)
    R: np.ndarray | None  # (N, 3, 3), projected; None without an orientation map
    jaw: np.ndarray | None  # (N,) radians; None without a jaw map


@dataclass(frozen=True)
class _Prepared:
    """One trial ready to run: its instruments, the maps of their orientation and jaw, and per-trial constants."""

    trial: Trial
    instruments: tuple[_Instrument, ...]
    pose: PoseArrays | None
    H: int
    dt_ns: int
    model: object = None  # the trial's model, a tikf.model.Model (what every estimator is given)


@dataclass(frozen=True)
class _Setup:
    """What every run of an evaluation shares."""

    base_seed: int
    n_seeds: int
    schedule: str
    profile: str
    tick_phase: float
    robot_phase: float
    keep_example: str | None
    latency_ns: tuple[int, int] = (0, 0)
    estimators: tuple = ()  # given estimators (tikf.estimators.Spec), run after the built-ins
    in_force: np.ndarray | None = None
    arrival_ns: np.ndarray | None = None
    tick_ns: np.ndarray | None = None
    newest: np.ndarray | None = None


def _scored(name: str, est: dict, truth, truth_cmd, den, den_cmd) -> dict:
    """One estimator's position rows (``name``, and ``name_commanded`` where it gives ``commanded``): fit %, RMSE and
    max (mm), and where it gives a variance the ±2σ coverage and mean NEES (from tick 1: tick 0 is the start)."""
    sc = {}
    for key, var, row, t, d in (("now", "var", name, truth, den),
                                ("commanded", "commanded_var", f"{name}_commanded", truth_cmd, den_cmd)):
        if key not in est:
            continue
        y = est[key]
        fit, rmse, mx = scores(t, d, y)
        sc[row] = {"fit_pct": fit, "rmse_mm": rmse, "max_mm": mx}
        if var in est:
            sc[row]["coverage_2sigma"], sc[row]["nees"] = calibration(t[1:], y[1:], est[var][1:])
        if "no_estimate" in est:
            sc[row]["no_estimate"] = float(est["no_estimate"])
    return sc


def _position_scores(ins: _Instrument, ests: dict, now: np.ndarray, den_now: np.ndarray) -> tuple[dict, dict]:
    """Every estimator's position rows (:func:`_scored`), in the estimators' order; the estimates by row name."""
    sc, ys = {}, {}
    for name, by_side in ests.items():
        e = by_side[ins.side]
        sc.update(_scored(name, e, now, ins.Z, den_now, ins.den))
        ys[name] = e["now"]
        if "commanded" in e:
            ys[f"{name}_commanded"] = e["commanded"]
    return sc, ys


def _pose_scores(comp: str, side: str, truth: np.ndarray, truth_cmd: np.ndarray, ests: dict) -> dict:
    """Orientation (geodesic error, degrees; coverage per tangent axis, NEES with the 3×3 covariance) or jaw (degrees)
    scores of every estimator that gives them (``quat``/``quat_cov``, ``jaw``/``jaw_var``, and their ``commanded_``
    forms)."""
    sc = {}
    q, qv = ("quat", "quat_cov") if comp == "orientation" else ("jaw", "jaw_var")
    for name, by_side in ests.items():
        e = by_side[side]
        for prefix, row, t in (("", name, truth), ("commanded_", f"{name}_commanded", truth_cmd)):
            if prefix + q not in e:
                continue
            y, cov = e[prefix + q], e.get(prefix + qv)
            if comp == "orientation":
                rmse, mx = orientation_scores(t, y)
                sc[row] = {"rmse_deg": rmse, "max_deg": mx}
                if cov is not None:
                    sc[row]["coverage_2sigma"], sc[row]["nees"] = orientation_calibration(t[1:], y[1:], cov[1:])
            else:
                rmse, mx = scalar_scores(t, y, 180.0 / np.pi)
                sc[row] = {"rmse_deg": rmse, "max_deg": mx}
                if cov is not None:
                    sc[row]["coverage_2sigma"], sc[row]["nees"] = calibration(t[1:, None], y[1:, None],
                                                                              cov[1:, None])
    return sc


def _estimates(pr: _Prepared, run, seeds: tuple[int, int], su: _Setup) -> tuple[dict, dict]:
    """Every estimator's estimates of one run through :mod:`tikf.estimators` — the built-ins' (and any given
    estimator's) ``run_offline`` where it has one, else the per-tick path — and the seconds each took."""
    orun = offline_run(pr.trial, run, pr.model, tuple(ins.side for ins in pr.instruments), pr.H, seeds[0], pr)
    sides = orun.trial.sides
    ests, secs = {}, {}
    for est in _BUILTINS:
        t0 = time.perf_counter()
        ests[est.name] = est.run_offline(orun)
        secs[est.name] = time.perf_counter() - t0
    pose_sides = tuple(ins.side for ins in pr.instruments if ins.R is not None)
    for spec in su.estimators:
        t0 = time.perf_counter()
        inst = spec.make()
        batch = getattr(inst, "run_offline", None)
        if callable(batch):
            try:
                got = batch(orun)
            except EstimatorError:
                raise
            except Exception as e:  # noqa: BLE001 — an outside estimator's failure, named
                raise EstimatorError(f"estimator {spec.spec}: run_offline() raised {type(e).__name__}: {e}") from None
            ests[spec.name] = check_series(spec.spec, got, sides, orun.n)
        else:
            ests[spec.name] = run_per_tick(spec.spec, inst, orun, pose_sides)
        secs[spec.name] = time.perf_counter() - t0
    return ests, secs


def _run(pr: _Prepared, cond: Condition, seeds: tuple[int, int], su: _Setup,
         forward: Condition | None = None) -> tuple[RunResult, dict]:
    """One trial under one condition and seed pair: the loop once, every estimator of every instrument on its draws
    (:func:`_estimates`), every score. ``forward``: the command link's own condition (two-way profile; default
    ``cond``)."""
    N = len(pr.trial)
    run = simulate(N, pr.dt_ns, cond, seeds, su.profile, su.schedule, su.tick_phase, su.robot_phase, su.latency_ns,
                   forward, su.in_force, su.arrival_ns, su.tick_ns, su.newest)
    ests, secs = _estimates(pr, run, seeds, su)
    sc, example = {}, {}
    for ins in pr.instruments:
        now = run.truth_now(ins.Z)
        den_now = ins.den if su.profile == "paper" and su.in_force is None else \
            np.linalg.norm(now - now.mean(axis=0), axis=0)
        sc[ins.side] = {"position": None}
        sc[ins.side]["position"], ys = _position_scores(ins, ests, now, den_now)
        if ins.R is not None:
            sc[ins.side]["orientation"] = _pose_scores("orientation", ins.side, ins.R[run.in_force], ins.R, ests)
        if ins.jaw is not None:
            sc[ins.side]["jaw"] = _pose_scores("jaw", ins.side, ins.jaw[run.in_force], ins.jaw, ests)
        if not example:
            example = {"truth": now, "truth_commanded": ins.Z, "rate_hz": pr.trial.rate_hz,
                       "tikf_sigma": np.sqrt(ests["tikf"][ins.side]["var"]), **ys}
    lead = ests["tikf"][pr.instruments[0].side]
    res = RunResult(pr.trial.name, cond.name, seeds[0], sc, run.backward_lost, run.forward_lost,
                    float(lead["age"].mean()), lead["counters"]["replayed"], secs, N)
    return res, example


def _prepare(get_model, trials, conditions, history, profile, arm) -> tuple[list[_Prepared], int]:
    """Models, arrays and per-trial constants, in this thread (``get_model`` may be any callable)."""
    cache: dict[int, Arrays] = {}
    prepared, H = [], 0
    for trial in trials:
        model = get_model(trial)
        items = instruments_of(model, arm)
        rate = items[0][1].rate_hz
        if abs(trial.rate_hz - rate) > 1e-9:
            raise ModelError(f"trial {trial.name} is at {trial.rate_hz:g} Hz but the model at {rate:g} Hz: "
                             f"pass --rate-hz {rate:g} or identify a model at {trial.rate_hz:g} Hz")
        dt_s = 1.0 / rate
        # the history spans the feedback delay, and in two-way the forward one as well
        H = history or history_for(conditions, dt_s) * (2 if profile == "two-way" else 1)
        instruments = []
        for side, pos, _mtm, rot, jaw in items:
            if id(pos) not in cache:
                cache[id(pos)] = Arrays.of(pos)
            ar = cache[id(pos)]
            Z = np.ascontiguousarray(trial.get(output_column(pos)))
            psm = f"psm_{side}"
            R = pose.rotations(trial.kin, psm, trial.name) if rot is not None else None
            J = np.ascontiguousarray(trial.get(f"{psm}.grip")[:, 0]) if jaw is not None else None
            instruments.append(_Instrument(side, ar, ar.raw(trial.kin), Z, np.linalg.norm(Z - Z.mean(axis=0), axis=0),
                                           R, J))
        maps = [(mtm, f"psm_{side}", rot, jaw) for side, _p, mtm, rot, jaw in items]
        pa = PoseArrays(maps, history=H)
        for mtm, _psm, rot, _jaw in maps:  # the master's rotation blocks must be rotations too
            if rot is not None:
                pose.rotations(trial.kin, mtm, trial.name)
        prepared.append(_Prepared(trial, tuple(instruments), pa if pa.any else None, H, int(round(1e9 * dt_s)),
                                  as_model(model)))
    return prepared, H


def _check(schedule: str, profile: str, workers: int, tick_phase: float, robot_phase: float) -> None:
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule must be one of {SCHEDULES}, not {schedule!r}")
    if profile not in PROFILES:
        raise ValueError(f"profile must be one of {PROFILES}, not {profile!r}")
    if workers < 1:
        raise ValueError(f"workers must be at least 1, not {workers}")
    if not (0 <= robot_phase <= tick_phase < 1):
        raise ValueError(f"phases must satisfy 0 ≤ robot phase ({robot_phase:g}) ≤ tick phase ({tick_phase:g}) < 1")


def evaluate(models: Callable[[Trial], StateSpaceModel] | StateSpaceModel, trials: Sequence[Trial],
             conditions: Sequence[Condition], n_seeds: int = 20, base_seed: int = 0,
             schedule: str = "packet", profile: str = "paper", history: int | None = None,
             progress: bool = False, keep_example: str | None = None, workers: int | None = None,
             tick_phase: float = 0.0, robot_phase: float = 0.0, arm: str | None = None,
             latency_ms: tuple[float, float] = (0.0, 0.0), estimators: Sequence = (),
             in_force: np.ndarray | None = None, arrival_ns: np.ndarray | None = None,
             tick_ns: np.ndarray | None = None, newest: np.ndarray | None = None) -> Evaluation:
    """Run every trial under every condition with ``n_seeds`` seeds.

    ``models`` is one model, or a function giving the model to use for a trial (leave-one-user-out): a
    :class:`tikf.model.Model` (position, orientation and jaw of each instrument) or a position model alone.
    ``arm``: ``left``, ``right``, or ``both``/None — every instrument the model has. ``latency_ms`` (backward,
    forward): a transport latency added to every packet's drawn delay (to match a live run's own hops). ``in_force``
    (one trial): the commands in force per tick as a live robot executed them, replacing the forward draws
    (:func:`tikf.loop.simulate`); ``arrival_ns`` likewise for the backward link (each sample's arrival, ns after the
    trial's start, −1 never), used at the first tick that ran after it (``tick_ns``: when each ran; ``newest``: the
    newest sample the estimator held at each tick; :func:`tikf.loop.realized_deliveries`).
    ``schedule`` ``packet``: each sample is delayed/lost as a packet (as in the live pipeline); ``paper``: the
    paper's per-tick index draw on the feedback link. ``profile``: ``paper`` or ``two-way`` (module docstring).
    ``tick_phase`` / ``robot_phase``: when in each period the estimator and the robot tick (0: at the sample
    instants, scored honestly; the paper's Algorithm 1 schedule is ``tick_phase`` ½ with the paper profile).
    ``workers``: threads running (trial, condition) blocks at once (default: the usable cores; the compiled
    filters release the GIL). Every run has its own seeds, so the runs, their order and every number are the same
    for any ``workers``. ``estimators``: given estimators (:func:`tikf.estimators.load`'s specs), scored beside the
    built-ins on the same draws (a fresh instance per run).
    """
    workers = default_workers() if workers is None else int(workers)
    _check(schedule, profile, workers, tick_phase, robot_phase)
    get_model = models if callable(models) else (lambda _t, m=models: m)
    t0 = time.perf_counter()
    conditions = list(conditions)
    su = _Setup(base_seed, n_seeds, schedule, profile, tick_phase, robot_phase, keep_example,
                tuple(int(round(1e6 * max(0.0, float(x)))) for x in latency_ms), tuple(estimators),
                None if in_force is None else np.asarray(in_force, dtype=np.int64),
                None if arrival_ns is None else np.asarray(arrival_ns, dtype=np.int64),
                None if tick_ns is None else np.asarray(tick_ns, dtype=np.int64),
                None if newest is None else np.asarray(newest, dtype=np.int64))
    if (in_force is not None or arrival_ns is not None) and len(trials) != 1:
        raise ValueError("in_force / arrival_ns replay one live run: one trial")
    ev = Evaluation(conditions, base_seed=base_seed, n_seeds=n_seeds, schedule=schedule, profile=profile,
                    tick_phase=tick_phase, robot_phase=robot_phase, estimators=tuple(estimators))
    prepared, ev.history = _prepare(get_model, trials, conditions, history, profile, arm)
    ev.sides = tuple(ins.side for ins in prepared[0].instruments) if prepared else ()

    def block(ti: int, ci: int, tick=None) -> list[tuple[RunResult, dict | None]]:
        """Every seed of one trial under one condition."""
        res = []
        for si in range(n_seeds):
            run, ys = _run(prepared[ti], conditions[ci], run_seeds(base_seed, ci, si, ti), su)
            res.append((run, ys if keep_example == run.trial and si == 0 else None))
            if tick is not None:
                tick(1)
        return res

    blocks = [(ti, ci) for ti in range(len(prepared)) for ci in range(len(conditions))]
    return _collect(ev, _run_blocks(block, blocks, workers, n_seeds, progress), t0)


def _collect(ev: Evaluation, results, t0: float) -> Evaluation:
    """``ev`` with the blocks' runs (in order) and examples, and its wall time since ``t0``."""
    for res in results:
        for run, example in res:
            ev.runs.append(run)
            if example is not None:
                ev.examples[run.condition] = example
    ev.seconds = time.perf_counter() - t0
    return ev


def _run_blocks(block, blocks, workers: int, n_seeds: int, progress: bool) -> list:
    """Every block, in threads when ``workers`` > 1; the results in the serial order whatever finished first."""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(blocks) * n_seeds, unit="run", desc="reproduce", leave=False)
    try:
        if workers == 1 or len(blocks) <= 1:
            return [block(ti, ci, bar.update if bar is not None else None) for ti, ci in blocks]
        with ThreadPoolExecutor(max_workers=min(workers, len(blocks)), thread_name_prefix="tikf-eval") as pool:
            futures = [pool.submit(block, ti, ci) for ti, ci in blocks]
            try:
                for fut in as_completed(futures):
                    fut.result()
                    if bar is not None:
                        bar.update(n_seeds)
            except BaseException:
                for fut in futures:
                    fut.cancel()
                raise
            return [fut.result() for fut in futures]
    finally:
        if bar is not None:
            bar.close()


def _cell(row: dict, f: str, cov: bool = False) -> str:
    s = row[f]["fit_pct"]
    out = f"{s['mean']:7.2f} [{s['lo']:6.2f},{s['hi']:6.2f}] {row[f]['rmse_mm']:6.2f} {row[f]['max_mm']:6.1f}"
    if cov:
        c = row[f].get("coverage_2sigma")
        out += f" {'-' if c is None else f'{100 * c:5.1f}':>5}"
    return out


def format_table(ev: Evaluation, side: str | None = None) -> str:
    """The reproduce table of instrument ``side``'s position (default: the leading instrument): per condition the
    paper's figure and, per estimate, fit % [95 % CI], RMSE and max error (mm), the 2σ coverage (%) of tikf and of a
    given estimator with a variance, and tikf's RMSE over zoh's and dr's; a given estimator's columns after the
    built-ins', with its RMSE over zoh's and dr's."""
    w = max(9, *(len(c.name) for c in ev.conditions))
    cols = [("tikf (now)", "tikf", True), ("dr", "dr", False), ("zoh", "zoh", False), ("paper", "paper", False),
            ("tikf commanded", "tikf_commanded", False)] + [(s.name, s.name, True) for s in ev.estimators]
    head = f"{'condition':<{w}} {'j ms':>6} {'d ms':>6} {'loss':>5} {'Tab.I':>6} | " + " | ".join(
        f"{t + ' fit % [95% CI] rmse max' + (' 2σ%' if cov else ''):>{43 if cov else 37}}" for t, _, cov in cols)
    head += " | tikf/zoh tikf/dr" + "".join(f" | {s.name}/zoh {s.name}/dr" for s in ev.estimators)
    lines = [head, "-" * len(head)]
    for full in ev.summary():
        row = {**full, **full["instruments"][side]["position"]} if side else full
        paper = f"{row['paper_table_pct']:.2f}" if row["paper_table_pct"] is not None else "-"
        r = row["ratios"]
        ratio = lambda x: "-" if x is None else f"{x:.2f}"  # noqa: E731
        given = "".join(f" | {ratio(r.get(f'{s.name}_rmse_over_zoh')):>{len(s.name) + 4}} "
                        f"{ratio(r.get(f'{s.name}_rmse_over_dr')):>{len(s.name) + 3}}" for s in ev.estimators)
        lines.append(f"{row['condition']:<{w}} {row['jitter_ms']:6.1f} {row['delay_ms']:6.1f} {row['loss']:5.2f} "
                     f"{paper:>6} | " + " | ".join(_cell(row, f, cov) for _, f, cov in cols)
                     + f" | {ratio(r['tikf_rmse_over_zoh']):>8} {ratio(r['tikf_rmse_over_dr']):>7}" + given)
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------ one cell, one run
def prepare(models, trials: Sequence[Trial], conditions: Sequence[Condition], profile: str = "paper",
            arm: str | None = None, history: int | None = None) -> tuple[list, int]:
    """Trials ready to run under ``conditions`` (models, arrays, the history they need: ``history`` or what the
    conditions ask for) — for :func:`evaluate_cell`; (prepared trials, history)."""
    get_model = models if callable(models) else (lambda _t, m=models: m)
    return _prepare(get_model, trials, list(conditions), history, profile, arm)


def cell_history(conditions: Sequence[Condition], rate_hz: float, profile: str) -> int:
    """The history :func:`evaluate` would size for ``conditions`` alone at ``rate_hz``."""
    return history_for(list(conditions), 1.0 / rate_hz) * (2 if profile == "two-way" else 1)


def evaluate_cell(models, trials: Sequence[Trial], condition: Condition, condition_index: int, n_seeds: int = 20,
                  base_seed: int = 0, schedule: str = "packet", profile: str = "paper", history: int | None = None,
                  tick_phase: float = 0.0, robot_phase: float = 0.0, arm: str | None = None,
                  forward: Condition | None = None, workers: int = 1, prepared: list | None = None,
                  keep_example: str | None = None, estimators: Sequence = ()) -> Evaluation:
    """Every trial under one condition (``forward`` on the command link of the two-way profile, default the same),
    seeded as :func:`evaluate` seeds condition ``condition_index``: the run of trial ti and seed si from
    ``run_seeds(base_seed, condition_index, si, ti)``; the history ``history`` (default: what this cell's conditions
    ask for). So :func:`evaluate` with the same history gives, for its condition ``condition_index``, these runs and
    numbers; and a cell is recomputed alone with identical numbers. ``prepared``: from :func:`prepare` (with the
    same history). An :class:`Evaluation` of one condition."""
    _check(schedule, profile, max(1, workers), tick_phase, robot_phase)
    t0 = time.perf_counter()
    if prepared is None:
        conds = [condition] + ([forward] if forward is not None else [])
        prepared, history = prepare(models, trials, conds, profile, arm, history)
    su = _Setup(base_seed, n_seeds, schedule, profile, tick_phase, robot_phase, keep_example,
                estimators=tuple(estimators))
    ev = Evaluation([condition], base_seed=base_seed, n_seeds=n_seeds, schedule=schedule, profile=profile,
                    tick_phase=tick_phase, robot_phase=robot_phase, history=prepared[0].H if prepared else 0,
                    estimators=tuple(estimators))
    ev.sides = tuple(ins.side for ins in prepared[0].instruments) if prepared else ()

    def block(ti: int, _ci: int, tick=None) -> list[tuple[RunResult, dict | None]]:
        res = []
        for si in range(n_seeds):
            run, ys = _run(prepared[ti], condition, run_seeds(base_seed, condition_index, si, ti), su, forward)
            res.append((run, ys if keep_example == run.trial and si == 0 else None))
        return res

    return _collect(ev, _run_blocks(block, [(ti, 0) for ti in range(len(prepared))], max(1, workers), n_seeds, False),
                    t0)


def merge_cells(cells: Sequence[Evaluation], trials: Sequence[Trial]) -> Evaluation:
    """The cells of one condition list (:func:`evaluate_cell` at condition indices 0, 1, …, one history) as the one
    :class:`Evaluation` :func:`evaluate` gives: the runs in its order (trial by trial, condition by condition)."""
    first = cells[0]
    ev = Evaluation([c.conditions[0] for c in cells], base_seed=first.base_seed, n_seeds=first.n_seeds,
                    schedule=first.schedule, profile=first.profile, tick_phase=first.tick_phase,
                    robot_phase=first.robot_phase, history=first.history, sides=first.sides,
                    seconds=sum(c.seconds for c in cells), estimators=first.estimators)
    n = first.n_seeds
    for ti in range(len(trials)):
        for c in cells:
            ev.runs += c.runs[ti * n:(ti + 1) * n]
    for c in cells:
        ev.examples.update(c.examples)
    return ev


def run_detail(model, trial: Trial, condition: Condition, seeds: tuple[int, int], profile: str = "paper",
               schedule: str = "packet", tick_phase: float = 0.0, robot_phase: float = 0.0, arm: str | None = None,
               history: int | None = None, forward: Condition | None = None,
               in_force: np.ndarray | None = None, arrival_ns: np.ndarray | None = None,
               tick_ns: np.ndarray | None = None, newest: np.ndarray | None = None) -> dict:
    """One run's series, for a recording of it (e.g. a ROS 2 bag): ``{"rate_hz", "in_force", side: {...}}`` with,
    per instrument, the truth now and commanded (``pos``, ``R``, ``jaw``), and each estimate's ``pos`` (and ``var``
    for tikf's now and commanded), its quaternion ``q`` (w, x, y, z) and tangent covariance ``qcov`` (3×3, tikf) and
    ``jaw`` (and ``jaw_var``) where the model has orientation and jaw maps. Seeds as :func:`evaluate` gives them
    (:func:`tikf.loop.run_seeds`)."""
    conds = [condition] + ([forward] if forward is not None else [])
    prepared, _H = prepare(model, [trial], conds, profile, arm, history)
    pr = prepared[0]
    run = simulate(len(trial), pr.dt_ns, condition, seeds, profile, schedule, tick_phase, robot_phase,
                   forward=forward, in_force=in_force, arrival_ns=arrival_ns, tick_ns=tick_ns, newest=newest)
    po = run_pose(pr.pose, trial.kin, run)["out"] if pr.pose is not None else None
    out = {"rate_hz": trial.rate_hz, "in_force": run.in_force}
    for i, ins in enumerate(pr.instruments):
        o = run_loop(ins.ar, ins.raw, ins.Z, run, history=pr.H, rate_hz=trial.rate_hz)
        d = {"truth": {"pos": run.truth_now(ins.Z)}, "truth_commanded": {"pos": ins.Z},
             "tikf": {"pos": o["tikf"]["y"], "var": o["tikf"]["var"]},
             "tikf_commanded": {"pos": o["tikf"]["y_commanded"], "var": o["tikf"]["var_commanded"]},
             "zoh": {"pos": o["zoh"]["y"]}, "dr": {"pos": o["dr"]["y"]}}
        if ins.R is not None:
            d["truth"]["R"], d["truth_commanded"]["R"] = ins.R[run.in_force], ins.R
        if ins.jaw is not None:
            d["truth"]["jaw"], d["truth_commanded"]["jaw"] = ins.jaw[run.in_force], ins.jaw
        for comp in ("orientation", "jaw"):
            if po is None or (comp == "orientation" and ins.R is None) or (comp == "jaw" and ins.jaw is None):
                continue
            for name, off, cov, _cmd in POSE_ESTIMATES[comp]:
                if comp == "orientation":
                    d[name]["q"] = po[:, i, off:off + 4]
                    if cov is not None:
                        d[name]["qcov"] = po[:, i, cov:cov + 9].reshape(-1, 3, 3)
                else:
                    d[name]["jaw"] = po[:, i, off]
                    if cov is not None:
                        d[name]["jaw_var"] = po[:, i, cov]
        out[ins.side] = d
    return out
