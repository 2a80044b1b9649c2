"""JIGSAWS loading: kinematics files, meta files, datasets, user splits, and the real shared data."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest
from support import JIGSAWS  # noqa: E402

from tikf.data.jigsaws import (
    LoadResult,
    column_label,
    leave_one_user_out,
    load_dataset,
    load_kinematics,
    load_meta,
    parse_trial_name,
    split_by_users,
)
from tikf.data.synthetic import generate_dataset
from tikf.errors import DataError

META_LINE = "{name}\t\t{skill}\t{grs}\t\t3\t2\t1\t2\t2\t3\r\n"


def _kin(n: int = 20, ncols: int = 76) -> np.ndarray:
    return np.round(np.random.default_rng(0).normal(0, 0.5, (n, ncols)), 8)


def _text(kin: np.ndarray, fmt: str = "%15.8f", sep: str = "") -> str:
    return "".join(sep.join(fmt % x for x in row) + "\n" for row in kin)


def _write(path: Path, text: str | bytes, gz: bool = False) -> Path:
    data = text.encode() if isinstance(text, str) else text
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(gzip.compress(data) if gz else data)
    return path


def _task_dir(root: Path, task: str = "Suturing") -> Path:
    d = root / task / "kinematics" / "AllGestures"
    d.mkdir(parents=True)
    return d


def _load_error(path: Path) -> DataError:
    with pytest.raises(DataError) as info:
        load_kinematics(path)
    assert str(path) in str(info.value)
    return info.value


def _real(task: str | None = None) -> LoadResult:
    if not JIGSAWS.is_dir():
        pytest.skip(f"real JIGSAWS data not found at {JIGSAWS} (shared data is optional)")
    return load_dataset(JIGSAWS, task=task)


# ---------------------------------------------------------------- load_kinematics


@pytest.mark.parametrize("fmt,sep", [("%15.8f", ""), ("%15.8f", " "), ("%.8f", "\t"), ("%.6e", " ")])
@pytest.mark.parametrize("gz", [False, True])
def test_load_kinematics_formats(tmp_path, fmt, sep, gz):
    """Plain and gzipped files in JIGSAWS' two fixed-width layouts and in free formats load exactly."""
    kin = _kin()
    path = _write(tmp_path / f"Suturing_B001.txt{'.gz' if gz else ''}", _text(kin, fmt, sep), gz)
    expected = np.array([[float(fmt % x) for x in row] for row in kin])
    got = load_kinematics(path)
    assert got.dtype == np.float64 and got.shape == (20, 76)
    np.testing.assert_array_equal(got, expected)
    assert np.array_equal(np.signbit(got), np.signbit(expected))


def test_load_kinematics_crlf_and_no_final_newline(tmp_path):
    """CRLF line ends and a missing final newline do not change the values."""
    kin = _kin(5)
    text = _text(kin).replace("\n", "\r\n").rstrip("\r\n")
    np.testing.assert_array_equal(load_kinematics(_write(tmp_path / "a.txt", text)), kin)


def test_load_kinematics_large_file(tmp_path):
    """A 5,000-line plain JIGSAWS-formatted file loads exactly (its speed is benchmarks/loader.py's)."""
    kin = _kin(5000)
    np.testing.assert_array_equal(load_kinematics(_write(tmp_path / "big.txt", _text(kin))), kin)


def test_trailing_blank_lines_are_ignored(tmp_path):
    """Blank lines after the last data line are not rows and not an error."""
    kin = _kin(5)
    np.testing.assert_array_equal(load_kinematics(_write(tmp_path / "a.txt", _text(kin) + "\n \n\n")), kin)


def test_empty_file(tmp_path):
    """An empty or whitespace-only file is reported as empty."""
    assert "empty" in _load_error(_write(tmp_path / "a.txt", "")).problem
    assert "empty" in _load_error(_write(tmp_path / "b.txt", " \n\n")).problem


def test_wrong_column_count(tmp_path):
    """A short line is reported with its 1-based number and its column count."""
    lines = _text(_kin()).splitlines(keepends=True)
    lines[11] = lines[11][15:]
    err = _load_error(_write(tmp_path / "a.txt", "".join(lines)))
    assert err.line == 12 and "line 12 has 75 columns, expected 76" in str(err)


@pytest.mark.parametrize("ncols", [1, 75, 77])
def test_wrong_column_count_everywhere(tmp_path, ncols):
    """A file whose every line has the wrong column count is reported at line 1."""
    err = _load_error(_write(tmp_path / "a.txt", _text(_kin(30, ncols))))
    assert err.line == 1 and f"line 1 has {ncols} columns, expected 76" in err.problem


def test_blank_line_inside(tmp_path):
    """A blank line between data lines is an error naming that line."""
    lines = _text(_kin()).splitlines(keepends=True)
    lines.insert(3, "\n")
    err = _load_error(_write(tmp_path / "a.txt", "".join(lines)))
    assert err.line == 4 and "empty" in err.problem


def test_non_numeric_cell(tmp_path):
    """A non-numeric cell is reported with its line, column (and column name) and text."""
    kin = _kin()
    lines = _text(kin).splitlines(keepends=True)
    cells = lines[6].split()
    cells[4] = "abc"
    lines[6] = " ".join(cells) + "\n"
    err = _load_error(_write(tmp_path / "a.txt", "".join(lines)))
    assert err.line == 7 and "column 5" in err.problem and "'abc'" in err.problem
    assert "mtm_left.rot[1]" in err.problem


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf", "1e999"])
def test_non_finite_cell(tmp_path, bad):
    """NaN and infinite cells are rejected with line and column."""
    lines = _text(_kin()).splitlines(keepends=True)
    cells = lines[2].split()
    cells[57] = bad
    lines[2] = " ".join(cells) + "\n"
    err = _load_error(_write(tmp_path / "a.txt", "".join(lines)))
    assert err.line == 3 and "column 58" in err.problem and "not finite" in err.problem


def test_truncated_and_corrupt_gzip(tmp_path):
    """Truncated or corrupted gzip data, and a .gz name on plain text, raise DataError."""
    data = gzip.compress(_text(_kin(200)).encode())
    assert "gzip" in _load_error(_write(tmp_path / "t.txt.gz", data[: len(data) // 2])).problem
    corrupt = data[:20] + bytes(b ^ 0xFF for b in data[20:60]) + data[60:]
    assert "gzip" in _load_error(_write(tmp_path / "c.txt.gz", corrupt)).problem
    assert "gzip" in _load_error(_write(tmp_path / "p.txt.gz", _text(_kin()))).problem


def test_not_a_file(tmp_path):
    """A directory or a missing path is reported as such."""
    assert "not a file" in _load_error(tmp_path).problem
    assert "does not exist" in _load_error(tmp_path / "nope.txt").problem


def test_column_label():
    """Column labels follow the official layout."""
    assert column_label(0) == "mtm_left.pos[0]" and column_label(18) == "mtm_left.grip"
    assert column_label(57) == "psm_right.pos[0]" and column_label(75) == "psm_right.grip"


# ---------------------------------------------------------------- meta and names


def test_load_meta(tmp_path):
    """Meta lines with JIGSAWS' empty tab fields, CRLF and a trailing blank line parse."""
    text = META_LINE.format(name="Suturing_B001", skill="N", grs=13) + "\r\n"
    rows = load_meta(_write(tmp_path / "m.txt", text))
    assert rows["Suturing_B001"].skill == "N" and rows["Suturing_B001"].grs == 13
    assert rows["Suturing_B001"].items == (3, 2, 1, 2, 2, 3)


@pytest.mark.parametrize(
    "bad,what",
    [
        ("Suturing_B002\tN\t13\n", "fields"),
        ("Suturing_B002\tX\t13\t3\t2\t1\t2\t2\t3\n", "skill"),
        ("Suturing_B002\tN\tabc\t3\t2\t1\t2\t2\t3\n", "integers"),
        (META_LINE.format(name="Suturing_B001", skill="E", grs=1), "already listed"),
    ],
)
def test_load_meta_malformed(tmp_path, bad, what):
    """A malformed meta line raises DataError naming line 2 and the fault."""
    path = _write(tmp_path / "m.txt", META_LINE.format(name="Suturing_B001", skill="N", grs=13) + bad)
    with pytest.raises(DataError) as info:
        load_meta(path)
    assert info.value.line == 2 and what in info.value.problem


def test_parse_trial_name():
    """Trial names split into task (underscores allowed), user and number."""
    assert parse_trial_name("Knot_Tying_B001.txt.gz") == ("Knot_Tying", "B", 1)
    assert parse_trial_name(Path("/x/Suturing_F005.txt")) == ("Suturing", "F", 5)
    with pytest.raises(DataError):
        parse_trial_name("notes.txt")


# ---------------------------------------------------------------- load_dataset


def test_dataset_missing_or_empty(tmp_path):
    """A missing directory, one without task folders and an empty AllGestures raise DataError."""
    with pytest.raises(DataError, match="does not exist"):
        load_dataset(tmp_path / "nope")
    with pytest.raises(DataError, match="no JIGSAWS kinematics"):
        load_dataset(tmp_path)
    _task_dir(tmp_path)
    with pytest.raises(DataError, match="no kinematics files"):
        load_dataset(tmp_path)


def test_dataset_good_and_bad_files(tmp_path):
    """Two good files and one bad file give two trials and one error naming the bad file."""
    d = _task_dir(tmp_path)
    _write(d / "Suturing_B001.txt", _text(_kin(10)))
    _write(d / "Suturing_C001.txt.gz", _text(_kin(12)), gz=True)
    bad = _write(d / "Suturing_D001.txt", _text(_kin(5)) + "1 2 3\n")
    result = load_dataset(tmp_path)
    assert [t.name for t in result.trials] == ["Suturing_B001", "Suturing_C001"]
    assert [len(t) for t in result.trials] == [10, 12]
    assert len(result.errors) == 1 and result.errors[0].path == str(bad) and result.errors[0].line == 6


def test_dataset_meta_and_filters(tmp_path):
    """Meta fills skill/GRS; users and skill filter; unknown skill is dropped only under a skill filter."""
    d = _task_dir(tmp_path)
    for name in ("Suturing_B001", "Suturing_B002", "Suturing_C001", "Suturing_D001"):
        _write(d / f"{name}.txt", _text(_kin(4)))
    meta = META_LINE.format(name="Suturing_B001", skill="N", grs=13)
    meta += META_LINE.format(name="Suturing_C001", skill="E", grs=20)
    _write(tmp_path / "Suturing" / "meta_file_Suturing.txt", meta)
    everything = load_dataset(tmp_path)
    assert [(t.name, t.skill, t.grs) for t in everything.trials] == [
        ("Suturing_B001", "N", 13),
        ("Suturing_B002", None, None),
        ("Suturing_C001", "E", 20),
        ("Suturing_D001", None, None),
    ]
    first = everything.trials[0]
    assert first.source == str(d / "Suturing_B001.txt") and first.meta["grs_items"] == (3, 2, 1, 2, 2, 3)
    assert [t.name for t in load_dataset(tmp_path, users="BD").trials] == [
        "Suturing_B001",
        "Suturing_B002",
        "Suturing_D001",
    ]
    assert [t.name for t in load_dataset(tmp_path, skill="NE").trials] == ["Suturing_B001", "Suturing_C001"]
    assert [t.name for t in load_dataset(tmp_path / "Suturing", skill="E").trials] == ["Suturing_C001"]
    assert load_dataset(tmp_path, task="Suturing").trials[0].rate_hz == 30.0
    with pytest.raises(DataError, match="no task 'Knot_Tying'"):
        load_dataset(tmp_path, task="Knot_Tying")
    with pytest.raises(ValueError):
        load_dataset(tmp_path, skill="X")


def test_dataset_bad_meta_and_odd_names_are_reported(tmp_path):
    """A broken meta file and a badly named file are returned as errors; the trials still load."""
    d = _task_dir(tmp_path)
    _write(d / "Suturing_B001.txt", _text(_kin(4)))
    _write(d / "readme.txt", "hello\n")
    _write(tmp_path / "Suturing" / "meta_file_Suturing.txt", "garbage\n")
    result = load_dataset(tmp_path)
    assert [t.name for t in result.trials] == ["Suturing_B001"] and result.trials[0].skill is None
    assert sorted(Path(e.path).name for e in result.errors) == ["meta_file_Suturing.txt", "readme.txt"]


# ---------------------------------------------------------------- splits


def test_leave_one_user_out_and_split():
    """Each fold tests exactly one user's trials and trains on all the others."""
    trials = generate_dataset(seed=1, users="BCD", trials_per_user=2, duration_s=2.0)
    folds = leave_one_user_out(trials)
    assert [u for u, _, _ in folds] == ["B", "C", "D"]
    for user, train, test in folds:
        assert {t.user for t in test} == {user} and len(test) == 2
        assert user not in {t.user for t in train} and len(train) == 4
    train, test = split_by_users(trials, ["B", "D"])
    assert {t.user for t in train} == {"C"} and {t.user for t in test} == {"B", "D"}
    with pytest.raises(ValueError, match="Z"):
        split_by_users(trials, "Z")


# ---------------------------------------------------------------- the real shared data


def test_real_suturing():
    """Real Suturing: 25 trials of users B-F, each (N, 76) and finite, skill read, five LOUO folds."""
    result = _real("Suturing")
    assert result.errors == []
    assert len(result.trials) == 25
    assert {t.user for t in result.trials} == set("BCDEF")
    for t in result.trials:
        assert t.kin.shape[1] == 76 and len(t) > 1000 and np.isfinite(t.kin).all()
        assert t.skill in ("N", "I", "E") and t.grs is not None
    assert {t.skill for t in result.trials} == {"N", "I", "E"}
    folds = leave_one_user_out(result.trials)
    assert len(folds) == 5 and all(len(test) == 5 for _, _, test in folds)


def test_real_all_tasks():
    """Real data: all three tasks load without errors; trials absent from the meta file load with no skill."""
    result = _real()
    assert result.errors == []
    assert {t.task for t in result.trials} == {"Suturing", "Knot_Tying", "Needle_Passing"}
    assert len(result.trials) == 75
    unknown = {t.name for t in result.trials if t.skill is None}
    assert "Knot_Tying_B005" in unknown and "Needle_Passing_B005" in unknown
