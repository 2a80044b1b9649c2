"""Foxglove with its official tools: a `tikf monitor --record FILE --foxglove HOST:PORT` following a trial of both
instruments published here (position, orientation, jaw), and one `tikf demo --record FILE --foxglove HOST:PORT` run;
their recordings read with the official MCAP reader and protobuf decoder, a real WebSocket client subscribed to the
live server during each run, and the layout checked against what a recording holds.

The SDK's server speaks Foxglove's WebSocket protocol under its current name, ``foxglove.sdk.v1`` (the protocol of
``foxglove.websocket.v1``, renamed; it refuses the old name with HTTP 400): the client offers both, as Foxglove's
app and Lichtblick do."""

from __future__ import annotations

import base64
import json
import math
import struct
import subprocess
import threading
import time
from collections import defaultdict
from types import SimpleNamespace

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Schema as McapSchema
from mcap_protobuf.decoder import DecoderFactory
from procs import RT, zenoh_config

from tikf import pose
from tikf_services import wire
from tikf_services.launch import TIKF, free_port
from tikf_services.monitor.recorder import report_from_recording

SESSION = "demo"
SIDES = ("right", "left")


def poses(session: str, sides=SIDES) -> list[str]:
    return [f"/tikf/{session}/{side}/{n}/pose" for side in sides for n in ("truth", "estimate", "zoh")]


POSES = poses(SESSION)
MAX_LIVE_PER_TOPIC = 5000  # what the client keeps of each topic
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]  # what the client offers; the server picks the first


class LiveClient(threading.Thread):
    """A Foxglove WebSocket client: connects (retrying until the server is up or ``stop``), subscribes to the
    advertised channels of ``want``, keeps their binary message data by topic until the server goes away."""

    def __init__(self, port: int, stop: threading.Event, want: set[str], timeout_s: float = 240):
        super().__init__(daemon=True)
        self.uri, self.stop, self.timeout_s, self.want = f"ws://127.0.0.1:{port}", stop, timeout_s, want
        self.server_info: dict | None = None
        self.subprotocol = None
        self.channels: dict[int, dict] = {}  # subscription id (= channel id) -> advertised channel
        self.got: dict[str, list[tuple[int, bytes]]] = defaultdict(list)  # topic -> [(log time ns, payload)]
        self.error: str | None = None
        self.ops: list = []

    def _connect(self):
        from websockets.exceptions import InvalidHandshake
        from websockets.sync.client import connect

        deadline = time.monotonic() + self.timeout_s
        while not self.stop.is_set() and time.monotonic() < deadline:
            try:
                return connect(self.uri, subprotocols=SUBPROTOCOLS, open_timeout=2, max_size=2**24)
            except (OSError, InvalidHandshake, TimeoutError):
                self.stop.wait(0.2)
        return None

    def _on_text(self, ws, doc: dict) -> None:
        self.ops.append(doc)
        if doc.get("op") == "serverInfo":
            self.server_info = doc
        elif doc.get("op") == "advertise":
            subs = [ch for ch in doc["channels"] if ch["topic"] in self.want]
            for ch in subs:
                self.channels[ch["id"]] = ch
            if subs:
                ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": ch["id"], "channelId": ch["id"]}
                                                                         for ch in subs]}))

    def run(self) -> None:
        ws = self._connect()
        if ws is None:
            self.error = "never connected"
            return
        self.subprotocol = ws.subprotocol
        with ws:
            self._serve(ws)

    def _serve(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            while not self.stop.is_set():
                try:
                    msg = ws.recv(timeout=1.0)
                except TimeoutError:
                    continue
                if isinstance(msg, str):
                    self._on_text(ws, json.loads(msg))
                elif msg[0] == 1:  # message data: opcode, u32 subscription id, u64 log time, payload
                    sub, t = struct.unpack_from("<IQ", msg, 1)
                    ch = self.channels.get(sub)
                    if ch is not None and len(self.got[ch["topic"]]) < MAX_LIVE_PER_TOPIC:
                        self.got[ch["topic"]].append((t, bytes(msg[13:])))
        except ConnectionClosed:
            pass  # the monitor exits after its report: the server goes away


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One demo with a recording and a live Foxglove server, a client subscribed to it throughout."""
    d = tmp_path_factory.mktemp("foxglove")
    rec, port = d / "demo.mcap", free_port()
    stop = threading.Event()
    client = LiveClient(port, stop, {*POSES, f"/tikf/{SESSION}/log"})
    client.start()
    p = subprocess.run([*TIKF, "demo", "--json", "--insecure", "--duration-s", "10", "--out", str(d / "out"),
                        "--record", str(rec), "--foxglove", f"127.0.0.1:{port}", *RT], capture_output=True,
                       text=True, timeout=300)
    stop.set()
    client.join(10)
    assert p.returncode == 0, p.stderr[-3000:]
    doc = json.loads(p.stdout)
    return SimpleNamespace(doc=doc, rec=rec, client=client, port=port, dir=d)


def decoded(path, topics):
    """topic -> [decoded message] of ``topics`` of the recording, with the official reader and protobuf decoder."""
    out = defaultdict(list)
    with open(path, "rb") as f:
        for _schema, ch, _msg, m in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=list(topics)):
            out[ch.topic].append(m)
    return out


def json_messages(path, topics):
    out = defaultdict(list)
    with open(path, "rb") as f:
        for _schema, ch, msg in make_reader(f).iter_messages(topics=list(topics)):
            out[ch.topic].append(json.loads(msg.data))
    return out


def xyz(p) -> tuple[float, float, float]:
    return (p.position.x, p.position.y, p.position.z)


def xyzw(q) -> list[float]:
    return [q.x, q.y, q.z, q.w]


def _field(msg, path: str):
    for part in path.split("."):
        msg = msg[part] if isinstance(msg, dict) else getattr(msg, part)
    return msg


def check_layout_against(rec, session: str, sides=SIDES, absent=()) -> None:
    """Every topic of the layout of ``session`` (3D view, log, plots) of the instruments ``sides`` is a channel of
    recording ``rec``, and every plotted field path but ``absent`` ones gives a number in its first message."""
    from tikf_services.monitor.foxglove_layout import layout

    cfg = layout(session)["configById"]
    with open(rec, "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    others = tuple(f"/tikf/{session}/{s}/" for s in SIDES if s not in sides)
    mine = lambda ts: [t for t in ts if not t.startswith(others) or not others]  # noqa: E731
    assert set(mine(cfg["3D!tikf"]["topics"])) <= topics and cfg["RosOut!tikf"]["topicToRender"] in topics
    every = [p["value"] for k, v in cfg.items() if k.startswith("Plot!") for p in v["paths"]]
    assert len(every) == 18 + 6 + 8 + 8
    paths = mine(every)
    by_topic = defaultdict(list)
    for p in paths:
        topic, _, field = p.partition(".")
        assert topic in topics, p
        by_topic[topic].append(field)
    json_topics = [t for t in by_topic if t.endswith(("/error", "/jaw"))]
    fox = decoded(rec, [t for t in by_topic if t not in json_topics])
    fox.update(json_messages(rec, json_topics))
    for topic, fields in by_topic.items():
        for f in fields:
            if f not in absent:
                assert isinstance(_field(fox[topic][0], f), float | int), (topic, f)


# --- a monitor following a trial of both instruments published here ------------------------------------------------
FX = "fx"
N_FX = 60


@pytest.fixture(scope="module")
def fake(router_ep, tmp_path_factory):
    """`tikf monitor --record FILE --foxglove HOST:PORT` following a 30 Hz trial of both instruments published here
    (tests/instruments.py: orientations about all three axes, jaws), a WebSocket client subscribed throughout."""
    import zenoh
    from instruments import two_arm_messages

    d = tmp_path_factory.mktemp("fake")
    rec, port, report_dir = d / "fx.mcap", free_port(), d / "report"
    stop = threading.Event()
    client = LiveClient(port, stop, set(poses(FX)))
    client.start()
    proc = subprocess.Popen([*TIKF, "monitor", "--session", FX, "--connect", router_ep, "--record", str(rec),
                             "--foxglove", f"127.0.0.1:{port}", "--report-dir", str(report_dir), "--no-display",
                             "--grace-s", "0.3", "--exit-after-trials", "1", "--stats-period-s", "0.2",
                             "--log-level", "warning"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    sess = zenoh.open(zenoh_config("client", router_ep))
    sent = []
    try:
        up = threading.Event()
        sub = sess.declare_subscriber(wire.key(FX, f"{wire.STATS}/monitor"), lambda _s: up.set())
        assert up.wait(60), "the monitor never published its stats"
        deadline = time.monotonic() + 20
        while client.server_info is None and time.monotonic() < deadline:
            time.sleep(0.05)
        put = lambda stream, msg: sess.put(wire.key(FX, stream), wire.encode(msg),  # noqa: E731
                                           congestion_control=zenoh.CongestionControl.BLOCK)
        t0 = time.time_ns()
        ctl = dict(session=FX, trial="fx-trial", rate_hz=30.0, n_samples=N_FX, start_time_ns=t0, arm="both")
        put(wire.CONTROL, wire.TrialControl(event="start", publish_time_ns=t0, **ctl))
        time.sleep(0.5)  # the client subscribes to the channels advertised by the first messages
        for k in range(N_FX):
            _psm, truth, e = two_arm_messages(k, time.time_ns(), session=FX, trial="fx-trial")
            put(wire.TRUTH, truth)
            put(wire.ESTIMATE, e)
            sent.append((truth, e))
            time.sleep(1 / 30)
        put(wire.CONTROL, wire.TrialControl(event="end", publish_time_ns=time.time_ns(), **ctl))
        rc = proc.wait(60)
        sub.undeclare()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sess.close()
        stop.set()
        client.join(10)
    err = proc.stderr.read()
    proc.stderr.close()
    assert rc == 0, err[-3000:]
    report = json.loads((report_dir / "report.json").read_text())
    return SimpleNamespace(rec=rec, client=client, sent=sent, report=report)


def test_both_instruments_orientations_in_the_recording_are_the_tikf_messages(fake):
    """Decoded by the official MCAP reader and protobuf decoder, the recording's estimate and zoh poses of both
    instruments carry the tikf estimates' quaternions (in Foxglove's x, y, z, w order) and positions, the truth poses
    the rows' rotations, the odometry the position variance and orientation covariance in its 6×6 blocks, the jaw
    topic the jaws in degrees and the error topic the orientation errors in degrees; `tikf report` of the recording
    gives the live monitor's instruments figures."""
    with open(fake.rec, "rb") as f:
        summary = make_reader(f).get_summary()
    schema_of = {c.topic: (summary.schemas[c.schema_id].name, c.message_encoding) for c in summary.channels.values()}
    t = f"/tikf/{FX}"
    want = {**{k: ("foxglove.PoseInFrame", "protobuf") for k in poses(FX)}, f"{t}/tf": ("foxglove.FrameTransforms",
                                                                                        "protobuf"),
            **{f"{t}/{side}/estimate/odometry": ("foxglove.Odometry", "protobuf") for side in SIDES},
            **{f"{t}/{side}/error": ("tikf.Error", "json") for side in SIDES},
            **{f"{t}/{side}/jaw": ("tikf.Jaw", "json") for side in SIDES}}
    assert {k: schema_of.get(k) for k in want} == want
    fox = decoded(fake.rec, [*poses(FX), *(f"{t}/{side}/estimate/odometry" for side in SIDES)])
    js = json_messages(fake.rec, [f"{t}/{side}/{n}" for side in SIDES for n in ("error", "jaw")])
    truths, ests = [m for m, _ in fake.sent], [e for _, e in fake.sent]
    for side in SIDES:
        b = 19 if side == "right" else 0
        ie = [e.instruments[side] for e in ests]
        got = {n: fox[f"{t}/{side}/{n}/pose"] for n in ("truth", "estimate", "zoh")}
        assert len(got["estimate"]) == len(got["truth"]) == N_FX
        assert [xyzw(m.pose.orientation) for m in got["estimate"]] == [[*i.quat[1:], i.quat[0]] for i in ie]
        assert [xyzw(m.pose.orientation) for m in got["zoh"]] == [[*i.zoh_quat[1:], i.zoh_quat[0]] for i in ie]
        assert [xyz(m.pose) for m in got["estimate"]] == [tuple(i.pos) for i in ie]
        R = pose.project(np.array([m.psm[b + 3:b + 12] for m in truths]).reshape(-1, 3, 3))
        q = pose.quat(R)[:, [1, 2, 3, 0]]
        tq = np.array([xyzw(m.pose.orientation) for m in got["truth"]])
        assert np.abs(np.abs(np.sum(tq * q, axis=1)) - 1).max() < 1e-9  # the same rotation (q or −q)
        odo = fox[f"{t}/{side}/estimate/odometry"]
        cov = [np.reshape(o.pose_covariance, (6, 6)) for o in odo]
        assert [list(np.diag(c)[:3]) for c in cov] == [i.var for i in ie]
        assert [list(c[3:, 3:].reshape(9)) for c in cov] == [i.quat_cov for i in ie]
        jaws = js[f"{t}/{side}/jaw"]
        assert [j["truth_deg"] for j in jaws] == pytest.approx([math.degrees(m.psm[b + 18]) for m in truths])
        assert [j["estimate_deg"] for j in jaws] == pytest.approx([math.degrees(i.jaw) for i in ie])
        errs = js[f"{t}/{side}/error"]
        assert len(errs) == N_FX
        for key, deg in (("orientation_deg", 1.2), ("zoh_orientation_deg", 3.5), ("dr_orientation_deg", 2.5)):
            assert [e[key] for e in errs] == pytest.approx([deg] * N_FX, abs=1e-6), key
        live = fake.report["instruments"][side]
        assert live["orientation"]["now"]["rmse_deg"] == pytest.approx(1.2, abs=1e-6)
        assert live["jaw"]["zoh"]["rmse_deg"] == pytest.approx(4.2, abs=1e-6)
        assert live["position"]["now"]["n"] == live["orientation"]["dr"]["n"] == N_FX
    assert report_from_recording(fake.rec, grace_s=0.3)["instruments"] == fake.report["instruments"]


def test_a_websocket_client_receives_both_instruments_live(fake):
    """A Foxglove WebSocket client connected to `tikf monitor --foxglove` finds both instruments' pose channels
    advertised as protobuf foxglove.PoseInFrame and receives poses that decode to those the recording holds,
    orientations included."""
    c = fake.client
    assert c.error is None and c.subprotocol == "foxglove.sdk.v1" and c.server_info["name"] == "tikf monitor"
    adv = {ch["topic"]: ch for ch in c.channels.values()}
    recorded = decoded(fake.rec, poses(FX))
    for k in poses(FX):
        assert (adv[k]["schemaName"], adv[k]["encoding"]) == ("foxglove.PoseInFrame", "protobuf")
        schema = McapSchema(id=1, name=adv[k]["schemaName"], encoding=adv[k]["schemaEncoding"],
                            data=base64.b64decode(adv[k]["schema"]))
        decode = DecoderFactory().decoder_for("protobuf", schema)
        live = [(xyz(m.pose), tuple(xyzw(m.pose.orientation))) for m in (decode(p) for _t, p in c.got[k])]
        assert len(live) >= N_FX // 2, (k, len(live), [o for o in c.ops if o.get("op") == "status"])
        assert set(live) <= {(xyz(m.pose), tuple(xyzw(m.pose.orientation))) for m in recorded[k]}


def test_the_layout_names_topics_and_fields_a_recording_of_both_instruments_has(fake):
    """Every topic of the session's layout (3D view of both tools, log, plots of position, errors and jaws) is a
    channel of the monitor's recording of a trial of both instruments, and every plotted field gives a number."""
    check_layout_against(fake.rec, FX)


# --- one demo (the estimator's own estimates) ------------------------------------------------------------------------
def test_recording_holds_foxglove_poses_decoded_by_the_official_reader(run):
    """The recording of `tikf demo --record` has, per instrument estimated, truth, estimate and zoh channels of
    schema foxglove.PoseInFrame (and odometry, transforms, logs of Foxglove's schemas); decoded by the official
    reader, every pose is its tikf message's position in metres (the estimates' with their quaternions), the
    covariance its variance, the logs name the trial's start and end, the leading instrument's error channel gives
    the live report's RMSE, and `tikf report`'s figures are unchanged."""
    tikf = json_messages(run.rec, [f"tikf/{SESSION}/truth", f"tikf/{SESSION}/estimate"])
    truths, ests = tikf[f"tikf/{SESSION}/truth"], tikf[f"tikf/{SESSION}/estimate"]
    sides = [s for s in SIDES if s in ests[0]["instruments"]]
    with open(run.rec, "rb") as f:
        summary = make_reader(f).get_summary()
    schema_of = {c.topic: (summary.schemas[c.schema_id].name, c.message_encoding) for c in summary.channels.values()}
    t = f"/tikf/{SESSION}"
    assert {k: schema_of.get(k) for k in (*poses(SESSION, sides), f"{t}/tf", f"{t}/log")} == {
        **{k: ("foxglove.PoseInFrame", "protobuf") for k in poses(SESSION, sides)},
        f"{t}/tf": ("foxglove.FrameTransforms", "protobuf"), f"{t}/log": ("foxglove.Log", "protobuf")}
    assert schema_of[f"tikf/{SESSION}/estimate"] == ("tikf.Estimate", "json")  # the tikf messages themselves
    assert len(truths) == run.doc["samples"] and len(ests) >= run.doc["samples"] - 2
    fox = decoded(run.rec, [*poses(SESSION, sides), *(f"{t}/{s}/estimate/odometry" for s in sides), f"{t}/log"])
    for side in sides:
        b = 19 if side == "right" else 0
        ie = [e["instruments"][side] for e in ests]
        assert [xyz(m.pose) for m in fox[f"{t}/{side}/truth/pose"]] == [tuple(m["psm"][b:b + 3]) for m in truths]
        assert [xyz(m.pose) for m in fox[f"{t}/{side}/estimate/pose"]] == [tuple(i["pos"]) for i in ie]
        assert [xyz(m.pose) for m in fox[f"{t}/{side}/zoh/pose"]] == [tuple(i["zoh_pos"]) for i in ie]
        assert [xyzw(m.pose.orientation) for m in fox[f"{t}/{side}/estimate/pose"]] == [
            [0.0, 0.0, 0.0, 1.0] if i["quat"] is None else [*i["quat"][1:], i["quat"][0]] for i in ie]
        assert all(math.hypot(*xyz(m.pose)) < 1.0 for m in fox[f"{t}/{side}/truth/pose"])  # metres, not mm
        odo = fox[f"{t}/{side}/estimate/odometry"]
        assert [list(np.diag(np.reshape(o.pose_covariance, (6, 6)))[:3]) for o in odo] == [i["var"] for i in ie]
    logs = [m.message for m in fox[f"{t}/log"]]
    trial = run.doc["trial"]
    assert any(s.startswith(f"trial {trial} run 0 starts") for s in logs) and f"trial {trial} run 0 ends" in logs

    err = json_messages(run.rec, [f"{t}/{sides[0]}/error"])[f"{t}/{sides[0]}/error"]
    acc = run.doc["live"]["accuracy"]
    assert len(err) >= run.doc["samples"] - 2
    assert math.sqrt(np.mean([e["estimate_mm"] ** 2 for e in err])) == pytest.approx(acc["rmse_mm"], rel=1e-6)
    assert math.sqrt(np.mean([e["zoh_mm"] ** 2 for e in err])) == pytest.approx(acc["zoh"]["rmse_mm"], rel=1e-6)
    assert report_from_recording(run.rec)["accuracy"]["fit_percent"] == pytest.approx(acc["fit_percent"], abs=1e-9)


def test_a_websocket_client_receives_live_poses(run):
    """A real WebSocket client of Foxglove's protocol (foxglove.sdk.v1) connected to `tikf demo --foxglove` during the
    run is served by "tikf monitor", finds the pose channels advertised as protobuf foxglove.PoseInFrame, and
    receives poses that decode (with the advertised schema) to the very positions the recording holds."""
    c = run.client
    assert c.error is None and c.subprotocol == "foxglove.sdk.v1" and c.server_info["name"] == "tikf monitor"
    adv = {ch["topic"]: ch for ch in c.channels.values()}
    estimated = json_messages(run.rec, [f"tikf/{SESSION}/estimate"])[f"tikf/{SESSION}/estimate"][0]["instruments"]
    mine = poses(SESSION, [s for s in SIDES if s in estimated])  # all are advertised, these have messages
    assert {k: (adv[k]["schemaName"], adv[k]["encoding"]) for k in POSES} == {
        k: ("foxglove.PoseInFrame", "protobuf") for k in POSES}
    recorded = decoded(run.rec, mine)
    for k in mine:
        schema = McapSchema(id=1, name=adv[k]["schemaName"], encoding=adv[k]["schemaEncoding"],
                            data=base64.b64decode(adv[k]["schema"]))
        decode = DecoderFactory().decoder_for("protobuf", schema)
        live = [xyz(decode(payload).pose) for _t, payload in c.got[k]]
        assert len(live) >= run.doc["samples"] // 2, (k, len(live))
        assert set(live) <= {xyz(m.pose) for m in recorded[k]}


def test_the_layout_file_names_topics_and_fields_the_demos_recording_has(run):
    """deploy/foxglove-layout.json is the layout of session demo, and every topic it names (3D view, log, plots) of
    the instruments the demo estimates is a channel of the demo's recording, every plotted field path a number (but
    orientation and jaw fields where the model has no such map)."""
    from pathlib import Path

    from tikf_services.monitor.foxglove_layout import layout

    file = json.loads((Path(__file__).resolve().parents[2] / "deploy" / "foxglove-layout.json").read_text())
    assert file == layout(SESSION)
    estimated = json_messages(run.rec, [f"tikf/{SESSION}/estimate"])[f"tikf/{SESSION}/estimate"][0]["instruments"]
    ie = next(iter(estimated.values()))
    absent = ((("orientation_deg", "zoh_orientation_deg", "dr_orientation_deg", "orientation_2sigma_deg")
               if ie["quat"] is None else ()) + (("estimate_deg", "zoh_deg", "dr_deg") if ie["jaw"] is None else ()))
    check_layout_against(run.rec, SESSION, [s for s in SIDES if s in estimated], absent)


def test_a_busy_foxglove_port_is_a_clear_error(router_ep, tmp_path):
    """`tikf monitor --foxglove` on a port already taken exits 2 with one line naming the flag and the address,
    no traceback, and creates no recording."""
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        p = subprocess.run([*TIKF, "monitor", "--session", "busy", "--connect", router_ep, "--foxglove",
                            f"127.0.0.1:{port}", "--record", str(tmp_path / "r.mcap"), "--report-dir",
                            str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    assert f"--foxglove 127.0.0.1:{port}: cannot serve Foxglove's WebSocket there" in p.stderr
    assert "Traceback" not in p.stderr and not (tmp_path / "r.mcap").exists()
    assert not (tmp_path / "r.mcap.partial").exists()


def test_the_recorded_estimates_are_the_offline_replay_tick_for_tick(run):
    """Every estimate the live estimator published (both instruments: position, orientation, jaw) equals, tick for
    tick within 1e-9, the library's offline run on the loop as the monitor saw it realized (the demo's replay) —
    all but at most 1 % of ticks, those where the monitor's clock cannot tell an out-of-order sample's tick."""
    from tikf.data.source import select_trial
    from tikf.evaluate import run_detail
    from tikf.loop import run_seeds
    from tikf.model import default_full
    from tikf.network import Condition
    from tikf.recording import read
    from tikf_services.tools.demo import realized_of

    off = run.doc["offline"]
    assert off["links"].startswith("realized")
    trial = select_trial(duration_s=10)
    rz = realized_of(run.dir / "out" / "in-force.json", len(trial))
    assert rz is not None
    det = run_detail(default_full(), trial, Condition(delay_ms=7, jitter_ms=5, loss=0.2), run_seeds(0, 0, 0, 0),
                     profile="two-way", tick_phase=off["tick_phase"], robot_phase=off["robot_phase"], arm="both",
                     **{k: np.array(v) for k, v in rz.items()})
    est = {m["step"]: m for topic, m, _, _ in read(run.rec) if topic == f"tikf/{SESSION}/estimate"
           and not m["flags"] & wire.NO_DATA}
    assert len(est) >= 0.95 * len(trial)
    differ = set()
    for k, m in est.items():
        for side, ie in m["instruments"].items():
            d = det[side]["tikf"]
            q = np.asarray(ie["quat"])
            if (np.abs(np.subtract(ie["pos"], d["pos"][k])).max() > 1e-9
                    or min(np.abs(q - d["q"][k]).max(), np.abs(q + d["q"][k]).max()) > 1e-9
                    or abs(ie["jaw"] - d["jaw"][k]) > 1e-9):
                differ.add(k)
    assert len(differ) <= 0.01 * len(est), sorted(differ)
