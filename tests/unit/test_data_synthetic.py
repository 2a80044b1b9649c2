"""The synthetic generator: determinism, physical consistency, clutch behaviour, round trip to disk."""

from __future__ import annotations

import dataclasses
import hashlib
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tikf.data.columns import ARMS
from tikf.data.jigsaws import load_dataset
from tikf.data.synthetic import (
    SynthParams,
    clutch_mask,
    generate_dataset,
    generate_trial,
    jaw_of_grip,
    write_dataset,
)
from tikf.pose import geodesic_deg, rotations

EXACT = SynthParams(lag_time_constant_s=0.0, sensor_noise_m=0.0)
PAIRS = (("mtm_left", "psm_left"), ("mtm_right", "psm_right"))


def _frame(p: SynthParams = SynthParams()) -> np.ndarray:  # noqa: B008
    return Rotation.from_euler("xyz", p.frame_rotation_xyz_deg, degrees=True).as_matrix()


def test_same_seed_same_trial():
    """The same seed gives an identical trial, recording its seed, params and source."""
    a, b = generate_trial(7), generate_trial(7)
    np.testing.assert_array_equal(a.kin, b.kin)
    assert a.meta == b.meta and a.meta["seed"] == 7 and a.source == "synthetic:seed=7"
    assert a.meta["params"] == dataclasses.asdict(SynthParams())
    assert a.name == "Synthetic_S001" and a.kin.shape == (1800, 76) and a.rate_hz == 30.0


def test_different_seeds_differ():
    """Different seeds give different trials."""
    assert not np.allclose(generate_trial(1).kin, generate_trial(2).kin)


def test_generation_is_fast():
    """One 60 s trial at 30 Hz generates in well under 0.2 s."""
    generate_trial(0)
    best = min(_timed(generate_trial, s) for s in range(3))
    assert best < 0.2, f"generation took {best * 1e3:.0f} ms"


def _timed(fn, *args) -> float:
    t0 = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t0


def test_rotations_orthonormal():
    """Every arm's rotation matrices are orthonormal with determinant +1."""
    trial = generate_trial(3)
    for arm in ARMS:
        r = trial.get(f"{arm}.rot").reshape(-1, 3, 3)
        np.testing.assert_allclose(r @ r.transpose(0, 2, 1), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)


@pytest.mark.parametrize("params", [EXACT, SynthParams(sensor_noise_m=0.0)])
def test_velocity_is_derivative_of_position(params):
    """Linear velocities match the numerical derivative of positions on every arm (lagged or not)."""
    trial = generate_trial(4, params=params, rate_hz=200.0, duration_s=20.0)
    for arm in ARMS:
        v, p = trial.get(f"{arm}.linvel"), trial.get(f"{arm}.pos")
        err = np.gradient(p, trial.dt_s, axis=0) - v
        assert np.sqrt((err**2).mean()) < 0.02 * np.sqrt((v**2).mean()), arm


def test_rotational_velocity_matches_rotations():
    """Rotational velocities (spatial frame) match the finite-difference rotation increments."""
    trial = generate_trial(5, rate_hz=200.0, duration_s=20.0)
    for arm in ARMS:
        r = trial.get(f"{arm}.rot").reshape(-1, 3, 3)
        w = trial.get(f"{arm}.rotvel")
        fd = Rotation.from_matrix(r[1:] @ r[:-1].transpose(0, 2, 1)).as_rotvec() / trial.dt_s
        err = fd - (w[1:] + w[:-1]) / 2
        assert np.sqrt((err**2).mean()) < 0.02 * np.sqrt((w**2).mean()), arm


def test_psm_follows_scaled_rotated_increments_exactly():
    """Without lag and noise, PSM increments equal motion_scale * F * MTM increments outside clutch."""
    trial = generate_trial(6, params=EXACT)
    for mtm, psm in PAIRS:
        c = clutch_mask(trial, mtm)
        follow = ~(c[1:] | c[:-1])
        dm, ds = np.diff(trial.get(f"{mtm}.pos"), axis=0), np.diff(trial.get(f"{psm}.pos"), axis=0)
        np.testing.assert_allclose(ds[follow], 0.4 * dm[follow] @ _frame().T, atol=1e-12)


def test_psm_follows_increments_with_lag_and_noise():
    """With default lag and noise, a regression of PSM on MTM increments recovers motion_scale * F."""
    trial = generate_trial(6)
    for mtm, psm in PAIRS:
        c = clutch_mask(trial, mtm)
        ok = ~(c[1:] | c[:-1])
        dm, ds = np.diff(trial.get(f"{mtm}.pos"), axis=0), np.diff(trial.get(f"{psm}.pos"), axis=0)
        m = np.linalg.lstsq(dm[ok], ds[ok], rcond=None)[0].T
        assert np.abs(m - 0.4 * _frame()).max() < 0.03


def test_lag_is_exact_first_order_discretisation():
    """The lagged PSM equals y[k] = a y[k-1] + (1-a) x[k] of the unlagged one, a = exp(-dt/tau)."""
    x = generate_trial(8, params=EXACT).get("psm_right.pos")
    y = generate_trial(8, params=dataclasses.replace(EXACT, lag_time_constant_s=0.025)).get("psm_right.pos")
    a = np.exp(-1 / 30 / 0.025)
    np.testing.assert_allclose(y[1:], a * y[:-1] + (1 - a) * x[1:], atol=1e-15)
    assert not np.allclose(x, y)


def test_sensor_noise_level():
    """Recorded PSM positions carry Gaussian noise of the configured standard deviation."""
    clean = generate_trial(9, params=SynthParams(sensor_noise_m=0.0)).get("psm_left.pos")
    noisy = generate_trial(9).get("psm_left.pos")
    assert 18e-6 < (noisy - clean).std() < 22e-6


def test_clutch_periods_hold_the_psm():
    """Clutch periods exist; during them the MTM moves while its PSM holds still."""
    trial = generate_trial(10, params=dataclasses.replace(EXACT, clutch_prob=0.15))
    for mtm, psm in PAIRS:
        c = clutch_mask(trial, mtm)
        assert trial.meta["clutch_intervals_s"][mtm] and c.sum() > 30
        inside = c[1:] & c[:-1]
        dm, ds = np.diff(trial.get(f"{mtm}.pos"), axis=0), np.diff(trial.get(f"{psm}.pos"), axis=0)
        assert np.abs(ds[inside]).max() < 1e-12
        assert np.abs(trial.get(f"{psm}.linvel")[c]).max() < 1e-12
        assert np.linalg.norm(dm[inside], axis=1).sum() > 0.01  # the master travels > 1 cm in clutch


def test_default_trial_has_clutches_and_pauses():
    """A default 60 s trial contains clutching and still (pause) periods on both masters."""
    trial = generate_trial(0)
    for mtm, _ in PAIRS:
        assert clutch_mask(trial, mtm).any()
        assert (np.linalg.norm(trial.get(f"{mtm}.linvel"), axis=1) < 1e-9).sum() > 30


def test_cross_pairing():
    """With cross_pairing the left master drives the right instrument."""
    trial = generate_trial(11, params=dataclasses.replace(EXACT, cross_pairing=True))
    c = clutch_mask(trial, "mtm_left")
    follow = ~(c[1:] | c[:-1])
    dm = np.diff(trial.get("mtm_left.pos"), axis=0)
    ds = np.diff(trial.get("psm_right.pos"), axis=0)
    np.testing.assert_allclose(ds[follow], 0.4 * dm[follow] @ _frame().T, atol=1e-12)


# both masters, and each PSM's position and linear velocity: what orientation and jaw modelling must not change
POSITION_COLUMNS = np.r_[0:38, 38:41, 50:53, 57:60, 69:72]


def _digest(trials) -> str:
    h = hashlib.sha256()
    for t in trials:
        h.update(np.ascontiguousarray(t.kin[:, POSITION_COLUMNS]).tobytes())
    return h.hexdigest()[:16]


def test_positions_and_masters_are_those_of_the_generator_before_pose():
    """Master columns and PSM positions/velocities are bit for bit those of the generator before orientation and
    jaw were modelled (commit b2a7666). The digests (sha256 of the float64 bytes of POSITION_COLUMNS, first 16 hex
    digits) were computed by these same calls on that commit's generator (``git checkout b2a7666``, then
    ``_digest([generate_trial(s) for s in (0, 1, 7)])`` … with ``_digest`` as here)."""
    assert _digest([generate_trial(s) for s in (0, 1, 7)]) == "1fbad34c253589ca"
    cross = SynthParams(cross_pairing=True)
    assert _digest([generate_trial(3, rate_hz=200.0, duration_s=10.0, params=cross)]) == "73625f25fce67036"
    assert _digest(generate_dataset(seed=0)) == "642f87368b98e804"


def test_psm_orientation_is_frame_times_master_times_a_drifting_tool_offset():
    """R_mtmᵀ Fᵀ R_psm stays within a few degrees of the trial's recorded tool offset (a slow drift), which lies
    3–20° from the default offset and differs between trials and instruments."""
    p = SynthParams()
    E0 = Rotation.from_euler("xyz", p.tool_offset_xyz_deg, degrees=True).as_matrix()
    offsets = []
    for seed in (0, 1, 2):
        trial = generate_trial(seed)
        for mtm, psm in PAIRS:
            E = np.swapaxes(rotations(trial.kin, mtm), 1, 2) @ _frame().T @ rotations(trial.kin, psm)
            E_trial = np.asarray(trial.meta["tool_offset"][psm])
            drift = geodesic_deg(E, E_trial)
            assert drift[0] < 1e-4 and 0.2 < drift.max() < 6.0, (seed, psm, drift.max())
            assert 3.0 - 1e-9 <= geodesic_deg(E_trial, E0) <= 20.0 + 1e-9
            offsets.append(E_trial)
    assert min(geodesic_deg(a, b) for i, a in enumerate(offsets) for b in offsets[i + 1:]) > 0.5


def test_jaw_is_a_saturating_map_of_the_lagged_grip():
    """The PSM jaw is jaw_of_grip of its master's grip plus the trial's offset (exactly, without lag); it stays at
    jaw_closed_rad wherever the grip is closed beyond the knee, and rises with slope jaw_gain above it."""
    trial = generate_trial(12, params=EXACT)
    for mtm, psm in PAIRS:
        g, jaw = trial.get(f"{mtm}.grip")[:, 0], trial.get(f"{psm}.grip")[:, 0]
        c = trial.meta["jaw_offset_rad"][psm]
        np.testing.assert_allclose(jaw, jaw_of_grip(g, EXACT) + c, atol=1e-12)
        closed = g < EXACT.jaw_knee_rad - 5 * EXACT.jaw_knee_width_rad
        assert closed.sum() > 30 and np.ptp(g[closed]) > 0.1
        np.testing.assert_allclose(jaw[closed], EXACT.jaw_closed_rad + c, atol=1e-3)
    slope = np.diff(jaw_of_grip(np.array([0.2, 0.4]), EXACT)) / 0.2
    np.testing.assert_allclose(slope, EXACT.jaw_gain, rtol=1e-6)


def test_params_validated():
    """Out-of-range parameters are refused with ValueError."""
    with pytest.raises(ValueError, match="pause_prob"):
        SynthParams(pause_prob=1.5)
    with pytest.raises(ValueError):
        SynthParams(reach_duration_min_s=2.0, reach_duration_max_s=1.0)


def test_generate_dataset():
    """A dataset has the named trials per user, is deterministic, and users differ in style."""
    trials = generate_dataset(seed=3, users="BC", trials_per_user=2, duration_s=5.0)
    assert [t.name for t in trials] == [f"Synthetic_{u}00{k}" for u in "BC" for k in (1, 2)]
    again = generate_dataset(seed=3, users="BC", trials_per_user=2, duration_s=5.0)
    assert all(np.array_equal(a.kin, b.kin) for a, b in zip(trials, again, strict=True))
    assert trials[0].meta["params"]["speed_factor"] != trials[2].meta["params"]["speed_factor"]
    assert all(t.skill in ("N", "I", "E") and t.grs == sum(t.meta["grs_items"]) for t in trials)
    one = trials[1]
    params = SynthParams(**one.meta["params"])
    again_one = generate_trial(one.meta["seed"], "B", 2, duration_s=5.0, params=params)
    np.testing.assert_array_equal(one.kin, again_one.kin)


@pytest.mark.parametrize("gz", [False, True])
def test_write_dataset_round_trip(tmp_path, gz):
    """Written trials read back through load_dataset with the same names, values (8 decimals) and skills."""
    trials = generate_dataset(seed=2, users="BCD", trials_per_user=2, duration_s=10.0)
    write_dataset(tmp_path, trials, gzip=gz)
    assert (tmp_path / "Synthetic" / "meta_file_Synthetic.txt").is_file()
    back = load_dataset(tmp_path)
    assert back.errors == []
    assert [t.name for t in back.trials] == [t.name for t in trials]
    for a, b in zip(trials, back.trials, strict=True):
        np.testing.assert_allclose(b.kin, a.kin, rtol=0, atol=5.1e-9)
        assert (b.skill, b.grs, b.user, b.task) == (a.skill, a.grs, a.user, a.task)
        assert b.meta["grs_items"] == a.meta["grs_items"]
