"""What the robot and plant processes share: their transport, control, liveliness, signals,
clock and the one way their loop is woken.

A process talks to the network only through the :class:`~fdir.netem.transport.Transport`
protocol (by default a Zenoh session; in tests a :class:`~fdir.netem.transport.MemoryBus`
participant), so a robot loop runs unchanged on the in-memory bus.

Threads: the Zenoh transport calls back on zenoh's threads (``dispatch=inline``), and every
callback here only stores what it brought and pokes the :class:`~fdir.netem.aio.Waker`. The
loop is woken only when what it waits for now holds: in real time a y_hat or a measurement
that overwrites its slot costs no wake-up; in lockstep a step costs one.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import time
from collections import Counter
from collections.abc import Callable

from fdir.cli.procs import lifeline
from fdir.cli.procs.runspec import Mode, RunSpec
from fdir.netem import keys
from fdir.netem.aio import Waker, in_thread, inline
from fdir.netem.clock import Clock, RealtimeClock
from fdir.netem.errors import TransportError
from fdir.netem.transport import Subscription, Transport
from fdir.netem.wire import Control, Limits, Message, ProcCommand, ProcInfo
from fdir.netem.zenoh_transport import Delivery, ZenohTransport

_log = logging.getLogger("fdir.procs")

# A report is large and a session's close does not wait for it to leave: a process that has
# published its report stays until the launcher, which has it then, says stop (or this long).
REPORT_GRACE_S = 60.0
# A teammate's liveliness token must stay gone this long, while this process is connected,
# before it counts as gone: a router restart makes every token vanish at once for a moment.
LOSS_GRACE_S = 0.5
# After this process's session (re)connects to a router, teammates reconnect on their own
# schedule (zenoh retries up to every 4 s): no token loss is confirmed for this long.
RECONNECT_GRACE_S = 5.0

# A process new to a team waits this long for a robot's token before asking whether the
# team runs already: at a team's first start nobody may be up yet (and nothing runs).
JOIN_WAIT_S = 1.0
QUERY_TIMEOUT_S = 2.0  # one query to the robots' process queryables

TransportFactory = Callable[[str], Transport]


DROP_WAIT_KEY = "transport/link/tx/queue/congestion_control/drop/wait_before_drop"
DROP_WAIT_US = 20_000  # a queue full for 20 ms means a dead link, not a busy machine


def zenoh_factory(spec: RunSpec) -> TransportFactory:
    """Open a process's Zenoh session. Lockstep: block, reliable (nothing is lost, a slow
    receiver slows the sender). Real time: y_hat best effort (a stale estimate is worth less
    than a fresh one), the end-of-run reports blocking (large, wanted whole), everything
    else reliable but never blocking: a host that lost its link must not stall its router,
    and through it everybody else, until its lease runs out."""
    sc = spec.scenario
    per_key = {}
    delivery = Delivery.LOCKSTEP
    zs = spec.zenoh
    if spec.mode is Mode.REALTIME:
        per_key[keys.all_robots(spec.team, keys.Channel.YHAT)] = Delivery.REALTIME
        per_key[keys.all_robots(spec.team, keys.Channel.REPORT)] = Delivery.LOCKSTEP
        per_key[keys.plant_report(spec.team)] = Delivery.LOCKSTEP
        delivery = Delivery.NONBLOCKING
        if DROP_WAIT_KEY not in zs.extra:
            # zenoh drops after 1 ms on a full queue, which loses messages whenever this
            # process's sending thread is briefly starved of CPU; routers keep the 1 ms.
            zs = zs.model_copy(update={"extra": {**zs.extra, DROP_WAIT_KEY: DROP_WAIT_US}})

    def open_(name: str) -> Transport:
        return ZenohTransport.open(
            zs,
            limits=Limits(max_robot=sc.team.robots, dim=sc.dim),
            dispatch=inline,  # callbacks only store and poke the Waker; see the module doc
            quick=True,
            delivery=delivery,
            per_key=per_key,
            name=name,
        )

    return open_


class ProcessBase:
    """One process of a team: subclasses fill :meth:`setup` (their subscriptions) and
    :meth:`body` (their loop, run once the team's ``start`` has come)."""

    name = "process"
    role = "robot"  # liveliness role of this process's token
    ident = 0
    # Set by run_process: this process's event loop is its own (an OS process), so its
    # realtime clock may sleep to each tick in the kernel (RealtimeClock block=True). Not
    # when several processes share one loop (tests on the in-memory bus).
    owns_loop = False

    def __init__(self, spec: RunSpec, transport: TransportFactory | None = None) -> None:
        self.spec = spec
        self.lockstep = spec.mode is Mode.LOCKSTEP
        self._factory = transport or zenoh_factory(spec)
        self.start: Control | None = None
        self.stop = False
        self.alive: set[int] = set()  # robots whose liveliness token is up
        self.gone: dict[int, float] = {}  # robot -> wall time its token went (seen alive first)
        self.restart: Control | None = None  # a new start while holding (a plant is back)
        self.holding = False  # (robots) not stepping: no trusted measurements
        self._vanished: dict[int, float] = {}  # token went, not yet confirmed (LOSS_GRACE_S)
        self._connected_since: float | None = 0.0  # 0.0: connected from the start
        self._links: tuple[str, ...] | None = None  # the routers (or peers) we reach
        self._loop: asyncio.AbstractEventLoop | None = None
        self._transport: Transport | None = None
        self._waker: Waker | None = None
        self._subs: list[Subscription] = []

    # ---- the one wake mechanism -------------------------------------------------------------

    @property
    def waker(self) -> Waker:
        assert self._waker is not None, "the waker exists once run() has started"
        return self._waker

    def stopping(self) -> bool:
        """Told to stop (a method: the loop reads it after every await)."""
        return self.stop

    def poke(self) -> None:
        """Something arrived (any thread): wake the loop if what it waits for holds now."""
        w = self._waker
        if w is not None:
            w.poke()

    # ---- callbacks (any thread: quick, store and poke) ----------------------------------------

    def _on_control(self, _key: str, msg: Message) -> None:
        if isinstance(msg, Control):
            if msg.action == "start" and self.start is None:
                self.start = msg
            elif (msg.action == "start" and self.holding and self.start is not None
                  and msg.epoch != self.start.epoch):
                self.restart = msg  # the team starts again (a plant is back)
            elif msg.action == "stop":
                self.stop = True
            self.poke()

    def _on_alive(self, key: str, alive: bool) -> None:
        rid = keys.robot_id(key)
        if rid is None or (self.role == "robot" and rid == self.ident):
            return
        if alive:
            if self.lockstep and rid in self.gone:
                # No rejoin in lockstep (each step waits for every live process, and this
                # one's steps are long past): it stays out, and leaves by itself.
                _log.warning("%s: robot %d is back, but a lockstep team cannot take it back",
                             self.name, rid)
                return
            self.alive.add(rid)
            self.gone.pop(rid, None)
            self._vanished.pop(rid, None)
        elif rid in self.alive:
            self.alive.discard(rid)
            # Not gone yet: confirmed once it stays gone while we are connected.
            self._vanished.setdefault(rid, time.time())
            loop = self._loop
            if loop is not None:
                loop.call_soon_threadsafe(loop.call_later, self.loss_grace(),
                                          self._confirm_losses)
        self.poke()

    def links(self) -> tuple[str, ...]:
        """The ids of the routers this process's transport reaches (or, without a router,
        its peers: :meth:`Transport.links`); empty: cut off. An in-memory bus always
        reaches everyone."""
        if self._transport is None:
            return ()
        try:
            return self._transport.links()
        except TransportError:  # a closed transport: nothing is confirmed any more
            return ()

    def _note_links(self, now: float) -> None:
        links = self.links()
        if not links:
            self._connected_since = None
        elif self._connected_since is None or links != self._links:
            self._connected_since = now  # (re)connected, maybe to a restarted router
        self._links = links or self._links

    def _watch_links(self) -> None:
        """(loop thread, every second) Notice a reconnection even when no token went."""
        self._note_links(time.time())
        if self._loop is not None and self._transport is not None:
            self._loop.call_later(1.0, self._watch_links)

    def _confirm_losses(self) -> None:
        """(loop thread) Teammates whose token stayed gone for the grace, while we have
        been connected for the grace too, are gone; the others are looked at again later."""
        if not self._vanished:
            return
        now = time.time()
        self._note_links(now)
        ok = (self._connected_since is not None
              and now - self._connected_since >= RECONNECT_GRACE_S)
        grace = self.loss_grace() - 0.005  # (the timer's clock is not time.time())
        for rid, when in list(self._vanished.items()):
            if ok and now - when >= grace and rid not in self.alive:
                del self._vanished[rid]
                self.gone.setdefault(rid, when)
                self.on_gone(rid)
        if self._vanished and self._loop is not None:
            self._loop.call_later(self.loss_grace() / 4, self._confirm_losses)
        self.poke()

    def loss_grace(self) -> float:
        """How long a teammate's token must stay gone, while this process is connected,
        before it counts as gone (:data:`LOSS_GRACE_S`; a robot shortens it while it sees
        the plant)."""
        return LOSS_GRACE_S

    def on_gone(self, robot: int) -> None:
        """A teammate's liveliness token went (called on the callback's thread)."""

    # ---- lifecycle ----------------------------------------------------------------------------

    def setup(self, transport: Transport) -> None:
        """Declare this process's subscriptions (before its token: ready means subscribed)."""

    def announce(self, transport: Transport) -> bool:
        """Before the start: publish something when :meth:`may_announce` holds (the plant
        starting a team that has no launcher). Returns whether it did."""
        return False

    def may_announce(self) -> bool:
        return False

    # Declare this process's liveliness token before :meth:`join_running` (robots: the
    # launcher waits for it), or after (the plant: robots holding since the plant went
    # resume when its token is back, so it comes once the bodies are where they were).
    token_before_join = True

    async def join_running(self, transport: Transport) -> Control | None:
        """Before waiting for the team's start: if the team is running already (this
        process was restarted), the start to take (the team's epoch) after restoring what
        this process needs; None: a team not started yet, wait for its start."""
        return None

    async def ask_robots(self, transport: Transport) -> dict[int, ProcInfo]:
        """Every robot's answer (but this one's) to ``ProcCommand(info)`` on its process
        queryable, once some robot's token is up (or after :data:`JOIN_WAIT_S`); empty when
        a start or stop came meanwhile."""
        await self.waker.wait(lambda: self.stop or self.start is not None or bool(self.alive),
                              JOIN_WAIT_S)
        if self.stop or self.start is not None or not self.alive:
            return {}
        replies, _errors = await in_thread(
            transport.query_all, keys.proc_all(self.spec.team, "robot"),
            ProcCommand(action="info"), QUERY_TIMEOUT_S)
        ids, me = set(self.spec.scenario.ids), self.ident if self.role == "robot" else 0
        return {m.robot: m for _key, m in replies
                if isinstance(m, ProcInfo) and m.robot in ids and m.robot != me}

    async def body(self, transport: Transport) -> None:
        raise NotImplementedError

    def teardown(self) -> None:
        """Release what :meth:`setup` made beyond subscriptions on ``transport``."""

    async def run(self) -> None:
        spec, sc = self.spec, self.spec.scenario
        loop = asyncio.get_running_loop()
        self._waker = Waker(loop)
        self._loop = loop
        self.clock: Clock = (
            Clock(sc.dt, block=self.owns_loop) if self.lockstep
            else RealtimeClock(sc.dt, speed=spec.speed, loop=loop, block=self.owns_loop)
        )
        transport = self._transport = self._factory(self.name)
        try:
            self._links = self.links()
            loop.call_later(1.0, self._watch_links)
            self.setup(transport)
            transport.subscribe(keys.control(spec.team), self._on_control)
            transport.subscribe_liveliness(keys.alive_all(spec.team, "robot"), self._on_alive)
            token = keys.alive(spec.team, self.role, self.ident)
            if self.token_before_join:
                transport.declare_token(token)
            # A process new to a team that is running already (restarted after a crash)
            # gets no start: it learns the team's epoch and state from its teammates.
            running = await self.join_running(transport)
            if self.stopping():
                return
            if not self.token_before_join:
                transport.declare_token(token)
            _log.info("%s ready (%s, team %s)", self.name, spec.mode.value, spec.team)
            if running is not None:
                self.start = running  # the team's epoch, whatever start came meanwhile
            elif not await self._wait_start(transport):
                return
            if self.stopping():
                return
            assert self.start is not None
            self.clock.start(self.start.epoch)
            await self.body(transport)
        finally:
            self.teardown()
            transport.close()

    async def _wait_start(self, transport: Transport) -> bool:
        while True:
            await self.waker.wait(lambda: self.start is not None or self.stop
                                  or self.may_announce())
            if self.stop:
                return False
            if self.start is not None:
                return True
            self.announce(transport)

    async def linger(self) -> None:
        """After the report: stay until told to stop (or :data:`REPORT_GRACE_S`)."""
        await self.waker.wait(lambda: self.stop, REPORT_GRACE_S)


def _stop_on(sig: signal.Signals, task: asyncio.Task[None], who: str) -> None:
    """SIGTERM / SIGINT: say so (a launcher that dies sends SIGTERM, see
    fdir.cli.procs.lifeline), then leave through the normal shutdown path."""
    _log.warning("%s: %s: stopping", who, sig.name)
    task.cancel()


def run_process(proc: ProcessBase) -> int:
    """Run ``proc`` until done, stopped, SIGTERM or SIGINT (the ``fdir agent/plant`` entry)."""

    async def runner() -> None:
        loop = asyncio.get_running_loop()
        task = asyncio.current_task()
        assert task is not None
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError):
                loop.add_signal_handler(sig, _stop_on, sig, task, proc.name)
        await proc.run()

    proc.owns_loop = True
    with contextlib.suppress(asyncio.CancelledError, KeyboardInterrupt):
        asyncio.run(runner())
    if lifeline.parent_gone():  # checked last: the kernel signals while the parent is dying
        _log.warning("%s: the launcher that started it is gone; exiting with it", proc.name)
    return 0


def team_epoch(infos: dict[int, ProcInfo]) -> float | None:
    """The epoch of a running team from its robots' answers (most of them agree; one that
    has not started says 0), or None if none has started. Only a robot that has stepped
    counts (``t`` > 0): at a team's first start the answer of a teammate that has just
    received the start may come before this process's own copy of it."""
    epochs = Counter(m.epoch for m in infos.values() if m.epoch > 0 and m.t > 0)
    return epochs.most_common(1)[0][0] if epochs else None
