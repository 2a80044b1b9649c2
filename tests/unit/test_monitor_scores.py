"""The monitor's per-tick rotation arithmetic (plain Python, for O(1) per message) against tikf.pose and numpy."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from tikf import pose
from tikf_services.monitor.instruments import nees3, quat_of, tangent_error, truth_quaternions


def test_quat_of_and_tangent_error_are_tikf_pose():
    """quat_of is tikf.pose.quat (w ≥ 0) and tangent_error is tikf.pose.error = log(R̂ᵀ R) with its geodesic angle,
    for 300 random rotations, near-identical pairs and half turns."""
    rots = Rotation.random(300, random_state=3).as_matrix()
    near = (Rotation.from_matrix(rots) * Rotation.from_rotvec(np.full((300, 3), 1e-7))).as_matrix()
    half = Rotation.from_rotvec(np.tile([math.pi, 0, 0], (300, 1))).as_matrix()
    for A, B in ((rots, rots[::-1]), (rots, near), (rots, rots @ half)):
        qa = np.array([quat_of(m) for m in A.reshape(-1, 9).tolist()])
        qb = np.array([quat_of(m) for m in B.reshape(-1, 9).tolist()])
        assert np.abs(qa - pose.quat(A)).max() < 1e-12
        got = [tangent_error(a, b) for a, b in zip(qa.tolist(), qb.tolist(), strict=True)]
        e = np.array([g[0] for g in got])
        ref = pose.error(A, B)
        assert np.abs(np.linalg.norm(e, axis=1) - np.array([g[1] for g in got])).max() < 1e-12
        assert np.abs(np.array([g[1] for g in got]) - pose.geodesic(A, B)).max() < 1e-7
        ok = np.linalg.norm(ref, axis=1) < math.pi - 1e-6  # at π the axis' sign is arbitrary
        assert not ok.any() or np.abs(e[ok] - ref[ok]).max() < 1e-9


def test_nees3_is_numpys_and_singular_is_infinite():
    """nees3 is eᵀ C⁻¹ e by numpy for random SPD matrices; a singular matrix gives inf."""
    rng = np.random.default_rng(0)
    for _ in range(100):
        L = rng.normal(size=(3, 3))
        C, e = L @ L.T + 1e-3 * np.eye(3), rng.normal(size=3)
        assert math.isclose(nees3(e.tolist(), C.reshape(9).tolist()), e @ np.linalg.solve(C, e), rel_tol=1e-9)
    assert nees3([1.0, 0.0, 0.0], [0.0] * 9) == math.inf


def test_truth_quaternions_project_and_refuse_what_is_no_rotation():
    """Rotation blocks off orthonormal by 1e-6 give the quaternion of their projection; zeros, twice the identity and
    a reflection are refused."""
    R = Rotation.random(5, random_state=1).as_matrix()
    noisy = R + np.random.default_rng(2).normal(0, 1e-6, R.shape)
    bad = np.stack([np.zeros((3, 3)), 2 * np.eye(3), np.diag([1.0, 1.0, -1.0])])
    quats, oks = truth_quaternions(np.concatenate([noisy, bad]))
    assert oks == [True] * 5 + [False] * 3
    assert np.abs(np.array(quats[:5]) - pose.quat(pose.project(noisy))).max() < 1e-12
