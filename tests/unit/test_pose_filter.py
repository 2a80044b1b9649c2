"""Orientation and jaw at the surgeon side (tikf.filters.pose_kernels): the compiled mixture over the command in
force against a plain-Python reference (scipy/numpy, to 1e-9), the live per-tick object against the offline run (bit
for bit), the baselines, and rows whose rotation is not one."""

from __future__ import annotations

from types import SimpleNamespace as NS

import numpy as np
import pytest
from reference import PyLaw
from scipy.spatial.transform import Rotation

from tikf import pose
from tikf.data.columns import column_slice
from tikf.filters import Arrivals, PoseArrays, PoseEstimator, run_pose
from tikf.filters import pose_kernels as PK
from tikf.filters import twoway as TW
from tikf.loop import simulate
from tikf.network import Condition

TOL = 1e-9
DT_NS = int(round(1e9 / 30))
F = Rotation.from_euler("xyz", [3, -2, 30], degrees=True).as_matrix()
KNOTS = np.radians([-100.0, -60.0, -20.0, 0.0, 20.0, 30.0])


def _maps(lags=3, rho=0.4, family="frame"):
    """An orientation map with a frame rotation and a jaw map of ``lags`` lagged piecewise-linear maps."""
    rng = np.random.default_rng(7)
    lag = [np.sort(rng.uniform(-0.4, 0.3, KNOTS.size)) * w for w in np.linspace(1.0, 0.3, lags)]
    rot = NS(family=family, F=F, E=Rotation.from_euler("z", 40, degrees=True).as_matrix(), q_rad2_per_tick=2e-6,
             r_rad2=1e-6)
    jaw = NS(family="monotone", grip_rad=list(KNOTS), jaw_rad=list(np.sum(lag, axis=0)),
             lag_jaw_rad=[list(v) for v in lag], offset_ar=rho, q_rad2_per_tick=3e-5, r_rad2=2e-5,
             jaw_range_rad=[-0.8, 0.3])
    return rot, jaw


def _trial(N=120, seed=3):
    """76-column kinematics: two masters turning smoothly (random walks of rotation vectors) and gripping, the
    instruments following through F · Rm · E (E drifting slowly) and a lagged jaw."""
    rng = np.random.default_rng(seed)
    kin = np.zeros((N, 76))
    for mtm, psm in (("mtm_left", "psm_right"), ("mtm_right", "psm_left")):
        Rm = Rotation.from_rotvec(np.cumsum(0.03 * rng.standard_normal((N, 3)), axis=0)).as_matrix()
        E = Rotation.from_rotvec(np.cumsum(0.002 * rng.standard_normal((N, 3)), axis=0)).as_matrix()
        g = np.clip(np.cumsum(0.08 * rng.standard_normal(N)) - 0.5, -1.9, 0.5)
        kin[:, column_slice(f"{mtm}.rot")] = Rm.reshape(N, 9)
        kin[:, column_slice(f"{psm}.rot")] = (F @ Rm @ E).reshape(N, 9)
        kin[:, column_slice(f"{mtm}.grip")] = g[:, None]
        jaw = np.convolve(np.interp(g, KNOTS, np.linspace(-1.0, 0.5, KNOTS.size)), [0.5, 0.3, 0.2])[:N]
        kin[:, column_slice(f"{psm}.grip")] = (jaw + 0.01 * rng.standard_normal(N))[:, None]
    return kin


def _pa(H=30, **kw):
    rot, jaw = _maps(**kw)
    return PoseArrays([("mtm_left", "psm_right", rot, jaw), ("mtm_right", "psm_left", rot, jaw)], history=H)


def _calibrate(log_lam, published, Rs, jaws) -> None:
    """Each instrument's log λ (orientation, jaw) after a sample (rotations ``Rs``, jaws) against what was published
    for its tick: the share of per-axis misses of ±2σ against CAL_MISS."""
    for i, (qb, dv, jm, jv) in enumerate(published):
        e = pose.error(pose.quat_to_rot(qb), Rs[i])
        for c, miss in ((0, np.mean(e**2 > 4 * np.exp(log_lam[i, 0]) * dv)),
                        (1, float((jaws[i] - jm) ** 2 > 4 * np.exp(log_lam[i, 1]) * jv))):
            log_lam[i, c] = np.clip(log_lam[i, c] + TW.CAL_GAIN * (miss - TW.CAL_MISS), TW.CAL_LOG_MIN,
                                    TW.CAL_LOG_MAX)


def _reference(kin, run, H, rot, jaw, memory):
    """Both instruments' orientation and jaw tick by tick in numpy/scipy: the law from echoes (PyLaw), the anchor
    (the newest sample), the hypotheses through the maps, the quaternion mean (numpy's eigh) and tangent spread, the
    offset velocity, the calibration of each component against what was published for each sample's tick."""
    N = len(kin)
    arms = (("mtm_left", "psm_right"), ("mtm_right", "psm_left"))
    Rm = [pose.rotations(kin, m) for m, _ in arms]
    Rp = [pose.rotations(kin, p) for _, p in arms]
    g = [kin[:, column_slice(f"{m}.grip")][:, 0] for m, _ in arms]
    jw = [kin[:, column_slice(f"{p}.grip")][:, 0] for _, p in arms]
    lags = np.array(jaw.lag_jaw_rad)

    def u(i, s):  # ũ(s): the lagged maps over the grip at s, s − 1, … (the trial's first row before it)
        return sum(np.interp(g[i][max(s - l, 0)], KNOTS, lags[l]) for l in range(len(lags)))

    def f0(i, s):
        return np.interp(g[i][s], KNOTS, jaw.jaw_rad)

    def q(R):
        return pose.quat(R)

    law = PyLaw(H - 1, memory)
    aj = ac = 0
    dvel = [0.0, 0.0]
    log_lam = np.zeros((2, 2))
    pub = {}
    out = np.zeros((N, 2, PK.OUT))
    for k in range(N):
        ev = [(int(j), int(c)) for j, c, t in zip(run.z_seq, run.z_echo, run.z_tick, strict=True) if t == k] if k \
            else []
        for j, c in ev:
            if 1 <= j < k and j > k - H:
                _calibrate(log_lam, pub[j], [R[c] for R in Rp], [x[c] for x in jw])
        for j, c in ev:
            law.learn(j, c, k)
        if ev:
            law.G = law._law()
        new = [(j, c) for j, c in ev if 0 <= c <= j <= k and j > aj]
        if new:
            j, c = max(new)
            for i in range(2):
                o_old = jw[i][ac] - u(i, ac)
                gap = c - ac
                if gap > PK.OFFSET_GAP:
                    dvel[i] = 0.0
                elif gap > 0:
                    dvel[i] = (jw[i][c] - u(i, c) - o_old) / gap
            aj, ac = j, c
        lo = min(k, max(law.c, k - H + 1))
        w = {m: x for m, x in law.weights(k, lo).items() if x >= TW.W_MIN}
        pub[k] = []
        for i in range(2):
            anchor = Rm[i][ac].T @ F.T @ Rp[i][ac]  # R̂(m) = F Rm(m) · anchor
            hyp = {m: F @ Rm[i][m] @ Rm[i][ac].T @ F.T @ Rp[i][ac] for m in w}
            M = sum(w[m] * np.outer(q(hyp[m]), q(hyp[m])) for m in w)
            qbar = np.linalg.eigh(M)[1][:, -1]
            qbar = qbar if qbar[0] >= 0 else -qbar
            Rbar = pose.quat_to_rot(qbar)
            cov = np.zeros((3, 3))
            for m in w:
                phi = pose.log(Rbar.T @ hyp[m])
                cov += w[m] * (np.outer(phi, phi) + (rot.r_rad2 + rot.q_rad2_per_tick * max(m - ac, 0)) * np.eye(3))
            kap = lambda h: 0.0 if h <= 0 else jaw.offset_ar * (1 - jaw.offset_ar**h) / (1 - jaw.offset_ar)  # noqa
            lo_j, hi_j = min(jaw.jaw_range_rad[0], jw[i][ac]), max(jaw.jaw_range_rad[1], jw[i][ac])
            jh = {m: np.clip(jw[i][ac] - u(i, ac) + u(i, m) + kap(m - ac) * dvel[i], lo_j, hi_j) for m in w}
            jm = sum(w[m] * jh[m] for m in w)
            jv = sum(w[m] * (jaw.r_rad2 + jaw.q_rad2_per_tick * max(m - ac, 0) + (jh[m] - jm) ** 2) for m in w)
            pub[k].append((qbar, np.diag(cov), jm, jv))
            o = out[k, i]
            o[PK.O_NOW_Q:PK.O_NOW_Q + 4] = qbar
            o[PK.O_NOW_COV:PK.O_NOW_COV + 9] = (np.exp(log_lam[i, 0]) * cov).ravel()
            cmd = F @ Rm[i][k] @ anchor
            o[PK.O_CMD_Q:PK.O_CMD_Q + 4] = q(cmd)
            o[PK.O_CMD_COV:PK.O_CMD_COV + 9] = ((rot.r_rad2 + rot.q_rad2_per_tick * (k - ac)) * np.eye(3)).ravel()
            o[PK.O_ZOH_Q:PK.O_ZOH_Q + 4] = q(Rp[i][ac])
            o[PK.O_DR_Q:PK.O_DR_Q + 4] = q(F @ Rm[i][k] @ Rm[i][aj].T @ F.T @ Rp[i][ac])
            o[PK.O_JAW], o[PK.O_JAW_VAR] = jm, np.exp(log_lam[i, 1]) * jv
            o[PK.O_JAW_CMD] = np.clip(jw[i][ac] - u(i, ac) + u(i, k) + kap(k - ac) * dvel[i], lo_j, hi_j)
            o[PK.O_JAW_CMD_VAR] = jaw.r_rad2 + jaw.q_rad2_per_tick * (k - ac)
            o[PK.O_JAW_ZOH] = jw[i][ac]
            o[PK.O_JAW_DR] = np.clip(jw[i][ac] + f0(i, k) - f0(i, aj), lo_j, hi_j)
    return out


@pytest.mark.parametrize("cond", [Condition(delay_ms=90, jitter_ms=60, loss=0.25),
                                  Condition(delay_ms=5, jitter_ms=4, loss=0.2, reorder=0.1)])
def test_pose_mixture_matches_a_plain_python_reference(cond):
    """Both instruments, both links impaired: at every tick the orientation (quaternion mean of the hypotheses, its
    tangent covariance, calibrated), the jaw (lagged maps, offset velocity, the mechanical range, calibrated variance),
    commanded, zoh and
    dr equal a numpy/scipy reference with the forward law learnt in plain Python — to 1e-9."""
    kin = _trial()
    run = simulate(len(kin), DT_NS, cond, (5, 6), profile="two-way")
    assert np.any(run.in_force < np.arange(len(kin)))
    pa = _pa(H=30)
    got = run_pose(pa, kin, run, memory=64)["out"]
    want = _reference(kin, run, 30, *_maps(), memory=64)
    for name, sl in (("now q", slice(0, 4)), ("now cov", slice(4, 13)), ("commanded", slice(13, 26)),
                     ("zoh", slice(26, 30)), ("dr", slice(30, 34)), ("jaw", slice(34, 40))):
        np.testing.assert_allclose(got[:, :, sl], want[:, :, sl], atol=TOL, rtol=0, err_msg=name)


def test_live_pose_estimator_equals_the_offline_run():
    """The per-tick object the live estimator runs on whole wire rows gives the offline run's outputs bit for bit —
    the master row anywhere among the PSM rows (which come in their order of arrival, with their echoes)."""
    kin = _trial(N=200, seed=4)
    run = simulate(len(kin), DT_NS, Condition(delay_ms=70, jitter_ms=40, loss=0.2), (3, 4), profile="two-way")
    pa = _pa(H=24)
    off = run_pose(pa, kin, run)["out"]
    est = PoseEstimator(pa)
    est.start(0, kin[0, :38], kin[0, 38:])
    np.testing.assert_array_equal(est.out, off[0])
    arr = Arrivals(capacity=2)  # whole rows: the estimator reads its own columns
    rng = np.random.default_rng(1)
    for k in range(1, len(kin)):
        rows = [(1, int(j), int(c), kin[c, 38:]) for j, c, t in zip(run.z_seq, run.z_echo, run.z_tick, strict=True)
                if t == k]
        rows.insert(int(rng.integers(0, len(rows) + 1)), (0, k, k, kin[k, :38]))
        for kind, step, echo, row in rows:
            arr.add(kind, step, row.tolist(), echo=echo)
        np.testing.assert_array_equal(est.advance(k, arr), off[k], err_msg=f"tick {k}")
        arr.clear()


def test_hypotheses_collapse_without_a_forward_delay():
    """On a perfect forward link every command is in force at once: ``now`` is the commanded hypothesis (F Rm(k)
    through the anchor), the jaw's too, and the orientation's spread is only the model's own (r + q·h)."""
    kin = _trial(N=80)
    run = simulate(len(kin), DT_NS, Condition(delay_ms=70, jitter_ms=0, loss=0.0), (1, 2), profile="paper")
    o = run_pose(_pa(H=16), kin, run)["out"]
    np.testing.assert_allclose(o[5:, :, PK.O_NOW_Q:PK.O_NOW_Q + 4], o[5:, :, PK.O_CMD_Q:PK.O_CMD_Q + 4], atol=1e-12)
    np.testing.assert_allclose(o[5:, :, PK.O_JAW], o[5:, :, PK.O_JAW_CMD], atol=1e-12)
    rot, _ = _maps()
    cov = o[5:, 0, PK.O_NOW_COV:PK.O_NOW_COV + 9].reshape(-1, 3, 3)
    assert np.allclose(cov, cov[:, :1, :1] * np.eye(3)) and np.all(cov[:, 0, 0] >= rot.r_rad2 * 0.01)


def test_rows_whose_rotation_is_not_one_are_refused_and_counted():
    """A master or PSM row with a zero, NaN or scaled rotation block is left out (counted), the estimates stay finite
    and unit, and a start row that is not a rotation is a ValueError naming the instrument."""
    kin = _trial(N=60)
    pa = _pa(H=16)
    est = PoseEstimator(pa)
    with pytest.raises(ValueError, match="right master's rotation at step 0 is not a rotation"):
        bad = kin[0, :38].copy()
        bad[3:12] = 0.0
        est.start(0, bad, kin[0, 38:])
    est.start(0, kin[0, :38], kin[0, 38:])
    arr = Arrivals()
    for k in range(1, 60):
        m, z = kin[k, :38].copy(), kin[k - 1, 38:].copy()
        if k % 7 == 0:
            m[3:12] = np.nan if k % 14 else 2.0 * m[3:12]
        if k % 5 == 0:
            z[22:31] = 0.0  # psm_right's rotation
        arr.add(0, k, m.tolist())
        arr.add(1, k - 1, z.tolist(), echo=k - 1)
        out = est.advance(k, arr)
        arr.clear()
        assert np.all(np.isfinite(out))
        assert np.allclose(np.linalg.norm(out[:, PK.O_NOW_Q:PK.O_NOW_Q + 4], axis=1), 1.0)
    assert est.counters()["rejected_rotation"] == len(range(7, 60, 7)) + len(range(5, 60, 5))
