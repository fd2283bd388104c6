"""The transport interface, and the in-memory implementation most tests run on.

A transport carries typed messages (:class:`fdir.netem.wire.Message`) between keys. The Zenoh one
encodes and decodes at its boundary; :class:`MemoryTransport` skips serialisation unless
``wire=True``, in which case every message goes through encode and decode exactly as over the
network (tests prove runs are identical both ways).

:class:`Transport` is everything the processes, the launcher and the commands ask of the
network (as httpx's client knows only its transport's interface): messages, queries (one
queryable, or every one matching an expression), liveliness and its readiness, and whom this
end reaches. Both implementations give all of it, so a robot process runs the same code on
either, its rejoin included (its teammates' queryables answer on the bus as over Zenoh).
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable
from enum import Enum
from functools import lru_cache
from typing import TYPE_CHECKING, Protocol, Self, runtime_checkable

from fdir.netem.errors import (
    QueryFailedError,
    QueryTimeoutError,
    TransportClosedError,
    WireError,
)
from fdir.netem.wire import Limits, Message, RejectCounter, decode, encode

if TYPE_CHECKING:
    from fdir.netem.aio import MessageStream

Callback = Callable[[str, Message], None]
QueryHandler = Callable[[str, Message], Message]
LivelinessCallback = Callable[[str, bool], None]
_log = logging.getLogger(__name__)


class TransportState(Enum):
    OPEN = "open"
    CLOSED = "closed"


@runtime_checkable
class Subscription(Protocol):
    def close(self) -> None: ...


@runtime_checkable
class Mailbox(Protocol):
    """Messages kept for a reader that asks (see :meth:`Transport.mailbox`)."""

    def drain(self) -> list[tuple[str, Message]]:
        """Every message kept since the last drain, oldest first (bad payloads are
        rejected and counted on the way, as for a subscription)."""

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

    def mailbox(self, keyexpr: str, capacity: int = 1) -> Mailbox:
        """Keep the newest ``capacity`` messages on keys matching ``keyexpr`` until
        :meth:`Mailbox.drain`: an arrival costs the reader nothing (no callback, no
        wake-up) until it asks, as a realtime loop does once per tick."""

    def rejected(self) -> dict[str, int]:
        """Payloads dropped at this end, by :data:`fdir.netem.wire.REASONS` code."""

    def wait_matching(self, key: str, timeout: float = 5.0) -> bool:
        """Block until a subscriber somewhere matches ``key`` (readiness without sleeping);
        False after ``timeout`` s."""

    def declare_queryable(self, key: str, handler: QueryHandler) -> Subscription:
        """Answer queries on ``key`` with ``handler(key, request) -> reply``. A bad request,
        or a handler that raises, gets an error reply."""

    def query(self, key: str, msg: Message, timeout: float = 5.0) -> Message:
        """Send ``msg`` to the queryable on ``key`` and return its reply (blocking: from
        asyncio use ``await fdir.netem.aio.in_thread(transport.query, key, msg, timeout)``).
        QueryTimeoutError: no reply within ``timeout`` s; QueryFailedError: an error reply,
        or a reply that is not a message."""

    def query_all(self, keyexpr: str, msg: Message, timeout: float = 5.0
                  ) -> tuple[list[tuple[str, Message]], list[str]]:
        """Send ``msg`` to every queryable matching ``keyexpr`` and collect the replies until
        each has answered or ``timeout`` passed: ``(key, reply)`` pairs and the error
        replies' texts (a bad reply is one of those)."""

    def declare_token(self, key: str) -> Subscription:
        """A liveliness token on ``key``, alive until closed or until this end goes."""

    def subscribe_liveliness(self, keyexpr: str, callback: LivelinessCallback, *,
                             history: bool = True) -> Subscription:
        """``callback(key, alive)`` when a token matching ``keyexpr`` appears or goes;
        ``history``: also for the tokens alive already."""

    def alive(self, keyexpr: str, timeout: float = 2.0) -> list[str]:
        """The keys of the liveliness tokens matching ``keyexpr`` alive now, sorted."""

    def wait_alive(self, keyexprs: list[str], timeout: float = 10.0) -> bool:
        """Block until a token matching each key expression is alive; False after
        ``timeout`` s."""

    def links(self) -> tuple[str, ...]:
        """The ids of the routers this end reaches (without a router: of its peers);
        empty: it reaches nobody (cut off). An in-memory bus reaches everyone: ``("bus",)``."""

    def close(self) -> None:
        """Release everything; afterwards every call raises TransportClosedError."""


class TransportBase:
    """What every transport here shares beyond the protocol: the explicit lifecycle (OPEN
    until ``close()``; after it every call raises TransportClosedError, and a closed
    transport is never reopened), the context manager, and :meth:`stream` made of
    ``subscribe``. A subclass sets ``_state`` to CLOSED in its ``close()`` and names itself
    in ``_closed`` (the error's text)."""

    _state = TransportState.OPEN
    _closed = "this transport is closed; open a new one"

    @property
    def state(self) -> TransportState:
        return self._state

    def _open(self) -> None:
        if self._state is not TransportState.OPEN:
            raise TransportClosedError(self._closed)

    def subscribe(self, keyexpr: str, callback: Callback) -> Subscription:
        raise NotImplementedError

    def stream(self, keyexpr: str) -> MessageStream:
        from fdir.netem.aio import MessageStream

        return MessageStream(self, keyexpr)

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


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


class _Entity:
    """A token, liveliness subscription or queryable on the bus; closing undoes it."""

    __slots__ = ("_undo",)

    def __init__(self, undo: Callable[[], None]) -> None:
        self._undo: Callable[[], None] | None = undo

    def close(self) -> None:
        undo, self._undo = self._undo, None
        if undo is not None:
            undo()

    def __enter__(self) -> _Entity:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


class _Watch:
    __slots__ = ("callback", "keyexpr")

    def __init__(self, keyexpr: str, callback: LivelinessCallback) -> None:
        self.keyexpr = keyexpr
        self.callback = callback


class RingMailbox:
    """A ring of the newest ``capacity`` messages, filled by a subscription on
    ``transport`` (for transports without a native one: the bus, the emulator)."""

    __slots__ = ("_ring", "_sub")

    def __init__(self, transport: Transport, keyexpr: str, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity = {capacity!r}: must be >= 1")
        self._ring: deque[tuple[str, Message]] = deque(maxlen=capacity)
        self._sub = transport.subscribe(keyexpr, self._put)

    def _put(self, key: str, msg: Message) -> None:
        self._ring.append((key, msg))

    def drain(self) -> list[tuple[str, Message]]:
        out = list(self._ring)
        self._ring.clear()
        return out

    def close(self) -> None:
        self._sub.close()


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
        self._tokens: dict[str, int] = {}  # key -> live tokens on it
        self._watchers: list[_Watch] = []
        self._queryables: dict[str, tuple[MemoryTransport, QueryHandler]] = {}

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

    # ---- liveliness and queries (synchronous, like everything on the bus) ----------------

    def _token(self, key: str, delta: int) -> None:
        was = self._tokens.get(key, 0)
        now = was + delta
        if now:
            self._tokens[key] = now
        else:
            self._tokens.pop(key, None)
        if (was == 0) != (now == 0):
            for w in tuple(self._watchers):
                if w in self._watchers and keyexpr_matches(w.keyexpr, key):
                    w.callback(key, now > 0)

    def _watch(self, w: _Watch, history: bool) -> None:
        self._watchers.append(w)
        if history:
            for key in sorted(self._tokens):
                if keyexpr_matches(w.keyexpr, key):
                    w.callback(key, True)

    def _answer(self, asker: MemoryTransport, key: str, msg: Message) -> Message | str:
        """The queryable on ``key``'s reply to ``msg``, or the text of its error reply, as
        over Zenoh: through encode and decode where either end is ``wire`` (a bad request
        gets ``"bad request"``, a bad reply is one too), a handler that raises an error
        reply that names its exception."""
        entry = self._queryables.get(key)
        if entry is None:  # undeclared meanwhile
            return f"{key}: no queryable"
        owner, handler = entry
        if owner.wire:
            req = owner._rejects.decode(encode(msg), key, owner.limits)
            if req is None:
                return "bad request"
            msg = req
        try:
            reply = handler(key, msg)
        except Exception as exc:
            _log.exception("query handler on %s raised", key)
            return f"{type(exc).__name__}: {exc}"
        if asker.wire:
            try:
                reply = decode(encode(reply), None, asker.limits)
            except WireError as exc:
                return f"{key}: bad reply: {exc}"
        return reply

    def _queried(self, keyexpr: str) -> list[str]:
        """The keys of the queryables a query on ``keyexpr`` reaches, in key order (every
        queryable here is declared on a concrete key)."""
        return [k for k in sorted(self._queryables) if keyexpr_matches(keyexpr, k)]

    def query(self, asker: MemoryTransport, key: str, msg: Message) -> Message:
        for k in self._queried(key):  # the first that answers, as Zenoh's default target
            reply = self._answer(asker, k, msg)
            if isinstance(reply, str):
                raise QueryFailedError(f"query {key!r}: error reply: {reply}")
            return reply
        raise QueryTimeoutError(f"query {key!r}: no queryable on the bus")

    def query_all(self, asker: MemoryTransport, keyexpr: str, msg: Message
                  ) -> tuple[list[tuple[str, Message]], list[str]]:
        ok: list[tuple[str, Message]] = []
        errors: list[str] = []
        for k in self._queried(keyexpr):
            reply = self._answer(asker, k, msg)
            if isinstance(reply, str):
                errors.append(reply)
            else:
                ok.append((k, reply))
        return ok, errors

    def alive(self, keyexpr: str) -> list[str]:
        return sorted(k for k in tuple(self._tokens) if keyexpr_matches(keyexpr, k))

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


class MemoryTransport(TransportBase):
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
        self._entities: list[_Entity] = []
        self._state = TransportState.OPEN
        self._rejects = RejectCounter(name or "memory")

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

    def mailbox(self, keyexpr: str, capacity: int = 1) -> Mailbox:
        self._open()
        return RingMailbox(self, keyexpr, capacity)

    def rejected(self) -> dict[str, int]:
        return self._rejects.counts()

    def _entity(self, undo: Callable[[], None]) -> _Entity:
        e = _Entity(undo)
        self._entities.append(e)
        return e

    def declare_queryable(self, key: str, handler: QueryHandler) -> Subscription:
        self._open()
        bus = self._bus
        bus._queryables[key] = (self, handler)

        def undo() -> None:
            if bus._queryables.get(key, (None,))[0] is self:
                del bus._queryables[key]

        return self._entity(undo)

    # Queries and liveliness are synchronous on the bus: there is no network to wait for,
    # so every ``timeout`` is moot and a wait is a look at the bus as it is.
    def query(self, key: str, msg: Message, timeout: float = 5.0) -> Message:
        self._open()
        return self._bus.query(self, key, msg)

    def query_all(self, keyexpr: str, msg: Message, timeout: float = 5.0
                  ) -> tuple[list[tuple[str, Message]], list[str]]:
        self._open()
        return self._bus.query_all(self, keyexpr, msg)

    def wait_matching(self, key: str, timeout: float = 5.0) -> bool:
        self._open()
        return bool(self._bus._targets(key))

    def declare_token(self, key: str) -> Subscription:
        self._open()
        bus = self._bus
        bus._token(key, +1)
        return self._entity(lambda: bus._token(key, -1))

    def subscribe_liveliness(self, keyexpr: str, callback: LivelinessCallback, *,
                             history: bool = True) -> Subscription:
        self._open()
        bus, w = self._bus, _Watch(keyexpr, callback)
        bus._watch(w, history)

        def undo() -> None:
            if w in bus._watchers:
                bus._watchers.remove(w)

        return self._entity(undo)

    def alive(self, keyexpr: str, timeout: float = 2.0) -> list[str]:
        self._open()
        return self._bus.alive(keyexpr)

    def wait_alive(self, keyexprs: list[str], timeout: float = 10.0) -> bool:
        self._open()
        return all(self._bus.alive(e) for e in keyexprs)

    def links(self) -> tuple[str, ...]:
        self._open()
        return ("bus",)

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
        for e in reversed(self._entities):  # its tokens go, as when a process dies
            e.close()
        self._entities.clear()
