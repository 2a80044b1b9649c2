"""SO(3) utilities (tikf.pose) against scipy's Rotation, and the refusal of rotation blocks that are not rotations."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tikf import pose
from tikf.errors import DataError


def _rots(n=200, seed=3):
    return Rotation.random(n, random_state=seed)


def test_exp_log_quat_match_scipy():
    """exp, log and quat equal scipy's rotvec/matrix/quaternion conversions to 1e-9, including angles near 0 and π."""
    r = _rots()
    phi = r.as_rotvec()
    phi[:3] *= 1e-9  # tiny angles
    phi[3:6] *= (np.pi - 1e-7) / np.linalg.norm(phi[3:6], axis=1)[:, None]  # near π
    R = Rotation.from_rotvec(phi).as_matrix()
    assert np.allclose(pose.exp(phi), R, atol=1e-9)
    back = pose.log(R)
    assert np.allclose(pose.exp(back), R, atol=1e-9)
    assert np.allclose(back[6:], phi[6:], atol=1e-9)  # away from π the rotation vector is unique
    q = pose.quat(R)
    sq = Rotation.from_matrix(R).as_quat()[:, [3, 0, 1, 2]]
    sq *= np.where(sq[:, :1] < 0, -1, 1)
    assert np.allclose(q, sq, atol=1e-9) and np.all(q[:, 0] >= 0)
    assert np.allclose(pose.quat_to_rot(q), R, atol=1e-9)


def test_geodesic_and_error_are_the_relative_angle():
    """The geodesic angle is |log(R_aᵀ R_b)| and the error vector is the relative rotation in the estimate's frame."""
    a, b = _rots(50, 1).as_matrix(), _rots(50, 2).as_matrix()
    rel = Rotation.from_matrix(np.swapaxes(a, 1, 2) @ b)
    assert np.allclose(pose.geodesic(a, b), rel.magnitude(), atol=1e-7)
    assert np.allclose(pose.exp(pose.error(a, b)), rel.as_matrix(), atol=1e-9)
    assert np.allclose(pose.geodesic_deg(a, a), 0.0, atol=1e-5)


def test_project_gives_the_nearest_rotation():
    """A perturbed rotation projects back to a proper rotation close to the original; a reflection becomes a
    rotation (det +1)."""
    R = _rots(20, 4).as_matrix()
    M = R + 1e-4 * np.random.default_rng(0).standard_normal(R.shape)
    P = pose.project(M)
    assert np.allclose(P @ np.swapaxes(P, 1, 2), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(P), 1.0) and np.max(pose.geodesic_deg(P, R)) < 0.05
    assert np.isclose(np.linalg.det(pose.project(-np.eye(3))), 1.0)


def test_rotations_refuse_blocks_that_are_not_rotations():
    """Zeros (a file without rotation columns) or NaN in a rotation block are a DataError naming the arm and row."""
    kin = np.zeros((5, 76))
    kin[:, 57 + 3:57 + 12] = np.eye(3).ravel()
    assert pose.rotations(kin, "psm_right").shape == (5, 3, 3)
    with pytest.raises(DataError, match=r"psm_left.rot of row 0 is not a rotation"):
        pose.rotations(kin, "psm_left", "trial X")
    kin[2, 60] = np.nan
    with pytest.raises(DataError, match=r"trial X: psm_right.rot of row 2 is not finite"):
        pose.rotations(kin, "psm_right", "trial X")


def test_left_jacobian_maps_rotation_vector_rates_to_angular_velocity():
    """The world-frame angular velocity of exp(φ(t)), from central differences, equals J_l(φ) φ̇ (to 1e-8), at large
    and tiny angles."""
    rng = np.random.default_rng(5)
    for scale in (1.0, 1e-7):
        phi, dphi = scale * rng.normal(size=(30, 3)), rng.normal(size=(30, 3))
        dt = 1e-6
        W = pose.log(pose.exp(phi + dt * dphi) @ np.swapaxes(pose.exp(phi - dt * dphi), -1, -2)) / (2 * dt)
        np.testing.assert_allclose(W, (pose.left_jacobian(phi) @ dphi[..., None])[..., 0], atol=1e-8)
