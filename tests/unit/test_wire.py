"""The wire schema: every message round-trips, and every kind of bad payload is refused by reason."""

from __future__ import annotations

import math
import time

import msgpack
import pytest

from tikf_services import wire

NOW = time.time_ns()
GOOD = {
    wire.MtmSample: dict(session="s1", seq=3, sample_time_ns=100, publish_time_ns=NOW, mtm=[0.1] * 38),
    wire.PsmSample: dict(session="s1", seq=3, command_seq=2, sample_time_ns=100, publish_time_ns=NOW,
                         psm=[0.1] * 38, injected_delay_ns=5_000_000),
    wire.Truth: dict(session="s1", seq=3, command_seq=2, sample_time_ns=100, publish_time_ns=NOW, psm=[0.1] * 38,
                     psm_commanded=[0.2] * 38),
    wire.Estimate: dict(session="s1", seq=1, step=3, sample_time_ns=100, publish_time_ns=NOW, filter="tikf",
                        pos=[0.1, 0.2, 0.3], var=[1e-9] * 3, commanded_pos=[0.1, 0.2, 0.4], commanded_var=[2e-9] * 3,
                        zoh_pos=[0.0] * 3, dr_pos=[0.1] * 3, age_ms=33.3, flags=wire.STALE),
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
