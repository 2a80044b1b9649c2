"""Bring your own estimator: what an estimator at the surgeon side is given, and what it gives back, per tick.

An estimator sits where the surgeon is (the master is local). It is given, in this order:

1. :meth:`Estimator.start` — the trial (:class:`TrialInfo`: name, rate, length, the instruments to estimate, the
   initial master and PSM rows, the names of the 38 values of a row, a seed) and the identified model
   (:class:`tikf.model.Model`, leave-one-user-out offline: never fitted to the trial's own user);
2. per tick k (tick 0 first, then 1, 2, … at the trial's rate):

   - :meth:`Estimator.on_command` — the master's command k as it is sent (``seq`` k, its 38-value row);
   - :meth:`Estimator.on_sample` — each PSM sample that arrived since the last tick (:class:`Sample`: its own robot
     tick ``seq`` j, ``echo`` c_j — the command in force when it was taken —, ``arrival`` = k, its 38-value row),
     in order of arrival;
   - :meth:`Estimator.tick` — returns, per instrument side (``"right"``, ``"left"``), an :class:`Estimate` (or a
     mapping with its field names): ``now`` — where the instrument is at tick k, a position (3,) in metres — with
     an optional ``var`` (3,) or covariance (3, 3), an optional ``commanded`` (where it will be once the commands
     sent are executed) with ``commanded_var``, and optionally an orientation (``quat``: w, x, y, z; ``quat_cov``
     3 × 3 on the tangent space) and a jaw (``jaw`` rad, ``jaw_var``); or ``None``: no estimate this tick — the
     display then shows the newest sample received (counted ``no_estimate``).

An estimator may also have the optional batch method ``run_offline(run)`` (:class:`OfflineRun`, the whole trial's
commands and arrivals at once) returning the same estimates for every tick as arrays (:func:`run_per_tick` gives
its shape): the built-ins (:mod:`tikf.estimators.builtin`) use it for their compiled whole-trial kernels, and
give the same numbers through the per-tick methods (tested to 1e-9). Offline, the evaluation calls ``run_offline``
where an estimator has it, else drives the per-tick methods (:func:`run_per_tick`); live, the patient-estimator
drives the per-tick methods from its own loop with what really arrived.

One class runs offline (``tikf reproduce --estimator module:Class``) and live (``tikf patient-estimator
--estimator module:Class``): it is instantiated with no arguments once per trial run. Its name in the tables and
the JSON is its class attribute ``name`` (default: the class name).
"""

from __future__ import annotations

import importlib
import importlib.util
import re
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from tikf.errors import TikfError

SIDES = ("right", "left")
BUILTIN_NAMES = ("tikf", "paper", "zoh", "dr")
METHODS = ("start", "on_command", "on_sample", "tick")


class EstimatorError(TikfError):
    """A given estimator cannot be used: names it and says what is wrong (import, method, exception, shape, NaN)."""


@dataclass(frozen=True)
class TrialInfo:
    """The trial an estimator follows. Rows are the wire's 38 values (``mtm_columns``/``psm_columns`` name them:
    ``mtm_left.pos.x`` … ``mtm_right.grip``, ``psm_left.pos.x`` … ``psm_right.grip``; positions m, rotation matrices
    row-major, velocities, grips rad)."""

    name: str
    rate_hz: float
    n_samples: int
    sides: tuple[str, ...]  # the instruments to estimate, right first
    initial_mtm: np.ndarray  # (38,) the master at sample 0
    initial_psm: np.ndarray  # (38,) the instruments at sample 0
    mtm_columns: tuple[str, ...]
    psm_columns: tuple[str, ...]
    history: int = 64  # ticks back a late sample is still worth applying (both links' delays)
    seed: int = 0  # for an estimator that draws random numbers: seed them with this
    task: str = ""
    user: str = ""


@dataclass(frozen=True)
class Sample:
    """A PSM sample as it reaches the surgeon side: taken at robot tick ``seq`` with command ``echo`` in force,
    delivered at estimator tick ``arrival``; ``row``: its 38 values."""

    seq: int
    echo: int
    arrival: int
    row: np.ndarray


@dataclass
class Estimate:
    """One instrument's estimate at one tick (positions m, variances m²; quaternions w, x, y, z, their covariance
    rad² on the tangent space; jaw rad, rad²). Only ``now`` is required."""

    now: Any
    var: Any = None  # (3,) per-axis variance, or (3, 3) covariance (scored by its diagonal)
    commanded: Any = None
    commanded_var: Any = None
    quat: Any = None
    quat_cov: Any = None
    commanded_quat: Any = None
    commanded_quat_cov: Any = None
    jaw: Any = None
    jaw_var: Any = None
    commanded_jaw: Any = None
    commanded_jaw_var: Any = None


FIELDS = tuple(f.name for f in fields(Estimate))
# per field: the shape of one tick's value (() a scalar); a variance may also be a full covariance
SHAPES = {"now": (3,), "var": (3,), "commanded": (3,), "commanded_var": (3,), "quat": (4,), "quat_cov": (3, 3),
          "commanded_quat": (4,), "commanded_quat_cov": (3, 3), "jaw": (), "jaw_var": (), "commanded_jaw": (),
          "commanded_jaw_var": ()}
VARIANCE_OF = {"var": "now", "commanded_var": "commanded", "quat_cov": "quat", "commanded_quat_cov": "commanded_quat",
               "jaw_var": "jaw", "commanded_jaw_var": "commanded_jaw"}


@runtime_checkable
class Estimator(Protocol):
    """What tikf calls (module docstring). ``run_offline(run: OfflineRun) -> {side: {field: array}}`` is optional."""

    name: str

    def start(self, trial: TrialInfo, model) -> None: ...

    def on_command(self, seq: int, row: np.ndarray) -> None: ...

    def on_sample(self, sample: Sample) -> None: ...

    def tick(self, k: int) -> Mapping[str, Estimate | Mapping] | None: ...


class OfflineRun:
    """One trial through the loop, as the surgeon side sees it (never the truth): every command ``mtm`` (N, 38),
    row k sent at tick k; the PSM samples that arrive, in order of arrival — ``z_seq`` (own tick), ``z_echo``
    (command in force), ``z_tick`` (arrival tick), ``psm`` (M, 38) their rows. ``prepared``: the evaluation's arrays
    for the built-ins (private); ``memo``: what estimators of one run share (the built-ins' pose run). ``psm_of``:
    instead of ``psm``, a (N, 38) array whose row c is the row of a sample with echo c (a recording at the command
    in force: the rows are taken from it when first needed)."""

    def __init__(self, trial: TrialInfo, model, mtm: np.ndarray, z_seq: np.ndarray, z_echo: np.ndarray,
                 z_tick: np.ndarray, psm: np.ndarray | None = None, prepared=None, psm_of: np.ndarray | None = None):
        self.trial, self.model, self.mtm = trial, model, mtm
        self.z_seq, self.z_echo, self.z_tick = z_seq, z_echo, z_tick
        self._psm, self._psm_of = psm, psm_of
        self.prepared = prepared
        self.memo: dict = {}

    @property
    def psm(self) -> np.ndarray:
        if self._psm is None:
            self._psm = np.ascontiguousarray(self._psm_of[self.z_echo]) if self._psm_of is not None else \
                np.zeros((0, 38))
        return self._psm

    @property
    def n(self) -> int:
        return self.mtm.shape[0]

    def psm_by_echo(self) -> np.ndarray:
        """(N, 38): row 0 the initial PSM row, row c the row of a sample that arrived with echo c (every sample of one
        echo carries the same row), zeros where none arrived — what the built-ins' kernels read (a view of
        :meth:`kin_known`)."""
        return self.kin_known()[:, 38:]

    def kin_known(self) -> np.ndarray:
        """(N, 76): the master's rows beside :meth:`psm_by_echo` — the trial's 76-column layout, known part only."""
        K = self.memo.get("kin_known")
        if K is None:
            K = self.memo["kin_known"] = np.zeros((self.n, 76))
            K[:, :38] = self.mtm
            K[0, 38:] = self.trial.initial_psm
            if self.z_echo.size:
                K[self.z_echo, 38:] = self._psm_of[self.z_echo] if self._psm is None and self._psm_of is not None \
                    else self.psm
        return K


# ------------------------------------------------------------------------------------------------ loading
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


@dataclass(frozen=True)
class Spec:
    """A given estimator: how it was named (``module:Class`` or ``path/file.py:Class``), its class, its name."""

    spec: str
    cls: type
    name: str

    def make(self):
        """A fresh instance (one per trial run); EstimatorError naming it when its constructor raises."""
        try:
            return self.cls()
        except Exception as e:  # noqa: BLE001 — anything an outside class raises is reported, not a traceback
            raise EstimatorError(f"estimator {self.spec}: {self.cls.__name__}() raised {_exc(e)}") from None


def _exc(e: BaseException) -> str:
    msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
    return f"{type(e).__name__}: {msg}" if msg else type(e).__name__


def _import(spec: str, where: str):
    if where.endswith(".py") or "/" in where:
        path = Path(where)
        if not path.is_file():
            raise EstimatorError(f"estimator {spec}: cannot import {where}: no such file")
        modname = f"tikf_user_estimator_{abs(hash(str(path.resolve())))}"
        try:
            module_spec = importlib.util.spec_from_file_location(modname, path)
            module = importlib.util.module_from_spec(module_spec)
            sys.modules[modname] = module
            module_spec.loader.exec_module(module)
        except Exception as e:  # noqa: BLE001
            sys.modules.pop(modname, None)
            raise EstimatorError(f"estimator {spec}: cannot import {where}: {_exc(e)}") from None
        return module
    try:
        return importlib.import_module(where)
    except Exception as e:  # noqa: BLE001
        raise EstimatorError(f"estimator {spec}: cannot import module {where}: {_exc(e)}") from None


def load(spec: str, taken: tuple[str, ...] = ()) -> Spec:
    """The estimator class named by ``spec`` — ``module:Class`` or ``path/to/file.py:Class`` — checked: importable,
    a class with the protocol's methods, a usable name not among ``taken`` (the built-ins' and others' names).
    EstimatorError naming it otherwise."""
    where, sep, attr = spec.rpartition(":")
    if not sep or not where or not attr:
        raise EstimatorError(f"estimator {spec}: expected module:Class or path/to/file.py:Class")
    module = _import(spec, where)
    cls = getattr(module, attr, None)
    if cls is None:
        raise EstimatorError(f"estimator {spec}: {where} has no {attr}")
    if not isinstance(cls, type):
        raise EstimatorError(f"estimator {spec}: {attr} is a {type(cls).__name__}, not a class")
    missing = [m for m in METHODS if not callable(getattr(cls, m, None))]
    if missing:
        raise EstimatorError(f"estimator {spec}: {attr} lacks the method{'s' if len(missing) > 1 else ''} "
                             f"{', '.join(missing)} (an estimator has {', '.join(METHODS)}; see tikf.estimators)")
    name = getattr(cls, "name", None) or attr
    if not isinstance(name, str) or not _NAME.match(name) or name.endswith("_commanded"):
        raise EstimatorError(f"estimator {spec}: name {name!r} is not usable (letters, digits, _; not ending "
                             "in _commanded)")
    if name in BUILTIN_NAMES or name in taken:
        raise EstimatorError(f"estimator {spec}: its name {name!r} is taken (built-ins: {', '.join(BUILTIN_NAMES)}; "
                             "give the class another `name`)")
    return Spec(spec, cls, name)


def load_all(specs) -> list[Spec]:
    """Every ``--estimator`` given, in order, with distinct names."""
    out: list[Spec] = []
    for s in specs or ():
        out.append(load(s, tuple(o.name for o in out)))
    return out


# ------------------------------------------------------------------------------------------------ one tick's answer
def check_tick(who: str, k: int, got, sides: tuple[str, ...]) -> dict[str, dict] | None:
    """One tick's answer as ``{side: {field: float array}}`` (None: no estimate), or EstimatorError naming ``who``,
    the tick, the side and the field: not a mapping of the trial's sides, a field of the wrong shape, a number
    that is not finite, a negative variance."""
    if got is None:
        return None
    if not isinstance(got, Mapping):
        raise EstimatorError(f"estimator {who}: tick {k}: returned a {type(got).__name__}, expected a mapping "
                             f"{{side: Estimate}} for {', '.join(sides)} (or None)")
    out = {}
    for side in sides:
        if side not in got:
            raise EstimatorError(f"estimator {who}: tick {k}: no estimate of the {side} instrument (return one for "
                                 f"each of {', '.join(sides)}, or None for the whole tick)")
        e = got[side]
        d = {f: getattr(e, f) for f in FIELDS} if isinstance(e, Estimate) else e
        if not isinstance(d, Mapping):
            raise EstimatorError(f"estimator {who}: tick {k}, {side}: a {type(e).__name__}, expected an Estimate "
                                 "or a mapping of its fields")
        bad = [f for f in d if f not in SHAPES]
        if bad:
            raise EstimatorError(f"estimator {who}: tick {k}, {side}: unknown field {bad[0]!r} (fields: "
                                 f"{', '.join(FIELDS)})")
        out[side] = _fields(who, f"tick {k}, {side}", d)
    return out


_NONNEG = frozenset(f for f in VARIANCE_OF if f not in ("quat_cov", "commanded_quat_cov"))
_MAY_BE_COV = frozenset(("var", "commanded_var"))


def _fields(who: str, where: str, d: Mapping) -> dict[str, np.ndarray]:
    """The fields of one side's answer as float arrays, checked: shapes per field, then every number finite and every
    variance non-negative in one pass (a tick of a live estimator costs microseconds here); the first bad field
    named."""
    if d.get("now") is None:
        raise EstimatorError(f"estimator {who}: {where}: no `now` position")
    res = {}
    for f, v in d.items():
        if v is None:
            continue
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            raise EstimatorError(f"estimator {who}: {where}: {f} is not numbers ({type(v).__name__})") from None
        want = SHAPES[f]
        if a.shape != want:
            if f in _MAY_BE_COV and a.shape == (3, 3):
                a = np.diagonal(a).copy()
            else:
                raise EstimatorError(f"estimator {who}: {where}: {f} has shape {a.shape}, expected {want}"
                                     + (" or (3, 3)" if f in _MAY_BE_COV else ""))
        res[f] = a
    vals = list(res.values())
    if not np.isfinite(np.concatenate([a.ravel() for a in vals]).sum()):  # a NaN or inf somewhere (or an overflow)
        for f, a in res.items():
            if not np.all(np.isfinite(a)):
                raise EstimatorError(f"estimator {who}: {where}: {f} is not finite ({a.tolist()})")
    nonneg = [f for f in res if f in _NONNEG]
    if nonneg and np.concatenate([res[f].ravel() for f in nonneg]).min() < 0:  # one look at every variance
        f = next(f for f in nonneg if np.any(res[f] < 0))
        raise EstimatorError(f"estimator {who}: {where}: {f} is negative ({res[f].tolist()})")
    for var, of in VARIANCE_OF.items():
        if var in res and of not in res:
            raise EstimatorError(f"estimator {who}: {where}: {var} without {of}")
    return res


def check_series(who: str, out, sides: tuple[str, ...], n: int) -> dict[str, dict]:
    """A ``run_offline`` answer checked as :func:`check_tick` checks a tick's: per side, per field an array of ``n``
    ticks (N, *shape)."""
    if not isinstance(out, Mapping):
        raise EstimatorError(f"estimator {who}: run_offline returned a {type(out).__name__}, expected {{side: "
                             "{field: array}}")
    res = {}
    for side in sides:
        if side not in out or not isinstance(out[side], Mapping):
            raise EstimatorError(f"estimator {who}: run_offline: no estimates of the {side} instrument")
        s = {}
        for f, v in out[side].items():
            if f not in SHAPES:  # extras (a built-in's age, counters) pass through
                s[f] = v
                continue
            a = np.asarray(v, dtype=np.float64)
            want = (n, *SHAPES[f])
            if f in ("var", "commanded_var") and a.shape == (n, 3, 3):
                a = np.diagonal(a, axis1=1, axis2=2).copy()
            if a.shape != want:
                raise EstimatorError(f"estimator {who}: run_offline, {side}: {f} has shape {a.shape}, expected {want}")
            if not np.all(np.isfinite(a)):
                bad = int(np.argmax(~np.all(np.isfinite(a.reshape(n, -1)), axis=1)))
                raise EstimatorError(f"estimator {who}: run_offline, {side}: {f} is not finite at tick {bad}")
            s[f] = a
        if "now" not in s:
            raise EstimatorError(f"estimator {who}: run_offline, {side}: no `now` positions")
        res[side] = s
    return res


# ------------------------------------------------------------------------------------------------ the per-tick path
def newest_fallback(sides, pos_cols: dict, rot_cols: dict, jaw_cols: dict, row: np.ndarray) -> dict:
    """What a display shows for a tick without an estimate: the newest sample's position (and its rotation as a
    quaternion, its jaw) of each side, from its 38-value ``row``."""
    from tikf import pose

    out = {}
    for side in sides:
        d = {"now": row[pos_cols[side]].copy()}
        if side in rot_cols:
            d["quat"] = pose.quat(pose.project(row[rot_cols[side]].reshape(3, 3)))
        if side in jaw_cols:
            d["jaw"] = np.float64(row[jaw_cols[side]])
        out[side] = d
    return out


def wire_columns(side: str) -> tuple[np.ndarray, np.ndarray, int]:
    """(position, rotation, grip) indices of instrument ``side`` in a 38-value PSM row."""
    from tikf.data.columns import column_slice

    p, r, g = (column_slice(f"psm_{side}.{q}") for q in ("pos", "rot", "grip"))
    return np.arange(p.start, p.stop) - 38, np.arange(r.start, r.stop) - 38, g.start - 38


class Driver:
    """Drives one estimator instance through a trial tick by tick — the same calls offline and live — and keeps
    what it answered, checked (:func:`check_tick`); a tick without an estimate shows the newest sample received.
    ``fields_of``: the fields the first estimate had; every later one must have the same."""

    def __init__(self, who: str, est, trial: TrialInfo, model, pose_sides: tuple[str, ...] = ()):
        self.who, self.est, self.trial = who, est, trial
        self.sides = trial.sides
        cols = {s: wire_columns(s) for s in self.sides}
        self.pos_cols = {s: c[0] for s, c in cols.items()}
        self.rot_cols = {s: c[1] for s, c in cols.items() if s in pose_sides}
        self.jaw_cols = {s: c[2] for s, c in cols.items() if s in pose_sides}
        self.newest = (-1, np.asarray(trial.initial_psm, dtype=np.float64))
        self.fields_of: tuple | None = None
        self.no_estimate = 0
        self.call("start", trial, model)

    def call(self, method: str, *args):
        try:
            return getattr(self.est, method)(*args)
        except EstimatorError:
            raise
        except Exception as e:  # noqa: BLE001
            raise EstimatorError(f"estimator {self.who}: {method}() raised {_exc(e)}") from None

    def command(self, seq: int, row: np.ndarray) -> None:
        self.call("on_command", int(seq), row)

    def sample(self, s: Sample) -> None:
        if s.seq > self.newest[0]:
            self.newest = (s.seq, s.row)
        self.call("on_sample", s)

    def fallback(self) -> dict:
        return newest_fallback(self.sides, self.pos_cols, self.rot_cols, self.jaw_cols,
                               np.asarray(self.newest[1], dtype=np.float64))

    def tick(self, k: int) -> tuple[dict, bool]:
        """(per side its fields, whether the estimator gave them): tick ``k``'s estimate, or the newest sample's."""
        got = check_tick(self.who, k, self.call("tick", int(k)), self.sides)
        if got is None:
            self.no_estimate += 1
            return self.fallback(), False
        keys = tuple(tuple(sorted(got[s])) for s in self.sides)
        if self.fields_of is None:
            self.fields_of = keys
        elif keys != self.fields_of:
            raise EstimatorError(f"estimator {self.who}: tick {k}: gave the fields {keys}, earlier ticks "
                                 f"{self.fields_of} (give the same fields every tick)")
        return got, True


def run_per_tick(who: str, est, run: OfflineRun, pose_sides: tuple[str, ...] = ()) -> dict[str, dict]:
    """The per-tick path offline: ``est`` started on ``run.trial``, then per tick k command k, the samples that
    arrive at k (none at tick 0: as the built-ins' kernels, a sample is first usable at tick 1), ``tick(k)``
    (:func:`feed_of`, :func:`drive`). Returns ``{side: {field: (N, *shape) array}}`` and ``"no_estimate"`` (ticks
    without one) per side; a tick without an estimate holds the newest sample's position (orientation, jaw) and,
    for a variance the estimator gives, its last one."""
    return drive(Driver(who, est, run.trial, run.model, pose_sides), feed_of(run), run.n)


def feed_of(run: OfflineRun):
    """What the surgeon side is given at each tick of ``run``, in order: (k, [(kind, seq, echo, row), …]) with kind 0
    a command (echo: its own seq), 1 a sample; command k first, then the samples that arrive at k."""
    e, z_tick = 0, run.z_tick
    for k in range(run.n):
        events = [(0, k, k, run.mtm[k])]
        while e < z_tick.size and z_tick[e] <= k:
            if k and z_tick[e] == k:
                events.append((1, int(run.z_seq[e]), int(run.z_echo[e]), run.psm[e]))
            e += 1
        yield k, events


def drive(drv: Driver, feed, n: int) -> dict[str, dict]:
    """Feed ``drv`` tick by tick (``feed``: (k, events) as :func:`feed_of` gives, or as a live estimator recorded
    them) and keep its answers as arrays of ``n`` ticks (module docstring; :func:`run_per_tick`)."""
    sides = drv.sides
    series: dict[str, dict] = {s: {} for s in sides}
    last: dict[str, dict] = {s: {} for s in sides}
    for k, events in feed:
        for kind, seq, echo, row in events:  # each row the estimator's own copy: it may keep or change it
            if kind == 0:
                drv.command(seq, np.array(row, dtype=np.float64))
            else:
                drv.sample(Sample(int(seq), int(echo), k, np.array(row, dtype=np.float64)))
        got, given = drv.tick(k)
        for i, side in enumerate(sides):
            d = got[side] if given else hold(got[side], last[side], drv.fields_of[i] if drv.fields_of else ())
            if given:
                last[side] = d
            for f, v in d.items():
                arr = series[side].get(f)
                if arr is None:
                    arr = series[side][f] = np.zeros((n, *SHAPES[f]))
                arr[k] = v
    for i, side in enumerate(sides):
        if drv.fields_of is not None:  # the fallback's own fields before the first estimate: not the estimator's
            series[side] = {f: v for f, v in series[side].items() if f in drv.fields_of[i]}
        series[side]["no_estimate"] = drv.no_estimate
    return series


def hold(fallback: dict, last: dict, keys: tuple[str, ...]) -> dict:
    """A tick without an estimate, in the estimator's own fields ``keys``: the newest sample's position (rotation,
    jaw) for ``now`` and ``commanded`` alike, the variances it gave last (zero before any)."""
    out = dict(fallback)
    for f in keys:
        if f in VARIANCE_OF:
            out[f] = last.get(f, np.zeros(SHAPES[f]))
        elif f not in out:
            base = f.removeprefix("commanded_")
            out[f] = fallback.get("now" if base == "commanded" else base, np.zeros(SHAPES[f]))
    return {f: out[f] for f in (keys or out)}


def factory(spec_or_cls) -> Callable[[], Any]:
    """A callable making fresh instances: a :class:`Spec`'s ``make`` or a class."""
    return spec_or_cls.make if isinstance(spec_or_cls, Spec) else spec_or_cls


def trial_info(trial, sides: tuple[str, ...], history: int, seed: int = 0) -> TrialInfo:
    """The :class:`TrialInfo` of a :class:`tikf.data.trial.Trial` (76 columns: the master's 38, the PSM's 38)."""
    from tikf.data.columns import column_names

    names = column_names()
    return TrialInfo(name=trial.name, rate_hz=float(trial.rate_hz), n_samples=len(trial), sides=tuple(sides),
                     initial_mtm=np.ascontiguousarray(trial.kin[0, :38]), initial_psm=np.ascontiguousarray(
                         trial.kin[0, 38:]), mtm_columns=tuple(names[:38]), psm_columns=tuple(names[38:]),
                     history=int(history), seed=int(seed), task=trial.task, user=trial.user)


def offline_run(trial, loop, model, sides: tuple[str, ...], history: int, seed: int = 0,
                prepared=None) -> OfflineRun:
    """One run of ``trial`` through the loop (``loop``: a :class:`tikf.loop.LoopRun`) as the surgeon side sees it:
    the master rows, and each arriving sample's row — the recording at its command in force."""
    zs, ze, zt = (np.ascontiguousarray(a, dtype=np.int64) for a in (loop.z_seq, loop.z_echo, loop.z_tick))
    return OfflineRun(trial_info(trial, sides, history, seed), model, trial.kin[:, :38], zs, ze, zt, None, prepared,
                      psm_of=trial.kin[:, 38:])
