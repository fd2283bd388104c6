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
import logging
import time
from typing import Literal

import numpy as np
from fdir.agents.brain import Brain, Isolation, Resize
from fdir.cli.procs.base import ProcessBase, TransportFactory, run_process
from fdir.cli.procs.runspec import RunSpec
from fdir.cli.runners.exchange import Inbox
from fdir.cli.scenario.build import Streams, make_brain
from fdir.netem import keys
from fdir.netem.commands import CommandGate, net_command_error
from fdir.netem.emulator import EmulatedTransport
from fdir.netem.errors import NetSpecError
from fdir.netem.transport import Mailbox, Transport
from fdir.netem.wire import (
    Control,
    Event,
    Input,
    Measurement,
    Message,
    NetCommand,
    Report,
    Status,
    YHat,
    trusted_yhat,
)
from numpy.typing import NDArray

_log = logging.getLogger("fdir.agent")
FloatArray = NDArray[np.float64]


class AgentProcess(ProcessBase):
    role = "robot"

    def __init__(self, spec: RunSpec, robot: int,
                 transport: TransportFactory | None = None) -> None:
        super().__init__(spec, transport)
        sc = spec.scenario
        if robot not in sc.ids:
            raise ValueError(f"--id {robot}: the team has robots 1..{sc.team.robots}")
        self.robot = self.ident = robot
        self.name = f"robot{robot}"
        self.topology = sc.topology()
        self.neighbours = self.topology.neighbours(robot)
        self.thresholds = spec.resolved_thresholds()[robot]
        self.streams = Streams.from_seed(spec.seed)
        self.meas: dict[int, FloatArray] = {}  # lockstep: step -> measurement
        self.latest: FloatArray | None = None  # realtime: the newest measurement
        self.latest_step = -1
        self.inbox = Inbox()
        self.isolations: list[Isolation] = []
        self.resizes: list[Resize] = []
        self.seq = 0
        self._emu: EmulatedTransport | None = None
        self.gate = CommandGate(f"robot {robot}", _log)
        self.plant_alive: bool | None = None  # the plant's liveliness token (None: not seen)
        self.excluded_by: tuple[int, ...] = ()  # neighbours whose y_hat no longer has us
        self.restarts = 0  # times the team started again after the plant was gone
        self._plant_wait: int | None = None  # holding since the plant went at this step
        self._meas_box: Mailbox | None = None  # realtime: the newest measurement, read per tick

    # ------------------------------------------------------------------ callbacks
    def _on_meas(self, _key: str, msg: Message) -> None:
        if isinstance(msg, Measurement):
            if self.lockstep:
                self.meas[msg.step] = msg.x_m
            if msg.step >= self.latest_step:
                self.latest, self.latest_step = msg.x_m, msg.step
            self.poke()

    def _on_arrival(self, _src: int, _msg: Message) -> None:
        self.poke()

    def _on_plant(self, _key: str, alive: bool) -> None:
        self.plant_alive = alive
        self.poke()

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

    def _take_meas(self) -> None:
        assert self._meas_box is not None
        for _key, msg in self._meas_box.drain():
            if isinstance(msg, Measurement) and msg.step >= self.latest_step:
                self.latest, self.latest_step = msg.x_m, msg.step

    @property
    def emu(self) -> EmulatedTransport:
        assert self._emu is not None
        return self._emu

    # ------------------------------------------------------------------ lifecycle
    def setup(self, transport: Transport) -> None:
        spec, sc, i = self.spec, self.spec.scenario, self.robot
        lockstep = self.lockstep
        # The emulator shares the process's transport (close() is ours, in teardown).
        self._emu = emu = EmulatedTransport(
            transport,
            team=spec.team,
            robot=i,
            scheduler=self.clock,
            config=sc.network,
            seed=self.streams.net_seed,
            quantum=sc.dt if lockstep else None,
            clock="stamp" if lockstep else "arrival",
            listen_commands=False,  # self._on_net: checked against the team first
            sources=self.neighbours,
            # Realtime: nobody waits for an arrival, so none wakes anything; the loop reads
            # what came once per tick (pump, drain).
            poll=not lockstep,
        )
        for j in self.neighbours:
            emu.subscribe(keys.yhat(spec.team, j), self.inbox.put)
        transport.subscribe(keys.net_cmd(spec.team), self._on_net)
        transport.subscribe_liveliness(keys.alive(spec.team, "plant", 0), self._on_plant)
        if lockstep:
            emu.add_arrival_listener(self._on_arrival)
            transport.subscribe(keys.meas(spec.team, i), self._on_meas)
        else:
            self._meas_box = transport.mailbox(keys.meas(spec.team, i), 1)

    def teardown(self) -> None:
        if self._emu is not None:
            self._emu.close()

    def _waiting(self, brain_neighbours: tuple[int, ...] | list[int]) -> list[int]:
        gone = self.gone
        return [j for j in brain_neighbours if j not in gone]

    async def _first_measurement(self) -> FloatArray | None:
        if self.lockstep:
            await self.waker.wait(lambda: 0 in self.meas or self.stop)
            return None if self.stop else self.meas[0]
        # Realtime: the plant's first measurement comes at its first tick; look for it at a
        # tenth of a tick (the loop's own timer: nothing else wakes it in realtime).
        pause = self.spec.scenario.dt / self.spec.speed / 10
        while True:
            self._take_meas()
            if self.latest is not None or self.stopping():
                return None if self.stopping() else self.latest
            await asyncio.sleep(pause)

    async def body(self, transport: Transport) -> None:
        excluded: frozenset[int] = frozenset()
        while True:
            again = await self._run(transport, excluded)
            if again is None or self.stopping():
                return
            # The plant process died and a plant is back: the team starts again from the
            # scenario's start, with the members this robot still has.
            start, excluded = again
            self.restarts += 1
            self.restart = None
            self.start = start
            if self._meas_box is not None:
                self._meas_box.drain()  # the old plant's last measurement: not the new one's
            self.latest, self.latest_step = None, -1
            self.clock.start(start.epoch)
            _log.warning("robot %d: a plant is back: starting again from the scenario's start "
                         "(restart %d), without robots %s", self.robot, self.restarts,
                         sorted(excluded) or "none")

    async def _run(self, transport: Transport, excluded: frozenset[int]
                   ) -> tuple[Control, frozenset[int]] | None:
        """Step until the run ends (None), or until a new start comes while the plant was
        gone: then that start and the robots excluded so far, to start again with."""
        spec, sc = self.spec, self.spec.scenario
        team, i, dt = spec.team, self.robot, sc.dt
        lockstep, clock, emu = self.lockstep, self.clock, self.emu
        steps = round(sc.duration / dt)
        forever = spec.until_stopped and not lockstep
        x0 = await self._first_measurement()
        if x0 is None:
            return None
        topo = self.topology.without(excluded) if excluded else self.topology
        brain = make_brain(sc, topo, i, self.thresholds, x0)
        self.holding = False
        self._plant_wait = None
        yhat_key, input_key = keys.yhat(team, i), keys.input_(team, i)
        status_key, event_key = keys.status(team, i), keys.event(team, i)
        transport.publish(yhat_key, self._yhat(brain, 0, 0.0))
        record = not forever
        phi_hat = np.zeros((steps if record else 0, sc.dim))
        status_every = 1.0 / spec.status_hz
        next_status = time.monotonic()
        meas, estimates = self.meas, self.inbox.estimates
        dead_handled: set[int] = set()
        k = 0
        wall0, cpu0 = time.perf_counter(), time.process_time()
        while (forever or k < steps) and not self.stop:

            def ready(k: int = k) -> bool:
                return self.stop or self.plant_alive is False or (
                    k in meas and emu.has_step(k, self._waiting(brain.neighbours)))

            await clock.wait_step(k, ready, self.waker)
            if self.stopping():
                break
            t = k * dt
            if not lockstep:
                emu.pump()
            clock.run_until(t)
            if lockstep and self.plant_alive is False and k not in meas:
                _log.error("robot %d: the plant is gone at t=%.2f; a lockstep run cannot go "
                           "on without it", i, t)
                self.stop = True
                break
            if not self.excluded_by:
                self._check_excluded(t)
            if not lockstep:
                # No input is trusted without measurements: with the plant gone (or this
                # robot excluded) the brain holds still. A plant that is merely late is
                # not a reason: the robot steps on the newest measurement, as always.
                # After the plant went, only the same plant's measurements carrying on (a
                # router restart) end the hold; a new plant restarts the team instead.
                if self.holding:
                    self._take_meas()
                lost = (self.plant_alive is False or self._waiting_for_plant()
                        or bool(self.excluded_by))
                if lost != self.holding:
                    self._hold(transport, lost, k, t)
                if self.holding:
                    if self.restart is not None:
                        gone = set(self.topology.ids) - set(brain.members)
                        return self.restart, frozenset(gone | set(brain.isolated))
                    now = time.monotonic()
                    if now >= next_status:
                        next_status = now + status_every
                        transport.publish(status_key, self._status(brain, transport, k, t))
                    k += 1
                    continue
            if lockstep:
                x_m = meas.pop(k)
                received = estimates
            else:
                self._take_meas()
                assert self.latest is not None
                x_m = self.latest
                received = estimates
            if self.gone:
                for rid in list(self.gone):
                    if rid not in dead_handled and rid in brain.members:
                        dead_handled.add(rid)
                        _log.warning(
                            "robot %d: robot %d went silent (liveliness lost) at t=%.2f",
                            i, rid, t,
                        )
                        brain.exclude(rid, t)
                        self.isolations.append(Isolation(i, rid, t))
                        self._event(transport, event_key, "isolate", rid, t, brain.members)
            res = brain.step(t, x_m, received)
            # Our own values: built without pydantic's validation (the receiver validates).
            transport.publish(input_key, Input.model_construct(sender=i, seq=k, stamp=t,
                                                               step=k, u=res.u))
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
                transport.publish(status_key, self._status(brain, transport, k, t))
            k += 1
        t_end = k * dt
        if lockstep and not self.stopping():
            # The neighbours' last y_hat (of step ``steps``) still counts as an arrival, as in
            # the in-process run: wait for it, so the link counters do not depend on timing.
            def last_in(k: int = k) -> bool:
                return self.stop or emu.has_step(k, self._waiting(self.neighbours))

            await clock.wait_step(k, last_in, self.waker)
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        _log.info(
            "robot %d: %d steps in %.2f s wall, %.2f s cpu (%.0f us cpu/step)",
            i,
            k,
            wall,
            cpu,
            1e6 * cpu / max(k, 1),
        )
        transport.publish(status_key, self._status(brain, transport, k, t_end))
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
                lateness=clock.lateness(),
                rejected=transport.rejected(),
                links={
                    f"{link}.{name}": int(v)
                    for link, stats in emu.counters_dict().items()
                    for name, v in stats.items()
                },
            )
            transport.publish(keys.report(team, i), report)
            await self.linger()
        return None

    def _waiting_for_plant(self) -> bool:
        """Held since the plant went, and no newer measurement of that plant since."""
        return self._plant_wait is not None and self.latest_step <= self._plant_wait

    def _hold(self, transport: Transport, hold: bool, k: int, t: float) -> None:
        """Start or end holding still (real time): no brain step, a zero input, said so."""
        self.holding = hold
        i = self.robot
        self._plant_wait = (self.latest_step if hold and self.plant_alive is False
                            else None)
        if not hold:
            _log.warning("robot %d: measurements again at t=%.2f: going on", i, t)
            return
        why = ("the team excluded it" if self.excluded_by else
               "the plant is gone (liveliness lost)")
        _log.warning("robot %d: %s at t=%.2f: holding still (no input it can trust)", i, why, t)
        # A plant that still runs must not drive on our last input.
        transport.publish(keys.input_(self.spec.team, i),
                          Input(sender=i, seq=k, stamp=t, step=k, u=np.zeros(self.spec.scenario.dim)))

    def _check_excluded(self, t: float) -> None:
        """A robot whose teammates dropped it (it was isolated, or silent: stopped, crashed
        and restarted) learns it from their y_hat, whose members no longer hold it. It says
        so (log, status) and does not rejoin: fdir has no protocol to re-admit a member, so
        the team's decision stands; in real time it also holds still."""
        i = self.robot
        by = tuple(sorted(j for j, e in dict(self.inbox.estimates).items()
                          if i not in e.members and j not in self.gone))
        if not by:
            return
        self.excluded_by = by
        _log.warning("robot %d: excluded by the team at t=%.2f (robots %s no longer count it "
                     "as a member); rejoining is refused: a member the team excluded stays "
                     "out%s", i, t, ", ".join(map(str, by)),
                     "" if self.lockstep else "; holding still")
    def _yhat(self, brain: Brain, step: int, stamp: float) -> YHat:
        self.seq += 1
        return trusted_yhat(self.robot, step, stamp, step, brain.members, brain.y_hat)

    def _event(
        self,
        transport: Transport,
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

    def _status(self, brain: Brain, transport: Transport, k: int, t: float) -> Status:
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
            "plant_down": self.plant_alive is False,
            "holding": self.holding,
            "restarts": self.restarts,
            "excluded": bool(self.excluded_by),
            "excluded_by": ",".join(map(str, self.excluded_by)),
        }
        for link, stats in self.emu.counters_dict().items():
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
            isolations=tuple((d.robot, d.t) for d in self.isolations),
            resizes=tuple((r.removed, r.t) for r in self.resizes),
        )


def main(spec: RunSpec, robot: int) -> int:
    """Entry point of ``fdir agent``: run until done, stopped, SIGTERM or SIGINT."""
    return run_process(AgentProcess(spec, robot))
