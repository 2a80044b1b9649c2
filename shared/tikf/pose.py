"""Orientation and jaw of an instrument: rotations on SO(3) (numpy, vectorised over leading axes).

Conventions: a rotation is a 3×3 matrix R (JIGSAWS' 9 ``rot`` columns, row-major), a quaternion is (w, x, y, z)
with w ≥ 0 (scalar first, unit norm), a tangent vector φ ∈ R³ is a rotation vector (axis × angle, radians):
``exp(φ)`` is the rotation by |φ| about φ/|φ| and ``log`` its inverse (angles in [0, π]). The geodesic distance
between two rotations is the angle of ``R_aᵀ R_b``: ``arccos((tr(R_aᵀ R_b) − 1) / 2)``. An error of an estimate R̂
against the truth R is ``log(R̂ᵀ R)``, a tangent vector in the estimate's own (body) frame; a covariance of an
orientation is a 3×3 matrix on that tangent space.
"""

from __future__ import annotations

import numpy as np

from tikf.data.columns import column_slice
from tikf.errors import DataError

ORTHO_TOL = 1e-2  # a recorded rotation block further than this (Frobenius) from its projection is refused


def project(M: np.ndarray) -> np.ndarray:
    """The nearest rotation (Frobenius) to each 3×3 block of ``M`` (…, 3, 3): U diag(1, 1, det(U Vᵀ)) Vᵀ of its SVD.
    The files' rotation blocks are orthonormal only to a few 1e-6: every user of them projects first."""
    M = np.asarray(M, dtype=np.float64)
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def rotations(kin: np.ndarray, arm: str, what: str = "") -> np.ndarray:
    """The (N, 3, 3) rotations of ``arm`` (e.g. ``psm_right``) from 76-column kinematics, projected on SO(3). A block
    that is not finite or is far from a rotation (a file without real rotation columns) is a :class:`DataError`
    naming ``what`` and the first bad row."""
    R = np.asarray(kin, dtype=np.float64)[:, column_slice(f"{arm}.rot")].reshape(-1, 3, 3)
    bad = ~np.all(np.isfinite(R), axis=(1, 2))
    if bad.any():
        raise DataError(what or arm, f"{arm}.rot of row {int(np.argmax(bad))} is not finite")
    P = project(R)
    dev = np.linalg.norm(R - P, axis=(1, 2))
    if np.any(dev > ORTHO_TOL):
        i = int(np.argmax(dev > ORTHO_TOL))
        raise DataError(what or arm, f"{arm}.rot of row {i} is not a rotation matrix (‖R − proj(R)‖ = {dev[i]:.3g}; "
                        "the data lacks orientation columns?)")
    return P


def geodesic(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """The angle (radians) between rotations, elementwise over the leading axes."""
    c = (np.einsum("...ij,...ij->...", Ra, Rb) - 1.0) / 2.0  # tr(Raᵀ Rb) = Σ_ij Ra_ij Rb_ij
    return np.arccos(np.clip(c, -1.0, 1.0))


def geodesic_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    return np.degrees(geodesic(Ra, Rb))


def hat(phi: np.ndarray) -> np.ndarray:
    """The skew matrix [φ]× of each rotation vector (…, 3) → (…, 3, 3)."""
    phi = np.asarray(phi, dtype=np.float64)
    S = np.zeros(phi.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -phi[..., 2], phi[..., 1], -phi[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = phi[..., 2], -phi[..., 1], phi[..., 0]
    return S


def exp(phi: np.ndarray) -> np.ndarray:
    """Rodrigues: R = I + sin θ/θ [φ]× + (1 − cos θ)/θ² [φ]×², θ = |φ| (series near 0)."""
    phi = np.asarray(phi, dtype=np.float64)
    th = np.linalg.norm(phi, axis=-1)[..., None, None]
    S = hat(phi)
    small = th < 1e-6
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(th) / np.where(small, 1.0, th))
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(th)) / np.where(small, 1.0, th) ** 2)
    return np.eye(3) + a * S + b * (S @ S)


def left_jacobian(phi: np.ndarray) -> np.ndarray:
    """J_l(φ) = I + (1 − cos θ)/θ² [φ]× + (θ − sin θ)/θ³ [φ]×² (…, 3, 3): d/dt exp(φ) · exp(φ)ᵀ = [J_l(φ) φ̇]×, i.e.
    the world-frame angular velocity of exp(φ(t)) is J_l(φ) φ̇ (series near 0)."""
    phi = np.asarray(phi, dtype=np.float64)
    th = np.linalg.norm(phi, axis=-1)[..., None, None]
    S = hat(phi)
    small = th < 1e-5
    t = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(th)) / t**2)
    b = np.where(small, 1.0 / 6.0 - th**2 / 120.0, (th - np.sin(th)) / t**3)
    return np.eye(3) + a * S + b * (S @ S)


def quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z), w ≥ 0, of rotations (…, 3, 3) (Shepperd's method: the largest of the four
    candidates, so it is accurate at every angle)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R, axis1=-2, axis2=-1)
    d = np.stack([tr, R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]], axis=-1)
    i = np.argmax(d, axis=-1)
    q = np.empty(R.shape[:-2] + (4,))
    r = lambda a, b: R[..., a, b]  # noqa: E731
    cand = [  # each row: 4·q_i² from the i-th candidate, then the products with the other components
        np.stack([1 + tr, r(2, 1) - r(1, 2), r(0, 2) - r(2, 0), r(1, 0) - r(0, 1)], -1),
        np.stack([r(2, 1) - r(1, 2), 1 + 2 * r(0, 0) - tr, r(0, 1) + r(1, 0), r(0, 2) + r(2, 0)], -1),
        np.stack([r(0, 2) - r(2, 0), r(0, 1) + r(1, 0), 1 + 2 * r(1, 1) - tr, r(1, 2) + r(2, 1)], -1),
        np.stack([r(1, 0) - r(0, 1), r(0, 2) + r(2, 0), r(1, 2) + r(2, 1), 1 + 2 * r(2, 2) - tr], -1),
    ]
    for c in range(4):
        sel = i == c
        if np.any(sel):
            v = cand[c][sel]
            q[sel] = v / (2.0 * np.sqrt(np.maximum(v[..., c:c + 1], 1e-300)))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Rotations of quaternions (w, x, y, z) (…, 4), normalised first."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (…, 3) of rotations (…, 3, 3), angle in [0, π] (through the quaternion: accurate at every
    angle)."""
    q = quat(R)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    th = 2.0 * np.arctan2(s, q[..., 0])
    k = np.where(s > 1e-12, th / np.where(s > 1e-12, s, 1.0), 2.0)
    return v * k[..., None]


def error(R_est: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    """The error of estimates against the truth on the estimate's tangent space: log(R̂ᵀ R) (…, 3), radians."""
    return log(np.swapaxes(R_est, -1, -2) @ R_true)
