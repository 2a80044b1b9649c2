"""The model files that identification exports and every filter and service loads.

**Position** (:class:`StateSpaceModel`, schema ``tikf.model/1``), one instrument, one step = one sample period
``1/rate_hz``::

    x[k] = A x[k-1] + B u[k] + w[k],   w ~ N(0, Q)
    y[k] = C x[k]            + v[k],   v ~ N(0, R)

``u[k]`` are the features named in ``inputs`` (see :mod:`tikf.features`), computed from the master sample
taken at k; ``y`` is the instrument (PSM) position in metres, named in ``outputs``.

**The whole instrument** (:class:`Model`, schema ``tikf.model/2``): per instrument (``instruments["right"]``,
``["left"]``) its master, its position model (a ``tikf.model/1`` object without its own ``schema`` key), and how its
orientation (:class:`OrientationMap`) and jaw (:class:`JawMap`) follow the master, each predicted from an *anchor*
a (a received instrument sample and the master row in force then) for command m, with a variance per tangent axis
``r + q·|m − a|`` (rad², m − a in ticks)::

    R̂(m) = F · Rm(m) · Rm(a)ᵀ · Fᵀ · Rp(a)        (families frame, world: F = I)
    R̂(m) = F · Rm(m) · E                          (family fixed: no anchor)
    ĵ(m) = jaw(a) + f(grip(m)) − f(grip(a))      (f piecewise linear through knots)

:meth:`Model.load` also reads a ``tikf.model/1`` file, as a position-only model of its one instrument.
:func:`load_model` / :func:`default_model` still return one :class:`StateSpaceModel` (the right instrument's
position if present, else the only one); :func:`load_full` / :func:`default_full` the whole :class:`Model`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_serializer, field_validator, model_validator

from tikf.errors import ModelError
from tikf.features import feature_width
from tikf.fileio import read_json_object, write_text_atomic

SCHEMA = "tikf.model/1"
SCHEMA_V2 = "tikf.model/2"
SIDES = ("right", "left")  # the order instruments are identified, written and listed in
ROTATION_TOL = 1e-6  # F and E must be orthonormal to this (max |R Rᵀ − I|)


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
        doc = _read_doc(path)
        if doc.get("schema") == SCHEMA_V2:
            raise ModelError(f"{path}: a {SCHEMA_V2} file (instruments with orientation and jaw): read it with "
                             "tikf.model.load_model(path, arm) or Model.load(path)")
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


def output_column(model: StateSpaceModel) -> str:
    """``psm_right.pos`` from outputs named ``psm_right.pos.x`` …"""
    heads = {o.rsplit(".", 1)[0] for o in model.outputs}
    if len(heads) != 1:
        raise ModelError(f"model outputs {model.outputs} are not one instrument's position: use a model "
                         "identified with --arm right or --arm left")
    return heads.pop()


# ----------------------------------------------------------------------------------------------------
# tikf.model/2: the whole instrument (position, orientation, jaw), per instrument
# ----------------------------------------------------------------------------------------------------
def _check_rotation(M, name: str):
    """``M`` unchanged if it is a 3×3 rotation (finite, orthonormal to ROTATION_TOL, det +1); ValueError naming it."""
    try:
        R = np.asarray(M, dtype=np.float64)
    except ValueError as e:
        raise ValueError(f"{name} is ragged: {e}") from None
    if R.shape != (3, 3):
        raise ValueError(f"{name} has shape {R.shape}, expected (3, 3)")
    if not np.all(np.isfinite(R)):
        raise ValueError(f"{name} holds NaN or inf")
    dev = float(np.max(np.abs(R @ R.T - np.eye(3))))
    if dev > ROTATION_TOL:
        raise ValueError(f"{name} is not a rotation: max |{name} {name}ᵀ − I| = {dev:.3g} > {ROTATION_TOL:g}")
    if np.linalg.det(R) < 0:
        raise ValueError(f"{name} is not a rotation: its determinant is −1 (a reflection)")
    return M


MAX_JAW_LAGS = 16  # the most lag maps a dynamic jaw map may hold (the estimator reads them all, per tick)


class _Map(BaseModel):
    """What the orientation and jaw maps share: the variance r + q·|h| of a prediction h ticks from its anchor."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    q_rad2_per_tick: float = Field(ge=0, allow_inf_nan=False)  # growth of the variance per tick from the anchor
    r_rad2: float = Field(gt=0, allow_inf_nan=False)  # the variance at the anchor (h = 0)
    horizon_ticks: int = Field(ge=1)  # the horizon the families were compared at
    residual_deg: dict = {}  # the validation figures (RMS residual, degrees, per family and horizon)

    def variance(self, h_ticks):
        """r + q·|h| (rad²; per tangent axis for orientation), elementwise over ``h_ticks``."""
        v = self.r_rad2 + self.q_rad2_per_tick * np.abs(np.asarray(h_ticks, dtype=np.float64))
        return float(v) if v.ndim == 0 else v


class OrientationMap(_Map):
    """How the instrument's orientation follows its master's: ``R̂(m) = F Rm_m Rm_aᵀ Fᵀ Rp_a`` from an anchor
    (``frame``; ``world``: F = I) or ``F Rm_m E`` without one (``fixed``)."""

    family: Literal["frame", "world", "fixed"]
    F: list[list[float]]  # master world frame → patient world frame
    E: list[list[float]]  # the identified fixed tool offset (master tool frame → instrument tool frame)

    @field_validator("F", "E")
    @classmethod
    def _rotations(cls, v, info):
        return _check_rotation(v, info.field_name)

    @model_validator(mode="after")
    def _world(self):
        if self.family == "world" and np.max(np.abs(np.asarray(self.F) - np.eye(3))) > ROTATION_TOL:
            raise ValueError("F must be the identity for family 'world'")
        return self

    def predict(self, Rm_m, Rm_a=None, Rp_a=None) -> np.ndarray:
        """The instrument's rotation (…, 3, 3) under master rotation ``Rm_m``, anchored at the master rotation
        ``Rm_a`` in force when the instrument was at ``Rp_a`` (broadcast over leading axes; ``fixed`` ignores them)."""
        F = np.asarray(self.F, dtype=np.float64)
        Rm_m = np.asarray(Rm_m, dtype=np.float64)
        if self.family == "fixed":
            return F @ Rm_m @ np.asarray(self.E, dtype=np.float64)
        if Rm_a is None or Rp_a is None:
            raise ValueError(f"orientation family {self.family!r} predicts from an anchor: pass Rm_a and Rp_a")
        Rm_a, Rp_a = np.asarray(Rm_a, dtype=np.float64), np.asarray(Rp_a, dtype=np.float64)
        return F @ Rm_m @ np.swapaxes(Rm_a, -1, -2) @ F.T @ Rp_a


class JawMap(_Map):
    """How the instrument's jaw follows its master's grip: ``ĵ(m) = jaw_a + f(grip_m) − f(grip_a)``, f piecewise
    linear through the knots (``affine``: extrapolated linearly; ``monotone``: nondecreasing, flat beyond).

    ``dynamic``: the jaw follows the grip a few ticks late, so the map is one piecewise-linear f_l per lag l
    (``lag_jaw_rad``, flat beyond the knots) and ``jaw_rad`` their sum f (the response to a grip held still):
    ``ĵ(m) = jaw_a + ũ(m) − ũ(a) + κ(m − a) Δo(a)`` with ``ũ(s) = Σ_l f_l(grip(s − l))``, the offset o = jaw − ũ
    carried on with its velocity Δo decaying as an AR(1) of coefficient ``offset_ar`` (κ(h) = Σ_{l=1..h} ρˡ).
    Every prediction is clipped to the jaw's mechanical range ``jaw_range_rad`` (the training data's extremes): a
    grip that closes and opens again while the jaw does not follow (the master's grip flicked, the jaw wide open)
    otherwise anchors predictions beyond what the jaw can reach."""

    family: Literal["affine", "monotone", "dynamic"]
    grip_rad: list[float] = Field(min_length=2)  # knots: the master's grip angle, strictly increasing
    jaw_rad: list[float]  # f at the knots
    lag_jaw_rad: list[list[float]] = []  # dynamic: f_l at the knots, lag l = 0, 1, …
    offset_ar: float = Field(0.0, ge=-0.99, le=0.99, allow_inf_nan=False)  # dynamic: ρ of the offset's increments
    jaw_range_rad: list[float] = []  # [lo, hi]: the jaw's mechanical range (predictions are clipped to it); [] none

    @field_validator("grip_rad", "jaw_rad")
    @classmethod
    def _finite(cls, v, info):
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{info.field_name} holds NaN or inf")
        if info.field_name == "grip_rad" and np.any(np.diff(v) <= 0):
            raise ValueError("grip_rad (the knots) must be strictly increasing")
        return v

    @model_validator(mode="after")
    def _values(self):
        r = self.jaw_range_rad
        if r and (len(r) != 2 or not np.all(np.isfinite(r)) or not r[0] < r[1]):
            raise ValueError(f"jaw_range_rad must be [lo, hi] with lo < hi, finite, or empty; got {r}")
        n = len(self.grip_rad)
        if len(self.jaw_rad) != n:
            raise ValueError(f"jaw_rad has {len(self.jaw_rad)} values for {n} knots in grip_rad")
        if self.family == "monotone" and np.any(np.diff(self.jaw_rad) < 0):
            raise ValueError("jaw_rad must be nondecreasing for family 'monotone'")
        if self.family != "dynamic":
            if self.lag_jaw_rad or self.offset_ar:
                raise ValueError(f"lag_jaw_rad and offset_ar belong to family 'dynamic', not {self.family!r}")
            return self
        if not self.lag_jaw_rad or len(self.lag_jaw_rad) > MAX_JAW_LAGS:
            raise ValueError(f"lag_jaw_rad needs 1 to {MAX_JAW_LAGS} maps for family 'dynamic'")
        L = np.asarray(self.lag_jaw_rad, dtype=np.float64) if all(len(v) == n for v in self.lag_jaw_rad) else None
        if L is None or not np.all(np.isfinite(L)):
            raise ValueError(f"lag_jaw_rad: each map holds {n} finite values (one per knot)")
        if np.max(np.abs(L.sum(axis=0) - np.asarray(self.jaw_rad))) > 1e-9:
            raise ValueError("jaw_rad must be the sum of the lag maps for family 'dynamic'")
        return self

    def f(self, grip) -> np.ndarray:
        """The static map at master grip angles (rad), elementwise."""
        g = np.asarray(grip, dtype=np.float64)
        x, y = np.asarray(self.grip_rad), np.asarray(self.jaw_rad)
        v = np.interp(g, x, y)  # flat beyond the end knots
        if self.family == "affine":
            lo, hi = (y[1] - y[0]) / (x[1] - x[0]), (y[-1] - y[-2]) / (x[-1] - x[-2])
            v = np.where(g < x[0], y[0] + lo * (g - x[0]), np.where(g > x[-1], y[-1] + hi * (g - x[-1]), v))
        return v

    def filtered(self, grip) -> np.ndarray:
        """ũ(s) = Σ_l f_l(grip(s − l)) over a grip series (the series' first value before it); f for static maps."""
        g = np.asarray(grip, dtype=np.float64)
        if self.family != "dynamic":
            return self.f(g)
        out = np.zeros_like(g)
        for lag, vals in enumerate(self.lag_jaw_rad):
            shifted = np.concatenate([np.full(min(lag, g.size), g[:1]), g[:g.size - lag]]) if lag else g
            out += np.interp(shifted, self.grip_rad, vals)
        return out

    def clip(self, jaw, anchor=None) -> np.ndarray:
        """``jaw`` within the mechanical range (unchanged without one), widened to the ``anchor`` jaw where that lies
        beyond it (a jaw seen is within reach)."""
        j = np.asarray(jaw, dtype=np.float64)
        if not self.jaw_range_rad:
            return j
        lo, hi = self.jaw_range_rad
        if anchor is not None:
            lo, hi = np.minimum(lo, anchor), np.maximum(hi, anchor)
        return np.clip(j, lo, hi)

    def predict(self, grip_m, grip_a, jaw_a) -> np.ndarray:
        """The jaw (rad) under master grip ``grip_m``, anchored at grip ``grip_a`` in force when it was ``jaw_a``,
        through the static map, within the mechanical range."""
        return self.clip(np.asarray(jaw_a, dtype=np.float64) + self.f(grip_m) - self.f(grip_a), jaw_a)

    def predict_series(self, grip, jaw, h: int) -> np.ndarray:
        """ĵ(k) for k = h … N−1 from anchors k − h of one recorded series, as the estimator predicts: through ũ and,
        for ``dynamic``, the offset's velocity at the anchor (o(a) − o(a − 1))."""
        g, j = np.asarray(grip, dtype=np.float64), np.asarray(jaw, dtype=np.float64)
        u = self.filtered(g)
        pred = j[:-h] + u[h:] - u[:-h]
        if self.family == "dynamic" and self.offset_ar:
            o = j - u
            do = np.concatenate([[0.0], np.diff(o)])[:-h]
            rho = self.offset_ar
            pred = pred + rho * (1.0 - rho**h) / (1.0 - rho) * do
        return self.clip(pred, j[:-h])


class InstrumentModel(BaseModel):
    """One instrument (``psm_<arm>``): its master, its position model, and its orientation and jaw maps (None: not
    identified, e.g. a file without rotation columns, or read from a ``tikf.model/1`` file)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    arm: Literal["left", "right"]
    mtm: Literal["mtm_left", "mtm_right"]  # the master that drives it (detected pairing)
    position: StateSpaceModel
    orientation: OrientationMap | None = None
    jaw: JawMap | None = None

    @model_validator(mode="after")
    def _position_is_this_arm(self):
        heads = {o.rsplit(".", 1)[0] for o in self.position.outputs}
        if heads != {f"psm_{self.arm}.pos"}:
            raise ValueError(f"position: outputs {self.position.outputs} are not psm_{self.arm}'s position")
        return self

    @field_serializer("position")
    def _position_without_schema(self, position: StateSpaceModel) -> dict:
        return position.model_dump(by_alias=True, exclude={"schema_"})

    @property
    def psm(self) -> str:
        return f"psm_{self.arm}"


def _validated(cls, doc: dict, path):
    """``cls.model_validate(doc)``; a ModelError naming the file, the first bad field and what is wrong."""
    try:
        return cls.model_validate(doc)
    except ValidationError as e:
        first = e.errors()[0]
        loc = ".".join(str(x) for x in first["loc"]) or "model"
        raise ModelError(f"{path}: {loc}: {first['msg'].removeprefix('Value error, ')}") from None


def _read_doc(path: Path) -> dict:
    return read_json_object(path, "model file", ModelError)


class Model(BaseModel):
    """A ``tikf.model/2`` file: every identified instrument (keys ``"left"``/``"right"``, each its ``arm``), all at
    ``rate_hz``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    schema_: str = Field(SCHEMA_V2, alias="schema")
    rate_hz: float = Field(gt=0)
    instruments: dict[str, InstrumentModel]
    description: str = ""
    training_trials: list[str] = []
    fit: dict = {}  # summary figures per instrument; each map and position model holds its own
    extra: dict = {}  # provenance: tikf version, warnings of the identification, what a v1 file was

    @field_validator("instruments")
    @classmethod
    def _keys(cls, v):
        if not v:
            raise ValueError("at least one instrument is needed")
        for key, ins in v.items():
            if key != ins.arm:
                raise ValueError(f"key {key!r} holds the instrument of arm {ins.arm!r}: each key must be its arm")
        return v

    @model_validator(mode="after")
    def _schema_and_rates(self):
        if self.schema_ != SCHEMA_V2:
            raise ValueError(f"schema {self.schema_!r} is not {SCHEMA_V2!r}")
        for side, ins in self.instruments.items():
            if ins.position.rate_hz != self.rate_hz:
                raise ValueError(f"instruments.{side}.position.rate_hz is {ins.position.rate_hz:g} Hz, not the "
                                 f"model's rate_hz {self.rate_hz:g} Hz")
        return self

    @property
    def sides(self) -> tuple[str, ...]:
        """The instruments present, right first."""
        return tuple(s for s in SIDES if s in self.instruments)

    @property
    def position_only(self) -> bool:
        """True when no instrument has an orientation or jaw map (e.g. a ``tikf.model/1`` file)."""
        return all(i.orientation is None and i.jaw is None for i in self.instruments.values())

    def instrument(self, side: str) -> InstrumentModel:
        """The instrument ``side`` (``"left"``/``"right"``); ModelError if the model has none."""
        if side not in self.instruments:
            raise ModelError(f"the model has no {side!r} instrument (it holds {', '.join(self.sides)}); identify "
                             f"one with `tikf sysid --arm {side}`")
        return self.instruments[side]

    def position(self, side: str | None = None) -> StateSpaceModel:
        """The position model of ``side``; None: the right instrument's if present, else the only one."""
        return self.instrument(side or ("right" if "right" in self.instruments else self.sides[0])).position

    # files -----------------------------------------------------------------------------------------
    def to_json(self) -> str:
        return json.dumps(self.model_dump(by_alias=True), indent=1)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json() + "\n")

    @classmethod
    def from_position(cls, ssm: StateSpaceModel) -> Model:
        """A position-only model of a ``tikf.model/1`` model's instrument: its arm from the outputs, its master
        from ``extra.pairing`` (else the inputs)."""
        psm = output_column(ssm).split(".")[0]
        if not psm.startswith("psm_"):
            raise ModelError(f"model outputs {ssm.outputs} are not an instrument's position")
        pairing = (ssm.extra or {}).get("pairing") or {}
        mtm = pairing.get("mtm") if isinstance(pairing, dict) else None
        if mtm not in ("mtm_left", "mtm_right"):
            masters = list(dict.fromkeys(name.split(".")[0] for name in ssm.inputs))
            if len(masters) != 1:
                raise ModelError(f"cannot tell which master drives {psm}: no extra.pairing.mtm and inputs {ssm.inputs}")
            mtm = masters[0]
        ins = InstrumentModel(arm=psm.removeprefix("psm_"), mtm=mtm, position=ssm)
        return cls(rate_hz=ssm.rate_hz, instruments={ins.arm: ins}, description=ssm.description,
                   training_trials=list(ssm.training_trials), extra={"read_from": SCHEMA})

    @classmethod
    def load(cls, path: str | Path) -> Model:
        """A ``tikf.model/2`` file, or a ``tikf.model/1`` file as a position-only model; ModelError otherwise."""
        path = Path(path)
        doc = _read_doc(path)
        schema = doc.get("schema")
        if schema == SCHEMA:
            ssm = _validated(StateSpaceModel, doc, path)
            try:
                return cls.from_position(ssm)
            except (ModelError, ValidationError) as e:
                raise ModelError(f"{path}: {e}") from None
        if schema != SCHEMA_V2:
            raise ModelError(f"{path}: schema {schema!r} is neither {SCHEMA_V2!r} nor {SCHEMA!r}; re-run `tikf sysid`")
        return _validated(cls, doc, path)


DEFAULT_MODEL = Path(__file__).resolve().parent / "resources" / "default_model.json"


def default_full() -> Model:
    """The built-in model of both instruments for the embedded synthetic generator (``tikf sysid --families arx,ss
    --export arx`` on the default synthetic dataset, users B–F)."""
    return Model.load(DEFAULT_MODEL)


def load_full(path: str | Path | None = None) -> Model:
    """The model in ``path`` (``tikf sysid``'s JSON, v2 or v1), or the built-in one (None)."""
    return default_full() if path is None else Model.load(path)


def default_model() -> StateSpaceModel:
    """The built-in position model of the right instrument (see :func:`default_full`)."""
    return default_full().position()


def load_model(path: str | Path | None, arm: str | None = None) -> StateSpaceModel:
    """The position model of instrument ``arm`` in ``path`` (v2 or v1), or the built-in one (None); ``arm=None``:
    the right instrument's if present, else the only one."""
    return load_full(path).position(arm)
