"""The tikf command line as a user runs it: real processes, real files, clear errors without tracebacks."""

from __future__ import annotations

import json
import os
import subprocess

import pytest

from tikf_services.launch import TIKF


def tikf(*args, cwd=None, timeout=600):
    """Run the installed CLI in a subprocess; return (exit code, stdout, stderr)."""
    p = subprocess.run([*TIKF, *map(str, args)], capture_output=True, text=True,
                       cwd=cwd, timeout=timeout)
    return p.returncode, p.stdout, p.stderr


def test_reproduce_on_embedded_default(tmp_path):
    """`tikf reproduce` with no data runs on the synthetic dataset, prints one JSON document with every
    table1 condition, saves the figure, and the delay-aware filter beats showing the newest sample (zoh)
    on every lossy condition."""
    code, out, err = tikf("reproduce", "--seeds", "2", "--json", "--out", tmp_path)
    assert code == 0, err
    doc = json.loads(out)
    assert len(doc["conditions"]) == 7 and doc["seed"] == 0 and doc["model"]["leave_one_user_out"]
    assert (tmp_path / "reproduce.png").stat().st_size > 10_000
    for row in doc["conditions"]:
        assert row["tikf"]["fit_pct"]["mean"] > 99.0
        if row["loss"] > 0:
            assert row["tikf"]["fit_pct"]["mean"] > row["zoh"]["fit_pct"]["mean"]
    assert "Traceback" not in err


def test_results_runs_every_combination_and_reuses_them(tmp_path):
    """`tikf results` runs reproduce for every task, profile and condition set asked for (leave-one-user-out, both
    instruments in one evaluation), writes each run's JSON (every instrument's position, orientation and jaw) and a
    summary with an overview row per run and instrument; `--reuse` reads them back instead of running them again and
    writes the same summary."""
    data = tmp_path / "data"
    assert tikf("synth", "--out", data, "--users", "BCD", "--trials-per-user", "1", "--duration-s", "20")[0] == 0
    args = ["results", "--data", data, "--tasks", "Synthetic", "--profiles", "paper,two-way",
            "--conditions", "table1", "--seeds", "1", "--family", "arx", "--out", tmp_path / "r"]
    code, out, err = tikf(*args)
    assert code == 0, err
    summary = (tmp_path / "r" / "summary.md").read_text()
    for profile in ("paper", "two-way"):
        doc = json.loads((tmp_path / "r" / "Synthetic" / f"{profile}-table1" / "reproduce.json").read_text())
        assert doc["profile"] == profile and len(doc["conditions"]) == 7 and doc["data"]["instruments"] == \
            ["right", "left"]
        for side in ("right", "left"):
            assert f"| Synthetic | {side} | {profile} | table1 |" in summary
            assert set(doc["conditions"][1]["instruments"][side]) == {"position", "orientation", "jaw"}
            assert doc["conditions"][1]["instruments"][side]["orientation"]["tikf"]["rmse_deg"] >= 0
        assert summary.count("orientation and jaw") >= 2
    mtime = (tmp_path / "r" / "Synthetic" / "paper-table1" / "reproduce.json").stat().st_mtime_ns
    code, out, err = tikf(*args, "--reuse")
    assert code == 0, err
    assert (tmp_path / "r" / "Synthetic" / "paper-table1" / "reproduce.json").stat().st_mtime_ns == mtime
    assert (tmp_path / "r" / "summary.md").read_text() == summary


def test_synth_sysid_reproduce_round_trip(tmp_path):
    """A dataset written by `tikf synth` is read back by `tikf sysid`, whose exported model drives
    `tikf reproduce --model` (the table is printed)."""
    data = tmp_path / "data"
    assert tikf("synth", "--out", data, "--users", "BCD", "--trials-per-user", "2", "--duration-s", "30")[0] == 0
    code, out, err = tikf("sysid", "--data", data, "--task", "Synthetic", "--families", "arx,ss",
                          "--out", tmp_path / "m.json")
    assert code == 0, err
    assert (tmp_path / "m.json").is_file() and (tmp_path / "m.png").is_file()
    code, out, err = tikf("reproduce", "--data", data, "--task", "Synthetic", "--model", tmp_path / "m.json",
                          "--seeds", "1", "--out", tmp_path / "o")
    assert code == 0, err
    assert "tikf (now) fit" in out and "j5/d7" not in err


def test_sysid_says_which_trials_lack_rotations(tmp_path):
    """`tikf sysid` on files of which one lacks rotation columns names that trial in one stderr line and still
    identifies the orientation from the others; where no trial has them the instrument is written position-only
    (said in one line), and `--pose require` refuses with one line naming the trial."""
    import dataclasses

    from tikf.data.columns import column_slice
    from tikf.data.synthetic import generate_dataset, write_dataset
    from tikf.model import Model

    trials = generate_dataset(seed=4, users="BC", trials_per_user=2, duration_s=8.0)

    def zeroed(t):
        kin = t.kin.copy()
        kin[:, column_slice("psm_right.rot")] = 0.0
        return dataclasses.replace(t, kin=kin)

    run = ["sysid", "--task", "Synthetic", "--families", "arx", "--arm", "right"]
    write_dataset(tmp_path / "one", [zeroed(trials[0]), *trials[1:]])
    code, out, err = tikf(*run, "--data", tmp_path / "one", "--out", tmp_path / "one.json")
    assert code == 0, err
    lines = [ln for ln in err.splitlines() if "rot" in ln]
    assert len(lines) == 1 and trials[0].name in lines[0] and "left out of psm_right's orientation" in lines[0]
    assert Model.load(tmp_path / "one.json").instrument("right").orientation is not None
    write_dataset(tmp_path / "none", [zeroed(t) for t in trials])
    code, out, err = tikf(*run, "--data", tmp_path / "none", "--out", tmp_path / "none.json")
    assert code == 0 and "psm_right: no trial with usable psm_right.rot" in err
    ins = Model.load(tmp_path / "none.json").instrument("right")
    assert ins.orientation is None and ins.jaw is not None
    code, out, err = tikf(*run, "--data", tmp_path / "none", "--pose", "require", "--out", tmp_path / "x.json")
    assert code == 2 and trials[0].name in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_sysid_both_instruments_on_the_real_data(tmp_path):
    """`tikf sysid --arm both --out m.json` on real JIGSAWS Suturing writes a tikf.model/2 file with both
    instruments, each driven by the crossed master and carrying orientation and jaw maps, and both figures."""
    from support import jigsaws_task

    from tikf.model import Model

    data = jigsaws_task("Suturing").parent
    code, out, err = tikf("sysid", "--data", data, "--users", "BCD", "--families", "arx", "--arm", "both",
                          "--out", tmp_path / "m.json")
    assert code == 0, err
    m = Model.load(tmp_path / "m.json")
    assert m.schema_ == "tikf.model/2" and m.sides == ("right", "left") and not m.position_only
    assert {s: m.instrument(s).mtm for s in m.sides} == {"right": "mtm_left", "left": "mtm_right"}
    assert all(m.instrument(s).orientation and m.instrument(s).jaw for s in m.sides)
    assert (tmp_path / "m.png").is_file() and (tmp_path / "m-pose.png").is_file()
    assert "orientation of psm_left from mtm_right" in out and "jaw of psm_right from mtm_left" in out


@pytest.mark.parametrize("args, needle", [
    (["reproduce", "--data", "/nonexistent/jigsaws"], "/nonexistent/jigsaws"),
    (["reproduce", "--conditions", "nope.json"], "nope.json"),
    (["reproduce", "--seeds", "0"], "--seeds"),
    (["reproduce", "--rate-hz", "-5"], "--rate-hz"),
    (["reproduce", "--wrong-flag"], "unrecognized arguments"),
    (["sysid", "--data", "/nonexistent/x"], "/nonexistent/x"),
    (["network-shaper", "--cpus", "4095", "--connect-timeout-s", "0"], "--cpus 4095: CPU 4095 is not available"),
    (["patient-estimator", "--cpus", "one"], "--cpus"),
    (["demo", "--listen", "nowhere"], "--listen nowhere: expected HOST:PORT"),
    (["demo", "--insecure", "--listen", "tls/127.0.0.1:7447"], "listens on tcp/, not tls/"),
    (["demo", "--insecure", "--foxglove", "127.0.0.1:notaport"], "--foxglove '127.0.0.1:notaport': expected HOST:PORT"),
    (["demo", "--insecure", "--record", __file__], "exists; a recording is never overwritten"),
])
def test_bad_input_is_a_clear_error(args, needle):
    """A wrong flag or a missing input exits 2 with one line naming it, never a traceback."""
    code, out, err = tikf(*args, timeout=120)
    assert code == 2
    assert needle in err and "Traceback" not in err


def test_bad_model_file_is_a_clear_error(tmp_path):
    """A malformed model file is refused with its name and the fault."""
    bad = tmp_path / "model.json"
    bad.write_text('{"schema": "tikf.model/1", "family": "arx"}')
    code, _, err = tikf("reproduce", "--model", bad, timeout=120)
    assert code == 2 and "model.json" in err and "Traceback" not in err
    bad.write_text("not json")
    code, _, err = tikf("reproduce", "--model", bad, timeout=120)
    assert code == 2 and "model.json" in err and "Traceback" not in err


def test_bad_file_in_data_dir_is_reported_not_fatal(tmp_path):
    """A directory with one corrupt trial still runs on the good ones and names the bad file on stderr."""
    data = tmp_path / "data"
    assert tikf("synth", "--out", data, "--users", "BC", "--trials-per-user", "2", "--duration-s", "20")[0] == 0
    ag = data / "Synthetic" / "kinematics" / "AllGestures"
    (ag / "Synthetic_C009.txt").write_text("1 2 3\n")
    code, out, err = tikf("reproduce", "--data", data, "--task", "Synthetic", "--seeds", "1", "--out", tmp_path / "o")
    assert code == 0, err
    assert "Synthetic_C009.txt" in err and "Traceback" not in err


def test_help_lists_every_subcommand_and_each_prints_its_own():
    """`tikf --help` names every subcommand, and `tikf <name> --help` prints usage and exits 0 for each (a
    description with a bare % once made `tikf monitor --help` fail)."""
    from tikf_services.cli import DELEGATED

    code, out, err = tikf("--help", timeout=120)
    names = ["reproduce", "sysid", "synth", "bench", *DELEGATED]
    assert code == 0 and all(f"    {n}" in out for n in names), out
    for name in names:
        code, out, err = tikf(name, "--help", timeout=120)
        assert code == 0 and out.startswith("usage:") and "Traceback" not in err, (name, err)


def test_precedence_through_a_real_service_process(tmp_path):
    """A service process resolves defaults < --config file < TIKF_ variables < flags, lists comma-separated in
    the environment (`--print-config` shows the result)."""
    f = tmp_path / "shaper.toml"
    f.write_text('delay-ms = 1\njitter_ms = 2\nloss = 0.3\nsession = "file"\n')
    env = {**os.environ, "TIKF_JITTER_MS": "4", "TIKF_SESSION": "env", "TIKF_CPUS": "0,0"}
    p = subprocess.run([*TIKF, "network-shaper", "--config", str(f), "--session", "flag", "--print-config"],
                       capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 0, p.stderr
    cfg = json.loads(p.stdout)
    assert (cfg["delay_ms"], cfg["jitter_ms"], cfg["loss"], cfg["session"], cfg["cpus"]) == (1, 4, 0.3, "flag", [0, 0])


@pytest.mark.parametrize("args, env, needle", [
    (["network-shaper", "--print-config"], {"TIKF_LOSS": "lots"}, "environment TIKF_LOSS: "),
    (["monitor", "--print-config"], {"TIKF_DISPLAY": "perhaps"}, "environment TIKF_DISPLAY: "),
    (["network-shaper", "--config", "/nonexistent/c.json"], {}, "--config /nonexistent/c.json: cannot read"),
    (["demo", "--loss", "3"], {}, "--loss: "),
    (["demo", "--duration", "0"], {}, "--duration-s: "),
    (["soak", "--duration", "5"], {}, "--duration: "),
    (["soak", "--sessions", "many"], {}, "--sessions: "),
    (["hosts", "sideways"], {}, "ACTION: "),
    (["report", "x.mcap", "--window-s", "0"], {}, "--window-s: "),
])
def test_bad_setting_of_a_service_or_tool_names_its_source(args, env, needle):
    """A bad environment variable, config file or tool flag exits 2 with one line naming it, no traceback."""
    p = subprocess.run([*TIKF, *args], capture_output=True, text=True, env={**os.environ, **env}, timeout=120)
    assert p.returncode == 2 and needle in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


def test_bad_config_file_of_a_service_is_named(tmp_path):
    """A malformed config file, or one with an unknown setting, stops the service with one line naming the file."""
    bad = tmp_path / "c.json"
    for text, needle in (("{nope", "not valid JSON"), ('{"delay": 3}', "unknown setting 'delay'")):
        bad.write_text(text)
        code, _, err = tikf("network-shaper", "--config", bad, "--print-config", timeout=120)
        assert code == 2 and f"--config {bad}: {needle}" in err and "Traceback" not in err, err


def test_a_launched_child_reads_its_typed_config_and_keeps_other_variables(tmp_path, monkeypatch):
    """A child started by the launcher runs `tikf <service> --config FILE` with the tool's typed configuration: a
    TIKF_ variable for a field the tool set does not override it, one for another field still applies."""
    from tikf_services.launch import Children
    from tikf_services.network_shaper import ShaperConfig

    monkeypatch.setenv("TIKF_SESSION", "elsewhere")
    monkeypatch.setenv("TIKF_JITTER_MS", "4")
    with Children(tmp_path) as kids:
        kids.start("shaper", "network-shaper", ShaperConfig(session="mine", delay_ms=3), "--print-config")
        assert kids.wait("shaper", 60) == 0
    cfg = json.loads((tmp_path / "shaper.log").read_text())
    assert (cfg["session"], cfg["delay_ms"], cfg["jitter_ms"]) == ("mine", 3.0, 4.0)
    assert json.loads((tmp_path / "children.json").read_text()).keys() == {"shaper"}


def test_children_fail_fast_and_are_all_stopped(tmp_path):
    """Waiting on one child fails fast when another fails, naming it with the end of its log; stopping ends every
    child — with whatever it started, its process group — and reports the exit codes."""
    import sys
    import time

    from tikf.errors import TikfError
    from tikf_services.launch import Children

    kids = Children(tmp_path)
    try:
        kids.start_command("sleeper", [sys.executable, "-c", "import subprocess, sys, time; subprocess.Popen("
                                       "[sys.executable, '-c', 'import time; time.sleep(60)']); time.sleep(60)"])
        kids.start_command("failing", [sys.executable, "-c", "print('bad input'); raise SystemExit(3)"])
        assert kids.wait("failing", 30, check=False) == 3
        assert kids.wait("sleeper", 0.5, check=False) is None
        t = time.monotonic()
        with pytest.raises(TikfError, match=r"failing exited with 3: bad input"):
            kids.wait("sleeper", 30)
        assert time.monotonic() - t < 5
    finally:
        codes = kids.stop_all(5.0)
    assert codes == {"sleeper": -15, "failing": 3} and kids.left() == []
    deadline = time.monotonic() + 5  # the grandchild got SIGTERM too; it may take a moment to go
    while _live_group_members(kids.procs["sleeper"].pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _live_group_members(kids.procs["sleeper"].pid), "the sleeper's own child outlived it"


def _live_group_members(pgid: int) -> list[int]:
    """The processes of group ``pgid`` that are not zombies."""
    out = subprocess.run(["pgrep", "-g", str(pgid)], capture_output=True, text=True).stdout.split()
    live = []
    for pid in out:
        try:
            state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":
            live.append(int(pid))
    return live
