"""The tikf command line as a user runs it: real processes, real files, clear errors without tracebacks."""

from __future__ import annotations

import json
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


@pytest.mark.parametrize("args, needle", [
    (["reproduce", "--data", "/nonexistent/jigsaws"], "/nonexistent/jigsaws"),
    (["reproduce", "--conditions", "nope.json"], "nope.json"),
    (["reproduce", "--seeds", "0"], "--seeds"),
    (["reproduce", "--rate-hz", "-5"], "--rate-hz"),
    (["reproduce", "--wrong-flag"], "unrecognized arguments"),
    (["sysid", "--data", "/nonexistent/x"], "/nonexistent/x"),
    (["network-shaper", "--cpus", "4095", "--connect-timeout-s", "0"], "--cpus 4095: CPU 4095 is not available"),
    (["patient-estimator", "--cpus", "one"], "--cpus"),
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
