"""The wire schema: every message round-trips, and every kind of bad payload is refused by reason."""

from __future__ import annotations

import math
import time

import msgpack
import pytest

from tikf_services import wire

NOW = time.time_ns()
Q = [0.5, 0.5, -0.5, 0.5]  # a unit quaternion (w, x, y, z)
RIGHT = wire.InstrumentEstimate(pos=[0.1, 0.2, 0.3], var=[1e-9] * 3, commanded_pos=[0.1, 0.2, 0.4],
                                commanded_var=[2e-9] * 3, zoh_pos=[0.0] * 3, dr_pos=[0.1] * 3, quat=Q,
                                quat_cov=[1e-5, 0, 0, 0, 1e-5, 0, 0, 0, 1e-5], commanded_quat=[1.0, 0.0, 0.0, 0.0],
                                commanded_quat_cov=[2e-5, 0, 0, 0, 2e-5, 0, 0, 0, 2e-5], zoh_quat=Q, dr_quat=Q,
                                jaw=0.3, jaw_var=1e-4, commanded_jaw=0.35, commanded_jaw_var=2e-4, zoh_jaw=0.2,
                                dr_jaw=0.25).model_dump()
LEFT = wire.InstrumentEstimate(pos=[-0.1, 0.2, 0.3], var=[1e-9] * 3, commanded_pos=[-0.1, 0.2, 0.4],
                               commanded_var=[2e-9] * 3, zoh_pos=[0.0] * 3, dr_pos=[0.1] * 3).model_dump()  # no maps
GOOD = {
    wire.MtmSample: dict(session="s1", seq=3, sample_time_ns=100, publish_time_ns=NOW, mtm=[0.1] * 38),
    wire.PsmSample: dict(session="s1", seq=3, command_seq=2, sample_time_ns=100, publish_time_ns=NOW,
                         psm=[0.1] * 38, injected_delay_ns=5_000_000),
    wire.Truth: dict(session="s1", seq=3, command_seq=2, sample_time_ns=100, publish_time_ns=NOW, psm=[0.1] * 38,
                     psm_commanded=[0.2] * 38),
    wire.Estimate: dict(session="s1", seq=1, step=3, sample_time_ns=100, publish_time_ns=NOW, filter="tikf",
                        instruments={"right": RIGHT, "left": LEFT}, age_ms=33.3, flags=wire.STALE),
    wire.GivenEstimate: dict(session="s1", seq=1, step=3, sample_time_ns=100, publish_time_ns=NOW, estimator="cv",
                             instruments={"right": {"pos": [0.1, 0.2, 0.3], "var": [1e-9] * 3, "quat": Q},
                                          "left": {"pos": [0.0] * 3}}, flags=wire.STALE | wire.FAILED,
                             compute_ns=1234),
    wire.TrialControl: dict(session="s1", event="start", trial="Synthetic_S001", rate_hz=30.0, n_samples=10,
                            start_time_ns=NOW, publish_time_ns=NOW, initial_mtm=[0.0] * 38, initial_psm=[0.0] * 38),
    wire.ServiceStats: dict(session="s1", service="monitor", pid=12, publish_time_ns=NOW, counters={"a": 1},
                            gauges={"b": 0.5}),
    wire.ShaperSet: dict(session="s1", condition={"delay_ms": 10}, publish_time_ns=NOW),
}


@pytest.mark.parametrize("cls", wire.MESSAGES)
def test_round_trip(cls):
    """Each message encodes to msgpack with the schema version and decodes to an equal message."""
    msg = cls(**GOOD[cls])
    raw = wire.encode(msg)
    assert msgpack.unpackb(raw)["v"] == wire.VERSION
    assert wire.decode(cls, raw) == msg


def _bad(cls, **change):
    doc = cls(**GOOD[cls]).model_dump()
    doc.update(change)
    return msgpack.packb(doc)


@pytest.mark.parametrize("payload, reason", [
    (b"\xc1\xff garbage", "not_msgpack"),
    (b"", "not_msgpack"),
    (msgpack.packb([1, 2, 3]), "not_a_map"),
    (_bad(wire.PsmSample, v=1), "version"),
    (_bad(wire.PsmSample, extra=1), "schema"),
    (msgpack.packb({"v": wire.VERSION, "session": "s1"}), "schema"),
    (_bad(wire.PsmSample, psm=[math.nan] * 38), "non_finite"),
    (_bad(wire.PsmSample, psm=[math.inf] * 38), "non_finite"),
    (_bad(wire.PsmSample, psm=[0.0] * 37), "schema"),
    (_bad(wire.PsmSample, publish_time_ns=12), "timestamp"),
    (_bad(wire.PsmSample, sample_time_ns=-1), "timestamp"),
    (_bad(wire.PsmSample, seq=-4), "schema"),
    (_bad(wire.PsmSample, seq="7"), "schema"),
    (_bad(wire.PsmSample, session="other"), "session"),
    (b"\x00" * (wire.MAX_PAYLOAD_BYTES + 1), "too_large"),
])
def test_bad_payloads_are_refused_by_reason(payload, reason):
    """Garbage, another version, missing or extra fields, NaN/inf, absurd timestamps, another session: a
    WireError with the reason a service counts."""
    with pytest.raises(wire.WireError) as e:
        wire.decode(wire.PsmSample, payload, session="s1")
    assert e.value.reason == reason


def test_keys():
    """Key expressions are tikf/<session>/<stream>."""
    assert wire.key("or3", wire.PSM_NET) == "tikf/or3/psm/net"


@pytest.mark.parametrize("cls", [wire.Estimate, wire.PsmSample, wire.Truth])
def test_encode_fields_gives_the_model_s_bytes(cls):
    """The real-time loops' fast encoder writes exactly the bytes of ``encode(cls(...))`` (defaults filled in),
    which decode to the same message."""
    fields = {k: v for k, v in GOOD[cls].items() if k != "session"}
    fast = wire.encode_fields(cls, "s1", **fields)
    assert fast == wire.encode(cls(session="s1", **fields))
    assert wire.decode(cls, fast, "s1") == cls(session="s1", **fields)
    if cls is wire.PsmSample:  # a field left out takes its default
        del fields["injected_delay_ns"]
        assert wire.decode(cls, wire.encode_fields(cls, "s1", **fields)).injected_delay_ns == 0


def _estimate(**instruments) -> bytes:
    doc = wire.Estimate(**GOOD[wire.Estimate]).model_dump()
    doc["instruments"] = instruments
    return msgpack.packb(doc)


@pytest.mark.parametrize("instruments, reason", [
    ({"right": {**RIGHT, "quat": [2.0, 0.0, 0.0, 0.0]}}, "rotation"),
    ({"right": {**RIGHT, "zoh_quat": [0.0, 0.0, 0.0, 0.0]}}, "rotation"),
    ({"right": {**RIGHT, "commanded_quat": [0.7, 0.7, 0.0, 0.0]}}, "rotation"),
    ({"right": {**RIGHT, "dr_quat": [math.nan, 0.0, 0.0, 0.0]}}, "non_finite"),
    ({"right": {**RIGHT, "jaw_var": math.inf}}, "non_finite"),
    ({"right": {**RIGHT, "quat": Q[:3]}}, "schema"),
    ({"right": {**RIGHT, "quat_cov": [0.0] * 8}}, "schema"),
    ({"middle": RIGHT}, "schema"),
    ({}, "schema"),
    ({"right": {k: v for k, v in RIGHT.items() if k != "pos"}}, "schema"),
])
def test_estimates_are_refused_by_reason(instruments, reason):
    """An Estimate v3 whose quaternion is not of unit norm is refused as ``rotation``; NaN/inf as ``non_finite``;
    a quaternion or covariance of the wrong length, an instrument that is neither right nor left, none at all or a
    missing position as ``schema``."""
    with pytest.raises(wire.WireError) as e:
        wire.decode(wire.Estimate, _estimate(**instruments), session="s1")
    assert e.value.reason == reason, e.value


def test_estimates_carry_one_or_both_instruments_and_trials_name_them():
    """An Estimate holds the right or the left instrument or both, each with or without its orientation and jaw;
    a unit quaternion within the tolerance passes; a trial announces ``both`` by default, ``left``/``right`` when
    asked, and nothing else."""
    for ins in ({"right": RIGHT}, {"left": LEFT}, {"right": RIGHT, "left": LEFT}):
        assert set(wire.decode(wire.Estimate, _estimate(**ins), "s1").instruments) == set(ins)
    near = [x * (1 + 0.5 * wire.QUAT_NORM_TOL) for x in Q]
    assert wire.decode(wire.Estimate, _estimate(right={**RIGHT, "quat": near}), "s1").instruments["right"].quat == near
    e = wire.decode(wire.Estimate, _estimate(left=LEFT), "s1").instruments["left"]
    assert e.quat is None and e.jaw is None and e.dr_pos == [0.1] * 3
    assert wire.TrialControl(**GOOD[wire.TrialControl]).arm == "both"
    doc = wire.TrialControl(**GOOD[wire.TrialControl]).model_dump()
    for arm in ("left", "right"):
        assert wire.decode(wire.TrialControl, msgpack.packb({**doc, "arm": arm}), "s1").arm == arm
    with pytest.raises(wire.WireError) as err:
        wire.decode(wire.TrialControl, msgpack.packb({**doc, "arm": "middle"}), "s1")
    assert err.value.reason == "schema"


def test_a_given_estimate_names_its_estimator_and_refuses_a_bad_name_or_quaternion():
    """A GivenEstimate's estimator is a name (letters, digits, _), its quaternion a unit one (reason ``rotation``)."""
    good = GOOD[wire.GivenEstimate]
    assert wire.decode(wire.GivenEstimate, wire.encode(wire.GivenEstimate(**good))).estimator == "cv"
    for bad, reason in (({**good, "estimator": "a b"}, "schema"),
                        ({**good, "instruments": {"right": {"pos": [0.0] * 3, "quat": [1.0, 1.0, 0.0, 0.0]}}},
                         "rotation")):
        doc = {"v": wire.VERSION, **bad}
        with pytest.raises(wire.WireError) as e:
            wire.decode(wire.GivenEstimate, msgpack.packb(doc))
        assert e.value.reason == reason
