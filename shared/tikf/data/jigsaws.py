"""Read JIGSAWS kinematics (plain or gzipped), the meta file, and whole datasets; split by user.

Layout: ``<root>/<Task>/kinematics/AllGestures/<Task>_<User><NNN>.txt[.gz]`` (76 floats a line, see
:mod:`tikf.data.columns`) plus an optional ``<root>/<Task>/meta_file_<Task>.txt``.
"""

from __future__ import annotations

import gzip
import io
import math
import re
import zlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tikf.data.columns import ARMS, N_COLUMNS, QUANTITIES
from tikf.data.trial import Trial
from tikf.errors import DataError

SKILLS = ("N", "I", "E")
_NAME_RE = re.compile(r"^(?P<task>.+)_(?P<user>[A-Za-z])(?P<number>\d+)\.txt(?:\.gz)?$")
_GZIP_MAGIC = b"\x1f\x8b"


@dataclass(frozen=True)
class MetaRow:
    """One meta-file line: skill level (N/I/E), GRS total and the six GRS item scores."""

    skill: str
    grs: int
    items: tuple[int, ...]


@dataclass
class LoadResult:
    """The trials that loaded (sorted by name) and one :class:`DataError` per file that did not."""

    trials: list[Trial] = field(default_factory=list)
    errors: list[DataError] = field(default_factory=list)


# ---------------------------------------------------------------- one kinematics file


def load_kinematics(path: str | Path) -> np.ndarray:
    """The (N, 76) float64 kinematics of one ``.txt`` or ``.txt.gz`` file; DataError names any fault."""
    path = Path(path)
    data = _read_bytes(path)
    if not data or data.isspace():
        raise DataError(path, "file is empty")
    try:  # numpy's parser; it skips blank lines, hence the row count check
        kin = np.loadtxt(io.BytesIO(data), dtype=np.float64, comments=None, ndmin=2)
    except ValueError:
        kin = None
    if kin is None or kin.shape != (data.rstrip().count(b"\n") + 1, N_COLUMNS) or not np.isfinite(kin).all():
        kin = _parse_slow(path, data)  # names the first fault
    return kin


def _read_bytes(path: Path) -> bytes:
    if not path.exists():
        raise DataError(path, "file does not exist")
    if not path.is_file():
        raise DataError(path, "not a file")
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise DataError(path, f"cannot read: {e.strerror or e}") from None
    if raw[:2] == _GZIP_MAGIC:
        try:
            return gzip.decompress(raw)
        except (OSError, EOFError, zlib.error) as e:
            raise DataError(path, f"corrupt or truncated gzip data: {e}") from None
    if path.suffix == ".gz":
        raise DataError(path, "named .gz but is not gzip-compressed")
    return raw


def _data_lines(data: bytes) -> list[bytes]:
    lines = data.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    return lines


def _parse_slow(path: Path, data: bytes) -> np.ndarray:
    """Line-by-line parse that raises DataError at the first fault (1-based line and column)."""
    out = []
    for i, line in enumerate(_data_lines(data), start=1):
        fields = line.split()
        if not fields:
            raise DataError(path, f"line {i} is empty, expected {N_COLUMNS} columns", line=i)
        if len(fields) != N_COLUMNS:
            raise DataError(path, f"line {i} has {len(fields)} columns, expected {N_COLUMNS}", line=i)
        row = []
        for j, text in enumerate(fields):
            shown = text.decode("utf-8", "replace")
            try:
                x = float(text)
            except ValueError:
                raise DataError(
                    path, f"line {i}, column {j + 1} ({column_label(j)}): {shown!r} is not a number", line=i
                ) from None
            if not math.isfinite(x):
                raise DataError(
                    path, f"line {i}, column {j + 1} ({column_label(j)}): {shown!r} is not finite", line=i
                )
            row.append(x)
        out.append(row)
    if not out:
        raise DataError(path, "file is empty")
    return np.array(out, dtype=np.float64)


def column_label(j: int) -> str:
    """The name of 0-based column ``j``, e.g. 57 -> ``psm_right.pos[0]``."""
    arm, off = ARMS[j // 19], j % 19
    for quantity, (start, width) in QUANTITIES.items():
        if start <= off < start + width:
            return f"{arm}.{quantity}" + (f"[{off - start}]" if width > 1 else "")
    raise ValueError(f"column {j} out of range")


# ---------------------------------------------------------------- meta file and names


def load_meta(path: str | Path) -> dict[str, MetaRow]:
    """Trial name -> :class:`MetaRow` from a tab-separated ``meta_file_<Task>.txt``; blank lines ignored."""
    path = Path(path)
    rows: dict[str, MetaRow] = {}
    first_line: dict[str, int] = {}
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise DataError(path, f"cannot read meta file: {e.strerror or e}") from None
    for i, line in enumerate(text.splitlines(), start=1):
        f = line.split()
        if not f:
            continue
        if len(f) != 9:
            raise DataError(path, f"line {i} has {len(f)} fields, expected 9 (name, skill, GRS, 6 items)", i)
        name, skill, *scores = f
        if skill not in SKILLS:
            raise DataError(path, f"line {i}: skill {skill!r} is not one of N, I, E", i)
        try:
            grs, *items = (int(s) for s in scores)
        except ValueError:
            bad = " ".join(scores)
            raise DataError(path, f"line {i}: GRS scores must be integers, got {bad!r}", i) from None
        if name in rows:
            raise DataError(path, f"line {i}: trial {name} already listed on line {first_line[name]}", i)
        rows[name], first_line[name] = MetaRow(skill, grs, tuple(items)), i
    return rows


def parse_trial_name(filename: str | Path) -> tuple[str, str, int]:
    """``Knot_Tying_B001.txt.gz`` -> ``("Knot_Tying", "B", 1)``; DataError if not of that form."""
    m = _NAME_RE.match(Path(filename).name)
    if m is None:
        raise DataError(filename, "file name is not of the form <Task>_<User><NNN>.txt[.gz]")
    return m["task"], m["user"], int(m["number"])


# ---------------------------------------------------------------- datasets


def _kinematics_dir(task_dir: Path) -> Path:
    return task_dir / "kinematics" / "AllGestures"


def _task_dirs(root: Path, task: str | None) -> list[Path]:
    if not root.exists():
        raise DataError(root, "dataset directory does not exist")
    if not root.is_dir():
        raise DataError(root, "not a directory")
    if _kinematics_dir(root).is_dir():
        dirs = [root]
    else:
        dirs = sorted(d for d in root.iterdir() if _kinematics_dir(d).is_dir())
    if not dirs:
        raise DataError(root, "holds no JIGSAWS kinematics (expected <Task>/kinematics/AllGestures/)")
    if task is not None:
        chosen = [d for d in dirs if d.name == task]
        if not chosen:
            raise DataError(root, f"no task {task!r}; found: {', '.join(d.name for d in dirs)}")
        dirs = chosen
    return dirs


def _letters(value: str | Iterable[str] | None, allowed: Iterable[str] | None = None) -> set[str] | None:
    if value is None:
        return None
    letters = set(value)
    if allowed is not None and not letters <= set(allowed):
        raise ValueError(f"unknown skill level(s) {sorted(letters - set(allowed))}; use N, I or E")
    return letters


def load_dataset(
    root: str | Path,
    task: str | None = None,
    users: str | Iterable[str] | None = None,
    skill: str | Iterable[str] | None = None,
    rate_hz: float = 30.0,
) -> LoadResult:
    """Load every trial under ``root`` (dataset root or one task folder), filtered by task, users, skill.

    Files that fail to load are returned in ``errors`` (so are a broken meta file and duplicate trials);
    trials of unknown skill are dropped only when ``skill`` is given.
    """
    root = Path(root)
    user_set, skill_set = _letters(users), _letters(skill, SKILLS)
    result = LoadResult()
    for task_dir in _task_dirs(root, task):
        kin_dir = _kinematics_dir(task_dir)
        files = sorted(p for p in kin_dir.iterdir() if p.name.endswith((".txt", ".txt.gz")))
        if not files:
            raise DataError(kin_dir, "holds no kinematics files (<Task>_<User><NNN>.txt[.gz])")
        meta: dict[str, MetaRow] = {}
        meta_path = task_dir / f"meta_file_{task_dir.name}.txt"
        if meta_path.is_file():
            try:
                meta = load_meta(meta_path)
            except DataError as e:
                result.errors.append(e)
        seen: dict[str, Path] = {}
        for path in files:
            try:
                t_name, user, number = parse_trial_name(path)
                name = f"{t_name}_{user}{number:03d}"
                if name in seen:
                    raise DataError(path, f"trial {name} also in {seen[name].name}; this copy not loaded")
                seen[name] = path
                row = meta.get(name)
                if user_set is not None and user not in user_set:
                    continue
                if skill_set is not None and (row is None or row.skill not in skill_set):
                    continue
                kin = load_kinematics(path)
            except DataError as e:
                result.errors.append(e)
                continue
            result.trials.append(
                Trial(
                    name=name,
                    task=t_name,
                    user=user,
                    kin=kin,
                    rate_hz=rate_hz,
                    skill=row.skill if row else None,
                    grs=row.grs if row else None,
                    source=str(path),
                    meta={"grs_items": row.items} if row else {},
                )
            )
    result.trials.sort(key=lambda t: t.name)
    return result


def split_by_users(
    trials: Iterable[Trial], test_users: str | Iterable[str]
) -> tuple[list[Trial], list[Trial]]:
    """(train, test): test holds the trials of ``test_users``; ValueError if one of them has none."""
    trials = list(trials)
    test_set = set(test_users)
    missing = test_set - {t.user for t in trials}
    if missing:
        raise ValueError(f"no trials of user(s) {', '.join(sorted(missing))}")
    return [t for t in trials if t.user not in test_set], [t for t in trials if t.user in test_set]


def leave_one_user_out(trials: Iterable[Trial]) -> list[tuple[str, list[Trial], list[Trial]]]:
    """One (user, train, test) fold per user, users in sorted order."""
    trials = list(trials)
    return [(u, *split_by_users(trials, u)) for u in sorted({t.user for t in trials})]
