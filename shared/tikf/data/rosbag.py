"""ROS 2 bags (MCAP, ``cdr`` messages with ``ros2msg`` schemas) in and out of :class:`~tikf.data.trial.Trial`.

**Topics.** The dVRK's names fill the JIGSAWS blocks: 2.x (CRTK) ``/<ARM>/measured_cp`` (``PoseStamped``), the
masters' ``/<MTM>/gripper/measured_js`` and the instruments' ``/<PSM>/jaw/measured_js`` (``JointState``, the first
position), velocities ``/<ARM>/measured_cv`` (``TwistStamped``) when present; 1.x ``/dvrk/<ARM>/position_cartesian_
current``, ``/dvrk/<MTM>/state_gripper_current``, ``/dvrk/<PSM>/state_jaw_current`` (no velocities). Arms: MTML →
``mtm_left``, MTMR → ``mtm_right``, PSM1 → ``psm_right``, PSM2 → ``psm_left``. The convention is the one whose topics
the bag holds (2.x on a tie); a topic-map file (:func:`load_topic_map`) overrides any of it.

**Clock.** Every stream is put on one clock of ``rate_hz`` from its messages' header stamps: within a stretch where
each stream's consecutive stamps are at most ``max_gap_ms`` apart, sample k is at ``t0 + round(k·1e9/rate_hz)`` ns
(t0 the stretch's start, the latest first stamp of the streams) and each stream's value there is the linear
interpolation of its two neighbouring messages (Slerp for the orientation; a message at that very stamp is taken as
it is). A longer gap in any stream splits the trial there (``<name>.part1``, ``.part2``, …; a piece under 2 samples
is dropped), each gap reported in one line, never interpolated across. Stamps of a stream must increase.

**Values.** Positions in metres; the pose's quaternion becomes the 9 rotation columns (row-major); a zero quaternion
reads as a zero rotation block (what :func:`write_trial` writes for a zero block: the rotation unknown). Velocities
from ``measured_cv`` when the bag has it, else central finite differences of the resampled positions and rotations
(one-sided at a stretch's ends; angular velocity in the world frame).
"""

from __future__ import annotations

import json
import re
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tikf import pose
from tikf.data import ros2msg as M
from tikf.data.columns import ARMS, N_COLUMNS, column_slice
from tikf.data.jigsaws import _NAME_RE, LoadResult
from tikf.data.trial import Trial
from tikf.errors import DataError

MAGIC = b"\x89MCAP0\r\n"
DEFAULT_RATE_HZ = 30.0
DEFAULT_MAX_GAP_MS = 100.0
START_NS = 946_684_800 * 10**9  # 2000-01-01T00:00:00Z: sample 0 of a trial written by write_trial
METADATA = "tikf.trial"
QUANTITIES = ("pose", "grip", "velocity")
TYPES = {"pose": M.POSE_STAMPED, "grip": M.JOINT_STATE, "velocity": M.TWIST_STAMPED}
DVRK_ARM = {"mtm_left": "MTML", "mtm_right": "MTMR", "psm_right": "PSM1", "psm_left": "PSM2"}


def dvrk2_topics(arm: str, name: str | None = None) -> dict[str, str]:
    """The dVRK 2.x (CRTK) topics of a JIGSAWS arm (``name``: its dVRK arm, default :data:`DVRK_ARM`)."""
    name = name or DVRK_ARM[arm]
    grip = "gripper" if arm.startswith("mtm") else "jaw"
    return {"pose": f"/{name}/measured_cp", "grip": f"/{name}/{grip}/measured_js", "velocity": f"/{name}/measured_cv"}


def dvrk1_topics(arm: str, name: str | None = None) -> dict[str, str]:
    """The dVRK 1.x topics of a JIGSAWS arm (no velocity topic: velocities by finite differences)."""
    name = name or DVRK_ARM[arm]
    grip = "gripper" if arm.startswith("mtm") else "jaw"
    return {"pose": f"/dvrk/{name}/position_cartesian_current", "grip": f"/dvrk/{name}/state_{grip}_current"}


CONVENTIONS = {"dvrk2": dvrk2_topics, "dvrk1": dvrk1_topics}


@dataclass(frozen=True)
class TopicMap:
    """Which topic fills which arm's pose, grip (jaw) and velocity; ``explicit``: the topics a map file named (each
    then needed); ``convention``: the names it started from (``dvrk2``, ``dvrk1``, or None: chosen by the bag)."""

    arms: dict[str, dict[str, str]] = field(default_factory=dict)
    explicit: frozenset = frozenset()
    convention: str | None = None
    arm_names: dict[str, str] = field(default_factory=dict)  # JIGSAWS arm -> dVRK arm, where a file moved one

    def resolve(self, convention: str) -> dict[str, dict[str, str]]:
        """Every arm's topics: the convention's names (with :attr:`arm_names`), overridden by :attr:`arms`."""
        make = CONVENTIONS[self.convention or convention]
        out = {}
        for arm in ARMS:
            topics = dict(make(arm, self.arm_names.get(arm)))
            topics.update(self.arms.get(arm, {}))
            out[arm] = {q: t for q, t in topics.items() if t}
        return out


def load_topic_map(path) -> TopicMap:
    """A topic-map file (JSON, or TOML by its ``.toml`` suffix)::

        convention = "dvrk2"                      # or "dvrk1"; default: chosen by what the bag holds
        [arms]                                    # which dVRK arm is which JIGSAWS block
        psm_right = "PSM2"
        psm_left = "PSM1"
        [topics.psm_right]                        # any topic, by arm and quantity ("" = none: zeros)
        pose = "/PSM2/measured_cp"
        grip = "/PSM2/jaw/measured_js"
        velocity = ""

    Each topic it names is needed in the bag. A bad file is a DataError naming it and the fault."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
        doc = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except OSError as e:
        raise DataError(path, f"cannot read the topic map ({e.strerror or e})") from None
    except (ValueError, tomllib.TOMLDecodeError) as e:
        raise DataError(path, f"not a valid topic map ({'TOML' if path.suffix == '.toml' else 'JSON'}: {e})") from None
    if not isinstance(doc, dict) or set(doc) - {"convention", "arms", "topics"}:
        raise DataError(path, "a topic map holds only 'convention', 'arms' and 'topics'"
                        + (f" (not {', '.join(sorted(set(doc) - {'convention', 'arms', 'topics'}))})"
                           if isinstance(doc, dict) else ""))
    conv = doc.get("convention")
    if conv is not None and conv not in CONVENTIONS:
        raise DataError(path, f"convention {conv!r} is not one of {', '.join(CONVENTIONS)}")
    names = doc.get("arms", {})
    if not isinstance(names, dict) or not all(a in ARMS and isinstance(v, str) and v for a, v in names.items()):
        raise DataError(path, f"'arms' maps arms ({', '.join(ARMS)}) to dVRK arm names, e.g. psm_right = \"PSM1\"")
    topics = doc.get("topics", {})
    arms, explicit = {}, set()
    if not isinstance(topics, dict):
        raise DataError(path, "'topics' maps arms to {pose, grip, velocity} topics")
    for arm, qs in topics.items():
        if arm not in ARMS or not isinstance(qs, dict) or set(qs) - set(QUANTITIES) or \
                not all(isinstance(t, str) for t in qs.values()):
            raise DataError(path, f"topics.{arm}: an arm of {', '.join(ARMS)} with topics for "
                            f"{', '.join(QUANTITIES)} (strings)")
        arms[arm] = dict(qs)
        explicit |= {t for t in qs.values() if t}
    return TopicMap(arms, frozenset(explicit), conv, dict(names))


# ---------------------------------------------------------------------------------------------- reading
@dataclass
class _Stream:
    topic: str
    t: np.ndarray  # int64 ns, increasing
    v: np.ndarray  # (n, d)


def _open_messages(path: Path):
    """``{topic: (channel, schema, [messages])}`` of an MCAP file in log-time order, and its metadata."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    if not path.exists():
        raise DataError(path, "file does not exist")
    try:
        with open(path, "rb") as f:
            head = f.read(len(MAGIC))
            if head != MAGIC:
                raise DataError(path, "not an MCAP file (empty)" if not head else
                                f"not an MCAP file (starts with {head[:8]!r}): a ROS 2 bag is MCAP")
            f.seek(0)
            reader = make_reader(f)
            topics: dict[str, tuple] = {}
            for schema, channel, msg in reader.iter_messages(log_time_order=True):
                entry = topics.setdefault(channel.topic, (channel, schema, []))
                entry[2].append(msg)
            meta = {}
            try:
                for m in reader.iter_metadata():
                    if m.name == METADATA:
                        meta = dict(m.metadata)
            except (McapError, ValueError, KeyError):
                meta = {}
    except OSError as e:
        raise DataError(path, f"cannot read ({e.strerror or e})") from None
    except DataError:
        raise
    except Exception as e:  # the reader's errors on a damaged file: McapError, struct, zstd, …
        raise DataError(path, f"not a readable MCAP file ({type(e).__name__}: {e})") from None
    return topics, meta


def _choose(topics: dict, tmap: TopicMap) -> str:
    if tmap.convention:
        return tmap.convention
    score = {c: sum(t in topics for arm in ARMS for t in make(arm).values()) for c, make in CONVENTIONS.items()}
    return max(CONVENTIONS, key=lambda c: (score[c], c == "dvrk2"))


def _check_ros2(path: Path, topics: dict) -> None:
    if not topics:
        raise DataError(path, "the bag holds no messages")
    if not any(ch.message_encoding == M.MESSAGE_ENCODING for ch, _s, _m in topics.values()):
        enc = sorted({ch.message_encoding for ch, _s, _m in topics.values()})
        raise DataError(path, f"not a ROS 2 bag: its messages are encoded {', '.join(enc)} (a ROS 2 bag's are "
                        f"{M.MESSAGE_ENCODING}, with {M.SCHEMA_ENCODING} schemas)")


def _needed(path: Path, topics: dict, arms: dict, tmap: TopicMap, conv: str) -> dict[str, dict[str, str]]:
    """Each present arm's topics that the bag holds (an arm is present when its pose topic is there)."""
    for t in sorted(tmap.explicit):
        if t not in topics:
            raise DataError(path, f"needed topic {t} (named by the topic map) is not in the bag")
    present = {a: q for a, q in arms.items() if q.get("pose") in topics}
    for side in ("mtm", "psm"):
        if not any(a.startswith(side) for a in present):
            want = " nor ".join(arms[a]["pose"] for a in ARMS if a.startswith(side) and "pose" in arms[a])
            raise DataError(path, f"needed topic absent: neither {want} is in the bag ({conv} names; a topic "
                            "map (--topics FILE) names others)")
    out = {}
    for arm, qs in present.items():
        if "grip" in qs and qs["grip"] not in topics:
            raise DataError(path, f"needed topic {qs['grip']} is not in the bag ({arm}'s pose {qs['pose']} is; a "
                            "topic map can name another, or \"\" for none)")
        out[arm] = {q: t for q, t in qs.items() if t in topics}
    return out


def _decoded(path: Path, topic: str, entry, quantity: str) -> list:
    from mcap_ros2.decoder import DecoderFactory

    channel, schema, msgs = entry
    if channel.message_encoding != M.MESSAGE_ENCODING or schema is None or schema.encoding != M.SCHEMA_ENCODING:
        raise DataError(path, f"topic {topic} is not ROS 2 (message encoding {channel.message_encoding!r}, schema "
                        f"encoding {schema.encoding if schema else None!r}; ROS 2 is {M.MESSAGE_ENCODING!r} with "
                        f"{M.SCHEMA_ENCODING!r})")
    want = TYPES[quantity]
    if schema.name not in (want, want.replace("/msg/", "/")):
        raise DataError(path, f"topic {topic} is {schema.name}, expected {want} (its {quantity})")
    try:
        dec = DecoderFactory().decoder_for(channel.message_encoding, schema)
        return [dec(m.data) for m in msgs]
    except Exception as e:  # a schema or a message that does not decode
        raise DataError(path, f"topic {topic}: cannot decode its messages ({type(e).__name__}: {e})") from None


def _stream(path: Path, topic: str, entry, quantity: str) -> _Stream:
    rows, t = [], []
    for i, m in enumerate(_decoded(path, topic, entry, quantity)):
        t.append(int(m.header.stamp.sec) * 10**9 + int(m.header.stamp.nanosec))
        if quantity == "pose":
            p, q = m.pose.position, m.pose.orientation
            rows.append((p.x, p.y, p.z, q.w, q.x, q.y, q.z))
        elif quantity == "grip":
            if len(m.position) < 1:
                raise DataError(path, f"topic {topic}: message {i} has no position")
            rows.append((m.position[0],))
        else:
            a, b = m.twist.linear, m.twist.angular
            rows.append((a.x, a.y, a.z, b.x, b.y, b.z))
    t = np.array(t, dtype=np.int64)
    d = np.diff(t)
    if np.any(d <= 0):
        i = int(np.argmax(d <= 0)) + 1
        word = "go backwards" if d[i - 1] < 0 else "repeat"
        raise DataError(path, f"topic {topic}: header stamps {word} at message {i} ({t[i - 1]} → {t[i]} ns); "
                        "each stream's stamps must increase")
    v = np.array(rows, dtype=np.float64)
    if not np.isfinite(v).all():
        i = int(np.argmax(~np.isfinite(v).all(axis=1)))
        raise DataError(path, f"topic {topic}: message {i} holds a value that is not finite")
    return _Stream(topic, t, v)


def _runs(s: _Stream, gap_ns: int) -> list[tuple[int, int]]:
    """The stamp intervals [first, last] of a stream's stretches without a gap."""
    cut = np.nonzero(np.diff(s.t) > gap_ns)[0]
    starts, ends = np.r_[0, cut + 1], np.r_[cut, len(s.t) - 1]
    return [(int(s.t[a]), int(s.t[b])) for a, b in zip(starts, ends, strict=True)]


def _segments(streams: list[_Stream], gap_ns: int) -> list[tuple[int, int]]:
    """The intervals every stream covers without a gap: the intersection of their stretches."""
    segs = [(-(2**62), 2**62)]
    for s in streams:
        runs, nxt = _runs(s, gap_ns), []
        for a, b in segs:
            for c, d in runs:
                lo, hi = max(a, c), min(b, d)
                if lo <= hi:
                    nxt.append((lo, hi))
        segs = nxt
    return segs


def _gaps(streams: list[_Stream], gap_ns: int, t0: int) -> list[str]:
    """One description per gap: the streams' gaps that overlap are one (its span the union, every topic named)."""
    spans = sorted((int(s.t[i]), int(s.t[i + 1]), s.topic) for s in streams
                   for i in np.nonzero(np.diff(s.t) > gap_ns)[0])
    merged: list[list] = []
    for a, b, topic in spans:
        if merged and a < merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], b)
            merged[-1][2].append(topic)
        else:
            merged.append([a, b, [topic]])
    return [f"gap of {(b - a) / 1e9:.3f} s on {', '.join(dict.fromkeys(topics))} at {(a - t0) / 1e9:.3f} s"
            for a, b, topics in merged]


def _interp(s: _Stream, grid: np.ndarray, quaternion: bool = False) -> np.ndarray:
    """The stream's values at ``grid`` (within its span): linear between neighbours, exact at a message's stamp;
    with ``quaternion`` the last four columns (w, x, y, z) by Slerp."""
    j = np.clip(np.searchsorted(s.t, grid, side="right") - 1, 0, len(s.t) - 1)
    exact = s.t[j] == grid
    k = np.minimum(j + 1, len(s.t) - 1)
    span = (s.t[k] - s.t[j]).astype(np.float64)
    w = np.where(exact | (span == 0), 0.0, (grid - s.t[j]) / np.where(span == 0, 1.0, span))[:, None]
    a, b = s.v[j], s.v[k]
    out = np.where(exact[:, None], a, a + w * (b - a))
    if quaternion:
        out[:, 3:] = _slerp(a[:, 3:], b[:, 3:], w[:, 0], exact)
    return out


def _slerp(qa: np.ndarray, qb: np.ndarray, w: np.ndarray, exact: np.ndarray) -> np.ndarray:
    na, nb = np.linalg.norm(qa, axis=1), np.linalg.norm(qb, axis=1)
    zero = (na < 1e-12) | (nb < 1e-12)
    ua, ub = qa / np.where(na < 1e-12, 1, na)[:, None], qb / np.where(nb < 1e-12, 1, nb)[:, None]
    dot = np.sum(ua * ub, axis=1)
    ub = np.where(dot[:, None] < 0, -ub, ub)
    dot = np.abs(dot)
    th = np.arccos(np.clip(dot, -1.0, 1.0))
    s = np.sin(th)
    small = s < 1e-9
    ca = np.where(small, 1 - w, np.sin((1 - w) * th) / np.where(small, 1, s))
    cb = np.where(small, w, np.sin(w * th) / np.where(small, 1, s))
    q = ca[:, None] * ua + cb[:, None] * ub
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    return np.where((exact | zero)[:, None], qa, q)


def quat_rows(q: np.ndarray) -> np.ndarray:
    """(N, 9) row-major rotations of (N, 4) quaternions (w, x, y, z), normalised; a zero quaternion → zeros."""
    n = np.linalg.norm(q, axis=1)
    R = pose.quat_to_rot(np.where(n[:, None] < 1e-12, [1.0, 0, 0, 0], q)).reshape(-1, 9)
    R[n < 1e-12] = 0.0
    return R


def _derivatives(kin: np.ndarray, arm: str, dt: float) -> None:
    """Linear and angular velocity of ``arm`` by central differences of its positions and rotations (in place)."""
    p = kin[:, column_slice(f"{arm}.pos")]
    kin[:, column_slice(f"{arm}.linvel")] = np.gradient(p, dt, axis=0) if len(p) > 1 else 0.0
    R = kin[:, column_slice(f"{arm}.rot")].reshape(-1, 3, 3)
    if len(R) < 2 or not np.any(R):
        return
    ahead, behind = np.r_[1:len(R), len(R) - 1], np.r_[0, 0:len(R) - 1]
    steps = (ahead - behind).astype(np.float64)
    w = pose.log(R[ahead] @ np.swapaxes(R[behind], 1, 2)) / (steps * dt)[:, None]
    kin[:, column_slice(f"{arm}.rotvel")] = w


@dataclass
class BagTrials:
    """The trials of one bag (one per stretch between gaps) and a line per gap."""

    trials: list[Trial]
    notes: list[str]


def read_bag(path, rate_hz: float = DEFAULT_RATE_HZ, max_gap_ms: float = DEFAULT_MAX_GAP_MS,
             topic_map: TopicMap | None = None) -> BagTrials:
    """The trials of the ROS 2 bag ``path`` on a ``rate_hz`` clock (module docstring). A bag that cannot give one
    (not MCAP, not ROS 2, a needed topic absent or of the wrong type, stamps that do not increase, no messages, no
    stretch of 2 samples) is one :class:`DataError` naming it and the fault."""
    path = Path(path)
    if not rate_hz > 0:
        raise DataError(path, f"rate {rate_hz} Hz must be positive")
    if not max_gap_ms > 0:
        raise DataError(path, f"--max-gap-ms {max_gap_ms:g} must be positive")
    tmap = topic_map or TopicMap()
    topics, meta = _open_messages(path)
    _check_ros2(path, topics)
    conv = _choose(topics, tmap)
    arms = _needed(path, topics, tmap.resolve(conv), tmap, conv)
    streams = {(arm, q): _stream(path, t, topics[t], q) for arm, qs in arms.items() for q, t in qs.items()}
    gap_ns = int(round(max_gap_ms * 1e6))
    all_streams = list(streams.values())
    t0 = min(int(s.t[0]) for s in all_streams)
    segs = _segments(all_streams, gap_ns)
    step = lambda k: np.round(k * (1e9 / rate_hz)).astype(np.int64)  # noqa: E731
    grids = []
    for a, b in segs:
        g = a + step(np.arange(int((b - a) * rate_hz / 1e9) + 2))  # one beyond b at most, cut next
        grids.append(g[g <= b])
    name, task, user = _identity(path, meta)
    kept = [g for g in grids if len(g) >= 2]
    if not kept:
        raise DataError(path, f"no stretch of at least 2 samples at {rate_hz:g} Hz where every stream is within "
                        f"--max-gap-ms {max_gap_ms:g} of its neighbours" + (f" ({_gaps(all_streams, gap_ns, t0)[0]})"
                                                                             if _gaps(all_streams, gap_ns, t0) else ""))
    trials = []
    for i, g in enumerate(kept, start=1):
        kin = np.zeros((len(g), N_COLUMNS))
        for (arm, q), s in streams.items():
            if q == "pose":
                v = _interp(s, g, quaternion=True)
                kin[:, column_slice(f"{arm}.pos")] = v[:, :3]
                kin[:, column_slice(f"{arm}.rot")] = quat_rows(v[:, 3:])
            elif q == "grip":
                kin[:, column_slice(f"{arm}.grip")] = _interp(s, g)
            else:
                v = _interp(s, g)
                kin[:, column_slice(f"{arm}.linvel")], kin[:, column_slice(f"{arm}.rotvel")] = v[:, :3], v[:, 3:]
        derived = [arm for arm in arms if (arm, "velocity") not in streams]
        for arm in derived:
            _derivatives(kin, arm, 1.0 / rate_hz)
        part = name if len(kept) == 1 else f"{name}.part{i}"
        trials.append(Trial(name=part, task=task, user=user, kin=kin, rate_hz=float(rate_hz),
                            skill=meta.get("skill") or None, grs=int(meta["grs"]) if meta.get("grs") else None,
                            source=str(path), meta={"bag": {"convention": conv, "start_ns": int(g[0]),
                                                            "topics": {a: dict(q) for a, q in arms.items()},
                                                            "velocity_from_differences": derived}}))
    notes = []
    if len(grids) > 1 or _gaps(all_streams, gap_ns, t0):
        parts = ", ".join(f"{t.name} ({len(t)} samples)" for t in trials)
        dropped = len(grids) - len(kept)
        for gap in _gaps(all_streams, gap_ns, t0):
            notes.append(f"{path}: {gap} (more than --max-gap-ms {max_gap_ms:g}): not interpolated across; the "
                         f"trial is split there: {parts}" + (f"; {dropped} piece(s) under 2 samples dropped"
                                                             if dropped else ""))
    return BagTrials(trials, notes)


def _identity(path: Path, meta: dict) -> tuple[str, str, str]:
    """(name, task, user) from the bag's ``tikf.trial`` metadata, else its file name (``<Task>_<User><NNN>``), else
    the file's stem with task ``bag`` and user ``-``."""
    stem = path.name[:-5] if path.name.endswith(".mcap") else path.stem
    if meta.get("name") and meta.get("task") and meta.get("user"):
        return meta["name"], meta["task"], meta["user"]
    m = _NAME_RE.match(stem + ".txt")
    if m:
        return f"{m['task']}_{m['user']}{int(m['number']):03d}", m["task"], m["user"]
    return stem, "bag", "-"


def is_bag_source(path) -> bool:
    """Whether ``path`` is a ``.mcap`` file or a folder holding ``.mcap`` files (and no JIGSAWS layout)."""
    p = Path(path)
    if p.is_file():
        return p.suffix == ".mcap"
    if p.is_dir():
        if (p / "kinematics").is_dir() or any((d / "kinematics").is_dir() for d in p.iterdir() if d.is_dir()):
            return False
        return any(p.rglob("*.mcap"))
    return str(path).endswith(".mcap")


def load_bags(path, task: str | None = None, users=None, skill=None, rate_hz: float | None = None,
              max_gap_ms: float = DEFAULT_MAX_GAP_MS, topic_map: TopicMap | None = None,
              note: Callable[[str], None] | None = None) -> LoadResult:
    """Every trial of a bag file or of the ``.mcap`` files under a folder (recursively, sorted), filtered by task,
    users and skill like :func:`tikf.data.jigsaws.load_dataset`; a bag that fails is one DataError in ``errors``,
    each gap a line passed to ``note``."""
    p = Path(path)
    if not p.exists():
        raise DataError(p, "does not exist")
    files = [p] if p.is_file() else sorted(p.rglob("*.mcap"))
    if not files:
        raise DataError(p, "holds no ROS 2 bags (*.mcap)")
    users = set(users) if users else None
    res = LoadResult()
    for f in files:
        try:
            got = read_bag(f, rate_hz or DEFAULT_RATE_HZ, max_gap_ms, topic_map)
        except DataError as e:
            res.errors.append(e)
            continue
        for line in got.notes:
            (note or (lambda _s: None))(line)
        for t in got.trials:
            if (task and t.task != task) or (users and t.user not in users) or (skill and t.skill != skill):
                continue
            res.trials.append(t)
    res.trials.sort(key=lambda t: t.name)
    return res


# ---------------------------------------------------------------------------------------------- writing
_SAFE = re.compile(r"[^A-Za-z0-9_.-]")


class BagWriter:
    """A ROS 2 bag written atomically to ``path`` (``mcap_ros2``'s writer, zstd chunks): schemas registered once per
    type with their complete ``ros2msg`` definitions, messages by topic. Use as a context manager."""

    def __init__(self, path, what: str | None = None):
        self.path, self.what = Path(path), what
        self._schemas: dict[str, object] = {}

    def __enter__(self) -> BagWriter:
        from mcap_ros2.writer import Writer

        from tikf.fileio import atomic_output

        self._out = atomic_output(self.path, self.what)
        self._f = self._out.__enter__()
        self._w = Writer(self._f)
        return self

    def write(self, topic: str, datatype: str, msg: dict, t_ns: int) -> None:
        schema = self._schemas.get(datatype)
        if schema is None:
            schema = self._schemas[datatype] = self._w.register_msgdef(datatype, M.definition(datatype))
        self._w.write_message(topic, schema, msg, log_time=int(t_ns), publish_time=int(t_ns))

    def metadata(self, name: str, data: dict) -> None:
        self._w.add_metadata(name, {k: str(v) for k, v in data.items() if v is not None})

    def __exit__(self, *exc) -> None:
        try:
            if exc[0] is None:
                self._w.finish()
        finally:
            self._out.__exit__(*exc)


def pose_msg(t_ns: int, frame: str, p, R_or_q) -> dict:
    """A ``PoseStamped`` at ``t_ns``: position ``p`` and a rotation (3×3) or quaternion (w, x, y, z)."""
    q = np.asarray(R_or_q, dtype=np.float64)
    if q.shape == (3, 3):
        q = np.zeros(4) if not np.any(q) else pose.quat(pose.project(q))
    return {"header": M.header(t_ns, frame), "pose": _pose(p, q)}


def _pose(p, q) -> dict:
    return {"position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
            "orientation": {"x": float(q[1]), "y": float(q[2]), "z": float(q[3]), "w": float(q[0])}}


def pose_cov_msg(t_ns: int, frame: str, p, q, cov6) -> dict:
    """A ``PoseWithCovarianceStamped``: position, quaternion (w, x, y, z), the 6×6 covariance (row-major)."""
    return {"header": M.header(t_ns, frame), "pose": {"pose": _pose(p, q),
                                                      "covariance": [float(c) for c in np.ravel(cov6)]}}


def joint_msg(t_ns: int, name: str, position: float) -> dict:
    return {"header": M.header(t_ns, ""), "name": [name], "position": [float(position)], "velocity": [], "effort": []}


def twist_msg(t_ns: int, frame: str, v, w) -> dict:
    vec = lambda a: {"x": float(a[0]), "y": float(a[1]), "z": float(a[2])}  # noqa: E731
    return {"header": M.header(t_ns, frame), "twist": {"linear": vec(v), "angular": vec(w)}}


def write_trial(trial: Trial, path, start_ns: int = START_NS, frame: str = "world",
                arm_names: dict[str, str] | None = None) -> Path:
    """``trial`` as a ROS 2 bag with the dVRK 2.x names (module docstring): per arm ``measured_cp`` (the rotation
    block projected on SO(3), as its quaternion; a zero block as a zero quaternion), the gripper or jaw
    ``measured_js`` and ``measured_cv`` (the trial's velocity columns), sample k stamped ``start_ns +
    round(k·1e9/rate_hz)``; metadata ``tikf.trial`` (name, task, user, skill, GRS, rate, source). Atomic."""
    names = {**DVRK_ARM, **(arm_names or {})}
    t = start_ns + np.round(np.arange(len(trial)) * (1e9 / trial.rate_hz)).astype(np.int64)
    with BagWriter(path, "--out") as w:
        w.metadata(METADATA, {"name": trial.name, "task": trial.task, "user": trial.user, "skill": trial.skill,
                              "grs": trial.grs, "rate_hz": repr(float(trial.rate_hz)), "source": trial.source})
        topics = {arm: dvrk2_topics(arm, names[arm]) for arm in ARMS}
        cols = {arm: {q: trial.get(f"{arm}.{q}") for q in ("pos", "grip", "linvel", "rotvel")} for arm in ARMS}
        quats = {arm: _quats(trial.get(f"{arm}.rot").reshape(-1, 3, 3)) for arm in ARMS}
        for k, tk in enumerate(t.tolist()):
            for arm in ARMS:
                tp, c = topics[arm], cols[arm]
                w.write(tp["pose"], M.POSE_STAMPED, {"header": M.header(tk, frame),
                                                     "pose": _pose(c["pos"][k], quats[arm][k])}, tk)
                joint = "gripper" if arm.startswith("mtm") else "jaw"
                w.write(tp["grip"], M.JOINT_STATE, joint_msg(tk, joint, c["grip"][k, 0]), tk)
                w.write(tp["velocity"], M.TWIST_STAMPED, twist_msg(tk, frame, c["linvel"][k], c["rotvel"][k]), tk)
    return Path(path)


def _quats(R: np.ndarray) -> np.ndarray:
    """Quaternions (w, x, y, z) of rotation blocks, each projected on SO(3) first; a zero block → zeros."""
    zero = ~np.any(R.reshape(len(R), 9), axis=1)
    q = pose.quat(pose.project(np.where(zero[:, None, None], np.eye(3), R)))
    q[zero] = 0.0
    return q


def bag_name(trial: Trial) -> str:
    """The file name of a trial's bag: ``<name>.mcap`` (characters other than letters, digits, ``_.-`` as ``_``)."""
    return _SAFE.sub("_", trial.name) + ".mcap"
