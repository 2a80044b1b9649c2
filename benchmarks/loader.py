"""The JIGSAWS loader's speed: ``tikf.data.jigsaws.load_kinematics`` (numpy's ``loadtxt``) against the
hand-written fixed-width parser it replaced, kept here as the baseline.

    python benchmarks/loader.py [--data DIR] [--repeats N] [--json]

Two measurements, best of ``--repeats`` passes each, the two loaders alternated: a 5,000-line plain file in
JIGSAWS' ``%15.8f`` layout (target: under 50 ms), and every kinematics file of the real data (``--data``,
default ``$TIKF_JIGSAWS`` or ``../shared/jigsaws`` beside the checkout; skipped when absent). Both loaders must
give the same values. Exit status 1 if the target is missed or the values differ, 2 on a bad flag.
"""

from __future__ import annotations

import argparse
import gzip
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from tikf.data.columns import N_COLUMNS
from tikf.data.jigsaws import load_kinematics

ROOT = Path(__file__).resolve().parents[1]
TARGET_S = 0.05  # a 5,000-line file
LINES = 5000


# ------------------------------------------------------------------- the parser load_kinematics replaced
def _fixed_width(data: bytes) -> np.ndarray | None:
    """Fast path for JIGSAWS-formatted text (equal lines, 76 fields like ``%15.8f``); None if not that."""
    first = data.find(b"\n")
    if first <= 0:
        return None
    length = first + 1
    body = data if data.endswith(b"\n") else data + b"\n"
    if len(body) % length:
        return None
    rows = np.frombuffer(body, np.uint8).reshape(-1, length)
    width = length - 1 - (data[first - 1] == 13)
    if (rows[:, width:] != rows[0, width:]).any():
        return None
    w = -(-width // N_COLUMNS)  # field width; the first field may be short (separators between fields)
    pad = w * N_COLUMNS - width
    if pad > w - 3:
        return None
    dot = data.find(b".", 0, w - pad) + pad
    k = w - dot - 1  # digits after the point
    if dot < 2 or not 0 < k <= 8 or w > 17:  # <= 15 digits: the integer mantissa is exact in float64
        return None
    cols = np.full((w, len(rows) * N_COLUMNS), 32, np.uint8)  # cols[c]: character c of every field
    fields = cols.reshape(w, len(rows), N_COLUMNS)
    fields[pad:, :, 0] = rows[:, : w - pad].T
    fields[:, :, 1:] = rows[:, w - pad : width].reshape(len(rows), -1, w).transpose(2, 0, 1)
    if (cols[0] != 32).any() or (cols[dot] != 46).any():
        return None
    mant = np.zeros(cols.shape[1])
    neg = np.zeros(cols.shape[1], bool)
    started = np.zeros(cols.shape[1], bool)  # a sign or a digit seen
    for c in range(1, w):
        if c == dot:
            continue
        digit = cols[c] - np.uint8(48)
        isdig = digit < 10
        if c > dot or c == dot - 1:
            if not isdig.all():
                return None
        else:
            minus = cols[c] == 45
            if not (isdig | minus | (cols[c] == 32)).all() or (started & ~isdig).any():
                return None
            neg |= minus
            started |= isdig | minus
        mant = mant * 10.0 + np.where(isdig, digit, 0)
    val = mant / 10.0**k  # exact integer / exact power of ten: correctly rounded, as float() would
    val[neg] *= -1.0
    return val.reshape(len(rows), N_COLUMNS)


def _split(data: bytes) -> np.ndarray | None:
    """The old general path: split every line, 76 fields each, convert; None on any problem."""
    rows = [line.split() for line in data.rstrip().splitlines()]
    if not rows or any(len(r) != N_COLUMNS for r in rows):
        return None
    try:
        return np.array(rows, dtype=np.float64)
    except ValueError:
        return None


def old_load(path: Path) -> np.ndarray:
    """The old loader on a valid file: read (gunzip), the fixed-width parser, else the split path."""
    raw = path.read_bytes()
    data = gzip.decompress(raw) if raw[:2] == b"\x1f\x8b" else raw
    kin = _fixed_width(data)
    if kin is None:
        kin = _split(data)
    if kin is None or not np.isfinite(kin).all():
        raise ValueError(f"{path}: the baseline loads valid files only")
    return kin


# ---------------------------------------------------------------------------------------------- timing
def _best(paths: list[Path], repeats: int) -> dict:
    """Best-of-``repeats`` seconds to load every path, new and old alternated; whether the values agree."""
    same = all(np.array_equal(load_kinematics(p), old_load(p)) for p in paths)  # also the warm-up
    new, old = [], []
    for _ in range(repeats):
        for fn, times in ((load_kinematics, new), (old_load, old)):
            t0 = time.perf_counter()
            for p in paths:
                fn(p)
            times.append(time.perf_counter() - t0)
    return {"files": len(paths), "new_s": min(new), "old_s": min(old), "ratio_new_over_old": min(new) / min(old),
            "same_values": same}


def _synthetic(path: Path) -> Path:
    """A 5,000-line plain file in JIGSAWS' layout (76 fields ``%15.8f``)."""
    kin = np.round(np.random.default_rng(0).normal(0, 0.5, (LINES, N_COLUMNS)), 8)
    path.write_text("".join("".join(f"{x:15.8f}" for x in row) + "\n" for row in kin))
    return path


def _real_files(data: Path) -> list[Path]:
    return sorted(p for p in data.glob("*/kinematics/AllGestures/*") if p.name.endswith((".txt", ".txt.gz")))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="benchmarks/loader.py", description=__doc__.splitlines()[0])
    p.add_argument("--data", metavar="DIR", default=None, help="JIGSAWS root (default: $TIKF_JIGSAWS or "
                   "../shared/jigsaws beside the checkout)")
    p.add_argument("--repeats", type=int, default=5, help="passes per loader; the best counts (default 5)")
    p.add_argument("--json", action="store_true", help="print one JSON document")
    a = p.parse_args(argv)
    if a.repeats < 1:
        p.error(f"--repeats {a.repeats}: must be at least 1")
    data = Path(a.data or os.environ.get("TIKF_JIGSAWS", ROOT.parent / "shared" / "jigsaws"))
    if a.data and not data.is_dir():
        p.error(f"--data {a.data}: not a directory")
    with tempfile.TemporaryDirectory(prefix="tikf-loader-") as tmp:
        big = _synthetic(Path(tmp) / "Suturing_B001.txt")
        res = {"synthetic": {**_best([big], a.repeats), "lines": LINES, "bytes": big.stat().st_size,
                             "target_s": TARGET_S}}
    files = _real_files(data) if data.is_dir() else []
    res["real"] = ({**_best(files, a.repeats), "data": str(data),
                    "lines": int(sum(len(load_kinematics(f)) for f in files))} if files
                   else {"skipped": f"no JIGSAWS kinematics under {data}"})
    s = res["synthetic"]
    ok = s["new_s"] < TARGET_S and s["same_values"] and res["real"].get("same_values", True)
    if a.json:
        print(json.dumps(res, indent=1))
        return 0 if ok else 1
    yes = lambda f: "yes" if f else "NO"  # noqa: E731
    print(f"JIGSAWS loader, best of {a.repeats}: load_kinematics (numpy loadtxt) against the fixed-width parser "
          "it replaced")
    print(f"  {LINES:,}-line plain file ({s['bytes'] / 1e6:.1f} MB): now {1e3 * s['new_s']:.1f} ms, before "
          f"{1e3 * s['old_s']:.1f} ms ({s['ratio_new_over_old']:.2f}×); same values: {yes(s['same_values'])}; "
          f"under {1e3 * TARGET_S:g} ms: {yes(s['new_s'] < TARGET_S)}")
    r = res["real"]
    if "skipped" in r:
        print(f"  real data: skipped ({r['skipped']})")
    else:
        print(f"  real data ({r['files']} files, {r['lines']:,} lines, {r['data']}): now {r['new_s']:.2f} s, before "
              f"{r['old_s']:.2f} s ({r['ratio_new_over_old']:.2f}×); same values: {yes(r['same_values'])}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
