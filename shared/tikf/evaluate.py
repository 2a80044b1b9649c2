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

from tikf.data.trial import Trial
from tikf.errors import ModelError
from tikf.filters import Arrays, run_loop
from tikf.loop import PROFILES, run_seeds, simulate
from tikf.metrics import calibration, scores, summarize
from tikf.model import StateSpaceModel, output_column
from tikf.network import Condition, history_for

SCHEDULES = ("packet", "paper")
# every estimate scored: (name, estimator, its output key, judged against the commanded truth?)
ESTIMATES = (("tikf", "tikf", "y", False), ("tikf_commanded", "tikf", "y_commanded", True),
             ("paper", "paper", "y", False), ("zoh", "zoh", "y", False), ("dr", "dr", "y", False),
             ("dr_commanded", "dr", "y_commanded", True))
NAMES = tuple(e[0] for e in ESTIMATES)
WITH_SPREAD = {"tikf": "var", "tikf_commanded": "var_commanded", "paper": "var"}  # estimates with a variance


@dataclass
class RunResult:
    trial: str
    condition: str
    seed: int
    fit: dict[str, float]
    rmse_mm: dict[str, float]
    max_mm: dict[str, float]
    coverage: dict[str, float]  # share of per-axis errors within ±2σ (estimates with a variance)
    nees: dict[str, float]  # mean over ticks of Σ_axes e²/σ²
    observed_loss: float  # backward (feedback) link, distinct samples
    forward_loss: float
    mean_age_steps: float
    replayed_steps: int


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
    examples: dict = field(default_factory=dict)  # condition -> {"truth", "truth_commanded", name -> y} for figures

    def summary(self) -> list[dict]:
        """Per condition: the paper's figure, the observed losses and, per estimate, fit % (mean, 95 % CI), RMSE
        and max error, and for those with a variance the 2σ coverage and mean NEES; ``ratios``: tikf's RMSE over
        zoh's and dr's."""
        return [self._row(c, [r for r in self.runs if r.condition == c.name]) for c in self.conditions]

    @staticmethod
    def _row(c: Condition, rs: list[RunResult]) -> dict:
        mean = lambda xs: float(np.mean(xs)) if rs else None  # noqa: E731
        row = {"condition": c.name, "jitter_ms": c.jitter_ms, "delay_ms": c.delay_ms, "loss": c.mean_loss,
               "paper_table_pct": c.paper_fit_pct, "runs": len(rs),
               "observed_loss": mean([r.observed_loss for r in rs]),
               "forward_loss": mean([r.forward_loss for r in rs]),
               "mean_age_steps": mean([r.mean_age_steps for r in rs])}
        for f in NAMES:
            row[f] = {"fit_pct": summarize(r.fit[f] for r in rs), "rmse_mm": mean([r.rmse_mm[f] for r in rs]),
                      "max_mm": float(np.max([r.max_mm[f] for r in rs])) if rs else None}
            if f in WITH_SPREAD:
                row[f]["coverage_2sigma"] = mean([r.coverage[f] for r in rs])
                row[f]["nees"] = mean([r.nees[f] for r in rs])
        ratio = lambda a, b: row[a]["rmse_mm"] / row[b]["rmse_mm"] if rs and row[b]["rmse_mm"] else None  # noqa
        row["ratios"] = {"tikf_rmse_over_zoh": ratio("tikf", "zoh"), "tikf_rmse_over_dr": ratio("tikf", "dr"),
                         "tikf_commanded_rmse_over_dr_commanded": ratio("tikf_commanded", "dr_commanded")}
        return row


def default_workers() -> int:
    """Threads for :func:`evaluate`: the cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


@dataclass(frozen=True)
class _Prepared:
    """One trial ready to run: its model's arrays, raw master columns, truth and per-trial constants."""

    trial: Trial
    ar: Arrays
    raw: np.ndarray
    Z: np.ndarray
    den: np.ndarray  # ‖y − mean(y)‖ per axis of the commanded truth (the paper profile's only truth)
    H: int
    dt_ns: int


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


def _run(pr: _Prepared, cond: Condition, seeds: tuple[int, int], su: _Setup) -> tuple[RunResult, dict]:
    """One trial under one condition and seed pair: the loop, every estimator on its draws, every score."""
    N = len(pr.Z)
    run = simulate(N, pr.dt_ns, cond, seeds, su.profile, su.schedule, su.tick_phase, su.robot_phase)
    out = run_loop(pr.ar, pr.raw, pr.Z, run, history=pr.H, rate_hz=pr.trial.rate_hz)
    now = run.truth_now(pr.Z)
    den_now = pr.den if su.profile == "paper" else np.linalg.norm(now - now.mean(axis=0), axis=0)
    res = RunResult(pr.trial.name, cond.name, seeds[0], {}, {}, {}, {}, {}, run.backward_lost, run.forward_lost,
                    float(out["tikf"]["age"].mean()), out["tikf"]["counters"]["replayed"])
    ys = {}
    for name, est, key, commanded in ESTIMATES:
        truth, den = (pr.Z, pr.den) if commanded else (now, den_now)
        ys[name] = y = out[est][key]
        res.fit[name], res.rmse_mm[name], res.max_mm[name] = scores(truth, den, y)
        if name in WITH_SPREAD:
            res.coverage[name], res.nees[name] = calibration(truth[1:], y[1:], out[est][WITH_SPREAD[name]][1:])
    return res, {"truth": now, "truth_commanded": pr.Z, "rate_hz": pr.trial.rate_hz,
                 "tikf_sigma": np.sqrt(out["tikf"]["var"]), **ys}


def _prepare(get_model, trials, conditions, history, profile) -> tuple[list[_Prepared], int]:
    """Models, arrays and per-trial constants, in this thread (``get_model`` may be any callable)."""
    cache: dict[int, Arrays] = {}
    prepared, H = [], 0
    for trial in trials:
        model = get_model(trial)
        if id(model) not in cache:
            cache[id(model)] = Arrays.of(model)
        ar = cache[id(model)]
        if abs(trial.rate_hz - model.rate_hz) > 1e-9:
            raise ModelError(f"trial {trial.name} is at {trial.rate_hz:g} Hz but the model at {model.rate_hz:g} Hz: "
                             f"pass --rate-hz {model.rate_hz:g} or identify a model at {trial.rate_hz:g} Hz")
        dt_s = 1.0 / model.rate_hz
        # the history spans the feedback delay, and in two-way the forward one as well
        H = history or history_for(conditions, dt_s) * (2 if profile == "two-way" else 1)
        Z = np.ascontiguousarray(trial.get(output_column(model)))
        den = np.linalg.norm(Z - Z.mean(axis=0), axis=0)
        prepared.append(_Prepared(trial, ar, ar.raw(trial.kin), Z, den, H, int(round(1e9 * dt_s))))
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
             tick_phase: float = 0.0, robot_phase: float = 0.0) -> Evaluation:
    """Run every trial under every condition with ``n_seeds`` seeds.

    ``models`` is one model, or a function giving the model to use for a trial (leave-one-user-out).
    ``schedule`` ``packet``: each sample is delayed/lost as a packet (as in the live pipeline); ``paper``: the
    paper's per-tick index draw on the feedback link. ``profile``: ``paper`` or ``two-way`` (module docstring).
    ``tick_phase`` / ``robot_phase``: when in each period the estimator and the robot tick (0: at the sample
    instants, scored honestly; the paper's Algorithm 1 schedule is ``tick_phase`` ½ with the paper profile).
    ``workers``: threads running (trial, condition) blocks at once (default: the usable cores; the compiled
    filters release the GIL). Every run has its own seeds, so the runs, their order and every number are the same
    for any ``workers``.
    """
    workers = default_workers() if workers is None else int(workers)
    _check(schedule, profile, workers, tick_phase, robot_phase)
    get_model = models if callable(models) else (lambda _t, m=models: m)
    t0 = time.perf_counter()
    conditions = list(conditions)
    su = _Setup(base_seed, n_seeds, schedule, profile, tick_phase, robot_phase, keep_example)
    ev = Evaluation(conditions, base_seed=base_seed, n_seeds=n_seeds, schedule=schedule, profile=profile,
                    tick_phase=tick_phase, robot_phase=robot_phase)
    prepared, ev.history = _prepare(get_model, trials, conditions, history, profile)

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
    results = _run_blocks(block, blocks, workers, n_seeds, progress)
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


def format_table(ev: Evaluation) -> str:
    """The reproduce table: per condition the paper's figure and, per estimate, fit % [95 % CI], RMSE and max error
    (mm), the 2σ coverage (%) of tikf, and tikf's RMSE over zoh's and dr's."""
    w = max(9, *(len(c.name) for c in ev.conditions))
    cols = [("tikf (now)", "tikf", True), ("dr", "dr", False), ("zoh", "zoh", False), ("paper", "paper", False),
            ("tikf commanded", "tikf_commanded", False)]
    head = f"{'condition':<{w}} {'j ms':>6} {'d ms':>6} {'loss':>5} {'Tab.I':>6} | " + " | ".join(
        f"{t + ' fit % [95% CI] rmse max' + (' 2σ%' if cov else ''):>{43 if cov else 37}}" for t, _, cov in cols)
    head += " | tikf/zoh tikf/dr"
    lines = [head, "-" * len(head)]
    for row in ev.summary():
        paper = f"{row['paper_table_pct']:.2f}" if row["paper_table_pct"] is not None else "-"
        r = row["ratios"]
        ratio = lambda x: "-" if x is None else f"{x:.2f}"  # noqa: E731
        lines.append(f"{row['condition']:<{w}} {row['jitter_ms']:6.1f} {row['delay_ms']:6.1f} {row['loss']:5.2f} "
                     f"{paper:>6} | " + " | ".join(_cell(row, f, cov) for _, f, cov in cols)
                     + f" | {ratio(r['tikf_rmse_over_zoh']):>8} {ratio(r['tikf_rmse_over_dr']):>7}")
    return "\n".join(lines)
