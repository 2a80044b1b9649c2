"""Resampling trials to other rates."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from support import JIGSAWS  # noqa: E402

from tikf.data.columns import ARMS, column_slice
from tikf.data.jigsaws import load_dataset
from tikf.data.resample import resample
from tikf.data.synthetic import generate_trial


def _assert_rotations_valid(trial):
    for arm in ARMS:
        r = trial.get(f"{arm}.rot").reshape(-1, 3, 3)
        np.testing.assert_allclose(r @ r.transpose(0, 2, 1), np.broadcast_to(np.eye(3), r.shape), atol=1e-9)
        np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-9)


def test_upsample_to_1000_hz():
    """Upsampling 30 -> 1000 Hz keeps name and metadata, spans the same time, and interpolates linearly."""
    trial = generate_trial(1, duration_s=10.0)
    fast = resample(trial, 1000.0)
    assert fast.rate_hz == 1000.0 and fast.name == trial.name and fast.source == trial.source
    assert fast.meta["seed"] == 1 and fast.meta["resampled_from_hz"] == 30.0
    assert len(fast) == int(299 / 30 * 1000) + 1
    t, t_new = np.arange(len(trial)) / 30.0, np.arange(len(fast)) / 1000.0
    for name in ("psm_right.pos", "mtm_left.linvel", "psm_left.grip", "mtm_right.rotvel"):
        sl = column_slice(name)
        for j in range(sl.start, sl.stop):
            np.testing.assert_allclose(fast.kin[:, j], np.interp(t_new, t, trial.kin[:, j]), atol=1e-12)
    _assert_rotations_valid(fast)


def test_integer_ratio_keeps_original_samples():
    """At 3x the rate every third sample, rotations included, equals the original one."""
    trial = generate_trial(2, duration_s=5.0)
    up = resample(trial, 90.0)
    np.testing.assert_allclose(up.kin[::3], trial.kin, atol=1e-12)


def test_slerp_midpoint():
    """A rotation halfway between two samples is the geodesic midpoint of the two."""
    trial = generate_trial(3, duration_s=2.0)
    up = resample(trial, 60.0)
    r = Rotation.from_matrix(trial.get("mtm_right.rot").reshape(-1, 3, 3))
    mid = Rotation.from_matrix(up.get("mtm_right.rot").reshape(-1, 3, 3)[1::2])
    half = r[:-1] * Rotation.from_rotvec((r[:-1].inv() * r[1:]).as_rotvec() / 2)
    assert (mid[: len(half)].inv() * half).magnitude().max() < 1e-9


def test_downsample():
    """Downsampling 30 -> 10 Hz takes every third sample."""
    trial = generate_trial(4, duration_s=6.0)
    slow = resample(trial, 10.0)
    assert slow.rate_hz == 10.0 and len(slow) == 60
    np.testing.assert_allclose(slow.kin, trial.kin[::3], atol=1e-12)


def test_bad_arguments():
    """A non-positive rate or a one-sample trial is refused."""
    trial = generate_trial(5, duration_s=1.0)
    with pytest.raises(ValueError):
        resample(trial, 0.0)
    with pytest.raises(ValueError):
        resample(trial.__class__(name="x", task="t", user="u", kin=trial.kin[:1]), 100.0)


def test_resample_real_trial():
    """A real trial (slightly non-orthonormal master rotations) resamples to valid rotations."""
    if not JIGSAWS.is_dir():
        pytest.skip(f"real JIGSAWS data not found at {JIGSAWS} (shared data is optional)")
    trial = load_dataset(JIGSAWS, task="Suturing", users="B").trials[0]
    up = resample(trial, 100.0)
    assert up.rate_hz == 100.0 and up.name == trial.name
    _assert_rotations_valid(up)
