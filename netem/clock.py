"""The run's clock: one interface, virtual time, and real time as a subclass.

As SimPy's ``Environment`` / ``RealtimeEnvironment``: everything (the link emulator, the robot
and plant loops) is written against :class:`Clock`; :class:`RealtimeClock` overrides only
what waiting and the reading of time mean.

- :class:`Clock`: virtual time. Events (``call_at``) run in (time, tie, insertion) order when
  the owner advances the clock (``run_until``), so a seeded run is reproducible bit for bit.
  Step k starts (``wait_step``) when what it needs has arrived: the caller's ``ready``
  predicate, re-checked whenever the :class:`~fdir.netem.aio.Waker` is poked. Nothing sleeps,
  so a lockstep run goes as fast as its slowest process.
- :class:`RealtimeClock`: wall-clock time times ``speed``, step 0 at a wall-clock ``epoch``
  shared by every process of a team. Step k starts at ``epoch + k dt / speed``, whatever has
  arrived; how late the loop got there is recorded (:meth:`Clock.lateness`). Due events run
  at the owner's next ``run_until`` (a robot: once per tick, so a delayed y_hat costs no
  wake-up of its own), or on a loop timer with ``timers=True``. A process that owns its
  event loop (``block=True``) sleeps to each tick in the kernel (``time.sleep``), then lets
  the loop run what came meanwhile: about a third of the CPU of an ``asyncio.sleep`` per
  tick here, and to the microsecond where the selector rounds its timeout up to the
  millisecond (``bench/bench_wakeup.py``).
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from fdir.netem.aio import Waker

# block=True sleeps outside the loop only this long at once: a longer wait (the team's start,
# a hold) keeps the loop free for its timers and callbacks.
BLOCK_MAX_S = 0.05
# ... and lets the loop have a pass at least this often (what only its selector sees: the
# signal wake-up fd, sockets) even when it shows no work due.
YIELD_EVERY_S = 0.1
_EPS = 1e-9  # float slack: k * dt computed two ways must still count as the same step


class Clock:
    """Virtual time, advanced only by :meth:`run_until`.

    The emulator's ``tie`` is the source robot, so equal-time deliveries do not depend on
    which of two processes' messages happened to arrive first. ``call_at`` may be called from
    any thread (zenoh's callbacks); everything else belongs to the owner's thread.
    ``block``: the caller owns its loop (as :class:`RealtimeClock`'s ``block``):
    :meth:`wait_step` waits in the kernel (:meth:`Waker.block`), giving the loop a pass
    when it has work, and at least every :data:`YIELD_EVERY_S`.
    """

    def __init__(self, dt: float = 0.0, start: float = 0.0, *, block: bool = False) -> None:
        self.dt = dt
        self.block = block
        self._next_yield = 0.0
        self._now = start
        self._heap: list[tuple[float, tuple[int, ...], int, Callable[[], None]]] = []
        self._counter = itertools.count()
        self._lock = threading.Lock()

    # ---- time and events -------------------------------------------------------------------

    def now(self) -> float:
        """Current time (s) on the run's clock."""
        return self._now

    def call_at(self, t: float, fn: Callable[[], None], tie: tuple[int, ...] = ()) -> None:
        """Run ``fn`` at time ``t`` (at the next advance if ``t`` is not in the future);
        ``tie`` orders events due at the same time before insertion order does."""
        with self._lock:
            heapq.heappush(self._heap, (t, tie, next(self._counter), fn))

    def run_until(self, t: float) -> int:
        """Run every event due by ``t`` (events they schedule too), then set the virtual
        time to ``t`` (never backwards). Returns the number of events run."""
        ran = 0
        heap, lock = self._heap, self._lock
        while True:
            with lock:
                if not heap or heap[0][0] > t + _EPS:
                    break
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

    # ---- steps -----------------------------------------------------------------------------

    def start(self, epoch: float) -> None:
        """The run starts: step 0 is at wall time ``epoch`` (only real time cares)."""

    def step_time(self, k: int) -> float:
        return k * self.dt

    async def wait_step(self, k: int, ready: Callable[[], bool], waker: Waker) -> None:
        """Wait until step ``k`` may start: here, until ``ready()``."""
        if not self.block:
            await waker.wait(ready)
            return
        loop = asyncio.get_running_loop()
        while not waker.block(ready, BLOCK_MAX_S):
            # A long wait (the team's start, a slow teammate): the loop's timers, signals
            # and callbacks get a pass between blocks.
            self._next_yield = loop.time() + YIELD_EVERY_S
            await asyncio.sleep(0)
        now = loop.time()
        if now >= self._next_yield or _loop_has_work(loop, now):
            self._next_yield = now + YIELD_EVERY_S
            await asyncio.sleep(0)

    def lateness(self) -> tuple[float, float, float]:
        """(p50, p99, max) tick lateness in seconds (zeros in virtual time)."""
        return (0.0, 0.0, 0.0)


class RealtimeClock(Clock):
    """Wall-clock time times ``speed`` (2.0: twice as fast as real time) on ``loop``.

    ``now()`` is 0 at construction until :meth:`start` maps step 0 onto a wall-clock
    ``epoch`` (``time.time()``). ``timers``: run each event on a loop timer when it is due
    (the events must then be scheduled from the loop's thread); otherwise only the owner's
    ``run_until`` runs them. ``keep``: lateness samples kept for the percentiles.
    ``block``: the caller owns ``loop`` (nothing else runs on it that must not wait up to
    :data:`BLOCK_MAX_S`): :meth:`wait_step` sleeps in ``time.sleep`` and then yields to the
    loop once, instead of a loop timer (three passes of the loop per tick).
    """

    def __init__(self, dt: float = 0.0, *, speed: float = 1.0,
                 loop: asyncio.AbstractEventLoop | None = None, timers: bool = False,
                 keep: int = 10_000, block: bool = False) -> None:
        if not speed > 0:
            raise ValueError(f"speed = {speed!r}: must be > 0")
        super().__init__(dt)
        self._loop = loop or asyncio.get_running_loop()
        self.speed = speed
        self._origin = self._loop.time()
        self._timers = timers
        self.block = block
        self._next_yield = 0.0
        # The last ``keep`` lateness samples (a ring) and the worst of the run: percentiles
        # cost O(keep) whenever asked, however long the run.
        self._late = np.zeros(keep)
        self._count = 0
        self._worst = 0.0

    def now(self) -> float:
        return (self._loop.time() - self._origin) * self.speed

    def start(self, epoch: float) -> None:
        self._origin = self._loop.time() + (epoch - time.time())

    def target(self, k: int) -> float:
        """The loop time (``loop.time()``) at which step ``k`` is due."""
        return self._origin + k * self.dt / self.speed

    def call_at(self, t: float, fn: Callable[[], None], tie: tuple[int, ...] = ()) -> None:
        super().call_at(t, fn, tie)
        if self._timers:
            self._loop.call_at(self._origin + t / self.speed, self._run_due)

    def _run_due(self) -> None:
        self.run_until(self.now())

    async def wait_step(self, k: int, ready: Callable[[], bool], waker: Waker) -> None:
        """Sleep until step ``k`` is due (``ready`` is not waited for); record the lateness."""
        loop = self._loop
        target = self.target(k)
        delay = target - loop.time()
        if self.block and delay <= BLOCK_MAX_S:
            # The thread sleeps in the kernel (the GIL released: zenoh's threads run
            # meanwhile); then the loop gets one pass if it has work (callbacks handed to
            # it, a timer due) or has not had one for YIELD_EVERY_S (signals, I/O), also
            # on a late tick. A pass costs about as much as the sleep itself here, so not
            # every tick.
            if delay > 0:
                time.sleep(delay)
            now = loop.time()
            if now >= self._next_yield or _loop_has_work(loop, now):
                self._next_yield = now + YIELD_EVERY_S
                await asyncio.sleep(0)
        elif delay > 0:
            await asyncio.sleep(delay)
        late = loop.time() - target
        if late < 0.0:
            late = 0.0
        self._late[self._count % len(self._late)] = late
        self._count += 1
        if late > self._worst:
            self._worst = late

    def lateness(self) -> tuple[float, float, float]:
        """(p50, p99) over the last ``keep`` ticks, and the worst of the run (s)."""
        if not self._count:
            return (0.0, 0.0, 0.0)
        a = self._late[: min(self._count, len(self._late))]
        p50, p99 = _percentiles(a, (50.0, 99.0))
        return (p50, p99, self._worst)


def _loop_has_work(loop: asyncio.AbstractEventLoop, now: float) -> bool:
    """Whether ``loop`` has callbacks ready (``call_soon``, ``call_soon_threadsafe``) or a
    timer due. Read from CPython's event loop; any other loop is assumed to have work."""
    ready = getattr(loop, "_ready", None)
    scheduled = getattr(loop, "_scheduled", None)
    if ready is None or scheduled is None:
        return True
    return bool(ready) or bool(scheduled and scheduled[0].when() <= now)


def _percentiles(a: NDArray[np.float64], qs: tuple[float, ...]) -> list[float]:
    """``np.percentile(a, qs)`` (linear interpolation) from one ``np.partition``: the same
    numbers, at a hundredth of the cost on 10,000 samples (asked for at every Status)."""
    n = len(a)
    pos = [q / 100.0 * (n - 1) for q in qs]
    idx = sorted({int(p) for p in pos} | {min(int(p) + 1, n - 1) for p in pos})
    part = np.partition(a, idx)
    out = []
    for p in pos:
        lo = int(p)
        hi = min(lo + 1, n - 1)
        frac = p - lo
        out.append(float(part[lo] + (part[hi] - part[lo]) * frac))
    return out


def quantise(t: float, dt: float) -> float:
    """The first step time ``k * dt`` at or after ``t`` ("delays are whole steps")."""
    k = -int(-(t - _EPS) // dt)  # ceil without importing math for one call
    return k * dt
