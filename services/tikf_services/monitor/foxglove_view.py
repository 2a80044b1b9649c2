"""What the monitor sees, as Foxglove's well-known messages (encoded with the official SDK, ``foxglove-sdk``).

:class:`FoxgloveView` turns decoded wire messages into :class:`Out` items — a topic, a Foxglove schema, a message
encoding and the encoded bytes — that the recorder writes into the MCAP file beside the tikf messages, and that the
live Foxglove WebSocket server (:mod:`foxglove_live`) sends. Topics, all in frame :data:`FRAME`, in **metres** (the
wire's unit, and JIGSAWS'; Foxglove's too), stamped with the wire message's ``publish_time_ns`` (wall clock); per
instrument ``<side>`` (``right``, ``left``: those the trial's arm names):

- ``/tikf/<session>/<side>/truth/pose`` — ``foxglove.PoseInFrame``: where the instrument actually is (its position
  and, from the PSM's rotation matrix, its orientation);
- ``/tikf/<session>/<side>/estimate/pose`` and ``/tikf/<session>/<side>/zoh/pose`` — ``foxglove.PoseInFrame``: the
  estimator's ``now`` and the newest sample as a display without estimator would show it, each with its
  orientation (the estimate's quaternion, in Foxglove's (x, y, z, w) order; the identity when the model has none);
- ``/tikf/<session>/<side>/estimate/odometry`` — ``foxglove.Odometry``: the estimate with its covariance
  (``pose_covariance``, 6×6 row-major over x, y, z and the rotation about x, y, z: the per-axis position variance in
  m² on the first three diagonal entries, the 3×3 orientation covariance (rad², on the estimate's tangent space:
  the error log(R̂ᵀ R) in the estimate's frame) in the rotation block, 0 between them);
- ``/tikf/<session>/tf`` — ``foxglove.FrameTransforms``: frames ``<side>/instrument`` (truth), ``<side>/estimate``
  and ``<side>/zoh`` below :data:`FRAME`;
- ``/tikf/<session>/log`` — ``foxglove.Log``: trial start and end, STALE alarm raised and cleared, a service's
  liveliness lost and back;
- ``/tikf/<session>/<side>/error`` — ``tikf.Error`` (JSON): per tick, the distance of the estimate and of zoh from
  the truth in millimetres with the estimate's 2σ radius, and the orientation error (geodesic angle) of the
  estimate, zoh and dr in degrees with the estimate's 2σ (2·sqrt(trace Σ));
- ``/tikf/<session>/<side>/jaw`` — ``tikf.Jaw`` (JSON): per tick the jaw of the truth, the estimate (with its ±2σ),
  zoh and dr, in degrees.

Every bound is a count: at most :data:`MAX_PENDING_TICKS` ticks wait for their counterpart (truth or estimate).
"""

from __future__ import annotations

import json
import math
from collections import OrderedDict
from dataclasses import dataclass

from foxglove import Schema
from foxglove import messages as fm

from tikf_services import wire
from tikf_services.monitor.instruments import ARM_BLOCK, tangent_error

FRAME = "world"  # the frame of the recorded kinematics (JIGSAWS: the robot's; synthetic: the generator's)
MAX_PENDING_TICKS = 4096
IDENTITY = (0.0, 0.0, 0.0, 1.0)  # (x, y, z, w)
DEG = 180.0 / math.pi


def _number(description: str) -> dict:
    return {"type": "number", "description": description}


ERROR_SCHEMA = {
    "title": "tikf.Error", "type": "object",
    "description": "one instrument's errors against the truth at one tick: positions in millimetres, orientations "
                   "(geodesic angle) in degrees; orientation fields absent when the estimate has none",
    "properties": {
        "step": {"type": "integer", "description": "the tick (sample index)"},
        "sample_time_s": _number("the tick's time in the trial, seconds"),
        "estimate_mm": _number("|estimate - truth|, mm"),
        "zoh_mm": _number("|zoh - truth|, mm (no estimator)"),
        "estimate_2sigma_mm": _number("2 sqrt(trace of the estimate's position covariance), mm"),
        "orientation_deg": _number("angle between the estimate's orientation and the truth's, degrees"),
        "zoh_orientation_deg": _number("the same for zoh, degrees"),
        "dr_orientation_deg": _number("the same for dr (the dead reckoner), degrees"),
        "orientation_2sigma_deg": _number("2 sqrt(trace of the estimate's orientation covariance), degrees"),
        "age_ms": _number("age of the newest measurement at this tick, ms"),
    },
}
JAW_SCHEMA = {
    "title": "tikf.Jaw", "type": "object",
    "description": "one instrument's jaw at one tick, degrees; estimate fields absent when the model has no jaw map",
    "properties": {
        "step": {"type": "integer", "description": "the tick (sample index)"},
        "sample_time_s": _number("the tick's time in the trial, seconds"),
        "truth_deg": _number("the jaw of the truth (the PSM's grip column), degrees"),
        "estimate_deg": _number("the estimate's jaw, degrees"),
        "estimate_lo_deg": _number("the estimate's jaw minus 2σ, degrees"),
        "estimate_hi_deg": _number("the estimate's jaw plus 2σ, degrees"),
        "zoh_deg": _number("zoh's jaw (the newest sample), degrees"),
        "dr_deg": _number("dr's jaw, degrees"),
    },
}


@dataclass(frozen=True)
class Out:
    """One message for Foxglove: its topic, schema, message encoding, bytes and publish time (ns, wall clock)."""

    topic: str
    schema: Schema
    message_encoding: str
    data: bytes
    publish_time_ns: int


def topic(session: str, name: str) -> str:
    return f"/tikf/{session}/{name}"


def quaternion(rot) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a row-major 3×3 rotation matrix (Shepperd's method, normalised); identity for a matrix
    that is not near a rotation (non-finite, or a determinant off 1 by more than 0.1: the monitor's score counts
    such rows, a display only shows them unrotated)."""
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = (float(v) for v in rot)
    det = m00 * (m11 * m22 - m12 * m21) - m01 * (m10 * m22 - m12 * m20) + m02 * (m10 * m21 - m11 * m20)
    if not math.isfinite(det) or abs(det - 1.0) > 0.1:
        return IDENTITY
    try:
        tr = m00 + m11 + m22
        if tr > 0:
            s = 2.0 * math.sqrt(max(tr + 1.0, 0.0))
            q = ((m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, s / 4)
        elif m00 > m11 and m00 > m22:
            s = 2.0 * math.sqrt(max(1.0 + m00 - m11 - m22, 0.0))
            q = (s / 4, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s)
        elif m11 > m22:
            s = 2.0 * math.sqrt(max(1.0 + m11 - m00 - m22, 0.0))
            q = ((m01 + m10) / s, s / 4, (m12 + m21) / s, (m02 - m20) / s)
        else:
            s = 2.0 * math.sqrt(max(1.0 + m22 - m00 - m11, 0.0))
            q = ((m02 + m20) / s, (m12 + m21) / s, s / 4, (m10 - m01) / s)
    except ZeroDivisionError:  # a matrix near no rotation
        return IDENTITY
    n = math.sqrt(sum(c * c for c in q))
    if not n > 1e-9:
        return IDENTITY
    return tuple(c / n for c in q)


def _stamp(ns: int) -> fm.Timestamp:
    return fm.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _xyzw(q) -> tuple[float, float, float, float]:
    """A wire quaternion (w, x, y, z) in Foxglove's order (x, y, z, w); the identity for None."""
    return IDENTITY if q is None else (q[1], q[2], q[3], q[0])


def _pose(xyz, q=IDENTITY) -> fm.Pose:
    return fm.Pose(position=fm.Vector3(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
                   orientation=fm.Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))


def _transform(ns: int, child: str, xyz, q=IDENTITY) -> fm.FrameTransform:
    return fm.FrameTransform(timestamp=_stamp(ns), parent_frame_id=FRAME, child_frame_id=child,
                             translation=fm.Vector3(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
                             rotation=fm.Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))


def _dist_mm(a, b) -> float:
    d = [float(x) - float(y) for x, y in zip(a, b, strict=True)]
    return 1000.0 * math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])  # inf, never OverflowError, when absurd


def _angle_deg(q_est, q_true_xyzw) -> float:
    """The geodesic angle (degrees) between a wire quaternion (w, x, y, z) and a Foxglove one (x, y, z, w)."""
    x, y, z, w = q_true_xyzw
    return DEG * tangent_error(q_est, (w, x, y, z))[1]


def covariance(ie) -> list[float]:
    """The 6×6 pose covariance (row-major: x, y, z, then the rotation about x, y, z) of an
    :class:`~tikf_services.wire.InstrumentEstimate`: position variances on the diagonal, the orientation's 3×3
    tangent covariance in the rotation block (0 without one)."""
    cov = [0.0] * 36
    for i in range(3):
        cov[7 * i] = float(ie.var[i])
    if ie.quat_cov is not None:
        for i in range(3):
            for j in range(3):
                cov[6 * (3 + i) + 3 + j] = float(ie.quat_cov[3 * i + j])
    return cov


class FoxgloveView:
    """Foxglove messages from one session's decoded wire messages (not thread-safe: the monitor calls it under its
    lock). :meth:`on` takes any wire message and gives the :class:`Out` items it makes (often none)."""

    def __init__(self, session: str, max_pending_ticks: int = MAX_PENDING_TICKS):
        self.session = session
        self.max_pending_ticks = max_pending_ticks
        self.sides: tuple[str, ...] = wire.SIDES  # the instruments of the trial (its arm)
        self.trial: tuple[str, int] | None = None
        self.stale = False
        self.truths: OrderedDict[int, dict] = OrderedDict()  # step -> side -> (position m, (x, y, z, w), jaw rad)
        self.estimates: OrderedDict[int, wire.Estimate] = OrderedDict()  # step -> estimate waiting for its truth
        self.schemas: dict = {}
        self.dropped_pending = 0  # ticks whose counterpart never came within the bound

    # --- encoding ------------------------------------------------------------------------------------
    def _schema(self, kind) -> Schema:
        """The Foxglove schema of a message class of the SDK, or of a JSON Schema document (made once)."""
        key = kind["title"] if isinstance(kind, dict) else kind
        schema = self.schemas.get(key)
        if schema is None:
            schema = self.schemas[key] = (Schema(name=kind["title"], encoding="jsonschema",
                                                 data=json.dumps(kind).encode()) if isinstance(kind, dict)
                                          else kind.get_schema())
        return schema

    def channels(self) -> list[tuple[str, Schema, str]]:
        """(topic, schema, message encoding) of every topic the view makes for its session, both instruments' (a
        live server declares them before a client connects: the SDK's server may refuse a subscription that
        follows the advertisement of a channel made while the client is connected)."""
        out = [(topic(self.session, "log"), self._schema(fm.Log), "protobuf"),
               (topic(self.session, "tf"), self._schema(fm.FrameTransforms), "protobuf")]
        for side in wire.SIDES:
            out += [(topic(self.session, f"{side}/{n}/pose"), self._schema(fm.PoseInFrame), "protobuf")
                    for n in ("truth", "estimate", "zoh")]
            out += [(topic(self.session, f"{side}/estimate/odometry"), self._schema(fm.Odometry), "protobuf"),
                    (topic(self.session, f"{side}/error"), self._schema(ERROR_SCHEMA), "json"),
                    (topic(self.session, f"{side}/jaw"), self._schema(JAW_SCHEMA), "json")]
        return out

    def _out(self, name: str, msg, publish_ns: int) -> Out:
        return Out(topic(self.session, name), self._schema(type(msg)), "protobuf", msg.encode(), publish_ns)

    def _json(self, name: str, doc: dict, json_schema: dict, publish_ns: int) -> Out:
        """``doc`` as JSON; a figure that is not finite (absurd but finite inputs overflow) is left out."""
        doc = {k: v for k, v in doc.items() if not isinstance(v, float) or math.isfinite(v)}
        return Out(topic(self.session, name), self._schema(json_schema), "json", json.dumps(doc).encode(), publish_ns)

    def _log(self, level, text: str, ns: int) -> Out:
        return self._out("log", fm.Log(timestamp=_stamp(ns), level=level, message=text, name="tikf monitor"), ns)

    def _pose_out(self, name: str, ns: int, xyz, q=IDENTITY) -> Out:
        return self._out(f"{name}/pose", fm.PoseInFrame(timestamp=_stamp(ns), frame_id=FRAME, pose=_pose(xyz, q)), ns)

    # --- inputs ----------------------------------------------------------------------------------------
    def on(self, msg, recv_ns: int) -> list[Out]:
        """The Foxglove messages ``msg`` (a decoded wire message, received at ``recv_ns``) gives."""
        if isinstance(msg, wire.Truth):
            return self.on_truth(msg)
        if isinstance(msg, wire.Estimate):
            return self.on_estimate(msg)
        if isinstance(msg, wire.TrialControl):
            return self.on_control(msg)
        return []

    def on_control(self, m: wire.TrialControl) -> list[Out]:
        ns = m.publish_time_ns
        if m.event == "start":
            if self.trial == (m.trial, m.run):
                return []  # a repeated announcement
            self.trial = (m.trial, m.run)
            self.sides = wire.SIDES if m.arm == "both" else (m.arm,)
            self.truths.clear()
            self.estimates.clear()
            arm = "both instruments" if m.arm == "both" else f"{m.arm} instrument"
            return [self._log(fm.LogLevel.Info, f"trial {m.trial} run {m.run} starts: {m.n_samples} samples at "
                              f"{m.rate_hz:g} Hz, {arm}, source {m.source or '-'}", ns)]
        return [self._log(fm.LogLevel.Info, f"trial {m.trial} run {m.run} ends", ns)]

    def on_truth(self, m: wire.Truth) -> list[Out]:
        ns = m.publish_time_ns
        out, tfs, tick = [], [], {}
        for side in self.sides:
            b = ARM_BLOCK[side]
            xyz, q = m.psm[b:b + 3], quaternion(m.psm[b + 3:b + 12])
            tick[side] = (xyz, q, m.psm[b + 18])
            out.append(self._pose_out(f"{side}/truth", ns, xyz, q))
            tfs.append(_transform(ns, f"{side}/instrument", xyz, q))
        out.append(self._out("tf", fm.FrameTransforms(transforms=tfs), ns))
        est = self.estimates.pop(m.seq, None)
        if est is not None:
            out += self._paired(est, tick)
        else:
            self._remember(self.truths, m.seq, tick)
        return out

    def on_estimate(self, e: wire.Estimate) -> list[Out]:
        ns = e.publish_time_ns
        out, tfs = [], []
        for side in self.sides:
            ie = e.instruments.get(side)
            if ie is None:
                continue
            q, zq = _xyzw(ie.quat), _xyzw(ie.zoh_quat)
            out += [self._pose_out(f"{side}/estimate", ns, ie.pos, q),
                    self._pose_out(f"{side}/zoh", ns, ie.zoh_pos, zq),
                    self._out(f"{side}/estimate/odometry", fm.Odometry(
                        timestamp=_stamp(ns), frame_id=FRAME, body_frame_id=f"{side}/estimate", pose=_pose(ie.pos, q),
                        pose_covariance=covariance(ie)), ns)]
            tfs += [_transform(ns, f"{side}/estimate", ie.pos, q), _transform(ns, f"{side}/zoh", ie.zoh_pos, zq)]
        if tfs:
            out.append(self._out("tf", fm.FrameTransforms(transforms=tfs), ns))
        stale = bool(e.flags & wire.STALE)
        if stale != self.stale:
            self.stale = stale
            out.append(self._log(fm.LogLevel.Warning, f"STALE alarm at tick {e.step}: the newest measurement is "
                                 f"{e.age_ms:.0f} ms old", ns) if stale else
                       self._log(fm.LogLevel.Info, f"STALE alarm cleared at tick {e.step}", ns))
        truth = self.truths.pop(e.step, None)
        if truth is not None:
            out += self._paired(e, truth)
        else:
            self._remember(self.estimates, e.step, e)
        return out

    def on_alive(self, service: str, alive: bool, now_ns: int) -> list[Out]:
        """A service's liveliness token appeared (``alive``) or went away."""
        if alive:
            return [self._log(fm.LogLevel.Info, f"service {service} is alive", now_ns)]
        return [self._log(fm.LogLevel.Error, f"service {service} lost its liveliness", now_ns)]

    # --- the error and the jaw of a tick ----------------------------------------------------------------
    def _remember(self, pending: OrderedDict, step: int, value) -> None:
        if step in pending:
            return  # the first one wins, as in the monitor's score
        pending[step] = value
        while len(pending) > self.max_pending_ticks:
            pending.popitem(last=False)
            self.dropped_pending += 1

    def _paired(self, e: wire.Estimate, tick: dict) -> list[Out]:
        """Each instrument's ``error`` and ``jaw`` of a tick that has both its truth and its estimate."""
        out, t_s = [], e.sample_time_ns / 1e9
        for side, (xyz, q, jaw) in tick.items():
            ie = e.instruments.get(side)
            if ie is None:
                continue
            doc = {"step": e.step, "sample_time_s": t_s, "estimate_mm": _dist_mm(ie.pos, xyz),
                   "zoh_mm": _dist_mm(ie.zoh_pos, xyz),
                   "estimate_2sigma_mm": 2000.0 * math.sqrt(max(sum(float(v) for v in ie.var), 0.0)),
                   "age_ms": float(e.age_ms)}
            for key, eq in (("orientation_deg", ie.quat), ("zoh_orientation_deg", ie.zoh_quat),
                            ("dr_orientation_deg", ie.dr_quat)):
                if eq is not None:
                    doc[key] = _angle_deg(eq, q)
            if ie.quat_cov is not None:
                doc["orientation_2sigma_deg"] = 2 * DEG * math.sqrt(max(ie.quat_cov[0] + ie.quat_cov[4]
                                                                        + ie.quat_cov[8], 0.0))
            out.append(self._json(f"{side}/error", doc, ERROR_SCHEMA, e.publish_time_ns))
            j = {"step": e.step, "sample_time_s": t_s, "truth_deg": DEG * jaw}
            for key, v in (("estimate_deg", ie.jaw), ("zoh_deg", ie.zoh_jaw), ("dr_deg", ie.dr_jaw)):
                if v is not None:
                    j[key] = DEG * v
            if ie.jaw is not None and ie.jaw_var is not None:
                sd = 2 * DEG * math.sqrt(max(ie.jaw_var, 0.0))
                j.update(estimate_lo_deg=DEG * ie.jaw - sd, estimate_hi_deg=DEG * ie.jaw + sd)
            out.append(self._json(f"{side}/jaw", j, JAW_SCHEMA, e.publish_time_ns))
        return out
