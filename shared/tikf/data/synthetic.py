"""The embedded default dataset: synthetic trials in the full 76-column JIGSAWS layout.

Each master (MTM) arm makes minimum-jerk reaches between random workspace targets (random durations,
pauses, gripper open/close) and occasionally clutches: the MTM repositions while its instrument (PSM)
holds still. Outside clutch each PSM follows its master's *increments*, scaled by ``motion_scale`` and
rotated by a fixed master->patient frame rotation, through a first-order lag, and its recorded position
carries Gaussian sensor noise. Velocities are analytic derivatives, so they match the positions.

Orientation and jaw behave as in JIGSAWS (see ``../shared/notes/pose.md``): the PSM's rotation is
``R_psm(t) = F · R_mtm(t) · E(t)`` with F the frame rotation and ``E(t) = E_trial · exp(δ(t))`` a tool offset —
``E_trial`` the default ``tool_offset_xyz_deg`` turned by a random angle in [``tool_offset_min_deg``,
``tool_offset_max_deg``] about a random axis, so that it differs between trials — drifting slowly within the trial
(δ a smooth random walk, ``tool_drift_deg`` RMS over 60 s). The jaw is a static, saturating map of the lagged grip
(:func:`jaw_of_grip`: it closes at ``jaw_closed_rad`` however far the grip closes) plus a small per-trial offset.

Master motion and PSM positions are drawn from ``numpy.random.default_rng(seed)``, the tool offsets and jaw offsets
from ``numpy.random.default_rng([seed, 2])``, so positions are what they were before orientation and jaw were
modelled, bit for bit. The same seed gives the same trial.
"""

from __future__ import annotations

import dataclasses
import gzip as _gzip
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.signal import lfilter
from scipy.spatial.transform import Rotation

from tikf.data.columns import ARM_OFFSET, N_COLUMNS, column_slice
from tikf.data.trial import Trial
from tikf.fileio import ensure_dir, write_bytes_atomic
from tikf.pose import exp, left_jacobian

Vec3 = tuple[float, float, float]
_ROW_FORMAT = " %14.8f" * N_COLUMNS + "\n"
_DRIFT_KNOT_S = 5.0  # the tool-offset drift is a cubic spline through random-walk knots this far apart


@dataclass(frozen=True)
class SynthParams:
    """Generator settings; each name carries its unit (``_m`` metres, ``_s`` seconds, ``_rad``/``_deg``)."""

    motion_scale: float = 0.4  # PSM increment / MTM increment (da Vinci motion scaling)
    frame_rotation_xyz_deg: Vec3 = (0.0, 0.0, 30.0)  # fixed master->patient frame rotation, Euler xyz
    lag_time_constant_s: float = 0.025  # first-order lag of each PSM behind its command (0 = none)
    sensor_noise_m: float = 20e-6  # std of Gaussian noise added to each recorded PSM position axis
    workspace_radius_m: float = 0.05  # MTM reach targets: uniform in a ball this big around its centre
    reach_duration_min_s: float = 0.4  # reach durations: uniform in [min, max] / speed_factor
    reach_duration_max_s: float = 1.6
    speed_factor: float = 1.0  # > 1: quicker reaches, pauses and clutches (a user's style)
    pause_prob: float = 0.3  # probability that a reach is followed by a pause
    pause_duration_min_s: float = 0.2
    pause_duration_max_s: float = 1.2
    clutch_prob: float = 0.06  # probability that a movement is a clutch repositioning instead of a reach
    clutch_duration_min_s: float = 0.6
    clutch_duration_max_s: float = 1.4
    clutch_recentre_radius_m: float = 0.015  # a clutch brings the MTM back within this of its home centre
    max_tilt_rad: float = 0.5  # MTM orientation targets lie within this angle of the home orientation
    grip_open_rad: float = 0.5  # gripper angle when open (MTM and PSM)
    grip_closed_rad: float = -1.0  # gripper angle when closed
    grip_toggle_prob: float = 0.3  # probability that a reach opens or closes the gripper
    tool_offset_xyz_deg: Vec3 = (0.0, 90.0, 0.0)  # default tool offset E (R_psm = F R_mtm E), Euler xyz
    tool_offset_min_deg: float = 3.0  # each trial's E: the default turned by a random angle in [min, max]
    tool_offset_max_deg: float = 20.0
    tool_drift_deg: float = 2.0  # RMS angle E drifts by within 60 s (a smooth random walk)
    jaw_closed_rad: float = -1.0  # the PSM jaw closes here (≈ −57°) however far the grip closes
    jaw_gain: float = 1.2  # d jaw / d grip above the knee
    jaw_knee_rad: float = -0.5  # the grip angle below which the jaw stays closed …
    jaw_knee_width_rad: float = 0.05  # … softened over this width
    jaw_offset_std_rad: float = 0.02  # std of a per-trial offset of the jaw
    cross_pairing: bool = False  # False: mtm_left drives psm_left; True: mtm_left drives psm_right
    mtm_left_center_m: Vec3 = (0.11, 0.0, 0.44)  # workspace centres (typical JIGSAWS values)
    mtm_right_center_m: Vec3 = (-0.10, 0.0, 0.41)
    psm_left_center_m: Vec3 = (0.04, 0.045, -0.01)
    psm_right_center_m: Vec3 = (0.07, 0.04, -0.05)

    def __post_init__(self):
        for name in ("pause_prob", "clutch_prob", "grip_toggle_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"SynthParams.{name} must be in [0, 1], got {getattr(self, name)}")
        for kind in ("reach", "pause", "clutch"):
            lo, hi = getattr(self, f"{kind}_duration_min_s"), getattr(self, f"{kind}_duration_max_s")
            if not 0.0 < lo <= hi:
                raise ValueError(f"SynthParams: need 0 < {kind}_duration_min_s <= max, got {lo}, {hi}")
        if self.speed_factor <= 0 or self.motion_scale <= 0:
            raise ValueError("SynthParams: speed_factor and motion_scale must be positive")
        if self.lag_time_constant_s < 0 or self.sensor_noise_m < 0 or self.workspace_radius_m <= 0:
            raise ValueError("SynthParams: lag, noise must be >= 0 and workspace_radius_m > 0")
        if not 0.0 <= self.tool_offset_min_deg <= self.tool_offset_max_deg <= 180.0:
            raise ValueError("SynthParams: need 0 <= tool_offset_min_deg <= tool_offset_max_deg <= 180, got "
                             f"{self.tool_offset_min_deg}, {self.tool_offset_max_deg}")
        if self.tool_drift_deg < 0 or self.jaw_offset_std_rad < 0:
            raise ValueError("SynthParams: tool_drift_deg and jaw_offset_std_rad must be >= 0")
        if self.jaw_gain <= 0 or self.jaw_knee_width_rad <= 0:
            raise ValueError("SynthParams: jaw_gain and jaw_knee_width_rad must be positive")

    def pairing(self) -> dict[str, str]:
        """MTM arm -> the PSM arm it drives."""
        if self.cross_pairing:
            return {"mtm_left": "psm_right", "mtm_right": "psm_left"}
        return {"mtm_left": "psm_left", "mtm_right": "psm_right"}


def _ball(rng: np.random.Generator, radius: float) -> np.ndarray:
    """A point uniform in the ball of ``radius`` around 0."""
    d = rng.normal(size=3)
    return d / np.linalg.norm(d) * radius * rng.random() ** (1 / 3)


def _master_arm(rng: np.random.Generator, p: SynthParams, home: np.ndarray, t: np.ndarray) -> dict:
    """One MTM's trajectory, its hand offset ``u`` (what the PSM follows) and its clutch intervals."""
    n = len(t)
    center = home  # the workspace centre as shifted by clutching: the MTM is at center + u
    out = {k: np.empty((n, 3)) for k in ("pos", "vel", "u", "rotvel")}
    out["rot"], out["grip"] = np.empty((n, 3, 3)), np.empty(n)
    clutches: list[list[float]] = []
    u = _ball(rng, p.workspace_radius_m)
    x = center + u
    rot = Rotation.from_rotvec(_ball(rng, p.max_tilt_rad))
    grip = p.grip_open_rad
    t0 = 0.0

    def move(duration, x1, u1, rot1, grip1):
        i0, i1 = np.searchsorted(t, [t0, t0 + duration])
        tau = (t[i0:i1] - t0) / duration
        s = tau**3 * (10 - 15 * tau + 6 * tau**2)  # minimum-jerk profile and its time derivative
        ds = 30 * tau**2 * (1 - tau) ** 2 / duration
        r = (rot.inv() * rot1).as_rotvec()
        out["pos"][i0:i1] = x + np.outer(s, x1 - x)
        out["vel"][i0:i1] = np.outer(ds, x1 - x)
        out["u"][i0:i1] = u + np.outer(s, u1 - u)
        out["rot"][i0:i1] = (rot * Rotation.from_rotvec(np.outer(s, r))).as_matrix()
        out["rotvel"][i0:i1] = np.outer(ds, rot.apply(r))  # spatial-frame angular velocity
        out["grip"][i0:i1] = grip + (grip1 - grip) * s
        return t0 + duration

    while t0 <= t[-1]:
        if rng.random() < p.clutch_prob:  # bring the MTM back near home; u (and the PSM) hold
            duration = rng.uniform(p.clutch_duration_min_s, p.clutch_duration_max_s) / p.speed_factor
            x1 = home + _ball(rng, p.clutch_recentre_radius_m)
            clutches.append([t0, t0 + duration])
            t0 = move(duration, x1, u, rot, grip)
            center, x = x1 - u, x1  # the centre shifts so that x = centre + u still holds
            continue
        duration = rng.uniform(p.reach_duration_min_s, p.reach_duration_max_s) / p.speed_factor
        u1 = _ball(rng, p.workspace_radius_m)
        rot1 = Rotation.from_rotvec(_ball(rng, p.max_tilt_rad))
        grip1 = grip
        if rng.random() < p.grip_toggle_prob:
            grip1 = p.grip_closed_rad if grip == p.grip_open_rad else p.grip_open_rad
        t0 = move(duration, center + u1, u1, rot1, grip1)
        x, u, rot, grip = center + u1, u1, rot1, grip1
        if rng.random() < p.pause_prob:
            duration = rng.uniform(p.pause_duration_min_s, p.pause_duration_max_s) / p.speed_factor
            t0 = move(duration, x, u, rot, grip)
    out["clutch"] = clutches
    return out


def jaw_of_grip(grip: np.ndarray, p: SynthParams) -> np.ndarray:
    """The PSM jaw (rad) for a grip angle: closed + gain · w · softplus((grip − knee) / w) — flat at
    ``jaw_closed_rad`` below the knee, slope ``jaw_gain`` above it."""
    w = p.jaw_knee_width_rad
    return p.jaw_closed_rad + p.jaw_gain * w * np.logaddexp(0.0, (np.asarray(grip) - p.jaw_knee_rad) / w)


def _tool_offset(rng: np.random.Generator, p: SynthParams, t: np.ndarray) -> tuple[np.ndarray, ...]:
    """(E_trial, E(t) (n, 3, 3), ω_E(t) (n, 3)): this trial's tool offset, drifting as E_trial · exp(δ(t)), and its
    world-frame angular velocity E_trial J_l(δ) δ̇."""
    axis = rng.normal(size=3)
    angle = np.radians(rng.uniform(p.tool_offset_min_deg, p.tool_offset_max_deg))
    E0 = Rotation.from_euler("xyz", p.tool_offset_xyz_deg, degrees=True).as_matrix()
    E_trial = E0 @ exp(axis / np.linalg.norm(axis) * angle)
    knots = np.arange(0.0, t[-1] + 2 * _DRIFT_KNOT_S, _DRIFT_KNOT_S)
    step = np.radians(p.tool_drift_deg) / np.sqrt(3.0) * np.sqrt(_DRIFT_KNOT_S / 60.0)
    walk = np.vstack([np.zeros((1, 3)), np.cumsum(rng.normal(0.0, step, (len(knots) - 1, 3)), axis=0)])
    spline = CubicSpline(knots, walk, axis=0)
    delta, ddelta = spline(t), spline(t, 1)
    omega = E_trial @ (left_jacobian(delta) @ ddelta[..., None])[..., 0].T
    return E_trial, E_trial @ exp(delta), omega.T


def _lag(x: np.ndarray, a: float) -> np.ndarray:
    """First-order lag y[k] = a y[k-1] + (1-a) x[k], starting at rest at x[0]."""
    if a == 0.0:
        return x.copy()
    zi = a * x[:1]
    return lfilter([1.0 - a], [1.0, -a], x, axis=0, zi=zi)[0]


def generate_trial(
    seed: int,
    user: str = "S",
    trial_no: int = 1,
    task: str = "Synthetic",
    duration_s: float = 60.0,
    rate_hz: float = 30.0,
    params: SynthParams = SynthParams(),  # noqa: B008 (frozen, so a shared default is safe)
) -> Trial:
    """One synthetic trial of ``duration_s`` at ``rate_hz``; the same arguments give the same trial."""
    if duration_s <= 0 or rate_hz <= 0:
        raise ValueError(f"duration_s and rate_hz must be positive, got {duration_s}, {rate_hz}")
    rng = np.random.default_rng(seed)
    rng_pose = np.random.default_rng([seed, 2])  # orientation and jaw: positions stay as they were
    n = max(2, round(duration_s * rate_hz))
    t = np.arange(n) / rate_hz
    frame = Rotation.from_euler("xyz", params.frame_rotation_xyz_deg, degrees=True).as_matrix()
    a = np.exp(-1.0 / (rate_hz * params.lag_time_constant_s)) if params.lag_time_constant_s > 0 else 0.0
    kin = np.empty((n, N_COLUMNS))
    clutch_s, tool, jaw_offset = {}, {}, {}
    for mtm, psm in params.pairing().items():
        m = _master_arm(rng, params, np.asarray(getattr(params, f"{mtm}_center_m"), float), t)
        clutch_s[mtm] = m["clutch"]
        o = ARM_OFFSET[mtm]
        kin[:, o : o + 19] = np.hstack(
            [m["pos"], m["rot"].reshape(n, 9), m["vel"], m["rotvel"], m["grip"][:, None]]
        )
        clutched = np.zeros(n, bool)
        for c0, c1 in m["clutch"]:
            clutched |= (t >= c0) & (t < c1)
        # the command follows the hand offset u: its increments are the MTM's outside clutch, zero inside
        cmd = np.asarray(getattr(params, f"{psm}_center_m")) + params.motion_scale * m["u"] @ frame.T
        cmd_vel = np.where(clutched[:, None], 0.0, params.motion_scale * m["vel"] @ frame.T)
        pos = _lag(cmd, a) + rng.normal(0.0, params.sensor_noise_m, (n, 3))
        kin[:, column_slice(f"{psm}.pos")] = pos
        kin[:, column_slice(f"{psm}.linvel")] = _lag(cmd_vel, a)
        # orientation follows unlagged: R_psm = F R_mtm E(t), so ω_psm = F ω_mtm + F R_mtm ω_E (none in clutch
        # but the drift); the jaw is a saturating map of the lagged grip, plus this trial's offset
        E_trial, E, omega_E = _tool_offset(rng_pose, params, t)
        c = rng_pose.normal(0.0, params.jaw_offset_std_rad)
        tool[psm], jaw_offset[psm] = E_trial.tolist(), float(c)
        kin[:, column_slice(f"{psm}.rot")] = (frame @ m["rot"] @ E).reshape(n, 9)
        kin[:, column_slice(f"{psm}.rotvel")] = m["rotvel"] @ frame.T + (frame @ m["rot"] @ omega_E[..., None])[..., 0]
        kin[:, column_slice(f"{psm}.grip")] = jaw_of_grip(_lag(m["grip"][:, None], a), params) + c
    return Trial(
        name=f"{task}_{user}{trial_no:03d}",
        task=task,
        user=user,
        kin=kin,
        rate_hz=float(rate_hz),
        source=f"synthetic:seed={seed}",
        meta={
            "seed": seed,
            "params": dataclasses.asdict(params),
            "pairing": params.pairing(),
            "clutch_intervals_s": clutch_s,
            "tool_offset": tool,  # E_trial per PSM (3×3), before its drift
            "jaw_offset_rad": jaw_offset,
        },
    )


def clutch_mask(trial: Trial, mtm: str) -> np.ndarray:
    """(N,) bool: samples of a synthetic trial during which ``mtm`` (e.g. ``mtm_right``) was clutched."""
    t = np.arange(len(trial)) / trial.rate_hz
    mask = np.zeros(len(trial), bool)
    for c0, c1 in trial.meta["clutch_intervals_s"][mtm]:
        mask |= (t >= c0) & (t < c1)
    return mask


def generate_dataset(
    seed: int = 0,
    users: Iterable[str] = "BCDEF",
    trials_per_user: int = 3,
    duration_s: float = 60.0,
    rate_hz: float = 30.0,
    params: SynthParams = SynthParams(),  # noqa: B008
) -> list[Trial]:
    """Trials ``Synthetic_<User><NNN>``; each user's speed and style drawn from ``seed``.

    Skill follows speed (slowest third N, middle I, fastest E); GRS item scores are drawn around it.
    """
    rng = np.random.default_rng(seed)
    users = list(users)
    speeds = np.exp(rng.normal(0.0, 0.15, len(users)))
    ranks = np.argsort(np.argsort(speeds))
    trials = []
    for user, speed, rank in zip(users, speeds, ranks, strict=True):
        style = dataclasses.replace(
            params,
            speed_factor=params.speed_factor * float(speed),
            pause_prob=float(np.clip(params.pause_prob * np.exp(rng.normal(0.0, 0.3)), 0.0, 0.9)),
            workspace_radius_m=params.workspace_radius_m * float(np.exp(rng.normal(0.0, 0.1))),
        )
        skill = "NIE"[rank * 3 // len(users)]
        for k in range(1, trials_per_user + 1):
            trial = generate_trial(int(rng.integers(2**31)), user, k, "Synthetic", duration_s, rate_hz, style)
            scores = np.clip({"N": 2, "I": 3, "E": 4}[skill] + rng.integers(-1, 2, 6), 1, 5)
            items = tuple(int(i) for i in scores)
            meta = {**trial.meta, "grs_items": items}
            trials.append(dataclasses.replace(trial, skill=skill, grs=sum(items), meta=meta))
    return trials


def write_dataset(out_dir: str | Path, trials: Iterable[Trial], gzip: bool = False) -> list[Path]:
    """Write trials in the official layout (``%15.8f`` columns) plus a meta file per task; returns the files.

    Trials without skill, GRS and six ``meta["grs_items"]`` are left out of the meta file only.
    """
    out_dir = Path(out_dir)
    written, meta_lines = [], {}
    for trial in trials:
        kin_dir = out_dir / trial.task / "kinematics" / "AllGestures"
        ensure_dir(kin_dir)
        # " %14.8f" equals JIGSAWS' "%15.8f" while |x| < 1e5 and keeps a separator beyond
        text = "".join(_ROW_FORMAT % tuple(row) for row in trial.kin.tolist()).encode()
        path = kin_dir / f"{trial.name}.txt{'.gz' if gzip else ''}"
        write_bytes_atomic(path, _gzip.compress(text, compresslevel=6, mtime=0) if gzip else text)
        written.append(path)
        items = trial.meta.get("grs_items")
        if trial.skill is not None and trial.grs is not None and items is not None and len(items) == 6:
            line = f"{trial.name}\t\t{trial.skill}\t{trial.grs}\t\t" + "\t".join(str(i) for i in items)
            meta_lines.setdefault(trial.task, []).append(line)
    for task, lines in meta_lines.items():
        path = out_dir / task / f"meta_file_{task}.txt"
        write_bytes_atomic(path, ("\r\n".join(sorted(lines)) + "\r\n").encode())  # CRLF like the JIGSAWS files
        written.append(path)
    return written
