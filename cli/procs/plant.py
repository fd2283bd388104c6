"""The plant as an OS process: integrates (1) for every robot, applies faults, measures (3).

Lockstep: publish the measurements of step k, wait for the input of step k of every live
robot, integrate to step k + 1 (exactly the in-process runner's order, so a lockstep run is
bit-for-bit the in-process one). Realtime: on its own timer, integrate with the latest
input of each robot (zero-order hold) and publish the measurements.

Faults are injected live through a Zenoh queryable (``fdir inject``): each command is
validated and acknowledged; a bad one gets ``ok = False`` and a message, nothing else.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import time

import numpy as np
from fdir.cli.procs.agent import REPORT_GRACE_S, _stop_on, open_transport
from fdir.cli.procs.clock import Clock, LockstepClock, RealtimeClock, wait_until
from fdir.cli.procs.runspec import RunSpec
from fdir.cli.scenario.build import Streams, initial_positions
from fdir.netem import keys
from fdir.netem.commands import CommandGate, fault_command_spec
from fdir.netem.wire import (
    Control,
    FaultAck,
    FaultCommand,
    Input,
    Measurement,
    Message,
    PlantReport,
    Truth,
)
from fdir.netem.zenoh_transport import ZenohTransport
from fdir.plant.dynamics import Plant
from fdir.plant.faults import FaultError
from numpy.typing import NDArray

_log = logging.getLogger("fdir.plant")
FloatArray = NDArray[np.float64]


class PlantProcess:
    def __init__(self, spec: RunSpec) -> None:
        self.spec = spec
        sc = spec.scenario
        self.ids = sc.ids
        self.row = {r: p for p, r in enumerate(self.ids)}
        streams = Streams.from_seed(spec.seed)
        self.plant = Plant(
            self.ids,
            initial_positions(sc, streams.start),
            sc.noise.sigma,
            streams.noise,
            sc.faults,
            sc.speed_limit,
        )
        self.inputs: dict[int, dict[int, FloatArray]] = {}
        self.u = np.zeros((len(self.ids), sc.dim))
        self.start: Control | None = None
        self.stop = False
        self.alive: set[int] = set()
        self.ever_alive: set[int] = set()
        self.t = 0.0
        self._wake: asyncio.Event | None = None
        self.clock: Clock | None = None
        self.gate = CommandGate("plant", _log)

    def _notify(self) -> None:
        if self.clock is not None:
            self.clock.notify()
        if self._wake is not None:
            self._wake.set()

    def _on_input(self, _key: str, msg: Message) -> None:
        if isinstance(msg, Input) and msg.sender in self.row:
            if self.spec.mode == "lockstep":
                self.inputs.setdefault(msg.step, {})[msg.sender] = msg.u
            else:
                self.u[self.row[msg.sender]] = msg.u
            self._notify()

    def _on_control(self, _key: str, msg: Message) -> None:
        if isinstance(msg, Control):
            if msg.action == "start" and self.start is None:
                self.start = msg
            elif msg.action == "stop":
                self.stop = True
            self._notify()

    def _on_alive(self, key: str, alive: bool) -> None:
        rid = keys.robot_id(key)
        if rid is None or rid not in self.row:
            return
        if alive:
            self.alive.add(rid)
            self.ever_alive.add(rid)
        else:
            self.alive.discard(rid)
            # A dead robot does not drive on its last input: its body stops.
            self.u[self.row[rid]] = 0.0
            _log.warning("robot %d went away at t=%.2f: its body stops", rid, self.t)
        self._notify()

    def _on_fault(self, key: str, msg: Message) -> Message:
        """A fault command from the network: the same checks as ``fdir inject``; a refused
        one is answered ok=False with the reason, counted and logged."""
        if not isinstance(msg, FaultCommand):
            text = f"expected a FaultCommand, got {type(msg).__name__}"
            self.gate.refuse(key, text)
            return FaultAck(ok=False, message=text)
        try:
            if msg.action == "clear":
                if msg.robot not in self.row:
                    raise FaultError(f"robot {msg.robot}: the team has robots "
                                     f"{self.ids[0]}..{self.ids[-1]}")
                n = self.plant.clear(msg.robot, self.t)
                text = f"robot {msg.robot}: {n} fault(s) ended at t={self.t:.2f} s"
            else:
                fault = fault_command_spec(msg, self.ids, self.spec.scenario.dim, self.t)
                self.plant.inject(fault)
                text = f"injected {fault.label} (now t={self.t:.2f} s)"
        except (FaultError, ValueError, TypeError) as exc:
            self.gate.refuse(key, str(exc))
            return FaultAck(ok=False, message=str(exc)[:4000])
        _log.info(text)
        return FaultAck(ok=True, message=text)

    async def run(self) -> None:
        spec, sc = self.spec, self.spec.scenario
        loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        team = spec.team
        transport = open_transport(spec, loop, "plant")
        try:
            transport.subscribe(keys.all_robots(team, keys.Channel.INPUT), self._on_input)
            transport.subscribe(keys.control(team), self._on_control)
            transport.subscribe_liveliness(keys.alive_all(team, "robot"), self._on_alive)
            transport.declare_queryable(keys.fault(team), self._on_fault)
            transport.declare_token(keys.alive(team, "plant", 0))
            _log.info("plant ready (%s, team %s, %d robots)", spec.mode, team, len(self.ids))
            announced = False
            while self.start is None and not self.stop:
                if spec.autostart and not announced and self.alive >= set(self.ids):
                    # No launcher: every robot is up, so the plant starts the team.
                    announced = True
                    _log.info("every robot is up: starting the team")
                    transport.publish(keys.control(team),
                                      Control(action="start", epoch=time.time() + 0.5))
                self._wake.clear()
                await self._wake.wait()
            if self.stop or self.start is None:
                return
            if spec.mode == "lockstep":
                self.clock = LockstepClock(sc.dt)
                await self._lockstep(transport)
            else:
                self.clock = RealtimeClock(sc.dt, self.start.epoch, spec.speed)
                await self._realtime(transport)
        finally:
            transport.close()

    def _publish_meas(self, transport: ZenohTransport, k: int, xm: FloatArray) -> None:
        team, t = self.spec.team, k * self.spec.scenario.dt
        for p, r in enumerate(self.ids):
            transport.publish(
                keys.meas(team, r), Measurement(seq=k, stamp=t, step=k, robot=r, x_m=xm[p])
            )

    def _truth(self, transport: ZenohTransport, k: int) -> None:
        transport.publish(
            keys.truth(self.spec.team),
            Truth(seq=k, stamp=self.t, step=k, ids=self.ids, x=self.plant.x, phi=self.plant.phi),
        )

    async def _lockstep(self, transport: ZenohTransport) -> None:
        sc = self.spec.scenario
        dt, n = sc.dt, len(self.ids)
        steps = round(sc.duration / dt)
        xs = np.empty((steps + 1, n * sc.dim))
        phis = np.empty((steps, n * sc.dim))
        xs[0] = self.plant.x.ravel()
        self._publish_meas(transport, 0, self.plant.measure(0.0))
        u = np.zeros((n, sc.dim))
        truth_every = 1.0 / self.spec.truth_hz
        next_truth = time.monotonic()
        assert self.clock is not None
        for k in range(steps):
            self.t = k * dt

            def ready(k: int = k) -> bool:
                got = self.inputs.get(k, {})
                # Wait for every robot but those seen alive that have since gone away.
                return self.stop or all(
                    r in got or (r in self.ever_alive and r not in self.alive) for r in self.ids
                )

            await self.clock.wait_step(k, ready)
            if self.stop:
                break
            got = self.inputs.pop(k, {})
            for r, v in got.items():
                u[self.row[r]] = v
            for r in self.ever_alive - self.alive - set(got):
                u[self.row[r]] = 0.0  # a dead robot's body stops
            self.plant.step(self.t, dt, u)
            xs[k + 1] = self.plant.x.ravel()
            phis[k] = self.plant.phi.ravel()
            self.t = (k + 1) * dt
            if k + 1 < steps:
                self._publish_meas(transport, k + 1, self.plant.measure(self.t))
            now = time.monotonic()
            if now >= next_truth:
                next_truth = now + truth_every
                self._truth(transport, k + 1)
        else:
            k = steps
        done = k if self.stop else steps
        transport.publish(
            keys.plant_report(self.spec.team),
            PlantReport(seq=0, stamp=self.t, ids=self.ids, x=xs[: done + 1], phi=phis[:done]),
        )
        assert self._wake is not None
        await wait_until(lambda: self.stop, self._wake, REPORT_GRACE_S)  # see proc_agent

    async def _realtime(self, transport: ZenohTransport) -> None:
        sc = self.spec.scenario
        dt, n = sc.dt, len(self.ids)
        forever = self.spec.until_stopped
        steps = round(sc.duration / dt)
        # A run of known length is recorded for its summary, as in lockstep.
        xs = np.empty((0 if forever else steps + 1, n * sc.dim))
        phis = np.empty((0 if forever else steps, n * sc.dim))
        if not forever:
            xs[0] = self.plant.x.ravel()
        truth_every = 1.0 / self.spec.truth_hz
        next_truth = time.monotonic()
        assert self.clock is not None
        k = 0
        while (forever or k < steps) and not self.stop:
            await self.clock.wait_step(k, lambda: True)
            self.t = k * dt
            self._publish_meas(transport, k, self.plant.measure(self.t))
            self.plant.step(self.t, dt, self.u)
            if not forever:
                xs[k + 1] = self.plant.x.ravel()
                phis[k] = self.plant.phi.ravel()
            now = time.monotonic()
            if now >= next_truth:
                next_truth = now + truth_every
                self._truth(transport, k)
            k += 1
        if not forever:
            transport.publish(
                keys.plant_report(self.spec.team),
                PlantReport(seq=0, stamp=self.t, ids=self.ids, x=xs[: k + 1], phi=phis[:k]),
            )
            assert self._wake is not None
            await wait_until(lambda: self.stop, self._wake, REPORT_GRACE_S)


def main(spec: RunSpec) -> int:
    """Entry point of ``fdir plant``."""

    async def runner() -> None:
        loop = asyncio.get_running_loop()
        task = asyncio.current_task()
        assert task is not None
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError):
                loop.add_signal_handler(sig, _stop_on, sig, task, "plant")
        await PlantProcess(spec).run()

    with contextlib.suppress(asyncio.CancelledError, KeyboardInterrupt):
        asyncio.run(runner())
    return 0
