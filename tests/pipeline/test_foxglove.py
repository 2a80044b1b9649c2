"""Foxglove with its official tools: one `tikf demo --record FILE --foxglove HOST:PORT` run; its recording read with
the official MCAP reader and protobuf decoder, a real WebSocket client subscribed to the live server during the run,
and the layout file checked against what the recording holds.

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
from procs import RT

from tikf_services.launch import TIKF, free_port
from tikf_services.monitor.recorder import report_from_recording

SESSION = "demo"
POSES = [f"/tikf/{SESSION}/{n}/pose" for n in ("truth", "estimate", "zoh")]
WANT_LIVE = {*POSES, f"/tikf/{SESSION}/log"}
MAX_LIVE_PER_TOPIC = 5000  # what the client keeps of each topic
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]  # what the client offers; the server picks the first


class LiveClient(threading.Thread):
    """A Foxglove WebSocket client: connects (retrying until the server is up or ``stop``), subscribes to the
    advertised channels of ``WANT_LIVE``, keeps their binary message data by topic until the server goes away."""

    def __init__(self, port: int, stop: threading.Event, timeout_s: float = 240):
        super().__init__(daemon=True)
        self.uri, self.stop, self.timeout_s = f"ws://127.0.0.1:{port}", stop, timeout_s
        self.server_info: dict | None = None
        self.subprotocol = None
        self.channels: dict[int, dict] = {}  # subscription id (= channel id) -> advertised channel
        self.got: dict[str, list[tuple[int, bytes]]] = defaultdict(list)  # topic -> [(log time ns, payload)]
        self.error: str | None = None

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
        if doc.get("op") == "serverInfo":
            self.server_info = doc
        elif doc.get("op") == "advertise":
            subs = [ch for ch in doc["channels"] if ch["topic"] in WANT_LIVE]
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
    client = LiveClient(port, stop)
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


def test_recording_holds_foxglove_poses_decoded_by_the_official_reader(run):
    """The recording of `tikf demo --record` has truth, estimate and zoh channels of schema foxglove.PoseInFrame
    (and odometry, transforms, logs of Foxglove's schemas); decoded by the official reader, every pose is its tikf
    message's position in metres, the covariance its variance, the logs name the trial's start and end, the error
    channel gives the live report's RMSE, and `tikf report`'s figures are unchanged."""
    with open(run.rec, "rb") as f:
        summary = make_reader(f).get_summary()
    schema_of = {c.topic: (summary.schemas[c.schema_id].name, c.message_encoding) for c in summary.channels.values()}
    t = f"/tikf/{SESSION}"
    assert {k: schema_of.get(k) for k in (*POSES, f"{t}/estimate/odometry", f"{t}/tf", f"{t}/log")} == {
        **{k: ("foxglove.PoseInFrame", "protobuf") for k in POSES},
        f"{t}/estimate/odometry": ("foxglove.Odometry", "protobuf"),
        f"{t}/tf": ("foxglove.FrameTransforms", "protobuf"),
        f"{t}/log": ("foxglove.Log", "protobuf")}
    assert schema_of[f"tikf/{SESSION}/estimate"] == ("tikf.Estimate", "json")  # the tikf messages themselves

    fox = decoded(run.rec, [*POSES, f"{t}/estimate/odometry", f"{t}/log"])
    tikf = json_messages(run.rec, [f"tikf/{SESSION}/truth", f"tikf/{SESSION}/estimate", f"{t}/error"])
    truths, ests = tikf[f"tikf/{SESSION}/truth"], tikf[f"tikf/{SESSION}/estimate"]
    assert len(truths) == run.doc["samples"] and len(ests) >= run.doc["samples"] - 2
    assert [xyz(m.pose) for m in fox[POSES[0]]] == [tuple(m["psm"][19:22]) for m in truths]  # the right arm, metres
    assert [xyz(m.pose) for m in fox[POSES[1]]] == [tuple(e["pos"]) for e in ests]
    assert [xyz(m.pose) for m in fox[POSES[2]]] == [tuple(e["zoh_pos"]) for e in ests]
    assert all(math.hypot(*xyz(m.pose)) < 1.0 for m in fox[POSES[0]])  # a hand's reach: metres, not mm
    odo = fox[f"{t}/estimate/odometry"]
    assert [list(np.diag(np.reshape(o.pose_covariance, (6, 6)))[:3]) for o in odo] == [e["var"] for e in ests]
    logs = [m.message for m in fox[f"{t}/log"]]
    trial = run.doc["trial"]
    assert any(s.startswith(f"trial {trial} run 0 starts") for s in logs) and f"trial {trial} run 0 ends" in logs

    err = tikf[f"{t}/error"]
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
    assert {k: (adv[k]["schemaName"], adv[k]["encoding"]) for k in POSES} == {
        k: ("foxglove.PoseInFrame", "protobuf") for k in POSES}
    recorded = decoded(run.rec, POSES)
    for k in POSES:
        schema = McapSchema(id=1, name=adv[k]["schemaName"], encoding=adv[k]["schemaEncoding"],
                            data=base64.b64decode(adv[k]["schema"]))
        decode = DecoderFactory().decoder_for("protobuf", schema)
        live = [xyz(decode(payload).pose) for _t, payload in c.got[k]]
        assert len(live) >= run.doc["samples"] // 2, (k, len(live))
        assert set(live) <= {xyz(m.pose) for m in recorded[k]}


def _field(msg, path: str):
    for part in path.split("."):
        msg = msg[part] if isinstance(msg, dict) else getattr(msg, part)
    return msg


def test_the_layout_names_topics_and_fields_the_recording_has(run):
    """Every topic of deploy/foxglove-layout.json (3D view, log, plots) is a channel of the demo's recording, and
    every plotted field path gives a number in its first message."""
    from pathlib import Path

    layout = json.loads((Path(__file__).resolve().parents[2] / "deploy" / "foxglove-layout.json").read_text())
    cfg = layout["configById"]
    with open(run.rec, "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert set(cfg["3D!tikf"]["topics"]) <= topics and cfg["RosOut!tikf"]["topicToRender"] in topics
    paths = [p["value"] for k, v in cfg.items() if k.startswith("Plot!") for p in v["paths"]]
    assert len(paths) == 12
    by_topic = defaultdict(list)
    for p in paths:
        topic, _, field = p.partition(".")
        assert topic in topics, p
        by_topic[topic].append(field)
    fox = decoded(run.rec, [t for t in by_topic if not t.endswith("/error")])
    fox.update(json_messages(run.rec, [t for t in by_topic if t.endswith("/error")]))
    for topic, fields in by_topic.items():
        for f in fields:
            assert isinstance(_field(fox[topic][0], f), float | int), (topic, f)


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
