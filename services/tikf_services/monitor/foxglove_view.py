"""What the monitor sees, as Foxglove's well-known messages (encoded with the official SDK, ``foxglove-sdk``).

:class:`FoxgloveView` turns decoded wire messages into :class:`Out` items — a topic, a Foxglove schema, a message
encoding and the encoded bytes — that the recorder writes into the MCAP file beside the tikf messages, and that the
live Foxglove WebSocket server (:mod:`foxglove_live`) sends. Topics, all in frame :data:`FRAME`, in **metres** (the
wire's unit, and JIGSAWS'; Foxglove's too), stamped with the wire message's ``publish_time_ns`` (wall clock):

- ``/tikf/<session>/truth/pose`` — ``foxglove.PoseInFrame``: where the instrument actually is (its position and,
  from the PSM's rotation matrix, its orientation);
- ``/tikf/<session>/estimate/pose`` and ``/tikf/<session>/zoh/pose`` — ``foxglove.PoseInFrame``: the estimator's
  ``now`` and the newest sample as a display without estimator would show it (position only: identity rotation);
- ``/tikf/<session>/estimate/odometry`` — ``foxglove.Odometry``: the estimate with its covariance
  (``pose_covariance``, 6×6 row-major over x, y, z, roll, pitch, yaw: the per-axis variance in m² on the first
  three diagonal entries, the rotational part unknown, 0);
- ``/tikf/<session>/tf`` — ``foxglove.FrameTransforms``: frames ``instrument`` (truth), ``estimate`` and ``zoh``
  below :data:`FRAME`;
- ``/tikf/<session>/log`` — ``foxglove.Log``: trial start and end, STALE alarm raised and cleared, a service's
  liveliness lost and back;
- ``/tikf/<session>/error`` — ``tikf.Error`` (JSON): per tick, the distance of the estimate and of zoh from the
  truth, in millimetres, and the estimate's 2σ radius.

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

FRAME = "world"  # the frame of the recorded kinematics (JIGSAWS: the robot's; synthetic: the generator's)
MAX_PENDING_TICKS = 4096
ARM_BLOCK = {"left": 0, "right": 19}  # start of an arm's 19 columns in the 38 PSM values (position, rotation, …)

ERROR_SCHEMA = {
    "title": "tikf.Error", "type": "object",
    "description": "distance from the truth at one tick, millimetres",
    "properties": {
        "step": {"type": "integer", "description": "the tick (sample index)"},
        "sample_time_s": {"type": "number", "description": "the tick's time in the trial, seconds"},
        "estimate_mm": {"type": "number", "description": "|estimate - truth|, mm"},
        "zoh_mm": {"type": "number", "description": "|zoh - truth|, mm (no estimator)"},
        "estimate_2sigma_mm": {"type": "number", "description": "2 sqrt(trace of the estimate's covariance), mm"},
        "age_ms": {"type": "number", "description": "age of the newest measurement at this tick, ms"},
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
    that is not near a rotation (non-finite, or a determinant off 1 by more than 0.1)."""
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = (float(v) for v in rot)
    det = m00 * (m11 * m22 - m12 * m21) - m01 * (m10 * m22 - m12 * m20) + m02 * (m10 * m21 - m11 * m20)
    if not math.isfinite(det) or abs(det - 1.0) > 0.1:
        return (0.0, 0.0, 0.0, 1.0)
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
        return (0.0, 0.0, 0.0, 1.0)
    n = math.sqrt(sum(c * c for c in q))
    if not n > 1e-9:
        return (0.0, 0.0, 0.0, 1.0)
    return tuple(c / n for c in q)


def _stamp(ns: int) -> fm.Timestamp:
    return fm.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _pose(xyz, q=(0.0, 0.0, 0.0, 1.0)) -> fm.Pose:
    return fm.Pose(position=fm.Vector3(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
                   orientation=fm.Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))


def _transform(ns: int, child: str, xyz, q=(0.0, 0.0, 0.0, 1.0)) -> fm.FrameTransform:
    return fm.FrameTransform(timestamp=_stamp(ns), parent_frame_id=FRAME, child_frame_id=child,
                             translation=fm.Vector3(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
                             rotation=fm.Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))


def _dist_mm(a, b) -> float:
    return 1000.0 * math.sqrt(sum((float(x) - float(y)) ** 2 for x, y in zip(a, b, strict=True)))


class FoxgloveView:
    """Foxglove messages from one session's decoded wire messages (not thread-safe: the monitor calls it under its
    lock). :meth:`on` takes any wire message and gives the :class:`Out` items it makes (often none)."""

    def __init__(self, session: str, max_pending_ticks: int = MAX_PENDING_TICKS):
        self.session = session
        self.max_pending_ticks = max_pending_ticks
        self.block = ARM_BLOCK["right"]
        self.trial: tuple[str, int] | None = None
        self.stale = False
        self.truths: OrderedDict[int, tuple[float, ...]] = OrderedDict()  # step -> truth position (m)
        self.estimates: OrderedDict[int, wire.Estimate] = OrderedDict()  # step -> estimate waiting for its truth
        self.schemas: dict[type, Schema] = {}
        self.dropped_pending = 0  # ticks whose counterpart never came within the bound

    # --- encoding ------------------------------------------------------------------------------------
    def _out(self, name: str, msg, publish_ns: int) -> Out:
        cls = type(msg)
        schema = self.schemas.get(cls)
        if schema is None:
            schema = self.schemas[cls] = cls.get_schema()
        return Out(topic(self.session, name), schema, "protobuf", msg.encode(), publish_ns)

    def _log(self, level, text: str, ns: int) -> Out:
        return self._out("log", fm.Log(timestamp=_stamp(ns), level=level, message=text, name="tikf monitor"), ns)

    def _pose_out(self, name: str, ns: int, xyz, q=(0.0, 0.0, 0.0, 1.0)) -> Out:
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
            self.block = ARM_BLOCK[m.arm]
            self.truths.clear()
            self.estimates.clear()
            return [self._log(fm.LogLevel.Info, f"trial {m.trial} run {m.run} starts: {m.n_samples} samples at "
                              f"{m.rate_hz:g} Hz, {m.arm} arm, source {m.source or '-'}", ns)]
        return [self._log(fm.LogLevel.Info, f"trial {m.trial} run {m.run} ends", ns)]

    def on_truth(self, m: wire.Truth) -> list[Out]:
        b, ns = self.block, m.publish_time_ns
        xyz, q = m.psm[b:b + 3], quaternion(m.psm[b + 3:b + 12])
        out = [self._pose_out("truth", ns, xyz, q),
               self._out("tf", fm.FrameTransforms(transforms=[_transform(ns, "instrument", xyz, q)]), ns)]
        est = self.estimates.pop(m.seq, None)
        if est is not None:
            out.append(self._error(est, xyz))
        else:
            self._remember(self.truths, m.seq, tuple(xyz))
        return out

    def on_estimate(self, e: wire.Estimate) -> list[Out]:
        ns = e.publish_time_ns
        cov = [0.0] * 36
        for i in range(3):
            cov[7 * i] = float(e.var[i])
        out = [self._pose_out("estimate", ns, e.pos), self._pose_out("zoh", ns, e.zoh_pos),
               self._out("estimate/odometry", fm.Odometry(timestamp=_stamp(ns), frame_id=FRAME,
                                                          body_frame_id="estimate", pose=_pose(e.pos),
                                                          pose_covariance=cov), ns),
               self._out("tf", fm.FrameTransforms(transforms=[_transform(ns, "estimate", e.pos),
                                                              _transform(ns, "zoh", e.zoh_pos)]), ns)]
        stale = bool(e.flags & wire.STALE)
        if stale != self.stale:
            self.stale = stale
            out.append(self._log(fm.LogLevel.Warning, f"STALE alarm at tick {e.step}: the newest measurement is "
                                 f"{e.age_ms:.0f} ms old", ns) if stale else
                       self._log(fm.LogLevel.Info, f"STALE alarm cleared at tick {e.step}", ns))
        truth = self.truths.pop(e.step, None)
        if truth is not None:
            out.append(self._error(e, truth))
        else:
            self._remember(self.estimates, e.step, e)
        return out

    def on_alive(self, service: str, alive: bool, now_ns: int) -> list[Out]:
        """A service's liveliness token appeared (``alive``) or went away."""
        if alive:
            return [self._log(fm.LogLevel.Info, f"service {service} is alive", now_ns)]
        return [self._log(fm.LogLevel.Error, f"service {service} lost its liveliness", now_ns)]

    # --- the error ---------------------------------------------------------------------------------------
    def _remember(self, pending: OrderedDict, step: int, value) -> None:
        if step in pending:
            return  # the first one wins, as in the monitor's score
        pending[step] = value
        while len(pending) > self.max_pending_ticks:
            pending.popitem(last=False)
            self.dropped_pending += 1

    def _error(self, e: wire.Estimate, truth) -> Out:
        doc = {"step": e.step, "sample_time_s": e.sample_time_ns / 1e9, "estimate_mm": _dist_mm(e.pos, truth),
               "zoh_mm": _dist_mm(e.zoh_pos, truth),
               "estimate_2sigma_mm": 2000.0 * math.sqrt(max(sum(float(v) for v in e.var), 0.0)),
               "age_ms": float(e.age_ms)}
        schema = self.schemas.get(dict)
        if schema is None:
            schema = self.schemas[dict] = Schema(name="tikf.Error", encoding="jsonschema",
                                                 data=json.dumps(ERROR_SCHEMA).encode())
        return Out(topic(self.session, "error"), schema, "json", json.dumps(doc, allow_nan=False).encode(),
                   e.publish_time_ns)
