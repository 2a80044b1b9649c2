"""The state-space filter model that identification exports and every filter and service loads.

Convention (one step = one sample period ``1/rate_hz``)::

    x[k] = A x[k-1] + B u[k] + w[k],   w ~ N(0, Q)
    y[k] = C x[k]            + v[k],   v ~ N(0, R)

``u[k]`` are the features named in ``inputs`` (see :mod:`tikf.features`), computed from the master sample
taken at k; ``y`` is the instrument (PSM) position in metres, named in ``outputs``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from tikf.errors import ModelError
from tikf.features import feature_width
from tikf.fileio import write_text_atomic

SCHEMA = "tikf.model/1"


class StateSpaceModel(BaseModel):
    """A versioned, validated linear-Gaussian model of how the PSM follows the MTM."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    schema_: str = Field(SCHEMA, alias="schema")
    family: str  # e.g. "arx", "ss", "tf", "narx-linearised"
    rate_hz: float = Field(gt=0)
    inputs: list[str]
    outputs: list[str]
    A: list[list[float]]
    B: list[list[float]]
    C: list[list[float]]
    Q: list[list[float]]
    R: list[list[float]]
    description: str = ""
    training_trials: list[str] = []
    fit: dict = {}  # validation figures, e.g. {"one_step_pct": .., "free_run_pct": .., "trials": [...]}
    extra: dict = {}  # provenance: pairing, orders, seed, tikf version

    @model_validator(mode="after")
    def _shapes(self):
        if self.schema_ != SCHEMA:
            raise ValueError(f"schema {self.schema_!r} is not {SCHEMA!r}")
        try:
            A, B, C, Q, R = (np.asarray(m, dtype=float) for m in (self.A, self.B, self.C, self.Q, self.R))
        except ValueError as e:
            raise ValueError(f"a matrix is ragged: {e}") from None
        n = A.shape[0] if A.ndim == 2 else -1
        m = feature_width(self.inputs)
        p = len(self.outputs)
        want = {"A": (A, (n, n)), "B": (B, (n, m)), "C": (C, (p, n)), "Q": (Q, (n, n)), "R": (R, (p, p))}
        for name, (mat, shape) in want.items():
            if mat.shape != shape:
                raise ValueError(f"{name} has shape {mat.shape}, expected {shape} (n={n}, m={m}, p={p})")
            if not np.all(np.isfinite(mat)):
                raise ValueError(f"{name} holds NaN or inf")
        for name, mat in (("Q", Q), ("R", R)):
            if not np.allclose(mat, mat.T) or np.min(np.linalg.eigvalsh(mat)) < -1e-15:
                raise ValueError(f"{name} is not a symmetric positive semi-definite covariance")
        if np.any(np.diag(R) <= 0):
            raise ValueError("R must have a positive diagonal")
        return self

    # numpy views -----------------------------------------------------------------------------------
    def matrices(self) -> tuple[np.ndarray, ...]:
        """(A, B, C, Q, R) as contiguous float64 arrays."""
        return tuple(np.ascontiguousarray(np.asarray(m, dtype=np.float64)) for m in
                     (self.A, self.B, self.C, self.Q, self.R))

    @property
    def n_states(self) -> int:
        return len(self.A)

    def initial_state(self, y0: np.ndarray) -> np.ndarray:
        """The least-squares state whose output is ``y0`` (x0 = C⁺ y0)."""
        C = np.asarray(self.C, dtype=np.float64)
        return np.linalg.pinv(C) @ np.asarray(y0, dtype=np.float64)

    # files -----------------------------------------------------------------------------------------
    def to_json(self) -> str:
        return json.dumps(self.model_dump(by_alias=True), indent=1)

    def save(self, path: str | Path) -> None:
        write_text_atomic(path, self.to_json() + "\n")

    @classmethod
    def load(cls, path: str | Path) -> StateSpaceModel:
        path = Path(path)
        try:
            doc = json.loads(path.read_text())
        except FileNotFoundError:
            raise ModelError(f"{path}: no such model file") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ModelError(f"{path}: not a readable JSON model file ({e})") from None
        if not isinstance(doc, dict):
            raise ModelError(f"{path}: a model file holds a JSON object, found {type(doc).__name__}")
        if doc.get("schema") != SCHEMA:
            raise ModelError(f"{path}: schema {doc.get('schema')!r} is not {SCHEMA!r}; re-run `tikf sysid`")
        try:
            return cls.model_validate(doc)
        except ValidationError as e:
            first = e.errors()[0]
            loc = ".".join(str(x) for x in first["loc"]) or "model"
            raise ModelError(f"{path}: {loc}: {first['msg']}") from None


def from_arrays(family: str, rate_hz: float, inputs: list[str], outputs: list[str], A, B, C, Q, R,
                **kw) -> StateSpaceModel:
    """Build a model from numpy arrays (validated)."""
    lst = lambda m: np.asarray(m, dtype=float).tolist()  # noqa: E731
    return StateSpaceModel(family=family, rate_hz=rate_hz, inputs=inputs, outputs=outputs,
                           A=lst(A), B=lst(B), C=lst(C), Q=lst(Q), R=lst(R), **kw)


DEFAULT_MODEL = Path(__file__).resolve().parent / "resources" / "default_model.json"


def default_model() -> StateSpaceModel:
    """The built-in model for the embedded synthetic generator (``tikf sysid --families arx,ss --export arx``
    on the default synthetic dataset, users B–F)."""
    return StateSpaceModel.load(DEFAULT_MODEL)


def load_model(path: str | None) -> StateSpaceModel:
    """The model in ``path`` (``tikf sysid``'s JSON), or the built-in one for the synthetic generator."""
    return default_model() if path is None else StateSpaceModel.load(path)


def output_column(model: StateSpaceModel) -> str:
    """``psm_right.pos`` from outputs named ``psm_right.pos.x`` …"""
    heads = {o.rsplit(".", 1)[0] for o in model.outputs}
    if len(heads) != 1:
        raise ModelError(f"model outputs {model.outputs} are not one instrument's position: use a model "
                         "identified with --arm right or --arm left")
    return heads.pop()
