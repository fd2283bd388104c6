"""The transport interface, and the in-memory implementation most tests run on.

A transport carries typed messages (:class:`fdir.netem.wire.Message`) between keys. The Zenoh one
encodes and decodes at its boundary; :class:`MemoryTransport` skips serialisation unless
``wire=True``, in which case every message goes through encode and decode exactly as over the
network (tests prove runs are identical both ways).
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable
from enum import Enum
from functools import lru_cache
from typing import TYPE_CHECKING, Protocol, runtime_checkable

from fdir.netem.errors import TransportClosedError
from fdir.netem.wire import Limits, Message, RejectCounter, encode

if TYPE_CHECKING:
    from fdir.netem.aio import MessageStream

Callback = Callable[[str, Message], None]
_log = logging.getLogger(__name__)


class TransportState(Enum):
    OPEN = "open"
    CLOSED = "closed"


@runtime_checkable
class Subscription(Protocol):
    def close(self) -> None: ...


@runtime_checkable
class Transport(Protocol):
    """What a robot, the plant or the CLI needs from the network."""

    @property
    def state(self) -> TransportState: ...

    def publish(self, key: str, msg: Message) -> None:
        """Send ``msg`` on the concrete key ``key``."""

    def subscribe(self, keyexpr: str, callback: Callback) -> Subscription:
        """Call ``callback(key, msg)`` for every message on a key matching ``keyexpr``
        (``*`` one chunk, ``**`` any number of chunks)."""

    def stream(self, keyexpr: str) -> MessageStream:
        """The async-iterator form of :meth:`subscribe`: ``async for key, msg in ...``."""

    def rejected(self) -> dict[str, int]:
        """Payloads dropped at this end, by :data:`fdir.netem.wire.REASONS` code."""

    def close(self) -> None:
        """Release everything; afterwards every call raises TransportClosedError."""


# ---- key expressions -----------------------------------------------------------------------


@lru_cache(maxsize=8192)  # pure; the bus asks about the same few (expression, key) pairs
def keyexpr_matches(keyexpr: str, key: str) -> bool:
    """Zenoh matching of a concrete ``key`` against ``keyexpr`` (whole-chunk ``*``, ``**``)."""
    return _match(tuple(keyexpr.split("/")), tuple(key.split("/")))


def _match(pat: tuple[str, ...], key: tuple[str, ...]) -> bool:
    if not pat:
        return not key
    head = pat[0]
    if head == "**":
        return any(_match(pat[1:], key[i:]) for i in range(len(key) + 1))
    if not key:
        return False
    if head == "*" or head == key[0]:
        return _match(pat[1:], key[1:])
    return False


class _Sub:
    """A subscription on the bus; closing removes it."""

    __slots__ = ("_bus", "callback", "keyexpr", "owner")

    def __init__(self, bus: MemoryBus, owner: MemoryTransport, keyexpr: str,
                 callback: Callback) -> None:
        self._bus = bus
        self.owner = owner
        self.keyexpr = keyexpr
        self.callback = callback

    def close(self) -> None:
        self._bus._remove(self)

    def __enter__(self) -> _Sub:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


# ---- the in-memory bus ---------------------------------------------------------------------


class MemoryBus:
    """A synchronous, deterministic in-process network.

    Messages are delivered in publication order (FIFO, also for messages published from
    inside a callback) and, for one message, to subscriptions in the order they were made.
    """

    def __init__(self) -> None:
        self._subs: list[_Sub] = []
        self._route: dict[str, list[_Sub]] = {}  # key -> matching subs, rebuilt on change
        self._queue: deque[tuple[str, Message | None, bytes | None]] = deque()
        self._delivering = False

    def transport(self, *, wire: bool = False, limits: Limits | None = None,
                  name: str = "") -> MemoryTransport:
        return MemoryTransport(self, wire=wire, limits=limits, name=name)

    def _add(self, sub: _Sub) -> None:
        self._subs.append(sub)
        self._route.clear()

    def _remove(self, sub: _Sub) -> None:
        if sub in self._subs:
            self._subs.remove(sub)
            self._route.clear()

    def _targets(self, key: str) -> list[_Sub]:
        subs = self._route.get(key)
        if subs is None:
            subs = [s for s in self._subs if keyexpr_matches(s.keyexpr, key)]
            self._route[key] = subs
        return subs

    def post(self, key: str, msg: Message | None, payload: bytes | None) -> None:
        """Queue a message (typed, or as raw bytes) and deliver unless already delivering."""
        self._queue.append((key, msg, payload))
        if self._delivering:
            return
        self._delivering = True
        try:
            while self._queue:
                k, m, p = self._queue.popleft()
                for sub in tuple(self._targets(k)):
                    if sub in self._subs:  # a callback may have closed a later subscription
                        sub.owner._receive(sub, k, m, p)
        finally:
            self._delivering = False
            self._queue.clear()


class MemoryTransport:
    """One participant's handle on a :class:`MemoryBus`.

    ``wire=True``: outgoing messages are encoded and every receiver decodes (with ``limits``
    and the key check), as over Zenoh. :meth:`inject` puts raw bytes on a key so tests can
    drive the receiving path; bad payloads are dropped and counted in :meth:`rejected`.
    """

    def __init__(self, bus: MemoryBus, *, wire: bool = False, limits: Limits | None = None,
                 name: str = "") -> None:
        self._bus = bus
        self.wire = wire
        self.limits = limits
        self._subs: list[_Sub] = []
        self._state = TransportState.OPEN
        self._rejects = RejectCounter(name or "memory")

    @property
    def state(self) -> TransportState:
        return self._state

    def _open(self) -> None:
        if self._state is not TransportState.OPEN:
            raise TransportClosedError("this transport is closed; open a new one")

    def publish(self, key: str, msg: Message) -> None:
        self._open()
        self._bus.post(key, None if self.wire else msg, encode(msg) if self.wire else None)

    def inject(self, key: str, payload: bytes) -> None:
        """Deliver raw bytes on ``key`` to every subscriber, as if from the network."""
        self._open()
        self._bus.post(key, None, bytes(payload))

    def subscribe(self, keyexpr: str, callback: Callback) -> Subscription:
        self._open()
        sub = _Sub(self._bus, self, keyexpr, callback)
        self._subs.append(sub)
        self._bus._add(sub)
        return sub

    def stream(self, keyexpr: str) -> MessageStream:
        from fdir.netem.aio import MessageStream

        return MessageStream(self, keyexpr)

    def rejected(self) -> dict[str, int]:
        return self._rejects.counts()

    def _receive(self, sub: _Sub, key: str, msg: Message | None, payload: bytes | None) -> None:
        if self._state is not TransportState.OPEN:
            return
        if msg is None or self.wire:
            if payload is None:
                assert msg is not None  # post() always gives one of the two
                payload = encode(msg)
            msg = self._rejects.decode(payload, key, self.limits)
            if msg is None:
                return
        sub.callback(key, msg)

    def close(self) -> None:
        if self._state is TransportState.CLOSED:
            return
        self._state = TransportState.CLOSED
        for sub in self._subs:
            sub.close()
        self._subs.clear()

    def __enter__(self) -> MemoryTransport:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
