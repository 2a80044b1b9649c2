"""Files and folders a command cannot write: one line naming the path and why, a non-zero exit, no traceback, and
nothing half-written left looking complete (tikf.fileio). The paths fail for root too: /dev/full (a device that
is always full), a path under a regular file, /proc."""

from __future__ import annotations

import os
import subprocess

import pytest

from tikf.errors import OutputError
from tikf.fileio import atomic_output, ensure_dir, write_bytes_atomic, write_text_atomic
from tikf_services.launch import TIKF


def tikf(*args, timeout=180):
    """Run the installed CLI; return (exit code, stdout, stderr)."""
    p = subprocess.run([*TIKF, *map(str, args)], capture_output=True, text=True, timeout=timeout)
    return p.returncode, p.stdout, p.stderr


def leftovers(folder) -> list[str]:
    """Temporary or partial files in ``folder`` (recursively)."""
    return sorted(str(p) for p in folder.rglob("*") if p.name.endswith((".tmp", ".partial")))


# --- the helper -----------------------------------------------------------------------------------------------
def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    """An error inside the block, or a rename that fails, leaves the old file as it was and no temporary."""
    path = tmp_path / "doc.json"
    write_text_atomic(path, "old\n")
    with pytest.raises(RuntimeError), atomic_output(path) as f:
        f.write(b"half of the new")
        raise RuntimeError("stopped half-way")
    monkeypatch.setattr(os, "replace", lambda *_: (_ for _ in ()).throw(OSError(28, "No space left on device")))
    with pytest.raises(OutputError, match=f"^{path}: cannot write it \\(No space left on device\\)$"):
        write_text_atomic(path, "new\n")
    assert path.read_text() == "old\n" and sorted(os.listdir(tmp_path)) == ["doc.json"]


def test_writes_follow_links_make_folders_and_keep_a_key_private(tmp_path):
    """A symbolic link's target is replaced (the link stays), missing folders are made, mode 0o600 holds."""
    target = tmp_path / "real.txt"
    target.write_text("old")
    (tmp_path / "link.txt").symlink_to(target)
    write_text_atomic(tmp_path / "link.txt", "new")
    assert (tmp_path / "link.txt").is_symlink() and target.read_text() == "new"
    key = write_bytes_atomic(tmp_path / "a" / "b" / "key.pem", b"secret", mode=0o600)
    assert key.read_bytes() == b"secret" and key.stat().st_mode & 0o777 == 0o600


@pytest.mark.parametrize("make, problem", [
    (lambda d: "/dev/full", "/dev/full: cannot write it (No space left on device)"),
    (lambda d: "/dev/full/x", "/dev/full/x: cannot create its folder (/dev/full is not a folder)"),
    (lambda d: d / "file" / "x", "file/x: cannot create its folder ("),
    (lambda d: d, ": cannot write it (it is a folder)"),
])
def test_unwritable_paths_are_one_output_error(tmp_path, make, problem):
    """Each unwritable path is an OutputError that names it (after the flag) and says why; nothing is left."""
    (tmp_path / "file").write_text("a regular file")
    with pytest.raises(OutputError) as e:
        write_text_atomic(make(tmp_path), "x", "--out")
    assert str(e.value).startswith("--out ") and problem in str(e.value) and "\n" not in str(e.value)
    assert leftovers(tmp_path) == []


def test_ensure_dir_names_what_is_in_the_way(tmp_path):
    """A folder under a file, or where a file is, cannot be made: the message says which path is the file."""
    (tmp_path / "file").write_text("")
    with pytest.raises(OutputError, match=f"--out {tmp_path}/file/x: cannot create it \\({tmp_path}/file is not"):
        ensure_dir(tmp_path / "file" / "x", "--out")
    with pytest.raises(OutputError, match="a file of that name is there"):
        ensure_dir(tmp_path / "file", "--out")
    assert ensure_dir(tmp_path / "new" / "deep").is_dir()


# --- the commands ---------------------------------------------------------------------------------------------
SMALL_SYSID = ("sysid", "--families", "arx", "--users", "BC")


@pytest.mark.parametrize("args, needle", [
    ([*SMALL_SYSID, "--out", "/dev/full"], "--out /dev/full: cannot write it (No space left on device)"),
    ([*SMALL_SYSID, "--out", "/dev/full/m.json"], "--out /dev/full/m.json: cannot create its folder"),
    ([*SMALL_SYSID, "--out", "/proc/m.json"], "--out /proc/m.json: cannot write it"),
    (["reproduce", "--out", "/dev/full/x"], "--out /dev/full/x: cannot create it (/dev/full is not a folder)"),
    (["reproduce", "--out", "{tmp}/file/x"], "--out {tmp}/file/x: cannot create it ({tmp}/file is not a folder)"),
    (["results", "--data", "{tmp}", "--out", "/dev/full/x"], "--out /dev/full/x: cannot create it"),
    (["reproduce", "--bag", "/dev/full/x.mcap"], "--bag /dev/full/x.mcap: cannot create its folder"),
    (["sweep", "--data", "{tmp}", "--out", "/dev/full/x"], "--out /dev/full/x: cannot create it"),
    (["convert", "synthetic", "--out", "/dev/full/x"], "--out /dev/full/x: cannot create it"),
    (["convert", "synthetic", "--out", "/dev/full/x.mcap"], "--out /dev/full/x.mcap: cannot create its folder"),
    (["synth", "--out", "/dev/full"], "--out /dev/full: cannot create it (a file of that name is there)"),
    (["synth", "--out", "/dev/full/x"], "--out /dev/full/x: cannot create it (/dev/full is not a folder)"),
    (["demo", "--out", "/dev/full/x"], "--out /dev/full/x: cannot create it"),
    (["demo", "--insecure", "--record", "/dev/full/r.mcap"], "--record /dev/full/r.mcap: cannot create its folder"),
    (["demo", "--insecure", "--record", "/dev/full"], "--record /dev/full: exists"),
    (["soak", "--out", "/dev/full/x"], "--out /dev/full/x: cannot create it"),
    (["hosts", "run", "--out", "/dev/full/x"], "--out /dev/full/x/app: cannot create it"),
    (["report", "{tmp}/none.mcap", "--out", "/dev/full/x"], "--out /dev/full/x: cannot create it"),
    (["monitor", "--report-dir", "/dev/full/x"], "--report-dir /dev/full/x: cannot create it"),
    (["monitor", "--record", "{tmp}/file/r.mcap", "--report-dir", "{tmp}/r"], "--record {tmp}/file/r.mcap: "),
    (["certs", "make-certs", "/dev/full/x"], "/dev/full/x: cannot create it (/dev/full is not a folder)"),
    (["certs", "write-configs", "/dev/full", "--listen", "tls/127.0.0.1:7447", "--connect", "tls/127.0.0.1:7447",
      "--certs", "{tmp}/certs"], "/dev/full: cannot create it (a file of that name is there)"),
])
def test_a_path_a_command_cannot_write_is_one_line(tmp_path, args, needle):
    """Every command that writes gives, for a file or folder it cannot write, exit 2 and one stderr line naming
    the path and the reason, no traceback, and leaves no temporary or partial file."""
    (tmp_path / "file").write_text("a regular file")
    if "write-configs" in args:
        assert tikf("certs", "make-certs", tmp_path / "certs")[0] == 0
    args = [str(a).replace("{tmp}", str(tmp_path)) for a in args]
    code, out, err = tikf(*args)
    assert code == 2 and needle.replace("{tmp}", str(tmp_path)) in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert leftovers(tmp_path) == []


def test_a_figure_that_cannot_be_written_leaves_no_temporary(tmp_path):
    """`tikf sysid` whose figure's path is a folder says so in one line; the model beside it is whole, and no
    temporary of the figure is left."""
    (tmp_path / "m.png").mkdir()
    code, out, err = tikf(*SMALL_SYSID, "--out", tmp_path / "m.json")
    assert code == 2 and f"{tmp_path / 'm.png'}: cannot write it (it is a folder)" in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert (tmp_path / "m.json").read_text().rstrip().endswith("}") and leftovers(tmp_path) == []
    assert sorted(os.listdir(tmp_path)) == ["m.json", "m.png"]
