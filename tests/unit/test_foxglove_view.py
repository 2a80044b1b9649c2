"""The Foxglove view of the wire: quaternions from rotation matrices, poses / odometry / transforms / logs / errors
from truth and estimates, decoded back with the official MCAP protobuf decoder; bounds; the layout file."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from mcap.records import Schema as McapSchema
from mcap_protobuf.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

from tikf_services import wire
from tikf_services.monitor.foxglove_layout import layout_json
from tikf_services.monitor.foxglove_view import FoxgloveView, quaternion

S = "fx"
T0 = 1_700_000_000 * 10**9
MS = 1_000_000
ROOT = Path(__file__).resolve().parents[2]


def decode(out):
    """An Out decoded as a reader of the file would: protobuf with the official decoder, JSON with json."""
    if out.message_encoding == "json":
        return json.loads(out.data)
    schema = McapSchema(id=1, name=out.schema.name, encoding=out.schema.encoding, data=out.schema.data)
    return DecoderFactory().decoder_for("protobuf", schema)(out.data)


def psm_with(xyz, rot, arm="right", jaw=0.3) -> list[float]:
    """38 values: ``arm``'s block at ``xyz`` rotated by ``rot`` with grip ``jaw``; the other arm unrotated."""
    vals = [0.0] * 38
    for b in (0, 19):
        vals[b + 3:b + 12] = np.eye(3).reshape(9).tolist()
    b = 19 if arm == "right" else 0
    vals[b:b + 3] = xyz
    vals[b + 3:b + 12] = list(np.asarray(rot).reshape(9))
    vals[b + 18] = jaw
    return vals


def truth(k, xyz, rot=None, arm="right", jaw=0.3) -> wire.Truth:
    p = psm_with(xyz, np.eye(3) if rot is None else rot, arm, jaw)
    return wire.Truth(session=S, seq=k, command_seq=k, sample_time_ns=k * 10 * MS, publish_time_ns=T0 + k * 10 * MS,
                      psm=p, psm_commanded=p)


def wquat(rot: Rotation) -> list[float]:
    """A scipy rotation as the wire's (w, x, y, z)."""
    x, y, z, w = rot.as_quat()
    return [w, x, y, z]


def instrument(pos, zoh, var=(1e-8, 4e-8, 9e-8), quat=None, quat_cov=None, zoh_quat=None, jaw=None, jaw_var=None,
               zoh_jaw=None, dr_quat=None, dr_jaw=None) -> wire.InstrumentEstimate:
    return wire.InstrumentEstimate(pos=list(pos), var=list(var), commanded_pos=list(pos), commanded_var=list(var),
                                   zoh_pos=list(zoh), dr_pos=list(zoh), quat=quat, quat_cov=quat_cov,
                                   zoh_quat=zoh_quat, dr_quat=dr_quat, jaw=jaw, jaw_var=jaw_var, zoh_jaw=zoh_jaw,
                                   dr_jaw=dr_jaw)


def est(k, pos, zoh, var=(1e-8, 4e-8, 9e-8), flags=0, age_ms=12.0, arm="right", **pose) -> wire.Estimate:
    return wire.Estimate(session=S, seq=k, step=k, sample_time_ns=k * 10 * MS, publish_time_ns=T0 + k * 10 * MS + 5,
                         filter="tikf", instruments={arm: instrument(pos, zoh, var, **pose)}, age_ms=age_ms,
                         flags=flags)


def start(arm="right") -> wire.TrialControl:
    return wire.TrialControl(session=S, event="start", trial="T", rate_hz=100.0, n_samples=100, start_time_ns=T0,
                             publish_time_ns=T0, arm=arm)


def by_topic(outs) -> dict:
    return {o.topic.removeprefix(f"/tikf/{S}/"): o for o in outs}


def test_quaternion_matches_scipy_for_random_rotations():
    """quaternion() of 200 random rotation matrices is scipy's quaternion (up to sign); a degenerate or non-finite
    matrix gives the identity."""
    for r in Rotation.random(200, random_state=7):
        q = np.array(quaternion(r.as_matrix().reshape(9)))
        ref = r.as_quat()  # (x, y, z, w)
        assert min(np.abs(q - ref).max(), np.abs(q + ref).max()) < 1e-9
    assert quaternion([0.0] * 9) == (0.0, 0.0, 0.0, 1.0)
    assert quaternion([math.nan] * 9) == (0.0, 0.0, 0.0, 1.0)


def xyzw(q) -> list[float]:
    return [q.x, q.y, q.z, q.w]


def test_truth_and_estimate_become_poses_odometry_transforms_the_error_and_the_jaw():
    """A truth gives its pose (position in metres, orientation from the PSM rotation) and transform; the estimate of
    the same tick gives the estimate and zoh poses with their quaternions in Foxglove's (x, y, z, w) order, odometry
    with the position variance on the diagonal and the orientation covariance in the rotation block, their transforms,
    the error (mm, and the orientation's geodesic angle in degrees) and the jaw (degrees) — whichever of the two comes
    first; the left instrument reads the left block; without orientation and jaw the poses are unrotated."""
    rot = Rotation.from_euler("xyz", [10, -20, 30], degrees=True)
    off = Rotation.from_rotvec([0.0, 0.0, math.radians(2.0)])
    cov = [1e-4, 1e-5, 0.0, 1e-5, 2e-4, 0.0, 0.0, 0.0, 3e-4]
    pose = dict(quat=wquat(rot * off), quat_cov=cov, zoh_quat=wquat(rot * off * off * off), jaw=0.31, jaw_var=1e-4,
                zoh_jaw=0.2)
    for arm in ("right", "left"):
        for truth_first, with_pose in ((True, True), (False, True), (True, False)):
            view = FoxgloveView(S)
            view.on(start(arm), T0)
            t = truth(3, [0.1, 0.02, -0.05], rot.as_matrix(), arm)
            e = est(3, [0.103, 0.02, -0.05], [0.1, 0.01, -0.05], arm=arm, **(pose if with_pose else {}))
            first, second = (t, e) if truth_first else (e, t)
            outs = by_topic(view.on(first, T0) + view.on(second, T0))
            assert set(outs) == {f"{arm}/{n}" for n in ("truth/pose", "estimate/pose", "zoh/pose", "estimate/odometry",
                                                        "error", "jaw")} | {"tf"}
            tp = decode(outs[f"{arm}/truth/pose"])
            assert outs[f"{arm}/truth/pose"].schema.name == "foxglove.PoseInFrame" and tp.frame_id == "world"
            assert (tp.pose.position.x, tp.pose.position.y, tp.pose.position.z) == (0.1, 0.02, -0.05)
            ref = rot.as_quat()
            assert min(np.abs(np.array(xyzw(tp.pose.orientation)) - s * ref).max() for s in (1, -1)) < 1e-9
            assert (tp.timestamp.seconds * 10**9 + tp.timestamp.nanos) == t.publish_time_ns
            ep, zp = decode(outs[f"{arm}/estimate/pose"]), decode(outs[f"{arm}/zoh/pose"])
            assert (zp.pose.position.x, zp.pose.position.y) == (0.1, 0.01)
            ie = e.instruments[arm]
            if with_pose:
                assert xyzw(ep.pose.orientation) == [*ie.quat[1:], ie.quat[0]]
                assert xyzw(zp.pose.orientation) == [*ie.zoh_quat[1:], ie.zoh_quat[0]]
            else:
                assert xyzw(ep.pose.orientation) == xyzw(zp.pose.orientation) == [0, 0, 0, 1]
            od = decode(outs[f"{arm}/estimate/odometry"])
            assert outs[f"{arm}/estimate/odometry"].schema.name == "foxglove.Odometry"
            assert od.body_frame_id == f"{arm}/estimate" and xyzw(od.pose.orientation) == xyzw(ep.pose.orientation)
            c = np.array(od.pose_covariance).reshape(6, 6)
            assert np.array_equal(np.diag(c)[:3], [1e-8, 4e-8, 9e-8])
            assert np.array_equal(c[3:, 3:].reshape(9), cov if with_pose else [0.0] * 9)
            assert np.count_nonzero(c[:3, 3:]) == np.count_nonzero(c[3:, :3]) == 0
            err = decode(outs[f"{arm}/error"])
            assert err["step"] == 3 and err["estimate_mm"] == pytest.approx(3.0)
            assert err["zoh_mm"] == pytest.approx(10.0)
            assert err["estimate_2sigma_mm"] == pytest.approx(2000 * math.sqrt(14e-8))
            jaw = decode(outs[f"{arm}/jaw"])
            assert jaw["truth_deg"] == pytest.approx(math.degrees(0.3))
            if with_pose:
                assert err["orientation_deg"] == pytest.approx(2.0) and err["zoh_orientation_deg"] == pytest.approx(6.0)
                assert err["orientation_2sigma_deg"] == pytest.approx(2 * math.degrees(math.sqrt(6e-4)))
                assert jaw["estimate_deg"] == pytest.approx(math.degrees(0.31))
                assert jaw["zoh_deg"] == pytest.approx(math.degrees(0.2))
                assert jaw["estimate_hi_deg"] - jaw["estimate_lo_deg"] == pytest.approx(4 * math.degrees(0.01))
            else:
                assert "orientation_deg" not in err and set(jaw) == {"step", "sample_time_s", "truth_deg"}


def test_both_instruments_each_with_its_orientation():
    """A trial of both instruments gives each its truth, estimate and zoh poses (with its own orientation) and its
    odometry; one FrameTransforms per message holds the frames of both; an absurd (finite) position leaves its
    distances out of the error instead of raising."""
    view = FoxgloveView(S)
    view.on(start("both"), T0)
    rr, rl = Rotation.from_euler("z", 30, degrees=True), Rotation.from_euler("x", -45, degrees=True)
    p = psm_with([0.1, 0.0, 0.0], rr.as_matrix(), "right")
    p[3:12] = rl.as_matrix().reshape(9).tolist()
    t = wire.Truth(session=S, seq=0, command_seq=0, sample_time_ns=0, publish_time_ns=T0, psm=p, psm_commanded=p)
    inst = {"right": instrument([0.1, 0.0, 0.0], [0.1, 0.0, 0.0], quat=wquat(rr), zoh_quat=wquat(rr)),
            "left": instrument([1e200, 0.0, 0.0], [0.0] * 3, quat=wquat(rl), zoh_quat=wquat(rl))}
    e = wire.Estimate(session=S, seq=0, step=0, sample_time_ns=0, publish_time_ns=T0, filter="tikf",
                      instruments=inst, age_ms=1.0)
    outs = view.on(t, T0) + view.on(e, T0)
    topics = by_topic(outs)
    for side, r in (("right", rr), ("left", rl)):
        for n in ("truth", "estimate", "zoh"):
            q = np.array(xyzw(decode(topics[f"{side}/{n}/pose"]).pose.orientation))
            assert min(np.abs(q - s * r.as_quat()).max() for s in (1, -1)) < 1e-9, (side, n)
    frames = [[tf.child_frame_id for tf in decode(o).transforms] for o in outs if o.topic.endswith("/tf")]
    assert frames == [["right/instrument", "left/instrument"], ["right/estimate", "right/zoh", "left/estimate",
                                                                 "left/zoh"]]
    err = decode(topics["left/error"])
    assert "estimate_mm" not in err and err["orientation_deg"] == pytest.approx(0.0, abs=1e-6)


def test_transforms_name_each_frame_below_world():
    """The transforms of a tick put each tool's frames <side>/instrument, <side>/estimate and <side>/zoh below world
    at their positions (of the trial's instrument only when its arm names one)."""
    view = FoxgloveView(S)
    view.on(start("right"), T0)
    tfs = [decode(o) for o in view.on(truth(0, [0.1, 0.2, 0.3]), T0) + view.on(est(0, [0.1, 0.2, 0.31],
                                                                                      [0.0, 0.2, 0.3]), T0)
           if o.topic.endswith("/tf")]
    frames = {t.child_frame_id: (t.parent_frame_id, t.translation.x, t.translation.z) for m in tfs
              for t in m.transforms}
    assert frames == {"right/instrument": ("world", 0.1, 0.3), "right/estimate": ("world", 0.1, 0.31),
                      "right/zoh": ("world", 0.0, 0.3)}


def test_logs_for_trial_events_alarms_and_liveliness():
    """A trial's start (once, however often announced) and end, a STALE alarm raised then cleared, and a service
    lost give one foxglove.Log each, at the right level."""
    view = FoxgloveView(S)
    outs = view.on(start(), T0) + view.on(start(), T0)
    for k, flags in enumerate((0, wire.STALE, wire.STALE, 0, 0)):
        outs += view.on(est(k, [0, 0, 0], [0, 0, 0], flags=flags, age_ms=150.0 if flags else 10.0), T0)
    end = wire.TrialControl(session=S, event="end", trial="T", rate_hz=100.0, n_samples=100, start_time_ns=T0,
                            publish_time_ns=T0 + 10**9)
    outs += view.on(end, T0) + view.on_alive("patient-robot", False, T0)
    logs = [decode(o) for o in outs if o.topic.endswith("/log")]
    assert all(o.schema.name == "foxglove.Log" for o in outs if o.topic.endswith("/log"))
    assert [(m.level, m.message.split(" ")[0]) for m in logs] == [(2, "trial"), (3, "STALE"), (2, "STALE"),
                                                                  (2, "trial"), (4, "service")]
    assert "150 ms old" in logs[1].message and "cleared at tick 3" in logs[2].message


def test_pending_ticks_are_bounded():
    """Estimates whose truth never comes are held for at most max_pending_ticks ticks, the oldest dropped and
    counted; a tick's truth that comes after its estimate was dropped gives no error."""
    view = FoxgloveView(S, max_pending_ticks=10)
    for k in range(25):
        view.on(est(k, [0, 0, 0], [0, 0, 0]), T0)
    assert len(view.estimates) == 10 and view.dropped_pending == 15
    assert not [o for o in view.on(truth(0, [0, 0, 0]), T0) if o.topic.endswith("/error")]
    assert [o for o in view.on(truth(24, [0, 0, 0]), T0) if o.topic.endswith("/error")]


def test_the_layout_file_is_the_generated_one():
    """deploy/foxglove-layout.json is what foxglove_layout makes for session demo (regenerate it when this fails),
    its panels a 3D view of both tools' poses (as axes) and odometry, the log and seven plots (x, y, z, position
    error, orientation error, each instrument's jaw), each panel of the tree configured."""
    text = (ROOT / "deploy" / "foxglove-layout.json").read_text()
    assert text == layout_json("demo")
    doc = json.loads(text)

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(doc["layout"])) == sorted(doc["configById"])
    assert sorted(p.split("!")[0] for p in doc["configById"]) == ["3D", *["Plot"] * 7, "RosOut"]
    three_d = doc["configById"]["3D!tikf"]["topics"]
    assert {t: v["type"] for t, v in three_d.items()} == {
        **{f"/tikf/demo/{side}/{n}/pose": "axis" for side in ("right", "left") for n in ("truth", "estimate", "zoh")},
        **{f"/tikf/demo/{side}/estimate/odometry": "arrow" for side in ("right", "left")}}
    titles = {v["title"] for k, v in doc["configById"].items() if k.startswith("Plot!")}
    assert {"orientation error (°)", "right jaw (°)", "left jaw (°)"} <= titles


def test_the_declared_channels_are_every_topic_the_view_makes():
    """FoxgloveView.channels() (what the live server declares before it starts) names every topic a trial of both
    instruments makes, with the same schema and message encoding."""
    view = FoxgloveView(S)
    outs = view.on(start("both"), T0) + view.on_alive("patient-robot", False, T0)
    for k in range(3):
        p = psm_with([0.1, 0.0, 0.0], np.eye(3))
        outs += view.on(wire.Truth(session=S, seq=k, command_seq=k, sample_time_ns=0, publish_time_ns=T0, psm=p,
                                   psm_commanded=p), T0)
        ie = instrument([0.1, 0.0, 0.0], [0.1, 0.0, 0.0], quat=[1.0, 0.0, 0.0, 0.0], jaw=0.1)
        outs += view.on(wire.Estimate(session=S, seq=k, step=k, sample_time_ns=0, publish_time_ns=T0, filter="tikf",
                                      instruments={"right": ie, "left": ie}, age_ms=1.0,
                                      flags=wire.STALE if k == 1 else 0), T0)
    declared = {t: (schema.name, schema.encoding, schema.data, enc) for t, schema, enc in view.channels()}
    made = {o.topic: (o.schema.name, o.schema.encoding, o.schema.data, o.message_encoding) for o in outs}
    assert made == declared
