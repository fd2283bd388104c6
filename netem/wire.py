"""The wire format: every message that crosses between processes, defined once.

Each message is a frozen pydantic model (the schema) and travels as one msgpack array::

    [version, kind, sender, seq, stamp, <the kind's own fields in declaration order>]

Arrays travel as ``[shape, raw little-endian float64 bytes]``, tuples as arrays, dicts as
maps. Sender id 0 is infrastructure (plant, launcher, CLI); robots are 1..N.

:func:`decode` validates everything and raises :class:`~fdir.netem.errors.WireError` (and nothing
else) with a stable ``reason`` code from :data:`REASONS`. The rules live in the models'
validators. The hot kinds (YHat, Measurement, Input: several a tick per robot) first meet a
fast predicate that builds the message without pydantic's per-message overhead; whatever it
does not accept goes through pydantic, which names the reason (or accepts it after all: the
predicate is an optimisation, never the judge). tests/test_netem_wire.py proves the two
accept exactly the same payloads and build equal messages. Receivers count rejections with a
:class:`RejectCounter`, which logs once per reason.
"""

from __future__ import annotations

import logging
import math
import operator
import struct
import sys
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar, Literal, Self

import msgpack
import numpy as np
import numpy.typing as npt
from fdir.netem import keys
from fdir.netem.config import parse_net_spec, parse_selector
from fdir.netem.errors import WireError
from fdir.netem.links import LinkSettings
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PlainSerializer,
    PlainValidator,
    ValidationError,
    ValidationInfo,
    model_validator,
)

WIRE_VERSION = 1
MAX_ROBOT_ID = 65535
"""Upper bound on ids when no :class:`Limits` is given (keeps ids sane on the wire)."""

REASONS = (
    "truncated",        # the msgpack data ends early
    "trailing_data",    # bytes after one complete msgpack object
    "not_msgpack",      # not msgpack at all
    "not_message",      # msgpack, but not a message array
    "bad_version",      # version field is not WIRE_VERSION
    "unknown_kind",     # kind code not in the catalogue
    "bad_field",        # a field of the wrong type or an invalid value
    "id_out_of_range",  # a robot id outside 1..max_robot (or members not strictly increasing)
    "size_mismatch",    # array bytes vs shape, shape vs members / state dimension
    "not_finite",       # NaN or inf anywhere
    "sender_mismatch",  # sender inconsistent with the key it came on or with the kind
    "kind_mismatch",    # a message of another kind than the key carries
)

FloatArray = npt.NDArray[np.float64]
_LITTLE = sys.byteorder == "little"
_U63 = 1 << 63
_SMALL = 64  # arrays up to this size are checked in Python: cheaper than a numpy call
_MAX_DIM = 1 << 20  # bound on each array dimension on the wire
_log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Limits:
    """What the receiver knows: robot ids are 1..max_robot, state dimension ``dim``."""

    max_robot: int = MAX_ROBOT_ID
    dim: int | None = None


_NO_LIMITS = Limits()


def _limits(info: ValidationInfo) -> Limits:
    ctx = info.context
    if isinstance(ctx, Mapping):
        lim = ctx.get("limits")
        if isinstance(lim, Limits):
            return lim
    return _NO_LIMITS


# ---- the checks the model validators share ----------------------------------------------


def _check_robot(v: object, name: str, lim: Limits) -> int:
    if type(v) is not int:
        raise WireError("bad_field", f"{name} = {v!r}: expected an int robot id")
    if not 1 <= v <= lim.max_robot:
        raise WireError("id_out_of_range", f"{name} = {v}: robot ids are 1..{lim.max_robot}")
    return v


def _check_stamp(v: object) -> float:
    if type(v) is not float and type(v) is not int:
        raise WireError("bad_field", f"stamp = {v!r}: expected a float")
    if not math.isfinite(v):
        raise WireError("not_finite", f"stamp = {v!r}")
    return float(v)


def _check_ids(v: object, name: str, lim: Limits) -> tuple[int, ...]:
    if not isinstance(v, tuple | list) or not v:
        raise WireError("bad_field", f"{name} = {v!r}: expected a non-empty list of robot ids")
    prev = 0
    for x in v:
        if type(x) is not int:
            raise WireError("bad_field", f"{name} = {list(v)!r}: ids are ints")
        if x <= prev:
            reason = "id_out_of_range"
            raise WireError(reason, f"{name} = {list(v)!r}: ids are >= 1, strictly increasing")
        prev = x
    if prev > lim.max_robot:
        raise WireError("id_out_of_range", f"{name} = {list(v)!r}: robot ids are "
                        f"1..{lim.max_robot}")
    return tuple(v)


def _check_finite(a: FloatArray, name: str) -> None:
    # (a.sum() would be cheaper than either, but overflows to inf on large finite values.)
    small = a.size <= _SMALL
    if not (all(map(math.isfinite, a.ravel().tolist())) if small else np.isfinite(a).all()):
        raise WireError("not_finite", f"{name} holds NaN or inf")


def _check_rows(a: FloatArray, name: str, rows: int, lim: Limits) -> None:
    if a.ndim != 2 or a.shape[0] != rows:
        raise WireError("size_mismatch", f"{name}.shape = {a.shape}: expected ({rows}, n)")
    if lim.dim is not None and a.shape[1] != lim.dim:
        raise WireError("size_mismatch", f"{name}.shape = {a.shape}: state dimension is {lim.dim}")
    if a.shape[1] < 1:
        raise WireError("size_mismatch", f"{name}.shape = {a.shape}: empty blocks")


def _check_vector(a: FloatArray, name: str, lim: Limits, size: int | None = None) -> None:
    want = size if size is not None else lim.dim
    if a.ndim != 1 or (want is not None and a.shape[0] != want) or a.shape[0] < 1:
        raise WireError("size_mismatch", f"{name}.shape = {a.shape}: expected ({want or 'n'},)")


def _to_array(v: object) -> FloatArray:
    """The model-side array validator: a read-only float64 array, finite."""
    try:
        a = np.array(v, dtype=np.float64)  # copies, so the message owns its data
    except (TypeError, ValueError) as exc:
        raise WireError("bad_field", f"not a float array: {exc}") from None
    _check_finite(a, "array")
    a.flags.writeable = False
    return a


def _array_list(a: FloatArray) -> list[Any]:
    return a.tolist()  # type: ignore[no-any-return]


Array = Annotated[
    FloatArray,
    PlainValidator(_to_array),
    PlainSerializer(_array_list, when_used="json"),
]


# ---- the messages ------------------------------------------------------------------------


class Message(BaseModel):
    """Header common to every message. Models are frozen; arrays are read-only."""

    model_config = ConfigDict(frozen=True, extra="forbid", arbitrary_types_allowed=True)

    KIND: ClassVar[int] = 0
    CHANNEL: ClassVar[keys.Channel | None] = None

    version: int = WIRE_VERSION
    sender: int = Field(ge=0, le=MAX_ROBOT_ID)
    seq: int = Field(0, ge=0, lt=_U63)
    stamp: float = 0.0

    @model_validator(mode="after")
    def _check_header(self, info: ValidationInfo) -> Self:
        if self.version != WIRE_VERSION:
            raise WireError("bad_version", f"version = {self.version!r}, expected {WIRE_VERSION}")
        _check_stamp(self.stamp)
        self._check(_limits(info))
        return self

    def _check(self, lim: Limits) -> None:
        """Kind-specific invariants; raise WireError."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for name in type(self).model_fields:
            a, b = getattr(self, name), getattr(other, name)
            if isinstance(a, np.ndarray):
                if not (isinstance(b, np.ndarray) and a.shape == b.shape
                        and bool(np.array_equal(a, b))):
                    return False
            elif a != b:
                return False
        return True

    def __hash__(self) -> int:
        return hash((type(self).__name__, self.sender, self.seq, self.stamp))


class YHat(Message):
    """Robot ``sender``'s estimate ^i y_hat of the team, eq. (6): one block per member id."""

    KIND: ClassVar[int] = 1
    CHANNEL: ClassVar[keys.Channel | None] = keys.Channel.YHAT

    step: int = Field(ge=0, lt=_U63)
    members: tuple[int, ...]
    y_hat: Array
    #: (l, ids known to have isolated l, those of them that did for a communication
    #: fault), sorted by l (fdir.agents.brain: agreement, and the rejoin rule's cause).
    verdicts: tuple[tuple[int, tuple[int, ...], tuple[int, ...]], ...] = ()
    #: Per member (same order), the newest time the sender has heard of it (silence).
    heard: tuple[float, ...] = ()
    #: The sender's neighbours (healing).
    links: tuple[int, ...] = ()

    def _check(self, lim: Limits) -> None:
        _check_robot(self.sender, "sender", lim)
        _check_ids(self.members, "members", lim)
        if self.sender not in self.members:
            raise WireError("sender_mismatch", f"sender {self.sender} is not in members "
                            f"{list(self.members)}")
        _check_rows(self.y_hat, "y_hat", len(self.members), lim)
        prev = 0
        for robot, ids, comm in self.verdicts:
            _check_robot(robot, "verdicts robot", lim)
            if robot <= prev:
                raise WireError("bad_field", f"verdicts: robots not sorted at {robot}")
            prev = robot
            if ids:
                _check_ids(ids, "verdicts ids", lim)
            if comm:
                _check_ids(comm, "verdicts comm ids", lim)
                if not set(comm) <= set(ids):
                    raise WireError("bad_field", f"verdicts: comm ids {list(comm)} about "
                                    f"robot {robot} are not among {list(ids)}")
        if self.heard and len(self.heard) != len(self.members):
            raise WireError("size_mismatch", f"heard has {len(self.heard)} entries for "
                            f"{len(self.members)} members")
        if not all(map(math.isfinite, self.heard)):
            raise WireError("not_finite", "heard holds NaN or inf")
        if self.links:
            _check_ids(self.links, "links", lim)
            if self.sender in self.links:
                raise WireError("bad_field", f"links {list(self.links)} name the sender")


class Measurement(Message):
    """x_{i,m} = x_i + eta_i, eq. (3), from the plant (sender 0) to robot ``robot``."""

    KIND: ClassVar[int] = 2
    CHANNEL: ClassVar[keys.Channel | None] = keys.Channel.MEAS

    sender: int = 0
    step: int = Field(ge=0, lt=_U63)
    robot: int
    x_m: Array

    def _check(self, lim: Limits) -> None:
        if self.sender != 0:
            raise WireError("sender_mismatch", f"sender = {self.sender}: measurements come "
                            "from 0")
        _check_robot(self.robot, "robot", lim)
        _check_vector(self.x_m, "x_m", lim)


class Measurements(Message):
    """Every robot's x_{i,m} = x_i + eta_i, eq. (3), of one step in one message from the
    plant (sender 0): row p of ``x_m`` is robot ``ids[p]``'s. One put a step instead of N
    (each robot reads its own row)."""

    KIND: ClassVar[int] = 13
    CHANNEL: ClassVar[keys.Channel | None] = keys.Channel.MEAS_ALL

    sender: int = 0
    step: int = Field(ge=0, lt=_U63)
    ids: tuple[int, ...]
    x_m: Array

    def _check(self, lim: Limits) -> None:
        if self.sender != 0:
            raise WireError("sender_mismatch", f"sender = {self.sender}: measurements come "
                            "from 0")
        _check_ids(self.ids, "ids", lim)
        _check_rows(self.x_m, "x_m", len(self.ids), lim)


class Input(Message):
    """u_i, eq. (14)/(15), from robot ``sender`` to the plant."""

    KIND: ClassVar[int] = 3
    CHANNEL: ClassVar[keys.Channel | None] = keys.Channel.INPUT

    step: int = Field(ge=0, lt=_U63)
    u: Array

    def _check(self, lim: Limits) -> None:
        _check_robot(self.sender, "sender", lim)
        _check_vector(self.u, "u", lim)


class Truth(Message):
    """The plant's true state and faults, for recording and display only."""

    KIND: ClassVar[int] = 4
    CHANNEL: ClassVar[keys.Channel | None] = keys.Channel.TRUTH

    sender: int = 0
    step: int = Field(ge=0, lt=_U63)
    ids: tuple[int, ...]
    x: Array
    phi: Array

    def _check(self, lim: Limits) -> None:
        if self.sender != 0:
            raise WireError("sender_mismatch", f"sender = {self.sender}: truth comes from 0")
        _check_ids(self.ids, "ids", lim)
        _check_rows(self.x, "x", len(self.ids), lim)
        _check_rows(self.phi, "phi", len(self.ids), lim)
        if self.phi.shape != self.x.shape:
            raise WireError("size_mismatch", f"phi.shape {self.phi.shape} != x.shape "
                            f"{self.x.shape}")


Scalar = int | float | str | bool | None
Plain = Scalar | tuple[Scalar, ...] | list[Scalar]


class FaultCommand(Message):
    """Inject or clear a fault at the plant; ``fault`` holds fdir.plant.faults.FaultSpec fields,
    which the plant validates."""

    KIND: ClassVar[int] = 5
    CHANNEL: ClassVar[keys.Channel | None] = keys.Channel.FAULT

    sender: int = 0
    action: Literal["inject", "clear"]
    robot: int
    fault: dict[str, Plain] = {}

    def _check(self, lim: Limits) -> None:
        _check_robot(self.robot, "robot", lim)


class FaultAck(Message):
    """The plant's answer to a FaultCommand."""

    KIND: ClassVar[int] = 6
    CHANNEL: ClassVar[keys.Channel | None] = keys.Channel.FAULT

    sender: int = 0
    ok: bool
    message: str = Field("", max_length=4096)


class NetCommand(Message):
    """Change link emulation while running: ``changes`` are LinkSettings fields, applied to
    the links ``links`` names (selectors such as ``"1>2"``, ``"1-2"``; None: every link);
    ``replace`` starts those links from an ideal link. See fdir.netem.config.parse_net_spec."""

    KIND: ClassVar[int] = 7
    CHANNEL: ClassVar[keys.Channel | None] = keys.Channel.NET_CMD

    sender: int = 0
    changes: dict[str, Scalar] = {}
    links: tuple[str, ...] | None = None
    replace: bool = False

    def _check(self, lim: Limits) -> None:
        try:
            LinkSettings(**self.changes)
            for sel in self.links or ():
                parse_selector(sel)
        except ValueError as exc:
            first = " ".join(str(exc).split("\n")[:2])
            raise WireError("bad_field", f"net command: {first}"[:300]) from None

    @classmethod
    def from_spec(cls, spec: str, *, seq: int = 0, stamp: float = 0.0) -> NetCommand:
        """The command a ``--net`` spec stands for."""
        p = parse_net_spec(spec)
        return cls(changes=dict(p.changes), links=None if p.link is None else (p.link,),
                   replace=p.replace, seq=seq, stamp=stamp)


class Status(Message):
    """A robot's periodic report: members, whom it isolated, ||r_k|| / mu_k per member,
    and its decisions so far with their times (``isolations`` as [robot, t] pairs,
    ``resizes`` as [removed, t] pairs), so a monitor that joins late still sees them."""

    KIND: ClassVar[int] = 8
    CHANNEL: ClassVar[keys.Channel | None] = keys.Channel.STATUS

    step: int = Field(ge=0, lt=_U63)
    robot: int
    members: tuple[int, ...]
    isolated: tuple[int, ...] = ()
    ratio: Array
    counters: dict[str, Scalar] = {}
    isolations: tuple[tuple[int, float], ...] = ()
    resizes: tuple[tuple[int, float], ...] = ()
    #: Members the robot cannot reach: in another component of its graph (a cut).
    unreachable: tuple[int, ...] = ()

    def _check(self, lim: Limits) -> None:
        _check_robot(self.robot, "robot", lim)
        if self.unreachable:
            _check_ids(self.unreachable, "unreachable", lim)
        for k, _t in (*self.isolations, *self.resizes):
            _check_robot(k, "isolations/resizes robot", lim)
        if self.sender != self.robot:
            raise WireError("sender_mismatch", f"sender {self.sender} != robot {self.robot}")
        _check_ids(self.members, "members", lim)
        if self.isolated:
            _check_ids(self.isolated, "isolated", lim)
        _check_vector(self.ratio, "ratio", lim, size=len(self.members))


class Control(Message):
    """Launcher -> every process of a team: ``start`` (at wall time ``epoch`` in realtime;
    at once in lockstep) or ``stop``."""

    KIND: ClassVar[int] = 9
    CHANNEL: ClassVar[keys.Channel | None] = keys.Channel.CONTROL

    sender: int = 0
    action: Literal["start", "stop"]
    epoch: float = 0.0

    def _check(self, lim: Limits) -> None:
        if not math.isfinite(self.epoch):
            raise WireError("not_finite", "epoch is not finite")


class Event(Message):
    """A decision of robot ``sender`` at simulated time ``t``: it isolated ``subject``
    (``kind="isolate"``; ``cause`` residual, agreement, or the communication faults silence
    and liveliness), dropped it from its vectors (``"resize"``, ``members`` left), noticed
    a local fault on itself and started compensating (``"local_fault"``), or one of the
    brain's notes (``members`` = the robots it names): ``"ambiguous"``, ``"unconfirmed"``,
    ``"excluded"`` (it learnt it was excluded and parks), ``"cut"``, ``"healed"``. Across
    hosts: ``"cut_off"`` (``sender`` lost the plant and its teammates: its own link is down),
    and once the link is back, ``"refused"`` (the team had excluded it and the rejoin rule
    keeps it out) or ``"rejoined"`` (it is a member again); ``subject`` is ``sender``."""

    KIND: ClassVar[int] = 10
    CHANNEL: ClassVar[keys.Channel | None] = keys.Channel.EVENT

    kind: Literal["isolate", "resize", "local_fault", "refused", "rejoined", "cut_off",
                  "ambiguous", "unconfirmed", "excluded", "cut", "healed"]
    subject: int
    t: float
    members: tuple[int, ...] = ()
    cause: str = ""

    def _check(self, lim: Limits) -> None:
        _check_robot(self.sender, "sender", lim)
        _check_robot(self.subject, "subject", lim)
        _check_stamp(self.t)
        if self.members:
            _check_ids(self.members, "members", lim)


class Report(Message):
    """Robot ``sender``'s account of a finished run (for the launcher's summary):
    ``isolations`` as [robot, t] pairs, ``resizes`` as [removed, t] pairs, its final
    ``members``, its phi_hat at every step (steps, n) and its tick lateness (s) p50/p99/max."""

    KIND: ClassVar[int] = 11
    CHANNEL: ClassVar[keys.Channel | None] = keys.Channel.REPORT

    steps: int = Field(ge=0, lt=_U63)
    members: tuple[int, ...]
    isolations: tuple[tuple[int, float], ...] = ()
    resizes: tuple[tuple[int, float], ...] = ()
    #: One per isolation: why (residual, agreement, silence, liveliness).
    causes: tuple[str, ...] = ()
    #: The brain's notes as (kind, t, robots).
    notes: tuple[tuple[str, float, tuple[int, ...]], ...] = ()
    #: The robot's neighbours at the end (healing adds some).
    neighbours: tuple[int, ...] = ()
    phi_hat: Array
    lateness: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rejected: dict[str, int] = {}
    links: dict[str, int] = {}  # "j>i.<counter>": this robot's incoming links

    def _check(self, lim: Limits) -> None:
        _check_robot(self.sender, "sender", lim)
        _check_ids(self.members, "members", lim)
        _check_finite(self.phi_hat, "phi_hat")


class PlantReport(Message):
    """The plant's record of a finished run: true states ``x`` (steps + 1, N n) and
    applied faults ``phi`` (steps, N n), rows flattened robot by robot."""

    KIND: ClassVar[int] = 12
    CHANNEL: ClassVar[keys.Channel | None] = keys.Channel.PLANT_REPORT

    sender: int = 0
    ids: tuple[int, ...]
    x: Array
    phi: Array

    def _check(self, lim: Limits) -> None:
        _check_ids(self.ids, "ids", lim)
        _check_finite(self.x, "x")
        _check_finite(self.phi, "phi")


class ProcCommand(Message):
    """CLI -> one process, or every process of a team through a wildcard query
    (``fdir status|down --connect``): ``info`` asks what it runs, ``stop`` asks it to stop
    (it answers first, then stops). Robot -> its teammates: ``readmit`` asks them to take
    robot ``robot`` back as a member from simulated time ``t`` (it was excluded for a
    communication fault and the rejoin rule is ``"rejoin"``)."""

    KIND: ClassVar[int] = 20
    CHANNEL: ClassVar[keys.Channel | None] = keys.Channel.PROC

    sender: int = 0
    action: Literal["info", "stop", "readmit"]
    robot: int = Field(0, ge=0, le=MAX_ROBOT_ID)
    t: float = 0.0

    def _check(self, lim: Limits) -> None:
        if self.action == "readmit":  # sent on proc keys, like every query there: sender 0
            _check_robot(self.robot, "robot", lim)
            _check_stamp(self.t)


class ProcInfo(Message):
    """A process's answer to a ProcCommand: who it is (``role``, ``robot``: 0 for the plant;
    ``sender`` is the robot id, 0 for the plant), where it runs (``host``, ``pid``), what it
    runs (the team's ids, ``dim``, ``dt``, ``mode``, ``speed``, ``status_hz``), now: its
    simulated time ``t``, its ``members`` and whom it ``isolated`` (robots), its link emulation settings as
    NetworkConfig JSON (robots), whether it is ``stopping``, and its ``rejoin`` rule; robots:
    why it isolated each of ``isolated`` (``causes``, same order) and which robots it has
    agreed to take back (``readmitting``). ``epoch``: the wall time its team started (0: not
    started), and ``position``: where it believes it is (robots; empty before its first
    measurement), which a process new to a running team (a restarted plant) starts from."""

    KIND: ClassVar[int] = 21
    CHANNEL: ClassVar[keys.Channel | None] = keys.Channel.PROC

    role: Literal["plant", "robot"]
    robot: int = Field(ge=0, le=MAX_ROBOT_ID)
    pid: int = Field(ge=0, lt=_U63)
    host: str = Field("", max_length=255)
    mode: str = Field("", max_length=32)
    speed: float = 1.0
    robots: tuple[int, ...]
    dim: int = Field(ge=1, le=64)
    dt: float = Field(gt=0)
    status_hz: float = Field(gt=0)
    t: float = 0.0
    members: tuple[int, ...] = ()
    isolated: tuple[int, ...] = ()
    network: str = Field("", max_length=65536)
    stopping: bool = False
    rejoin: str = Field("refuse", max_length=32)
    causes: tuple[str, ...] = ()
    readmitting: tuple[int, ...] = ()
    epoch: float = 0.0
    position: tuple[float, ...] = ()

    def _check(self, lim: Limits) -> None:
        if not math.isfinite(self.epoch) or not all(map(math.isfinite, self.position)):
            raise WireError("not_finite", "epoch or position is not finite")
        if self.position and len(self.position) != (lim.dim or self.dim):
            raise WireError("size_mismatch", f"position has {len(self.position)} values, "
                            f"the state dimension is {lim.dim or self.dim}")
        if self.causes and len(self.causes) != len(self.isolated):
            raise WireError("bad_field", f"{len(self.causes)} causes for "
                            f"{len(self.isolated)} isolated robots")
        if any(len(c) > 32 for c in self.causes):
            raise WireError("bad_field", "a cause longer than 32 characters")
        if self.readmitting:
            _check_ids(self.readmitting, "readmitting", lim)
        if self.robot != self.sender:
            raise WireError("sender_mismatch", f"sender {self.sender} != robot {self.robot}")
        if (self.role == "plant") != (self.robot == 0):
            raise WireError("bad_field", f"role {self.role!r} with robot {self.robot}")
        _check_ids(self.robots, "robots", lim)
        if self.members:
            _check_ids(self.members, "members", lim)
        if self.isolated:
            _check_ids(self.isolated, "isolated", lim)
        for name in ("speed", "dt", "status_hz", "t"):
            if not math.isfinite(getattr(self, name)):
                raise WireError("not_finite", f"{name} is not finite")


KINDS: dict[int, type[Message]] = {
    cls.KIND: cls
    for cls in (
        YHat, Measurement, Input, Truth, FaultCommand, FaultAck, NetCommand, Status,
        Control, Event, Report, PlantReport, Measurements, ProcCommand, ProcInfo,
    )
}
_FIELDS: dict[type[Message], tuple[str, ...]] = {
    cls: tuple(n for n in cls.model_fields if n not in ("version", "sender", "seq", "stamp"))
    for cls in KINDS.values()
}
_TUPLE_FIELDS = {"members", "ids", "isolated", "links", "lateness", "isolations", "resizes",
                 "robots", "heard", "causes", "neighbours", "readmitting",
                 "position", "unreachable"}
_DEEP_TUPLE_FIELDS = {"verdicts", "notes"}


def _deep_tuple(v: object) -> object:
    return tuple(_deep_tuple(x) for x in v) if type(v) is list else v


def _is_array(field: Any) -> bool:
    return any(isinstance(m, PlainValidator) and m.func is _to_array for m in field.metadata)


# Per kind, the fields declared as Array (read from the models, so a new one cannot be missed).
_ARRAYS: dict[type[Message], frozenset[str]] = {
    cls: frozenset(n for n, f in cls.model_fields.items() if _is_array(f))
    for cls in KINDS.values()
}


# ---- encoding ----------------------------------------------------------------------------

_packb = msgpack.Packer(use_bin_type=True, autoreset=True).pack  # packs tuples as arrays


def _plan(cls: type[Message]) -> tuple[Callable[[dict[str, Any]], tuple[Any, ...]],
                                          tuple[int, ...]]:
    names = ("version", "sender", "seq", "stamp", *_FIELDS[cls])
    arrays = tuple(5 + i for i, n in enumerate(_FIELDS[cls]) if n in _ARRAYS[cls])
    get = operator.itemgetter(*names)
    return get, arrays


# Per kind: the header and fields in wire order from the instance dict, and where arrays sit.
_PLANS = {cls: _plan(cls) for cls in KINDS.values()}


def encode(msg: Message) -> bytes:
    """The bytes of ``msg`` (one schema-driven encoder for every kind)."""
    get, arrays = _PLANS[type(msg)]
    out: list[Any] = list(get(msg.__dict__))
    out.insert(1, msg.KIND)
    for i in arrays:
        a = out[i]
        out[i] = [list(a.shape), a.tobytes() if _LITTLE else a.astype("<f8").tobytes()]
    try:
        return _packb(out)
    except (TypeError, ValueError, OverflowError) as exc:
        raise WireError("bad_field", f"{type(msg).__name__} cannot be packed: {exc}") from None


encode_generic = encode
"""The same encoder (there is one; the name stays for callers of the two-encoder days)."""


# ---- decoding ----------------------------------------------------------------------------


def _unpack(payload: bytes) -> object:
    try:
        return msgpack.unpackb(payload, raw=False, use_list=True, strict_map_key=True)
    except msgpack.ExtraData:
        raise WireError("trailing_data", f"{len(payload)} bytes hold more than one object")\
            from None
    except (msgpack.FormatError, msgpack.StackError) as exc:
        raise WireError("not_msgpack", str(exc) or type(exc).__name__) from None
    except ValueError as exc:
        text = str(exc)
        if "exceeds max" in text or "incomplete" in text:
            raise WireError("truncated", f"{len(payload)} bytes: {text}") from None
        raise WireError("not_msgpack", text) from None
    except Exception as exc:  # msgpack raises TypeError etc. on odd input
        raise WireError("not_msgpack", f"{type(exc).__name__}: {exc}") from None


_unpack_from = struct.unpack_from


def _array(v: object, name: str) -> FloatArray:
    """``[shape, bytes]`` -> a read-only view of the payload (no copy), finite."""
    if type(v) is not list or len(v) != 2:
        raise WireError("bad_field", f"{name}: expected [shape, bytes]")
    shape, data = v
    if type(shape) is not list or not 1 <= len(shape) <= 2 or type(data) is not bytes:
        raise WireError("bad_field", f"{name}: expected [shape, bytes]")
    count = 1
    for d in shape:
        if type(d) is not int or not 0 <= d <= _MAX_DIM:
            raise WireError("bad_field", f"{name}: shape {shape!r}")
        count *= d
    if count * 8 != len(data):
        raise WireError("size_mismatch", f"{name}: shape {shape} needs {count * 8} bytes, "
                        f"got {len(data)}")
    a = np.frombuffer(data, dtype="<f8")
    if count <= _SMALL:
        if not all(map(math.isfinite, _unpack_from(f"<{count}d", data))):
            raise WireError("not_finite", f"{name} holds NaN or inf")
    else:
        _check_finite(a, name)
    return a.reshape(shape) if len(shape) == 2 else a


_new = object.__new__
# BaseModel's slots, set through their descriptors: what object.__setattr__ would find by a
# lookup along the model's MRO per call. A robot builds five messages a tick, each time
# with caches gone cold after its sleep (about 12 us each there, bench/bench_floor.py).
_SLOTS = BaseModel.__dict__
_set_dict = _SLOTS["__dict__"].__set__
_set_fields_set = _SLOTS["__pydantic_fields_set__"].__set__
_set_extra = _SLOTS["__pydantic_extra__"].__set__
_set_private = _SLOTS["__pydantic_private__"].__set__
# A float array of the wire in one call (a read-only view of the payload, as
# np.frombuffer(...).reshape(...) gives, at about a third of its cold cost).
_ndarray = np.ndarray
_F8 = np.dtype("<f8")


def _build(cls: type[Message], fields: dict[str, Any]) -> Message:
    # The fields were checked by the same functions the validators call: skip pydantic.
    m = _new(cls)
    _set_dict(m, fields)
    _set_fields_set(m, set(fields))
    _set_extra(m, None)
    _set_private(m, None)
    return m


def trusted_yhat(sender: int, seq: int, stamp: float, step: int, members: tuple[int, ...],
                 y_hat: FloatArray,
                 verdicts: tuple[tuple[int, tuple[int, ...], tuple[int, ...]], ...] = (),
                 heard: tuple[float, ...] = (), links: tuple[int, ...] = ()) -> YHat:
    """A YHat from values this process made itself (no validation: the in-process runner's
    hot path; anything that crosses a process boundary is validated by :func:`decode`)."""
    m = _build(YHat, {"version": WIRE_VERSION, "sender": sender, "seq": seq, "stamp": stamp,
                      "step": step, "members": members, "y_hat": y_hat, "verdicts": verdicts,
                      "heard": heard, "links": links})
    assert isinstance(m, YHat)
    return m


# The hot decoders: one predicate over the whole message, no call per field. A message it
# does not accept goes to pydantic, which names the reason (and which, the agreement test
# shows, never accepts what the predicate refused). The rules live in one place, the models.


def _finite(data: bytes, count: int) -> bool:
    if count <= _SMALL:
        return all(map(math.isfinite, _unpack_from(f"<{count}d", data)))
    return bool(np.isfinite(np.frombuffer(data, dtype="<f8")).all())


def _fast_header(o: list[Any], n: int) -> tuple[int, int, float, int] | None:
    """(sender, seq, stamp, step) when ``o`` has ``n`` items and these four look right."""
    if len(o) == n:
        sender, seq, stamp, step = o[2], o[3], o[4], o[5]
        if (type(sender) is int and type(seq) is int and type(step) is int
                and 0 <= seq < _U63 and 0 <= step < _U63
                and (type(stamp) is float or type(stamp) is int) and math.isfinite(stamp)):
            return sender, seq, float(stamp), step
    return None


def _fast_vector(v: object, lim: Limits) -> FloatArray | None:
    if type(v) is list and len(v) == 2:
        shape, data = v
        if type(shape) is list and len(shape) == 1 and type(data) is bytes:
            (c,) = shape
            if (type(c) is int and 1 <= c <= _MAX_DIM and (lim.dim is None or c == lim.dim)
                    and len(data) == 8 * c and _finite(data, c)):
                return _ndarray((c,), _F8, data)
    return None


def _fast_matrix(v: object, rows: int, lim: Limits) -> FloatArray | None:
    """A ``rows`` x dim matrix of finite floats as ``[[rows, dim], bytes]``, else None."""
    if type(v) is list and len(v) == 2:
        shape, data = v
        if type(shape) is list and len(shape) == 2 and type(data) is bytes:
            r, c = shape
            if (r == rows and type(c) is int and 1 <= c <= _MAX_DIM
                    and (lim.dim is None or c == lim.dim) and len(data) == 8 * r * c
                    and _finite(data, r * c)):
                return _ndarray((r, c), _F8, data)
    return None


def _increasing_ids(xs: list[Any], lim: Limits) -> bool:
    """Robot ids (ints), strictly increasing, within 1..max_robot (an empty list is)."""
    prev = 0
    for x in xs:
        if type(x) is not int or x <= prev:
            return False
        prev = x
    return prev <= lim.max_robot


def _fast_yhat(o: list[Any], lim: Limits) -> Message | None:
    head = _fast_header(o, 11) if len(o) != 8 else _fast_header(o, 8)
    if head is None:
        return None
    sender, seq, stamp, step = head
    members, y = o[6], o[7]
    verdicts, heard, links = (o[8], o[9], o[10]) if len(o) == 11 else ([], [], [])
    if type(members) is not list or not members or sender not in members:
        return None
    # The team info: verdicts sorted by robot, each with a valid (or empty) id list; one
    # finite float heartbeat per member (or none); links valid ids without the sender.
    # Anything else goes to pydantic, which names the reason.
    if (type(verdicts) is not list or type(heard) is not list
            or (heard and len(heard) != len(members)) or type(links) is not list):
        return None
    fast_verdicts: tuple[tuple[int, tuple[int, ...], tuple[int, ...]], ...] = ()
    if verdicts:
        out = []
        prev = 0
        for v in verdicts:
            if type(v) is not list or len(v) != 3:
                return None
            robot, ids, comm = v
            if (type(robot) is not int or robot <= prev or type(ids) is not list
                    or type(comm) is not list):
                return None
            prev = robot
            if not _increasing_ids(ids, lim) or not _increasing_ids(comm, lim):
                return None
            if comm and not set(comm) <= set(ids):
                return None
            out.append((robot, tuple(ids), tuple(comm)))
        if prev > lim.max_robot:
            return None
        fast_verdicts = tuple(out)
    for h in heard:
        if not (type(h) is float or type(h) is int) or not math.isfinite(h):
            return None
    if (not _increasing_ids(links, lim) or sender in links
            or not _increasing_ids(members, lim)):
        return None
    y_hat = _fast_matrix(y, len(members), lim)
    if y_hat is None:
        return None
    return _build(YHat, {"version": WIRE_VERSION, "sender": sender, "seq": seq, "stamp": stamp,
                         "step": step, "members": tuple(members), "y_hat": y_hat,
                         "verdicts": fast_verdicts, "heard": tuple(map(float, heard)),
                         "links": tuple(links)})


def _fast_measurement(o: list[Any], lim: Limits) -> Message | None:
    head = _fast_header(o, 8)
    robot = o[6] if head is not None else None
    if head is None or head[0] != 0 or type(robot) is not int or not 1 <= robot <= lim.max_robot:
        return None
    x_m = _fast_vector(o[7], lim)
    if x_m is None:
        return None
    _, seq, stamp, step = head
    return _build(Measurement, {"version": WIRE_VERSION, "sender": 0, "seq": seq,
                                "stamp": stamp, "step": step, "robot": robot, "x_m": x_m})


def _fast_measurements(o: list[Any], lim: Limits) -> Message | None:
    head = _fast_header(o, 8)
    if head is None or head[0] != 0:
        return None
    ids, x = o[6], o[7]
    if type(ids) is not list or not ids or not _increasing_ids(ids, lim):
        return None
    x_m = _fast_matrix(x, len(ids), lim)
    if x_m is None:
        return None
    _, seq, stamp, step = head
    return _build(Measurements, {"version": WIRE_VERSION, "sender": 0, "seq": seq,
                                 "stamp": stamp, "step": step, "ids": tuple(ids), "x_m": x_m})


def trusted_measurements(seq: int, stamp: float, step: int, ids: tuple[int, ...],
                         x_m: FloatArray) -> Measurements:
    """Measurements from values the plant made itself (no validation; the receivers
    validate)."""
    m = _build(Measurements, {"version": WIRE_VERSION, "sender": 0, "seq": seq, "stamp": stamp,
                              "step": step, "ids": ids, "x_m": x_m})
    assert isinstance(m, Measurements)
    return m


def trusted_input(sender: int, seq: int, stamp: float, step: int, u: FloatArray) -> Input:
    """An Input from values this robot made itself (no validation; the plant validates)."""
    m = _build(Input, {"version": WIRE_VERSION, "sender": sender, "seq": seq, "stamp": stamp,
                       "step": step, "u": u})
    assert isinstance(m, Input)
    return m


def _fast_input(o: list[Any], lim: Limits) -> Message | None:
    head = _fast_header(o, 7)
    if head is None or not 1 <= head[0] <= lim.max_robot:
        return None
    u = _fast_vector(o[6], lim)
    if u is None:
        return None
    sender, seq, stamp, step = head
    return _build(Input, {"version": WIRE_VERSION, "sender": sender, "seq": seq,
                          "stamp": stamp, "step": step, "u": u})


_FAST: dict[int, Callable[[list[Any], Limits], Message | None]] = {
    1: _fast_yhat, 2: _fast_measurement, 3: _fast_input, 13: _fast_measurements,
}


def _validation_reason(exc: ValidationError) -> WireError:
    for e in exc.errors():
        inner = (e.get("ctx") or {}).get("error")
        if isinstance(inner, WireError):
            return inner
    e = exc.errors()[0]
    where = ".".join(str(p) for p in e["loc"]) or "message"
    return WireError("bad_field", f"{where} = {e.get('input')!r}: {e['msg']}"[:300])


def decode_generic(o: list[Any], lim: Limits) -> Message:
    """The schema-driven decoder (pydantic validation) for an unpacked message array."""
    cls = KINDS[o[1]]
    names = _FIELDS[cls]
    if cls is YHat and len(o) == 8:
        o = [*o, [], [], []]  # a YHat without team info (verdicts, heartbeats, links)
    elif cls is Status and len(o) == 4 + len(names):
        o = [*o, []]  # a Status from before it named the unreachable members
    if len(o) != 5 + len(names):
        raise WireError("bad_field", f"{cls.__name__} has {5 + len(names)} items, got {len(o)}")
    data: dict[str, Any] = {"version": o[0], "sender": o[2], "seq": o[3],
                            "stamp": _check_stamp(o[4])}
    arrays = _ARRAYS[cls]
    for name, v in zip(names, o[5:], strict=True):
        if name in arrays:
            v = _array(v, name)
        elif name in _DEEP_TUPLE_FIELDS:
            v = _deep_tuple(v)
        elif name in _TUPLE_FIELDS and type(v) is list:
            v = tuple(tuple(x) if type(x) is list else x for x in v)
        data[name] = v
    try:
        return cls.model_validate(data, strict=True, context={"limits": lim})
    except ValidationError as exc:
        raise _validation_reason(exc) from None
    except (TypeError, ValueError) as exc:  # a validator tripping over an odd value
        raise WireError("bad_field", f"{cls.__name__}: {exc}"[:300]) from None


def decode(payload: bytes | bytearray | memoryview, key: str | None = None,
           limits: Limits | None = None) -> Message:
    """Validate and decode one message; raises :class:`WireError` and nothing else.

    With ``key`` the message must be of the kind that key carries and its sender must match
    the id in the key (``robot/<id>/...``: sender ``id``, or sender 0 and ``robot == id`` for
    measurements; plant and net keys: sender 0).
    """
    lim = limits or _NO_LIMITS
    if type(payload) is not bytes:
        payload = bytes(payload)
    o = _unpack(payload)
    if type(o) is not list or len(o) < 5:
        raise WireError("not_message", f"expected a message array, got {type(o).__name__}")
    if o[0] != WIRE_VERSION or type(o[0]) is not int:
        raise WireError("bad_version", f"version = {o[0]!r}, expected {WIRE_VERSION}")
    kind = o[1]
    if type(kind) is not int or kind not in KINDS:
        raise WireError("unknown_kind", f"kind = {kind!r}")
    fast = _FAST.get(kind)
    msg = fast(o, lim) if fast is not None else None
    if msg is None:
        msg = decode_generic(o, lim)
    if key is not None:
        check_key(msg, key)
    return msg


def check_key(msg: Message, key: str) -> None:
    """Raise WireError unless ``msg`` may arrive on ``key`` (see :func:`decode`)."""
    info = keys.parse(key)
    if info is None or info.channel is None:
        raise WireError("kind_mismatch", f"key {key!r} carries no messages")
    if info.channel is not msg.CHANNEL:
        raise WireError("kind_mismatch", f"{type(msg).__name__} on {key!r}")
    if info.robot is None:
        if msg.sender != 0:
            raise WireError("sender_mismatch", f"sender {msg.sender} on {key!r}: expected 0")
    elif isinstance(msg, Measurement):
        if msg.robot != info.robot:
            raise WireError("sender_mismatch", f"measurement for robot {msg.robot} on {key!r}")
    elif msg.sender != info.robot:
        raise WireError("sender_mismatch", f"sender {msg.sender} on {key!r}")


# ---- the receiving end ---------------------------------------------------------------------


class RejectCounter:
    """Counts dropped payloads per reason; logs the first of each reason only, so a flood
    of garbage cannot flood the log. Thread-safe (zenoh calls back on its own threads)."""

    def __init__(self, name: str = "", logger: logging.Logger | None = None) -> None:
        self._name = name
        self._log = logger or _log
        self._counts: dict[str, int] = {}
        self._lock = threading.Lock()

    def reject(self, exc: WireError, key: str | None) -> None:
        with self._lock:
            n = self._counts.get(exc.reason, 0) + 1
            self._counts[exc.reason] = n
        if n == 1:
            self._log.warning("%sdropped a message on %s: %s (further %r drops are counted, "
                              "not logged)", f"{self._name}: " if self._name else "", key, exc,
                              exc.reason)

    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def decode(self, payload: bytes | bytearray | memoryview, key: str | None,
               limits: Limits | None) -> Message | None:
        """:func:`decode`, or None (counted and maybe logged) for a bad payload."""
        try:
            return decode(payload, key, limits)
        except WireError as exc:
            self.reject(exc, key)
            return None
