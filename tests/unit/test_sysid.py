"""Tests of tikf.sysid: identification families, export to the filter model, pairing, comparison."""

from __future__ import annotations

import dataclasses
import gzip
import json

import numpy as np
import pytest
from scipy.signal import lfilter
from scipy.spatial.transform import Rotation
from support import JIGSAWS  # noqa: E402

from tikf import sysid
from tikf.data.columns import column_slice
from tikf.data.trial import Trial
from tikf.errors import ConfigError, DataError, ModelError
from tikf.metrics import fit_percent
from tikf.model import StateSpaceModel
from tikf.plots import plot_comparison

SUTURING = JIGSAWS / "Suturing" / "kinematics" / "AllGestures"


# ----------------------------------------------------------------------------------------------------
# small generated data
# ----------------------------------------------------------------------------------------------------
def _walk(rng, N, step=5e-4, start=0.1):
    """Smooth random master motion (m): low-pass filtered white increments, integrated."""
    inc = lfilter([0.2], [1.0, -0.8], rng.normal(0.0, step, (N, 3)), axis=0)
    return start + np.cumsum(inc, axis=0)


def _incr(x):
    return np.vstack([np.zeros((1, x.shape[1])), np.diff(x, axis=0)])


def _trial(name, user, mtm_left, mtm_right, psm_left, psm_right):
    kin = np.zeros((len(mtm_left), 76))
    kin[:, 0:3], kin[:, 19:22], kin[:, 38:41], kin[:, 57:60] = mtm_left, mtm_right, psm_left, psm_right
    return Trial(name=name, task="Synthetic", user=user, kin=kin, source=f"test:{name}")


def _with(kin, name, value):
    """A copy of ``kin`` with the columns ``name`` set to ``value``."""
    kin = kin.copy()
    kin[:, column_slice(name)] = value
    return kin


def _rot(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _lagged_trials(n=6, N=1200, seed=1, noise=0.0, users="ABC"):
    """Same-side pairing like the synthetic generator: Δpsm_right = a Δpsm_right[k-1] + 0.4(1-a) R Δmtm_right."""
    rng = np.random.default_rng(seed)
    a = np.exp(-(1 / 30) / 0.025)  # 25 ms first-order lag at 30 Hz
    G = 0.4 * (1 - a) * _rot(20.0)
    out = []
    for k in range(n):
        mr, ml = _walk(rng, N), _walk(rng, N)
        d = lfilter([1.0], [1.0, -a], _incr(mr) @ G.T, axis=0)
        pr = np.array([0.05, 0.02, -0.03]) + np.cumsum(d, axis=0) + rng.normal(0.0, noise, (N, 3))
        out.append(_trial(f"Syn_{users[k % len(users)]}{k:03d}", users[k % len(users)], ml, mr, _walk(rng, N), pr))
    return out, a, G


# ----------------------------------------------------------------------------------------------------
# families recover known systems
# ----------------------------------------------------------------------------------------------------
def test_arx_level_recovers_known_coefficients():
    """Level-form ARX least squares recovers the full A_1, A_2, B_0, B_1 matrices of a simulated MIMO ARX."""
    rng = np.random.default_rng(0)
    A1 = 0.5 * np.eye(3) + 0.1 * rng.normal(size=(3, 3))
    A2 = -0.2 * np.eye(3) + 0.05 * rng.normal(size=(3, 3))
    B0, B1 = rng.normal(size=(3, 3)), 0.5 * rng.normal(size=(3, 3))
    comp = np.block([[A1, A2], [np.eye(3), np.zeros((3, 3))]])
    assert np.max(np.abs(np.linalg.eigvals(comp))) < 0.95
    trials = []
    for k in range(3):
        N = 2000
        u = rng.normal(size=(N, 3))
        y = np.zeros((N, 3))
        for t in range(2, N):
            y[t] = A1 @ y[t - 1] + A2 @ y[t - 2] + B0 @ u[t] + B1 @ u[t - 1] + 1e-3 * rng.normal(size=3)
        trials.append(_trial(f"Arx_A{k:03d}", "A", u, np.zeros((N, 3)), np.zeros((N, 3)), y))
    m = sysid.identify(trials, "arx", inputs=["mtm_left.pos"], form="level")
    for est, true in ((m.A[0], A1), (m.A[1], A2), (m.B[0], B0), (m.B[1], B1)):
        np.testing.assert_allclose(est, true, atol=2e-3)


def test_arx_increment_recovers_integrating_system():
    """Increment-form ARX recovers A_1 = (1+a)I, A_2 = −aI and B of y[k] = (1+a)y[k-1] − a y[k-2] + G Δm[k]."""
    trials, a, G = _lagged_trials(n=4)
    m = sysid.identify(trials, "arx", inputs=["mtm_right.pos.delta"], output="psm_right.pos")
    np.testing.assert_allclose(m.A[0], (1 + a) * np.eye(3), atol=1e-8)
    np.testing.assert_allclose(m.A[1], -a * np.eye(3), atol=1e-8)
    np.testing.assert_allclose(m.B[0], G, atol=1e-8)
    np.testing.assert_allclose(m.B[1], 0.0, atol=1e-8)


def test_ss_recovers_known_fourth_order_system():
    """N4SID on increments recovers a random 4-state MIMO system: order 4 and > 99 % free-run fit on a new trial."""
    rng = np.random.default_rng(3)
    poles = [0.9, 0.6, -0.3, 0.75]
    V = rng.normal(size=(4, 4))
    Az = V @ np.diag(poles) @ np.linalg.inv(V)
    Bz, Cz, Dz = rng.normal(size=(4, 3)), 0.3 * rng.normal(size=(3, 4)), 0.4 * rng.normal(size=(3, 3))
    trials = []
    for k in range(4):
        N = 1500
        ml = _walk(rng, N)
        u = _incr(ml)
        z, d = np.zeros(4), np.zeros((N, 3))
        for t in range(N):
            d[t] = Cz @ z + Dz @ u[t]
            z = Az @ z + Bz @ u[t]
        trials.append(_trial(f"Ss_{'ABCD'[k]}001", "ABCD"[k], ml, _walk(rng, N), _walk(rng, N),
                             0.05 + np.cumsum(d, axis=0)))
    m = sysid.identify(trials[:3], "ss", inputs=["mtm_left.pos.delta"])
    assert m.n == 4
    ev = sysid.evaluate(m, trials[3:])
    assert ev["free_run_pct"] > 99.0 and ev["one_step_pct"] > 99.9
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(m.Az).real), np.sort(poles), atol=1e-4)


@pytest.mark.parametrize("family", ["ss", "tf", "arx", "narx"])
def test_family_reproduces_lagged_generator_output(family):
    """Each family fitted on noise-free lagged, rotated, scaled data reproduces a held-out trial (> 99 % fit)."""
    trials, _, _ = _lagged_trials(n=5)
    m = sysid.identify(trials[:4], family, inputs=["mtm_right.pos.delta"])
    ev = sysid.evaluate(m, trials[4:])
    assert ev["free_run_pct"] > 99.0 and ev["one_step_pct"] > 99.0


def test_tf_recovers_lag_and_gain():
    """The output-error transfer function recovers the common denominator pole a and the gain matrix."""
    trials, a, G = _lagged_trials(n=4)
    m = sysid.identify(trials, "tf", inputs=["mtm_right.pos.delta"])
    np.testing.assert_allclose(m.F[:, 0], -a, atol=1e-6)
    np.testing.assert_allclose(m.Bc[:, :, 0], G, atol=1e-6)
    np.testing.assert_allclose(m.Bc[:, :, 1], 0.0, atol=1e-6)


def test_tf_output_error_improves_on_noisy_equation_error():
    """With output noise the ARX initialisation is biased and the output-error refinement lowers the error."""
    trials, a, _ = _lagged_trials(n=4, noise=2e-5)
    init = sysid.identify(trials, "tf", inputs=["mtm_right.pos.delta"], oe=False)
    ref = sysid.identify(trials, "tf", inputs=["mtm_right.pos.delta"])
    assert ref.oe_improvement > 0.0
    assert np.max(np.abs(ref.F[:, 0] + a)) < np.max(np.abs(init.F[:, 0] + a))


# ----------------------------------------------------------------------------------------------------
# export
# ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("family,orders", [("arx", {}), ("arx", {"na": 3, "nb": 3, "form": "level"}),
                                           ("tf", {}), ("tf", {"nf": 2, "nb": 3}), ("ss", {}),
                                           ("ss", {"order": 5, "horizon": 6})])
def test_exported_model_reproduces_family_predictions(family, orders, tmp_path):
    """The exported StateSpaceModel's one-step prediction (and free run from x0 = C⁺y0) equals the family's."""
    trials, _, _ = _lagged_trials(n=4, noise=5e-6)
    m = sysid.identify(trials[:3], family, inputs=["mtm_right.pos.delta"], **orders)
    ssm = m.to_state_space(trials[:3])
    path = tmp_path / "model.json"
    ssm.save(path)
    loaded = StateSpaceModel.load(path)
    for tr in trials:
        one = m.predict_one_step(tr)
        assert fit_percent(m.outputs_of(tr), one) > 99.0
        np.testing.assert_allclose(sysid.state_space_one_step(loaded, tr), one, rtol=0, atol=1e-12)
        np.testing.assert_allclose(sysid.state_space_simulate(loaded, tr), m.simulate(tr), rtol=0, atol=1e-9)
    A, B, C, Q, R = loaded.matrices()
    assert np.allclose(C[:, :3], np.eye(3)) and np.allclose(C[:, 3:], 0.0)
    y0 = m.outputs_of(trials[0])[0]
    np.testing.assert_allclose(loaded.initial_state(y0)[:3], y0)
    np.testing.assert_allclose(loaded.initial_state(y0)[3:], 0.0, atol=1e-15)
    assert np.min(np.linalg.eigvalsh(Q)) >= 0.0 and np.all(np.diag(R) >= sysid.R_FLOOR)
    assert loaded.outputs == ["psm_right.pos.x", "psm_right.pos.y", "psm_right.pos.z"]


def test_state_covariances_reflect_noise():
    """R recovers the simulated PSM measurement noise variance and Q is the state-residual covariance."""
    sigma = 2e-5
    trials, _, _ = _lagged_trials(n=4, N=3000, noise=sigma)
    m = sysid.identify(trials, "arx", inputs=["mtm_right.pos.delta"])
    ssm = m.to_state_space(trials)
    R = np.diag(np.asarray(ssm.R))
    assert np.all(np.abs(R / sigma**2 - 1.0) < 0.25)
    e = np.vstack([m.outputs_of(t)[2:] - m.predict_one_step(t)[2:] for t in trials])
    Q = np.asarray(ssm.Q)
    np.testing.assert_allclose(np.diag(Q)[:3], np.mean(e**2, axis=0), rtol=0.05)


def test_noise_floor_on_noise_free_data():
    """Noise-free data give R at the (1 µm)² floor of JIGSAWS' six decimals."""
    trials, _, _ = _lagged_trials(n=2)
    ssm = sysid.identify(trials, "ss", inputs=["mtm_right.pos.delta"]).to_state_space(trials)
    np.testing.assert_allclose(np.diag(np.asarray(ssm.R)), sysid.R_FLOOR)


def test_narx_is_not_exportable():
    """The nonlinear ARX is for comparison only: exporting it raises ModelError."""
    trials, _, _ = _lagged_trials(n=2)
    m = sysid.identify(trials, "narx", inputs=["mtm_right.pos.delta"])
    with pytest.raises(ModelError):
        m.to_state_space(trials)


# ----------------------------------------------------------------------------------------------------
# pairing, comparison, reporting
# ----------------------------------------------------------------------------------------------------
def test_detect_pairing_finds_cross_pairing():
    """In data where MTM left drives PSM right (and MTM right drives PSM left) the cross pairs are detected."""
    rng = np.random.default_rng(7)
    trials = []
    for k in range(3):
        N = 800
        ml, mr = _walk(rng, N), _walk(rng, N)
        pr = 0.02 + 0.5 * (ml - ml[0]) + rng.normal(0, 2e-6, (N, 3))
        pl = -0.01 + 0.5 * (mr - mr[0]) @ _rot(10).T
        trials.append(_trial(f"X_{k}", "A", ml, mr, pl, pr))
    arm, scores = sysid.detect_pairing(trials, "psm_right")
    assert arm == "mtm_left" and scores["mtm_left"] > 0.99 and scores["mtm_right"] < 0.1
    assert sysid.detect_pairing(trials, "psm_left")[0] == "mtm_right"


def test_compare_report_table_and_plot(tmp_path):
    """compare runs leave-one-user-out and a user split for all families; the table and PNG are produced."""
    trials, _, _ = _lagged_trials(n=6, N=600, noise=5e-6)
    rep = sysid.compare(trials, test_users="C")
    assert rep["inputs"] == ["mtm_right.pos.delta"] and rep["pairing"]["mtm"] == "mtm_right"
    assert rep["louo"]["scheme"] == "leave-one-user-out" and len(rep["louo"]["folds"]) == 3
    for fam in sysid.FAMILIES:
        s = rep["louo"]["summary"][fam]
        assert s["one_step_pct"] > 99.0 and s["free_run_pct"] > 95.0
        assert rep["split"]["families"][fam]["one_step_pct"] > 99.0
    assert rep["split"]["test_users"] == ["C"]
    json.dumps(rep)
    table = sysid.report_table(rep)
    assert all(f in table for f in sysid.FAMILIES) and "leave-one-user-out" in table
    png = tmp_path / "cmp.png"
    plot_comparison(rep, png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_run_sysid_exports_best_exportable_model():
    """run_sysid detects the pairing and exports the exportable family with the best LOUO one-step fit."""
    trials, _, _ = _lagged_trials(n=4, N=600, noise=5e-6, users="AB")
    rep, model = sysid.run_sysid(trials, arm="right", families=("narx", "arx", "ss"), export_family=None)
    pos, ssm = rep["instruments"]["right"]["position"], model.position("right")
    best = max(("arx", "ss"), key=lambda f: pos["louo"]["summary"][f]["one_step_pct"])
    assert model.sides == ("right",) and ssm.family == best and ssm.inputs == ["mtm_right.pos.delta"]
    assert ssm.fit["scheme"] == "leave-one-user-out" and ssm.fit["one_step_pct"] > 99.0
    assert pos["export"]["family"] == ssm.family and ssm.extra["pairing"]["mtm"] == "mtm_right"
    assert "exported: " in sysid.report_table(rep)
    _, forced = sysid.run_sysid(trials, families=("arx",), export_family="tf")
    assert forced.position().family == "tf"
    with pytest.raises(ConfigError):
        sysid.run_sysid(trials, arm="middle")


def _both_trials(n=4, N=600, seed=5):
    """Cross-paired like JIGSAWS: PSM left follows MTM right (scaled, rotated), PSM right follows MTM left."""
    rng = np.random.default_rng(seed)
    trials = []
    for k in range(n):
        ml, mr = _walk(rng, N), _walk(rng, N)
        trials.append(_trial(f"Both_{'AB'[k % 2]}{k:03d}", "AB"[k % 2], ml, mr,
                             0.4 * (mr - mr[0]) @ _rot(15).T, 0.02 + 0.5 * (ml - ml[0])))
    return trials


def test_run_sysid_both_is_one_model_per_instrument():
    """arm='both' identifies each instrument from its own cross-paired master, the right one exactly as arm='right';
    without rotation or grip columns each instrument is position-only, each trial named once in the warnings."""
    trials = _both_trials()
    rep, model = sysid.run_sysid(trials, arm="both", families=("arx",))
    assert model.schema_ == "tikf.model/2" and model.sides == ("right", "left") and model.position_only
    assert {s: model.instrument(s).mtm for s in model.sides} == {"right": "mtm_left", "left": "mtm_right"}
    assert model.position("left").inputs == ["mtm_right.pos.delta"]
    assert rep["instruments"]["left"]["position"]["louo"]["summary"]["arx"]["free_run_pct"] > 99.0
    _, right = sysid.run_sysid(trials, arm="right", families=("arx",))
    assert model.position("right") == right.position("right")
    rot = [w for w in rep["warnings"] if "orientation identification" in w]
    assert len(rot) == 2 * len(trials) and all(any(t.name in w for w in rot) for t in trials)
    assert "psm_left" in sysid.report_table(rep) and "orientation of psm_left: none exported" in sysid.report_table(rep)


def test_run_sysid_both_leaves_out_an_instrument_no_master_drives():
    """With arm='both', an instrument that never moves or that no master explains is left out, saying so."""
    trials, _, _ = _lagged_trials(n=4, N=400, users="AB")  # psm_left: a random walk of its own
    rep, model = sysid.run_sysid(trials, families=("arx",), pose="off")
    assert model.sides == ("right",) and any(w.startswith("psm_left: no master explains") for w in rep["warnings"])
    still = [dataclasses.replace(t, kin=_with(t.kin, "psm_left.pos", 0.0)) for t in trials]
    rep, model = sysid.run_sysid(still, families=("arx",), pose="off")
    assert model.sides == ("right",) and any("never moves" in w for w in rep["warnings"])


def test_loo_models_never_see_the_held_out_user():
    """loo_models returns one exported model per user, each trained only on the other users' trials."""
    trials, _, _ = _lagged_trials(n=6, N=400, noise=5e-6)
    models = sysid.loo_models(trials, arm="right", family="ss", orders={"ss": {"horizon": 5}})
    assert sorted(models) == ["A", "B", "C"]
    for user, ssm in models.items():
        held = {t.name for t in trials if t.user == user}
        assert ssm.family == "ss" and not held & set(ssm.training_trials)
        assert ssm.extra["orders"]["horizon"] == 5 and ssm.inputs == ["mtm_right.pos.delta"]
    with pytest.raises(ConfigError):
        sysid.loo_models([t for t in trials if t.user == "A"])
    with pytest.raises(ConfigError, match="loo_full_models"):
        sysid.loo_models(trials, arm="both")


def test_single_user_falls_back_to_leave_one_trial_out():
    """With one user, compare validates leave-one-trial-out instead of leave-one-user-out."""
    trials, _, _ = _lagged_trials(n=3, N=400, users="A")
    rep = sysid.compare(trials, families=("arx",))
    assert rep["louo"]["scheme"] == "leave-one-trial-out" and len(rep["louo"]["folds"]) == 3


def test_bad_arguments_raise_config_errors():
    """Unknown families, non-master inputs and non-instrument outputs are reported as ConfigError."""
    trials, _, _ = _lagged_trials(n=2, N=200)
    with pytest.raises(ConfigError):
        sysid.identify(trials, "lstm", inputs=["mtm_right.pos.delta"])
    with pytest.raises(ConfigError):
        sysid.identify(trials, "arx", inputs=["psm_left.pos"])
    with pytest.raises(ConfigError):
        sysid.identify(trials, "arx", inputs=["mtm_right.pos.delta"], output="mtm_left.pos")


# ----------------------------------------------------------------------------------------------------
# real JIGSAWS data
# ----------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def suturing():
    files = sorted(SUTURING.glob("*.txt.gz")) if SUTURING.is_dir() else []
    if not files:
        pytest.skip(f"JIGSAWS Suturing kinematics not found under {SUTURING}")
    trials = []
    for f in files:
        name = f.name.split(".")[0]  # Suturing_B001
        with gzip.open(f) as fh:
            kin = np.loadtxt(fh)
        trials.append(Trial(name=name, task="Suturing", user=name.split("_")[1][0], kin=kin, source=str(f)))
    return trials


def test_real_pairing_is_crossed(suturing):
    """On JIGSAWS Suturing the PSM right is driven by the MTM left (R² > 0.99, same side < 0.1)."""
    arm, scores = sysid.detect_pairing(suturing, "psm_right")
    assert arm == "mtm_left" and scores["mtm_left"] > 0.99 and scores["mtm_right"] < 0.1


def test_real_arx_louo_fit(suturing):
    """On JIGSAWS Suturing the ARX model's leave-one-user-out one-step fit exceeds 99 % (free run > 95 %)."""
    rep = sysid.compare(suturing, families=("arx",), output="psm_right.pos")
    s = rep["louo"]["summary"]["arx"]
    assert rep["inputs"] == ["mtm_left.pos.delta"] and len(rep["louo"]["folds"]) == len(rep["users"]) >= 2
    assert s["one_step_pct"] > 99.0 and s["one_step_min"] > 99.0 and s["free_run_pct"] > 95.0


def test_real_export_matches_family(suturing):
    """On real data the exported ss model's one-step prediction equals the family's own."""
    train = [t for t in suturing if t.user != suturing[0].user]
    m = sysid.identify(train, "ss", inputs=["mtm_left.pos.delta"])
    ssm = m.to_state_space(train)
    tr = suturing[0]
    np.testing.assert_allclose(sysid.state_space_one_step(ssm, tr), m.predict_one_step(tr), rtol=0, atol=1e-12)
    assert fit_percent(m.outputs_of(tr), m.predict_one_step(tr)) > 99.0


def test_on_the_synthetic_generator():
    """On the embedded generator (same-side pairing, lag, 20 µm noise) the pairing, R and one-step fit hold."""
    from tikf.data import synthetic
    trials = synthetic.generate_dataset(seed=0, users="BCD", trials_per_user=1, duration_s=40.0)
    noise = trials[0].meta["params"]["sensor_noise_m"]
    rep, model = sysid.run_sysid(trials, arm="right", families=("arx", "ss"), pose="off")
    ssm = model.position("right")
    assert rep["instruments"]["right"]["position"]["pairing"]["mtm"] == "mtm_right"
    assert ssm.inputs == ["mtm_right.pos.delta"] and model.position_only
    np.testing.assert_allclose(np.sqrt(np.diag(np.asarray(ssm.R))), noise, rtol=0.15)
    assert rep["instruments"]["right"]["position"]["louo"]["summary"]["arx"]["one_step_pct"] > 99.0


# ----------------------------------------------------------------------------------------------------
# orientation and jaw
# ----------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def synthetic_pose():
    """Six short synthetic trials of three users (frame rotation 30° about z, tool offsets 3–20° about
    the default), and the identification of psm_right's orientation and jaw from them."""
    from tikf.data import synthetic
    trials = synthetic.generate_dataset(seed=1, users="BCD", trials_per_user=2, duration_s=30.0)
    return trials, sysid.identify_pose(trials, "psm_right", "mtm_right")


def test_orientation_recovers_the_frame_and_picks_an_anchored_family(synthetic_pose):
    """On synthetic data with a known frame F and per-trial tool offsets the frame family recovers F within 1°, is
    exported, and beats hold and the fixed offset (which varies between trials) by a wide margin."""
    from tikf.data.synthetic import SynthParams
    from tikf.pose import geodesic_deg
    trials, (rep, omap, _, warnings) = synthetic_pose
    F_true = Rotation.from_euler("xyz", SynthParams().frame_rotation_xyz_deg, degrees=True).as_matrix()
    assert warnings == [] and omap.family == "frame" and geodesic_deg(np.asarray(omap.F), F_true) < 1.0
    s = rep["orientation"]["summary"]
    i = sysid.pose.CURVE_HORIZONS.index(5)
    assert s["frame"][i] < 0.1 * min(s["hold"][i], s["fixed"][i]) and s["frame"][i] < 0.5 * s["world"][i]
    assert rep["orientation"]["scheme"] == "leave-one-user-out" and len(rep["orientation"]["folds"]) == 3
    assert omap.residual_deg["h_ticks"] == [1, 5, 10] and omap.residual_deg["frame"][1] == s["frame"][i]
    assert omap.q_rad2_per_tick > 0 and omap.r_rad2 >= sysid.pose.ROT_R_FLOOR


def test_jaw_map_recovers_the_saturating_shape(synthetic_pose):
    """On synthetic data (a lagged saturating jaw) the exported jaw map is the dynamic one, whose static map follows the
    generator's saturating map (up to a constant) within 2° over the grip's range and is flat where the jaw is closed;
    at h = 5 it beats the static monotone map, which beats the affine map and hold."""
    from tikf.data.synthetic import SynthParams, jaw_of_grip
    trials, (rep, _, jmap, _) = synthetic_pose
    p = SynthParams()
    assert jmap.family == "dynamic" and len(jmap.lag_jaw_rad) == sysid.pose.JAW_LAGS
    g = np.linspace(p.grip_closed_rad, p.grip_open_rad, 61)
    err = np.degrees((jmap.f(g) - jmap.f(0.0)) - (jaw_of_grip(g, p) - jaw_of_grip(0.0, p)))
    assert np.max(np.abs(err)) < 2.0, np.round(err, 2)
    closed = g < p.jaw_knee_rad - 0.15
    assert np.degrees(np.ptp(jmap.f(g[closed]))) < 1.0
    s, i = rep["jaw"]["summary"], sysid.pose.CURVE_HORIZONS.index(5)
    assert s["dynamic"][i] < s["monotone"][i] < 0.8 * s["affine"][i] and s["monotone"][i] < 0.2 * s["hold"][i]


def test_variance_line_fits_the_training_residuals(synthetic_pose):
    """The exported q, r are the least-squares line r + q·h with r, q ≥ 0 (the two-parameter bounded solution written
    out: the unconstrained one, else the best line with r = 0) through the training mean squared errors at h = 1 … 12,
    which grow with h; r floored."""
    _, (rep, omap, jmap, _) = synthetic_pose
    for comp, m, floor in (("orientation", omap, sysid.pose.ROT_R_FLOOR), ("jaw", jmap, sysid.pose.JAW_R_FLOOR)):
        v = rep[comp]["export"]["variance_fit"]
        h, msq = np.asarray(v["h_ticks"], float), np.asarray(v["msq_rad2"])
        assert h.tolist() == list(range(1, 13)) and np.all(np.diff(msq[:10]) > 0)
        r, q = np.linalg.lstsq(np.column_stack([np.ones_like(h), h]), msq, rcond=None)[0]
        if r < 0:
            r, q = 0.0, float(h @ msq / (h @ h))
        assert q > 0 and m.q_rad2_per_tick == pytest.approx(q, rel=1e-6)
        assert m.r_rad2 == pytest.approx(max(r, floor), rel=1e-6)


def test_unusable_rotation_columns_leave_an_instrument_position_only():
    """A trial without rotation columns is named in one warning and left out of the orientation identification; an
    instrument with none usable is exported without orientation, and pose='require' refuses it naming the trial."""
    from tikf.data import synthetic
    trials = synthetic.generate_dataset(seed=2, users="BC", trials_per_user=2, duration_s=10.0)
    bad = [dataclasses.replace(trials[0], kin=_with(trials[0].kin, "psm_right.rot", 0.0)), *trials[1:]]
    rep, omap, jmap, warnings = sysid.identify_pose(bad, "psm_right", "mtm_right")
    assert len(warnings) == 1 and warnings[0].startswith(trials[0].name) and "not a rotation" in warnings[0]
    assert omap is not None and trials[0].name not in rep["orientation"]["trials"] and jmap is not None
    none = [dataclasses.replace(t, kin=_with(t.kin, "psm_right.rot", np.nan)) for t in trials]
    rep, model = sysid.run_sysid(none, arm="right", families=("arx",))
    ins = model.instrument("right")
    assert ins.orientation is None and ins.jaw is not None and not model.position_only
    assert rep["warnings"][-1] == "psm_right: no trial with usable psm_right.rot and mtm_right.rot columns: " \
        "exported without an orientation map"
    with pytest.raises(DataError, match=trials[0].name):
        sysid.run_sysid(none, arm="right", families=("arx",), pose="require")


def test_loo_full_models_never_see_the_held_out_user():
    """loo_full_models gives per user a v2 model of both instruments fitted without that user: positions equal
    loo_models', maps fitted on the same trials."""
    from tikf.data import synthetic
    trials = synthetic.generate_dataset(seed=3, users="BCD", trials_per_user=1, duration_s=15.0)
    full = sysid.loo_full_models(trials, family="arx")
    pos = sysid.loo_models(trials, arm="right", family="arx")
    assert sorted(full) == ["B", "C", "D"]
    for user, m in full.items():
        held = {t.name for t in trials if t.user == user}
        assert m.sides == ("right", "left") and not held & set(m.training_trials)
        assert m.position("right") == pos[user] and m.extra["held_out_user"] == user
        assert {m.instrument(s).orientation.family for s in m.sides} == {"frame"}
        assert {m.instrument(s).jaw.family for s in m.sides} == {"dynamic"}
    with pytest.raises(ConfigError, match="arms"):
        sysid.loo_full_models(trials, arms=("middle",))


@pytest.fixture(scope="module")
def real_suturing():
    from support import jigsaws_task

    from tikf.data.jigsaws import load_dataset
    return load_dataset(jigsaws_task("Suturing").parent, task="Suturing").trials


def test_real_orientation_and_jaw(real_suturing):
    """On JIGSAWS Suturing (crossed pairing) the anchored orientation families beat hold and the fixed offset at h = 5
    by a factor of 10 or more; the monotone jaw map beats the affine one and the dynamic one (lag maps, the offset's
    velocity) beats both and is exported, for both instruments."""
    i = sysid.pose.CURVE_HORIZONS.index(5)
    for psm, other in (("psm_right", "mtm_right"), ("psm_left", "mtm_left")):
        mtm, _ = sysid.detect_pairing(real_suturing, psm)
        assert mtm != other
        rep, omap, jmap, warnings = sysid.identify_pose(real_suturing, psm, mtm)
        o, j = rep["orientation"]["summary"], rep["jaw"]["summary"]
        assert warnings == [] and omap.family in ("frame", "world") and jmap.family == "dynamic"
        for fam in ("frame", "world"):
            assert o[fam][i] < 0.1 * min(o["hold"][i], o["fixed"][i]), (psm, fam, o)
        assert j["dynamic"][i] < 0.95 * j["monotone"][i] < 0.85 * j["affine"][i] < j["hold"][i], (psm, j)
