"""The transport over eclipse-zenoh 1.x: encodes and decodes at its boundary.

zenoh calls back on its own threads. Callbacks given here run through ``dispatch``: by
default inline on zenoh's thread (they must then be quick and must not call zenoh), or, with
``dispatch=fdir.netem.aio.loop_dispatch(loop)``, on the asyncio loop. Bad payloads are dropped and
counted per reason (:meth:`ZenohTransport.rejected`), never raised into zenoh.

Congestion control per key: ``Delivery.LOCKSTEP`` (block, reliable: nothing is lost, a slow
receiver slows the sender), ``Delivery.REALTIME`` (drop, best effort: for y_hat in real
time, where a stale estimate is worth less than a fresh one) or ``Delivery.NONBLOCKING``
(drop, reliable: the rest of a realtime run, which must never wait on a dead link).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Mapping
from enum import Enum
from functools import partial
from typing import Any

import zenoh
from fdir.netem.aio import Dispatch, inline
from fdir.netem.errors import (
    QueryFailedError,
    QueryTimeoutError,
    TransportError,
    WireError,
)
from fdir.netem.linger import GUARD
from fdir.netem.transport import (
    Callback,
    LivelinessCallback,
    Mailbox,
    QueryHandler,
    Subscription,
    TransportBase,
    TransportState,
    keyexpr_matches,
)
from fdir.netem.wire import Limits, Message, RejectCounter, decode, encode
from fdir.netem.zconfig import ZenohSettings

_log = logging.getLogger(__name__)


class Delivery(Enum):
    LOCKSTEP = "lockstep"  # congestion BLOCK, reliable
    REALTIME = "realtime"  # congestion DROP, best effort
    # congestion DROP, reliable: never waits on a full queue. A router applies the same
    # rule when it forwards, so one unreachable receiver (a host whose cable was pulled,
    # until its lease expires) cannot stall the router and, through it, everybody else.
    NONBLOCKING = "nonblocking"


_QOS: dict[Delivery, tuple[zenoh.CongestionControl, zenoh.Reliability]] = {
    Delivery.LOCKSTEP: (zenoh.CongestionControl.BLOCK, zenoh.Reliability.RELIABLE),
    Delivery.REALTIME: (zenoh.CongestionControl.DROP, zenoh.Reliability.BEST_EFFORT),
    Delivery.NONBLOCKING: (zenoh.CongestionControl.DROP, zenoh.Reliability.RELIABLE),
}


def _matching(pub: zenoh.Publisher) -> bool:
    # The stubs say bool; 1.10 returns a MatchingStatus object, which is always truthy.
    status: Any = pub.matching_status
    return bool(getattr(status, "matching", status))


class _Handle:
    """A zenoh entity (subscriber, queryable, token) behind the Subscription interface."""

    __slots__ = ("_closed", "_entity", "_owner")

    def __init__(self, owner: ZenohTransport, entity: Any) -> None:
        self._owner = owner
        self._entity = entity
        self._closed = False

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._owner._forget(self)
        try:
            self._entity.undeclare()
        except zenoh.ZError as exc:  # session already closed: nothing left to undeclare
            _log.debug("undeclare: %s", exc)

    def __enter__(self) -> _Handle:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


class _ZenohMailbox:
    """A zenoh subscriber on a ring channel: zenoh's thread only pushes the sample (no
    Python, no GIL); :meth:`drain` decodes on the reader's thread.

    A realtime robot drains its mailboxes once per tick, with caches gone cold after its
    sleep: every call into zenoh costs there (bench/bench_floor.py). So a mailbox on a
    concrete key takes that key for its samples' (a concrete key only matches itself)
    instead of asking each sample, and a ring of one stops at its sample instead of
    asking for a second (one arriving meanwhile is the next drain's)."""

    __slots__ = ("_decode", "_handle", "_key", "_limits", "_one", "_recv", "_sub")

    def __init__(self, owner: ZenohTransport, sub: zenoh.Subscriber[zenoh.handlers.Handler[
            zenoh.Sample]], keyexpr: str = "*", capacity: int = 0) -> None:
        self._sub = sub
        self._recv = sub.try_recv
        self._handle = owner._keep(sub)
        self._decode = owner._rejects.decode
        self._limits = owner._limits
        self._key = None if ("*" in keyexpr or "$" in keyexpr) else keyexpr
        self._one = capacity == 1

    def drain(self) -> list[tuple[str, Message]]:
        out: list[tuple[str, Message]] = []
        recv, fixed, one, decode, limits = (self._recv, self._key, self._one, self._decode,
                                            self._limits)
        while True:
            try:
                sample = recv()
            except zenoh.ZError:  # undeclared under us (closing)
                return out
            if sample is None:
                return out
            key = fixed or str(sample.key_expr)
            msg = decode(sample.payload.to_bytes(), key, limits)
            if msg is not None:
                out.append((key, msg))
            if one:
                return out

    def close(self) -> None:
        self._handle.close()


class ZenohTransport(TransportBase):
    """A :class:`~fdir.netem.transport.Transport` on one zenoh session.

    ``session``: an open session (closed by :meth:`close` only if ``owns_session``), or use
    :meth:`open`. ``delivery``: the default QoS; ``per_key``: key expression -> QoS for the
    keys that differ (first match wins). ``quick``: the callbacks given here only store what
    they get and return (never block, never call zenoh), so with inline dispatch they run on
    zenoh's network thread itself, sparing a thread hand-off (a wake-up) per message.
    """

    _closed = "this zenoh transport is closed; open a new one"

    def __init__(
        self,
        session: zenoh.Session,
        *,
        limits: Limits | None = None,
        dispatch: Dispatch = inline,
        delivery: Delivery = Delivery.LOCKSTEP,
        per_key: Mapping[str, Delivery] | None = None,
        owns_session: bool = False,
        name: str = "",
        quick: bool = False,
    ) -> None:
        self._session = session
        self._limits = limits
        self._dispatch = dispatch
        self._delivery = delivery
        self._per_key = dict(per_key or {})
        self._owns = owns_session
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._handles: set[_Handle] = set()
        self._lock = threading.Lock()
        self._state = TransportState.OPEN
        self._rejects = RejectCounter(name or "zenoh")
        self._callback_errors = 0
        self._quick = quick
        self._guarded = False  # holds GUARD (opened by :meth:`open`)

    @classmethod
    def open(cls, settings: ZenohSettings | zenoh.Config, **kwargs: Any) -> ZenohTransport:
        """Open a session from settings (or a ready zenoh.Config); the transport owns it."""
        conf = settings.to_config() if isinstance(settings, ZenohSettings) else settings
        try:
            session = zenoh.open(conf)
        except zenoh.ZError as exc:
            raise TransportError(f"cannot open a zenoh session: {exc}") from exc
        # zenoh's TCP links linger 10 s on close: one silent peer would block a thread
        # that every other session needs (fdir.netem.linger)
        GUARD.acquire()
        transport = cls(session, owns_session=True, **kwargs)
        transport._guarded = True
        return transport

    def _forget(self, handle: _Handle) -> None:
        with self._lock:
            self._handles.discard(handle)

    def _keep(self, entity: Any) -> _Handle:
        h = _Handle(self, entity)
        with self._lock:
            self._handles.add(h)
        return h

    def _delivery_for(self, key: str) -> Delivery:
        for expr, d in self._per_key.items():
            if keyexpr_matches(expr, key):
                return d
        return self._delivery

    # ---- pub/sub ------------------------------------------------------------------------

    def _publisher(self, key: str) -> zenoh.Publisher:
        pub = self._publishers.get(key)
        if pub is None:
            congestion, reliability = _QOS[self._delivery_for(key)]
            try:
                # express: sent at once, never held back to fill a batch (each step of a
                # lockstep run waits on these messages; latency is the run's speed).
                pub = self._session.declare_publisher(
                    key, congestion_control=congestion, reliability=reliability, express=True
                )
            except zenoh.ZError as exc:
                raise TransportError(f"declare_publisher({key!r}): {exc}") from exc
            with self._lock:
                pub = self._publishers.setdefault(key, pub)
        return pub

    def publish(self, key: str, msg: Message) -> None:
        if self._state is not TransportState.OPEN:
            self._open()  # raises
        payload = encode(msg)
        # (a robot puts twice a tick: the declared publisher without a call to find it)
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._publisher(key)
        try:
            pub.put(payload)
        except zenoh.ZError as exc:
            raise TransportError(f"put on {key!r}: {exc}") from exc

    def _run(self, fn: Callable[[], None]) -> None:
        # A user callback that raises must not take zenoh's thread (or the loop) down.
        try:
            fn()
        except Exception:
            self._callback_errors += 1
            _log.exception("a subscriber callback raised")

    def subscribe(self, keyexpr: str, callback: Callback) -> Subscription:
        self._open()
        rejects, limits, dispatch, run = self._rejects, self._limits, self._dispatch, self._run

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            msg = rejects.decode(sample.payload.to_bytes(), key, limits)
            if msg is not None:
                if dispatch is inline:  # the hot path: no closures per message
                    run(partial(callback, key, msg))
                else:
                    dispatch(partial(run, partial(callback, key, msg)))

        try:
            sub = self._session.declare_subscriber(keyexpr, self._handler(on_sample))
        except zenoh.ZError as exc:
            raise TransportError(f"declare_subscriber({keyexpr!r}): {exc}") from exc
        return self._keep(sub)

    def _handler(self, fn: Callable[[zenoh.Sample], None]) -> zenoh.handlers.Callback[zenoh.Sample]:
        # With a loop dispatch our part on zenoh's side only decodes and queues: it can run
        # on zenoh's own network thread (indirect=False), which spares a thread hand-off (a
        # wake-up) per message. Inline dispatch runs user code there, so it keeps zenoh's
        # separate Python thread, unless that code is ``quick``.
        return zenoh.handlers.Callback(fn, indirect=self._dispatch is inline and not self._quick)

    def mailbox(self, keyexpr: str, capacity: int = 1) -> Mailbox:
        self._open()
        if capacity < 1:
            raise ValueError(f"capacity = {capacity!r}: must be >= 1")
        try:
            sub = self._session.declare_subscriber(keyexpr, zenoh.handlers.RingChannel(capacity))
        except zenoh.ZError as exc:
            raise TransportError(f"declare_subscriber({keyexpr!r}): {exc}") from exc
        return _ZenohMailbox(self, sub, keyexpr, capacity)

    def rejected(self) -> dict[str, int]:
        return self._rejects.counts()

    def wait_matching(self, key: str, timeout: float = 5.0) -> bool:
        """Block until a subscriber somewhere matches ``key`` (readiness without sleeping)."""
        self._open()
        pub = self._publisher(key)
        if _matching(pub):
            return True
        ready = threading.Event()
        def on_status(status: zenoh.MatchingStatus) -> None:
            if status.matching:
                ready.set()

        listener = pub.declare_matching_listener(on_status)
        try:
            return _matching(pub) or ready.wait(timeout)
        finally:
            listener.undeclare()  # type: ignore[no-untyped-call]  # stub lacks "-> None"

    # ---- queries ------------------------------------------------------------------------

    def declare_queryable(self, key: str, handler: QueryHandler) -> Subscription:
        """Answer queries on ``key``: ``handler(key, request) -> reply`` (via ``dispatch``).
        A bad request, or a handler that raises, gets an error reply."""
        self._open()
        rejects, limits, dispatch = self._rejects, self._limits, self._dispatch

        def on_query(query: zenoh.Query) -> None:
            # A wildcard query (every process of a team at once) reaches this queryable
            # too: the request is checked against, and answered on, the key declared here.
            payload = query.payload
            request = None if payload is None else rejects.decode(payload.to_bytes(), key,
                                                                  limits)

            def answer() -> None:
                try:
                    if request is None:
                        query.reply_err(b"bad request")
                    else:
                        query.reply(key, encode(handler(key, request)))
                except Exception as exc:
                    _log.exception("query handler on %s raised", key)
                    query.reply_err(f"{type(exc).__name__}: {exc}".encode())
                finally:
                    query.drop()  # type: ignore[no-untyped-call]  # finalises the reply stream now, not at garbage collection

            dispatch(answer)

        try:
            q = self._session.declare_queryable(key, zenoh.handlers.Callback(on_query))
        except zenoh.ZError as exc:
            raise TransportError(f"declare_queryable({key!r}): {exc}") from exc
        return self._keep(q)

    def query(self, key: str, msg: Message, timeout: float = 5.0) -> Message:
        """Send ``msg`` to the queryable on ``key`` and return its reply (blocking: from
        asyncio use ``await fdir.netem.aio.in_thread(transport.query, key, msg, timeout)``)."""
        self._open()
        try:
            replies = self._session.get(key, payload=encode(msg), timeout=timeout)
            for reply in replies:
                ok = reply.ok
                if ok is not None:
                    return decode(ok.payload.to_bytes(), None, self._limits)
                err = reply.err
                text = err.payload.to_string() if err is not None else "?"
                raise QueryFailedError(f"query {key!r}: error reply: {text}")
        except WireError as exc:
            raise QueryFailedError(f"query {key!r}: bad reply: {exc}") from exc
        except zenoh.ZError as exc:
            raise TransportError(f"query {key!r}: {exc}") from exc
        raise QueryTimeoutError(f"query {key!r}: no reply within {timeout} s")

    def query_all(self, keyexpr: str, msg: Message, timeout: float = 5.0
                  ) -> tuple[list[tuple[str, Message]], list[str]]:
        """Send ``msg`` to every queryable matching ``keyexpr`` (no consolidation) and
        collect the replies until each has answered or ``timeout`` passed: ``(key, reply)``
        pairs and the error replies' texts (a bad reply is one of those)."""
        self._open()
        ok: list[tuple[str, Message]] = []
        errors: list[str] = []
        try:
            replies = self._session.get(keyexpr, payload=encode(msg), timeout=timeout,
                                        target=zenoh.QueryTarget.ALL,
                                        consolidation=zenoh.ConsolidationMode.NONE)
            for reply in replies:
                sample = reply.ok
                if sample is not None:
                    key = str(sample.key_expr)
                    try:
                        ok.append((key, decode(sample.payload.to_bytes(), None, self._limits)))
                    except WireError as exc:
                        errors.append(f"{key}: bad reply: {exc}")
                    continue
                err = reply.err
                errors.append(err.payload.to_string() if err is not None else "?")
        except zenoh.ZError as exc:
            raise TransportError(f"query {keyexpr!r}: {exc}") from exc
        return ok, errors

    # ---- liveliness ---------------------------------------------------------------------

    def declare_token(self, key: str) -> Subscription:
        """A liveliness token on ``key``, alive until closed or until this process dies."""
        self._open()
        try:
            token = self._session.liveliness().declare_token(key)
        except zenoh.ZError as exc:
            raise TransportError(f"declare_token({key!r}): {exc}") from exc
        return self._keep(token)

    def subscribe_liveliness(self, keyexpr: str, callback: LivelinessCallback, *,
                             history: bool = True, dispatch: Dispatch | None = None
                             ) -> Subscription:
        """``callback(key, alive)`` when a token matching ``keyexpr`` appears or goes;
        ``history``: also for the tokens alive already. ``dispatch``: this transport's
        unless given."""
        self._open()
        dispatch, run = dispatch or self._dispatch, self._run

        def on_sample(sample: zenoh.Sample) -> None:
            key, alive = str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT
            dispatch(lambda: run(lambda: callback(key, alive)))

        try:
            sub = self._session.liveliness().declare_subscriber(
                keyexpr, self._handler(on_sample), history=history
            )
        except zenoh.ZError as exc:
            raise TransportError(f"liveliness subscriber({keyexpr!r}): {exc}") from exc
        return self._keep(sub)

    def alive(self, keyexpr: str, timeout: float = 2.0) -> list[str]:
        """The keys of the liveliness tokens alive now (blocking liveliness get)."""
        self._open()
        out: list[str] = []
        try:
            for reply in self._session.liveliness().get(keyexpr, timeout=timeout):
                ok = reply.ok
                if ok is not None:
                    out.append(str(ok.key_expr))
        except zenoh.ZError as exc:
            raise TransportError(f"liveliness get({keyexpr!r}): {exc}") from exc
        return sorted(out)

    def links(self, *, routers_only: bool = False) -> tuple[str, ...]:
        """The zenoh ids of the routers this session reaches or, without a router (and
        unless ``routers_only``), of its peers; empty: cut off."""
        self._open()
        try:
            info = self._session.info
            ids = info.routers_zid() or ([] if routers_only else info.peers_zid())
        except zenoh.ZError as exc:
            raise TransportError(f"session info: {exc}") from exc
        return tuple(sorted(str(z) for z in ids))

    def wait_alive(self, keyexprs: list[str], timeout: float = 10.0) -> bool:
        """Block until a token matching each key expression is alive."""
        pending = set(keyexprs)
        done = threading.Event()
        lock = threading.Lock()

        def seen(key: str, alive: bool) -> None:
            with lock:
                for expr in [e for e in pending if alive and keyexpr_matches(e, key)]:
                    pending.discard(expr)
                if not pending:
                    done.set()

        # Inline: the caller blocks here, possibly on the very loop ``dispatch`` targets.
        subs = [self.subscribe_liveliness(e, seen, dispatch=inline) for e in keyexprs]
        try:
            return not keyexprs or done.wait(timeout)
        finally:
            for s in subs:
                s.close()

    # ---- lifecycle ----------------------------------------------------------------------

    def close(self) -> None:
        if self._state is TransportState.CLOSED:
            return
        self._state = TransportState.CLOSED
        with self._lock:
            handles = list(self._handles)
            publishers = list(self._publishers.values())
            self._publishers.clear()
        for h in handles:
            h.close()
        for p in publishers:
            try:
                p.undeclare()  # type: ignore[no-untyped-call]  # stub lacks "-> None"
            except zenoh.ZError as exc:
                _log.debug("undeclare publisher: %s", exc)
        if self._owns:
            GUARD.sweep()
            try:
                self._session.close()  # type: ignore[no-untyped-call]  # stub lacks "-> None"
            finally:
                if self._guarded:
                    self._guarded = False
                    GUARD.release()
