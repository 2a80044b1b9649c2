"""System identification: how the patient-side instrument (PSM) position follows the surgeon's master (MTM).

Four model families, all MIMO with ``p`` outputs (the PSM position, metres) and ``m`` inputs (features of
:mod:`tikf.features`, by default the paired master's position increments ``mtm_*.pos.delta``):

``arx``   y[k] = Σ_{i=1..na} A_i y[k-i] + Σ_{j=0..nb-1} B_j u[k-j], full matrices, least squares.
``narx``  the ARX regressors (increment form) plus a degree-2 polynomial of a few regressors and optionally
          a random tanh layer, ridge-regularised. Comparison only: it has no exact linear state space.
``tf``    per-output MISO transfer function with a common denominator, initialised by least squares and
          refined by output-error (simulation-error) minimisation; realised as a state space.
``ss``    linear state space identified by a subspace method (N4SID) on output increments, integrated.

Notation and conventions used throughout:

* ``d[k] = y[k] - y[k-1]`` is the output increment. JIGSAWS masters are clutched, so absolute master
  positions drift against the instrument while increments map consistently; the ``ss``, ``tf`` and
  ``narx`` families (and ``arx`` with its default ``form="increment"``) model ``d`` and integrate it.
* Every trial is taken to be *at rest* before its first sample (its first kinematic row repeated), so
  increment features are zero there and the output equals ``y[0]``. ``predict_one_step`` and ``simulate``
  use this history for their first samples; fitting only uses samples with a genuine history inside one
  trial (regressions are concatenated per trial, never across trial boundaries).
* Fit figures are :func:`tikf.metrics.fit_percent` (NRMSE fit %, averaged over the axes) on whole trials.

Exported models (:meth:`to_state_space`) follow :mod:`tikf.model` exactly::

    x[k] = A x[k-1] + B u[k] + w,   y[k] = C x[k] + v,   C = [I_p 0]

Their state is a linear function of the recent measured data, ``x[k] = M φ[k]`` with
``φ[k] = [y[k]; y[k-1]; …; y[k-W]; u[k]; …; u[k-W+1]]``; ``M`` and ``W`` are stored in
``extra["state_map"]``. The first state block is ``y[k]`` and every other block (output increments, past
inputs, subspace states) is zero when the arm is at rest, so ``x0 = C⁺ y0`` is the at-rest state at
``y0`` (exactly the state ``simulate`` starts from, for increment inputs). The one-step prediction of an
exported model, :func:`state_space_one_step` = ``C (A M φ[k-1] + B u[k])``, equals the family's own.
Q is the covariance of the one-step state residuals x[k] − A x[k-1] − B u[k] on the training trials
(made PSD); R is the robust high-frequency estimate of :func:`measurement_noise`. Outputs are named per
axis (``psm_right.pos.x`` …); ``output="psm_left.pos+psm_right.pos"`` identifies both instruments jointly.

Entry points: :func:`detect_pairing`, :func:`identify`, :func:`evaluate`, :func:`compare`,
:func:`report_table`, :func:`plot_comparison`, :func:`run_sysid` (``tikf sysid``) and :func:`loo_models`.
"""

from __future__ import annotations

import math
import re
import time
from itertools import combinations_with_replacement

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import lfilter

from tikf import __version__
from tikf.data.columns import column_slice, psm_arm
from tikf.data.trial import Trial
from tikf.errors import ConfigError, DataError, ModelError
from tikf.features import compute_features, parse_feature
from tikf.metrics import error_mm, fit_percent, fit_percent_axes, summarize
from tikf.model import StateSpaceModel, from_arrays

FAMILIES = ("narx", "arx", "tf", "ss")
EXPORTABLE = ("arx", "tf", "ss")
AXES = ("x", "y", "z")
R_FLOOR = 1e-6**2  # JIGSAWS positions carry 6 decimals (1 µm)
MASTERS = ("mtm_left", "mtm_right")


# ----------------------------------------------------------------------------------------------------
# signals
# ----------------------------------------------------------------------------------------------------
def output_names(output: str) -> list[str]:
    """Per-axis output names: ``psm_right.pos`` -> ``psm_right.pos.x`` …; ``a+b`` joins two outputs."""
    names = []
    for part in output.split("+"):
        sl = _output_slice(part)
        w = sl.stop - sl.start
        names += [f"{part}.{AXES[i]}" if w == 3 else f"{part}.{i}" for i in range(w)]
    return names


def output_columns(names: list[str]) -> list[int]:
    """0-based kinematic columns of output names (``psm_right.pos.x`` or a whole ``psm_right.pos``)."""
    cols: list[int] = []
    for name in names:
        parts = name.split(".")
        sl = _output_slice(".".join(parts[:2]))
        if len(parts) == 2:
            cols.extend(range(sl.start, sl.stop))
            continue
        if len(parts) != 3:
            raise ConfigError(f"output {name!r} is not <arm>.<quantity>[.<axis>]")
        w = sl.stop - sl.start
        axis = parts[2]
        idx = AXES.index(axis) if (w == 3 and axis in AXES) else (int(axis) if axis.isdigit() else -1)
        if not 0 <= idx < w:
            raise ConfigError(f"output {name!r}: unknown axis {axis!r}")
        cols.append(sl.start + idx)
    return cols


def _output_slice(output: str) -> slice:
    try:
        sl = column_slice(output)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    if not output.startswith("psm_"):
        raise ConfigError(f"output {output!r}: the identified output is an instrument (psm_left/psm_right)")
    return sl


def _check_inputs(inputs) -> list[str]:
    if isinstance(inputs, str):
        inputs = [inputs]
    inputs = list(inputs)
    if not inputs:
        raise ConfigError("at least one input feature is needed")
    for name in inputs:
        try:
            parse_feature(name)
        except ValueError as e:
            raise ConfigError(str(e)) from None
    return inputs


def _padded(trial: Trial, inputs: list[str], out_cols: list[int], P: int) -> tuple[np.ndarray, np.ndarray]:
    """(y, u) of a trial with ``P`` at-rest samples (the first kinematic row repeated) in front."""
    kin = trial.kin
    if P:
        kin = np.vstack([np.repeat(kin[:1], P, axis=0), kin])
    return np.ascontiguousarray(kin[:, out_cols], dtype=np.float64), compute_features(kin, inputs)


def _lagmat(a: np.ndarray, lags, start: int) -> np.ndarray:
    """Rows k = start..N-1 of ``[a[k-l] for l in lags]`` side by side."""
    N = a.shape[0]
    lags = list(lags)
    if not lags:
        return np.empty((N - start, 0))
    return np.hstack([a[start - l: N - l] for l in lags])


def _incr(y: np.ndarray) -> np.ndarray:
    """d[k] = y[k] - y[k-1], zero at k = 0."""
    return np.vstack([np.zeros((1, y.shape[1])), np.diff(y, axis=0)])


def _window(y: np.ndarray, u: np.ndarray, W: int) -> np.ndarray:
    """φ[k] = [y[k]; …; y[k-W]; u[k]; …; u[k-W+1]] for rows k = W..N-1."""
    return np.hstack([_lagmat(y, range(W + 1), W), _lagmat(u, range(W), W)])


def _lstsq(Phi: np.ndarray, Y: np.ndarray, ridge: float = 0.0, penalise=None) -> np.ndarray:
    """Least squares, with a relative ridge (λ·‖column‖²) on the ``penalise`` columns when ridge > 0."""
    if ridge > 0:
        norms = np.linalg.norm(Phi, axis=0)
        norms[norms == 0] = 1.0
        mask = np.ones(Phi.shape[1], bool) if penalise is None else np.asarray(penalise, bool)
        reg = np.diag(np.sqrt(ridge) * norms * mask)[mask]
        Phi = np.vstack([Phi, reg])
        Y = np.vstack([Y, np.zeros((reg.shape[0], Y.shape[1]))])
    return np.linalg.lstsq(Phi, Y, rcond=None)[0]


def _check_trials(trials) -> list[Trial]:
    trials = list(trials)
    if not trials:
        raise ConfigError("no trials to identify from")
    rates = {float(t.rate_hz) for t in trials}
    if len(rates) != 1:
        raise DataError(trials[0].source or trials[0].name, f"trials have different rates {sorted(rates)} Hz")
    return trials


# ----------------------------------------------------------------------------------------------------
# pairing
# ----------------------------------------------------------------------------------------------------
def detect_pairing(trials, psm: str = "psm_right", lags: int = 2) -> tuple[str, dict[str, float]]:
    """Which master arm's position increments best explain the PSM's: ``(mtm_arm, {mtm_arm: R²})``.

    For each candidate master, ΔPSM[k] is regressed on ΔMTM[k..k-lags] (full matrices, per trial,
    pooled); R² = 1 − SS_res / SS_tot over all axes. On JIGSAWS the blocks are cross-paired (MTM left
    drives PSM right): R² ≈ 0.999 for the true pair, ≈ 0.03 for the other.
    """
    trials = _check_trials(trials)
    psm = psm.split(".")[0]
    target = f"{psm}.pos"
    _output_slice(target)
    scores = {}
    for mtm in MASTERS:
        Phis, Ys = [], []
        for tr in trials:
            if len(tr) < lags + 3:
                continue
            d = np.diff(tr.get(target), axis=0)
            dm = np.diff(tr.get(f"{mtm}.pos"), axis=0)
            Phis.append(_lagmat(dm, range(lags + 1), lags))
            Ys.append(d[lags:])
        if not Phis:
            raise DataError(trials[0].source or trials[0].name, "trials too short to detect the pairing")
        Phi, Y = np.vstack(Phis), np.vstack(Ys)
        theta = _lstsq(Phi, Y)
        ss_res = float(np.sum((Y - Phi @ theta) ** 2))
        ss_tot = float(np.sum((Y - Y.mean(axis=0)) ** 2))
        scores[mtm] = 1.0 - ss_res / ss_tot if ss_tot > 0 else 0.0
    best = max(scores, key=scores.get)
    return best, scores


# ----------------------------------------------------------------------------------------------------
# generic linear machinery (exported coordinates)
# ----------------------------------------------------------------------------------------------------
def _ss_one_step(A, B, C, M, W, y_pad, u_pad, N) -> np.ndarray:
    """ŷ[k] = C (A x[k-1] + B u[k]), x[k-1] = M φ[k-1]; inputs padded with ≥ W+1 rest samples."""
    Phi = _window(y_pad, u_pad, W)
    Phi = Phi[Phi.shape[0] - N - 1: Phi.shape[0] - 1]
    X = Phi @ M.T
    return (X @ A.T + u_pad[-N:] @ B.T) @ C.T


def _ss_run(A, B, C, x0, u) -> np.ndarray:
    """Free run x[k] = A x[k-1] + B u[k] from x[-1] = x0; returns y = C x."""
    Bu = u @ B.T
    X = np.empty_like(Bu)
    x = np.asarray(x0, dtype=np.float64).copy()
    for k in range(Bu.shape[0]):
        x = A @ x + Bu[k]
        X[k] = x
    return X @ C.T


def state_space_one_step(ssm: StateSpaceModel, trial: Trial) -> np.ndarray:
    """(N, p) one-step predictions of an exported model from measured data: ``C (A M φ[k-1] + B u[k])``."""
    sm = (ssm.extra or {}).get("state_map")
    if not sm:
        raise ModelError("the model has no extra.state_map (not exported by tikf.sysid); cannot rebuild its "
                         "state from measured data")
    A, B, C, _, _ = ssm.matrices()
    M = np.asarray(sm["M"], dtype=np.float64)
    W = int(sm["W"])
    y_pad, u_pad = _padded(trial, ssm.inputs, output_columns(ssm.outputs), W + 1)
    return _ss_one_step(A, B, C, M, W, y_pad, u_pad, len(trial))


def state_space_simulate(ssm: StateSpaceModel, trial: Trial) -> np.ndarray:
    """(N, p) free run of a model from x0 = C⁺ y0 (``ssm.initial_state``), driven by the inputs only."""
    A, B, C, _, _ = ssm.matrices()
    y = trial.kin[:, output_columns(ssm.outputs)]
    u = compute_features(trial.kin, ssm.inputs)
    return _ss_run(A, B, C, ssm.initial_state(y[0]), u)


def _arx_layout(Alist, Blist, p: int, m: int):
    """State-space form of an ARX model in the exported layout.

    x[k] = [y[k]; y[k]-y[k-1]; …; y[k-na+2]-y[k-na+1]; u[k]; …; u[k-nb+2]] — position, recent output
    increments, recent inputs. Returns (A, B, C, M, W, labels).
    """
    na, nb = len(Alist), len(Blist)
    ny, nu = p * na, m * max(nb - 1, 0)
    ns = ny + nu
    As, Bs = np.zeros((ns, ns)), np.zeros((ns, m))
    for i in range(na):
        As[:p, i * p:(i + 1) * p] = Alist[i]
    for j in range(1, nb):
        As[:p, ny + (j - 1) * m: ny + j * m] = Blist[j]
    Bs[:p] = Blist[0]
    for i in range(1, na):
        As[i * p:(i + 1) * p, (i - 1) * p: i * p] = np.eye(p)
    if nb >= 2:
        Bs[ny: ny + m] = np.eye(m)
    for j in range(2, nb):
        As[ny + (j - 1) * m: ny + j * m, ny + (j - 2) * m: ny + (j - 1) * m] = np.eye(m)
    # stacked s = [y[k..k-na+1], u[k..k-nb+2]]  ->  x = T s (differences of consecutive outputs)
    T, Ti = np.eye(ns), np.eye(ns)
    for i in range(1, na):
        T[i * p:(i + 1) * p, (i - 1) * p: i * p] = np.eye(p)
        T[i * p:(i + 1) * p, i * p:(i + 1) * p] = -np.eye(p)
        Ti[i * p:(i + 1) * p, :p] = np.eye(p)
        for l in range(1, i + 1):
            Ti[i * p:(i + 1) * p, l * p:(l + 1) * p] = -np.eye(p)
    W = max(na - 1, nb - 1, 1)
    Ms = np.zeros((ns, (W + 1) * p + W * m))
    for i in range(na):
        Ms[i * p:(i + 1) * p, i * p:(i + 1) * p] = np.eye(p)
    for j in range(nb - 1):
        c = (W + 1) * p + j * m
        Ms[ny + j * m: ny + (j + 1) * m, c: c + m] = np.eye(m)
    C = np.zeros((p, ns))
    C[:, :p] = np.eye(p)
    labels = (["y[k]"] + [f"y[k-{i - 1}]-y[k-{i}]" for i in range(1, na)]
              + [f"u[k-{j}]" for j in range(nb - 1)])
    return T @ As @ Ti, T @ Bs, C, T @ Ms, W, labels


def _psd(S: np.ndarray, jitter_rel: float = 1e-9, floor: float = 0.0) -> np.ndarray:
    S = 0.5 * (S + S.T)
    w, V = np.linalg.eigh(S)
    w = np.clip(w, 0.0, None)
    S = (V * w) @ V.T
    S = 0.5 * (S + S.T)
    jit = max(jitter_rel * float(np.trace(S)) / max(S.shape[0], 1), floor)
    return S + jit * np.eye(S.shape[0])


def _mad_var(x: np.ndarray) -> np.ndarray:
    """Robust per-column variance, (1.4826 · median absolute deviation)²."""
    return (1.4826 * np.median(np.abs(x - np.median(x, axis=0)), axis=0)) ** 2


def measurement_noise(data: list[tuple[np.ndarray, np.ndarray]], lags: int = 5) -> np.ndarray:
    """Diagonal R of the PSM position from the high-frequency part of its increments, floored at (1 µm)².

    ``data`` holds (y, u) per trial. The output increments are regressed on the inputs u[k..k-lags+1] (a
    FIR, pooled over trials, samples with outlying residuals — e.g. clutch periods, where the master
    moves and the instrument does not — trimmed in three passes). White measurement noise v of variance
    σ² on y leaves the residual e[k] = w[k] + v[k] − v[k−1]; for an MA(1) residual
    var(e[k] − e[k−1]) − var(e[k] + e[k−1]) = −4 cov(e[k], e[k−1]) = 4σ², evaluated with robust (MAD)
    variances. On the synthetic generator this recovers its ``sensor_noise_m`` to about 1 %.
    """
    Phis, Ys = [], []
    for y, u in data:
        if len(y) >= lags + 3:
            Phis.append(_lagmat(u[1:], range(lags), lags - 1))
            Ys.append(np.diff(y, axis=0)[lags - 1:])
    p = data[0][0].shape[1]
    if not Phis:
        return np.eye(p) * R_FLOOR
    Phi, Y = np.vstack(Phis), np.vstack(Ys)
    keep = np.ones(len(Y), bool)
    for _ in range(3):
        theta = _lstsq(Phi[keep], Y[keep])
        E = Y - Phi @ theta
        scale = _mad_var(E[keep])
        scale[scale <= 0] = 1e-300
        new = np.sum(E**2 / scale, axis=1) < 27.0  # (3 σ)² per axis, summed over 3 axes
        if new.sum() < max(10, len(Y) // 4) or np.array_equal(new, keep):
            break
        keep = new
    sums, diffs, off = [], [], 0
    for Y_ in Ys:
        e = E[off: off + len(Y_)]
        off += len(Y_)
        sums.append(e[1:] + e[:-1])
        diffs.append(e[1:] - e[:-1])
    var = (_mad_var(np.vstack(diffs)) - _mad_var(np.vstack(sums))) / 4.0
    return np.diag(np.maximum(var, R_FLOOR))


# ----------------------------------------------------------------------------------------------------
# families
# ----------------------------------------------------------------------------------------------------
class _Family:
    """A model family: ``fit(trials, inputs, output)``, ``predict_one_step``, ``simulate``, ``params`` and,
    for the exportable ones, ``to_state_space``."""

    family = ""
    exportable = False
    pad = 1  # rest samples needed in front for predict_one_step / simulate

    def __init__(self):
        self.inputs: list[str] = []
        self.output = ""
        self.outputs: list[str] = []
        self.rate_hz = 30.0
        self.training_trials: list[str] = []
        self.fit_s = 0.0

    # interface ---------------------------------------------------------------------------------------
    def fit(self, trials, inputs, output: str = "psm_right.pos"):
        trials = _check_trials(trials)
        self.inputs = _check_inputs(inputs)
        self.output = output
        self.outputs = output_names(output)
        self._cols = output_columns(self.outputs)
        self.rate_hz = float(trials[0].rate_hz)
        self.training_trials = [t.name for t in trials]
        self.p, self.m = len(self._cols), compute_features(trials[0].kin[:2], self.inputs).shape[1]
        data = [(np.ascontiguousarray(t.kin[:, self._cols]), compute_features(t.kin, self.inputs))
                for t in trials]
        t0 = time.perf_counter()
        self._fit(data)
        self.fit_s = time.perf_counter() - t0
        return self

    def outputs_of(self, trial: Trial) -> np.ndarray:
        """The measured outputs (N, p) of a trial."""
        return trial.kin[:, self._cols]

    def _pad(self, trial: Trial):
        return _padded(trial, self.inputs, self._cols, self.pad)

    def predict_one_step(self, trial: Trial) -> np.ndarray:  # pragma: no cover - abstract
        """(N, p) one-step-ahead predictions ŷ[k | measured y up to k-1, inputs up to k]."""
        raise NotImplementedError

    def simulate(self, trial: Trial) -> np.ndarray:  # pragma: no cover - abstract
        """(N, p) free run from the at-rest state at the true y[0], driven by the inputs only."""
        raise NotImplementedError

    def params(self) -> dict:
        """The family's orders and identification figures (JSON-serialisable)."""
        return {}

    def _fit(self, data):  # pragma: no cover - abstract
        raise NotImplementedError

    # export --------------------------------------------------------------------------------------------
    def _linear_form(self):
        """(A, B, C, M, W, labels) in the exported coordinates."""
        raise ModelError(f"family {self.family!r} has no exact linear state space; it cannot be exported")

    def to_state_space(self, train_trials, **kw) -> StateSpaceModel:
        """The exported model; Q from the one-step state residuals on ``train_trials``, R from the PSM noise.

        ``kw`` may hold ``fit``, ``description``, ``extra`` (merged) and ``training_trials``.
        """
        if not self.exportable:
            raise ModelError(f"family {self.family!r} is for comparison only; export arx, tf or ss")
        A, B, C, M, W, labels = self._linear_form()
        E, yu = [], []
        for tr in _check_trials(train_trials):
            y = self.outputs_of(tr)
            u = compute_features(tr.kin, self.inputs)
            yu.append((y, u))
            if len(tr) < W + 2:
                continue
            X = _window(y, u, W) @ M.T  # states at k = W..N-1
            E.append(X[1:] - X[:-1] @ A.T - u[W + 1:] @ B.T)
        if not E:
            raise DataError(train_trials[0].source or train_trials[0].name, "trials too short to export")
        E = np.vstack(E)
        Q = _psd(E.T @ E / E.shape[0])
        R = measurement_noise(yu)
        extra = {
            "state_map": {"W": W, "M": M.tolist(),
                          "phi": "[y[k]; ...; y[k-W]; u[k]; ...; u[k-W+1]]", "blocks": labels},
            "family_params": self.params(),
            "identification": "tikf.sysid",
            "tikf_version": __version__,
        }
        extra.update(kw.pop("extra", {}) or {})
        if "fit" not in kw:
            ev = evaluate(self, train_trials)
            kw["fit"] = {"scheme": "training", "one_step_pct": ev["one_step_pct"],
                         "free_run_pct": ev["free_run_pct"]}
        kw.setdefault("training_trials", [t.name for t in train_trials])
        kw.setdefault("description", f"{self.family} model of {self.output} from {', '.join(self.inputs)}")
        return from_arrays(self.family, self.rate_hz, self.inputs, self.outputs, A, B, C, Q, R, extra=extra,
                           **kw)


class ARX(_Family):
    """MIMO ARX, y[k] = Σ_{i=1..na} A_i y[k-i] + Σ_{j=0..nb-1} B_j u[k-j] (full matrices), least squares.

    ``form="level"`` regresses the positions directly; ``form="increment"`` regresses d[k] on
    d[k-1..k-na+1] and u, i.e. the same ARX with the unit-root constraint Σ A_i = I (an integrator), which
    keeps free runs from leaking towards the coordinate origin. ``ridge`` is relative (λ·‖column‖²).
    """

    family = "arx"
    exportable = True

    def __init__(self, na: int = 2, nb: int = 2, ridge: float = 0.0, form: str = "increment"):
        super().__init__()
        if na < 1 or nb < 1:
            raise ConfigError(f"arx orders must be ≥ 1 (na={na}, nb={nb})")
        if form not in ("level", "increment"):
            raise ConfigError(f"arx form must be 'level' or 'increment', not {form!r}")
        self.na, self.nb, self.ridge, self.form = int(na), int(nb), float(ridge), form
        self.pad = max(self.na, self.nb - 1, 1)

    def params(self):
        return {"na": self.na, "nb": self.nb, "ridge": self.ridge, "form": self.form}

    def _fit(self, data):
        na, nb, p, m = self.na, self.nb, self.p, self.m
        s = max(na, nb - 1)
        Phis, Ys = [], []
        for y, u in data:
            if len(y) <= s + 1:
                continue
            if self.form == "level":
                Phis.append(np.hstack([_lagmat(y, range(1, na + 1), s), _lagmat(u, range(nb), s)]))
                Ys.append(y[s:])
            else:
                d = _incr(y)
                Phis.append(np.hstack([_lagmat(d, range(1, na), s), _lagmat(u, range(nb), s)]))
                Ys.append(d[s:])
        if not Phis:
            raise ConfigError(f"arx: every training trial is shorter than {s + 2} samples")
        th = _lstsq(np.vstack(Phis), np.vstack(Ys), self.ridge)
        if self.form == "level":
            A = [th[i * p:(i + 1) * p].T for i in range(na)]
            off = na * p
        else:
            At = [th[i * p:(i + 1) * p].T for i in range(na - 1)]
            A = [np.eye(p) + (At[0] if na > 1 else 0.0)]
            A += [At[i] - At[i - 1] for i in range(1, na - 1)]
            if na > 1:
                A.append(-At[na - 2])
            off = (na - 1) * p
        B = [th[off + j * m: off + (j + 1) * m].T for j in range(nb)]
        self.A, self.B = np.array(A), np.array(B)

    def predict_one_step(self, trial):
        y, u = self._pad(trial)
        P = self.pad
        yh = _lagmat(u, range(self.nb), P) @ np.vstack([b.T for b in self.B])
        return yh + _lagmat(y, range(1, self.na + 1), P) @ np.vstack([a.T for a in self.A])

    def simulate(self, trial):
        y, u = self._pad(trial)
        P, na = self.pad, self.na
        F = _lagmat(u, range(self.nb), P) @ np.vstack([b.T for b in self.B])
        hist = [y[0].copy() for _ in range(na)]  # y[k-1], …, y[k-na]
        out = np.empty_like(F)
        A = list(self.A)
        for k in range(F.shape[0]):
            yk = F[k].copy()
            for i in range(na):
                yk += A[i] @ hist[i]
            hist.insert(0, yk)
            hist.pop()
            out[k] = yk
        return out

    def _linear_form(self):
        return _arx_layout(list(self.A), list(self.B), self.p, self.m)


class NARX(_Family):
    """Nonlinear ARX (comparison only, not exportable): increment-form ARX regressors plus nonlinear terms.

    d[k] = θᵀ [d[k-1..k-na+1], u[k..k-nb+1], poly_degree(z[k]), tanh(W r[k] + c)],  z = [u[k], d[k-1]],
    all columns scaled to unit RMS and the nonlinear ones ridge-penalised (λ = ``ridge``·‖column‖²).
    ``hidden`` random tanh units (fixed ``seed``) are optional.
    """

    family = "narx"
    exportable = False

    def __init__(self, na: int = 2, nb: int = 2, degree: int = 2, hidden: int = 0, ridge: float = 1e-3,
                 seed: int = 0):
        super().__init__()
        if na < 1 or nb < 1 or degree < 1 or hidden < 0:
            raise ConfigError(f"narx: bad orders na={na} nb={nb} degree={degree} hidden={hidden}")
        self.na, self.nb, self.degree, self.hidden = int(na), int(nb), int(degree), int(hidden)
        self.ridge, self.seed = float(ridge), int(seed)
        self.pad = max(self.na, self.nb - 1, 1)

    def params(self):
        return {"na": self.na, "nb": self.nb, "degree": self.degree, "hidden": self.hidden,
                "ridge": self.ridge}

    def _features(self, dl: np.ndarray, ul: np.ndarray) -> np.ndarray:
        """Feature rows from lagged increments dl = d[k-1..] and inputs ul = u[k..]."""
        lin = np.hstack([dl, ul])
        z = np.hstack([ul[:, : self.m], dl[:, : self.p]]) / self._zscale
        cols = [lin] + [np.prod(z[:, idx], axis=2) for idx in self._combos]
        if self.hidden:
            cols.append(np.tanh((lin / self._lscale) @ self._Wh + self._ch))
        return np.hstack(cols)

    def _fit(self, data):
        na, nb, p, m = self.na, self.nb, self.p, self.m
        s = max(na, nb - 1)
        D, U, T = [], [], []
        for y, u in data:
            if len(y) <= s + 1:
                continue
            d = _incr(y)
            D.append(_lagmat(d, range(1, na), s))
            U.append(_lagmat(u, range(nb), s))
            T.append(d[s:])
        if not D:
            raise ConfigError(f"narx: every training trial is shorter than {s + 2} samples")
        dl, ul, tgt = np.vstack(D), np.vstack(U), np.vstack(T)
        nz = m + (p if na > 1 else 0)
        self._combos = [np.array(list(combinations_with_replacement(range(nz), deg)), dtype=np.intp)
                        for deg in range(2, self.degree + 1)]
        zraw = np.hstack([ul[:, :m], dl[:, :p]])
        self._zscale = np.sqrt(np.mean(zraw**2, axis=0)) + 1e-300
        lin = np.hstack([dl, ul])
        self._lscale = np.sqrt(np.mean(lin**2, axis=0)) + 1e-300
        rng = np.random.default_rng(self.seed)
        self._Wh = rng.normal(0.0, 1.0 / math.sqrt(max(lin.shape[1], 1)), (lin.shape[1], self.hidden))
        self._ch = rng.uniform(-1.0, 1.0, self.hidden)
        Phi = self._features(dl, ul)
        nlin = lin.shape[1]
        pen = np.arange(Phi.shape[1]) >= nlin
        self._theta = _lstsq(Phi, tgt, self.ridge, pen) if pen.any() else _lstsq(Phi, tgt)

    def predict_one_step(self, trial):
        y, u = self._pad(trial)
        P = self.pad
        d = _incr(y)
        Phi = self._features(_lagmat(d, range(1, self.na), P), _lagmat(u, range(self.nb), P))
        return y[P - 1:-1] + Phi @ self._theta

    def simulate(self, trial):
        y, u = self._pad(trial)
        P, na, p = self.pad, self.na, self.p
        ul = _lagmat(u, range(self.nb), P)
        nd = p * (na - 1)
        th = self._theta
        th_d, th_u = th[:nd], th[nd: nd + ul.shape[1]]
        off = nd + ul.shape[1]
        th_nl = []
        for idx in self._combos:
            th_nl.append((idx, th[off: off + len(idx)]))
            off += len(idx)
        th_h = th[off:]
        lin_u = ul @ th_u  # the inputs' linear part, all samples at once
        uz = ul[:, : self.m] / self._zscale[: self.m]
        dzs = self._zscale[self.m:]
        dh = np.zeros(nd)  # simulated d[k-1..k-na+1], at rest
        yk = y[0].copy()
        out = np.empty((ul.shape[0], p))
        for k in range(ul.shape[0]):
            dk = lin_u[k] + dh @ th_d
            z = np.concatenate((uz[k], dh[:p] / dzs))
            for idx, t in th_nl:
                dk = dk + np.prod(z[idx], axis=1) @ t
            if self.hidden:
                lin = np.concatenate((dh, ul[k]))
                dk = dk + np.tanh((lin / self._lscale) @ self._Wh + self._ch) @ th_h
            yk = yk + dk
            out[k] = yk
            if nd:
                dh = np.concatenate((dk, dh[: nd - p]))
        return out


def _shift(x: np.ndarray, l: int) -> np.ndarray:
    """x[k-l] with zeros before the start (along axis 0)."""
    if l == 0:
        return x
    out = np.zeros_like(x)
    out[l:] = x[:-l]
    return out


class _OutputError:
    """Simulation error of one output's increments d_i = Σ_j (B_ij / F_i) u_j over segments, and its
    exact Jacobian (∂d̂/∂b_jl = q⁻ˡ u_j / F, ∂d̂/∂f_l = −q⁻ˡ d̂ / F); filters start at rest."""

    def __init__(self, segs, i: int, nf: int, nb: int, burn: int):
        self.segs, self.i, self.nf, self.nb, self.burn = segs, i, nf, nb, burn
        self._key = None

    def _eval(self, theta):
        key = theta.tobytes()
        if key == self._key:
            return
        nf, nb, burn = self.nf, self.nb, self.burn
        m = self.segs[0][0].shape[1]
        a = np.r_[1.0, theta[:nf]]
        b = theta[nf:].reshape(m, nb)
        res, jac = [], []
        for us, ds in self.segs:
            w = lfilter([1.0], a, us, axis=0)  # u_j / F
            Jb = np.stack([_shift(w, l) for l in range(nb)], 2).reshape(len(w), m * nb)
            dh = Jb @ b.reshape(-1)
            cols = [Jb]
            if nf:
                g = lfilter([1.0], a, dh)
                cols.insert(0, -np.stack([_shift(g, l) for l in range(1, nf + 1)], 1))
            res.append(ds[burn:, self.i] - dh[burn:])
            jac.append(-np.hstack(cols)[burn:])
        self._res, self._jac, self._key = np.concatenate(res), np.vstack(jac), key

    def residual(self, theta):
        self._eval(theta)
        return self._res

    def jacobian(self, theta):
        self._eval(theta)
        return self._jac


class TF(_Family):
    """Per-output MISO transfer functions with a common denominator and an integrator.

    For output i:  (1 − q⁻¹) F_i(q) y_i[k] = Σ_j B_ij(q) u_j[k],  F_i = 1 + f_1 q⁻¹ + … + f_nf q⁻ⁿᶠ,
    B_ij = b_0 + … + b_{nb-1} q^{-(nb-1)}; i.e. the increment d_i = Σ_j (B_ij / F_i) u_j. The parameters are
    initialised by least squares (equation error, ARX) and refined by output-error minimisation of the
    simulated increments (``scipy.optimize.least_squares``) on a subsample: one segment from the middle of
    each training trial, ``oe_samples`` samples in all, filters started at rest with ``burn`` samples
    discarded. Minimising the error of simulated increments rather than integrated positions keeps the
    criterion free of the drift a clutched master leaves. Realised as a state space via the ARX layout
    (y[k] = −Σ a_il y_i[k-l] + Σ B u, with A_i(q) = (1 − q⁻¹) F_i(q); diagonal A matrices).
    """

    family = "tf"
    exportable = True

    def __init__(self, nf: int = 1, nb: int = 2, oe: bool = True, oe_samples: int = 20000, burn: int = 30):
        super().__init__()
        if nf < 0 or nb < 1:
            raise ConfigError(f"tf orders must be nf ≥ 0, nb ≥ 1 (nf={nf}, nb={nb})")
        self.nf, self.nb, self.oe = int(nf), int(nb), bool(oe)
        self.oe_samples, self.burn = int(oe_samples), int(burn)
        self.pad = max(self.nf + 1, self.nb - 1, 1)

    def params(self):
        return {"nf": self.nf, "nb": self.nb, "oe": self.oe, "oe_samples": self.oe_samples,
                "oe_improvement": getattr(self, "oe_improvement", None)}

    @staticmethod
    def _stable(f: np.ndarray) -> bool:
        return f.size == 0 or bool(np.all(np.abs(np.roots(np.r_[1.0, f])) < 1.0 - 1e-9))

    def _fit(self, data):
        nf, nb, p, m = self.nf, self.nb, self.p, self.m
        s = max(nf, nb - 1) + 1
        Dl, Ul, T = [], [], []
        for y, u in data:
            if len(y) <= s + 1:
                continue
            d = _incr(y)
            if nf:
                Dl.append(np.stack([d[s - l: len(d) - l] for l in range(1, nf + 1)], 2))  # (n, p, nf)
            Ul.append(np.stack([u[s - l: len(u) - l] for l in range(nb)], 2))  # (n, m, nb)
            T.append(d[s:])
        if not T:
            raise ConfigError(f"tf: every training trial is shorter than {s + 2} samples")
        Ul_all, T_all = np.concatenate(Ul), np.concatenate(T)
        Dl_all = np.concatenate(Dl) if nf else None
        # subsample for the output-error refinement
        segs = []
        per = max(self.oe_samples // len(data), 4 * self.burn)
        for y, u in data:
            L = min(len(y) - 1, per + self.burn)
            if L <= self.burn + 1:
                continue
            a = 1 + (len(y) - 1 - L) // 2
            segs.append((u[a: a + L], _incr(y)[a: a + L]))
        self.F = np.zeros((p, nf))
        self.Bc = np.zeros((p, m, nb))
        improvements = []
        for i in range(p):
            Phi = Ul_all.reshape(len(Ul_all), m * nb)
            if nf:
                Phi = np.hstack([-Dl_all[:, i, :], Phi])
            th0 = _lstsq(Phi, T_all[:, i: i + 1])[:, 0]
            if not self._stable(th0[:nf]):
                r = np.roots(np.r_[1.0, th0[:nf]])
                r = np.where(np.abs(r) >= 1, 0.99 / np.conj(r), r)
                th0[:nf] = np.real(np.poly(r))[1:]
            th = th0
            if self.oe and segs:
                oe = _OutputError(segs, i, nf, nb, self.burn)
                c0 = float(np.sum(oe.residual(th0) ** 2))
                sol = least_squares(oe.residual, th0, jac=oe.jacobian, x_scale="jac", method="trf",
                                    max_nfev=100)
                if self._stable(sol.x[:nf]) and 2 * sol.cost <= c0:
                    th = sol.x
                    improvements.append(1.0 - 2 * sol.cost / c0 if c0 > 0 else 0.0)
            self.F[i] = th[:nf]
            self.Bc[i] = th[nf:].reshape(m, nb)
        self.oe_improvement = float(np.mean(improvements)) if improvements else 0.0

    def _fir(self, u_pad: np.ndarray) -> np.ndarray:
        """v_i[k] = Σ_j B_ij(q) u_j[k] for the unpadded rows."""
        P = self.pad
        Ul = np.stack([u_pad[P - l: len(u_pad) - l] for l in range(self.nb)], 2)  # (N, m, nb)
        return np.einsum("njl,ijl->ni", Ul, self.Bc)

    def predict_one_step(self, trial):
        y, u = self._pad(trial)
        P = self.pad
        d = _incr(y)
        dh = self._fir(u)
        for l in range(1, self.nf + 1):
            dh -= d[P - l: len(d) - l] * self.F[:, l - 1]
        return y[P - 1:-1] + dh

    def simulate(self, trial):
        y, u = self._pad(trial)
        v = self._fir(u)
        d = np.column_stack([lfilter([1.0], np.r_[1.0, self.F[i]], v[:, i]) for i in range(self.p)])
        return y[0] + np.cumsum(d, axis=0)

    def _linear_form(self):
        p, m, na, nb = self.p, self.m, self.nf + 1, self.nb
        A = []
        a = np.array([np.convolve([1.0, -1.0], np.r_[1.0, self.F[i]]) for i in range(p)])  # (p, na+1)
        for l in range(1, na + 1):
            A.append(np.diag(-a[:, l]))
        B = [self.Bc[:, :, l] for l in range(nb)]
        return _arx_layout(A, B, p, m)


class SS(_Family):
    """Linear state space by N4SID on output increments, integrated to positions.

    Identified model (innovation form, increments d[k] = y[k] − y[k−1]):
        z[k+1] = Az z[k] + Bz u[k] + K e[k],   d[k] = Cz z[k] + Dz u[k] + e[k].
    Block Hankel matrices of ``horizon`` past and future blocks are built per trial (u and d scaled to
    unit RMS) and stacked; the oblique projection of the future increments along the future inputs onto
    the past data, O = Lw W_p, comes from one least-squares fit; the SVD of O (via its Gram matrix) gives
    the order (``order=None``: BIC of the one-step increment residual over 0..``max_order``) and the
    state map ẑ[k] = L · [u, d over k−horizon..k−1]. Cz, Dz and then Az, Bz follow by least squares on
    the state sequence (within trials). The position is the integral: exported state
    x[k] = [y[k]; ẑ[k+1]], A = [[I, Cz], [0, Az]], B = [[Dz], [Bz]], C = [I, 0].
    """

    family = "ss"
    exportable = True

    def __init__(self, order: int | None = None, horizon: int = 10, max_order: int | None = None,
                 max_rows: int = 200_000):
        super().__init__()
        if horizon < 1 or (order is not None and order < 0) or max_rows < 10:
            raise ConfigError(f"ss: bad horizon={horizon}, order={order} or max_rows={max_rows}")
        self.order, self.horizon, self.max_order, self.max_rows = order, int(horizon), max_order, int(max_rows)
        self.pad = self.horizon + 1

    def params(self):
        return {"order": getattr(self, "n", None), "order_requested": self.order, "horizon": self.horizon,
                "singular_values": getattr(self, "sv", [])[:12], "hankel_stride": getattr(self, "stride", None)}

    def _fit(self, data):
        i, p, m = self.horizon, self.p, self.m
        blocks = []
        for y, u in data:
            d, u1 = _incr(y)[1:], u[1:]
            j = len(d) - 2 * i  # Hankel columns t = 0..j-1, each with a successor t+1 inside the trial
            if j >= 2:
                blocks.append((u1, d, j))
        if not blocks:
            raise ConfigError(f"ss: every training trial is shorter than {2 * i + 3} samples")
        if self.order is not None and self.order > i * p:
            raise ConfigError(f"ss: order {self.order} exceeds horizon·p = {i * p}")
        # at most max_rows Hankel columns: a stride keeps memory bounded on long (resampled) data
        self.stride = stride = max(1, math.ceil(sum(b[2] for b in blocks) / self.max_rows))
        su = np.sqrt(np.mean(np.vstack([b[0] for b in blocks]) ** 2, axis=0))
        sd = np.sqrt(np.mean(np.vstack([b[1] for b in blocks]) ** 2, axis=0))
        su[su == 0], sd[sd == 0] = 1.0, 1.0
        scale_w = np.r_[np.tile(1.0 / su, i), np.tile(1.0 / sd, i)]  # raw window -> scaled window

        def past(u1, d, t):  # raw past windows [u[t..t+i-1], d[t..t+i-1]] (rows t), state at t+i
            return np.hstack([u1[t + l] for l in range(i)] + [d[t + l] for l in range(i)])

        W0, W1, Uf, Df, Un, Dn = [], [], [], [], [], []
        for u1, d, j in blocks:
            t = np.arange(0, j, stride)
            W0.append(past(u1, d, t))
            W1.append(past(u1, d, t + 1))
            Uf.append(np.hstack([u1[t + i + l] / su for l in range(i)]))
            Df.append(np.hstack([d[t + i + l] / sd for l in range(i)]))
            Un.append(u1[t + i])
            Dn.append(d[t + i])
        W0, W1, Uf, Df, Un, Dn = (np.vstack(a) for a in (W0, W1, Uf, Df, Un, Dn))
        Wp = W0 * scale_w
        nw = Wp.shape[1]
        Lw = np.linalg.lstsq(np.hstack([Wp, Uf]), Df, rcond=None)[0][:nw]  # oblique projection O = Wp Lw
        O = Wp @ Lw
        w, U = np.linalg.eigh(O.T @ O / O.shape[0])
        order = np.argsort(w)[::-1]
        w, U = np.clip(w[order], 0.0, None), U[:, order]
        self.sv = [float(math.sqrt(x)) for x in w]
        nmax = min(self.max_order if self.max_order is not None else 3 * p, i * p)
        cands = [self.order] if self.order is not None else list(range(nmax + 1))
        Ntot = Dn.shape[0]
        # a relative floor on the residual covariance, so that exact (noise-free) data do not compare
        # round-off between orders: 1e-10 of the increments' variance
        floor = (1e-10 * float(np.mean(np.var(Dn, axis=0))) + 1e-300) * np.eye(p)
        best = None
        for n in cands:
            if n > 0 and w[n - 1] <= 1e-14 * max(w[0], 1e-300):
                break
            L = ((U[:, :n] / np.sqrt(w[:n])).T @ Lw.T) * scale_w  # state map on raw windows
            Z = W0 @ L.T
            Phi = np.hstack([Z, Un])
            CD = np.linalg.lstsq(Phi, Dn, rcond=None)[0]
            E = Dn - Phi @ CD
            logdet = np.linalg.slogdet(E.T @ E / Ntot + floor)[1]
            bic = Ntot * logdet + math.log(Ntot) * (n * (2 * p + m + n) + p * m)
            if best is None or bic < best[0]:
                best = (bic, n, L, Z, CD)
        _, n, L, Z, CD = best
        if n:  # rescale the states to metres: each state's RMS = the increments' RMS
            t = math.sqrt(float(np.mean(Dn**2))) / np.sqrt(np.mean(Z**2, axis=0))
            t[~np.isfinite(t)] = 1.0
            L, Z, CD = L * t[:, None], Z * t, np.vstack([CD[:n] / t[:, None], CD[n:]])
        self.n, self.L = n, L
        self.Cz, self.Dz = CD[:n].T, CD[n:].T
        if n:
            AB = np.linalg.lstsq(np.hstack([Z, Un]), W1 @ L.T, rcond=None)[0]
            self.Az, self.Bz = AB[:n].T, AB[n:].T
        else:
            self.Az, self.Bz = np.zeros((0, 0)), np.zeros((0, m))

    def _states(self, y_pad, u_pad, N):
        """ẑ[k] for the unpadded k = 0..N-1 from the padded rest-history signals."""
        i = self.horizon
        d = _incr(y_pad)
        P = self.pad
        rows = np.arange(P, P + N)
        Wu = np.hstack([u_pad[rows - i + l] for l in range(i)])
        Wd = np.hstack([d[rows - i + l] for l in range(i)])
        return np.hstack([Wu, Wd]) @ self.L.T

    def predict_one_step(self, trial):
        y, u = self._pad(trial)
        N = len(trial)
        Z = self._states(y, u, N)
        return y[self.pad - 1:-1] + Z @ self.Cz.T + u[self.pad:] @ self.Dz.T

    def simulate(self, trial):
        y, u = self._pad(trial)
        un = u[self.pad:]
        if self.n == 0:
            return y[0] + np.cumsum(un @ self.Dz.T, axis=0)
        Z = self._states(y, u, 1)[0]  # the at-rest state (zero for increment inputs)
        Bu = un @ self.Bz.T
        Du = un @ self.Dz.T
        d = np.empty_like(Du)
        for k in range(un.shape[0]):
            d[k] = self.Cz @ Z + Du[k]
            Z = self.Az @ Z + Bu[k]
        return y[0] + np.cumsum(d, axis=0)

    def _linear_form(self):
        p, m, n, i = self.p, self.m, self.n, self.horizon
        A = np.zeros((p + n, p + n))
        A[:p, :p] = np.eye(p)
        A[:p, p:] = self.Cz
        A[p:, p:] = self.Az
        B = np.vstack([self.Dz, self.Bz])
        C = np.hstack([np.eye(p), np.zeros((p, n))])
        W = i
        M = np.zeros((p + n, (W + 1) * p + W * m))
        M[:p, :p] = np.eye(p)
        # ẑ[k+1] = L · [u[k-i+1..k], d[k-i+1..k]];  block l is time k-i+1+l = lag i-1-l
        for l in range(i):
            lag = i - 1 - l
            Lu = self.L[:, l * m:(l + 1) * m]
            Ld = self.L[:, i * m + l * p: i * m + (l + 1) * p]
            cu = (W + 1) * p + lag * m
            M[p:, cu: cu + m] += Lu
            M[p:, lag * p:(lag + 1) * p] += Ld  # d = y[lag] - y[lag+1]
            M[p:, (lag + 1) * p:(lag + 2) * p] -= Ld
        labels = ["y[k]"] + ([f"z[k+1] ({n} subspace states)"] if n else [])
        return A, B, C, M, W, labels


_REGISTRY = {"arx": ARX, "narx": NARX, "tf": TF, "ss": SS}


def make_family(family: str, **orders) -> _Family:
    """An unfitted model of a family with its orders (see the family classes for the keywords)."""
    cls = _REGISTRY.get(family)
    if cls is None:
        raise ConfigError(f"unknown model family {family!r}; known: {', '.join(_REGISTRY)}")
    try:
        return cls(**orders)
    except TypeError as e:
        raise ConfigError(f"{family}: {e}") from None


def _default_inputs(trials, output: str) -> tuple[list[str], dict]:
    """The detected paired master's ``pos.delta`` per output arm, and the pairing figures."""
    parts = output.split("+")
    pairs = {part.split(".")[0]: detect_pairing(trials, part.split(".")[0]) for part in parts}
    mtms = list(dict.fromkeys(mtm for mtm, _ in pairs.values()))
    if len(parts) == 1:
        mtm, scores = next(iter(pairs.values()))
        return [f"{mtm}.pos.delta"], {"mtm": mtm, "r2": scores}
    return ([f"{mtm}.pos.delta" for mtm in mtms],
            {"mtm": "+".join(mtms), "pairs": {psm: mtm for psm, (mtm, _) in pairs.items()},
             "r2": {psm: sc for psm, (_, sc) in pairs.items()}})


def identify(trials, family: str = "arx", inputs=None, output: str = "psm_right.pos", **orders) -> _Family:
    """Fit one family on ``trials``; ``inputs=None`` uses the detected paired master's ``pos.delta``."""
    trials = _check_trials(trials)
    if inputs is None:
        inputs, _ = _default_inputs(trials, output)
    return make_family(family, **orders).fit(trials, inputs, output)


# ----------------------------------------------------------------------------------------------------
# evaluation and comparison
# ----------------------------------------------------------------------------------------------------
def evaluate(model: _Family, trials) -> dict:
    """Per-trial and mean fit % (one-step-ahead and free-run) of a fitted model on ``trials``."""
    rows = []
    for tr in trials:
        y = model.outputs_of(tr)
        y1 = model.predict_one_step(tr)
        ys = model.simulate(tr)
        rows.append({
            "trial": tr.name, "user": tr.user, "n": len(tr),
            "one_step_pct": fit_percent(y, y1), "free_run_pct": fit_percent(y, ys),
            "one_step_axes": [float(v) for v in fit_percent_axes(y, y1)],
            "free_run_axes": [float(v) for v in fit_percent_axes(y, ys)],
            "one_step_rmse_mm": error_mm(y, y1)[0], "free_run_rmse_mm": error_mm(y, ys)[0],
        })
    mean = lambda key: float(np.mean([r[key] for r in rows])) if rows else float("nan")  # noqa: E731
    return {"family": model.family, "trials": rows, "one_step_pct": mean("one_step_pct"),
            "free_run_pct": mean("free_run_pct"), "one_step_rmse_mm": mean("one_step_rmse_mm"),
            "free_run_rmse_mm": mean("free_run_rmse_mm")}


def _run_fold(train, test, families, inputs, output, orders) -> dict:
    res = {}
    for fam in families:
        model = make_family(fam, **orders.get(fam, {})).fit(train, inputs, output)
        t0 = time.perf_counter()
        ev = evaluate(model, test)
        ev["fit_s"] = model.fit_s
        ev["eval_s"] = time.perf_counter() - t0
        ev["params"] = model.params()
        res[fam] = ev
    return res


def compare(trials, families=FAMILIES, inputs=None, output: str = "psm_right.pos", test_users=None,
            orders: dict | None = None, louo: bool = True) -> dict:
    """Compare model families on independent trials; returns a JSON-serialisable report.

    Leave-one-user-out (fit on all other users, test on the held-out user's trials; figures averaged over
    the held-out users) — or leave-one-trial-out when the trials come from a single user — and, when
    ``test_users`` is given (e.g. ``"B"`` or ``["B", "C"]``), that train/test split too. Both one-step-ahead
    and free-run fit %. ``orders`` maps a family to its keyword arguments, e.g. ``{"arx": {"na": 3}}``.
    """
    t_start = time.perf_counter()
    trials = _check_trials(trials)
    families = [families] if isinstance(families, str) else list(families)
    for fam in families:
        if fam not in _REGISTRY:
            raise ConfigError(f"unknown model family {fam!r}; known: {', '.join(_REGISTRY)}")
    orders = dict(orders or {})
    output_names(output)
    pairing = None
    if inputs is None:
        inputs, pairing = _default_inputs(trials, output)
    inputs = _check_inputs(inputs)
    users = sorted({t.user for t in trials})
    report = {
        "output": output, "outputs": output_names(output), "inputs": inputs, "pairing": pairing,
        "families": families, "exportable": {f: f in EXPORTABLE for f in families},
        "orders": {f: make_family(f, **orders.get(f, {})).params() for f in families},
        "n_trials": len(trials), "n_samples": int(sum(len(t) for t in trials)), "users": users,
        "rate_hz": float(trials[0].rate_hz), "louo": None, "split": None,
    }
    if louo:
        if len(users) >= 2:
            scheme, groups = "leave-one-user-out", [(u, [t for t in trials if t.user == u]) for u in users]
        elif len(trials) >= 2:
            scheme, groups = "leave-one-trial-out", [(t.name, [t]) for t in trials]
        else:
            scheme, groups = "none", []
        folds = []
        for held, test in groups:
            names = {t.name for t in test}
            train = [t for t in trials if t.name not in names]
            folds.append({"held_out": held, "train_trials": [t.name for t in train],
                          "test_trials": [t.name for t in test],
                          "families": _run_fold(train, test, families, inputs, output, orders)})
        summary = {}
        for fam in families:
            one = [f["families"][fam]["one_step_pct"] for f in folds]
            free = [f["families"][fam]["free_run_pct"] for f in folds]
            summary[fam] = {
                "one_step_pct": float(np.mean(one)) if one else None,
                "free_run_pct": float(np.mean(free)) if free else None,
                "one_step_min": float(np.min(one)) if one else None,
                "free_run_min": float(np.min(free)) if free else None,
                "one_step_max": float(np.max(one)) if one else None,
                "free_run_max": float(np.max(free)) if free else None,
                "one_step_std": float(np.std(one)) if one else None,
                "free_run_std": float(np.std(free)) if free else None,
                "one_step_ci": summarize(one) if one else None,
                "free_run_ci": summarize(free) if free else None,
                "fit_s": float(np.mean([f["families"][fam]["fit_s"] for f in folds])) if folds else None,
            }
        report["louo"] = {"scheme": scheme, "folds": folds, "summary": summary}
    if test_users:
        tu = _user_set(test_users)
        test = [t for t in trials if t.user in tu]
        train = [t for t in trials if t.user not in tu]
        if not test or not train:
            which = "test" if not test else "training"
            raise ConfigError(f"test users {','.join(tu)} leave no {which} trials "
                              f"(users present: {','.join(users)})")
        report["split"] = {"test_users": tu, "train_users": sorted({t.user for t in train}),
                           "train_trials": [t.name for t in train], "test_trials": [t.name for t in test],
                           "families": _run_fold(train, test, families, inputs, output, orders)}
    report["elapsed_s"] = time.perf_counter() - t_start
    return report


def _user_set(users) -> list[str]:
    """``"B"``, ``"B,C"``, ``"BC"`` or ``["B", "C"]`` -> ``["B", "C"]`` (JIGSAWS users are single letters)."""
    if isinstance(users, str):
        return sorted(set(re.sub(r"[,\s]", "", users)))
    return sorted({str(u) for u in users})


def _best_exportable(report: dict, families) -> tuple[str | None, str]:
    cands = [f for f in families if f in EXPORTABLE]
    if not cands:
        return None, "no exportable family compared"
    lo = report.get("louo")
    if lo and lo["folds"]:
        key = {f: lo["summary"][f]["one_step_pct"] for f in cands}
        return max(key, key=key.get), f"best {lo['scheme']} one-step fit %"
    if report.get("split"):
        key = {f: report["split"]["families"][f]["one_step_pct"] for f in cands}
        return max(key, key=key.get), "best train/test split one-step fit %"
    return ("arx" if "arx" in cands else cands[0]), "no validation possible (single trial); default"


def run_sysid(trials, arm: str = "right", families=FAMILIES, inputs=None, export_family: str = "best",
              test_users=None, orders: dict | None = None) -> tuple[dict, StateSpaceModel]:
    """Compare the families and export one model of ``psm_<arm>.pos``: ``(report, StateSpaceModel)``.

    ``inputs=None`` uses the detected paired master's ``pos.delta``. ``export_family="best"`` exports the
    exportable family with the best leave-one-user-out one-step fit (fitted on all ``trials``); any of
    ``arx``/``tf``/``ss`` can be forced. The model's ``fit`` holds that family's validation figures and
    ``extra`` the pairing, orders and state map. ``arm="both"`` identifies one joint model of both
    instruments (output ``psm_left.pos+psm_right.pos``, 6 outputs, both paired masters' increments in).
    """
    try:
        output = "psm_left.pos+psm_right.pos" if arm == "both" else f"{psm_arm(arm)}.pos"
    except ValueError as e:
        raise ConfigError(f"arm must be 'left', 'right' or 'both', not {arm!r}") from e
    trials = _check_trials(trials)
    families = [families] if isinstance(families, str) else list(families)
    orders = dict(orders or {})
    export_family = export_family or "best"
    if export_family != "best" and export_family not in EXPORTABLE:
        raise ConfigError(f"export family must be 'best' or one of {', '.join(EXPORTABLE)}, not "
                          f"{export_family!r}")
    report = compare(trials, families, inputs, output, test_users, orders)
    if export_family == "best":
        fam, why = _best_exportable(report, families)
        if fam is None:
            fam, why = "arx", "no exportable family compared; default arx"
    else:
        fam, why = export_family, "requested"
    model = make_family(fam, **orders.get(fam, {})).fit(trials, report["inputs"], output)
    lo = report.get("louo")
    if lo and lo["folds"] and fam in lo["summary"]:
        s = lo["summary"][fam]
        fit = {"scheme": lo["scheme"], "one_step_pct": s["one_step_pct"], "free_run_pct": s["free_run_pct"],
               "trials": [r for f in lo["folds"] for r in
                          ({"trial": x["trial"], "one_step_pct": x["one_step_pct"],
                            "free_run_pct": x["free_run_pct"]} for x in f["families"][fam]["trials"])]}
    elif report.get("split") and fam in report["split"]["families"]:
        s = report["split"]["families"][fam]
        fit = {"scheme": "split", "one_step_pct": s["one_step_pct"], "free_run_pct": s["free_run_pct"]}
    else:
        ev = evaluate(model, trials)
        fit = {"scheme": "training", "one_step_pct": ev["one_step_pct"], "free_run_pct": ev["free_run_pct"]}
    if report.get("split") and fam in report["split"]["families"]:
        s = report["split"]["families"][fam]
        fit["split"] = {"test_users": report["split"]["test_users"], "one_step_pct": s["one_step_pct"],
                        "free_run_pct": s["free_run_pct"]}
    ssm = model.to_state_space(trials, fit=fit, extra={"pairing": report["pairing"], "selected_by": why,
                                                       "orders": model.params()})
    A, B, C, Q, R = ssm.matrices()
    report["export"] = {"family": fam, "selected_by": why, "n_states": ssm.n_states,
                        "Q_trace": float(np.trace(Q)), "R_diag": np.diag(R).tolist(),
                        "max_abs_eig_A": float(np.max(np.abs(np.linalg.eigvals(A)))),
                        "params": model.params()}
    return report, ssm


def loo_models(trials, arm: str = "right", family: str | None = "arx", inputs=None,
               orders: dict | None = None) -> dict[str, StateSpaceModel]:
    """Leave-one-user-out exported models: ``{user: model fitted on all other users' trials}``.

    For evaluating a filter on every user with a model that never saw that user. ``inputs=None`` detects
    the pairing on each fold's training trials; ``orders`` maps a family to its keywords as in
    :func:`compare`. Needs trials of at least two users.
    """
    trials = _check_trials(trials)
    family = family or "arx"
    if family not in EXPORTABLE:
        raise ConfigError(f"family {family!r} cannot be exported; use one of {', '.join(EXPORTABLE)}")
    try:
        output = "psm_left.pos+psm_right.pos" if arm == "both" else f"{psm_arm(arm)}.pos"
    except ValueError as e:
        raise ConfigError(f"arm must be 'left', 'right' or 'both', not {arm!r}") from e
    users = sorted({t.user for t in trials})
    if len(users) < 2:
        raise ConfigError(f"leave-one-user-out models need trials of two or more users (found "
                          f"{','.join(users) or 'none'}); identify one with `tikf sysid` and pass --model")
    models = {}
    for user in users:
        train = [t for t in trials if t.user != user]
        ins, pairing = (inputs, None) if inputs is not None else _default_inputs(train, output)
        model = make_family(family, **(orders or {}).get(family, {})).fit(train, ins, output)
        models[user] = model.to_state_space(
            train, fit={"scheme": "training", "held_out_user": user},
            extra={"pairing": pairing, "held_out_user": user, "orders": model.params()})
    return models


# ----------------------------------------------------------------------------------------------------
# presentation
# ----------------------------------------------------------------------------------------------------
def _fmt(v) -> str:
    return "   n/a" if v is None or not np.isfinite(v) else f"{v:7.3f}"


def report_table(report: dict) -> str:
    """A plain-text table of a :func:`compare` / :func:`run_sysid` report."""
    fams = report["families"]
    src = ", ".join(report["inputs"])
    lines = [f"System identification: {report['output']} <- {src}  ({report['n_trials']} trials, "
             f"{report['n_samples']} samples, users {','.join(report['users'])})"]
    if report.get("pairing"):
        pr = report["pairing"]
        if "pairs" in pr:
            for psm, mtm in pr["pairs"].items():
                lines.append(f"pairing R² for {psm}: " + ", ".join(f"{k} {v:.4f}" for k, v in pr["r2"][psm].items())
                             + f"  -> {mtm}")
        else:
            lines.append("pairing R²: " + ", ".join(f"{k} {v:.4f}" for k, v in pr["r2"].items())
                         + f"  -> {pr['mtm']}")
    lo = report.get("louo")
    if lo and lo["folds"]:
        lines += ["", f"{lo['scheme']} (mean over {len(lo['folds'])} held-out groups), fit %",
                  f"{'family':<7} {'export':<6} {'one-step':>8} {'min':>7} {'free-run':>8} {'min':>7} "
                  f"{'fit s':>6}"]
        for f in fams:
            s = lo["summary"][f]
            lines.append(f"{f:<7} {'yes' if f in EXPORTABLE else 'no':<6} {_fmt(s['one_step_pct']):>8} "
                         f"{_fmt(s['one_step_min'])} {_fmt(s['free_run_pct']):>8} {_fmt(s['free_run_min'])} "
                         f"{s['fit_s']:6.2f}")
        if lo["scheme"] == "leave-one-user-out":
            lines += ["", "per held-out user, one-step / free-run fit %",
                      f"{'user':<6}" + "".join(f"{f:>18}" for f in fams)]
            for fold in lo["folds"]:
                res = fold["families"]
                cells = "".join(f"{res[f]['one_step_pct']:>9.3f}/{res[f]['free_run_pct']:<8.2f}"
                                for f in fams)
                lines.append(f"{fold['held_out']:<6}{cells}")
    sp = report.get("split")
    if sp:
        lines += ["", f"train users {','.join(sp['train_users'])} -> test users {','.join(sp['test_users'])} "
                      f"({len(sp['test_trials'])} test trials), fit %",
                  f"{'family':<7} {'export':<6} {'one-step':>8} {'free-run':>8}"]
        for f in fams:
            s = sp["families"][f]
            lines.append(f"{f:<7} {'yes' if f in EXPORTABLE else 'no':<6} {_fmt(s['one_step_pct']):>8} "
                         f"{_fmt(s['free_run_pct']):>8}")
    ex = report.get("export")
    if ex:
        lines += ["", f"exported: {ex['family']} ({ex['selected_by']}), {ex['n_states']} states, "
                      f"R diag {', '.join(f'{v:.2e}' for v in ex['R_diag'])} m²"]
    return "\n".join(lines)
