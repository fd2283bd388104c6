"""Time for the robot and plant processes: one clock interface, two implementations.

SimPy-style: the process loops are written against :class:`Clock`; the brain never knows
which one runs.

- :class:`LockstepClock`: virtual time. Step k starts when what it needs has arrived (the
  caller's ``ready`` predicate: a measurement of step k, every neighbour's raw y_hat of
  step k); nothing sleeps, so a run goes as fast as the slowest process allows.
- :class:`RealtimeClock`: wall clock times ``speed``. Step k starts at
  ``epoch + k dt / speed`` whatever has arrived; its lateness (how late the loop got there)
  is recorded for the bench and the status.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable
from typing import Protocol

import numpy as np


class Clock(Protocol):
    dt: float

    async def wait_step(self, k: int, ready: Callable[[], bool]) -> None: ...

    def notify(self) -> None:
        """Something arrived: re-check ``ready`` (lockstep)."""

    def lateness(self) -> tuple[float, float, float]:
        """(p50, p99, max) tick lateness in seconds (realtime; zeros in lockstep)."""


class LockstepClock:
    def __init__(self, dt: float) -> None:
        self.dt = dt
        self._event = asyncio.Event()

    def notify(self) -> None:
        self._event.set()

    async def wait_step(self, k: int, ready: Callable[[], bool]) -> None:
        while not ready():
            self._event.clear()
            if ready():
                return
            await self._event.wait()

    def lateness(self) -> tuple[float, float, float]:
        return (0.0, 0.0, 0.0)


class RealtimeClock:
    """``epoch``: wall time (``time.time()``) of step 0, shared by every process of a team."""

    def __init__(self, dt: float, epoch: float, speed: float = 1.0, keep: int = 10_000) -> None:
        self.dt = dt
        self.speed = speed
        loop = asyncio.get_running_loop()
        # Map the wall-clock epoch onto the loop's monotonic clock once.
        self._origin = loop.time() + (epoch - time.time())
        # The last ``keep`` lateness samples (a ring), and the worst of the whole run: the
        # percentiles cost O(keep) whenever asked, however long the run.
        self._late = np.zeros(keep)
        self._count = 0
        self._worst = 0.0
        self._loop = loop

    def notify(self) -> None:
        return None

    def target(self, k: int) -> float:
        return self._origin + k * self.dt / self.speed

    def sim_now(self) -> float:
        """Simulated time now (s since step 0)."""
        return (self._loop.time() - self._origin) * self.speed

    async def wait_step(self, k: int, ready: Callable[[], bool]) -> None:
        target = self.target(k)
        delay = target - self._loop.time()
        if delay > 0:
            await asyncio.sleep(delay)
        late = max(0.0, self._loop.time() - target)
        self._late[self._count % len(self._late)] = late
        self._count += 1
        self._worst = max(self._worst, late)

    def lateness(self) -> tuple[float, float, float]:
        """(p50, p99) over the last ``keep`` ticks, and the worst of the run (s)."""
        if not self._count:
            return (0.0, 0.0, 0.0)
        a = self._late[: min(self._count, len(self._late))]
        p50, p99 = np.percentile(a, (50, 99))
        return (float(p50), float(p99), self._worst)


async def wait_until(done: Callable[[], bool], wake: asyncio.Event, timeout: float) -> None:
    """Wait until ``done()`` (re-checked whenever ``wake`` is set), at most ``timeout`` s."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while not done():
        wake.clear()
        left = deadline - loop.time()
        if left <= 0:
            return
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(wake.wait(), left)
