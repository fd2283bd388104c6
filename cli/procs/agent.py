"""One robot as an OS process: an asyncio loop around its brain, over Zenoh.

Per step it reads its measurement and the latest y_hat of each neighbour (after link
emulation), steps the brain, sends its input to the plant and its y_hat to its neighbours.
Lockstep: step k waits for exactly what it needs (measurement k, every live neighbour's raw
y_hat of step k); realtime: it steps on its own timer with whatever has arrived.

It also closes a gap of the paper: a teammate whose process dies (its liveliness token
goes) is invisible to the residuals (only robot l corrects block l), so it is excluded as
if isolated at that instant.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from fdir.agents.brain import Brain, Isolation, Resize
from fdir.cli.launch import lifeline
from fdir.cli.procs.clock import Clock, LockstepClock, RealtimeClock, wait_until
from fdir.cli.procs.runspec import RunSpec
from fdir.cli.runners.exchange import Inbox
from fdir.cli.scenario.build import Streams, make_brain
from fdir.netem import keys
from fdir.netem.aio import loop_dispatch
from fdir.netem.commands import CommandGate, net_command_error
from fdir.netem.emulator import EmulatedTransport
from fdir.netem.errors import NetSpecError
from fdir.netem.scheduler import AsyncioScheduler, Scheduler, VirtualScheduler
from fdir.netem.wire import (
    Control,
    Event,
    Input,
    Limits,
    Measurement,
    Message,
    NetCommand,
    Report,
    Status,
    YHat,
)
from fdir.netem.zenoh_transport import Delivery, ZenohTransport
from numpy.typing import NDArray

_log = logging.getLogger("fdir.agent")
FloatArray = NDArray[np.float64]


@dataclass
class _Shared:
    """What the callbacks (on the loop thread) hand to the step loop."""

    meas: dict[int, FloatArray] = field(default_factory=dict)
    latest: FloatArray | None = None
    latest_step: int = -1
    start: Control | None = None
    stop: bool = False
    dead: dict[int, float] = field(default_factory=dict)  # robot -> wall time it vanished
    plant_alive: bool | None = None  # the plant's liveliness token (None: not seen yet)
    restart: Control | None = None  # a new start while holding: a new plant restarts the run


def open_transport(spec: RunSpec, loop: asyncio.AbstractEventLoop, name: str) -> ZenohTransport:
    sc = spec.scenario
    per_key = {}
    if spec.mode == "realtime":
        # A stale estimate is worth less than a fresh one: y_hat is best effort in real time.
        per_key[keys.all_robots(spec.team, keys.Channel.YHAT)] = Delivery.REALTIME
    return ZenohTransport.open(
        spec.zenoh,
        limits=Limits(max_robot=sc.team.robots, dim=sc.dim),
        dispatch=loop_dispatch(loop),
        delivery=Delivery.LOCKSTEP,
        per_key=per_key,
        name=name,
    )


class AgentProcess:
    def __init__(self, spec: RunSpec, robot: int) -> None:
        sc = spec.scenario
        if robot not in sc.ids:
            raise ValueError(f"--id {robot}: the team has robots 1..{sc.team.robots}")
        self.spec = spec
        self.robot = robot
        self.topology = sc.topology()
        self.neighbours = self.topology.neighbours(robot)
        self.thresholds = spec.resolved_thresholds()[robot]
        self.streams = Streams.from_seed(spec.seed)
        self.shared = _Shared()
        self.isolations: list[Isolation] = []
        self.resizes: list[Resize] = []
        self.seq = 0
        self.holding = False  # no trusted measurement: the brain does not step
        self._vanished: dict[int, float] = {}  # teammate -> when its token went (unconfirmed)
        self._connected_since: float | None = 0.0  # 0.0: connected from the start
        self.excluded_by: tuple[int, ...] = ()  # neighbours whose y_hat no longer has us
        self.restarts = 0
        self.gate = CommandGate(f"robot {robot}", _log)

    # ------------------------------------------------------------------ callbacks
    def _on_meas(self, _key: str, msg: Message) -> None:
        if isinstance(msg, Measurement):
            if self.spec.mode == "lockstep":
                self.shared.meas[msg.step] = msg.x_m
            if msg.step >= self.shared.latest_step:
                self.shared.latest, self.shared.latest_step = msg.x_m, msg.step
            self.clock_notify()

    def _on_control(self, _key: str, msg: Message) -> None:
        if isinstance(msg, Control):
            if msg.action == "start" and self.shared.start is None:
                self.shared.start = msg
            elif (msg.action == "start" and self.holding and self.shared.start is not None
                  and msg.epoch != self.shared.start.epoch):
                self.shared.restart = msg  # a plant is back and the team starts again
            elif msg.action == "stop":
                self.shared.stop = True
            self.clock_notify()

    def _on_plant(self, _key: str, alive: bool) -> None:
        self.shared.plant_alive = alive
        self.clock_notify()

    def _on_alive(self, key: str, alive: bool) -> None:
        rid = keys.robot_id(key)
        if rid is None or rid == self.robot:
            return
        if alive:
            self.shared.dead.pop(rid, None)
            self._vanished.pop(rid, None)
            self.clock_notify()
        elif rid not in self.shared.dead and rid not in self._vanished:
            # Not yet dead: every token vanishes at once when *our* link to the router goes
            # (a router restart). Confirmed once we are connected and it is still gone.
            self._vanished[rid] = time.time()
            asyncio.get_running_loop().call_later(LOSS_GRACE_S, self._confirm_losses)

    def _connected(self) -> bool:
        """Our session reaches a router (client) or a peer: liveliness losses are real."""
        try:
            info = self._transport.session.info
            return bool(info.routers_zid()) or bool(info.peers_zid())
        except Exception:  # a closed session: nothing is trusted any more
            return False

    def _confirm_losses(self) -> None:
        """A teammate whose token vanished is dead if it is still gone after the grace, while
        we have been connected for the grace too (else: look again later)."""
        if not self._vanished:
            return
        now = time.time()
        if not self._connected():
            self._connected_since = None
        elif self._connected_since is None:
            self._connected_since = now
        ok = self._connected_since is not None and now - self._connected_since >= LOSS_GRACE_S
        for rid, when in list(self._vanished.items()):
            if ok and now - when >= LOSS_GRACE_S:
                del self._vanished[rid]
                self.shared.dead.setdefault(rid, when)
        if self._vanished:
            asyncio.get_running_loop().call_later(LOSS_GRACE_S / 4, self._confirm_losses)
        self.clock_notify()

    def _on_net(self, key: str, msg: Message) -> None:
        """A link-emulation command: the checks of ``fdir net`` (robots of the team, edges),
        then applied; a refused one is counted and logged, nothing else."""
        if not isinstance(msg, NetCommand):
            return
        topo = self.topology
        why = net_command_error(msg, topo.ids, topo.edges)
        if why is None:
            try:
                self.emu.apply(msg.changes, msg.links, replace=msg.replace)
                return
            except (NetSpecError, ValueError, TypeError) as exc:
                why = str(exc)
        self.gate.refuse(key, why)

    def _stopping(self) -> bool:
        return self.shared.stop

    def clock_notify(self) -> None:
        clock = getattr(self, "clock", None)
        if clock is not None:
            clock.notify()
        self._wake.set()

    # ------------------------------------------------------------------ main
    async def run(self) -> None:
        spec, sc = self.spec, self.spec.scenario
        loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        team, i = spec.team, self.robot
        transport = open_transport(spec, loop, f"robot{i}")
        self._transport = transport
        lockstep = spec.mode == "lockstep"
        scheduler: Scheduler = (
            VirtualScheduler() if lockstep else AsyncioScheduler(loop, speed=spec.speed)
        )
        emu = EmulatedTransport(
            transport,
            team=team,
            robot=i,
            scheduler=scheduler,
            config=sc.network,
            seed=self.streams.net_seed,
            quantum=sc.dt if lockstep else None,
            clock="stamp" if lockstep else "arrival",
            listen_commands=False,  # self._on_net: checked against the team first
            sources=self.neighbours,
        )
        self.emu = emu
        inbox = Inbox()
        try:
            for j in self.neighbours:
                emu.subscribe(keys.yhat(team, j), inbox.put)
            emu.add_arrival_listener(lambda _src, _msg: self.clock_notify())
            transport.subscribe(keys.meas(team, i), self._on_meas)
            transport.subscribe(keys.control(team), self._on_control)
            transport.subscribe(keys.net_cmd(team), self._on_net)
            transport.subscribe_liveliness(keys.alive_all(team, "robot"), self._on_alive)
            transport.subscribe_liveliness(keys.alive(team, "plant", 0), self._on_plant)
            transport.declare_token(keys.alive(team, "robot", i))
            _log.info("robot %d ready (%s, team %s)", i, spec.mode, team)
            while self.shared.start is None and not self.shared.stop:
                self._wake.clear()
                await self._wake.wait()
            if self.shared.stop or self.shared.start is None:
                return
            start, excluded = self.shared.start, frozenset[int]()
            while True:
                if lockstep:
                    self.clock: Clock = LockstepClock(sc.dt)
                else:
                    self.clock = RealtimeClock(sc.dt, start.epoch, spec.speed)
                again = await self._loop(transport, emu, inbox, scheduler, excluded)
                if again is None or self._stopping():
                    break
                # A plant is back after the plant process died: the run starts again from
                # the scenario's start, with the members this robot still has.
                start, excluded = again
                self.restarts += 1
                self.shared.restart = None
                self.shared.latest, self.shared.latest_step = None, -1
                _log.warning("robot %d: a plant is back: starting again from the scenario's "
                             "start (restart %d), without robots %s", i, self.restarts,
                             sorted(excluded) or "none")
        finally:
            emu.close()
            transport.close()

    async def _first_measurement(self) -> FloatArray:
        while True:
            if self.spec.mode == "lockstep":
                if 0 in self.shared.meas:
                    return self.shared.meas[0]
            elif self.shared.latest is not None:
                return self.shared.latest
            if self.shared.stop:
                raise asyncio.CancelledError
            self._wake.clear()
            await self._wake.wait()

    async def _loop(
        self,
        transport: ZenohTransport,
        emu: EmulatedTransport,
        inbox: Inbox,
        scheduler: Scheduler,
        excluded: frozenset[int] = frozenset(),
    ) -> tuple[Control, frozenset[int]] | None:
        """Step until the run ends (None), or until a new start comes while the plant was
        gone: then that start and the robots excluded so far, to start again with."""
        spec, sc = self.spec, self.spec.scenario
        team, i, dt = spec.team, self.robot, sc.dt
        lockstep = spec.mode == "lockstep"
        steps = round(sc.duration / dt)
        forever = spec.until_stopped and not lockstep
        x0 = await self._first_measurement()
        topo = self.topology.without(excluded) if excluded else self.topology
        brain = make_brain(sc, topo, i, self.thresholds, x0)
        self.holding = False
        # Realtime: without a new measurement for this long the brain holds still (an input
        # computed from stale measurements is not trusted).
        stale_after = max(10, round(0.5 / dt))
        seen_step, unchanged = self.shared.latest_step, 0
        yhat_key, input_key = keys.yhat(team, i), keys.input_(team, i)
        status_key, event_key = keys.status(team, i), keys.event(team, i)
        transport.publish(yhat_key, self._yhat(brain, 0, 0.0))
        record = not forever
        phi_hat = np.zeros((steps if record else 0, sc.dim))
        status_every = 1.0 / spec.status_hz
        next_status = time.monotonic()
        meas = self.shared.meas
        dead_handled: set[int] = set()
        k = 0
        wall0, cpu0 = time.perf_counter(), time.process_time()
        while (forever or k < steps) and not self.shared.stop:

            def ready(k: int = k) -> bool:
                if self.shared.stop or self.shared.plant_alive is False:
                    return True
                if k not in meas:
                    return False
                waiting = [j for j in brain.neighbours if j not in self.shared.dead]
                return emu.has_step(k, waiting)

            await self.clock.wait_step(k, ready)
            if self._stopping():
                break
            t = k * dt
            if lockstep and self.shared.plant_alive is False and k not in meas:
                _log.error("robot %d: the plant is gone at t=%.2f; a lockstep run cannot go "
                           "on without it", i, t)
                self.shared.stop = True
                break
            if not self.excluded_by:
                self._check_excluded(inbox, t)
            if not lockstep:
                if self.shared.latest_step != seen_step:
                    seen_step, unchanged = self.shared.latest_step, 0
                else:
                    unchanged += 1
                lost = (self.shared.plant_alive is False or unchanged > stale_after
                        or bool(self.excluded_by))
                if lost != self.holding:
                    self.holding = lost
                    if lost:
                        why = ("the team excluded it" if self.excluded_by else
                               "the plant is gone (liveliness lost)"
                               if self.shared.plant_alive is False else
                               f"no measurement for {unchanged} ticks")
                        _log.warning("robot %d: %s at t=%.2f: holding still (no input "
                                     "without measurements)", i, why, t)
                        # The plant, if it still runs, must not drive on our last input.
                        transport.publish(input_key, Input(sender=i, seq=k, stamp=t, step=k,
                                                           u=np.zeros(sc.dim)))
                    else:
                        _log.warning("robot %d: measurements again at t=%.2f: going on", i, t)
                if self.holding:
                    if self.shared.restart is not None:
                        gone = set(self.topology.ids) - set(brain.members)
                        return self.shared.restart, frozenset(gone | set(brain.isolated))
                    now = time.monotonic()
                    if now >= next_status:
                        next_status = now + status_every
                        transport.publish(status_key,
                                          self._status(brain, emu, transport, k, t))
                    k += 1
                    continue
            if lockstep:
                assert isinstance(scheduler, VirtualScheduler)
                scheduler.run_until(t)
                x_m = meas.pop(k)
            else:
                assert self.shared.latest is not None
                x_m = self.shared.latest
            for rid, _when in list(self.shared.dead.items()):
                if rid not in dead_handled and rid in brain.members:
                    dead_handled.add(rid)
                    _log.warning(
                        "robot %d: robot %d went silent (liveliness lost) at t=%.2f", i, rid, t
                    )
                    brain.exclude(rid, t)
                    self.isolations.append(Isolation(i, rid, t))
                    self._event(transport, event_key, "isolate", rid, t, brain.members)
            res = brain.step(t, x_m, inbox.estimates)
            transport.publish(input_key, Input(sender=i, seq=k, stamp=t, step=k, u=res.u))
            transport.publish(yhat_key, self._yhat(brain, k + 1, t + dt))
            if record:
                phi_hat[k] = brain.phi_hat
            if brain.t_fault is not None and brain.t_fault == t:
                self._event(transport, event_key, "local_fault", i, t, brain.members)
            for iso in res.isolations:
                self.isolations.append(iso)
                _log.info("robot %d isolates robot %d at t=%.2f", i, iso.robot, iso.t)
                self._event(transport, event_key, "isolate", iso.robot, iso.t, brain.members)
            for rz in res.resizes:
                self.resizes.append(rz)
                # The brain no longer reads rz.removed; its y_hat still arrives (and is
                # counted), so the link counters do not depend on arrival timing.
                _log.info(
                    "robot %d drops robot %d at t=%.2f: members %s", i, rz.removed, rz.t, rz.members
                )
                self._event(transport, event_key, "resize", rz.removed, rz.t, rz.members)
            now = time.monotonic()
            if now >= next_status:
                next_status = now + status_every
                transport.publish(status_key, self._status(brain, emu, transport, k, t))
            k += 1
        t_end = k * dt
        if lockstep and not self._stopping():
            # The neighbours' last y_hat (of step ``steps``) still counts as an arrival, as in
            # the in-process run: wait for it, so the link counters do not depend on timing.
            def last_in(k: int = k) -> bool:
                waiting = [j for j in self.neighbours if j not in self.shared.dead]
                return self._stopping() or emu.has_step(k, waiting)

            await self.clock.wait_step(k, last_in)
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        _log.info(
            "robot %d: %d steps in %.2f s wall, %.2f s cpu (%.0f us cpu/step)",
            i,
            k,
            wall,
            cpu,
            1e6 * cpu / max(k, 1),
        )
        transport.publish(status_key, self._status(brain, emu, transport, k, t_end))
        if record:
            report = Report(
                sender=i,
                seq=0,
                stamp=t_end,
                steps=k,
                members=brain.members,
                isolations=tuple((d.robot, d.t) for d in self.isolations),
                resizes=tuple((r.removed, r.t) for r in self.resizes),
                phi_hat=phi_hat[:k],
                lateness=self.clock.lateness(),
                rejected=transport.rejected(),
                links={
                    f"{link}.{name}": int(v)
                    for link, stats in emu.counters_dict().items()
                    for name, v in stats.items()
                },
            )
            transport.publish(keys.report(team, i), report)
            # A report is large and the session's close does not wait for it to leave: stay
            # until the launcher, which has it then, says stop (or a minute has passed).
            await wait_until(lambda: self.shared.stop, self._wake, REPORT_GRACE_S)
        return None

    def _check_excluded(self, inbox: Inbox, t: float) -> None:
        """A robot whose teammates dropped it (it was isolated, or silent: stopped, crashed
        and restarted) learns it from their y_hat, whose members no longer hold it. It says
        so (log, status) and does not rejoin: fdir has no protocol to re-admit a member, so
        the team's decision stands; in real time it also holds still."""
        i = self.robot
        by = tuple(sorted(j for j, e in inbox.estimates.items()
                          if i not in e.members and j not in self.shared.dead))
        if not by:
            return
        self.excluded_by = by
        _log.warning("robot %d: excluded by the team at t=%.2f (robots %s no longer count it "
                     "as a member); rejoining is refused: a member the team excluded stays "
                     "out%s", i, t, ", ".join(map(str, by)),
                     "; holding still" if self.spec.mode == "realtime" else "")

    def _yhat(self, brain: Brain, step: int, stamp: float) -> YHat:
        self.seq += 1
        return YHat(
            sender=self.robot,
            seq=step,
            stamp=stamp,
            step=step,
            members=brain.members,
            y_hat=brain.y_hat,
        )

    def _event(
        self,
        transport: ZenohTransport,
        key: str,
        kind: Literal["isolate", "resize", "local_fault"],
        subject: int,
        t: float,
        members: tuple[int, ...],
    ) -> None:
        transport.publish(
            key,
            Event(
                sender=self.robot,
                seq=self.seq,
                stamp=t,
                kind=kind,
                subject=subject,
                t=t,
                members=members,
            ),
        )

    def _status(
        self, brain: Brain, emu: EmulatedTransport, transport: ZenohTransport, k: int, t: float
    ) -> Status:
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.nan_to_num(brain.residual_norms() / brain.threshold(t), nan=0.0, posinf=1e9)
        p50, p99, _ = self.clock.lateness()
        counters: dict[str, int | float | str | bool | None] = {
            "t": round(t, 4),
            "local_fault": brain.t_fault is not None,
            "lateness_p50_ms": round(p50 * 1e3, 3),
            "lateness_p99_ms": round(p99 * 1e3, 3),
            "ticks": k,
            "rejected": sum(transport.rejected().values()),
            "refused_commands": sum(self.gate.counts().values()),
            "plant_down": self.shared.plant_alive is False,
            "holding": self.holding,
            "restarts": self.restarts,
            "excluded": bool(self.excluded_by),
            "excluded_by": ",".join(map(str, self.excluded_by)),
        }
        for link, stats in emu.counters_dict().items():
            for name in ("sent", "delivered", "dropped", "seq_gaps", "duplicated", "reordered"):
                counters[f"{link}.{name}"] = stats.get(name, 0)
        return Status(
            sender=self.robot,
            seq=k,
            stamp=t,
            step=k,
            robot=self.robot,
            members=brain.members,
            isolated=tuple(sorted(brain.isolated)),
            ratio=np.asarray(ratio, dtype=np.float64),
            counters=counters,
        )


REPORT_GRACE_S = 60.0
# A teammate's liveliness token must stay gone this long, while we are connected, before it
# counts as dead (a router restart makes every token vanish at once for a moment).
LOSS_GRACE_S = 0.5


def _stop_on(sig: signal.Signals, task: asyncio.Task[None], who: str) -> None:
    """SIGTERM / SIGINT: say so (a launcher that died sends SIGTERM, see
    fdir.cli.launch.lifeline), then leave through the normal shutdown path."""
    gone = lifeline.parent_gone()
    _log.warning("%s: %s%s: stopping", who, sig.name,
                 " (the launcher that started it is gone)" if gone else "")
    task.cancel()


def main(spec: RunSpec, robot: int) -> int:
    """Entry point of ``fdir agent``: run until done, stopped, SIGTERM or SIGINT."""

    async def runner() -> None:
        loop = asyncio.get_running_loop()
        task = asyncio.current_task()
        assert task is not None
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError):
                loop.add_signal_handler(sig, _stop_on, sig, task, f"robot {robot}")
        await AgentProcess(spec, robot).run()

    with contextlib.suppress(asyncio.CancelledError, KeyboardInterrupt):
        asyncio.run(runner())
    return 0
