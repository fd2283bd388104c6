"""The one place where zenoh's threads hand work to asyncio (``call_soon_threadsafe``).

zenoh-python calls back on its own threads; those callbacks must not block and must not call
zenoh. :func:`loop_dispatch` gives a transport a ``dispatch`` function that queues each
callback onto the event loop, so everything above the transport runs on the loop thread.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import threading
import time
from collections.abc import AsyncIterator, Callable
from typing import TYPE_CHECKING, Any, Protocol, TypeVar

from fdir.netem.errors import TransportClosedError

if TYPE_CHECKING:
    from fdir.netem.transport import Subscription
    from fdir.netem.wire import Message

Dispatch = Callable[[Callable[[], None]], None]
_T = TypeVar("_T")
_log = logging.getLogger(__name__)


def inline(fn: Callable[[], None]) -> None:
    """The default dispatch: run the callback right here, on the calling thread."""
    fn()


class LoopDispatch:
    """A dispatch that runs each callback on ``loop``, in arrival order; once the loop is
    closed, callbacks are dropped (a process shutting down must not crash zenoh's threads).

    Waking a loop costs a system call and a context switch, which on a busy 2-core machine
    costs more than everything a robot does in a step. So callbacks are queued and the loop
    is woken only when the queue goes from empty to not empty: a burst of messages (the
    plant's five inputs of one step) costs one wake-up, not five.
    """

    __slots__ = ("_lock", "_loop", "_pending", "_scheduled", "wakeups")

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._pending: collections.deque[Callable[[], None]] = collections.deque()
        self._lock = threading.Lock()
        self._scheduled = False
        self.wakeups = 0

    def __call__(self, fn: Callable[[], None]) -> None:
        self._pending.append(fn)
        with self._lock:
            if self._scheduled:
                return  # the drain already due will run it
            self._scheduled = True
            self.wakeups += 1
        try:
            self._loop.call_soon_threadsafe(self._drain)
        except RuntimeError:  # loop closed
            _log.debug("event loop closed; dropped a callback")

    def _drain(self) -> None:
        # Clear the flag first: whatever arrives from now on schedules another drain, and
        # whatever arrived before is popped below (the deque is thread-safe).
        with self._lock:
            self._scheduled = False
        pending = self._pending
        while pending:
            try:
                fn = pending.popleft()
            except IndexError:
                return
            fn()


class Waker:
    """The one way a process's loop is woken: ``poke()`` from any thread (a zenoh callback,
    after it has stored what it brought), ``wait(until)`` on the loop.

    A poke wakes the loop only when the condition the loop waits for now holds (evaluated
    on the poking thread), and a wake-up already under way absorbs the next ones: a lockstep
    step costs one wake-up however many messages it waits for, and an arrival nobody waits
    for (a realtime y_hat overwriting its slot) costs none.

    :meth:`block` waits on the loop's thread without giving the loop a pass: the thread
    sleeps in the kernel (the GIL released) and the poke that makes the condition true
    wakes it directly, with no pass of the loop (its self-pipe, its selector and the
    task's resumption cost more than everything else a lockstep step waits for).
    """

    __slots__ = ("_blocked", "_event", "_in_block", "_lock", "_loop", "_scheduled", "_thread",
                 "_until", "wakeups")

    def __init__(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        self._loop = loop or asyncio.get_running_loop()
        self._thread = threading.get_ident()
        self._event = asyncio.Event()
        self._lock = threading.Lock()
        self._scheduled = False
        self._until: Callable[[], bool] | None = None
        self._blocked = threading.Event()  # set by wake() while the thread is in block()
        self._in_block = False
        self.wakeups = 0

    def poke(self) -> None:
        """Something changed: wake the loop if what it waits for now holds."""
        until = self._until
        if until is None:
            return
        try:
            if not until():
                return
        except Exception:  # a predicate racing the loop's own update: let the loop decide
            _log.debug("wake predicate raised on a callback thread", exc_info=True)
        self.wake()

    def wake(self) -> None:
        """Wake the loop whatever it waits for (it re-checks its condition)."""
        if self._in_block:  # the loop's thread waits in block(): no pass of the loop needed
            self._blocked.set()
            return
        if threading.get_ident() == self._thread:
            self._event.set()
            return
        with self._lock:
            if self._scheduled:
                return
            self._scheduled = True
            self.wakeups += 1
        try:
            self._loop.call_soon_threadsafe(self._set)
        except RuntimeError:  # loop closed: nobody is waiting any more
            _log.debug("event loop closed; dropped a wake-up")

    def _set(self) -> None:
        with self._lock:
            self._scheduled = False
        self._event.set()

    def block(self, until: Callable[[], bool], timeout: float) -> bool:
        """On the loop's thread: wait until ``until()`` (re-checked on every wake-up) without
        yielding to the loop, at most ``timeout`` s. Returns whether it holds. Only for a
        loop that nothing else must run on meanwhile (a process that owns its loop, for
        waits far shorter than what its timers tolerate)."""
        deadline = time.monotonic() + timeout
        self._until = until
        blocked = self._blocked
        self._in_block = True
        try:
            while True:
                blocked.clear()
                if until():
                    return True
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                blocked.wait(left)
        finally:
            self._in_block = False
            self._until = None

    async def wait(self, until: Callable[[], bool], timeout: float | None = None) -> bool:
        """Wait until ``until()`` (re-checked on every wake-up), at most ``timeout`` s.
        Returns whether it holds."""
        deadline = None if timeout is None else self._loop.time() + timeout
        self._until = until
        try:
            while True:
                self._event.clear()
                if until():
                    return True
                if deadline is None:
                    await self._event.wait()
                    continue
                left = deadline - self._loop.time()
                if left <= 0:
                    return False
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._event.wait(), left)
        finally:
            self._until = None


def loop_dispatch(loop: asyncio.AbstractEventLoop) -> Dispatch:
    """A dispatch that runs each callback on ``loop`` (see :class:`LoopDispatch`)."""
    return LoopDispatch(loop)


class _Subscribable(Protocol):
    def subscribe(self, keyexpr: str, callback: Callable[[str, Message], None]) -> Subscription:
        ...


class MessageStream:
    """``async for key, msg in transport.stream(keyexpr)``; ``close()`` (or ``async with``)
    ends the subscription and the iteration. Safe whatever thread the transport calls back
    on."""

    def __init__(self, transport: _Subscribable, keyexpr: str, *, maxsize: int = 0) -> None:
        self._loop = asyncio.get_running_loop()
        self._queue: asyncio.Queue[tuple[str, Message] | None] = asyncio.Queue(maxsize)
        self._dropped = 0
        self._closed = False
        self._sub = transport.subscribe(keyexpr, self._on_message)

    @property
    def dropped(self) -> int:
        """Messages dropped because the queue was full (``maxsize`` > 0)."""
        return self._dropped

    def _put(self, item: tuple[str, Message] | None) -> None:
        try:
            self._queue.put_nowait(item)
        except asyncio.QueueFull:
            self._dropped += 1

    def _on_message(self, key: str, msg: Message) -> None:
        if self._closed:
            return
        with contextlib.suppress(RuntimeError):  # loop closed: nobody is listening any more
            self._loop.call_soon_threadsafe(self._put, (key, msg))

    def __aiter__(self) -> AsyncIterator[tuple[str, Message]]:
        return self

    async def __anext__(self) -> tuple[str, Message]:
        if self._closed and self._queue.empty():
            raise StopAsyncIteration
        item = await self._queue.get()
        if item is None:
            raise StopAsyncIteration
        return item

    async def get(self, timeout: float | None = None) -> tuple[str, Message]:
        """The next message; TimeoutError after ``timeout`` seconds."""
        async with asyncio.timeout(timeout):
            return await self.__anext__()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(TransportClosedError):
            self._sub.close()
        with contextlib.suppress(asyncio.QueueFull):  # a full queue ends via _closed anyway
            self._queue.put_nowait(None)

    async def __aenter__(self) -> MessageStream:
        return self

    async def __aexit__(self, *_exc: object) -> None:
        self.close()


async def in_thread(fn: Callable[..., _T], *args: Any) -> _T:
    """Run a blocking call (e.g. ZenohTransport.query) off the loop."""
    return await asyncio.to_thread(fn, *args)
