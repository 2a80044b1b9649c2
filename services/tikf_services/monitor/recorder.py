"""Recording the wire to MCAP, replaying a recording onto the wire, and reporting from a recording.

Each wire message is recorded as JSON on the topic of its key expression (``tikf/<session>/<stream>``), on a
channel whose schema is the pydantic model's JSON Schema (``jsonschema`` / ``json``: Foxglove reads it), with
log time = receive time and publish time = the message's ``publish_time_ns``. Beside them the monitor writes
Foxglove's well-known messages (:mod:`foxglove_view`: poses, transforms, logs, errors) on topics that begin with
``/``, which reading back passes over (they are views of the tikf messages). Payloads that do not decode are
counted in ``recorder.counters`` (``skipped_<reason>``) and never written. :func:`report_from_recording` feeds a
recording through :class:`MonitorCore` in log-time order: the figures the live monitor computed.
"""

from __future__ import annotations

import heapq
import json
import logging
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from functools import cache

from pydantic import ValidationError

from tikf.recording import Reading, Recorder, read
from tikf_services import wire

log = logging.getLogger("tikf.recorder")

REORDER_WINDOW_NS = 1_000_000_000  # messages are written in receive order, give or take threads: 1 s is plenty
MAX_TRIAL_SHIFTS = 1024  # a replay remembers the start-time shift of this many trials (the newest)


def split_key(key: str) -> tuple[str, str] | None:
    """``tikf/<session>/<stream>`` → (session, stream), or None for another key."""
    parts = str(key).split("/", 2)
    if len(parts) != 3 or parts[0] != wire.PREFIX or not parts[1] or not parts[2]:
        return None
    return parts[1], parts[2]


def model_for(stream: str):
    """The wire model of a stream (``psm/raw``, ``mtm/net``, ``estimate/given``, ``stats/<service>``, …), or None."""
    try:
        return wire.message_of(stream)
    except KeyError:
        return None


@cache
def json_schema(model) -> dict:
    """The model's JSON Schema (an object schema, as Foxglove needs), computed once."""
    return model.model_json_schema()


def schema_name(model) -> str:
    return f"tikf.{model.__name__}"


# --- recording ---------------------------------------------------------------------------------------
def record_message(recorder: Recorder, key: str, msg, recv_ns: int) -> bool:
    """Write an already decoded wire message on topic ``key``; False (counted, logged) when it cannot be."""
    model = type(msg)
    try:
        cid = recorder.channel(str(key), schema_name(model), json_schema(model))
        return recorder.write_json(cid, msg.model_dump_json().encode(), recv_ns, msg.publish_time_ns,
                                   getattr(msg, "seq", 0))
    except ValueError as e:  # too many topics, or a document that is not plain JSON
        recorder.counters["skipped_unwritable"] += 1
        log.warning("recording %s: skipped a message on %s: %s", recorder.path, key, e)
    except OSError:  # counted and logged by the recorder, which stops there (its file stays readable)
        pass
    return False


def record_foxglove(recorder: Recorder, out, recv_ns: int) -> bool:
    """Write one :class:`foxglove_view.Out` (a Foxglove message, already encoded); False when it cannot be."""
    try:
        cid = recorder.raw_channel(out.topic, out.schema.name, out.schema.encoding, out.schema.data,
                                   out.message_encoding)
        return recorder.write_data(cid, out.data, recv_ns, out.publish_time_ns)
    except ValueError as e:  # too many topics
        recorder.counters["skipped_unwritable"] += 1
        log.warning("recording %s: skipped a message on %s: %s", recorder.path, out.topic, e)
    except OSError:  # counted and logged by the recorder, which stops there
        pass
    return False


def record_sample(recorder: Recorder, key: str, payload_bytes: bytes, recv_ns: int) -> bool:
    """Decode ``payload_bytes`` as the wire message of ``key``'s stream (of ``key``'s session) and record it;
    a bad payload or an unknown key is counted as ``skipped_<reason>`` and skipped (never written, never raised)."""
    where = split_key(key)
    model = model_for(where[1]) if where else None
    if model is None:
        recorder.counters["skipped_unknown_key"] += 1
        return False
    try:
        msg = wire.decode(model, bytes(payload_bytes), where[0])
    except wire.WireError as e:
        recorder.counters[f"skipped_{e.reason}"] += 1
        return False
    return record_message(recorder, key, msg, recv_ns)


# --- reading back --------------------------------------------------------------------------------------
def messages(path, skipped: Counter | None = None, reading: list | None = None) -> Iterator[tuple[str, object, int]]:
    """``(topic, wire message, log_time_ns)`` of a recording in file order; documents that are not valid wire
    messages (or on unknown topics) are counted in ``skipped`` and left out. ``reading``, when given, receives the
    underlying :class:`Reading` (for its ``truncated`` flag)."""
    rd: Reading = read(path)
    if reading is not None:
        reading.append(rd)
    skipped = Counter() if skipped is None else skipped
    for topic, doc, log_ns, _pub_ns in rd:
        where = split_key(topic)
        model = model_for(where[1]) if where else None
        if model is None or not isinstance(doc, dict):
            skipped["unknown_topic" if model is None else "not_an_object"] += 1
            continue
        try:
            msg = model.model_validate_json(json.dumps(doc, allow_nan=False))
        except ValidationError:
            skipped["invalid"] += 1
            continue
        yield topic, msg, log_ns


def in_log_time_order(items: Iterable[tuple], window_ns: int = REORDER_WINDOW_NS) -> Iterator[tuple]:
    """``(topic, msg, log_time_ns)`` items sorted by log time (ties in file order), holding at most ``window_ns``
    of them: a recording is written in receive order, nearly sorted already."""
    heap: list = []
    n = 0
    newest = None
    for item in items:
        t = item[2]
        newest = t if newest is None else max(newest, t)
        heapq.heappush(heap, (t, n, item))
        n += 1
        while heap and heap[0][0] <= newest - window_ns:
            yield heapq.heappop(heap)[2]
    while heap:
        yield heapq.heappop(heap)[2]


# --- replay ----------------------------------------------------------------------------------------------
def _retimed(msg, shift_ns: int, start_shift_ns: int, session: str | None):
    """``msg`` with its publish time moved by ``shift_ns``, a trial's start time by ``start_shift_ns``."""
    doc = msg.model_dump()
    for f, shift in (("publish_time_ns", shift_ns), ("start_time_ns", start_shift_ns)):
        if f in doc and shift:
            doc[f] = min(max(doc[f] + shift, wire.MIN_WALL_NS), wire.MAX_WALL_NS)
    if session is not None:
        doc["session"] = session
    return type(msg).model_validate(doc)


class _TrialShifts:
    """One start-time shift per trial of a replay — the one of its first announcement — so that every repeat of
    the announcement (and its end) names the same start, and a receiver keeps taking it for the same trial."""

    def __init__(self):
        self.shifts: dict[tuple, int] = {}

    def of(self, session: str, msg, shift_ns: int) -> int:
        key = (session, msg.trial, msg.run, msg.start_time_ns)
        if key not in self.shifts:
            if len(self.shifts) >= MAX_TRIAL_SHIFTS:
                self.shifts.pop(next(iter(self.shifts)))
            self.shifts[key] = shift_ns
        return self.shifts[key]


def replay(path, session: str | None, publisher_factory: Callable[[str], object], speed: float = 1.0,
           clock: Callable[[], int] = time.monotonic_ns, sleep: Callable[[float], None] = time.sleep,
           should_stop: Callable[[], bool] | None = None, retime: bool = True,
           wall: Callable[[], int] = time.time_ns) -> dict:
    """Republish a recording's messages, re-encoded with :func:`wire.encode`, on their keys under ``session``
    (None: the recorded session), in log-time order at real time × ``speed`` (0: as fast as possible).

    ``publisher_factory(key)`` gives an object with ``put(bytes)`` (called once per key). With ``retime`` each
    message's ``publish_time_ns`` is moved by (wall time at sending − recorded receive time), so a receiver sees each
    message exactly as old as the recorder did, and a trial's ``start_time_ns`` by the shift of its first
    announcement, the same in all of them: one trial stays one trial, its clock where its samples are. Returns
    counts: ``published``, ``by_topic``, ``skipped``, ``truncated``, ``stopped``."""
    if speed < 0:
        raise ValueError("speed must be ≥ 0")
    pubs: dict[str, object] = {}
    by_topic: Counter = Counter()
    skipped: Counter = Counter()
    reading: list = []
    t0 = first = None
    stopped = False
    trials = _TrialShifts()
    for topic, msg, log_ns in in_log_time_order(messages(path, skipped, reading)):
        if first is None:
            t0, first = clock(), log_ns
        if speed > 0:
            due = t0 + int((log_ns - first) / speed)
            while (left := due - clock()) > 20_000:  # sleeping for less than 20 µs is not worth it
                if should_stop is not None and should_stop():
                    break
                sleep(min(left / 1e9, 0.1))
        if should_stop is not None and should_stop():
            stopped = True
            break
        orig_session, stream = split_key(topic)
        out_key = wire.key(session or orig_session, stream)
        shift = wall() - log_ns if retime else 0
        start_shift = trials.of(orig_session, msg, shift) if retime and isinstance(msg, wire.TrialControl) else 0
        try:
            out = _retimed(msg, shift, start_shift, session)
        except ValidationError:
            skipped["unretimable"] += 1
            continue
        pub = pubs.get(out_key)
        if pub is None:
            pub = pubs[out_key] = publisher_factory(out_key)
        pub.put(wire.encode(out))
        by_topic[out_key] += 1
    return {"published": sum(by_topic.values()), "by_topic": dict(by_topic), "skipped": dict(skipped),
            "truncated": bool(reading and reading[0].truncated), "stopped": stopped}


# --- report ----------------------------------------------------------------------------------------------
def _feed(core, stream: str, msg, recv_ns: int) -> None:
    if stream == wire.TRUTH:
        core.on_truth(msg, recv_ns)
    elif stream == wire.PSM_NET:
        core.on_net_psm(msg, recv_ns)
    elif stream == wire.MTM_NET:
        core.on_net_mtm(msg, recv_ns)
    elif stream == wire.ESTIMATE:
        core.on_estimate(msg, recv_ns)
    elif stream == wire.GIVEN_ESTIMATE:
        core.on_given(msg, recv_ns)
    elif stream == wire.CONTROL:
        core.on_control(msg, recv_ns)
    elif stream.startswith(f"{wire.STATS}/"):
        core.on_stats(msg, recv_ns)
    # mtm/raw, psm/raw and shaper/set are recorded but the monitor computes nothing from them


def reports_from_recording(path, window_s: float = 5.0, expect_services=None, grace_s: float = 1.0,
                           session: str | None = None, info: dict | None = None, limits=None) -> list[dict]:
    """Every trial report the monitor would write for the recording (the last one as it stands when the recording
    ends before its report was due); one idle report when there was no trial. ``limits``: the monitor's
    :class:`MonitorLimits` (default: its defaults). ``info``, when given, receives ``messages``, ``skipped`` and
    ``truncated``."""
    from tikf_services.monitor.core import EXPECT, MonitorCore

    core = MonitorCore(window_s, EXPECT if expect_services is None else expect_services, settle_s=max(grace_s, 0.5),
                       limits=limits)
    grace_ns = int(grace_s * 1e9)
    out: list[dict] = []
    skipped: Counter = Counter()
    reading: list = []
    n = last = 0
    for topic, msg, log_ns in in_log_time_order(messages(path, skipped, reading)):
        sess, stream = split_key(topic)
        if session is not None and sess != session:
            continue
        out += core.poll(log_ns, grace_ns)  # what the live monitor's loop would have reported by now
        _feed(core, stream, msg, log_ns)
        n, last = n + 1, log_ns
    out += core.poll(last, grace_ns)  # a report made ready by the last message (a new start)
    if not out or (core.trial is not None and not core.reported):
        out.append(core.report())
    if info is not None:
        info.update(messages=n, skipped=dict(skipped), truncated=bool(reading and reading[0].truncated))
    return out


def report_from_recording(path, **kw) -> dict:
    """The report of the recording's last trial: what the live monitor's ``report.json`` said."""
    return reports_from_recording(path, **kw)[-1]
