"""ROS 2 bags in and out (tikf.data.rosbag, tikf.rosout, tikf convert): a trial written and read back is the same
trial; the official MCAP reader's ROS 2 decoder reads every message tikf writes under the real schema names; sysid
on bags gives the fits it gives on the text files; each kind of bad bag is one line naming it."""

from __future__ import annotations

import json
import shutil
import subprocess

import numpy as np
import pytest

from tikf.data import ros2msg as M
from tikf.data import rosbag
from tikf.data.columns import ARMS, column_slice
from tikf.data.synthetic import generate_trial
from tikf.errors import DataError
from tikf.pose import project
from tikf_services.launch import TIKF

START = rosbag.START_NS


def tikf(*args, timeout=300):
    p = subprocess.run([*TIKF, *map(str, args)], capture_output=True, text=True, timeout=timeout)
    return p.returncode, p.stdout, p.stderr


def assert_same_trial(a, b, rot_tol=1e-12):
    """Positions, velocities and grips bit for bit; rotations within ``rot_tol`` of the original's projection."""
    assert len(a) == len(b) and a.rate_hz == b.rate_hz
    for arm in ARMS:
        for q in ("pos", "linvel", "rotvel", "grip"):
            np.testing.assert_array_equal(a.get(f"{arm}.{q}"), b.get(f"{arm}.{q}"), err_msg=f"{arm}.{q}")
        R = project(a.get(f"{arm}.rot").reshape(-1, 3, 3))
        assert np.abs(b.get(f"{arm}.rot").reshape(-1, 3, 3) - R).max() < rot_tol, arm


def test_a_trial_written_as_a_bag_reads_back_the_same(tmp_path):
    """A synthetic trial through write_trial and read_bag: positions, velocities, grips equal, rotations to 1e-12 of
    its projection on SO(3), the name, task and user kept."""
    t = generate_trial(7, user="C", trial_no=2, duration_s=8.0)
    got = rosbag.read_bag(rosbag.write_trial(t, tmp_path / "t.mcap"))
    assert got.notes == [] and len(got.trials) == 1
    u = got.trials[0]
    assert (u.name, u.task, u.user) == (t.name, t.task, t.user)
    assert_same_trial(t, u)


def test_a_real_jigsaws_trial_round_trips_through_tikf_convert(tmp_path, jigsaws_dir):
    """tikf convert writes a real Suturing trial as a bag and the bag back as JIGSAWS text: the bag reads as the trial
    (rotations to 1e-12 of the projection; the text is JIGSAWS' 8 decimals)."""
    from tikf.data.jigsaws import load_dataset

    t = next(x for x in load_dataset(jigsaws_dir, task="Suturing", users="D").trials if x.name == "Suturing_D002")
    code, out, err = tikf("convert", jigsaws_dir, "--task", "Suturing", "--trials", "Suturing_D002", "--out",
                          tmp_path / "one.mcap")
    assert code == 0, err
    assert_same_trial(t, rosbag.read_bag(tmp_path / "one.mcap").trials[0])
    code, out, err = tikf("convert", tmp_path / "one.mcap", "--out", tmp_path / "jig")
    assert code == 0, err
    back = load_dataset(tmp_path / "jig", task="Suturing").trials[0]
    assert back.name == t.name and np.abs(back.kin[:, column_slice("psm_right.pos")] - t.get("psm_right.pos")).max() \
        < 1e-8


def test_the_official_ros2_decoder_reads_every_message_with_the_real_schemas(tmp_path):
    """mcap's reader with mcap_ros2's DecoderFactory decodes every message of a trial's bag and of a run's estimates
    bag; each schema is ros2msg under its real name, holding rosbag2's complete definition; messages are cdr."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from tikf.evaluate import run_detail
    from tikf.model import default_full
    from tikf.network import Condition
    from tikf.rosout import run_to_bag

    t = generate_trial(3, user="B", trial_no=1, duration_s=3.0)
    rosbag.write_trial(t, tmp_path / "trial.mcap")
    detail = run_detail(default_full(), t, Condition(delay_ms=100, jitter_ms=20, loss=0.1), (11, 12), "two-way")
    written = run_to_bag(detail, tmp_path / "run.mcap")
    want = {M.POSE_STAMPED, M.JOINT_STATE, M.TWIST_STAMPED, M.POSE_COV_STAMPED}
    seen, counts = set(), {}
    for name in ("trial.mcap", "run.mcap"):
        with open(tmp_path / name, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            n = 0
            for schema, channel, _msg, ros in reader.iter_decoded_messages():
                assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
                assert schema.data.decode() == M.definition(schema.name)
                assert ros.header.stamp.sec >= START // 10**9
                seen.add(schema.name)
                n += 1
            counts[name] = n
    assert seen == want
    assert counts == {"trial.mcap": len(t) * 4 * 3, "run.mcap": written}
    head = M.definition(M.POSE_STAMPED)
    assert head.startswith("# A Pose with reference coordinate frame and timestamp\n\nstd_msgs/Header header\nPose "
                           "pose\n\n" + "=" * 80 + "\nMSG: geometry_msgs/Pose\n")
    assert "\n" + "=" * 80 + "\nMSG: builtin_interfaces/Time\n" in head and "MSG: std_msgs/Header\n" in head


def test_the_estimates_bag_holds_the_run(tmp_path):
    """run_to_bag: /PSM1/tikf/now_cp is tikf's now (position and quaternion), its covariance the position variances
    and the tangent covariance in the world frame; /PSM1/measured_cp is the truth."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from tikf.evaluate import run_detail
    from tikf.model import default_full
    from tikf.network import Condition
    from tikf.pose import quat_to_rot
    from tikf.rosout import run_to_bag

    t = generate_trial(4, user="B", trial_no=1, duration_s=3.0)
    d = run_detail(default_full(), t, Condition(delay_ms=150, jitter_ms=30, loss=0.2), (5, 6), "two-way")
    run_to_bag(d, tmp_path / "run.mcap")
    with open(tmp_path / "run.mcap", "rb") as f:
        msgs = [m for m in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
            topics=["/PSM1/tikf/now_cp", "/PSM1/measured_cp"])]
    now = [m.decoded_message for m in msgs if m.channel.topic == "/PSM1/tikf/now_cp"]
    truth = [m.decoded_message for m in msgs if m.channel.topic == "/PSM1/measured_cp"]
    k = 40
    p = now[k].pose.pose.position
    np.testing.assert_array_equal([p.x, p.y, p.z], d["right"]["tikf"]["pos"][k])
    o = now[k].pose.pose.orientation
    q = d["right"]["tikf"]["q"][k]
    np.testing.assert_array_equal([o.w, o.x, o.y, o.z], q)
    C = np.array(now[k].pose.covariance).reshape(6, 6)
    np.testing.assert_array_equal(np.diag(C)[:3], d["right"]["tikf"]["var"][k])
    R = quat_to_rot(q)
    np.testing.assert_allclose(C[3:, 3:], R @ d["right"]["tikf"]["qcov"][k] @ R.T, rtol=0, atol=1e-18)
    tp = truth[k].pose.position
    np.testing.assert_array_equal([tp.x, tp.y, tp.z], d["right"]["truth"]["pos"][k])


def test_sysid_on_the_bags_gives_the_fits_of_the_text_files(tmp_path, jigsaws_dir):
    """tikf sysid on bags tikf convert made of 4 real Suturing trials (users B–E) reports the fits it reports on
    those text files: positions bit for bit, orientation and jaw to 1e-9 (rotations through their quaternions)."""
    jig = tmp_path / "jig" / "Suturing" / "kinematics" / "AllGestures"
    jig.mkdir(parents=True)
    src = jigsaws_dir / "Suturing" / "kinematics" / "AllGestures"
    for name in ("B001", "C001", "D001", "E001"):
        shutil.copy(src / f"Suturing_{name}.txt.gz", jig)
    code, _o, err = tikf("convert", tmp_path / "jig", "--out", tmp_path / "bags")
    assert code == 0, err
    reports = []
    for data in (tmp_path / "jig", tmp_path / "bags"):
        code, out, err = tikf("sysid", "--data", data, "--families", "ss", "--json", "--out",
                              tmp_path / f"{data.name}.json")
        assert code == 0, err
        reports.append(json.loads(out)["report"])
    a, b = reports
    for key in a:
        if key in ("data", "source", "warnings"):
            continue
        _close(a[key], b[key], key)
    ma, mb = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("jig", "bags"))
    _close(ma["instruments"], mb["instruments"], "model")


def _close(x, y, where: str) -> None:
    """Equal structures, floats within 1e-9 (relative, or absolute near 0); timings (``*_s``) left out."""
    if isinstance(x, dict):
        assert set(x) == set(y), where
        for k in x:
            if not k.endswith("_s"):
                _close(x[k], y[k], f"{where}.{k}")
    elif isinstance(x, list):
        assert len(x) == len(y), where
        for i, (u, v) in enumerate(zip(x, y, strict=True)):
            _close(u, v, f"{where}[{i}]")
    elif isinstance(x, float) and isinstance(y, float):
        assert abs(x - y) <= 1e-9 * max(1.0, abs(x)), f"{where}: {x} != {y}"
    else:
        assert x == y, f"{where}: {x!r} != {y!r}"


# --- topic maps and the dVRK 1.x names ----------------------------------------------------------------------------
def _write(path, trial, topics_of, with_velocity=True):
    """``trial`` as a bag with ``topics_of(arm)``'s topic names."""
    t = START + np.round(np.arange(len(trial)) * (1e9 / trial.rate_hz)).astype(np.int64)
    with rosbag.BagWriter(path) as w:
        for k, tk in enumerate(t.tolist()):
            for arm in ARMS:
                tp = topics_of(arm)
                w.write(tp["pose"], M.POSE_STAMPED, rosbag.pose_msg(tk, "world", trial.get(f"{arm}.pos")[k],
                                                                     trial.get(f"{arm}.rot")[k].reshape(3, 3)), tk)
                w.write(tp["grip"], M.JOINT_STATE, rosbag.joint_msg(tk, "j", trial.get(f"{arm}.grip")[k, 0]), tk)
                if with_velocity and "velocity" in tp:
                    v, r = trial.get(f"{arm}.linvel")[k], trial.get(f"{arm}.rotvel")[k]
                    w.write(tp["velocity"], M.TWIST_STAMPED, rosbag.twist_msg(tk, "world", v, r), tk)
    return path


def test_dvrk1_names_are_read_and_velocities_come_from_differences(tmp_path):
    """A bag with the dVRK 1.x names (no velocity topics) reads as the trial, its velocities the central differences
    of the positions (and of the rotations, in the world frame)."""
    from tikf import pose

    t = generate_trial(5, user="B", trial_no=1, duration_s=4.0)
    u = rosbag.read_bag(_write(tmp_path / "v1.mcap", t, rosbag.dvrk1_topics)).trials[0]
    assert u.meta["bag"]["convention"] == "dvrk1"
    for arm in ARMS:
        np.testing.assert_array_equal(u.get(f"{arm}.pos"), t.get(f"{arm}.pos"))
        np.testing.assert_array_equal(u.get(f"{arm}.linvel"), np.gradient(t.get(f"{arm}.pos"), 1 / 30, axis=0))
        R = u.get(f"{arm}.rot").reshape(-1, 3, 3)
        w = pose.log(R[2] @ R[0].T) / (2 / 30)
        np.testing.assert_allclose(u.get(f"{arm}.rotvel")[1], w, rtol=1e-12)


def test_a_topic_map_file_names_which_psm_is_which(tmp_path):
    """A bag whose right instrument is PSM2 reads swapped by default and as the trial with a TOML (or JSON) map that
    says psm_right = PSM2, psm_left = PSM1."""
    t = generate_trial(6, user="B", trial_no=1, duration_s=3.0)
    swap = {"psm_right": "PSM2", "psm_left": "PSM1"}
    path = rosbag.write_trial(t, tmp_path / "swapped.mcap", arm_names=swap)
    plain = rosbag.read_bag(path).trials[0]
    np.testing.assert_array_equal(plain.get("psm_left.pos"), t.get("psm_right.pos"))
    (tmp_path / "map.toml").write_text('[arms]\npsm_right = "PSM2"\npsm_left = "PSM1"\n')
    (tmp_path / "map.json").write_text(json.dumps({"topics": {"psm_right": {"pose": "/PSM2/measured_cp",
                                                                          "grip": "/PSM2/jaw/measured_js",
                                                                          "velocity": "/PSM2/measured_cv"},
                                                            "psm_left": {"pose": "/PSM1/measured_cp",
                                                                         "grip": "/PSM1/jaw/measured_js",
                                                                         "velocity": "/PSM1/measured_cv"}}}))
    for name in ("map.toml", "map.json"):
        assert_same_trial(t, rosbag.read_bag(path, topic_map=rosbag.load_topic_map(tmp_path / name)).trials[0])
    (tmp_path / "bad.toml").write_text('[arms]\npsm_middle = "PSM3"\n')
    with pytest.raises(DataError, match="bad.toml: 'arms' maps arms"):
        rosbag.load_topic_map(tmp_path / "bad.toml")


def test_a_slower_bag_is_interpolated_between_neighbours(tmp_path):
    """A bag at 10 Hz read at 30 Hz: every third sample is a message as it is, the two between the linear (Slerp for
    the rotation) interpolation of its neighbours."""
    t = generate_trial(8, user="B", trial_no=1, duration_s=3.0, rate_hz=10.0)
    u = rosbag.read_bag(rosbag.write_trial(t, tmp_path / "10hz.mcap"), rate_hz=30.0).trials[0]
    assert len(u) == 3 * (len(t) - 1) + 1
    p, q = t.get("psm_right.pos"), u.get("psm_right.pos")
    np.testing.assert_array_equal(q[::3], p)
    w = np.round(1e9 / 30) / 1e8  # sample 1's stamp (ns, rounded) between the messages at 0 and 100 ms
    np.testing.assert_allclose(q[1::3], p[:-1] + w * (p[1:] - p[:-1]), rtol=0, atol=1e-15)
    R = u.get("psm_right.rot").reshape(-1, 3, 3)
    from tikf.pose import geodesic

    whole = geodesic(R[0:-1:3], R[3::3])
    np.testing.assert_allclose(geodesic(R[0:-1:3], R[1::3]), w * whole, rtol=1e-9, atol=1e-12)


# --- bad bags: one clear line each -------------------------------------------------------------------------------
def _bad_bags(tmp):
    """name -> (path, the line's words) for every kind of bad bag."""
    t = generate_trial(9, user="B", trial_no=1, duration_s=1.0)
    out = {}
    (tmp / "text.mcap").write_text("hello, not a bag\n")
    out["not MCAP"] = (tmp / "text.mcap", "not an MCAP file")
    from mcap.writer import Writer

    with open(tmp / "json.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("geometry_msgs/msg/PoseStamped", "jsonschema", b"{}")
        cid = w.register_channel("/PSM1/measured_cp", "json", sid)
        w.add_message(cid, log_time=1, publish_time=1, data=b"{}")
        w.finish()
    out["not ROS 2"] = (tmp / "json.mcap", "not a ROS 2 bag: its messages are encoded json")
    _write(tmp / "no_mtm.mcap", t, lambda a: rosbag.dvrk2_topics(a) if a.startswith("psm") else
           {"pose": f"/other/{a}", "grip": f"/other/{a}/g"})
    out["topic absent"] = (tmp / "no_mtm.mcap", "needed topic absent: neither /MTML/measured_cp nor /MTMR/measured_cp")
    with rosbag.BagWriter(tmp / "type.mcap") as w:
        for arm in ARMS:
            tp = rosbag.dvrk2_topics(arm)
            w.write(tp["pose"], M.JOINT_STATE, rosbag.joint_msg(START, "x", 0.0), START)
            w.write(tp["grip"], M.JOINT_STATE, rosbag.joint_msg(START, "x", 0.0), START)
    out["wrong type"] = (tmp / "type.mcap", "is sensor_msgs/msg/JointState, expected geometry_msgs/msg/PoseStamped")
    with rosbag.BagWriter(tmp / "back.mcap") as w:  # received in order (log time), stamped out of order
        for k in range(len(t)):
            for arm in ARMS:
                tp = rosbag.dvrk2_topics(arm)
                log = START + k * 33_333_333
                stamp = START + (k if arm != "psm_left" or k != 5 else 2) * 33_333_333
                w.write(tp["pose"], M.POSE_STAMPED, rosbag.pose_msg(stamp, "w", t.get(f"{arm}.pos")[k], np.eye(3)),
                        log)
                w.write(tp["grip"], M.JOINT_STATE, rosbag.joint_msg(log, "j", 0.0), log)
    out["stamps backwards"] = (tmp / "back.mcap", "/PSM2/measured_cp: header stamps go backwards at message 5")
    with rosbag.BagWriter(tmp / "empty.mcap"):
        pass
    out["empty"] = (tmp / "empty.mcap", "the bag holds no messages")
    return out


@pytest.mark.parametrize("kind", ["not MCAP", "not ROS 2", "topic absent", "wrong type", "stamps backwards", "empty"])
def test_a_bad_bag_is_one_line_naming_it(tmp_path, kind):
    """tikf convert on each kind of bad bag: exit 2 and one line on stderr naming the bag and the fault, no
    traceback."""
    path, words = _bad_bags(tmp_path)[kind]
    code, out, err = tikf("convert", path, "--out", tmp_path / "out")
    assert code == 2, (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and words in lines[0], err
    assert "Traceback" not in err


def test_a_gap_splits_the_trial_and_is_one_line(tmp_path):
    """A bag whose PSM1 stream stops for 1.03 s: tikf convert says so in one line (where, how long, the bound, the
    pieces) and writes two trials; read_bag gives the pieces on either side, nothing interpolated across."""
    t = generate_trial(10, user="B", trial_no=1, duration_s=6.0)
    keep = np.r_[0:60, 90:len(t)]

    def topics_of(arm):
        return rosbag.dvrk2_topics(arm)

    path = tmp_path / "Suturing_B009.mcap"
    stamps = START + np.round(np.arange(len(t)) * (1e9 / 30)).astype(np.int64)
    with rosbag.BagWriter(path) as w:
        for k, tk in enumerate(stamps.tolist()):
            for arm in ARMS:
                if arm == "psm_right" and k not in set(keep):
                    continue
                tp = topics_of(arm)
                w.write(tp["pose"], M.POSE_STAMPED, rosbag.pose_msg(tk, "w", t.get(f"{arm}.pos")[k],
                                                                     t.get(f"{arm}.rot")[k].reshape(3, 3)), tk)
                w.write(tp["grip"], M.JOINT_STATE, rosbag.joint_msg(tk, "j", t.get(f"{arm}.grip")[k, 0]), tk)
    got = rosbag.read_bag(path)
    assert [x.name for x in got.trials] == ["Suturing_B009.part1", "Suturing_B009.part2"]
    assert [len(x) for x in got.trials] == [60, len(t) - 90]
    np.testing.assert_array_equal(got.trials[1].get("psm_right.pos"), t.get("psm_right.pos")[90:])
    code, out, err = tikf("convert", path, "--out", tmp_path / "jig")
    assert code == 0, err
    lines = err.strip().splitlines()
    said = "gap of 1.033 s on /PSM1/jaw/measured_js, /PSM1/measured_cp at 1.967 s (more than --max-gap-ms 100)"
    assert len(lines) == 1 and said in lines[0] and "split there" in lines[0], err
    assert len(list((tmp_path / "jig").rglob("*.txt"))) == 2


def test_a_live_recording_converts_to_a_ros2_bag(tmp_path):
    """tikf convert on a tikf recording (control, truth and estimate messages as the monitor records them) writes a
    bag whose truth poses are the recording's (position, the rotation's quaternion) and whose now_cp is the estimate
    with its variances and the identity orientation, every message decoded by the official ROS 2 decoder."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from tikf.data.columns import column_names
    from tikf.pose import quat, quat_to_rot
    from tikf.recording import Recorder
    from tikf.rosout import ROT_UNKNOWN

    t = generate_trial(11, user="B", trial_no=1, duration_s=1.0)
    cols = list(column_names()[38:])
    t0 = 1_700_000_000 * 10**9
    rec = tmp_path / "session.mcap"
    with Recorder(rec) as r:
        ch = {s: r.channel(f"tikf/demo/{s}", s, {"type": "object"}) for s in ("control", "truth", "estimate")}
        r.write(ch["control"], {"event": "start", "trial": t.name, "rate_hz": 30.0, "n_samples": len(t),
                                "start_time_ns": t0, "arm": "right", "psm_columns": cols}, t0, t0)
        for k in range(len(t)):
            row = [float(x) for x in t.kin[k, 38:]]
            r.write(ch["truth"], {"seq": k, "command_seq": k, "sample_time_ns": k * 33_333_333, "psm": row,
                                  "psm_commanded": row}, t0 + k, t0 + k)
            p = t.get("psm_right.pos")[k].tolist()
            r.write(ch["estimate"], {"step": k, "pos": p, "var": [1e-8, 2e-8, 3e-8], "commanded_pos": p,
                                     "commanded_var": [1e-9] * 3, "zoh_pos": p, "dr_pos": p}, t0 + k, t0 + k)
    code, out, err = tikf("convert", rec, "--out", tmp_path / "ros2.mcap")
    assert code == 0 and "tikf recording" in out, err
    with open(tmp_path / "ros2.mcap", "rb") as f:
        msgs = list(make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    by = {}
    for m in msgs:
        by.setdefault(m.channel.topic, []).append(m.decoded_message)
    assert len(by["/PSM1/measured_cp"]) == len(by["/PSM2/measured_cp"]) == len(by["/PSM1/tikf/now_cp"]) == len(t)
    k = 12
    tp = by["/PSM1/measured_cp"][k].pose
    np.testing.assert_array_equal([tp.position.x, tp.position.y, tp.position.z], t.get("psm_right.pos")[k])
    q = [tp.orientation.w, tp.orientation.x, tp.orientation.y, tp.orientation.z]
    np.testing.assert_allclose(quat_to_rot(np.array(q)), project(t.get("psm_right.rot")[k].reshape(3, 3)), atol=1e-12)
    np.testing.assert_allclose(q, quat(project(t.get("psm_right.rot")[k].reshape(3, 3))), atol=0)
    now = by["/PSM1/tikf/now_cp"][k]
    C = np.array(now.pose.covariance).reshape(6, 6)
    assert np.diag(C).tolist() == [1e-8, 2e-8, 3e-8, ROT_UNKNOWN, ROT_UNKNOWN, ROT_UNKNOWN]
    assert now.header.stamp.sec * 10**9 + now.header.stamp.nanosec == t0 + k * 33_333_333
    assert by["/PSM2/jaw/measured_js"][k].position[0] == t.get("psm_left.grip")[k, 0]


def test_select_trial_reads_a_bag(tmp_path):
    """The live services' trial (tikf.data.source.select_trial, as demo --data gives it) from a bag file or a folder
    of bags: the trial written, by name or the first."""
    from tikf.data.source import select_trial

    a = generate_trial(12, user="B", trial_no=1, duration_s=2.0)
    b = generate_trial(13, user="C", trial_no=2, duration_s=2.0)
    for t in (a, b):
        rosbag.write_trial(t, tmp_path / rosbag.bag_name(t))
    assert_same_trial(a, select_trial(str(tmp_path / rosbag.bag_name(a))))
    assert_same_trial(b, select_trial(str(tmp_path), task="Suturing", trial=b.name))
    assert select_trial(str(tmp_path)).name == min(a.name, b.name)
