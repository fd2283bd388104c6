"""The one place where zenoh's threads hand work to asyncio (``call_soon_threadsafe``).

zenoh-python calls back on its own threads; those callbacks must not block and must not call
zenoh. :func:`loop_dispatch` gives a transport a ``dispatch`` function that queues each
callback onto the event loop, so everything above the transport runs on the loop thread.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator, Callable
from typing import TYPE_CHECKING, Any, Protocol, TypeVar

from netem.errors import TransportClosedError

if TYPE_CHECKING:
    from netem.transport import Subscription
    from netem.wire import Message

Dispatch = Callable[[Callable[[], None]], None]
_T = TypeVar("_T")
_log = logging.getLogger(__name__)


def inline(fn: Callable[[], None]) -> None:
    """The default dispatch: run the callback right here, on the calling thread."""
    fn()


def loop_dispatch(loop: asyncio.AbstractEventLoop) -> Dispatch:
    """A dispatch that runs each callback on ``loop``; once the loop is closed, callbacks
    are dropped (a process shutting down must not crash zenoh's threads)."""

    def dispatch(fn: Callable[[], None]) -> None:
        try:
            loop.call_soon_threadsafe(fn)
        except RuntimeError:  # loop closed
            _log.debug("event loop closed; dropped a callback")

    return dispatch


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
