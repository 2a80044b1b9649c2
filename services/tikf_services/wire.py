"""The wire schema: one pydantic model per message, msgpack on the wire, key expressions as constants.

Every message carries ``v`` (the schema version) and integer-nanosecond timestamps on named clocks:
``sample_time_ns`` — time of the sample in the trial (k · dt, trial clock); ``publish_time_ns`` — wall
clock (``time.time_ns()``) when its first publisher sent it; receive times never travel, they are taken
by the receiver. :func:`decode` raises :class:`WireError` whose ``reason`` is one of :data:`REASONS`, so
a service can count rejects by reason and keep going.
"""

from __future__ import annotations

import functools
import math
from typing import Annotated, ClassVar, Literal

import msgpack
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, field_validator

VERSION = 4
PREFIX = "tikf"

# streams under tikf/<session>/ — the two-way loop: surgeon side (console, estimator), patient side (robot)
MTM_RAW = "mtm/raw"  # surgeon-console → network-shaper (forward link) and the patient-estimator (local): commands
MTM_NET = "mtm/net"  # network-shaper → patient-robot: the commands as the forward link delivers them
PSM_RAW = "psm/raw"  # patient-robot → network-shaper (backward link): PSM samples with the command they had applied
PSM_NET = "psm/net"  # network-shaper → patient-estimator, monitor: the PSM samples after the backward link
TRUTH = "truth"  # patient-robot → monitor only (outside the shaped path): where the instrument actually is
ESTIMATE = "estimate"  # patient-estimator → monitor: now, commanded, and the baselines beside them
GIVEN_ESTIMATE = "estimate/given"  # patient-estimator → monitor: a given estimator's (--estimator module:Class)
CONTROL = "control"  # surgeon-console → everyone: trial start / end
STATS = "stats"  # every service: tikf/<session>/stats/<service>
SHAPER_SET = "shaper/set"  # the operator → network-shaper: a new condition of a link at run time
ALIVE = "alive"  # liveliness tokens: tikf/<session>/alive/<service>

SERVICES = ("router", "surgeon-console", "network-shaper", "patient-robot", "patient-estimator", "monitor")
BACKWARD, FORWARD = 0, 1  # the links: PSM samples patient → surgeon, commands surgeon → patient (seed streams)
LINKS = {BACKWARD: "backward", FORWARD: "forward"}

MAX_PAYLOAD_BYTES = 64 * 1024
# sample times beyond ~11.6 days or publish times outside 2020..2100 are absurd
MAX_SAMPLE_TIME_NS = 10**15
MIN_WALL_NS = 1_577_836_800 * 10**9
MAX_WALL_NS = 4_102_444_800 * 10**9

REASONS = ("too_large", "not_msgpack", "not_a_map", "version", "schema", "non_finite", "timestamp", "rotation",
           "session", "duplicate", "stale", "future")


def key(session: str, stream: str) -> str:
    """``tikf/<session>/<stream>``."""
    return f"{PREFIX}/{session}/{stream}"


class WireError(ValueError):
    """A message that cannot be used; ``reason`` is one of :data:`REASONS`."""

    def __init__(self, reason: str, detail: str):
        self.reason = reason
        super().__init__(f"{reason}: {detail}")


Finite = Annotated[float, Field(allow_inf_nan=False)]
SeqNo = Annotated[int, Field(ge=0, lt=2**53)]
SampleTime = Annotated[int, Field(ge=0, le=MAX_SAMPLE_TIME_NS)]
WallTime = Annotated[int, Field(ge=MIN_WALL_NS, le=MAX_WALL_NS)]
Session = Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")]


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)
    STREAM: ClassVar[str] = ""
    v: Literal[4] = VERSION
    session: Session


class MtmSample(_Msg):
    """One master sample — a command to the robot: both MTM arms, 19 columns each (JIGSAWS columns 1–38)."""

    STREAM: ClassVar[str] = MTM_RAW
    seq: SeqNo  # the sample index k in the trial
    sample_time_ns: SampleTime
    publish_time_ns: WallTime
    mtm: list[Finite] = Field(min_length=38, max_length=38)
    injected_delay_ns: int = Field(0, ge=0, le=60 * 10**9)  # set by the network-shaper


class PsmSample(_Msg):
    """One patient-side sensor sample: both PSM arms, 19 columns each (JIGSAWS columns 39–76), taken at the robot's
    tick ``seq`` while command ``command_seq`` was in force (the echo the surgeon side learns the forward link from).
    """

    STREAM: ClassVar[str] = PSM_RAW
    seq: SeqNo  # the robot's tick
    command_seq: SeqNo  # the command in force at that tick
    sample_time_ns: SampleTime
    publish_time_ns: WallTime
    psm: list[Finite] = Field(min_length=38, max_length=38)
    injected_delay_ns: int = Field(0, ge=0, le=60 * 10**9)


class Truth(_Msg):
    """Where the instrument actually is at the robot's tick ``seq`` (command ``command_seq`` in force), and where it
    would be had every command arrived (``psm_commanded``, the recording at ``seq``): for the monitor only."""

    STREAM: ClassVar[str] = TRUTH
    seq: SeqNo
    command_seq: SeqNo
    sample_time_ns: SampleTime
    publish_time_ns: WallTime
    psm: list[Finite] = Field(min_length=38, max_length=38)
    psm_commanded: list[Finite] = Field(min_length=38, max_length=38)


STALE = 1  # Estimate.flags bit: the newest measurement is older than watchdog_ms
NO_DATA = 2  # no trial running / no measurement yet


Pos = Annotated[list[Finite], Field(min_length=3, max_length=3)]
Cov3 = Annotated[list[Finite], Field(min_length=9, max_length=9)]  # a 3×3 covariance, row-major
QUAT_NORM_TOL = 1e-6  # a quaternion further than this from unit norm is refused


def _unit(q: list[float]) -> list[float]:
    if abs(math.sqrt(sum(x * x for x in q)) - 1.0) > QUAT_NORM_TOL:
        raise ValueError(f"quaternion of norm {math.sqrt(sum(x * x for x in q)):.9g}, not 1")
    return q


Quat = Annotated[list[Finite], Field(min_length=4, max_length=4), AfterValidator(_unit)]  # (w, x, y, z), unit


class InstrumentEstimate(BaseModel):
    """One instrument's estimates at a tick (the surgeon side): ``now`` — where it is, the commands sent since still
    in flight — with its calibrated spread, ``commanded`` — where it will be once they are executed —, and what a
    display would show without an estimator, ``zoh`` (the newest sample) and ``dr`` (it composed with the master's
    motion since). Position in metres (variance m² per axis), orientation as a unit quaternion (w, x, y, z) with a
    3×3 covariance on its tangent space (rad², row-major), jaw in radians (variance rad²); an instrument whose model
    has no orientation or jaw map leaves those fields None."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)
    pos: Pos
    var: Pos
    commanded_pos: Pos
    commanded_var: Pos
    zoh_pos: Pos
    dr_pos: Pos
    quat: Quat | None = None
    quat_cov: Cov3 | None = None
    commanded_quat: Quat | None = None
    commanded_quat_cov: Cov3 | None = None
    zoh_quat: Quat | None = None
    dr_quat: Quat | None = None
    jaw: Finite | None = None
    jaw_var: Finite | None = None
    commanded_jaw: Finite | None = None
    commanded_jaw_var: Finite | None = None
    zoh_jaw: Finite | None = None
    dr_jaw: Finite | None = None


SIDES = ("right", "left")  # the instruments, in the order reports list them


class Estimate(_Msg):
    """The estimator's output for tick ``step`` (the surgeon side): every instrument's estimates by side
    (``right``/``left``, one or both)."""

    STREAM: ClassVar[str] = ESTIMATE
    seq: SeqNo  # tick counter
    step: SeqNo  # the tick (sample index) the estimate is for
    sample_time_ns: SampleTime
    publish_time_ns: WallTime
    filter: Literal["tikf", "paper", "zoh"]
    instruments: dict[Literal["right", "left"], InstrumentEstimate] = Field(min_length=1, max_length=2)
    age_ms: Finite  # age of the newest measurement at this tick
    flags: int = Field(0, ge=0)
    late_ns: int = Field(0, ge=-10**12, le=10**12)  # tick start minus its schedule
    compute_ns: int = Field(0, ge=0, le=10**12)  # CPU time of the tick (thread clock: preemption excluded)
    trial: str = ""


FAILED = 4  # GivenEstimate.flags bit: the estimator raised or gave a wrong shape or NaN: the newest sample shown
OVER_BUDGET = 8  # GivenEstimate.flags bit: the estimator took longer than its tick budget
NO_ESTIMATE = 16  # GivenEstimate.flags bit: the estimator gave none (None): the newest sample shown
Name = Annotated[str, Field(pattern=r"^[A-Za-z_][A-Za-z0-9_]{0,63}$")]


class GivenInstrumentEstimate(BaseModel):
    """One instrument's estimate by a given estimator (:mod:`tikf.estimators`): ``pos`` (now, m) and what else it
    gives — ``var`` (m² per axis), ``commanded_pos``/``commanded_var``, ``quat`` (unit, w, x, y, z)/``quat_cov``
    (3×3, rad², row-major), ``commanded_quat``/``commanded_quat_cov``, ``jaw``/``jaw_var`` (rad / rad²),
    ``commanded_jaw``/``commanded_jaw_var``; None where it gives none."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)
    pos: Pos
    var: Pos | None = None
    commanded_pos: Pos | None = None
    commanded_var: Pos | None = None
    quat: Quat | None = None
    quat_cov: Cov3 | None = None
    commanded_quat: Quat | None = None
    commanded_quat_cov: Cov3 | None = None
    jaw: Finite | None = None
    jaw_var: Finite | None = None
    commanded_jaw: Finite | None = None
    commanded_jaw_var: Finite | None = None


class GivenEstimate(_Msg):
    """A given estimator's output for tick ``step``, published after the built-in :class:`Estimate` of that tick:
    ``estimator`` its name, ``instruments`` by side; ``flags`` STALE (1) with FAILED (4: it raised or gave a wrong
    shape or NaN) or NO_ESTIMATE (16: it gave none) — the newest sample shown —, OVER_BUDGET (8: its compute beyond
    the tick budget); ``compute_ns`` its own CPU time this tick."""

    STREAM: ClassVar[str] = GIVEN_ESTIMATE
    seq: SeqNo
    step: SeqNo
    sample_time_ns: SampleTime
    publish_time_ns: WallTime
    estimator: Name
    instruments: dict[Literal["right", "left"], GivenInstrumentEstimate] = Field(min_length=1, max_length=2)
    flags: int = Field(0, ge=0)
    compute_ns: int = Field(0, ge=0, le=10**12)
    trial: str = ""


class TrialControl(_Msg):
    """Trial start / end, with what a receiver needs to follow it."""

    STREAM: ClassVar[str] = CONTROL
    event: Literal["start", "end"]
    trial: str
    rate_hz: Finite = Field(gt=0, le=20_000)
    n_samples: int = Field(ge=1, lt=2**40)
    start_time_ns: WallTime  # wall-clock time at which sample 0 is (was) published
    publish_time_ns: WallTime
    arm: Literal["left", "right", "both"] = "both"  # the instruments to estimate
    seed: int = 0
    source: str = ""
    run: int = Field(0, ge=0)  # increases with each trial of a --loop run
    initial_mtm: list[Finite] = Field([], max_length=38)  # sample 0's rows (start only): the known
    initial_psm: list[Finite] = Field([], max_length=38)  # initial condition every filter starts from
    # (start only) the names of the 38 values of MtmSample.mtm and of PsmSample.psm / Truth.psm, in order
    mtm_columns: list[Annotated[str, Field(max_length=32)]] = Field([], max_length=38)
    psm_columns: list[Annotated[str, Field(max_length=32)]] = Field([], max_length=38)

    @field_validator("trial", "source")
    @classmethod
    def _short(cls, v: str) -> str:
        if len(v) > 256:
            raise ValueError("longer than 256 characters")
        return v


class ServiceStats(_Msg):
    """A service's counters, about once a second."""

    STREAM: ClassVar[str] = STATS
    service: str = Field(max_length=64)
    pid: int = Field(ge=0)
    publish_time_ns: WallTime
    counters: dict[str, int] = {}
    gauges: dict[str, Finite] = {}
    trial: str = Field("", max_length=256)  # the trial the service is following, if any
    run: int = Field(-1, ge=-1)
    trial_counters: dict[str, int] = {}  # the same counters since that trial started
    heartbeat: int = Field(0, ge=0, lt=2**63)  # iterations of the service's real-time loop (0: not reported)
    seq: SeqNo = 0  # this service's stats messages since it started (a gap: stats lost on the way)


class ShaperSet(_Msg):
    """A new network condition for the shaper at run time (a :class:`tikf.network.Condition` as a dict)."""

    STREAM: ClassVar[str] = SHAPER_SET
    path: Literal["backward", "forward", "both"] = "both"
    condition: dict
    publish_time_ns: WallTime


MESSAGES = (MtmSample, PsmSample, Truth, Estimate, GivenEstimate, TrialControl, ServiceStats, ShaperSet)
# the message type of each stream (the shaper forwards samples unchanged: */net carry the */raw types)
BY_STREAM = {MTM_RAW: MtmSample, MTM_NET: MtmSample, PSM_RAW: PsmSample, PSM_NET: PsmSample, TRUTH: Truth,
             ESTIMATE: Estimate, GIVEN_ESTIMATE: GivenEstimate, CONTROL: TrialControl, SHAPER_SET: ShaperSet}
MEDIA_TYPE = "application/msgpack"


def encoding(cls: type[_Msg]) -> str:
    """The Zenoh encoding every put of a ``cls`` message carries: the media type, then the message type and the
    schema version as its schema, e.g. ``application/msgpack;tikf.MtmSample/v2``."""
    return f"{MEDIA_TYPE};tikf.{cls.__name__}/v{VERSION}"


def message_of(stream: str) -> type[_Msg]:
    """The message type published on ``stream`` (``stats/<service>`` is :class:`ServiceStats`); KeyError otherwise."""
    return ServiceStats if stream.startswith(STATS + "/") else BY_STREAM[stream]


def encode(msg: _Msg) -> bytes:
    """msgpack of the message's fields."""
    return msgpack.packb(msg.model_dump(), use_bin_type=True)


def encode_fields(cls: type[_Msg], session: str, **fields) -> bytes:
    """The bytes of ``encode(cls(session=session, **fields))`` without building (or validating) the model, for the
    real-time loops whose fields come from the service itself (tests check both give the same bytes); a field left
    out takes its default."""
    doc = {"v": VERSION, "session": session}
    for name, default in _defaults(cls):
        doc[name] = fields[name] if name in fields else default
    return msgpack.packb(doc, use_bin_type=True)


@functools.cache
def _defaults(cls: type[_Msg]) -> tuple[tuple[str, object], ...]:
    """(name, default) of every field of ``cls`` after ``v`` and ``session``, in order (made once per class: reading
    pydantic's field table cost the 1 kHz loop more than packing the message)."""
    return tuple((name, f.get_default(call_default_factory=True)) for name, f in cls.model_fields.items()
                 if name not in ("v", "session"))


def decode(cls: type[_Msg], payload: bytes, session: str | None = None):
    """Validate ``payload`` as a ``cls`` message (of ``session``, when given) or raise :class:`WireError`."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise WireError("too_large", f"{len(payload)} bytes")
    try:
        doc = msgpack.unpackb(payload, raw=False, strict_map_key=True, max_bin_len=MAX_PAYLOAD_BYTES)
    except Exception as e:  # msgpack raises several types for garbage
        raise WireError("not_msgpack", type(e).__name__) from None
    if not isinstance(doc, dict):
        raise WireError("not_a_map", type(doc).__name__)
    if doc.get("v") != VERSION:
        raise WireError("version", f"v={doc.get('v')!r}, expected {VERSION}")
    try:
        msg = cls.model_validate(doc)
    except ValidationError as e:
        err = e.errors()[0]
        loc = ".".join(str(x) for x in err["loc"])
        typ = err.get("type", "")
        if typ == "finite_number":
            raise WireError("non_finite", loc) from None
        if "time_ns" in loc and typ in ("greater_than_equal", "less_than_equal"):
            raise WireError("timestamp", f"{loc}: {err['msg']}") from None
        if loc.endswith("quat") and typ == "value_error":  # a quaternion that is not a unit one
            raise WireError("rotation", f"{loc}: {err['msg']}") from None
        raise WireError("schema", f"{loc}: {err['msg']}") from None
    if session is not None and msg.session != session:
        raise WireError("session", f"message of session {msg.session!r}")
    return msg


def finite(xs) -> bool:
    return all(math.isfinite(x) for x in xs)
