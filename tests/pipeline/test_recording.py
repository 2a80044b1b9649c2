"""Record and replay: MCAP round trips of every wire message, what survives a kill -9, a monitor that records
under SIGTERM, the report recomputed from a recording, replay, and the `tikf report` command."""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections import Counter

import pytest
from instruments import matrix, orientation, turned
from procs import Pipeline, zenoh_config

from tikf.errors import DataError
from tikf.recording import Recorder, partial_path, read
from tikf_services import wire
from tikf_services.launch import TIKF
from tikf_services.monitor.recorder import messages, record_message, record_sample, replay, report_from_recording

S = "rec"
MS = 1_000_000
T0 = 1_700_000_000 * 10**9


def pos(k: int) -> list[float]:
    return [0.01 * k, -0.002 * k, 0.05]


def row(k: int) -> list[float]:
    """Both arms at tick k: the right at pos(k), the left beside it; rotations (tests/instruments.py), grips."""
    vals = [0.5] * 38
    for b in (0, 19):
        vals[b:b + 3] = [p + (0.0 if b else 0.02) for p in pos(k)]
        vals[b + 3:b + 12] = matrix(orientation(k, b))
        vals[b + 18] = 0.3 * math.sin(k / 7 + b)
    return vals


def psm(k: int, pub: int, session: str = S) -> wire.PsmSample:
    vals = row(k)
    return wire.PsmSample(session=session, seq=k, command_seq=k, sample_time_ns=k * 10 * MS, publish_time_ns=pub,
                          psm=vals)


def truth(k: int, pub: int) -> wire.Truth:
    vals = row(k)
    return wire.Truth(session=S, seq=k, command_seq=k, sample_time_ns=k * 10 * MS, publish_time_ns=pub, psm=vals,
                      psm_commanded=vals)


def mtm(k: int, pub: int, delay_ns: int = 0) -> wire.MtmSample:
    return wire.MtmSample(session=S, seq=k, sample_time_ns=k * 10 * MS, publish_time_ns=pub, mtm=[0.25] * 38,
                          injected_delay_ns=delay_ns)


def est(k: int, pub: int, flags: int = 0, trial: str = "rec-trial") -> wire.Estimate:
    """Tick k's estimate of both instruments: 1 mm off in x, orientation 1.5° off (zoh 4°, dr 3°), jaw 0.01 rad."""
    inst = {}
    for b, side in ((19, "right"), (0, "left")):
        r = row(k)
        p = r[b:b + 3]
        y = [p[0] + 0.001, p[1], p[2]]
        q, jaw = orientation(k, b), r[b + 18]
        cov = [1e-4, 0.0, 0.0, 0.0, 2e-4, 0.0, 0.0, 0.0, 3e-4]
        inst[side] = wire.InstrumentEstimate(pos=y, var=[1e-6] * 3, commanded_pos=y, commanded_var=[1e-6] * 3,
                                             zoh_pos=p, dr_pos=p, quat=turned(q, 1.5), quat_cov=cov,
                                             commanded_quat=turned(q, 1.5), commanded_quat_cov=cov,
                                             zoh_quat=turned(q, 4.0), dr_quat=turned(q, -3.0), jaw=jaw + 0.01,
                                             jaw_var=1e-4, commanded_jaw=jaw + 0.01, commanded_jaw_var=1e-4,
                                             zoh_jaw=jaw - 0.02, dr_jaw=jaw)
    return wire.Estimate(session=S, seq=k, step=k, sample_time_ns=k * 10 * MS, publish_time_ns=pub, filter="tikf",
                         instruments=inst, age_ms=12.5, flags=flags, late_ns=k * 1000, compute_ns=20_000, trial=trial)


def ctl(event: str, n: int, start: int, pub: int) -> wire.TrialControl:
    return wire.TrialControl(session=S, event=event, trial="rec-trial", rate_hz=100.0, n_samples=n,
                             start_time_ns=start, publish_time_ns=pub, seed=7, source="test", run=0,
                             initial_mtm=[0.25] * 38 if event == "start" else [],
                             initial_psm=[0.5] * 38 if event == "start" else [])


def stats(svc: str, pub: int, **counters) -> wire.ServiceStats:
    return wire.ServiceStats(session=S, service=svc, pid=4242, publish_time_ns=pub, counters=counters,
                             gauges={"fit_percent": 97.5})


def shaper_set(pub: int) -> wire.ShaperSet:
    return wire.ShaperSet(session=S, path="backward", condition={"name": "lossy", "delay_ms": 20.0, "loss": 0.1},
                          publish_time_ns=pub)


def one_of_each(t: int = T0) -> list[tuple[str, object]]:
    """(stream, message) for every wire message type on every stream it travels on."""
    return [(wire.CONTROL, ctl("start", 10, t, t)), (wire.PSM_RAW, psm(0, t + 1)), (wire.PSM_NET, psm(0, t + 1)),
            (wire.TRUTH, truth(0, t + 1)),
            (wire.MTM_RAW, mtm(0, t + 2)), (wire.MTM_NET, mtm(0, t + 2, delay_ns=7 * MS)),
            (wire.ESTIMATE, est(0, t + 3, flags=wire.STALE)), (f"{wire.STATS}/network-shaper",
                                                             stats("network-shaper", t + 4, dropped_psm=3)),
            (wire.SHAPER_SET, shaper_set(t + 5)), (wire.CONTROL, ctl("end", 10, t, t + 6))]


# --- files, no Zenoh ---------------------------------------------------------------------------------------
def test_every_message_type_round_trips(tmp_path):
    """Every wire message type, recorded from its msgpack payload, reads back as the same message on its key with
    log time = receive time and publish time = its publish_time_ns, on Foxglove-readable JSON-schema channels;
    bad payloads and unknown keys are counted and never written; the file is <name>.partial until closed."""
    path = tmp_path / "all.mcap"
    sent = one_of_each()
    with Recorder(path) as rec:
        assert rec.file == partial_path(path) and partial_path(path).is_file() and not path.exists()
        for i, (stream, msg) in enumerate(sent):
            assert record_sample(rec, wire.key(S, stream), wire.encode(msg), T0 + 1000 * i)
        assert not record_sample(rec, wire.key(S, wire.PSM_RAW), b"\xc1 garbage", T0)
        assert not record_sample(rec, wire.key(S, wire.ESTIMATE), wire.encode(psm(1, T0)), T0)  # wrong model
        assert not record_sample(rec, wire.key("other", wire.PSM_RAW), wire.encode(psm(1, T0)), T0)  # wrong session
        assert not record_sample(rec, "tikf/rec/unknown", wire.encode(psm(1, T0)), T0)
        assert dict(rec.counters) == {"written": len(sent), "skipped_not_msgpack": 1, "skipped_schema": 1,
                                      "skipped_session": 1, "skipped_unknown_key": 1}
    assert rec.file == path and not partial_path(path).exists()
    got = list(read(path))
    assert [(t, d, lt, pt) for t, d, lt, pt in got] == [
        (wire.key(S, stream), msg.model_dump(mode="json"), T0 + 1000 * i, msg.publish_time_ns)
        for i, (stream, msg) in enumerate(sent)]
    assert [(t, m) for t, m, _ in messages(path)] == [(wire.key(S, s), m) for s, m in sent]

    from mcap.reader import make_reader

    with open(path, "rb") as f:  # what Foxglove sees: jsonschema schemas, json channels, JSON objects
        summary = make_reader(f).get_summary()
    assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
    assert all(json.loads(s.data)["type"] == "object" for s in summary.schemas.values())
    assert {c.message_encoding for c in summary.channels.values()} == {"json"}
    assert {s.name for s in summary.schemas.values()} == {f"tikf.{type(m).__name__}" for _, m in sent}
    assert summary.statistics.message_count == len(sent)


def test_an_existing_recording_is_never_overwritten(tmp_path):
    """Recorder refuses a path that exists, or whose <name>.partial exists (a recording cut short), with a
    DataError naming it, and leaves the old file intact."""
    path = tmp_path / "old.mcap"
    with Recorder(path) as rec:
        record_message(rec, wire.key(S, wire.PSM_RAW), psm(0, T0), T0)
    before = path.read_bytes()
    with pytest.raises(DataError, match="old.mcap: exists"):
        Recorder(path)
    assert path.read_bytes() == before and len(list(read(path))) == 1
    cut = partial_path(tmp_path / "cut.mcap")
    cut.write_bytes(before)
    with pytest.raises(DataError, match="cut.mcap.partial: exists"):
        Recorder(tmp_path / "cut.mcap")
    assert cut.read_bytes() == before and not (tmp_path / "cut.mcap").exists()


def test_garbage_files_give_a_data_error_naming_them(tmp_path):
    """A non-MCAP file, an empty file and a missing file each raise DataError naming the file, before any
    iteration."""
    bad = tmp_path / "garbage.mcap"
    bad.write_bytes(b"this is not an mcap file at all" * 10)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    for p, what in ((bad, "not an MCAP file"), (empty, "not an MCAP file"), (tmp_path / "none.mcap", "cannot read")):
        with pytest.raises(DataError) as e:
            read(p)
        assert e.value.path == str(p) and str(e.value).startswith(f"{p}: {what}")


def test_truncation_anywhere_keeps_every_complete_chunk(tmp_path):
    """Cut at every byte offset, a recording reads without error and gives exactly the messages of its complete
    chunks, flagged truncated; earlier chunks are never damaged by later writes."""
    path = tmp_path / "chunks.mcap"
    with Recorder(path, fsync=False) as rec:
        for k in range(30):
            record_message(rec, wire.key(S, wire.PSM_RAW), psm(k, T0 + k), T0 + k)
            if k % 10 == 9:
                rec.flush()
    data = path.read_bytes()
    seen = set()
    cut = tmp_path / "cut.mcap"
    for n in range(8, len(data) + 1, 7):
        cut.write_bytes(data[:n])
        rd = read(cut)
        docs = [d for _t, d, _l, _p in rd]
        assert [d["seq"] for d in docs] == list(range(len(docs))) and len(docs) % 10 == 0
        assert rd.truncated == (n < len(data))
        seen.add(len(docs))
    assert seen == {0, 10, 20, 30}


class _DiskFillsUp:
    """A file that takes ``room`` bytes, writes part of the write that overflows it, then fails with ENOSPC."""

    def __init__(self, f, room: int):
        self.f, self.room = f, room

    def write(self, b):
        if len(b) > self.room:
            self.f.write(bytes(b[:self.room]))
            self.room = 0
            self.f.flush()
            raise OSError(28, "No space left on device")
        self.room -= len(b)
        return self.f.write(b)

    def __getattr__(self, name):
        return getattr(self.f, name)


def test_a_failing_disk_stops_the_recording_but_keeps_what_came_before(tmp_path, monkeypatch):
    """When a write fails halfway through a chunk (disk full), the recorder stops without raising to its caller
    and the file, left as <name>.partial, still reads back every chunk completed before the failure."""
    import tikf.recording as recording

    real_open = open
    monkeypatch.setattr(recording, "open", lambda p, mode: _DiskFillsUp(real_open(p, mode), 6000), raising=False)
    path = tmp_path / "full.mcap"
    rec = Recorder(path, fsync=False)
    ok = []
    for k in range(200):
        ok.append(record_message(rec, wire.key(S, wire.PSM_RAW), psm(k, T0 + k), T0 + k))
        if k % 10 == 9:
            with contextlib.suppress(OSError):  # flush() raises the failure once, then is a no-op
                rec.flush()
    rec.close()
    assert rec.failed and not all(ok) and rec.counters["write_errors"] == 1
    assert not path.exists() and rec.file == partial_path(path)
    docs = [d["seq"] for _t, d, _l, _p in read(partial_path(path))]
    assert docs and len(docs) % 10 == 0 and docs == list(range(len(docs))) and ok[:len(docs)] == [True] * len(docs)


KILL_SCRIPT = """
import sys, time
from tikf.recording import Recorder
from tikf_services import wire
from tikf_services.monitor.recorder import record_sample
rec = Recorder(sys.argv[1], flush_interval_s=1.0)
t0, k = time.monotonic(), 0
while True:
    now = time.time_ns()
    vals = [float(k)] * 38
    msg = wire.PsmSample(session="kill", seq=k, command_seq=k, sample_time_ns=k * 10**7, publish_time_ns=now,
                         psm=vals)
    record_sample(rec, "tikf/kill/psm/raw", wire.encode(msg), now)
    if k == 0:
        print("recording", flush=True)
    k += 1
    time.sleep(max(0.0, t0 + k / 100 - time.monotonic()))
"""


def test_kill_9_loses_at_most_the_last_second(tmp_path):
    """A process recording at 100 Hz for ~3 s and then killed with SIGKILL leaves <name>.partial (and no <name>)
    whose readable messages are gapless from the first and reach to within ~1 s of the kill; reading <name> says
    where the cut-short recording is."""
    path = tmp_path / "killed.mcap"
    p = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "recording"
        start_ns = time.time_ns()
        time.sleep(3.0)
        kill_ns = time.time_ns()
        os.kill(p.pid, signal.SIGKILL)
        assert p.wait(10) == -signal.SIGKILL
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        p.stdout.close()
    assert not path.exists()
    with pytest.raises(DataError, match="killed.mcap.partial is a recording cut short"):
        read(path)
    rd = read(partial_path(path))
    got = [(d["seq"], lt) for _t, d, lt, _p in rd]
    assert rd.truncated
    assert [k for k, _ in got] == list(range(len(got)))
    assert got[0][1] <= start_ns
    lost_s = (kill_ns - got[-1][1]) / 1e9
    assert lost_s <= 1.0 + 0.35, f"the last readable message is {lost_s:.2f} s older than the kill"
    assert len(got) >= 150


def test_replay_renames_the_session_retimes_and_paces(tmp_path):
    """replay() republishes every recorded message re-encoded on the same stream under the new session, each as
    old (publish vs. send time) as when recorded, and at speed 2 sleeps half the recorded span."""
    path = tmp_path / "r.mcap"
    sent = one_of_each()
    with Recorder(path) as rec:
        for i, (stream, msg) in enumerate(sent):  # received 0.1 s apart
            record_message(rec, wire.key(S, stream), msg, msg.publish_time_ns + 2 * MS + i * 100 * MS)
    out: list[tuple[str, bytes, int]] = []

    class Pub:
        def __init__(self, key):
            self.key = key

        def put(self, payload):
            out.append((self.key, payload, time.time_ns()))

    now = {"t": 0}
    slept = []

    def sleep(s):
        slept.append(s)
        now["t"] += round(s * 1e9)

    res = replay(path, "other", Pub, speed=2.0, clock=lambda: now["t"], sleep=sleep)
    assert res["published"] == len(sent) and not res["truncated"]
    assert sum(slept) == pytest.approx((len(sent) - 1) * 0.1 / 2, abs=1e-6)
    assert [k for k, _p, _t in out] == [wire.key("other", s) for s, _m in sent]
    for i, ((_stream, msg), (_k, payload, sent_ns)) in enumerate(zip(sent, out, strict=True)):
        got = wire.decode(type(msg), payload, "other")
        assert got.model_dump(exclude={"session", "publish_time_ns", "start_time_ns"}) == \
            msg.model_dump(exclude={"session", "publish_time_ns", "start_time_ns"})
        age_ns = 2 * MS + i * 100 * MS  # its receive time minus its publish time in the recording
        assert abs(sent_ns - got.publish_time_ns - age_ns) < 20 * MS  # as old when sent as when recorded


def test_replay_keeps_one_start_time_per_trial(tmp_path):
    """A replay re-times every announcement of one trial (the console repeats it each second) and its end to one
    start time, however late each is sent — a receiver keeps taking them for one trial — and the next trial (run 1)
    to its own; publish times still keep each message's age."""
    path = tmp_path / "trials.mcap"
    start0, start1 = T0 + 1000 * MS, T0 + 5000 * MS
    sent = [ctl("start", 300, start0, T0), ctl("start", 300, start0, T0 + 1000 * MS),
            ctl("start", 300, start0, T0 + 2000 * MS), ctl("end", 300, start0, T0 + 4000 * MS),
            ctl("start", 300, start1, T0 + 4500 * MS).model_copy(update={"run": 1}),
            ctl("start", 300, start1, T0 + 5500 * MS).model_copy(update={"run": 1})]
    with Recorder(path) as rec:
        for m in sent:
            record_message(rec, wire.key(S, wire.CONTROL), m, m.publish_time_ns + MS)
    out = []

    class Pub:
        def __init__(self, key):
            pass

        def put(self, payload):
            out.append(wire.decode(wire.TrialControl, payload))

    W = 1_800_000_000 * 10**9
    late = iter([0, 3, 11, 5, 2, 17])  # ms each message is sent later than its pace
    walls = [W + (m.publish_time_ns + MS - T0) + next(late) * MS for m in sent]
    res = replay(path, None, Pub, speed=0, wall=iter(walls).__next__)
    assert res["published"] == len(sent)
    assert {m.start_time_ns for m in out[:4]} == {start0 + W - T0}
    assert {m.start_time_ns for m in out[4:]} == {start1 + W - T0 + 2 * MS}
    for got, w in zip(out, walls, strict=True):
        assert w - got.publish_time_ns == MS  # as old when sent as when recorded


# --- live: a router on loopback, the monitor as a process -----------------------------------------------------
def _env() -> dict:
    return {**os.environ, "PYTHONUNBUFFERED": "1"}


@pytest.fixture(scope="module")
def recorded(router_ep, tmp_path_factory):
    """A monitor process with --record follows a small fake trial published here, writes its report, gets a last
    burst of messages and is stopped with SIGTERM. Gives the recording, the report dir and what was published."""
    import zenoh

    d = tmp_path_factory.mktemp("recorded")
    path, report_dir = d / "monitor.mcap", d / "report"
    cmd = [*TIKF, "monitor", "--session", S, "--connect", router_ep, "--record",
           str(path), "--report-dir", str(report_dir), "--no-display", "--grace-s", "0.3", "--stats-period-s", "0.2",
           "--connect-timeout-s", "10", "--log-level", "warning"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
    sess = zenoh.open(zenoh_config("client", router_ep))
    published: Counter = Counter()
    sub = None
    try:
        up = []
        sub = sess.declare_subscriber(wire.key(S, f"{wire.STATS}/monitor"), lambda _s: up.append(1))
        deadline = time.monotonic() + 20
        while not up and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        assert up, f"the monitor never published its stats: {proc.poll()} {proc.stderr.read() if proc.poll() else ''}"

        def put(stream, msg):
            sess.put(wire.key(S, stream), wire.encode(msg), congestion_control=zenoh.CongestionControl.BLOCK)
            published[wire.key(S, stream)] += 1

        n = 40
        start = time.time_ns()
        put(wire.CONTROL, ctl("start", n, start, start))
        time.sleep(0.2)
        sess.put(wire.key(S, wire.PSM_RAW), b"\xc1 garbage: counted by the monitor, never recorded")
        net = [k for k in range(n) if k not in (5, 17)]
        net[net.index(20)], net[net.index(21)] = 21, 20
        net.insert(net.index(30) + 1, 30)  # a duplicate
        pubs = {}
        for k in range(n):
            pubs[k] = time.time_ns()
            put(wire.MTM_RAW, mtm(k, pubs[k]))
            put(wire.PSM_RAW, psm(k, pubs[k]))
            put(wire.TRUTH, truth(k, pubs[k]))
            time.sleep(0.002)
        for k in net:
            put(wire.PSM_NET, psm(k, pubs[k]))
            put(wire.MTM_NET, mtm(k, pubs[k], delay_ns=5 * MS))
        for k in range(n):
            put(wire.ESTIMATE, est(k, time.time_ns(), flags=wire.STALE if 8 <= k < 12 else 0))
        for svc, counters in (("patient-robot", {"published_psm": n}), ("network-shaper", {"dropped_psm": 2}),
                              ("patient-estimator", {"received_psm": n - 2})):
            put(f"{wire.STATS}/{svc}", stats(svc, time.time_ns(), **counters))
        put(wire.SHAPER_SET, shaper_set(time.time_ns()))
        time.sleep(0.3)
        put(wire.CONTROL, ctl("end", n, start, time.time_ns()))
        deadline = time.monotonic() + 10
        while not (report_dir / "report.json").is_file() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert (report_dir / "report.json").is_file(), "the monitor wrote no report"
        for k in range(20):  # a last burst, still in the open chunk when SIGTERM comes
            put(wire.MTM_RAW, mtm(n + k, time.time_ns()))
        put(wire.SHAPER_SET, shaper_set(time.time_ns()))
        time.sleep(0.3)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(10)
        err = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if sub is not None:
            sub.undeclare()
        sess.close()
    proc.stdout.close()
    proc.stderr.close()
    return {"path": path, "report_dir": report_dir, "published": published, "rc": rc, "stderr": err}


def test_sigterm_of_a_recording_monitor_loses_nothing(recorded):
    """After SIGTERM the monitor exits 0 and its recording is complete (footer and all) and holds every message
    published to its session, counted by topic, the last burst included; the garbage payload is not in it."""
    assert recorded["rc"] == 0, recorded["stderr"]
    rd = read(recorded["path"])
    in_file = Counter(t for t, _d, _l, _p in rd)
    assert not rd.truncated
    own = wire.key(S, f"{wire.STATS}/monitor")
    assert in_file.pop(own, 0) >= 1  # the monitor hears (and records) its own stats too
    assert in_file == recorded["published"]


def test_report_from_recording_equals_the_live_report(recorded):
    """report_from_recording on the monitor's recording gives the same accuracy, network, accounting, latency,
    timing, STALE, sample and trial figures as the monitor's own report.json."""
    live = json.loads((recorded["report_dir"] / "report.json").read_text())
    again = report_from_recording(recorded["path"], grace_s=0.3)
    assert live["trial"]["name"] == "rec-trial" and live["accuracy"]["aligned"] == 40
    assert live["network"]["feedback"]["loss"] == pytest.approx(2 / 40)
    assert live["accounting"]["unaccounted"] == 0
    for side in ("right", "left"):  # both instruments, every component, from the v3 estimates recorded
        ins = live["instruments"][side]
        assert ins["position"]["now"]["rmse_mm"] == pytest.approx(1.0)
        assert ins["orientation"]["now"]["rmse_deg"] == pytest.approx(1.5, abs=1e-6)
        assert ins["orientation"]["zoh"]["max_deg"] == pytest.approx(4.0, abs=1e-6)
        assert ins["jaw"]["zoh"]["rmse_deg"] == pytest.approx(math.degrees(0.02), abs=1e-6)
        assert ins["orientation"]["dr"]["n"] == ins["jaw"]["now"]["n"] == 40
    for part in ("accuracy", "instruments", "network", "accounting", "latency", "timing", "stale", "samples",
                 "trial"):
        assert again[part] == live[part], part


def test_tikf_replay_republishes_the_recording(router_ep, recorded):
    """`tikf replay FILE --speed 0 --session NAME` delivers every recorded message of the monitor's recording to
    a subscriber of the new session, then exits 0."""
    import zenoh

    sess = zenoh.open(zenoh_config("client", router_ep))
    got: Counter = Counter()
    sub = sess.declare_subscriber("tikf/again/**", lambda s: got.update([str(s.key_expr)]))
    try:
        p = subprocess.run([*TIKF, "replay", str(recorded["path"]), "--speed", "0",
                            "--session", "again", "--connect", router_ep, "--log-level", "warning"],
                           capture_output=True, text=True, timeout=30, env=_env())
        assert p.returncode == 0, p.stderr
        want = Counter({t.replace(f"tikf/{S}/", "tikf/again/", 1): c
                        for t, c in Counter(t for t, *_ in read(recorded["path"])).items()})
        deadline = time.monotonic() + 5
        while any(got[k] < c for k, c in want.items()) and time.monotonic() < deadline:
            time.sleep(0.05)
        got.pop("tikf/again/stats/replay", None)
        assert got == want
    finally:
        sub.undeclare()
        sess.close()


def test_tikf_report_command(recorded, tmp_path):
    """`tikf report` on the recording writes report.json/report.md equal to the live figures and prints a
    summary; on a truncated copy it still reports (saying so); on a garbage file it prints one error line naming
    the file and exits 2, no traceback."""
    tikf = [*TIKF, "report"]
    out = tmp_path / "out"
    p = subprocess.run([*tikf, str(recorded["path"]), "--out", str(out), "--grace-s", "0.3"], capture_output=True,
                       text=True, timeout=60, env=_env())
    assert p.returncode == 0, p.stderr
    assert "trial rec-trial" in p.stdout and "truncated" not in p.stdout
    live = json.loads((recorded["report_dir"] / "report.json").read_text())
    mine = json.loads((out / "report.json").read_text())
    assert (out / "report.md").is_file() and mine["accuracy"] == live["accuracy"]
    assert mine["instruments"] == live["instruments"] and "left: position RMSE" in p.stdout

    cut = tmp_path / "cut.mcap"
    data = recorded["path"].read_bytes()
    cut.write_bytes(data[:-200])  # a monitor killed before its footer: the summary is gone, the chunks are not
    p2 = subprocess.run([*tikf, str(cut), "--out", str(tmp_path / "cut"), "--grace-s", "0.3"], capture_output=True,
                        text=True, timeout=60, env=_env())
    assert p2.returncode == 0, p2.stderr
    assert "truncated" in p2.stdout
    assert json.loads((tmp_path / "cut" / "report.json").read_text())["accuracy"] == live["accuracy"]
    assert json.loads((tmp_path / "cut" / "report.json").read_text())["instruments"] == live["instruments"]

    bad = tmp_path / "bad.mcap"
    bad.write_text("not a recording\n")
    p3 = subprocess.run([*tikf, str(bad)], capture_output=True, text=True, timeout=60, env=_env())
    assert p3.returncode == 2 and p3.stdout == ""
    assert p3.stderr.startswith(f"tikf report: error: {bad}: not an MCAP file") and "Traceback" not in p3.stderr
    assert len(p3.stderr.strip().splitlines()) == 1


def test_a_recorded_trial_replayed_into_a_live_monitor_reports_as_tikf_report(tmp_path):
    """A 10-s trial of the real pipeline, recorded by its monitor and replayed in real time by `tikf replay` into a
    live monitor of another session, is one trial there, ended at its last sample, with the fit, RMSE, every
    instrument's figures, samples and accounting that `tikf report` computes from the recording (the replayed
    announcements used to carry different start times, and the live monitor ended the trial after a second)."""
    p = Pipeline(tmp_path, "rd")
    rec, n = tmp_path / "demo.mcap", 300
    try:
        p.start("router", "router")
        p.start("network-shaper", "network-shaper")
        p.start("patient-robot", "patient-robot", "--duration-s", "10")
        p.start("patient-estimator", "patient-estimator")
        p.start("monitor", "monitor", "--no-display", "--report-dir", str(tmp_path / "recorded"),
                "--exit-after-trials", "1", "--record", str(rec), rt=False)
        p.open()
        p.wait_stats(("network-shaper", "patient-robot", "patient-estimator", "monitor"))
        p.start("surgeon-console", "surgeon-console", "--duration-s", "10", "--lead-s", "1")
        assert p.wait("monitor", 60) == 0, p.logs("monitor")
        up = []
        p.subs.append(p.s.declare_subscriber("tikf/again/stats/monitor", lambda _s: up.append(1)))
        p.start("again", "monitor", "--no-display", "--report-dir", str(tmp_path / "again"), "--exit-after-trials",
                "1", session="again", rt=False)
        deadline = time.monotonic() + 30
        while not up:
            assert time.monotonic() < deadline, p.logs("again")
            time.sleep(0.1)
        r = subprocess.run([*TIKF, "replay", str(rec), "--session", "again", "--connect", p.ep, "--log-level",
                            "warning"], capture_output=True, text=True, timeout=120, env=_env())
        assert r.returncode == 0, r.stderr
        assert p.wait("again", 30) == 0, p.logs("again")
    finally:
        p.close()
    live = json.loads((tmp_path / "again" / "report.json").read_text())
    r = subprocess.run([*TIKF, "report", str(rec), "--out", str(tmp_path / "report")], capture_output=True, text=True,
                       timeout=60, env=_env())
    assert r.returncode == 0, r.stderr
    offline = json.loads((tmp_path / "report" / "report.json").read_text())
    assert sorted(q.name for q in (tmp_path / "again").glob("report-*.json")) == ["report-0.json"]
    assert live["trial"]["ended"] and live["trial"]["end_step"] >= n - 1 and live["samples"]["truth"] == n
    for key in ("fit_percent", "rmse_mm", "max_error_mm", "aligned"):
        assert live["accuracy"][key] == pytest.approx(offline["accuracy"][key], abs=1e-9), key
    assert live["instruments"].keys() == offline["instruments"].keys()
    for side, comps in offline["instruments"].items():  # every instrument, component and estimate
        for comp, ests in comps.items():
            for est, figs in ests.items():
                for key, v in figs.items():
                    assert live["instruments"][side][comp][est][key] == pytest.approx(v, abs=1e-9), (side, comp, est,
                                                                                                     key)
    assert live["accounting"] == offline["accounting"] and live["accounting"]["unaccounted"] == 0
    assert {k: live["samples"][k] for k in ("truth", "estimates", "rejected")} == {
        k: offline["samples"][k] for k in ("truth", "estimates", "rejected")}
