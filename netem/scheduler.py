"""When delayed messages come out: one clock interface, a virtual and a wall-clock one.

Like SimPy's Environment / RealtimeEnvironment: the emulator is written against
:class:`Scheduler` only and does not know which one runs.
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
from collections.abc import Callable
from typing import Protocol, runtime_checkable

_EPS = 1e-9  # float slack: k * dt computed two ways must still count as the same step


@runtime_checkable
class Scheduler(Protocol):
    def now(self) -> float:
        """Current time (s) on the run's clock."""

    def call_at(self, t: float, fn: Callable[[], None], tie: tuple[int, ...] = ()) -> None:
        """Run ``fn`` at time ``t`` (as soon as possible if ``t`` is not in the future).
        ``tie`` orders events due at the same time before insertion order does, where the
        scheduler keeps an order at all (the virtual one)."""


class VirtualScheduler:
    """Virtual time, advanced only by :meth:`run_until`; events run in (time, tie,
    insertion) order, so a seeded run is reproducible bit for bit. The emulator's tie is
    the source robot, so equal-time deliveries do not depend on which of two processes'
    messages happened to arrive first."""

    def __init__(self, start: float = 0.0) -> None:
        self._now = start
        self._heap: list[tuple[float, tuple[int, ...], int, Callable[[], None]]] = []
        self._counter = itertools.count()

    def now(self) -> float:
        return self._now

    def call_at(self, t: float, fn: Callable[[], None], tie: tuple[int, ...] = ()) -> None:
        heapq.heappush(self._heap, (t, tie, next(self._counter), fn))

    def run_until(self, t: float) -> int:
        """Run every event due by ``t`` (events they schedule too), then set the clock to
        ``t``. Returns the number of events run."""
        ran = 0
        heap = self._heap
        while heap and heap[0][0] <= t + _EPS:
            when, _, _, fn = heapq.heappop(heap)
            self._now = max(self._now, when)
            fn()
            ran += 1
        self._now = max(self._now, t)
        return ran

    @property
    def pending(self) -> int:
        return len(self._heap)

    def next_time(self) -> float | None:
        return self._heap[0][0] if self._heap else None


class AsyncioScheduler:
    """Wall-clock time times ``speed`` (2.0: the run goes twice as fast as real time),
    on an asyncio loop. ``now()`` is 0 at construction unless ``start`` says otherwise.
    Must be used from the loop's thread (fdir.netem.aio hands zenoh callbacks over to it)."""

    def __init__(self, loop: asyncio.AbstractEventLoop | None = None, *, speed: float = 1.0,
                 start: float = 0.0) -> None:
        if not speed > 0:
            raise ValueError(f"speed = {speed!r}: must be > 0")
        self._loop = loop or asyncio.get_running_loop()
        self._speed = speed
        self._origin = self._loop.time() - start / speed

    def now(self) -> float:
        return (self._loop.time() - self._origin) * self._speed

    def call_at(self, t: float, fn: Callable[[], None], tie: tuple[int, ...] = ()) -> None:
        self._loop.call_at(self._origin + t / self._speed, fn)


def quantise(t: float, dt: float) -> float:
    """The first step time ``k * dt`` at or after ``t`` ("delays are whole steps")."""
    k = -int(-(t - _EPS) // dt)  # ceil without importing math for one call
    return k * dt
