"""Sweeps: a grid of network conditions (delay × jitter × loss, per link in the two-way profile), each cell every
trial under that condition with n seeds, for every estimate of every instrument and component.

**Cells are independent.** A cell is one :func:`tikf.evaluate.evaluate_cell`: trial ti, seed si seeded
``run_seeds(base_seed, cell_id, si, ti)`` (:func:`tikf.loop.run_seeds`, as :func:`tikf.evaluate.evaluate` seeds
condition index ``cell_id``), ``cell_id`` a number made from the cell's conditions alone (:func:`cell_id`), the
history from them alone — so a cell's numbers depend on nothing else in the grid, and any cell recomputed alone
(:func:`compute_cell`) gives them again, on this machine or on any worker of a cluster.

**Resumable.** Each finished cell is one JSON line of ``<out>/cells.jsonl`` (appended by the process that runs the
sweep, never by a worker), keyed by the cell's context (task, trials and their data, model, profile, schedule,
phases, instruments: :func:`context`), conditions and seed set; a sweep started again computes only the cells it
lacks. The final JSON (:func:`document`) holds every cell in grid order and nothing that depends on how or where it
ran, so the same sweep gives the same bytes locally and on a cluster.
"""

from __future__ import annotations

import hashlib
import json
from collections import OrderedDict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from tikf.errors import ConfigError, DataError
from tikf.network import Condition

COMPONENTS = ("position", "orientation", "jaw")
UNITS = {"position": "mm", "orientation": "deg", "jaw": "deg"}


def parse_values(text: str, flag: str, lo: float = 0.0, hi: float = 60_000.0) -> tuple[float, ...]:
    """``"0,50,100"`` or ``"0:200:50"`` (start:stop:step, stop included) → values; a ConfigError naming ``flag``."""
    try:
        if ":" in text:
            a, b, s = (float(x) for x in text.split(":"))
            if s <= 0 or b < a:
                raise ValueError("start:stop:step needs step > 0 and stop ≥ start")
            n = int(round((b - a) / s))
            vals = [round(a + i * s, 9) for i in range(n + 1) if a + i * s <= b + 1e-9]
        else:
            vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError as e:
        raise ConfigError(f"{flag} {text!r}: not a list of numbers (a,b,c or start:stop:step): {e}") from None
    if not vals:
        raise ConfigError(f"{flag} {text!r}: no values")
    bad = [v for v in vals if not lo <= v <= hi]
    if bad:
        raise ConfigError(f"{flag} {text!r}: {bad[0]:g} is outside [{lo:g}, {hi:g}]")
    if len(set(vals)) != len(vals):
        raise ConfigError(f"{flag} {text!r}: a value is repeated")
    return tuple(vals)


@dataclass(frozen=True)
class Grid:
    """The backward (feedback) link's delays, jitters and losses; the forward (command) link's, or None: the same
    condition as the backward link (two-way profile; the paper profile's forward link is perfect)."""

    delays_ms: tuple[float, ...]
    jitters_ms: tuple[float, ...] = (0.0,)
    losses: tuple[float, ...] = (0.0,)
    forward_delays_ms: tuple[float, ...] | None = None
    forward_jitters_ms: tuple[float, ...] | None = None
    forward_losses: tuple[float, ...] | None = None

    @property
    def per_link(self) -> bool:
        return any(v is not None for v in (self.forward_delays_ms, self.forward_jitters_ms, self.forward_losses))

    def cells(self) -> list[tuple[Condition, Condition | None]]:
        """Every (backward, forward or None) condition pair, in grid order (forward, then jitter, delay, loss)."""
        back = [(j, d, p) for j in self.jitters_ms for d in self.delays_ms for p in self.losses]
        if not self.per_link:
            return [(_cond(d, j, p), None) for j, d, p in back]
        fd = self.forward_delays_ms or self.delays_ms
        fj = self.forward_jitters_ms or self.jitters_ms
        fl = self.forward_losses or self.losses
        fwd = [(j, d, p) for j in fj for d in fd for p in fl]
        return [(_cond(d, j, p), _cond(fd_, fj_, fp, "fwd ")) for fj_, fd_, fp in fwd for j, d, p in back]

    def describe(self) -> dict:
        return {k: (list(v) if v is not None else None) for k, v in self.__dict__.items()}


def _cond(delay: float, jitter: float, loss: float, prefix: str = "") -> Condition:
    return Condition(name=f"{prefix}j{jitter:g}/d{delay:g}ms/loss{loss:g}", delay_ms=delay, jitter_ms=jitter,
                     loss=loss)


def _params(c: Condition | None) -> dict | None:
    return None if c is None else {k: v for k, v in c.model_dump().items() if k not in ("name", "paper_fit_pct")}


def _digest(doc) -> str:
    return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def cell_id(backward: Condition, forward: Condition | None) -> int:
    """The condition index a cell's runs are seeded with: 32 bits of the SHA-256 of its conditions' parameters (not
    their names, nor the grid: a cell keeps its numbers in any grid)."""
    return int(_digest({"backward": _params(backward), "forward": _params(forward)})[:8], 16)


def cell_key(context_digest: str, backward: Condition, forward: Condition | None, base_seed: int,
             n_seeds: int) -> str:
    """A cell's key in the store: its context, conditions and seed set."""
    return _digest({"context": context_digest, "backward": _params(backward), "forward": _params(forward),
                    "base_seed": base_seed, "n_seeds": n_seeds})[:24]


def data_digest(trials) -> str:
    """SHA-256 over the trials' names, rates and kinematics (a changed file changes every key)."""
    h = hashlib.sha256()
    for t in trials:
        h.update(f"{t.name}|{t.rate_hz!r}|{t.kin.shape}".encode())
        h.update(t.kin.tobytes())
    return h.hexdigest()


def model_digest(models) -> str:
    """SHA-256 over the models' files (a :class:`ByUser`'s by user): identified otherwise, the cells are new."""
    items = sorted(models.items()) if isinstance(models, dict) else [("", models)]
    return hashlib.sha256("".join(f"{u}:{m.to_json()}" for u, m in items).encode()).hexdigest()


def context(task: str, trials, model_info: dict, profile: str, schedule: str, tick_phase: float,
            robot_phase: float, arm: str, models=None) -> dict:
    """What a cell's numbers depend on besides its conditions and seeds (``models``: their digest too)."""
    return {"task": task, "trials": [t.name for t in trials], "data": data_digest(trials), "model": model_info,
            "models": None if models is None else model_digest(models), "profile": profile, "schedule": schedule,
            "tick_phase": tick_phase, "robot_phase": robot_phase, "arm": arm, "rate_hz": trials[0].rate_hz}


class ByUser(dict):
    """Leave-one-user-out models as a picklable function of a trial: ``self[trial.user]``."""

    def __call__(self, trial):
        return self[trial.user]


@dataclass
class Shared:
    """What every cell of one task shares (sent to each worker once)."""

    trials: list
    models: object  # a model, or a ByUser
    n_seeds: int
    base_seed: int
    schedule: str
    profile: str
    tick_phase: float
    robot_phase: float
    arm: str
    context: str  # the context's digest
    task: str = ""


_PREPARED: OrderedDict = OrderedDict()  # (context digest, history) -> prepared trials, per process (a worker's too)
_KEEP = 4


def _prepared(sh: Shared, conds: list[Condition]):
    from tikf.evaluate import cell_history, prepare

    H = cell_history(conds, sh.trials[0].rate_hz, sh.profile)
    key = (sh.context, H)
    if key not in _PREPARED:
        _PREPARED[key] = prepare(sh.models, sh.trials, conds, sh.profile, sh.arm, H)[0]
        while len(_PREPARED) > _KEEP:
            _PREPARED.popitem(last=False)
    _PREPARED.move_to_end(key)
    return _PREPARED[key], H


def compute_cell(sh: Shared, key: str, backward: Condition, forward: Condition | None, workers: int = 1) -> dict:
    """One cell (module docstring) as its store record: key, task, context, conditions, seeds, cell_id and the
    evaluation's summary row (every instrument, component and estimate; ratios; coverage). BLAS runs one thread
    (:func:`one_blas_thread`)."""
    conds = [backward] + ([forward] if forward is not None else [])
    with one_blas_thread():
        prepared, H = _prepared(sh, conds)
        cid = cell_id(backward, forward)
        ev = _evaluate(sh, backward, forward, cid, H, workers, prepared)
    return {"key": key, "task": sh.task, "context": sh.context, "cell_id": cid, "condition": _params(backward),
            "forward": _params(forward), "base_seed": sh.base_seed, "seeds": sh.n_seeds, "history_steps": H,
            "runs": len(ev.runs), "instruments": list(ev.sides), "row": ev.summary()[0]}


def one_blas_thread():
    """A context in which BLAS runs one thread (threadpoolctl): what a Dask worker has, so that a cell's numbers are
    the same wherever it runs (threaded BLAS reductions change the last bits)."""
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1)


def _evaluate(sh: Shared, backward, forward, cid: int, H: int, workers: int, prepared):
    from tikf.evaluate import evaluate_cell

    return evaluate_cell(sh.models, sh.trials, backward, cid, n_seeds=sh.n_seeds, base_seed=sh.base_seed,
                         schedule=sh.schedule, profile=sh.profile, history=H, tick_phase=sh.tick_phase,
                         robot_phase=sh.robot_phase, arm=sh.arm, forward=forward, workers=workers,
                         prepared=prepared)


def _remote_cell(sh: Shared, key: str, backward: dict, forward: dict | None) -> dict:
    return compute_cell(sh, key, Condition(**backward), None if forward is None else Condition(**forward))


# ----------------------------------------------------------------------------------------------- the store
@dataclass
class CellStore:
    """``<out>/cells.jsonl``: one finished cell per line, appended by the sweeping process only."""

    path: Path
    cells: dict[str, dict] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @classmethod
    def open(cls, path) -> CellStore:
        """The store at ``path``: its complete lines (a line cut short by a crash is removed, and said; a repeated
        key is read once)."""
        from tikf.fileio import repair_lines

        st = cls(Path(path))
        cut = repair_lines(st.path)
        if cut:
            st.notes.append(f"{st.path}: removed an unfinished last line ({cut} bytes: a sweep cut short)")
        if st.path.is_file():
            for i, line in enumerate(st.path.read_text(encoding="utf-8").splitlines(), start=1):
                if not line.strip():
                    continue
                try:
                    rec = json.loads(line)
                    st.cells.setdefault(rec["key"], rec)
                except (ValueError, KeyError, TypeError):
                    raise DataError(st.path, f"line {i} is not a cell record (not this program's file?)", i) from None
        return st

    def add(self, rec: dict) -> bool:
        """Store ``rec`` unless its key is there (False then: nothing counted twice)."""
        from tikf.fileio import append_line

        if rec["key"] in self.cells:
            return False
        append_line(self.path, json.dumps(rec, sort_keys=True, separators=(",", ":"), allow_nan=False), "--out")
        self.cells[rec["key"]] = rec
        return True


# ----------------------------------------------------------------------------------------------- running
@dataclass
class Job:
    """One task's share of a sweep: what its cells share, and its cells (key, backward, forward) in grid order."""

    shared: Shared
    cells: list[tuple[str, Condition, Condition | None]]


def run(jobs: Sequence[Job], store: CellStore, client=None, workers: int = 1,
        progress: Callable[[int], object] | None = None) -> int:
    """Compute every cell the store lacks (each stored as it finishes); on ``client`` (a Dask client) or here with
    ``workers`` threads per cell. ``progress(n)`` after each cell. The cells computed."""
    todo = [(job, cell) for job in jobs for cell in job.cells if cell[0] not in store.cells]
    done = 0

    def finished(_key, rec):
        nonlocal done
        if store.add(rec):
            done += 1
        if progress is not None:
            progress(1)

    if client is None:
        for job, (key, b, f) in todo:
            finished(key, compute_cell(job.shared, key, b, f, workers=workers))
        return done
    from tikf import cluster

    for job in jobs:
        mine = [(key, (key, _params(b) | {"name": b.name}, None if f is None else _params(f) | {"name": f.name}))
                for j, (key, b, f) in todo if j is job]
        cluster.run(client, _remote_cell, job.shared, mine, finished, prefix=f"cell-{job.shared.task}")
    return done


def document(jobs: Sequence[Job], store: CellStore, grid: Grid, meta: dict) -> dict:
    """The sweep's JSON: ``meta`` (flags), the grid, and per task its context, instruments and every cell in grid
    order (its conditions, seeds, and per instrument and component each estimate's figures and the ratios)."""
    tasks = {}
    for job in jobs:
        cells = []
        for key, _b, _f in job.cells:
            rec = store.cells[key]
            cells.append({k: rec[k] for k in ("key", "cell_id", "condition", "forward", "base_seed", "seeds",
                                              "history_steps", "runs")} | {"figures": _figures(rec["row"])})
        first = store.cells[job.cells[0][0]]
        tasks[job.shared.task] = {"context": job.shared.context, "trials": [t.name for t in job.shared.trials],
                                  "instruments": first["instruments"], "cells": cells}
    return {**meta, "grid": grid.describe(), "tasks": tasks}


def _figures(row: dict) -> dict:
    """A summary row's figures without its position duplicate at the top level: losses observed and, per
    instrument and component, every estimate and the ratios."""
    keep = ("condition", "observed_loss", "forward_loss", "mean_age_steps", "runs")
    return {k: row[k] for k in keep} | {"instruments": row["instruments"]}


def value(cell: dict, side: str, comp: str, metric: str):
    """One figure of a document's cell: ``ratio_zoh``, ``ratio_dr``, ``coverage`` (tikf's ±2σ, %), or ``rmse``
    (tikf's, mm or degrees); None where absent."""
    part = cell["figures"]["instruments"].get(side, {}).get(comp)
    if not part:
        return None
    if metric == "ratio_zoh":
        return part["ratios"]["tikf_rmse_over_zoh"]
    if metric == "ratio_dr":
        return part["ratios"]["tikf_rmse_over_dr"]
    if metric == "coverage":
        c = part["tikf"].get("coverage_2sigma")
        return None if c is None else 100.0 * c
    return part["tikf"][f"rmse_{UNITS[comp]}"]


METRICS = (("ratio_zoh", "tikf / zoh RMSE"), ("ratio_dr", "tikf / dr RMSE"), ("coverage", "tikf ±2σ coverage %"),
           ("rmse", "tikf RMSE"))


def heatmaps(doc: dict, out_dir, sides: Iterable[str] | None = None) -> list[Path]:
    """One PNG per task, instrument and component: the metrics of :data:`METRICS` over delay (x) × loss (y), one
    row of panels per jitter and forward condition; written atomically. The files."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from tikf.fileio import atomic_output, ensure_dir

    out_dir = ensure_dir(out_dir, "--out")
    files = []
    for task, tdoc in doc["tasks"].items():
        cells = tdoc["cells"]
        delays = sorted({c["condition"]["delay_ms"] for c in cells})
        losses = sorted({c["condition"]["loss"] for c in cells})
        groups = sorted({(c["condition"]["jitter_ms"], json.dumps(c["forward"], sort_keys=True)) for c in cells})
        for side in sides or tdoc["instruments"]:
            for comp in COMPONENTS:
                if value(cells[0], side, comp, "rmse") is None:
                    continue
                fig, axes = plt.subplots(len(groups), len(METRICS), figsize=(4.2 * len(METRICS), 3.4 * len(groups)),
                                         squeeze=False)
                for gi, (jit, fwd) in enumerate(groups):
                    mine = [c for c in cells if c["condition"]["jitter_ms"] == jit
                            and json.dumps(c["forward"], sort_keys=True) == fwd]
                    for mi, (metric, label) in enumerate(METRICS):
                        M = np.full((len(losses), len(delays)), np.nan)
                        for c in mine:
                            v = value(c, side, comp, metric)
                            M[losses.index(c["condition"]["loss"]), delays.index(c["condition"]["delay_ms"])] = \
                                np.nan if v is None else v
                        _panel(axes[gi, mi], M, delays, losses, metric, label + (f" ({UNITS[comp]})"
                                                                               if metric == "rmse" else ""),
                               f"jitter {jit:g} ms" + ("" if fwd == "null" else f", forward {_fwd(fwd)}"))
                fig.suptitle(f"{task}, PSM {side}, {comp}: {doc.get('profile')} profile, {doc.get('seeds')} seeds, "
                             f"base seed {doc.get('seed')}")
                fig.tight_layout()
                path = out_dir / f"{task}-{side}-{comp}.png"
                with atomic_output(path, "--out") as f:
                    fig.savefig(f, format="png", dpi=90)
                plt.close(fig)
                files.append(path)
    return files


def _fwd(fwd_json: str) -> str:
    f = json.loads(fwd_json)
    return f"d{f['delay_ms']:g}/j{f['jitter_ms']:g}/loss{f['loss']:g}"


def _panel(ax, M, delays, losses, metric: str, label: str, title: str) -> None:
    import numpy as np

    cmap, vmin, vmax = {"ratio_zoh": ("RdYlGn_r", 0, 1.2), "ratio_dr": ("RdYlGn_r", 0, 1.2),
                        "coverage": ("RdYlGn", 80, 100)}.get(metric, ("viridis", None, None))
    im = ax.imshow(M, origin="lower", aspect="auto", cmap=cmap, vmin=vmin, vmax=vmax)
    ax.set_xticks(range(len(delays)), [f"{d:g}" for d in delays])
    ax.set_yticks(range(len(losses)), [f"{p:g}" for p in losses])
    ax.set_xlabel("delay ms")
    ax.set_ylabel("loss")
    ax.set_title(f"{label}\n{title}", fontsize=9)
    for (i, j), v in np.ndenumerate(M):
        if np.isfinite(v):
            ax.text(j, i, f"{v:.2f}" if metric != "coverage" else f"{v:.1f}", ha="center", va="center", fontsize=7)
    ax.figure.colorbar(im, ax=ax, fraction=0.046)


def warm_kernels() -> None:
    """Compile the evaluation's kernels into numba's cache (or load them from it): a two-way and a paper run of a
    short synthetic trial. Some kernels are ``fastmath``: compiled afresh in a process they are inlined into their
    callers and give last bits other than the same kernels loaded from the cache, so a sweep makes sure of the
    cache (in a child process) before any of its processes runs a cell: then every process loads the same code."""
    from tikf.data.synthetic import generate_trial
    from tikf.evaluate import evaluate
    from tikf.model import default_full
    from tikf.network import GilbertElliott

    trial = generate_trial(0, user="W", trial_no=1, duration_s=3.0)
    conds = [Condition(delay_ms=50, jitter_ms=10, loss=0.1),
             Condition(delay_ms=50, jitter_ms=10, ge=GilbertElliott(p=0.1, r=0.5))]
    for profile in ("two-way", "paper"):
        for schedule in ("packet", "paper"):
            evaluate(default_full(), [trial], conds, n_seeds=1, profile=profile, schedule=schedule, workers=1)


def warm_in_child() -> float:
    """:func:`warm_kernels` in a child process (this one then loads the kernels from the cache); its seconds."""
    import subprocess
    import sys
    import time

    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", "from tikf.sweep import warm_kernels; warm_kernels()"],
                       capture_output=True, text=True)
    if r.returncode != 0:
        from tikf.errors import TikfError

        raise TikfError(f"compiling the kernels failed: {(r.stderr.strip().splitlines() or ['?'])[-1]}")
    return time.perf_counter() - t0
