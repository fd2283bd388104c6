"""Bytes <-> messages: one encoder for every kind, one decoder per kind, the key check, and
the receivers' reject counter.

:func:`decode` is the edge: every receiver (the zenoh transport's subscriptions, mailboxes,
queryables and replies, the memory bus in wire mode) calls it, through
:class:`RejectCounter` where a bad payload must be dropped, counted and logged rather than
raised. It raises :class:`~fdir.netem.errors.WireError` and nothing else.
"""

from __future__ import annotations

import logging
import operator
import sys
import threading
import types
import typing
from collections.abc import Callable
from typing import Any

import msgpack
from fdir.netem import keys
from fdir.netem.errors import WireError
from fdir.netem.wire.base import (
    NO_LIMITS,
    WIRE_VERSION,
    Limits,
    Message,
    _to_array,
    check_stamp,
    wire_array,
)
from fdir.netem.wire.team import SCHEMA_KINDS
from fdir.netem.wire.tick import HAND_DECODERS, Measurement
from pydantic import PlainValidator, ValidationError

_log = logging.getLogger("fdir.netem.wire")
_LITTLE = sys.byteorder == "little"
_HEADER = ("version", "sender", "seq", "stamp")

#: Every kind, by its code.
KINDS: dict[int, type[Message]] = {
    cls.KIND: cls for cls in sorted((*HAND_DECODERS, *SCHEMA_KINDS), key=lambda c: c.KIND)
}
#: Per kind, its own fields in wire order (after the header).
FIELDS: dict[type[Message], tuple[str, ...]] = {
    cls: tuple(n for n in cls.model_fields if n not in _HEADER) for cls in KINDS.values()
}


def _is_array(field: Any) -> bool:
    return any(isinstance(m, PlainValidator) and m.func is _to_array for m in field.metadata)


def _is_tuple(annotation: object) -> bool:
    origin = typing.get_origin(annotation)
    if origin is tuple:
        return True
    return origin in (typing.Union, types.UnionType) and any(
        _is_tuple(a) for a in typing.get_args(annotation))


# Per kind, the fields declared as Array and as tuples (read from the models, so a new one
# cannot be missed).
_ARRAYS: dict[type[Message], frozenset[str]] = {
    cls: frozenset(n for n, f in cls.model_fields.items() if _is_array(f))
    for cls in KINDS.values()
}
_TUPLES: dict[type[Message], frozenset[str]] = {
    cls: frozenset(n for n, f in cls.model_fields.items() if _is_tuple(f.annotation))
    for cls in KINDS.values()
}


# ---- encoding ------------------------------------------------------------------------------

_packb = msgpack.Packer(use_bin_type=True, autoreset=True).pack  # packs tuples as arrays


def _plan(cls: type[Message]) -> tuple[Callable[[dict[str, Any]], tuple[Any, ...]],
                                          tuple[int, ...]]:
    names = (*_HEADER, *FIELDS[cls])
    arrays = tuple(5 + i for i, n in enumerate(FIELDS[cls]) if n in _ARRAYS[cls])
    return operator.itemgetter(*names), arrays


# Per kind: the header and fields in wire order from the instance dict, and where arrays sit.
_PLANS = {cls: _plan(cls) for cls in KINDS.values()}


def encode(msg: Message) -> bytes:
    """The bytes of ``msg``: ``[version, kind, sender, seq, stamp, *fields]`` (docs/wire.md)."""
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


# ---- decoding ------------------------------------------------------------------------------

Decoder = Callable[[list[Any], Limits], Message]


def _deep_tuple(v: object) -> object:
    return tuple(_deep_tuple(x) for x in v) if type(v) is list else v


def _validation_reason(exc: ValidationError) -> WireError:
    for e in exc.errors():
        inner = (e.get("ctx") or {}).get("error")
        if isinstance(inner, WireError):
            return inner
    e = exc.errors()[0]
    where = ".".join(str(p) for p in e["loc"]) or "message"
    return WireError("bad_field", f"{where} = {e.get('input')!r}: {e['msg']}"[:300])


def _forms(cls: type[Message]) -> dict[int, tuple[str, ...]]:
    """The item counts a receiver reads ``cls`` in: every field, and each older form
    (``cls.APPENDED``), each with the fields it has."""
    names = FIELDS[cls]
    forms = {5 + len(names): names}
    for group in reversed(cls.APPENDED):
        if names[len(names) - len(group):] != group or any(
                cls.model_fields[n].is_required() for n in group):
            raise TypeError(f"{cls.__name__}.APPENDED: {group} are not its last fields "
                            "with defaults")
        names = names[: len(names) - len(group)]
        forms[5 + len(names)] = names
    return forms


def schema_decoder(cls: type[Message]) -> Decoder:
    """The decoder of a kind that pydantic validates: the items become the model's fields
    (arrays from ``[shape, bytes]``, lists as tuples where the field is one), then strict
    validation with the receiver's limits, which runs the kind's ``_check``."""
    arrays, tuples = _ARRAYS[cls], _TUPLES[cls]
    forms = _forms(cls)  # item count -> the fields present

    def decode_kind(o: list[Any], lim: Limits) -> Message:
        names = forms.get(len(o))
        if names is None:
            raise WireError("bad_field", f"{cls.__name__} has {' or '.join(map(str, forms))} "
                            f"items, got {len(o)}")
        data: dict[str, Any] = {"version": o[0], "sender": o[2], "seq": o[3],
                                "stamp": check_stamp(o[4])}
        for name, v in zip(names, o[5:], strict=True):  # (absent ones: their defaults)
            if name in arrays:
                v = wire_array(v, name)
            elif name in tuples:
                v = _deep_tuple(v)
            data[name] = v
        try:
            return cls.model_validate(data, strict=True, context={"limits": lim})
        except ValidationError as exc:
            raise _validation_reason(exc) from None
        except (TypeError, ValueError) as exc:  # a validator tripping over an odd value
            raise WireError("bad_field", f"{cls.__name__}: {exc}"[:300]) from None

    decode_kind.__name__ = decode_kind.__qualname__ = f"decode_{cls.__name__}"
    return decode_kind


#: The one decoder of each kind code: the tick's kinds by hand (fdir.netem.wire.tick), the
#: others by the schema.
DECODERS: dict[int, Decoder] = {
    k: HAND_DECODERS.get(cls) or schema_decoder(cls) for k, cls in KINDS.items()
}


def _unpack_error(payload: bytes, exc: Exception) -> WireError:
    """The reason msgpack could not read ``payload``."""
    if isinstance(exc, msgpack.ExtraData):
        return WireError("trailing_data", f"{len(payload)} bytes hold more than one object")
    if isinstance(exc, msgpack.FormatError | msgpack.StackError):
        return WireError("not_msgpack", str(exc) or type(exc).__name__)
    if isinstance(exc, ValueError):
        text = str(exc)
        if "exceeds max" in text or "incomplete" in text:
            return WireError("truncated", f"{len(payload)} bytes: {text}")
        return WireError("not_msgpack", text)
    return WireError("not_msgpack", f"{type(exc).__name__}: {exc}")  # TypeError etc.


_unpackb = msgpack.unpackb  # msgpack >= 1 defaults: raw=False, strict_map_key=True, lists
#: The channel of each kind code (what check_key compares with the key's).
_CHANNELS = {k: cls.CHANNEL for k, cls in KINDS.items()}
_MEASUREMENT = Measurement.KIND  # its key names the robot it is for, not its sender


def decode(payload: bytes | bytearray | memoryview, key: str | None = None,
           limits: Limits | None = None) -> Message:
    """Validate and decode one message; raises :class:`WireError` and nothing else.

    With ``key`` the message must be of the kind that key carries and its sender must match
    the id in the key (``robot/<id>/...``: sender ``id``, or sender 0 and ``robot == id`` for
    measurements; plant and net keys: sender 0).
    """
    if type(payload) is not bytes:
        payload = bytes(payload)
    try:
        o = _unpackb(payload)
    except Exception as exc:  # msgpack raises ValueError, TypeError, ... on odd input
        raise _unpack_error(payload, exc) from None
    if type(o) is not list or len(o) < 5:
        raise WireError("not_message", f"expected a message array, got {type(o).__name__}")
    if o[0] != WIRE_VERSION or type(o[0]) is not int:
        raise WireError("bad_version", f"version = {o[0]!r}, expected {WIRE_VERSION}")
    kind = o[1]
    decoder = DECODERS.get(kind) if type(kind) is int else None
    if decoder is None:
        raise WireError("unknown_kind", f"kind = {kind!r}")
    msg = decoder(o, limits or NO_LIMITS)
    if key is not None:  # (from the array: the decoder has checked it)
        _check_key(key, kind, o[2], o[6] if kind == _MEASUREMENT else None)
    return msg


def check_key(msg: Message, key: str) -> None:
    """Raise WireError unless ``msg`` may arrive on ``key`` (see :func:`decode`)."""
    _check_key(key, msg.KIND, msg.sender, msg.robot if isinstance(msg, Measurement) else None)


def _check_key(key: str, kind: int, sender: int, robot: int | None) -> None:
    info = keys.parse(key)
    if info is None or info.channel is None:
        raise WireError("kind_mismatch", f"key {key!r} carries no messages")
    if info.channel is not _CHANNELS[kind]:
        raise WireError("kind_mismatch", f"{KINDS[kind].__name__} on {key!r}")
    if info.robot is None:
        if sender != 0:
            raise WireError("sender_mismatch", f"sender {sender} on {key!r}: expected 0")
    elif robot is not None:
        if robot != info.robot:
            raise WireError("sender_mismatch", f"measurement for robot {robot} on {key!r}")
    elif sender != info.robot:
        raise WireError("sender_mismatch", f"sender {sender} on {key!r}")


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
