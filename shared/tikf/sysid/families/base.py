"""What every model family shares: fitting on trials, and the export to a state-space model with Q and R."""

from __future__ import annotations

import time

import numpy as np

from tikf import __version__
from tikf.data.trial import Trial
from tikf.errors import DataError, ModelError
from tikf.features import compute_features
from tikf.model import StateSpaceModel, from_arrays
from tikf.sysid.common import check_inputs, check_trials, output_columns, output_names, padded, window
from tikf.sysid.noise import measurement_noise, psd
from tikf.sysid.scores import evaluate


class Family:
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
        trials = check_trials(trials)
        self.inputs = check_inputs(inputs)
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
        return padded(trial, self.inputs, self._cols, self.pad)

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
        for tr in check_trials(train_trials):
            y = self.outputs_of(tr)
            u = compute_features(tr.kin, self.inputs)
            yu.append((y, u))
            if len(tr) < W + 2:
                continue
            X = window(y, u, W) @ M.T  # states at k = W..N-1
            E.append(X[1:] - X[:-1] @ A.T - u[W + 1:] @ B.T)
        if not E:
            raise DataError(train_trials[0].source or train_trials[0].name, "trials too short to export")
        E = np.vstack(E)
        Q = psd(E.T @ E / E.shape[0])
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
