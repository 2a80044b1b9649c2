"""Messages of both instruments — position, orientation, jaw — for the monitor's tests (until the estimator
publishes them, and beside it: figures known in advance)."""

from __future__ import annotations

import math

from tikf_services import wire


def axis_quat(angle: float, axis: int) -> list[float]:
    """(w, x, y, z) of the rotation by ``angle`` about axis ``axis`` (0, 1, 2)."""
    q = [math.cos(angle / 2), 0.0, 0.0, 0.0]
    q[1 + axis] = math.sin(angle / 2)
    return q


def qmul(a, b) -> list[float]:
    """The quaternion product a ⊗ b (the rotation R(a) R(b))."""
    a0, a1, a2, a3 = a
    b0, b1, b2, b3 = b
    return [a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3, a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
            a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1, a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0]


def matrix(q) -> list[float]:
    """The 9 row-major values of the rotation of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q
    return [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]


def turned(q, deg: float) -> list[float]:
    """``q`` turned by ``deg`` degrees about its own z axis: that far from ``q`` (geodesic), unit."""
    r = qmul(q, axis_quat(math.radians(deg), 2))
    n = math.sqrt(sum(c * c for c in r))
    return [c / n for c in r]


def orientation(k: int, b: int) -> list[float]:
    """The truth's orientation (w, x, y, z) of the instrument whose block starts at ``b`` at tick ``k``: it turns
    about all three axes."""
    a = 0.5 * math.sin(k / 20 + b)
    return qmul(qmul(axis_quat(a, 2), axis_quat(0.6 * a + 0.2, 0)), axis_quat(0.3 - 0.4 * a, 1))


def two_arm_messages(k: int, t: int, session: str = "demo", trial: str = "T1", **extra):
    """Tick k of a 30 Hz trial of both instruments: the truth (turning about all three axes; grips), and an estimate
    of each with orientation (1.2° off the truth, zoh 3.5°, dr 2.5°, the commanded one exact; covariance 3e-4 rad²
    per axis) and jaw (0.6° off, zoh 4.2°, dr 2.4°, the commanded one exact); positions 0.1 mm off, zoh 2 mm."""
    psm = [0.0] * 38
    inst = {}
    for b, side in ((19, "right"), (0, "left")):
        qt = orientation(k, b)
        psm[b:b + 3] = [0.01 * math.sin(k / 10) + b / 1000, 0.01 * math.cos(k / 13), 0.001 * (k % 20)]
        psm[b + 3:b + 12] = matrix(qt)
        psm[b + 18] = 0.4 * math.sin(k / 15 + b)
        y = [psm[b] + 1e-4, psm[b + 1], psm[b + 2]]
        jaw = psm[b + 18]
        inst[side] = wire.InstrumentEstimate(
            pos=y, var=[1e-9] * 3, commanded_pos=y, commanded_var=[1e-9] * 3,
            zoh_pos=[psm[b] - 2e-3, psm[b + 1], psm[b + 2]], dr_pos=y, quat=turned(qt, 1.2),
            quat_cov=[3e-4, 0, 0, 0, 3e-4, 0, 0, 0, 3e-4], commanded_quat=turned(qt, 0.0),
            commanded_quat_cov=[3e-4, 0, 0, 0, 3e-4, 0, 0, 0, 3e-4], zoh_quat=turned(qt, -3.5), dr_quat=turned(qt, 2.5),
            jaw=jaw + math.radians(0.6), jaw_var=1e-4, commanded_jaw=jaw, commanded_jaw_var=1e-4,
            zoh_jaw=jaw - math.radians(4.2), dr_jaw=jaw + math.radians(2.4))
    common = dict(session=session, seq=k, sample_time_ns=k * 33_333_333, publish_time_ns=t)
    m = wire.PsmSample(**common, command_seq=k, psm=psm)
    truth = wire.Truth(**common, command_seq=k, psm=psm, psm_commanded=psm)
    e = wire.Estimate(**common, step=k, filter="tikf", instruments=inst, trial=trial, **{"age_ms": 7.0, **extra})
    return m, truth, e
