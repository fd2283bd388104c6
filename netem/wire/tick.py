"""The kinds of a robot's tick: several per robot and step, so each has a decoder of its own.

YHat (robot -> neighbours), Measurement and Measurements (plant -> robots) and Input (robot
-> plant). A kind's rules are one function of its values (``yhat_rules``, ...), which its
model's ``_check`` calls when a message is made by keyword. Its decoder turns the unpacked
array into those values (checking the items' types and the array form on the way), calls
the same function, and builds the message without pydantic. tests/test_netem_wire.py proves
that each decoder accepts exactly what the schema accepts, with the same messages. The
``trusted_*`` functions build a message from values a process made itself, with no check at
all: the receiver decodes and validates it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, ClassVar

from fdir.netem import keys
from fdir.netem.errors import WireError
from fdir.netem.wire.base import (
    MAX_ROBOT_ID,
    U63,
    WIRE_VERSION,
    Array,
    FloatArray,
    Limits,
    Message,
    build,
    check_ids,
    check_robot,
    check_rows,
    check_vector,
    header,
    robot_sender,
    wire_array,
)
from pydantic import Field

Verdicts = tuple[tuple[int, tuple[int, ...], tuple[int, ...]], ...]
_isfinite = math.isfinite


# ---- the kinds' rules, on their values (``_check`` and the decoders call them) -------------


def yhat_rules(sender: int, members: tuple[int, ...], y_hat: FloatArray, verdicts: Verdicts,
               heard: tuple[float, ...], links: tuple[int, ...], lim: Limits) -> None:
    if type(sender) is not int or not 1 <= sender <= lim.max_robot:
        check_robot(sender, "sender", lim)  # (raises, and says why)
    check_ids(members, "members", lim)
    if sender not in members:
        raise WireError("sender_mismatch", f"sender {sender} is not in members "
                        f"{list(members)}")
    check_rows(y_hat, "y_hat", len(members), lim)
    if verdicts:
        _verdicts_rules(verdicts, lim)
    if heard:
        if len(heard) != len(members):
            raise WireError("size_mismatch", f"heard has {len(heard)} entries for "
                            f"{len(members)} members")
        if not all(map(_isfinite, heard)):
            raise WireError("not_finite", "heard holds NaN or inf")
    if links:
        check_ids(links, "links", lim)
        if sender in links:
            raise WireError("bad_field", f"links {list(links)} name the sender")


def _verdicts_rules(verdicts: Verdicts, lim: Limits) -> None:
    prev, top = 0, lim.max_robot
    for robot, ids, comm in verdicts:
        if type(robot) is not int or not 1 <= robot <= top:
            check_robot(robot, "verdicts robot", lim)  # (says which is wrong)
        if robot <= prev:
            raise WireError("bad_field", f"verdicts: robots not sorted at {robot}")
        prev = robot
        if ids:
            check_ids(ids, "verdicts ids", lim)
        if comm:
            check_ids(comm, "verdicts comm ids", lim)
            if not set(comm) <= set(ids):
                raise WireError("bad_field", f"verdicts: comm ids {list(comm)} about "
                                f"robot {robot} are not among {list(ids)}")


def _from_plant(sender: int) -> None:
    if sender != 0:
        raise WireError("sender_mismatch", f"sender = {sender}: measurements come from 0")


def measurement_rules(sender: int, robot: int, x_m: FloatArray, lim: Limits) -> None:
    if sender:
        _from_plant(sender)
    check_robot(robot, "robot", lim)
    check_vector(x_m, "x_m", lim)


def measurements_rules(sender: int, ids: tuple[int, ...], x_m: FloatArray, lim: Limits
                       ) -> None:
    if sender:
        _from_plant(sender)
    check_ids(ids, "ids", lim)
    check_rows(x_m, "x_m", len(ids), lim)


def input_rules(sender: int, u: FloatArray, lim: Limits) -> None:
    check_robot(sender, "sender", lim)
    check_vector(u, "u", lim)


# ---- the models -----------------------------------------------------------------------------


class YHat(Message):
    """Robot ``sender``'s estimate ^i y_hat of the team, eq. (6): one block per member id."""

    KIND: ClassVar[int] = 1
    CHANNEL: ClassVar[keys.Channel | None] = keys.Channel.YHAT
    APPENDED: ClassVar[tuple[tuple[str, ...], ...]] = (("verdicts", "heard", "links"),)

    step: int = Field(ge=0, lt=U63)
    members: tuple[int, ...]
    y_hat: Array
    #: (l, ids known to have isolated l, those of them that did for a communication
    #: fault), sorted by l (fdir.agents.brain: agreement, and the rejoin rule's cause).
    verdicts: Verdicts = ()
    #: Per member (same order), the newest time the sender has heard of it (silence).
    heard: tuple[float, ...] = ()
    #: The sender's neighbours (healing).
    links: tuple[int, ...] = ()

    def _check(self, lim: Limits) -> None:
        yhat_rules(self.sender, self.members, self.y_hat, self.verdicts, self.heard,
                   self.links, lim)


class Measurement(Message):
    """x_{i,m} = x_i + eta_i, eq. (3), from the plant (sender 0) to robot ``robot``."""

    KIND: ClassVar[int] = 2
    CHANNEL: ClassVar[keys.Channel | None] = keys.Channel.MEAS

    sender: int = 0
    step: int = Field(ge=0, lt=U63)
    robot: int
    x_m: Array

    def _check(self, lim: Limits) -> None:
        measurement_rules(self.sender, self.robot, self.x_m, lim)


class Measurements(Message):
    """Every robot's x_{i,m} = x_i + eta_i, eq. (3), of one step in one message from the
    plant (sender 0): row p of ``x_m`` is robot ``ids[p]``'s. One put a step instead of N
    (each robot reads its own row)."""

    KIND: ClassVar[int] = 13
    CHANNEL: ClassVar[keys.Channel | None] = keys.Channel.MEAS_ALL

    sender: int = 0
    step: int = Field(ge=0, lt=U63)
    ids: tuple[int, ...]
    x_m: Array

    def _check(self, lim: Limits) -> None:
        measurements_rules(self.sender, self.ids, self.x_m, lim)


class Input(Message):
    """u_i, eq. (14)/(15), from robot ``sender`` to the plant."""

    KIND: ClassVar[int] = 3
    CHANNEL: ClassVar[keys.Channel | None] = keys.Channel.INPUT

    step: int = Field(ge=0, lt=U63)
    u: Array

    def _check(self, lim: Limits) -> None:
        input_rules(self.sender, self.u, lim)


# ---- decoders: the unpacked array -> a validated message -----------------------------------


def _verdicts(v: object) -> Verdicts:
    if type(v) is not list:
        raise WireError("bad_field", f"verdicts = {v!r}: expected a list")
    out = []
    for x in v:
        if type(x) is not list or len(x) != 3 or type(x[1]) is not list or type(x[2]) is not list:
            raise WireError("bad_field", f"verdicts: {x!r} is not [robot, [ids], [comm ids]]")
        out.append((x[0], tuple(x[1]), tuple(x[2])))
    return tuple(out)


_FLOAT, _NUMBERS = frozenset((float,)), frozenset((float, int))  # (bool: neither)


def _length(o: list[Any], n: int, name: str) -> WireError:
    return WireError("bad_field", f"{name} has {n} items, got {len(o)}")


def decode_yhat(o: list[Any], lim: Limits) -> YHat:
    """A YHat: 11 items, or 8 from a sender without team info (``YHat.APPENDED``)."""
    if len(o) == 11:
        v, h, n = o[8], o[9], o[10]
        verdicts = () if type(v) is list and not v else _verdicts(v)  # (mostly empty)
        if type(h) is not list or not _FLOAT.issuperset(map(type, h)):
            if type(h) is not list or not _NUMBERS.issuperset(map(type, h)):
                raise WireError("bad_field", f"heard = {h!r}: expected a list of floats")
            h = list(map(float, h))  # ints from an encoder that writes 1.0 as 1
        if type(n) is not list:
            raise WireError("bad_field", f"links = {n!r}: expected a list of robot ids")
        heard, links = tuple(h), tuple(n)
    else:
        if len(o) != 8:
            raise _length(o, 11, "YHat (8 without team info)")
        verdicts, heard, links = (), (), ()
    sender, seq, stamp, step = header(o)
    if not 0 <= sender <= MAX_ROBOT_ID:
        robot_sender(sender)
    members = o[6]
    if type(members) is not list:
        raise WireError("bad_field", f"members = {members!r}: expected a list of robot ids")
    members, y_hat = tuple(members), wire_array(o[7], "y_hat")
    yhat_rules(sender, members, y_hat, verdicts, heard, links, lim)
    return build(YHat, {"version": WIRE_VERSION, "sender": sender, "seq": seq, "stamp": stamp,
                        "step": step, "members": members, "y_hat": y_hat, "verdicts": verdicts,
                        "heard": heard, "links": links})


def decode_measurement(o: list[Any], lim: Limits) -> Measurement:
    if len(o) != 8:
        raise _length(o, 8, "Measurement")
    sender, seq, stamp, step = header(o)
    robot, x_m = o[6], wire_array(o[7], "x_m")
    measurement_rules(sender, robot, x_m, lim)
    return build(Measurement, {"version": WIRE_VERSION, "sender": sender, "seq": seq,
                               "stamp": stamp, "step": step, "robot": robot, "x_m": x_m})


def decode_measurements(o: list[Any], lim: Limits) -> Measurements:
    if len(o) != 8:
        raise _length(o, 8, "Measurements")
    sender, seq, stamp, step = header(o)
    ids = o[6]
    if type(ids) is not list:
        raise WireError("bad_field", f"ids = {ids!r}: expected a list of robot ids")
    ids, x_m = tuple(ids), wire_array(o[7], "x_m")
    measurements_rules(sender, ids, x_m, lim)
    return build(Measurements, {"version": WIRE_VERSION, "sender": sender, "seq": seq,
                                "stamp": stamp, "step": step, "ids": ids, "x_m": x_m})


def decode_input(o: list[Any], lim: Limits) -> Input:
    if len(o) != 7:
        raise _length(o, 7, "Input")
    sender, seq, stamp, step = header(o)
    if not 0 <= sender <= MAX_ROBOT_ID:
        robot_sender(sender)
    u = wire_array(o[6], "u")
    input_rules(sender, u, lim)
    return build(Input, {"version": WIRE_VERSION, "sender": sender, "seq": seq, "stamp": stamp,
                         "step": step, "u": u})


# ---- built in process, trusted -------------------------------------------------------------


def trusted_yhat(sender: int, seq: int, stamp: float, step: int, members: tuple[int, ...],
                 y_hat: FloatArray, verdicts: Verdicts = (), heard: tuple[float, ...] = (),
                 links: tuple[int, ...] = ()) -> YHat:
    """A YHat from values this process made itself (no validation: the robot's and the
    in-process runner's hot path; the receiver decodes and validates it)."""
    return build(YHat, {"version": WIRE_VERSION, "sender": sender, "seq": seq, "stamp": stamp,
                        "step": step, "members": members, "y_hat": y_hat, "verdicts": verdicts,
                        "heard": heard, "links": links})


def trusted_measurements(seq: int, stamp: float, step: int, ids: tuple[int, ...],
                         x_m: FloatArray) -> Measurements:
    """Measurements from values the plant made itself (no validation; the robots do)."""
    return build(Measurements, {"version": WIRE_VERSION, "sender": 0, "seq": seq,
                                "stamp": stamp, "step": step, "ids": ids, "x_m": x_m})


def trusted_input(sender: int, seq: int, stamp: float, step: int, u: FloatArray) -> Input:
    """An Input from values this robot made itself (no validation; the plant validates)."""
    return build(Input, {"version": WIRE_VERSION, "sender": sender, "seq": seq, "stamp": stamp,
                         "step": step, "u": u})


#: The tick's kinds and their decoders (fdir.netem.wire.codec.DECODERS takes them as they are).
HAND_DECODERS: dict[type[Message], Callable[[list[Any], Limits], Message]] = {
    YHat: decode_yhat, Measurement: decode_measurement, Measurements: decode_measurements,
    Input: decode_input,
}
