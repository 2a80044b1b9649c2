"""The exported models (:mod:`tikf.model`) run on measured data: one-step predictions and free runs."""

from __future__ import annotations

import numpy as np

from tikf.data.trial import Trial
from tikf.errors import ModelError
from tikf.features import compute_features
from tikf.model import StateSpaceModel
from tikf.sysid.common import output_columns, padded, window


def _ss_one_step(A, B, C, M, W, y_pad, u_pad, N) -> np.ndarray:
    """ŷ[k] = C (A x[k-1] + B u[k]), x[k-1] = M φ[k-1]; inputs padded with ≥ W+1 rest samples."""
    Phi = window(y_pad, u_pad, W)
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
    y_pad, u_pad = padded(trial, ssm.inputs, output_columns(ssm.outputs), W + 1)
    return _ss_one_step(A, B, C, M, W, y_pad, u_pad, len(trial))


def state_space_simulate(ssm: StateSpaceModel, trial: Trial) -> np.ndarray:
    """(N, p) free run of a model from x0 = C⁺ y0 (``ssm.initial_state``), driven by the inputs only."""
    A, B, C, _, _ = ssm.matrices()
    y = trial.kin[:, output_columns(ssm.outputs)]
    u = compute_features(trial.kin, ssm.inputs)
    return _ss_run(A, B, C, ssm.initial_state(y[0]), u)
