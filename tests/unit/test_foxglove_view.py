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


def psm_with(xyz, rot, arm="right") -> list[float]:
    vals = [0.0] * 38
    b = 19 if arm == "right" else 0
    vals[b:b + 3] = xyz
    vals[b + 3:b + 12] = list(np.asarray(rot).reshape(9))
    return vals


def truth(k, xyz, rot=None, arm="right") -> wire.Truth:
    p = psm_with(xyz, np.eye(3) if rot is None else rot, arm)
    return wire.Truth(session=S, seq=k, command_seq=k, sample_time_ns=k * 10 * MS, publish_time_ns=T0 + k * 10 * MS,
                      psm=p, psm_commanded=p)


def est(k, pos, zoh, var=(1e-8, 4e-8, 9e-8), flags=0, age_ms=12.0) -> wire.Estimate:
    return wire.Estimate(session=S, seq=k, step=k, sample_time_ns=k * 10 * MS, publish_time_ns=T0 + k * 10 * MS + 5,
                         filter="tikf", pos=list(pos), var=list(var), commanded_pos=list(pos),
                         commanded_var=list(var), zoh_pos=list(zoh), dr_pos=list(zoh), age_ms=age_ms, flags=flags)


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


def test_truth_and_estimate_become_poses_odometry_transforms_and_the_error():
    """A truth gives its pose (position in metres, orientation from the PSM rotation) and transform; the estimate of
    the same tick gives the estimate and zoh poses, odometry with the variance on the covariance's diagonal, their
    transforms, and the error in mm — whichever of the two comes first; the left arm reads the left block."""
    for arm in ("right", "left"):
        for truth_first in (True, False):
            view = FoxgloveView(S)
            view.on(start(arm), T0)
            rot = Rotation.from_euler("xyz", [10, -20, 30], degrees=True)
            t, e = truth(3, [0.1, 0.02, -0.05], rot.as_matrix(), arm), est(3, [0.103, 0.02, -0.05], [0.1, 0.01, -0.05])
            first, second = (t, e) if truth_first else (e, t)
            outs = by_topic(view.on(first, T0) + view.on(second, T0))
            assert set(outs) >= {"truth/pose", "estimate/pose", "zoh/pose", "estimate/odometry", "tf", "error"}
            tp = decode(outs["truth/pose"])
            assert outs["truth/pose"].schema.name == "foxglove.PoseInFrame" and tp.frame_id == "world"
            assert (tp.pose.position.x, tp.pose.position.y, tp.pose.position.z) == (0.1, 0.02, -0.05)
            q = tp.pose.orientation
            ref = rot.as_quat()
            assert min(np.abs(np.array([q.x, q.y, q.z, q.w]) - s * ref).max() for s in (1, -1)) < 1e-9
            assert (tp.timestamp.seconds * 10**9 + tp.timestamp.nanos) == t.publish_time_ns
            zp = decode(outs["zoh/pose"])
            assert (zp.pose.position.x, zp.pose.position.y) == (0.1, 0.01) and zp.pose.orientation.w == 1
            od = decode(outs["estimate/odometry"])
            assert outs["estimate/odometry"].schema.name == "foxglove.Odometry"
            cov = np.array(od.pose_covariance).reshape(6, 6)
            assert np.array_equal(np.diag(cov)[:3], [1e-8, 4e-8, 9e-8]) and np.count_nonzero(cov) == 3
            err = decode(outs["error"])
            assert err["step"] == 3 and err["estimate_mm"] == pytest.approx(3.0)
            assert err["zoh_mm"] == pytest.approx(10.0)
            assert err["estimate_2sigma_mm"] == pytest.approx(2000 * math.sqrt(14e-8))


def test_transforms_name_each_frame_below_world():
    """The transforms of a tick put frames instrument, estimate and zoh below world at their positions."""
    view = FoxgloveView(S)
    tfs = [decode(o) for o in view.on(truth(0, [0.1, 0.2, 0.3]), T0) + view.on(est(0, [0.1, 0.2, 0.31],
                                                                                      [0.0, 0.2, 0.3]), T0)
           if o.topic.endswith("/tf")]
    frames = {t.child_frame_id: (t.parent_frame_id, t.translation.x, t.translation.z) for m in tfs
              for t in m.transforms}
    assert frames == {"instrument": ("world", 0.1, 0.3), "estimate": ("world", 0.1, 0.31), "zoh": ("world", 0.0, 0.3)}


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
    its panels a 3D view, the log and four plots, each panel of the tree configured."""
    text = (ROOT / "deploy" / "foxglove-layout.json").read_text()
    assert text == layout_json("demo")
    doc = json.loads(text)

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(doc["layout"])) == sorted(doc["configById"])
    assert sorted(p.split("!")[0] for p in doc["configById"]) == ["3D", "Plot", "Plot", "Plot", "Plot", "RosOut"]
