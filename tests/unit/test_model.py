"""The model files: tikf.model/2 (instruments with position, orientation and jaw), reading tikf.model/1 files."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tikf.errors import ModelError
from tikf.model import (
    SCHEMA,
    SCHEMA_V2,
    InstrumentModel,
    JawMap,
    Model,
    OrientationMap,
    StateSpaceModel,
    from_arrays,
    load_full,
    load_model,
)


def _position(arm: str = "right", mtm: str = "mtm_left", pairing: bool = True) -> StateSpaceModel:
    I3 = np.eye(3)
    extra = {"pairing": {"mtm": mtm, "r2": {mtm: 0.99}}} if pairing else {}
    return from_arrays("arx", 30.0, [f"{mtm}.pos.delta"], [f"psm_{arm}.pos.{a}" for a in "xyz"], I3, 0.5 * I3, I3,
                       1e-8 * I3, 1e-10 * I3, training_trials=["T_B001"], extra=extra)


def _rot(*xyz_deg) -> list[list[float]]:
    return Rotation.from_euler("xyz", xyz_deg, degrees=True).as_matrix().tolist()


def _orientation(family: str = "frame") -> OrientationMap:
    F = np.eye(3).tolist() if family == "world" else _rot(0, 0, 30)
    return OrientationMap(family=family, F=F, E=_rot(10, -20, 90), q_rad2_per_tick=2e-6, r_rad2=1e-6,
                          horizon_ticks=5, residual_deg={"h_ticks": [1, 5, 10], family: [0.1, 0.2, 0.3]})


def _jaw(family: str = "monotone") -> JawMap:
    return JawMap(family=family, grip_rad=[-1.0, -0.5, 0.0, 0.5], jaw_rad=[-1.0, -1.0, -0.4, 0.2],
                  q_rad2_per_tick=1e-5, r_rad2=4e-6, horizon_ticks=5)


def _model() -> Model:
    right = InstrumentModel(arm="right", mtm="mtm_left", position=_position(), orientation=_orientation(),
                            jaw=_jaw())
    left = InstrumentModel(arm="left", mtm="mtm_right", position=_position("left", "mtm_right"),
                           orientation=_orientation("world"), jaw=_jaw("affine"))
    return Model(rate_hz=30.0, instruments={"right": right, "left": left}, training_trials=["T_B001"])


def test_round_trip_save_load_equal(tmp_path):
    """A v2 model with both instruments and both maps reads back equal, its position stored without a schema key."""
    m = _model()
    path = tmp_path / "m.json"
    m.save(path)
    doc = json.loads(path.read_text())
    assert doc["schema"] == SCHEMA_V2 and "schema" not in doc["instruments"]["right"]["position"]
    back = Model.load(path)
    assert back == m and back.sides == ("right", "left") and not back.position_only
    assert back.instrument("left").position == m.instrument("left").position
    assert load_full(path) == m and load_model(path) == m.position("right")
    assert load_model(path, "left") == m.instrument("left").position


def test_v1_file_loads_as_position_only(tmp_path):
    """A tikf.model/1 file reads as one instrument (arm from its outputs, master from extra.pairing or the inputs),
    without orientation or jaw; load_model returns the same StateSpaceModel."""
    for arm, mtm, pairing in (("right", "mtm_left", True), ("left", "mtm_right", False)):
        ssm = _position(arm, mtm, pairing)
        path = tmp_path / f"v1-{arm}.json"
        ssm.save(path)
        assert json.loads(path.read_text())["schema"] == SCHEMA
        m = Model.load(path)
        assert m.position_only and m.sides == (arm,) and m.extra["read_from"] == SCHEMA
        ins = m.instrument(arm)
        assert (ins.arm, ins.mtm, ins.orientation, ins.jaw) == (arm, mtm, None, None)
        assert ins.position == ssm and load_model(path) == ssm
    with pytest.raises(ModelError, match="no 'right' instrument"):
        load_model(tmp_path / "v1-left.json", "right")


def test_state_space_load_points_v2_files_to_the_v2_reader(tmp_path):
    """StateSpaceModel.load (v1 only) refuses a v2 file with one line naming the reader to use."""
    path = tmp_path / "m.json"
    _model().save(path)
    with pytest.raises(ModelError, match="load_model"):
        StateSpaceModel.load(path)


def _left_as_right(doc: dict) -> None:
    doc["instruments"]["left"]["arm"] = "right"
    doc["instruments"]["left"]["position"]["outputs"] = [f"psm_right.pos.{a}" for a in "xyz"]


# each fault: what it does to a model document (r: the right instrument, d: the document)
_FAULTS = {
    "F scaled": lambda d, r: r["orientation"].update(F=(1.01 * np.asarray(r["orientation"]["F"])).tolist()),
    "F reflection": lambda d, r: r["orientation"].update(F=np.diag([1.0, 1.0, -1.0]).tolist()),
    "E NaN": lambda d, r: r["orientation"]["E"][1].__setitem__(2, float("nan")),
    "world F": lambda d, r: d["instruments"]["left"]["orientation"].update(F=_rot(0, 0, 5)),
    "knots": lambda d, r: r["jaw"].update(grip_rad=[-1.0, 0.0, -0.5, 0.5]),
    "not monotone": lambda d, r: r["jaw"].update(jaw_rad=[-1.0, -0.4, -1.0, 0.2]),
    "jaw length": lambda d, r: r["jaw"].update(jaw_rad=[-1.0, 0.2]),
    "r zero": lambda d, r: r["jaw"].update(r_rad2=0.0),
    "q negative": lambda d, r: r["orientation"].update(q_rad2_per_tick=-1e-6),
    "key": lambda d, r: _left_as_right(d),
    "rate": lambda d, r: r["position"].update(rate_hz=60.0),
    "position arm": lambda d, r: r["position"].update(outputs=[f"psm_left.pos.{a}" for a in "xyz"]),
    "lags missing": lambda d, r: r["jaw"].update(family="dynamic"),
    "lags sum": lambda d, r: r["jaw"].update(family="dynamic", lag_jaw_rad=[[0.0] * 4, [-1.0, -1.0, -0.4, 0.3]]),
    "lags static": lambda d, r: r["jaw"].update(lag_jaw_rad=[[-1.0, -1.0, -0.4, 0.2]]),
    "range": lambda d, r: r["jaw"].update(jaw_range_rad=[0.5, -0.5]),
    "none": lambda d, r: d.update(instruments={}),
    "schema": lambda d, r: d.update(schema="tikf.model/3"),
}


def _bad(doc: dict, what: str) -> dict:
    """``doc`` with one fault injected (``what`` names it)."""
    _FAULTS[what](doc, doc["instruments"]["right"])
    return doc


@pytest.mark.parametrize("what, needle", [
    ("F scaled", "instruments.right.orientation.F: F is not a rotation"),
    ("F reflection", "instruments.right.orientation.F: F is not a rotation: its determinant"),
    ("E NaN", "instruments.right.orientation.E: E holds NaN"),
    ("world F", "instruments.left.orientation: F must be the identity"),
    ("knots", "instruments.right.jaw.grip_rad: grip_rad (the knots) must be strictly increasing"),
    ("not monotone", "instruments.right.jaw: jaw_rad must be nondecreasing"),
    ("jaw length", "instruments.right.jaw: jaw_rad has 2 values for 4 knots"),
    ("r zero", "instruments.right.jaw.r_rad2"),
    ("q negative", "instruments.right.orientation.q_rad2_per_tick"),
    ("key", "instruments: key 'left' holds the instrument of arm 'right'"),
    ("rate", "instruments.right.position.rate_hz is 60 Hz"),
    ("position arm", "instruments.right: position: outputs"),
    ("lags missing", "instruments.right.jaw: lag_jaw_rad needs 1 to 16 maps for family 'dynamic'"),
    ("lags sum", "instruments.right.jaw: jaw_rad must be the sum of the lag maps"),
    ("lags static", "instruments.right.jaw: lag_jaw_rad and offset_ar belong to family 'dynamic'"),
    ("range", "instruments.right.jaw: jaw_range_rad must be [lo, hi] with lo < hi"),
    ("none", "instruments: at least one instrument"),
    ("schema", "re-run `tikf sysid`"),
])
def test_bad_v2_files_name_the_field(tmp_path, what, needle):
    """A v2 file with one fault is refused with one ModelError line naming the file and the faulty field."""
    path = tmp_path / "bad.json"
    doc = json.loads(_model().to_json())
    path.write_text(json.dumps(_bad(doc, what)))
    with pytest.raises(ModelError) as e:
        Model.load(path)
    msg = str(e.value)
    assert msg.startswith(str(path)) and needle in msg and "\n" not in msg, msg


def test_dynamic_jaw_map_filters_the_grip_and_clips_to_its_range():
    """A dynamic jaw map is the sum of its lag maps (ũ(s) = Σ_l f_l(g(s − l)), the series' first grip before it),
    its h-step prediction carries the offset's velocity by ρ(1 − ρʰ)/(1 − ρ), and every prediction stays within the
    mechanical range."""
    knots, f0, f1 = [-1.0, 0.0, 1.0], [-0.6, 0.0, 0.3], [-0.4, 0.0, 0.2]
    jm = JawMap(family="dynamic", grip_rad=knots, jaw_rad=list(np.add(f0, f1)), lag_jaw_rad=[f0, f1], offset_ar=0.5,
                jaw_range_rad=[-0.9, 0.4], q_rad2_per_tick=0.0, r_rad2=1e-6, horizon_ticks=1)
    g = np.array([-1.0, 0.0, 1.0, 1.0, -1.0])
    u = jm.filtered(g)
    want = np.interp(g, knots, f0) + np.interp(np.concatenate([g[:1], g[:-1]]), knots, f1)
    np.testing.assert_allclose(u, want)
    jaw = np.array([-0.5, -0.2, 0.1, 0.35, -0.3])
    p = jm.predict_series(g, jaw, 2)
    o = jaw - u
    do = np.concatenate([[0.0], np.diff(o)])[:-2]
    np.testing.assert_allclose(p, np.clip(jaw[:-2] + u[2:] - u[:-2] + 0.5 * 0.75 / 0.5 * do, -0.9, 0.4))
    assert np.all((p >= -0.9) & (p <= 0.4)) and jm.predict(5.0, -1.0, 0.3) == 0.4


def test_orientation_predict_recovers_a_fixed_rotation_chain():
    """For an instrument at F·Rm·E the anchored families predict it exactly from any anchor, fixed from its E, all
    vectorised over leading axes; an anchored family without an anchor is refused."""
    rng = np.random.default_rng(0)
    Rm = Rotation.random(50, random_state=rng).as_matrix()
    o = _orientation("frame")
    F, E = np.asarray(o.F), np.asarray(o.E)
    Rp = F @ Rm @ E
    a = rng.integers(0, 50, 50)
    np.testing.assert_allclose(o.predict(Rm, Rm[a], Rp[a]), Rp, atol=1e-12)
    np.testing.assert_allclose(o.model_copy(update={"family": "fixed"}).predict(Rm), Rp, atol=1e-12)
    world = _orientation("world")
    assert np.max(np.abs(world.predict(Rm, Rm[a], Rp[a]) - Rp)) > 0.1  # F = I misses the frame rotation
    assert o.predict(Rm[:5, None], Rm[None, :3], Rp[None, :3]).shape == (5, 3, 3, 3)
    with pytest.raises(ValueError, match="anchor"):
        o.predict(Rm)


def test_jaw_map_saturates_or_extrapolates_and_variance_grows():
    """The monotone map is flat beyond its knots, the affine one extrapolates its end slopes; the prediction adds the
    map's increment to the anchor's jaw; variance(h) = r + q·|h|."""
    mono, aff = _jaw("monotone"), _jaw("affine").model_copy(update={"jaw_rad": [-1.2, -0.9, -0.4, 0.2]})
    g = np.array([-2.0, -1.0, -0.25, 0.5, 1.0])
    np.testing.assert_allclose(mono.f(g), [-1.0, -1.0, -0.7, 0.2, 0.2])
    np.testing.assert_allclose(aff.f(g), [-1.8, -1.2, -0.65, 0.2, 0.8])
    np.testing.assert_allclose(mono.predict(g, -0.5, 0.1), 0.1 + mono.f(g) + 1.0)
    assert mono.variance(0) == 4e-6 and mono.variance(-3) == mono.variance(3) == pytest.approx(4e-6 + 3e-5)
    np.testing.assert_allclose(_orientation().variance(np.arange(3)), 1e-6 + 2e-6 * np.arange(3))


def test_default_model_keeps_the_right_position_model():
    """The built-in model (now tikf.model/2, both instruments with orientation and jaw maps) returns through
    default_model() the same right position model as the v1 file it replaced (at b2a7666, main when tikf.model/2 was
    made), to the last bits of the other machine's floating point that made the old file (≤ 1e-12 relative)."""
    from support import ROOT

    from tikf.model import default_full, default_model

    old = subprocess.run(["git", "-C", str(ROOT), "show", "b2a7666:shared/tikf/resources/default_model.json"],
                         capture_output=True, text=True)
    if old.returncode != 0:
        pytest.skip(f"the git history with b2a7666 is not available: {old.stderr.strip()}")
    old = StateSpaceModel.model_validate(json.loads(old.stdout))
    full, new = default_full(), default_model()
    assert full.sides == ("right", "left") and not full.position_only and new == full.position("right")
    assert all(full.instrument(s).orientation.family == "frame" for s in full.sides)
    assert (new.family, new.inputs, new.outputs, new.training_trials) == (old.family, old.inputs, old.outputs,
                                                                           old.training_trials)
    for a, b in zip(new.matrices(), old.matrices(), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * np.abs(b).max())
