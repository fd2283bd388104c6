"""The other kinds: the plant's truth and reports, commands, a robot's status, events and
report, the launcher's control, and the per-process queries.

None is sent on a robot's every tick (status 5 a second, truth 10, the rest a few a run), so
each is decoded by the schema: the unpacked
array's items become the model's fields (arrays from their wire form, lists as tuples) and
pydantic validates them, strictly, then runs the kind's ``_check``
(:func:`fdir.netem.wire.codec.schema_decoder`).
"""

from __future__ import annotations

import math
from typing import ClassVar, Literal

from fdir.netem import keys
from fdir.netem.config import parse_net_spec, parse_selector
from fdir.netem.errors import WireError
from fdir.netem.links import LinkSettings
from fdir.netem.wire.base import (
    MAX_ROBOT_ID,
    U63,
    Array,
    Limits,
    Message,
    check_finite,
    check_ids,
    check_robot,
    check_rows,
    check_stamp,
    check_vector,
)
from pydantic import Field


class Truth(Message):
    """The plant's true state and faults, for recording and display only. ``heading``: each
    robot's heading (rad) when the body has one (a unicycle), else empty."""

    KIND: ClassVar[int] = 4
    CHANNEL: ClassVar[keys.Channel | None] = keys.Channel.TRUTH
    #: ``heading`` came with the unicycle (issue 20): a Truth without it reads as ().
    APPENDED: ClassVar[tuple[tuple[str, ...], ...]] = (("heading",),)

    sender: int = 0
    step: int = Field(ge=0, lt=U63)
    ids: tuple[int, ...]
    x: Array
    phi: Array
    heading: tuple[float, ...] = ()

    def _check(self, lim: Limits) -> None:
        if self.sender != 0:
            raise WireError("sender_mismatch", f"sender = {self.sender}: truth comes from 0")
        check_ids(self.ids, "ids", lim)
        check_rows(self.x, "x", len(self.ids), lim)
        check_rows(self.phi, "phi", len(self.ids), lim)
        if self.phi.shape != self.x.shape:
            raise WireError("size_mismatch", f"phi.shape {self.phi.shape} != x.shape "
                            f"{self.x.shape}")
        if self.heading and len(self.heading) != len(self.ids):
            raise WireError("size_mismatch", f"{len(self.heading)} headings for "
                            f"{len(self.ids)} robots")
        if not all(map(math.isfinite, self.heading)):
            raise WireError("not_finite", "heading holds NaN or inf")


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
    fault: dict[str, Plain] = Field(default_factory=dict)

    def _check(self, lim: Limits) -> None:
        check_robot(self.robot, "robot", lim)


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
    changes: dict[str, Scalar] = Field(default_factory=dict)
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

    step: int = Field(ge=0, lt=U63)
    robot: int
    members: tuple[int, ...]
    isolated: tuple[int, ...] = ()
    ratio: Array
    counters: dict[str, Scalar] = Field(default_factory=dict)
    isolations: tuple[tuple[int, float], ...] = ()
    resizes: tuple[tuple[int, float], ...] = ()
    #: Members the robot cannot reach: in another component of its graph (a cut).
    unreachable: tuple[int, ...] = ()
    #: A Status from before it named the unreachable members still decodes.
    APPENDED: ClassVar[tuple[tuple[str, ...], ...]] = (("unreachable",),)

    def _check(self, lim: Limits) -> None:
        check_robot(self.robot, "robot", lim)
        if self.unreachable:
            check_ids(self.unreachable, "unreachable", lim)
        for k, _t in (*self.isolations, *self.resizes):
            check_robot(k, "isolations/resizes robot", lim)
        if self.sender != self.robot:
            raise WireError("sender_mismatch", f"sender {self.sender} != robot {self.robot}")
        check_ids(self.members, "members", lim)
        if self.isolated:
            check_ids(self.isolated, "isolated", lim)
        check_vector(self.ratio, "ratio", lim, size=len(self.members))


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
        check_robot(self.sender, "sender", lim)
        check_robot(self.subject, "subject", lim)
        check_stamp(self.t)
        if self.members:
            check_ids(self.members, "members", lim)


class Report(Message):
    """Robot ``sender``'s account of a finished run (for the launcher's summary):
    ``isolations`` as [robot, t] pairs, ``resizes`` as [removed, t] pairs, its final
    ``members``, its phi_hat at every step (steps, n) and its tick lateness (s) p50/p99/max."""

    KIND: ClassVar[int] = 11
    CHANNEL: ClassVar[keys.Channel | None] = keys.Channel.REPORT

    steps: int = Field(ge=0, lt=U63)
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
    rejected: dict[str, int] = Field(default_factory=dict)
    #: This robot's incoming links' counters, as "j>i.<counter>".
    links: dict[str, int] = Field(default_factory=dict)

    def _check(self, lim: Limits) -> None:
        check_robot(self.sender, "sender", lim)
        check_ids(self.members, "members", lim)
        check_finite(self.phi_hat, "phi_hat")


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
        check_ids(self.ids, "ids", lim)
        check_finite(self.x, "x")
        check_finite(self.phi, "phi")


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
            check_robot(self.robot, "robot", lim)
            check_stamp(self.t)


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
    pid: int = Field(ge=0, lt=U63)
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
            check_ids(self.readmitting, "readmitting", lim)
        if self.robot != self.sender:
            raise WireError("sender_mismatch", f"sender {self.sender} != robot {self.robot}")
        if (self.role == "plant") != (self.robot == 0):
            raise WireError("bad_field", f"role {self.role!r} with robot {self.robot}")
        check_ids(self.robots, "robots", lim)
        if self.members:
            check_ids(self.members, "members", lim)
        if self.isolated:
            check_ids(self.isolated, "isolated", lim)
        for name in ("speed", "dt", "status_hz", "t"):
            if not math.isfinite(getattr(self, name)):
                raise WireError("not_finite", f"{name} is not finite")


#: The kinds decoded by the schema (fdir.netem.wire.codec.schema_decoder).
SCHEMA_KINDS: tuple[type[Message], ...] = (
    Truth, FaultCommand, FaultAck, NetCommand, Status, Control, Event, Report, PlantReport,
    ProcCommand, ProcInfo,
)
