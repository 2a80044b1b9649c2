"""Estimates and truth as a ROS 2 bag that ROS tools and Foxglove replay: from one offline run
(:func:`tikf.evaluate.run_detail`, ``tikf reproduce --bag``) or from a tikf recording (``tikf convert``).

Per instrument, with the dVRK arm of :data:`tikf.data.rosbag.DVRK_ARM` (PSM1 the right one, PSM2 the left):

| topic | type | what |
|---|---|---|
| ``/PSM1/measured_cp``, ``/PSM1/jaw/measured_js`` | ``PoseStamped``, ``JointState`` | where it is (the truth) |
| ``/PSM1/setpoint_cp``, ``/PSM1/jaw/setpoint_js`` | ``PoseStamped``, ``JointState`` | where it will be (commanded) |
| ``/PSM1/tikf/now_cp``, ``/PSM1/tikf/commanded_cp`` | ``PoseWithCovarianceStamped`` | tikf's now and commanded |
| ``/PSM1/tikf/zoh_cp``, ``/PSM1/tikf/dr_cp`` | ``PoseStamped`` | the newest sample; the dead reckoner |
| ``/PSM1/tikf/jaw/{now,commanded,zoh,dr}_js`` | ``JointState`` | the jaw's estimates (radians) |

The 6×6 covariance (row-major over x, y, z and the rotations about X, Y, Z) holds the per-axis position variances
(m²) and the orientation's tangent covariance (rad²) turned into the header's frame (``R̂ Σ R̂ᵀ``: the filter's
error is a rotation vector in the estimate's own frame). Where the orientation is not estimated (a live recording:
the wire carries the position estimate only; a position-only model) the orientation is the identity and its block
``ROT_UNKNOWN`` on the diagonal. Sample k is stamped ``start_ns + round(k·1e9/rate_hz)``.
"""

from __future__ import annotations

import numpy as np

from tikf.data import ros2msg as M
from tikf.data.columns import column_names
from tikf.data.rosbag import DVRK_ARM, START_NS, BagWriter, joint_msg, pose_cov_msg, pose_msg
from tikf.errors import DataError

ROT_UNKNOWN = 1e6  # rad²: the orientation's variance where it is not estimated
IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
ESTIMATES = ("tikf", "tikf_commanded", "zoh", "dr")
_NAMES = {"tikf": "now", "tikf_commanded": "commanded", "zoh": "zoh", "dr": "dr"}


def topics(side: str) -> dict[str, tuple[str, str]]:
    """``{what: (topic, type)}`` of one instrument's bag topics (module docstring)."""
    a = DVRK_ARM[f"psm_{side}"]
    out = {"truth": (f"/{a}/measured_cp", M.POSE_STAMPED), "truth_jaw": (f"/{a}/jaw/measured_js", M.JOINT_STATE),
           "truth_commanded": (f"/{a}/setpoint_cp", M.POSE_STAMPED),
           "truth_commanded_jaw": (f"/{a}/jaw/setpoint_js", M.JOINT_STATE)}
    for e in ESTIMATES:
        kind = M.POSE_COV_STAMPED if e.startswith("tikf") else M.POSE_STAMPED
        out[e] = (f"/{a}/tikf/{_NAMES[e]}_cp", kind)
        out[f"{e}_jaw"] = (f"/{a}/tikf/jaw/{_NAMES[e]}_js", M.JOINT_STATE)
    return out


def covariance(var: np.ndarray, q: np.ndarray | None, qcov: np.ndarray | None) -> np.ndarray:
    """The 6×6 covariance of one estimate: position variances, and the tangent covariance in the header's frame."""
    C = np.zeros((6, 6))
    C[:3, :3] = np.diag(var)
    if q is None or qcov is None:
        C[3:, 3:] = np.eye(3) * ROT_UNKNOWN
    else:
        from tikf.pose import quat_to_rot

        R = quat_to_rot(q)
        C[3:, 3:] = R @ qcov @ R.T
    return C


def _write_instrument(w: BagWriter, side: str, d: dict, stamps: list[int], frame: str) -> int:
    tp, n = topics(side), 0
    for k, t in enumerate(stamps):
        for what in ("truth", "truth_commanded"):
            x = d[what]
            topic, kind = tp[what]
            w.write(topic, kind, pose_msg(t, frame, x["pos"][k], x["R"][k] if "R" in x else IDENTITY), t)
            n += 1
            if "jaw" in x:
                w.write(tp[f"{what}_jaw"][0], M.JOINT_STATE, joint_msg(t, "jaw", x["jaw"][k]), t)
                n += 1
        for e in ESTIMATES:
            x = d.get(e)
            if x is None:
                continue
            topic, kind = tp[e]
            q = x["q"][k] if "q" in x else None
            if kind == M.POSE_COV_STAMPED:
                cov = covariance(x["var"][k], q, x["qcov"][k] if "qcov" in x else None)
                w.write(topic, kind, pose_cov_msg(t, frame, x["pos"][k], IDENTITY if q is None else q, cov), t)
            else:
                w.write(topic, kind, pose_msg(t, frame, x["pos"][k], IDENTITY if q is None else q), t)
            n += 1
            if "jaw" in x:
                w.write(tp[f"{e}_jaw"][0], M.JOINT_STATE, joint_msg(t, "jaw", x["jaw"][k]), t)
                n += 1
    return n


def run_to_bag(detail: dict, path, start_ns: int = START_NS, frame: str = "world", meta: dict | None = None) -> int:
    """One run's series (:func:`tikf.evaluate.run_detail`) as a ROS 2 bag at ``path`` (atomic); the messages
    written."""
    sides = [s for s in ("right", "left") if s in detail]
    N = len(detail[sides[0]]["truth"]["pos"])
    stamps = (start_ns + np.round(np.arange(N) * (1e9 / detail["rate_hz"])).astype(np.int64)).tolist()
    n = 0
    with BagWriter(path, "--bag") as w:
        if meta:
            w.metadata("tikf.run", meta)
        for side in sides:
            n += _write_instrument(w, side, detail[side], stamps, frame)
    return n


# ----------------------------------------------------------------------------------------------- recordings
def is_recording(path) -> bool:
    """Whether the MCAP file ``path`` holds tikf's JSON messages (``tikf/<session>/<stream>`` topics)."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is not None and summary.channels:
                chans = summary.channels.values()
            else:
                chans = []
                for _s, ch, _m in reader.iter_messages(log_time_order=False):
                    chans.append(ch)
                    break
            return any(c.message_encoding == "json" and c.topic.startswith("tikf/") for c in chans)
    except Exception:  # not MCAP or damaged: not a recording (the bag reader names the fault)
        return False


def _series(path) -> dict:
    """Per session: its start announcement, truths and estimates by tick, from a recording."""
    from tikf.recording import read

    sessions: dict[str, dict] = {}
    for topic, doc, _log, _pub in read(path):
        parts = topic.split("/", 2)
        if len(parts) != 3:
            continue
        s = sessions.setdefault(parts[1], {"start": None, "truth": {}, "estimate": {}})
        if parts[2] == "control" and doc.get("event") == "start" and s["start"] is None:
            s["start"] = doc
        elif parts[2] == "truth":
            s["truth"][int(doc["seq"])] = doc
        elif parts[2] == "estimate":
            s["estimate"][int(doc["step"])] = doc
    return sessions


def recording_to_bag(path, out, frame: str = "world") -> int:
    """A tikf recording's truth (both instruments: pose and jaw, the truth's and the commanded one's) and its
    estimates (the estimated instrument's now, commanded, zoh, dr: positions; see the module docstring) as a ROS 2
    bag at ``out`` (atomic). Stamps: the trial's start (wall clock of sample 0) plus each sample's time. Topics are
    prefixed ``/<session>`` when the recording holds several sessions. The messages written."""
    sessions = {k: v for k, v in _series(path).items() if v["start"] is not None and v["truth"]}
    if not sessions:
        raise DataError(path, "holds no trial of tikf's (a start announcement and truth messages)")
    n = 0
    with BagWriter(out, "--out") as w:
        for name, s in sorted(sessions.items()):
            prefix = f"/{name}" if len(sessions) > 1 else ""
            n += _session(w, s, prefix, frame)
    return n


def _session(w: BagWriter, s: dict, prefix: str, frame: str) -> int:
    start = s["start"]
    cols = start.get("psm_columns") or list(column_names()[38:])
    idx = {c: i for i, c in enumerate(cols)}
    t0 = int(start.get("start_time_ns", 0))
    dt = 1e9 / float(start["rate_hz"])
    side_est = start.get("arm", "right")
    n = 0
    for seq in sorted(s["truth"]):
        doc = s["truth"][seq]
        t = t0 + int(doc.get("sample_time_ns", round(seq * dt)))
        for side in ("right", "left"):
            tp = {k: (prefix + v[0], v[1]) for k, v in topics(side).items()}
            for what, row in (("truth", doc["psm"]), ("truth_commanded", doc["psm_commanded"])):
                p, R, jaw = _arm(row, idx, f"psm_{side}")
                w.write(tp[what][0], M.POSE_STAMPED, pose_msg(t, frame, p, R), t)
                w.write(tp[f"{what}_jaw"][0], M.JOINT_STATE, joint_msg(t, "jaw", jaw), t)
                n += 2
            e = s["estimate"].get(seq)
            if side == side_est and e is not None:
                for name, pos, var in (("tikf", "pos", "var"), ("tikf_commanded", "commanded_pos", "commanded_var")):
                    cov = covariance(np.asarray(e[var]), None, None)
                    w.write(tp[name][0], M.POSE_COV_STAMPED, pose_cov_msg(t, frame, e[pos], IDENTITY, cov), t)
                for name, pos in (("zoh", "zoh_pos"), ("dr", "dr_pos")):
                    w.write(tp[name][0], M.POSE_STAMPED, pose_msg(t, frame, e[pos], IDENTITY), t)
                n += 4
    return n


def _arm(row: list, idx: dict, arm: str) -> tuple[list, np.ndarray, float]:
    p = [row[idx[f"{arm}.pos.{a}"]] for a in "xyz"]
    R = np.array([row[idx[f"{arm}.rot.r{i}{j}"]] for i in (1, 2, 3) for j in (1, 2, 3)]).reshape(3, 3)
    return p, R, row[idx[f"{arm}.grip"]]
