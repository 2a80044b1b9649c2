"""Offline Monte-Carlo evaluation: trials × conditions × seeds through the network model and the filters.

Every run is seeded from (base seed, condition index, seed index, trial index) so any single run can be
repeated; the base seed is reported. The live pipeline calls the same filter and network code.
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
from tikf.filters import FILTERS, Arrays, run_offline
from tikf.metrics import summarize
from tikf.model import StateSpaceModel, output_column
from tikf.network import Condition, LinkModel, delivery_ticks, history_for, paper_index_events, run_seed

SCHEDULES = ("packet", "paper")


@dataclass
class RunResult:
    trial: str
    condition: str
    seed: int
    fit: dict[str, float]
    rmse_mm: dict[str, float]
    max_mm: dict[str, float]
    observed_loss: float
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
    seconds: float = 0.0
    history: int = 0
    examples: dict = field(default_factory=dict)  # condition -> {"truth", filter -> y} for figures

    def summary(self) -> list[dict]:
        """Per condition: the paper's figure and, per filter, fit % (mean, 95 % CI), RMSE and max error."""
        rows = []
        for c in self.conditions:
            rs = [r for r in self.runs if r.condition == c.name]
            row = {"condition": c.name, "jitter_ms": c.jitter_ms, "delay_ms": c.delay_ms, "loss": c.mean_loss,
                   "paper_table_pct": c.paper_fit_pct, "runs": len(rs),
                   "observed_loss": float(np.mean([r.observed_loss for r in rs])) if rs else None,
                   "mean_age_steps": float(np.mean([r.mean_age_steps for r in rs])) if rs else None}
            for f in FILTERS:
                row[f] = {"fit_pct": summarize(r.fit[f] for r in rs),
                          "rmse_mm": float(np.mean([r.rmse_mm[f] for r in rs])),
                          "max_mm": float(np.max([r.max_mm[f] for r in rs]))}
            rows.append(row)
        return rows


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
    den: np.ndarray  # ‖y − mean(y)‖ per axis: the fit's denominator, the same for every run of the trial
    H: int
    dt_s: float
    dt_ns: int


def _scores(Z: np.ndarray, den: np.ndarray, Y: np.ndarray) -> tuple[float, float, float]:
    """(fit %, RMSE mm, max mm) of one estimate; bit for bit :func:`tikf.metrics.fit_percent` and
    :func:`tikf.metrics.error_mm`, with the error computed once and the trial's denominator reused."""
    D = Z - Y
    S = D * D
    num = np.sqrt(S.sum(axis=0))
    with np.errstate(divide="ignore", invalid="ignore"):
        axes = np.where(den > 0, 100.0 * (1.0 - num / den), np.where(num == 0, 100.0, -np.inf))
    e = np.sqrt(S[:, 0] + S[:, 1] + S[:, 2]) * 1000.0 if S.shape[1] == 3 else np.sqrt(S.sum(axis=1)) * 1000.0
    return float(np.mean(axes)), float(np.sqrt(np.mean(e**2))), float(np.max(e))


def evaluate(models: Callable[[Trial], StateSpaceModel] | StateSpaceModel, trials: Sequence[Trial],
             conditions: Sequence[Condition], n_seeds: int = 20, base_seed: int = 0,
             schedule: str = "packet", profile: str = "paper", history: int | None = None,
             progress: bool = False, keep_example: str | None = None, workers: int | None = None) -> Evaluation:
    """Run every trial under every condition with ``n_seeds`` seeds.

    ``models`` is one model, or a function giving the model to use for a trial (leave-one-user-out).
    ``schedule`` ``packet``: each sample is delayed/lost as a packet (as in the live pipeline);
    ``paper``: the paper's per-tick index draw. ``profile`` ``paper``: only the feedback (PSM) stream is
    impaired; ``teleop``: the command (MTM) stream too, with the same condition and its own seed.
    ``workers``: threads running (trial, condition) blocks at once (default: the usable cores; the compiled
    filters release the GIL). Every run has its own seed, so the runs, their order and every number are the
    same for any ``workers``.
    """
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule must be one of {SCHEDULES}, not {schedule!r}")
    if profile not in ("paper", "teleop"):
        raise ValueError(f"profile must be 'paper' or 'teleop', not {profile!r}")
    workers = default_workers() if workers is None else int(workers)
    if workers < 1:
        raise ValueError(f"workers must be at least 1, not {workers}")
    get_model = models if callable(models) else (lambda _t, m=models: m)
    t0 = time.perf_counter()
    conditions = list(conditions)
    ev = Evaluation(conditions, base_seed=base_seed, n_seeds=n_seeds, schedule=schedule, profile=profile)
    # models, arrays and per-trial constants first, in this thread (``models`` may be any callable)
    cache: dict[int, Arrays] = {}
    prepared = []
    for trial in trials:
        model = get_model(trial)
        key = id(model)
        if key not in cache:
            cache[key] = Arrays.of(model)
        ar = cache[key]
        dt_s = 1.0 / model.rate_hz
        if abs(trial.rate_hz - model.rate_hz) > 1e-9:
            raise ModelError(f"trial {trial.name} is at {trial.rate_hz:g} Hz but the model at {model.rate_hz:g} Hz: "
                             f"pass --rate-hz {model.rate_hz:g} or identify a model at {trial.rate_hz:g} Hz")
        H = history or history_for(conditions, dt_s)
        ev.history = H
        Z = np.ascontiguousarray(trial.get(output_column(model)))
        den = np.linalg.norm(Z - Z.mean(axis=0), axis=0)
        prepared.append(_Prepared(trial, ar, ar.raw(trial.kin), Z, den, H, dt_s, int(round(1e9 * dt_s))))

    def block(ti: int, ci: int, tick=None) -> list[tuple[RunResult, dict | None]]:
        """Every seed of one trial under one condition."""
        pr, cond = prepared[ti], conditions[ci]
        trial, Z = pr.trial, pr.Z
        N = len(Z)
        res = []
        for si in range(n_seeds):
            seed = run_seed(base_seed, ci, si, ti)
            if schedule == "packet":
                lost, delay = LinkModel(cond, seed).packets(N)
                z_ev = delivery_ticks(delay, lost, pr.dt_ns)
            else:
                z_ev = paper_index_events(N, cond, pr.dt_s, seed)
            in_ev = None
            if profile == "teleop":
                lost_u, delay_u = LinkModel(cond, run_seed(base_seed, ci, si, ti, 1)).packets(N)
                in_ev = delivery_ticks(delay_u, lost_u, pr.dt_ns)
            out = run_offline(pr.ar, pr.raw, Z, z_ev, in_events=in_ev, history=pr.H)
            fit, rmse, mx = {}, {}, {}
            for f in FILTERS:
                fit[f], rmse[f], mx[f] = _scores(Z, pr.den, out[f]["y"])
            seen = np.zeros(N, np.bool_)  # distinct samples delivered (the paper schedule may repeat one)
            seen[z_ev[0]] = True
            delivered = int(np.count_nonzero(seen))
            run = RunResult(trial.name, cond.name, seed, fit, rmse, mx, observed_loss=1.0 - (delivered + 1) / N,
                            mean_age_steps=float(out["tikf"]["age"].mean()),
                            replayed_steps=out["tikf"]["counters"]["replayed"])
            example = None
            if keep_example == trial.name and si == 0:
                example = {"truth": Z, "rate_hz": trial.rate_hz, **{f: out[f]["y"] for f in FILTERS}}
            res.append((run, example))
            if tick is not None:
                tick(1)
        return res

    blocks = [(ti, ci) for ti in range(len(prepared)) for ci in range(len(conditions))]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(blocks) * n_seeds, unit="run", desc="reproduce", leave=False)
    try:
        if workers == 1 or len(blocks) <= 1:
            results = [block(ti, ci, bar.update if bar is not None else None) for ti, ci in blocks]
        else:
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
                results = [fut.result() for fut in futures]  # in the serial order, whatever finished first
    finally:
        if bar is not None:
            bar.close()
    for res in results:
        for run, example in res:
            ev.runs.append(run)
            if example is not None:
                ev.examples[run.condition] = example
    ev.seconds = time.perf_counter() - t0
    return ev


def format_table(ev: Evaluation) -> str:
    """The reproduce table: per condition the paper's figure and each filter's fit % [95 % CI], RMSE, max."""
    w = max(9, *(len(c.name) for c in ev.conditions))
    head = (f"{'condition':<{w}} {'jitter':>6} {'delay':>7} {'loss':>5} {'paper':>6} | "
            + " | ".join(f"{f + ' fit % [95% CI]':>25} {'rmse':>6} {'max':>6}" for f in FILTERS))
    lines = [head, f"{'':<{w}} {'ms':>6} {'ms':>7} {'':>5} {'Tab.I':>6} | "
             + " | ".join(f"{'':>25} {'mm':>6} {'mm':>6}" for _ in FILTERS), "-" * len(head)]
    for row in ev.summary():
        paper = f"{row['paper_table_pct']:.2f}" if row["paper_table_pct"] is not None else "-"
        cells = []
        for f in FILTERS:
            s = row[f]["fit_pct"]
            cells.append(f"{s['mean']:8.2f} [{s['lo']:6.2f},{s['hi']:6.2f}]  "
                         f"{row[f]['rmse_mm']:6.2f} {row[f]['max_mm']:6.2f}")
        lines.append(f"{row['condition']:<{w}} {row['jitter_ms']:6.1f} {row['delay_ms']:7.1f} {row['loss']:5.2f} "
                     f"{paper:>6} | "
                     + " | ".join(f"{c:>39}" for c in cells))
    return "\n".join(lines)
