"""The plant as an OS process: integrates (1) for every robot, applies faults, measures (3).

Lockstep: publish the measurements of step k, wait for the input of step k of every live
robot, integrate to step k + 1 (exactly the in-process runner's order, so a lockstep run is
bit-for-bit the in-process one). Realtime: on its own timer, integrate with the latest
input of each robot (zero-order hold) and publish the measurements.

Faults are injected live through a Zenoh queryable (``fdir inject``): each command is
validated and acknowledged; a bad one gets ``ok = False`` and a message, nothing else.

A plant started while its team runs (the old one was killed; realtime) resumes it rather than
starting it again: it asks the robots (their process queryables) for the team's epoch and
where each believes it is (ProcInfo.position), and starts each body there (less any sensor
bias acting then), at the team's current step; a robot that does not answer starts at the scenario's start
position, and the log names it. Faults: every fault the old plant had (the scenario's and
those injected live, with their clears) is kept in a journal in the state directory
(``<team>.plant-faults.json``, the team's epoch inside; written at each live fault command,
removed when the run ends) and re-applied; without a journal
for this epoch on this host, only the scenario's are, and the plant says that live faults
are lost, naming the robots whose teammates isolated them for a residual fault.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import threading
import time
from pathlib import Path

import numpy as np
from fdir.agents.brain import COMM_CAUSES
from fdir.cli.procs.base import ProcessBase, TransportFactory, run_process, team_epoch
from fdir.cli.procs.remote import declare_proc_queryable
from fdir.cli.procs.runspec import RunSpec
from fdir.cli.procs.state import state_dir
from fdir.cli.scenario.build import Streams, make_plant, plant_from
from fdir.netem import keys
from fdir.netem.commands import CommandGate, fault_command_spec
from fdir.netem.transport import Mailbox, Transport
from fdir.netem.wire import (
    Control,
    FaultAck,
    FaultCommand,
    Input,
    Message,
    PlantReport,
    ProcInfo,
    Truth,
    trusted_measurements,
)
from fdir.plant.faults import FaultError, FaultKind, FaultSpec
from numpy.typing import NDArray

_log = logging.getLogger("fdir.plant")
FloatArray = NDArray[np.float64]


class PlantProcess(ProcessBase):
    name = "plant"
    role = "plant"
    token_before_join = False  # robots holding since the plant went resume on its token

    def __init__(self, spec: RunSpec, transport: TransportFactory | None = None) -> None:
        super().__init__(spec, transport)
        sc = spec.scenario
        self.ids = sc.ids
        self.row = {r: p for p, r in enumerate(self.ids)}
        self._streams = Streams.from_seed(spec.seed)
        self.plant = make_plant(sc, self._streams)
        self.inputs: dict[int, dict[int, FloatArray]] = {}  # lockstep: step -> robot -> u
        self.u = np.zeros((len(self.ids), sc.dim))  # realtime: the latest u of each robot
        self.t = 0.0
        self._announced = False
        self._inputs_box: Mailbox | None = None
        self._meas_key = keys.measurements(spec.team)
        self._pos_key = keys.positions(spec.team)
        self._radio = sc.network.radio is not None  # the robots' radio reads the positions
        # Fault commands come on zenoh's thread; the plant steps on the loop's.
        self._lock = threading.Lock()
        self.gate = CommandGate("plant", _log)
        self.k0 = 0  # the first step: 0, or the team's step when this plant resumed it
        self.resumed: dict[str, object] = {}  # what a resume restored (its log says it too)

    def _on_input(self, _key: str, msg: Message) -> None:  # lockstep
        if isinstance(msg, Input) and msg.sender in self.row:
            self.inputs.setdefault(msg.step, {})[msg.sender] = msg.u
            self.poke()

    def _take_inputs(self) -> None:  # realtime: the latest u of each robot (zero-order hold)
        assert self._inputs_box is not None
        row, u, gone = self.row, self.u, self.gone
        for _key, msg in self._inputs_box.drain():
            # A dead robot's last inputs may still wait here: its body stays stopped.
            if isinstance(msg, Input) and msg.sender in row and msg.sender not in gone:
                u[row[msg.sender]] = msg.u

    def on_gone(self, robot: int) -> None:
        # A dead robot does not drive on its last input: its body stops.
        self.u[self.row[robot]] = 0.0
        _log.warning("robot %d went away at t=%.2f: its body stops", robot, self.t)

    def _on_fault(self, key: str, msg: Message) -> Message:
        with self._lock:  # zenoh's thread; the loop steps the plant under the same lock
            return self._fault(key, msg)

    def _fault(self, key: str, msg: Message) -> Message:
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
        self._journal()
        return FaultAck(ok=True, message=text)

    @property
    def journal_path(self) -> Path:
        return state_dir() / f"{self.spec.team}.plant-faults.json"

    def _journal(self) -> None:
        """(under the lock) Keep every fault of this plant where a plant restarted on this
        host finds it: a killed plant's live faults are not lost with it."""
        if self.start is None or self.lockstep:
            return
        doc = {"team": self.spec.team, "epoch": self.start.epoch,
               "faults": [f.model_dump(mode="json") for f in self.plant.faults]}
        path = self.journal_path
        tmp = path.with_name(f".{path.name}.{os.getpid()}")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(doc))
            os.replace(tmp, path)
        except OSError as exc:
            _log.warning("cannot keep the fault journal %s (%s): a plant restarted after "
                         "this one dies would lose the live faults", path, exc)

    def _journal_faults(self, epoch: float) -> list[FaultSpec] | None:
        """The faults the journal keeps for this team's run (``epoch``), or None."""
        path = self.journal_path
        try:
            doc = json.loads(path.read_text())
            if doc.get("team") != self.spec.team or doc.get("epoch") != epoch:
                return None
            return [FaultSpec.model_validate(f) for f in doc["faults"]]
        except FileNotFoundError:
            return None
        except (OSError, ValueError, KeyError, TypeError) as exc:
            _log.warning("the fault journal %s is unreadable (%s): ignored", path, exc)
            return None

    def _drop_journal(self) -> None:
        if self.start is not None and self._journal_faults(self.start.epoch) is not None:
            with contextlib.suppress(OSError):
                self.journal_path.unlink()

    async def join_running(self, transport: Transport) -> Control | None:
        """Realtime: when the robots say their team runs (the old plant was killed), resume
        it where it was (see the module docstring) and take the team's epoch."""
        if self.lockstep:
            return None
        infos = await self.ask_robots(transport)
        epoch = team_epoch(infos)
        if not infos and self.alive and not self.stop and self.start is None:
            _log.warning("robots %s are up but none answered the plant's query (a --secure "
                         "router must let the plant ask them): if their team runs, this "
                         "plant cannot resume it, and starts from the scenario's start",
                         sorted(self.alive))
        if epoch is None or self.stop:
            return None
        self._resume(epoch, infos)
        return Control(action="start", epoch=epoch)

    def _resume(self, epoch: float, infos: dict[int, ProcInfo]) -> None:
        sc, dt = self.spec.scenario, self.spec.scenario.dt
        k0 = max(0, math.ceil((time.time() - epoch) * self.spec.speed / dt))
        t0 = k0 * dt
        kept = self._journal_faults(epoch)
        faults = kept if kept is not None else list(sc.faults)
        x = self.plant.x  # the scenario's start positions, for whoever does not answer
        heading0 = self.plant.heading  # (a body's heading is not told: the start's)
        probe = plant_from(sc, x, np.random.default_rng(0), faults, heading0, sigma=0.0)
        bias = {f.robot: np.asarray(f.value) for f in probe.active_faults(t0)
                if f.kind is FaultKind.SENSOR_BIAS and f.value is not None}
        told = []
        for r, m in infos.items():
            if len(m.position) == sc.dim and m.epoch == epoch:
                x[self.row[r]] = np.asarray(m.position) - bias.get(r, 0.0)
                told.append(r)
        missing = [r for r in self.ids if r not in told]
        # The run's noise stream goes on in the new plant; its start stream is spent above.
        self.plant = plant_from(sc, x, self._streams.noise, faults, heading0)
        self.k0, self.t = k0, t0
        self.resumed = {"t": t0, "from_robots": told, "at_start": missing,
                        "faults": len(faults), "journal": kept is not None}
        _log.warning("the team runs already (started at epoch %.3f): resuming it at t=%.2f "
                     "(step %d), the bodies of robots %s where they say they are",
                     epoch, t0, k0, told)
        if missing:
            _log.warning("robots %s did not answer: their bodies start again at the "
                         "scenario's start positions", missing)
        if kept is not None:
            _log.warning("faults: the %d of the previous plant (scenario and live, from its "
                         "journal %s) are applied again%s", len(kept), self.journal_path,
                         "; a stuck input holds the first input after the resume"
                         if any(f.kind is FaultKind.STUCK for f in kept) else "")
            return
        suspect = sorted({r for m in infos.values() for r, c in zip(m.isolated, m.causes,
                                                                     strict=False)
                          if c and c not in COMM_CAUSES})
        _log.warning("faults: no journal of the previous plant for this run here (%s): only "
                     "the scenario's %d faults are applied again; any fault injected live "
                     "into the previous plant is LOST%s", self.journal_path, len(sc.faults),
                     f" (its teammates isolated robots {suspect} for a residual fault)"
                     if suspect else "")

    def setup(self, transport: Transport) -> None:
        team = self.spec.team
        inputs = keys.all_robots(team, keys.Channel.INPUT)
        if self.lockstep:
            transport.subscribe(inputs, self._on_input)
        else:
            # Read once per tick; room for a few ticks of every robot's input.
            self._inputs_box = transport.mailbox(inputs, 4 * len(self.ids))
        transport.declare_queryable(keys.fault(team), self._on_fault)
        declare_proc_queryable(transport, self.spec, 0, lambda: {
            "t": round(self.t, 6),
            "epoch": self.start.epoch if self.start is not None else 0.0}, self._stop_asked)

    def _stop_asked(self) -> None:
        self.stop = True
        self.poke()

    def may_announce(self) -> bool:
        return self.spec.autostart and not self._announced and self.alive >= set(self.ids)

    def announce(self, transport: Transport) -> bool:
        # No launcher: every robot is up, so the plant starts the team.
        self._announced = True
        _log.info("every robot is up: starting the team")
        transport.publish(keys.control(self.spec.team),
                          Control(action="start", epoch=time.time() + 0.5))
        return True

    async def body(self, transport: Transport) -> None:
        if self.lockstep:
            await self._lockstep(transport)
        else:
            await self._realtime(transport)
        self._drop_journal()  # the run is over (stopped): nothing to resume

    def _publish_meas(self, transport: Transport, k: int, xm: FloatArray) -> None:
        # One put a step for the whole team (each robot reads its row), not one per robot.
        transport.publish(self._meas_key, trusted_measurements(
            k, k * self.spec.scenario.dt, k, self.ids, xm))

    def _truth_msg(self, k: int) -> Truth:
        h = self.plant.heading
        return Truth(seq=k, stamp=self.t, step=k, ids=self.ids, x=self.plant.x,
                     phi=self.plant.phi, heading=() if h is None else tuple(h.tolist()))

    def _truth(self, transport: Transport, k: int) -> None:
        transport.publish(keys.truth(self.spec.team), self._truth_msg(k))

    def _positions(self, transport: Transport, k: int) -> None:
        """(a radio only) Step k's true positions for the robots' link emulators, before
        step k's measurements (a lockstep robot waits for both)."""
        if self._radio:
            transport.publish(self._pos_key, trusted_measurements(
                k, k * self.spec.scenario.dt, k, self.ids, self.plant.x))

    async def _lockstep(self, transport: Transport) -> None:
        sc = self.spec.scenario
        dt, n = sc.dt, len(self.ids)
        steps = round(sc.duration / dt)
        xs = np.empty((steps + 1, n * sc.dim))
        phis = np.empty((steps, n * sc.dim))
        xs[0] = self.plant.x.ravel()
        hs = self._headings(steps + 1)
        self._positions(transport, 0)
        self._publish_meas(transport, 0, self.plant.measure(0.0))
        u = np.zeros((n, sc.dim))
        truth_every = 1.0 / self.spec.truth_hz
        next_truth = time.monotonic()
        clock, lock, gone = self.clock, self._lock, self.gone
        for k in range(steps):
            self.t = k * dt

            def ready(k: int = k) -> bool:
                got = self.inputs.get(k, {})
                # Wait for every robot but those seen alive that have since gone away.
                return self.stop or all(r in got or r in gone for r in self.ids)

            await clock.wait_step(k, ready, self.waker)
            if self.stopping():
                break
            got = self.inputs.pop(k, {})
            for r, v in got.items():
                u[self.row[r]] = v
            for r in gone:
                if r not in got:
                    u[self.row[r]] = 0.0  # a dead robot's body stops
            with lock:
                self.plant.step(self.t, dt, u)
                xs[k + 1] = self.plant.x.ravel()
                phis[k] = self.plant.phi.ravel()
                if hs is not None:
                    hs[k + 1] = self.plant.heading
                self.t = (k + 1) * dt
                if k + 1 < steps:
                    xm = self.plant.measure(self.t)
            if k + 1 < steps:
                self._positions(transport, k + 1)
                self._publish_meas(transport, k + 1, xm)
            now = time.monotonic()
            if now >= next_truth:
                next_truth = now + truth_every
                self._truth(transport, k + 1)
        else:
            k = steps
        done = k if self.stopping() else steps
        self._save_part(xs[: done + 1], phis[:done], None if hs is None else hs[: done + 1])
        transport.publish(
            keys.plant_report(self.spec.team),
            PlantReport(seq=0, stamp=self.t, ids=self.ids, x=xs[: done + 1], phi=phis[:done]),
        )
        await self.linger()

    async def _realtime(self, transport: Transport) -> None:
        sc = self.spec.scenario
        dt, n = sc.dt, len(self.ids)
        forever = self.spec.until_stopped
        steps = round(sc.duration / dt)
        # A run of known length is recorded for its summary, as in lockstep.
        xs = np.empty((0 if forever else steps + 1, n * sc.dim))
        phis = np.empty((0 if forever else steps, n * sc.dim))
        k = self.k0
        hs = None if forever else self._headings(steps + 1)
        if not forever:
            xs[: k + 1] = self.plant.x.ravel()  # resumed at step k: its rows until then
            if hs is not None:
                hs[: k + 1] = self.plant.heading
        # `fdir up --record`: a team that runs until stopped keeps its rows in lists.
        keep = forever and self.spec.record_dir is not None
        x_rows: list[FloatArray] = [self.plant.x.ravel().copy()] if keep else []
        phi_rows: list[FloatArray] = []
        truth_every = 1.0 / self.spec.truth_hz
        next_truth = time.monotonic()
        clock, lock = self.clock, self._lock
        while (forever or k < steps) and not self.stop:
            await clock.wait_step(k, _always, self.waker)
            self._take_inputs()
            with lock:
                self.t = k * dt
                xm = self.plant.measure(self.t)
                if self._radio:
                    self._positions(transport, k)
            self._publish_meas(transport, k, xm)
            with lock:
                self.plant.step(self.t, dt, self.u)
                if not forever:
                    xs[k + 1] = self.plant.x.ravel()
                    phis[k] = self.plant.phi.ravel()
                    if hs is not None:
                        hs[k + 1] = self.plant.heading
                elif keep:
                    x_rows.append(self.plant.x.ravel().copy())
                    phi_rows.append(self.plant.phi.ravel().copy())
            now = time.monotonic()
            if now >= next_truth:
                next_truth = now + truth_every
                self._truth(transport, k)
            k += 1
        if keep:
            width = n * sc.dim
            self._save_part(np.array(x_rows).reshape(-1, width),
                            np.array(phi_rows).reshape(-1, width))
        if not forever:
            self._save_part(xs[: k + 1], phis[:k], None if hs is None else hs[: k + 1])
            transport.publish(
                keys.plant_report(self.spec.team),
                PlantReport(seq=0, stamp=self.t, ids=self.ids, x=xs[: k + 1], phi=phis[:k]),
            )
            await self.linger()


    def _headings(self, rows: int) -> FloatArray | None:
        """``--record`` of a body with headings: their rows (row 0 now), else None."""
        h = self.plant.heading
        if h is None or self.spec.record_dir is None:
            return None
        out = np.empty((rows, len(h)))
        out[0] = h
        return out

    def _save_part(self, xs: FloatArray, phis: FloatArray,
                   hs: FloatArray | None = None) -> None:
        """``--record``: the plant's part of the recording (truth, faults incl. live ones,
        the headings of a body that has them)."""
        folder = self.spec.record_dir
        if folder is None:
            return
        from fdir.cli.record.parts import fault_rows, save_plant  # only a recorded run

        sc = self.spec.scenario
        with self._lock:
            faults = fault_rows(self.plant.faults, sc)
        epoch = self.start.epoch if self.start is not None else time.time()
        save_plant(Path(folder), xs, phis, faults, epoch, hs)


def _always() -> bool:
    return True


def main(spec: RunSpec) -> int:
    """Entry point of ``fdir plant``."""
    return run_process(PlantProcess(spec))
