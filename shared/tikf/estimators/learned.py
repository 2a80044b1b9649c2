"""A learned predictor among the baselines: a ridge regression (scikit-learn) of how far each instrument has moved
since the newest sample received, from the master's motion since that sample's command and the sample's age.

At tick k, with the newest sample j (by its own tick; its echo c, its position z), the features of an instrument are
the master's position at ticks max(k − L, c) minus its position at c, for L in :data:`LAGS` (the commands since c,
as the forward link may have delivered them: the robot executes c_k ∈ [c, k]), and the ages k − j and k − c
(ticks). ``now`` = z + the predicted displacement; its variance the training residuals' mean square per axis at the
tick's age k − c (beyond :data:`MAX_AGE`, the last). The master that drives an instrument is the model's
(``tikf sysid``'s pairing).

**Trained like the models, leave-one-user-out**: for each user, a model fitted on the other users' trials only —
the trial of a user is estimated with the model that never saw that user (a trial of a user not in the file, e.g.
live, gets the model of every user). The training runs are the trials through the loop under every condition of
``table1``, ``table1-wan`` and ``bursty`` in both profiles, with seeds disjoint from any evaluation's (base seed
:data:`TRAIN_SEED`), ticks subsampled to at most ``max_rows`` rows; features standardized, the ridge penalty chosen
by leave-one-out cross-validation (``RidgeCV``, closed form: deterministic, no random draws at all).

**The file** (``tikf learn --out FILE``) is JSON, schema ``tikf.learned/1``: the features, and per model its
standardization, coefficients, intercept, variance table, training users, rows and seconds — arrays of numbers,
reconstructed on load (:func:`load`) into numpy and checked (schema, shapes, finite). No pickle: a file from an
untrusted source holds only numbers and strings and cannot run code. Inference is the same arithmetic without
scikit-learn (tested against its ``predict``).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tikf.data.columns import column_slice
from tikf.errors import ModelError
from tikf.estimators import OfflineRun, Sample, TrialInfo
from tikf.fileio import read_json_object

SCHEMA = "tikf.learned/1"
LAGS = (0, 1, 2, 3, 4, 6, 8, 12)
MAX_AGE = 30  # ticks: the variance table's length
TRAIN_SEED = 7_000_003  # training draws' base seed: disjoint from evaluation seeds (0, 1, … by default)
ALPHAS = (1e-3, 1e-2, 0.1, 1.0, 10.0, 100.0, 1e3, 1e4)
N_FEATURES = 3 * len(LAGS) + 2


@dataclass(frozen=True)
class Ridge:
    """One trained predictor: standardization, coefficients (3 × F), intercept (3,), variance by age (MAX_AGE+1 × 3)."""

    mean: np.ndarray
    scale: np.ndarray
    coef: np.ndarray
    intercept: np.ndarray
    var_by_age: np.ndarray
    users: tuple[str, ...]
    alpha: float
    rows: int
    seconds: float

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Displacements (n, 3) for features (n, F)."""
        return ((X - self.mean) / self.scale) @ self.coef.T + self.intercept

    def to_doc(self) -> dict:
        return {"mean": self.mean.tolist(), "scale": self.scale.tolist(), "coef": self.coef.tolist(),
                "intercept": self.intercept.tolist(), "var_by_age": self.var_by_age.tolist(),
                "users": list(self.users), "alpha": self.alpha, "rows": self.rows, "seconds": round(self.seconds, 3)}


@dataclass(frozen=True)
class LearnedFile:
    """A ``tikf.learned/1`` file: the model of every user (``all``) and one per held-out user (``by_user``)."""

    rate_hz: float
    all: Ridge
    by_user: dict[str, Ridge]
    extra: dict

    def for_user(self, user: str) -> Ridge:
        """The model that never saw ``user``'s trials (that of every user when ``user`` is not in the file)."""
        return self.by_user.get(user, self.all)

    def to_json(self) -> str:
        return json.dumps({"schema": SCHEMA, "family": "ridge", "lags": list(LAGS), "max_age": MAX_AGE,
                           "rate_hz": self.rate_hz, "all": self.all.to_doc(),
                           "by_user": {u: m.to_doc() for u, m in sorted(self.by_user.items())}, "extra": self.extra},
                          indent=1)


def _ridge_of(doc, where: str) -> Ridge:
    if not isinstance(doc, dict):
        raise ModelError(f"{where}: expected an object")

    def arr(key, shape):
        try:
            a = np.asarray(doc[key], dtype=np.float64)
        except KeyError:
            raise ModelError(f"{where}.{key}: missing") from None
        except (TypeError, ValueError):
            raise ModelError(f"{where}.{key}: not an array of numbers") from None
        if a.shape != shape:
            raise ModelError(f"{where}.{key}: shape {a.shape}, expected {shape}")
        if not np.all(np.isfinite(a)):
            raise ModelError(f"{where}.{key}: not finite")
        return a

    F = N_FEATURES
    scale = arr("scale", (F,))
    if np.any(scale <= 0):
        raise ModelError(f"{where}.scale: must be positive")
    var = arr("var_by_age", (MAX_AGE + 1, 3))
    if np.any(var < 0):
        raise ModelError(f"{where}.var_by_age: negative")
    users = doc.get("users", [])
    if not isinstance(users, list) or not all(isinstance(u, str) for u in users):
        raise ModelError(f"{where}.users: expected a list of names")
    return Ridge(arr("mean", (F,)), scale, arr("coef", (3, F)), arr("intercept", (3,)), var, tuple(users),
                 float(doc.get("alpha", 0.0)), int(doc.get("rows", 0)), float(doc.get("seconds", 0.0)))


def load(path: str | Path) -> LearnedFile:
    """A ``tikf.learned/1`` file, checked; ModelError naming the file and the first thing wrong."""
    path = Path(path)
    doc = read_json_object(path, "learned-predictor file", ModelError)
    if doc.get("schema") != SCHEMA:
        raise ModelError(f"{path}: schema {doc.get('schema')!r}, expected {SCHEMA!r} (made by `tikf learn`)")
    if doc.get("lags") != list(LAGS) or doc.get("max_age") != MAX_AGE:
        raise ModelError(f"{path}: features (lags {doc.get('lags')}, max_age {doc.get('max_age')}) are not this "
                         f"version's ({list(LAGS)}, {MAX_AGE})")
    by_user = doc.get("by_user", {})
    if not isinstance(by_user, dict):
        raise ModelError(f"{path}: by_user: expected an object")
    rate = doc.get("rate_hz")
    if not isinstance(rate, int | float) or not rate > 0:
        raise ModelError(f"{path}: rate_hz: expected a positive number")
    return LearnedFile(float(rate), _ridge_of(doc.get("all"), f"{path}: all"),
                       {str(u): _ridge_of(m, f"{path}: by_user.{u}") for u, m in by_user.items()},
                       doc.get("extra", {}) if isinstance(doc.get("extra"), dict) else {})


# ------------------------------------------------------------------------------------------------ features
def master_positions(rows: np.ndarray, mtm: str) -> np.ndarray:
    """(N, 3) positions of master arm ``mtm`` (``mtm_left``/``mtm_right``) in 38-value master rows."""
    sl = column_slice(f"{mtm}.pos")
    return rows[:, sl]


def newest_per_tick(n: int, z_seq, z_echo, z_tick) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per tick (j, c, e): the newest sample received by then (by its own tick j; its echo c; its event index e, -1
    for the initial state) — a sample first usable at tick 1, as the built-ins' kernels."""
    j, c, ev = np.zeros(n, np.int64), np.zeros(n, np.int64), np.full(n, -1, np.int64)
    bj, bc, be, e = 0, 0, -1, 0
    for k in range(n):
        while e < z_tick.size and z_tick[e] <= k:
            if k and z_tick[e] == k and z_seq[e] > bj:
                bj, bc, be = int(z_seq[e]), int(z_echo[e]), e
            e += 1
        j[k], c[k], ev[k] = bj, bc, be
    return j, c, ev


def features(m: np.ndarray, k: np.ndarray, j: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(n, F): master positions ``m`` (N, 3) at ticks max(k − L, c) minus at c for every lag, then k − j, k − c."""
    cols = [m[np.maximum(k - L, c)] - m[c] for L in LAGS]
    return np.hstack([*cols, (k - j)[:, None].astype(np.float64), (k - c)[:, None].astype(np.float64)])


def feature_row(m_hist: np.ndarray, k: int, j: int, c: int) -> np.ndarray:
    """One tick's features (F,), as :func:`features`."""
    out = np.empty(N_FEATURES)
    base = m_hist[c]
    for i, L in enumerate(LAGS):
        out[3 * i:3 * i + 3] = m_hist[max(k - L, c)] - base
    out[-2], out[-1] = k - j, k - c
    return out


# ------------------------------------------------------------------------------------------------ the estimator
class Learned:
    """The learned predictor through :mod:`tikf.estimators` (position ``now`` and its variance). Its file is the
    class attribute ``path`` (:func:`estimator_class` makes such a class; ``tikf reproduce --learned FILE``)."""

    name = "learned"
    path: str | None = None
    _cache: dict = {}

    @classmethod
    def file(cls) -> LearnedFile:
        if not cls.path:
            raise ModelError("the learned predictor needs its file: `tikf learn --out FILE`, then --learned FILE")
        key = str(Path(cls.path).resolve())
        if key not in Learned._cache:
            Learned._cache[key] = load(cls.path)
        return Learned._cache[key]

    def start(self, trial: TrialInfo, model) -> None:
        f = self.file()
        if abs(f.rate_hz - trial.rate_hz) > 1e-9:
            raise ModelError(f"{self.path}: trained at {f.rate_hz:g} Hz, the trial is at {trial.rate_hz:g} Hz")
        self.ridge = f.for_user(trial.user or _user_of(trial.name))
        self.sides = trial.sides
        self.mtm = {s: model.instruments[s].mtm for s in trial.sides}
        self.pos = {s: np.arange(column_slice(f"psm_{s}.pos").start, column_slice(f"psm_{s}.pos").stop) - 38
                    for s in trial.sides}
        self.hist = {s: np.zeros((trial.n_samples, 3)) for s in trial.sides}
        self.msl = {s: column_slice(f"{self.mtm[s]}.pos") for s in trial.sides}
        self.best = (0, 0, np.asarray(trial.initial_psm, dtype=np.float64))
        for s in trial.sides:
            self.hist[s][0] = np.asarray(trial.initial_mtm, dtype=np.float64)[self.msl[s]]

    def on_command(self, seq: int, row) -> None:
        if 0 <= seq < self.hist[self.sides[0]].shape[0]:
            for s in self.sides:
                self.hist[s][seq] = row[self.msl[s]]

    def on_sample(self, sample: Sample) -> None:
        if sample.seq > self.best[0]:
            self.best = (int(sample.seq), int(sample.echo), np.asarray(sample.row, dtype=np.float64))

    def tick(self, k: int) -> dict:
        j, c, row = self.best
        out = {}
        r = self.ridge
        for s in self.sides:
            x = feature_row(self.hist[s], k, j, c)
            out[s] = {"now": row[self.pos[s]] + ((x - r.mean) / r.scale) @ r.coef.T + r.intercept,
                      "var": r.var_by_age[min(k - c, MAX_AGE)].copy()}
        return out

    def run_offline(self, run: OfflineRun) -> dict:
        """Every tick at once (vectorized; the same arithmetic as :meth:`tick`)."""
        self.start(run.trial, run.model)
        n = run.n
        j, c, ev = newest_per_tick(n, run.z_seq, run.z_echo, run.z_tick)
        k = np.arange(n, dtype=np.int64)
        rows = np.where(ev[:, None] >= 0, run.psm[np.maximum(ev, 0)] if run.psm.size else 0.0,
                        np.asarray(run.trial.initial_psm)[None, :])
        r, res = self.ridge, {}
        for s in self.sides:
            m = master_positions(run.mtm, self.mtm[s])
            X = features(m, k, j, c)
            res[s] = {"now": rows[:, self.pos[s]] + ((X - r.mean) / r.scale) @ r.coef.T + r.intercept,
                      "var": r.var_by_age[np.minimum(k - c, MAX_AGE)]}
        return res


def _user_of(name: str) -> str:
    """The user of a JIGSAWS-style trial name (``Suturing_B001`` → ``B``), else ``""``."""
    tail = name.rsplit("_", 1)[-1]
    return tail[0] if len(tail) >= 2 and tail[0].isalpha() and tail[1:].isdigit() else ""


def estimator_class(path: str | Path) -> type:
    """A :class:`Learned` subclass bound to the file ``path`` (checked here: a bad file is a ModelError now)."""
    load(path)
    return type("Learned", (Learned,), {"path": str(path)})


def spec(path: str | Path):
    """The learned predictor of ``path`` as a given estimator (:class:`tikf.estimators.Spec`), named ``learned``."""
    from tikf.estimators import Spec

    return Spec(f"learned:{path}", estimator_class(path), "learned")


# ------------------------------------------------------------------------------------------------ training
def training_rows(trial, model, sides, conditions, profiles, seed: int, stride: int, history: int = 64):
    """(X, Y, age) rows of one trial through the loop under every condition and profile: features, the true
    displacement since the newest sample (where the instrument is minus the sample's position), k − c."""
    from tikf.loop import run_seeds, simulate

    n = len(trial)
    dt_ns = int(round(1e9 / trial.rate_hz))
    Xs, Ys, As = [], [], []
    mtm_rows, psm = trial.kin[:, :38], trial.kin[:, 38:]
    for pi, profile in enumerate(profiles):
        for ci, cond in enumerate(conditions):
            run = simulate(n, dt_ns, cond, run_seeds(seed, ci, pi, 0), profile=profile)
            j, c, _ev = newest_per_tick(n, run.z_seq, run.z_echo, run.z_tick)
            k = np.arange(n, dtype=np.int64)
            keep = k[1::stride]
            for s in sides:
                m = master_positions(mtm_rows, model.instruments[s].mtm)
                Z = psm[:, column_slice(f"psm_{s}.pos").start - 38:column_slice(f"psm_{s}.pos").stop - 38]
                Xs.append(features(m, keep, j[keep], c[keep]))
                Ys.append(Z[run.in_force[keep]] - Z[c[keep]])
                As.append(keep - c[keep])
    return np.vstack(Xs), np.vstack(Ys), np.concatenate(As)


def fit(X: np.ndarray, Y: np.ndarray, age: np.ndarray, users) -> Ridge:
    """A ridge regression (scikit-learn's RidgeCV over :data:`ALPHAS`, on standardized features) and its residuals'
    mean square per axis by age."""
    from sklearn.linear_model import RidgeCV

    t0 = time.perf_counter()
    mean, scale = X.mean(axis=0), X.std(axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    reg = RidgeCV(alphas=ALPHAS).fit((X - mean) / scale, Y)
    R = Y - reg.predict((X - mean) / scale)
    var = np.zeros((MAX_AGE + 1, 3))
    a = np.minimum(age, MAX_AGE)
    for i in range(MAX_AGE + 1):
        sel = a == i
        var[i] = np.mean(R[sel] ** 2, axis=0) if sel.sum() >= 30 else (var[i - 1] if i else np.mean(R ** 2, axis=0))
    var = np.maximum.accumulate(var, axis=0)  # never narrower for an older sample
    return Ridge(mean, scale, np.asarray(reg.coef_, dtype=np.float64), np.asarray(reg.intercept_, dtype=np.float64),
                 var, tuple(sorted(users)), float(reg.alpha_), int(X.shape[0]), time.perf_counter() - t0)


def train(trials, models, conditions=None, profiles=("paper", "two-way"), max_rows: int = 300_000,
          progress=None) -> LearnedFile:
    """Leave-one-user-out: for each user a model fitted on the other users' trials (and one on every user's);
    ``models``: one model or a function trial → model (its master pairing). ``conditions``: default table1,
    table1-wan and bursty."""
    from tikf.network import load_conditions

    get = models if callable(models) else (lambda _t, m=models: m)
    conds = conditions or [c for name in ("table1", "table1-wan", "bursty") for c in load_conditions(name)]
    users = sorted({t.user for t in trials})
    n_sides = len([s for s in ("right", "left") if s in get(trials[0]).instruments])
    ticks = len(conds) * len(profiles) * n_sides * sum(max(len(t) - 1, 1) for t in trials)
    stride = max(1, int(np.ceil(ticks / max_rows)))
    t0 = time.perf_counter()
    rows = {}
    for ti, t in enumerate(trials):
        m = get(t)
        sides = tuple(s for s in ("right", "left") if s in m.instruments)
        rows[t.name] = training_rows(t, m, sides, conds, profiles, TRAIN_SEED + ti, stride)
        if progress:
            progress(t.name)
    gen_s = time.perf_counter() - t0

    def fit_on(keep: list[str]) -> Ridge:
        parts = [rows[t.name] for t in trials if t.user in keep]
        return fit(np.vstack([p[0] for p in parts]), np.vstack([p[1] for p in parts]),
                   np.concatenate([p[2] for p in parts]), keep)

    by_user = {u: fit_on([v for v in users if v != u]) for u in users} if len(users) > 1 else {}
    return LearnedFile(float(trials[0].rate_hz), fit_on(users), by_user,
                       {"trials": [t.name for t in trials], "conditions": [c.name for c in conds],
                        "profiles": list(profiles), "stride": stride, "train_seed": TRAIN_SEED,
                        "rows_seconds": round(gen_s, 3)})
