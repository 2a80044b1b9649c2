"""What every family and the validation share: names, output columns, lag matrices, least squares, input
checks and the detection of which master drives which instrument."""

from __future__ import annotations

import numpy as np

from tikf.data.columns import column_slice
from tikf.data.trial import Trial
from tikf.errors import ConfigError, DataError
from tikf.features import compute_features, parse_feature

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
        sl = output_slice(part)
        w = sl.stop - sl.start
        names += [f"{part}.{AXES[i]}" if w == 3 else f"{part}.{i}" for i in range(w)]
    return names


def output_columns(names: list[str]) -> list[int]:
    """0-based kinematic columns of output names (``psm_right.pos.x`` or a whole ``psm_right.pos``)."""
    cols: list[int] = []
    for name in names:
        parts = name.split(".")
        sl = output_slice(".".join(parts[:2]))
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


def output_slice(output: str) -> slice:
    """The kinematic columns of an instrument quantity (``psm_right.pos``); ConfigError otherwise."""
    try:
        sl = column_slice(output)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    if not output.startswith("psm_"):
        raise ConfigError(f"output {output!r}: the identified output is an instrument (psm_left/psm_right)")
    return sl


def check_inputs(inputs) -> list[str]:
    """Input feature names as a list; ConfigError if none or one is not a feature."""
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


def padded(trial: Trial, inputs: list[str], out_cols: list[int], P: int) -> tuple[np.ndarray, np.ndarray]:
    """(y, u) of a trial with ``P`` at-rest samples (the first kinematic row repeated) in front."""
    kin = trial.kin
    if P:
        kin = np.vstack([np.repeat(kin[:1], P, axis=0), kin])
    return np.ascontiguousarray(kin[:, out_cols], dtype=np.float64), compute_features(kin, inputs)


def lagmat(a: np.ndarray, lags, start: int) -> np.ndarray:
    """Rows k = start..N-1 of ``[a[k-l] for l in lags]`` side by side."""
    N = a.shape[0]
    lags = list(lags)
    if not lags:
        return np.empty((N - start, 0))
    return np.hstack([a[start - l: N - l] for l in lags])


def incr(y: np.ndarray) -> np.ndarray:
    """d[k] = y[k] - y[k-1], zero at k = 0."""
    return np.vstack([np.zeros((1, y.shape[1])), np.diff(y, axis=0)])


def window(y: np.ndarray, u: np.ndarray, W: int) -> np.ndarray:
    """φ[k] = [y[k]; …; y[k-W]; u[k]; …; u[k-W+1]] for rows k = W..N-1."""
    return np.hstack([lagmat(y, range(W + 1), W), lagmat(u, range(W), W)])


def lstsq(Phi: np.ndarray, Y: np.ndarray, ridge: float = 0.0, penalise=None) -> np.ndarray:
    """Least squares, with a relative ridge (λ·‖column‖²) on the ``penalise`` columns when ridge > 0."""
    if ridge > 0:
        norms = np.linalg.norm(Phi, axis=0)
        norms[norms == 0] = 1.0
        mask = np.ones(Phi.shape[1], bool) if penalise is None else np.asarray(penalise, bool)
        reg = np.diag(np.sqrt(ridge) * norms * mask)[mask]
        Phi = np.vstack([Phi, reg])
        Y = np.vstack([Y, np.zeros((reg.shape[0], Y.shape[1]))])
    return np.linalg.lstsq(Phi, Y, rcond=None)[0]


def check_trials(trials) -> list[Trial]:
    """Trials as a list; ConfigError if none, DataError if their rates differ."""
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
    trials = check_trials(trials)
    psm = psm.split(".")[0]
    target = f"{psm}.pos"
    output_slice(target)
    scores = {}
    for mtm in MASTERS:
        Phis, Ys = [], []
        for tr in trials:
            if len(tr) < lags + 3:
                continue
            d = np.diff(tr.get(target), axis=0)
            dm = np.diff(tr.get(f"{mtm}.pos"), axis=0)
            Phis.append(lagmat(dm, range(lags + 1), lags))
            Ys.append(d[lags:])
        if not Phis:
            raise DataError(trials[0].source or trials[0].name, "trials too short to detect the pairing")
        Phi, Y = np.vstack(Phis), np.vstack(Ys)
        theta = lstsq(Phi, Y)
        ss_res = float(np.sum((Y - Phi @ theta) ** 2))
        ss_tot = float(np.sum((Y - Y.mean(axis=0)) ** 2))
        scores[mtm] = 1.0 - ss_res / ss_tot if ss_tot > 0 else 0.0
    best = max(scores, key=scores.get)
    return best, scores


def default_inputs(trials, output: str) -> tuple[list[str], dict]:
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
