"""What every message kind shares: the header, the rules' building blocks, the array form.

A kind's rules (its invariants: ids in range, sizes that agree, finite values) are written
once, in its model's ``_check`` (for the tick's kinds, a function of the values that
``_check`` calls). pydantic runs them when a message is made by keyword
(``YHat(sender=2, ...)``), and the kind's decoder when one arrives as bytes
(:mod:`fdir.netem.wire.codec`). Messages a process builds for itself on a hot path are made
by :func:`build`, which runs neither: the receiver validates what it gets.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar, Self, TypeVar

import numpy as np
import numpy.typing as npt
from fdir.netem import keys
from fdir.netem.errors import WireError
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PlainSerializer,
    PlainValidator,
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
U63 = 1 << 63
_SMALL = 64  # arrays up to this size are checked in Python: cheaper than a numpy call
MAX_DIM = 1 << 20  # bound on each array dimension on the wire


@dataclass(frozen=True, slots=True)
class Limits:
    """What the receiver knows: robot ids are 1..max_robot, state dimension ``dim``."""

    max_robot: int = MAX_ROBOT_ID
    dim: int | None = None


NO_LIMITS = Limits()


def _limits(info: ValidationInfo) -> Limits:
    ctx = info.context
    if isinstance(ctx, Mapping):
        lim = ctx.get("limits")
        if isinstance(lim, Limits):
            return lim
    return NO_LIMITS


# ---- the rules' building blocks -----------------------------------------------------------


def check_robot(v: object, name: str, lim: Limits) -> int:
    if type(v) is not int:
        raise WireError("bad_field", f"{name} = {v!r}: expected an int robot id")
    if not 1 <= v <= lim.max_robot:
        raise WireError("id_out_of_range", f"{name} = {v}: robot ids are 1..{lim.max_robot}")
    return v


def check_stamp(v: object, name: str = "stamp") -> float:
    if type(v) is not float and type(v) is not int:
        raise WireError("bad_field", f"{name} = {v!r}: expected a float")
    if not math.isfinite(v):
        raise WireError("not_finite", f"{name} = {v!r}")
    return float(v)


def check_ids(v: object, name: str, lim: Limits) -> tuple[int, ...]:
    """Robot ids: ints, >= 1, strictly increasing, at most ``lim.max_robot``; not empty."""
    if (type(v) is not tuple and type(v) is not list) or not v:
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


def check_finite(a: FloatArray, name: str) -> None:
    # (a.sum() would be cheaper than either, but overflows to inf on large finite values.)
    small = a.size <= _SMALL
    if not (all(map(math.isfinite, a.ravel().tolist())) if small else np.isfinite(a).all()):
        raise WireError("not_finite", f"{name} holds NaN or inf")


def check_rows(a: FloatArray, name: str, rows: int, lim: Limits) -> None:
    shape, dim = a.shape, lim.dim
    if len(shape) != 2 or shape[0] != rows:
        raise WireError("size_mismatch", f"{name}.shape = {shape}: expected ({rows}, n)")
    if dim is not None and shape[1] != dim:
        raise WireError("size_mismatch", f"{name}.shape = {shape}: state dimension is {dim}")
    if shape[1] < 1:
        raise WireError("size_mismatch", f"{name}.shape = {shape}: empty blocks")


def check_vector(a: FloatArray, name: str, lim: Limits, size: int | None = None) -> None:
    shape = a.shape
    want = size if size is not None else lim.dim
    if len(shape) != 1 or (want is not None and shape[0] != want) or shape[0] < 1:
        raise WireError("size_mismatch", f"{name}.shape = {shape}: expected ({want or 'n'},)")


# ---- arrays -------------------------------------------------------------------------------


def _to_array(v: object) -> FloatArray:
    """A message's array made by keyword: a read-only float64 copy, finite."""
    try:
        a = np.array(v, dtype=np.float64)  # copies, so the message owns its data
    except (TypeError, ValueError) as exc:
        raise WireError("bad_field", f"not a float array: {exc}") from None
    check_finite(a, "array")
    a.flags.writeable = False
    return a


def _array_list(a: FloatArray) -> list[Any]:
    return a.tolist()  # type: ignore[no-any-return]


Array = Annotated[
    FloatArray,
    PlainValidator(_to_array),
    PlainSerializer(_array_list, when_used="json"),
]


def _repeat(word: bytes, n: int) -> int:
    return int.from_bytes(word * n, "little")


# Up to _SMALL values, finiteness on the payload's bits, without a float object per value: a
# float64 is NaN or inf when its 11 exponent bits are all set. Keep those bits of every value
# (_EXP) and add one at the lowest of them (_ONE): only an exponent that was all ones carries
# into the sign bit's place (_SIGN), which the mask had cleared, so no carry crosses into the
# next value. tests/test_netem_wire.py checks it against math.isfinite.
_EXP = tuple(_repeat(b"\0\0\0\0\0\0\xf0\x7f", n) for n in range(_SMALL + 1))
_ONE = tuple(_repeat(b"\0\0\0\0\0\0\x10\0", n) for n in range(_SMALL + 1))
_SIGN = tuple(_repeat(b"\0\0\0\0\0\0\0\x80", n) for n in range(_SMALL + 1))
_from_bytes = int.from_bytes
# A float array of the wire in one call (a read-only view of the payload, as
# np.frombuffer(...).reshape(...) gives, at about a third of its cold cost).
_ndarray = np.ndarray
_F8 = np.dtype("<f8")


def wire_array(v: object, name: str) -> FloatArray:
    """An array as it travels, ``[shape, bytes]`` (one or two dimensions, raw little-endian
    float64, C order) -> a read-only view of the payload (no copy), finite. Its shape
    against the message's other fields is the kind's rule."""
    if type(v) is not list or len(v) != 2:
        raise WireError("bad_field", f"{name}: expected [shape, bytes]")
    shape, data = v
    if type(shape) is not list or type(data) is not bytes:
        raise WireError("bad_field", f"{name}: expected [shape, bytes]")
    if len(shape) == 2:
        r, c = shape
        ok = type(r) is int and type(c) is int and 0 <= r <= MAX_DIM and 0 <= c <= MAX_DIM
        count = r * c if ok else -1
    elif len(shape) == 1:
        (c,) = shape
        count = c if type(c) is int and 0 <= c <= MAX_DIM else -1
    else:
        count = -1
    if count < 0:
        raise WireError("bad_field", f"{name}: shape {shape!r}: one or two sizes, each an int "
                        f"in 0..{MAX_DIM}")
    if count * 8 != len(data):
        raise WireError("size_mismatch", f"{name}: shape {shape} needs {count * 8} bytes, "
                        f"got {len(data)}")
    a: FloatArray = _ndarray(shape, _F8, data)
    if count <= _SMALL:
        bad = ((_from_bytes(data, "little") & _EXP[count]) + _ONE[count]) & _SIGN[count]
    else:
        bad = not np.isfinite(a).all()
    if bad:
        raise WireError("not_finite", f"{name} holds NaN or inf")
    return a


# ---- the header ---------------------------------------------------------------------------


class Message(BaseModel):
    """Header common to every message. Models are frozen; arrays are read-only."""

    model_config = ConfigDict(frozen=True, extra="forbid", arbitrary_types_allowed=True)

    KIND: ClassVar[int] = 0
    CHANNEL: ClassVar[keys.Channel | None] = None
    #: Groups of fields appended to the kind since its first form, oldest first, each field
    #: with an empty default: a receiver reads a message that ends before a group as one
    #: with that group and the later ones empty (docs/wire.md, "Versions").
    APPENDED: ClassVar[tuple[tuple[str, ...], ...]] = ()

    version: int = WIRE_VERSION
    sender: int = Field(ge=0, le=MAX_ROBOT_ID)
    seq: int = Field(0, ge=0, lt=U63)
    stamp: float = 0.0

    @model_validator(mode="after")
    def _check_header(self, info: ValidationInfo) -> Self:
        if self.version != WIRE_VERSION:
            raise WireError("bad_version", f"version = {self.version!r}, expected {WIRE_VERSION}")
        check_stamp(self.stamp)
        self._check(_limits(info))
        return self

    def _check(self, lim: Limits) -> None:
        """The kind's rules, on its fields' values; raise WireError."""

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


def header(o: list[Any]) -> tuple[int, int, float, int]:
    """``(sender, seq, stamp, step)`` of a tick kind's array (each has a ``step`` first), with
    the types and bounds the schema gives them (the sender's bounds are its kind's: see
    :func:`robot_sender`); raises WireError."""
    sender, seq, stamp, step = o[2], o[3], o[4], o[5]
    if type(stamp) is not float:
        stamp = check_stamp(stamp)
    elif stamp - stamp != 0.0:  # NaN or inf
        raise WireError("not_finite", f"stamp = {stamp!r}")
    if (type(sender) is not int or type(seq) is not int or type(step) is not int
            or not 0 <= seq < U63 or not 0 <= step < U63):
        raise WireError("bad_field", f"sender, seq, step = {sender!r}, {seq!r}, {step!r}: "
                        "expected ints, 0 <= seq, step < 2**63")
    return sender, seq, stamp, step


def robot_sender(sender: int) -> None:
    """The header's bounds on a sender (``Message.sender``), for the kinds that keep them
    (those that come from the plant only ask for 0, and call any other a sender_mismatch)."""
    if not 0 <= sender <= MAX_ROBOT_ID:
        raise WireError("bad_field", f"sender = {sender}: expected 0..{MAX_ROBOT_ID}")


# ---- building without validation ----------------------------------------------------------

_new = object.__new__
# BaseModel's slots, set through their descriptors: what object.__setattr__ would find by a
# lookup along the model's MRO per call. A robot builds five messages a tick, each time
# with caches gone cold after its sleep (about 12 us each there, bench/bench_floor.py).
_SLOTS = BaseModel.__dict__
_set_dict = _SLOTS["__dict__"].__set__
_set_fields_set = _SLOTS["__pydantic_fields_set__"].__set__
_set_extra = _SLOTS["__pydantic_extra__"].__set__
_set_private = _SLOTS["__pydantic_private__"].__set__


M = TypeVar("M", bound=Message)


def build(cls: type[M], fields: dict[str, Any]) -> M:
    """A ``cls`` of ``fields`` (every field, header included), without validation: for
    values this process made itself, and for decoders once they have checked them."""
    m = _new(cls)
    _set_dict(m, fields)
    _set_fields_set(m, set(fields))
    _set_extra(m, None)
    _set_private(m, None)
    return m
