"""One robot as an OS process: an asyncio loop around its brain, over Zenoh.

Per step it reads its measurement and the latest y_hat of each neighbour (after link
emulation), steps the brain, sends its input to the plant and its y_hat to its neighbours.
Lockstep: step k waits for exactly what it needs (measurement k, every live neighbour's raw
y_hat of step k); realtime: it steps on its own timer with whatever has arrived.

It also closes a gap of the paper: a teammate whose process dies (its liveliness token
goes) is invisible to the residuals (only robot l corrects block l), so it is excluded as
if isolated at that instant. Across hosts, a robot whose own link goes down sees the plant
and every teammate go at once: it holds instead (it excludes nobody) and, once the link is
back, asks its teammates whether they excluded it meanwhile. If they did, the scenario's
rule decides (``[team] rejoin``): under ``"refuse"``, or when any of them isolated it for a
residual fault (its actuator: nothing a return mends), it is refused, says why and leaves
the team (exit code 3); under ``"rejoin"`` it asks every teammate to take it back
(ProcCommand ``readmit``, from the next step on), and once each has agreed it re-initialises
its brain (Brain.rejoin) and is a member again; each teammate inserts its block at its
first new estimate (Brain.expect). A robot stopped with SIGSTOP and resumed comes through
the same path: its session's lease ran out, so it lost the plant and its teammates too.
So does a new process of a robot whose old one died (``kill -9``, then ``fdir agent``
again): it gets no start (that went out long ago), so it asks its teammates for the team's
epoch (:meth:`AgentProcess.join_running`), and with its first measurement whether they
excluded it (:meth:`AgentProcess._join_team`); its brain is new, so it starts from its
neighbours' estimates (Brain.rejoin) even when they had not.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from fdir.agents.brain import (
    COMM_CAUSES,
    Brain,
    Estimate,
    EstimateLike,
    Isolation,
    Note,
    Resize,
    StepResult,
)
from fdir.cli.engine.exchange import Inbox
from fdir.cli.engine.trace import RobotTrace, est_every, used_steps
from fdir.cli.procs.base import (
    LOSS_GRACE_S,
    QUERY_TIMEOUT_S,
    RECONNECT_GRACE_S,
    ProcessBase,
    TransportFactory,
    run_process,
    team_epoch,
)
from fdir.cli.procs.lease import CONFIRM_S
from fdir.cli.procs.remote import declare_proc_queryable
from fdir.cli.procs.runspec import ForcedIsolation, RunSpec
from fdir.cli.scenario.build import Streams, eta_bar, make_brain
from fdir.netem import keys
from fdir.netem.aio import in_thread
from fdir.netem.clock import RealtimeClock
from fdir.netem.commands import CommandGate, net_command_error
from fdir.netem.emulator import STATUS_LINK_FIELDS, EmulatedTransport
from fdir.netem.errors import NetSpecError
from fdir.netem.transport import Mailbox, Transport
from fdir.netem.wire import (
    Control,
    Event,
    Measurements,
    Message,
    NetCommand,
    ProcCommand,
    ProcInfo,
    Report,
    Status,
    YHat,
    trusted_input,
    trusted_yhat,
)
from numpy.typing import NDArray

_log = logging.getLogger("fdir.agent")
FloatArray = NDArray[np.float64]
EventKind = Literal["isolate", "resize", "local_fault", "refused", "rejoined", "cut_off",
                    "ambiguous", "unconfirmed", "excluded", "cut", "healed"]
EXIT_REFUSED = 3
EXIT_CUT_OFF = 4  # lockstep: lost the plant mid-run (cut off, or the plant stopped)
QUERY_TRIES = 3  # ... asked again while a teammate whose token is up has not answered
# A teammate's token gone while the plant's is up counts as gone after this long: the
# burst of undeclarations of a router restart (the plant's among them) takes milliseconds.
# It is part of what --lease covers (cli/procs/lease.py).
QUICK_LOSS_S = CONFIRM_S
# Realtime: neither a measurement nor any neighbour's estimate for this long: cut off. (At
# 1 s, a robot of a team on a machine at load 30 once held at its start for nothing, and its
# halt disturbed the team: a false hold costs more than the stale steps it saves.)
CUT_OFF_S = 2.0
# After it rejoined, a neighbour's estimate without its block is one sent before that
# neighbour took it back (its first new estimate has to reach them), for this long.
REJOIN_WINDOW_S = 3.0
# A refused robot re-sends the Status that says so for this long before it leaves (a Status
# is sent without waiting on a full queue, so one sent once can be lost).
REFUSED_LINGER_S = 1.0


@dataclass(slots=True)
class _Run:
    """One run of a robot's loop (:meth:`AgentProcess.body`): what its phases hand on."""

    transport: Transport
    brain: Brain
    steps: int  # the run's length in steps (unless ``forever``)
    forever: bool  # realtime --until-stopped: no end, no per-step record, no Report
    yhat_key: str
    input_key: str
    status_key: str
    event_key: str
    phi_hat: FloatArray  # the estimated fault per step (0 rows when ``forever``)
    k: int = 0  # the step now
    t: float = 0.0  # its time
    trace: RobotTrace | None = None  # --record: the per-step record (not after a restart)
    drills: list[ForcedIsolation] = field(default_factory=list)  # still due, by time
    losses_handled: int = 0  # realtime: the plant losses this robot has held for
    next_status: float = 0.0  # time.monotonic() of the next periodic Status
    wall0: float = 0.0  # perf_counter() and process_time() at the start of the loop
    cpu0: float = 0.0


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
        self._eta_bar = eta_bar(sc)  # the measurement noise bound (thresholds use it too)
        self.meas: dict[int, FloatArray] = {}  # lockstep: step -> measurement
        # The radio's true positions (the plant's, for the link emulator only: never the
        # brain's): lockstep, step -> Truth; realtime, the newest, read once per tick.
        self._radio = sc.network.radio is not None
        self._pos: dict[int, Measurements] = {}
        self._pos_box: Mailbox | None = None
        self.latest: FloatArray | None = None  # realtime: the newest measurement
        self.latest_step = -1
        self.inbox = Inbox()
        self.isolations: list[Isolation] = []
        self.resizes: list[Resize] = []
        self.notes: list[Note] = []
        self.sources: set[int] = set(self.neighbours)
        self._healed_from: dict[int, int] = {}  # healed neighbour -> its first step taken
        self.seq = 0
        self._emu: EmulatedTransport | None = None
        self.brain: Brain | None = None
        self.t = 0.0
        self.back: dict[int, float] = {}  # robot -> wall time its token returned after going
        self.plant_gone: float | None = None  # wall time the plant's token went
        self.plant_losses = 0  # times it went (a loss and a return between two ticks count)
        self.refused = False  # excluded while cut off: the rejoin rule keeps this robot out
        self.cut_off = False  # lockstep: lost the plant mid-run, stopped (EXIT_CUT_OFF)
        self.rule = spec.scenario.team.rejoin
        self.rejoins = 0  # times this robot was excluded, came back and was re-admitted
        self._rejoin_at: float | None = None  # agreed: re-initialise at this step's time
        self._readmit: dict[int, float] = {}  # teammates' readmit asks, not yet in the brain
        self.accepted: dict[int, float] = {}  # teammates this robot agreed to take back
        self._dead_handled: set[int] = set()  # teammates excluded for their lost token
        # A new process of a team that runs already (restarted): the teammates' answers.
        self._joined: dict[int, ProcInfo] | None = None
        self.excluded = False  # the team excluded it and it is not a member again (yet)
        self._heard_until = 0.0  # wall time: until then, teammates count as heard (reconnect)
        self._beat: asyncio.TimerHandle | None = None  # the Status re-sent while holding
        self.gate = CommandGate(f"robot {robot}", _log)
        self._meas_box: Mailbox | None = None  # realtime: the newest measurement, read per tick
        self._ids: tuple[int, ...] = ()  # the ids of the last Measurements, and our row in them
        self._at = -1
        # Realtime: nothing new (measurement, estimate) this long means this host is cut off
        # (see _quiet_for); before its own silence verdict (silence_s) would come.
        silence = sc.detection.silence_s
        self.cut_off_s = min(CUT_OFF_S, silence * 2 / 3) if silence > 0 else CUT_OFF_S
        self._mark: tuple[int, int] = (-1, -1)
        self._fresh_at = self._tick_at = time.monotonic()

    # ------------------------------------------------------------------ callbacks
    def _row(self, msg: Measurements) -> FloatArray | None:
        """This robot's row of the team's measurements (None if it is not in them)."""
        ids = msg.ids
        if ids is not self._ids:
            self._ids = ids
            self._at = ids.index(self.robot) if self.robot in ids else -1
        return None if self._at < 0 else msg.x_m[self._at]

    def _on_meas(self, _key: str, msg: Message) -> None:  # lockstep
        if isinstance(msg, Measurements):
            x_m = self._row(msg)
            if x_m is not None:
                self.meas[msg.step] = x_m
                self.poke()

    def _on_arrival(self, _src: int, _msg: Message) -> None:
        self.poke()

    def _on_positions(self, _key: str, msg: Message) -> None:  # lockstep, radio
        if isinstance(msg, Measurements):
            self._pos[msg.step] = msg
            self.poke()

    def _radio_positions(self, k: int) -> None:
        """Hand the plant's true positions of step ``k`` (lockstep; realtime: the newest)
        to the link emulator's radio, before this step's deliveries."""
        radio = self.emu.radio
        if radio is None:
            return
        msg: Message | None
        if self._pos_box is not None:
            msgs = self._pos_box.drain()
            if not msgs:
                return
            msg = msgs[-1][1]
        else:
            msg = self._pos.pop(k, None)
            for old in [s for s in self._pos if s < k]:
                del self._pos[old]
        if isinstance(msg, Measurements):  # (the true x: the plant's positions key)
            radio.positions.update(msg.step, msg.ids, msg.x_m)

    def _on_alive(self, key: str, alive: bool) -> None:
        rid = keys.robot_id(key)
        was_gone = rid in self.gone
        super()._on_alive(key, alive)
        if alive and was_gone and rid is not None:
            self.back[rid] = time.time()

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

    def _on_plant(self, _key: str, alive: bool) -> None:
        # Every teammate and the plant going at once means this robot's own link is down:
        # the plant's token tells the two apart (see _hold_while_cut_off).
        if alive:
            self.plant_gone = None
        elif self.plant_gone is None:
            self.plant_gone = time.time()
            self.plant_losses += 1
        self.poke()

    def loss_grace(self) -> float:
        """A teammate's token that goes while the plant's stays is that teammate's own loss
        (its process, or its host's link after the lease): confirmed after
        :data:`QUICK_LOSS_S`. When a router restarts (or this host is cut off) every token
        goes at once, the plant's with them, in the same burst of undeclarations; the
        plant's loss then holds this robot (no step, no exclusion) and the usual grace
        applies."""
        return QUICK_LOSS_S if self.plant_gone is None else LOSS_GRACE_S

    def _stop_asked(self) -> None:
        self.stop = True
        self.poke()

    def _on_readmit(self, cmd: ProcCommand) -> None:
        """(zenoh's thread: quick) A teammate back after its exclusion asks to be taken
        back from ``cmd.t``: agreed under the rule ``"rejoin"`` unless this robot isolated
        it for a residual fault; the loop tells the brain (Brain.expect)."""
        k, b = cmd.robot, self.brain
        if k not in self.spec.scenario.ids or b is None:
            return
        cause = b.cause.get(k) if k in b.isolated else None
        if self.rule != "rejoin" or (cause is not None and cause not in COMM_CAUSES):
            if k not in self.accepted:
                _log.warning("robot %d: robot %d asks to rejoin: refused (%s)", self.robot, k,
                             self._refusal(cause))
            return
        if self.accepted.get(k) != cmd.t:
            self.accepted[k] = cmd.t
            self._readmit[k] = cmd.t
            self.poke()

    def _proc_state(self) -> dict[str, Any]:
        b, emu = self.brain, self._emu
        iso = tuple(sorted(list(b.isolated))) if b is not None else ()
        return {
            "t": round(self.t, 6),
            "members": b.members if b is not None else self.spec.scenario.ids,
            "isolated": iso,
            "causes": tuple(b.cause.get(k, "") for k in iso) if b is not None else (),
            "readmitting": tuple(sorted(self.accepted)),
            "network": emu.config.model_dump_json(exclude_unset=True) if emu else "",
            "epoch": self.start.epoch if self.start is not None else 0.0,
            "position": self._position(),
        }

    def _position(self) -> tuple[float, ...]:
        """Where this robot believes it is: its local observer z (16), which follows its
        measurements with their noise filtered, while it agrees with its last measurement
        within the noise bound (after a disruption z may still be catching up, or it
        compensates a fault); otherwise that measurement. Empty before the first."""
        b, x = self.brain, self.latest
        if x is None:
            return ()
        if b is not None and float(np.linalg.norm(b.z - x)) <= self._eta_bar:
            x = b.z
        return tuple(float(v) for v in x)

    async def join_running(self, transport: Transport) -> Control | None:
        """A robot process started while its team runs (restarted after a crash: ``kill
        -9``, then ``fdir agent`` again): it learns the team's epoch from its teammates and
        takes that start; once it has a measurement it asks whether they excluded it and
        applies the rejoin rule (see :meth:`_join_team`). None: the team has not started."""
        infos = await self.ask_robots(transport)
        epoch = team_epoch(infos)
        if epoch is None or self.start is not None or self.stop:
            return None
        running = sorted(r for r, m in infos.items() if m.epoch > 0 and m.t > 0)
        if self.lockstep:
            _log.error("robot %d: its lockstep team runs already (robots %s): a lockstep "
                       "team cannot take a restarted robot (each step waits for every "
                       "robot's last one): leaving", self.robot, running)
            self.refused = self.stop = True
            return None
        _log.warning("robot %d: its team runs already (robots %s answered, started at epoch "
                     "%.3f): this is a new process of a robot the team may have excluded",
                     self.robot, running, epoch)
        self._joined = infos
        return Control(action="start", epoch=epoch)

    def _take_meas(self) -> None:  # realtime
        assert self._meas_box is not None
        for _key, msg in self._meas_box.drain():
            if isinstance(msg, Measurements) and msg.step >= self.latest_step:
                x_m = self._row(msg)
                if x_m is not None:
                    self.latest, self.latest_step = x_m, msg.step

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
        if lockstep:
            emu.add_arrival_listener(self._on_arrival)
            transport.subscribe(keys.measurements(spec.team), self._on_meas)
            if self._radio:
                transport.subscribe(keys.positions(spec.team), self._on_positions)
        else:
            self._meas_box = transport.mailbox(keys.measurements(spec.team), 1)
            if self._radio:
                self._pos_box = transport.mailbox(keys.positions(spec.team), 1)
        transport.subscribe_liveliness(keys.alive(spec.team, "plant", 0), self._on_plant)
        transport.subscribe(keys.net_cmd(spec.team), self._on_net)
        declare_proc_queryable(transport, spec, i, self._proc_state, self._stop_asked,
                               self._on_readmit)

    def teardown(self) -> None:
        if self._emu is not None:
            self._emu.close()

    def _waiting(self, brain_neighbours: tuple[int, ...] | list[int], k: int
                 ) -> tuple[int, ...] | list[int]:
        gone, healed = self.gone, self._healed_from
        if not gone and not healed:
            return brain_neighbours  # (asked at every arrival in lockstep)
        # A neighbour gained by healing at step h is waited for from step h + 2 on: its
        # messages of earlier steps are ignored (see _heal), in-process as well.
        return [j for j in brain_neighbours if j not in gone
                and (j in self.topology_neighbours or k >= healed.get(j, k + 1))]

    @property
    def topology_neighbours(self) -> tuple[int, ...]:
        return self.neighbours

    def _heal(self, brain: Brain, k: int) -> None:
        """Subscribe, at run time, to the neighbours healing gave the brain at step ``k``,
        before this step's input goes out. Their messages count from step k + 2 on: j's
        y_hat of step k + 2 leaves j after j's step k + 1, which needs the plant's
        measurement of step k + 1, which needs this robot's input of step k, sent after the
        subscription on the same session; so the router knows the subscription by then,
        and a lockstep run receives exactly what the in-process run does."""
        for j in brain.neighbours:
            if j not in self.sources:
                self.sources.add(j)
                self._healed_from[j] = k + 2
                self.emu.add_source(j, k + 2)
                self.emu.subscribe(keys.yhat(self.spec.team, j), self.inbox.put)
                _log.info("robot %d now listens to robot %d (healing)", self.robot, j)

    async def _measurement_after(self, step: int, timeout: float) -> bool:
        """Realtime: wait (looking at a tenth of a tick, as for the first one) until a
        measurement newer than ``step`` has come, at most ``timeout`` s; True if it did."""
        pause = self.spec.scenario.dt / self.spec.speed / 10
        end = time.monotonic() + timeout
        while not self.stopping() and time.monotonic() < end:
            self._take_meas()
            if self.latest_step > step:
                return True
            await asyncio.sleep(pause)
        return False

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
        """The robot's loop, one step a pass, each phase named (as SimPy's ``step``):
        wait for the step (and hold while cut off), take its inputs, apply what changed in
        the team since the last step, step the brain and send what it computed, say what
        it decided; once the run is over, the last arrivals, the recording and the report."""
        run = await self._begin(transport)
        if run is None:
            return
        while (run.forever or run.k < run.steps) and not self.stop:
            if not await self._wait_for_step(run):
                break
            x_m = self._measurement(run)
            received = self.inbox.estimates
            self._team_changes(run, x_m, received)
            res = self._step(run, x_m, received)
            self._tell(run, res)
            run.k += 1
        await self._end(run)

    async def _begin(self, transport: Transport) -> _Run | None:
        """Before step 0 (or the step a restarted process starts at): the first
        measurement, the brain made from it, and either the first y_hat or, for a new
        process of a running team, its return to the team (:meth:`_join_team`). None:
        stopped meanwhile, or refused back."""
        spec, sc, i = self.spec, self.spec.scenario, self.robot
        x0 = await self._first_measurement()
        if x0 is None:
            return None
        brain = self.brain = make_brain(sc, self.topology, i, self.thresholds, x0)
        forever = spec.until_stopped and not self.lockstep
        steps = round(sc.duration / sc.dt)
        run = _Run(transport, brain, steps, forever, keys.yhat(spec.team, i),
                   keys.input_(spec.team, i), keys.status(spec.team, i),
                   keys.event(spec.team, i), phi_hat=np.zeros((0 if forever else steps,
                                                               sc.dim)))
        if self._joined is not None:  # a new process of a running team: see _join_team
            clock, dt = self.clock, sc.dt
            assert isinstance(clock, RealtimeClock)
            k = math.floor(clock.now() / dt) + 1
            if not await self._join_team(transport, brain, run.event_key, k * dt):
                return None
            k = max(k, math.floor(clock.now() / dt))
            if self._rejoin_at is not None:
                k = max(k, round(self._rejoin_at / dt))
            run.k = k
            self._heard_until = time.time() + RECONNECT_GRACE_S
            # (no trace: a recording keeps a run from its start, cli/record)
        else:
            transport.publish(run.yhat_key, self._yhat(brain.estimate(), 0, 0.0))
            run.trace = self._trace(x0)
        # Test drills (RunSpec.forced_isolations): this robot's forced mistaken verdicts.
        run.drills = sorted((f for f in spec.forced_isolations if f.by == i),
                            key=lambda f: f.at)
        run.next_status = time.monotonic()
        run.wall0, run.cpu0 = time.perf_counter(), time.process_time()
        return run

    async def _wait_for_step(self, run: _Run) -> bool:
        """Until step ``run.k`` may run: lockstep, its measurement and every live
        neighbour's estimate of it have come; realtime, its tick. Realtime, a lost plant
        or a silence holds this robot first (:meth:`_hold_while_cut_off`), and the step it
        resumes at is the clock's. False: leave the loop (stopped, refused back, or a
        lockstep robot that lost the plant)."""
        lockstep, brain, k = self.lockstep, run.brain, run.k
        meas, emu = self.meas, self.emu
        radio, positions = self._radio, self._pos

        def ready(k: int = k) -> bool:
            # (lockstep; realtime does not wait) A plant's token that went, even for a
            # moment, means measurements lost: the step would wait forever. With a radio
            # the plant's true positions of step k too (for the link emulator only).
            return self.stop or bool(self.plant_losses) or (
                k in meas and (not radio or k in positions)
                and emu.has_step(k, self._waiting(brain.neighbours, k)))

        await self.clock.wait_step(k, ready, self.waker)
        if self.stopping():
            return False
        if lockstep and self.plant_losses:
            self._lost_lockstep(run.transport, brain, run.event_key, k)
            return False
        dt = self.spec.scenario.dt
        run.t = self.t = k * dt
        quiet = None if lockstep else self._quiet_for()
        if not lockstep and (self.plant_losses > run.losses_handled or quiet is not None):
            # Also when the link came back before this tick: the team may have excluded
            # this robot meanwhile, so it asks.
            run.losses_handled = self.plant_losses
            if not await self._hold_while_cut_off(run.transport, brain, run.event_key,
                                                  run.t, quiet):
                return False
            run.losses_handled = self.plant_losses  # (a loss while it held: asked already)
            clock = self.clock
            assert isinstance(clock, RealtimeClock)
            k = max(k, int(clock.now() / dt))  # no burst of catch-up ticks
            if self._rejoin_at is not None:
                k = max(k, round(self._rejoin_at / dt))
            run.k, run.t = k, k * dt
            self.t = run.t
            # Our own outage is not the teammates' silence, and neither is the team's
            # reconnection after it (zenoh retries on its own schedule, seconds apart):
            # for RECONNECT_GRACE_S they count as heard.
            self._heard_until = time.time() + RECONNECT_GRACE_S
        if self._heard_until and time.time() < self._heard_until:
            brain.hear_all(run.t)  # heard of, and each neighbour directly: no link down
        return True

    def _measurement(self, run: _Run) -> FloatArray:
        """The step's inputs: the link emulator's deliveries up to its time (realtime: what
        arrived since the last tick enters the links now), and its measurement (realtime:
        the newest, taken once this tick by _quiet_for). A radio gets the plant's true
        positions of the step first."""
        if self._radio:
            self._radio_positions(run.k)
        if not self.lockstep:
            self.emu.pump()
        self.clock.run_until(run.t)
        if self.lockstep:
            return self.meas.pop(run.k)
        assert self.latest is not None
        return self.latest

    def _team_changes(self, run: _Run, x_m: FloatArray,
                      received: Mapping[int, EstimateLike]) -> None:
        """What changed in the team since the last step, applied before the brain steps:
        this robot re-admitted (its brain re-initialises, Brain.rejoin), teammates this
        robot agreed to take back (Brain.expect), teammates whose token went (excluded),
        teammates whose token came back (the rejoin rule says whether they may)."""
        brain, i, t, event_key = run.brain, self.robot, run.t, run.event_key
        transport = run.transport
        if self._rejoin_at is not None and t >= self._rejoin_at - 1e-9:
            self._rejoin_at = None
            note = brain.rejoin(t, x_m, received, REJOIN_WINDOW_S)
            self.notes.append(note)
            self.rejoins += 1
            self.refused = self.excluded = False
            self._dead_handled.clear()
            _log.warning("robot %d: rejoined the team as a member at t=%.2f (rejoin rule "
                         "'rejoin'): members %s", i, t, brain.members)
            self._event(transport, event_key, "rejoined", i, t, brain.members, "readmitted")
            transport.publish(run.status_key, self._status(brain, transport, run.k, t))
        if self._readmit:
            for rid, since in sorted(self._readmit.items()):
                del self._readmit[rid]
                brain.expect(rid, since)
                self._dead_handled.discard(rid)
                self.gone.pop(rid, None)
                _log.info("robot %d: robot %d asks to rejoin from t=%.2f: agreed (rejoin "
                          "rule 'rejoin'); its block comes back with its first new "
                          "estimate", i, rid, since)
        if self.gone:
            self._exclude_gone(run)
        for rid in list(self.back):
            del self.back[rid]
            if rid in brain.isolated:
                self._back_again(run, rid)

    def _exclude_gone(self, run: _Run) -> None:
        """Teammates whose liveliness token went (a dead process): excluded now, as if
        isolated (the residuals cannot see a robot that no longer sends)."""
        brain, i, t, dead_handled = run.brain, self.robot, run.t, self._dead_handled
        for rid in list(self.gone):
            if rid not in dead_handled and rid in brain.members:
                dead_handled.add(rid)
                _log.warning("robot %d: robot %d went silent (liveliness lost) at t=%.2f",
                             i, rid, t)
                if run.trace is not None:
                    run.trace.exclude(run.k, rid)
                for iso in brain.exclude(rid, t):
                    self.isolations.append(iso)
                    self._event(run.transport, run.event_key, "isolate", rid, t,
                                brain.members, iso.cause)

    def _back_again(self, run: _Run, rid: int) -> None:
        """Teammate ``rid``, excluded, is back (its token returned): under the rejoin
        rule, one excluded for a communication fault may ask to rejoin; otherwise it is
        refused, and this robot says so."""
        brain, i = run.brain, self.robot
        cause = brain.cause.get(rid, "residual")
        if self.rule == "rejoin" and cause in COMM_CAUSES:
            _log.warning("robot %d: robot %d is back (its liveliness token returned), "
                         "excluded at t=%.2f for a %s fault: it may rejoin (rejoin rule "
                         "'rejoin')", i, rid, brain.isolated[rid], cause)
            return
        _log.warning("robot %d: robot %d is back (its liveliness token returned) but was "
                     "excluded at t=%.2f: refused (%s)", i, rid, brain.isolated[rid],
                     self._refusal(cause))
        self._event(run.transport, run.event_key, "refused", rid, run.t, brain.members)

    def _step(self, run: _Run, x_m: FloatArray,
              received: Mapping[int, EstimateLike]) -> StepResult:
        """The drills due, the brain's step, and what it computed sent: the input to the
        plant and the y_hat of the next step to the neighbours (and the step recorded)."""
        brain, transport, k, t = run.brain, run.transport, run.k, run.t
        drills = run.drills
        while drills and t >= drills[0].at - 1e-9:
            self._force(brain, transport, run.event_key, drills.pop(0).robot, t)
        res = brain.step(t, x_m, received)
        if res.neighbours_changed:
            self._heal(brain, k)
        if run.trace is not None:
            run.trace.step(k, x_m, used_steps(received), brain, res.u)
        # Our own values: built without pydantic's validation (the receiver validates).
        transport.publish(run.input_key, trusted_input(self.robot, k, t, k, res.u))
        transport.publish(run.yhat_key, self._yhat(res.estimate, k + 1,
                                                    t + self.spec.scenario.dt))
        if not run.forever:
            run.phi_hat[k] = brain.phi_hat
        return res

    def _tell(self, run: _Run, res: StepResult) -> None:
        """Say what the step decided: a local fault, isolations, notes (re-admissions,
        healing, cuts...), resizes, as Events (and the log); and the Status, at its rate."""
        brain, transport, i, t, event_key = run.brain, run.transport, self.robot, run.t, \
            run.event_key
        if brain.t_fault is not None and brain.t_fault == t:
            self._event(transport, event_key, "local_fault", i, t, brain.members)
        for iso in res.isolations:
            self.isolations.append(iso)
            self.accepted.pop(iso.robot, None)
            _log.info("robot %d isolates robot %d at t=%.2f (cause %s)", i, iso.robot, iso.t,
                      iso.cause)
            self._event(transport, event_key, "isolate", iso.robot, iso.t, brain.members,
                        iso.cause)
        for note in res.notes:
            self.notes.append(note)
            if note.kind == "rejoined":
                _log.warning("robot %d takes robot %d back as a member at t=%.2f: members "
                             "%s", i, note.robots[0], note.t, brain.members)
                self._event(transport, event_key, "rejoined", note.robots[0], note.t,
                            brain.members, "readmitted")
                continue
            _log.info("robot %d: %s %s at t=%.2f", i, note.kind, list(note.robots), note.t)
            self._event(transport, event_key, note.kind,
                        note.robots[0] if note.robots else i, note.t, note.robots)
        for rz in res.resizes:
            self.resizes.append(rz)
            # The brain no longer reads rz.removed; its y_hat still arrives (and is
            # counted), so the link counters do not depend on arrival timing.
            _log.info("robot %d drops robot %d at t=%.2f: members %s", i, rz.removed, rz.t,
                      rz.members)
            self._event(transport, event_key, "resize", rz.removed, rz.t, rz.members)
        now = time.monotonic()
        if now >= run.next_status:
            run.next_status = now + 1.0 / self.spec.status_hz
            transport.publish(run.status_key, self._status(brain, transport, run.k, t))

    async def _end(self, run: _Run) -> None:
        """The run is over (its last step, or stopped): lockstep, the neighbours' last
        estimates; then the last Status, this robot's part of a recording, and its Report
        (unless it ran until stopped), and it stays until told to stop."""
        brain, transport, k, i = run.brain, run.transport, run.k, self.robot
        t_end = k * self.spec.scenario.dt
        if self.lockstep and not self.stopping():
            # The neighbours' last y_hat (of step ``steps``) still counts as an arrival, as in
            # the in-process run: wait for it, so the link counters do not depend on timing.
            emu = self.emu

            def last_in(k: int = k) -> bool:
                return self.stop or emu.has_step(k, self._waiting(sorted(self.sources), k))

            await self.clock.wait_step(k, last_in, self.waker)
        wall, cpu = time.perf_counter() - run.wall0, time.process_time() - run.cpu0
        _log.info("robot %d: %d steps in %.2f s wall, %.2f s cpu (%.0f us cpu/step)", i, k,
                  wall, cpu, 1e6 * cpu / max(k, 1))
        transport.publish(run.status_key, self._status(brain, transport, k, t_end))
        trace = run.trace
        if trace is not None and self.spec.record_dir is not None:
            # Before the report: when the launcher has every report, every part is saved.
            trace.isolations = list(self.isolations)
            trace.resizes = list(self.resizes)
            from fdir.cli.record.parts import save_robot  # only a recorded run needs it

            save_robot(Path(self.spec.record_dir), trace)
        if run.forever:
            return
        transport.publish(keys.report(self.spec.team, i), self._report(run, t_end))
        await self.linger()

    def _report(self, run: _Run, t_end: float) -> Report:
        """This robot's Report of the run: its decisions, its estimated fault per step, its
        timing and its link counters."""
        brain, k, emu = run.brain, run.k, self.emu
        return Report(
            sender=self.robot,
            seq=0,
            stamp=t_end,
            steps=k,
            members=brain.members,
            isolations=tuple((d.robot, d.t) for d in self.isolations),
            resizes=tuple((r.removed, r.t) for r in self.resizes),
            causes=tuple(d.cause for d in self.isolations),
            notes=tuple((n.kind, n.t, n.robots) for n in self.notes),
            neighbours=brain.neighbours,
            phi_hat=run.phi_hat[:k],
            lateness=self.clock.lateness(),
            rejected=run.transport.rejected(),
            links={
                f"{link}.{name}": int(v)
                for link, stats in emu.counters_dict().items()
                for name, v in stats.items()
            },
        )

    def _lost_lockstep(self, transport: Transport, brain: Brain, event_key: str, k: int
                       ) -> None:
        """Lockstep, the plant's token went (at step ``k``): this host's link (or its
        router) is down, or the plant stopped. A lockstep step waits for the plant's
        measurement and its neighbours' estimates, and what they sent meanwhile is lost (a
        lockstep team has no plant resume nor rejoin): say so and stop
        (:data:`EXIT_CUT_OFF`) rather than wait forever."""
        t = k * self.spec.scenario.dt
        _log.error("robot %d: lost the plant at step %d (t=%.2f): this host is cut off, or "
                   "the plant stopped; a lockstep team cannot go on without it (each step "
                   "waits for the plant's measurement): stopping", self.robot, k, t)
        self._event(transport, event_key, "cut_off", self.robot, t, brain.members,
                    "lockstep")
        self.cut_off = self.stop = True
        transport.publish(keys.status(self.spec.team, self.robot),
                          self._status(brain, transport, k, t))

    def _force(self, brain: Brain, transport: Transport, event_key: str, robot: int,
               t: float) -> None:
        """A drill: isolate ``robot`` now as if (24) had held; reported like any isolation
        (so the summary rightly counts it as a false alarm)."""
        if robot not in brain.members or robot in brain.isolated:
            return
        iso = brain.force_isolation(robot, t)
        self.isolations.append(iso)
        _log.warning("robot %d isolates robot %d at t=%.2f (forced: a test drill)", self.robot,
                     robot, t)
        self._event(transport, event_key, "isolate", robot, t, brain.members, iso.cause)

    def _trace(self, x0: FloatArray) -> RobotTrace | None:
        """``--record``: this robot's per-step record (cli/engine/trace.py), else None."""
        sc = self.spec.scenario
        if self.spec.record_dir is None:
            return None
        steps = round(sc.duration / sc.dt) if not self.spec.until_stopped else 4096
        trace = RobotTrace(self.robot, sc.ids, sc.dim, steps, est_every(sc.dt))
        trace.start(x0)
        return trace

    def _quiet_for(self) -> float | None:
        """(realtime, once a tick) How long nothing has come, neither a measurement nor any
        neighbour's estimate, if that is :attr:`cut_off_s` or more (else None): this
        host's own link (or its router) is down. It notices that long before its session
        does (the router's lease): a plant that lags, or teammates that go, leave the
        other source. A tick that comes late by half of it does not count (this process
        was the one held up: what it has not read yet is no silence)."""
        self._take_meas()
        mark = (self.latest_step, max(self.inbox.newest.values(), default=-1))
        now = time.monotonic()
        if mark != self._mark or now - self._tick_at > self.cut_off_s / 2:
            self._mark, self._fresh_at = mark, now
        self._tick_at = now
        quiet = now - self._fresh_at
        return quiet if quiet >= self.cut_off_s else None

    async def _until_back(self, quiet: float | None) -> None:
        """Wait until the plant's token is up (``quiet``: and a measurement newer than the
        last one has come: this host's link is back), or told to stop."""
        pause = self.spec.scenario.dt / self.spec.speed
        step = self.latest_step
        while not self.stop:
            await self.waker.wait(lambda: self.stop or self.plant_gone is None)
            if self.stop or quiet is None:
                return
            self._take_meas()
            if self.latest_step > step:
                return
            await asyncio.sleep(pause)

    async def _hold_while_cut_off(
        self, transport: Transport, brain: Brain, event_key: str, t: float,
        quiet: float | None = None
    ) -> bool:
        """This host is cut off (its teammates' tokens went with it, which is no reason to
        exclude them), the router restarted, or the plant stopped: the plant's token went,
        or (``quiet``) nothing at all has come for that long. Hold (no step: no input, no
        decision about anyone) until it is back; then ask the teammates whether they
        excluded this robot meanwhile, and apply the rejoin rule. False: leave the team
        (refused, or stopped)."""
        i = self.robot
        if quiet is not None:
            _log.warning(
                "robot %d: cut off from the team at t=%.2f: no measurement and no "
                "teammate's estimate for %.1f s (this host's link or its router is down); "
                "holding (no step, no verdict on its teammates) until the link is back",
                i, t, quiet)
        else:
            _log.warning(
                "robot %d: lost the plant (and %d teammates) at t=%.2f: this host is cut off, "
                "or the plant stopped; holding until it is back%s",
                i, len(self.gone), t, "" if self.plant_gone is not None else " (it is)",
            )
        self._event(transport, event_key, "cut_off", i, t, brain.members)
        k = round(t / self.spec.scenario.dt)
        self.holding = True  # said in the status (plant_down, holding) before it waits
        # ... and said again at the status rate while it holds: a Status is sent without
        # waiting on a full queue (real time), so one sent once can be lost.
        self._status_beat(transport, brain, k, t)
        try:
            await self._until_back(quiet)
            if self.stop:
                return False
            # Not a step on the measurement from before the hold: its input would move the
            # local observer (16) away from a body that has not moved.
            if quiet is None and not await self._measurement_after(self.latest_step,
                                                                       RECONNECT_GRACE_S):
                _log.warning("robot %d: no measurement newer than step %d within %g s of "
                             "the plant's return (a plant that could not resume the team?): "
                             "going on with the last one", self.robot, self.latest_step,
                             RECONNECT_GRACE_S)
            infos = await self._ask_teammates(transport, brain, ProcCommand(action="info"))
            if infos is None:
                return False
        finally:
            self.holding = False
            self._stop_beat()
            self._fresh_at = self._tick_at = time.monotonic()
        self.back.clear()
        return await self._return(transport, brain, event_key, t, infos, "the link is back",
                                  "while it was cut off")

    async def _join_team(self, transport: Transport, brain: Brain, event_key: str,
                         t: float) -> bool:
        """A new process of a running team (see :meth:`join_running`), with its first
        measurement: ask the teammates whether they excluded this robot, and apply the
        rejoin rule as a robot back from a cut-off does (:meth:`_return`). Its brain is new
        either way, so it re-initialises from its neighbours' estimates at its first step
        (Brain.rejoin) even when nobody excluded it. False: leave the team."""
        assert self._joined is not None
        infos = await self._ask_teammates(transport, brain, ProcCommand(action="info"),
                                          want=set(self._joined) & self.alive)
        if infos is None:
            return False
        return await self._return(transport, brain, event_key, t, infos,
                                  "restarted as a new process of a running team",
                                  "when its old process went", fresh=True)

    async def _return(self, transport: Transport, brain: Brain, event_key: str, t: float,
                      infos: list[ProcInfo], how: str, when: str, fresh: bool = False
                      ) -> bool:
        """Back with the team (``how``: its link came back, or a new process): the
        teammates' answers ``infos`` say who excluded it and why; the rejoin rule decides.
        ``fresh``: its brain is new, so it re-initialises at its next step even when
        nobody excluded it. False: refused (it says why) or stopped."""
        i = self.robot
        answered = sorted(m.robot for m in infos)
        by = {m.robot: m.causes[m.isolated.index(i)] if len(m.causes) == len(m.isolated)
              else "" for m in infos if i in m.isolated}
        assert isinstance(self.clock, RealtimeClock)
        dt = self.spec.scenario.dt
        since = (math.floor(self.clock.now() / dt) + 1) * dt
        if not by:
            _log.warning("robot %d: %s and no teammate excluded it (%s answered): rejoined",
                         i, how, answered)
            self._event(transport, event_key, "rejoined", i, t, brain.members)
            if fresh:
                self._rejoin_at = since
            return True
        self.excluded = True  # said in its Status until it is a member again
        transport.publish(keys.status(self.spec.team, i),
                          self._status(brain, transport, round(t / dt), t))
        excluded_by = sorted(by)
        _log.warning("robot %d: %s; robots %s excluded it %s (%s)", i, how, excluded_by, when,
                     "/".join(sorted({c or "?" for c in by.values()})))
        residual = sorted(r for r, c in by.items() if c not in COMM_CAUSES)
        if self.rule != "rejoin":
            why = (f"robots {excluded_by} excluded it {when}: refused (rejoin "
                   f"rule {self.rule!r})")
            return await self._refuse(transport, brain, event_key, t, why,
                                      f"rule {self.rule}", how)
        if residual:
            causes = sorted({by[r] or "residual" for r in residual})
            why = (f"robots {residual} isolated it for a {'/'.join(causes)} fault (its "
                   f"actuator: a return does not mend it): refused even under the rejoin "
                   f"rule 'rejoin'")
            return await self._refuse(transport, brain, event_key, t, why, "residual fault",
                                      how)
        # Every exclusion was a communication fault: ask the whole team to take it back
        # from the next step on; the brain re-initialises then (see _team_changes).
        ask = ProcCommand(action="readmit", robot=i, t=since)
        replies = await self._ask_teammates(transport, brain, ask, want=set(answered),
                                            persist=False)
        if replies is None:
            return False
        agreed = sorted(m.robot for m in replies if i in m.readmitting)
        refused = sorted(set(answered) - set(agreed))
        if refused or not agreed:
            why = (f"robots {excluded_by} excluded it (communication fault), and robots "
                   f"{refused} did not agree to take it back (their rejoin rule, or no answer)")
            return await self._refuse(transport, brain, event_key, t, why, "not taken back",
                                      how)
        _log.warning("robot %d: %s; robots %s excluded it for a communication fault (%s); "
                     "robots %s agree to take it back from t=%.2f (rejoin rule 'rejoin')",
                     i, how, excluded_by, sorted(set(by.values())), agreed, since)
        self._rejoin_at = since
        return True

    def _status_beat(self, transport: Transport, brain: Brain, k: int, t: float) -> None:
        """Publish this robot's Status now, and again at the status rate until
        ``self._beat`` is cancelled (while the loop waits in a hold)."""
        transport.publish(keys.status(self.spec.team, self.robot),
                          self._status(brain, transport, k, t))
        assert self._loop is not None
        self._beat = self._loop.call_later(1.0 / self.spec.status_hz, self._status_beat,
                                           transport, brain, k, t)

    def _stop_beat(self) -> None:
        """Stop re-sending the Status (see :meth:`_status_beat`)."""
        if self._beat is not None:
            self._beat.cancel()
            self._beat = None

    def _refusal(self, cause: str | None) -> str:
        """Why a teammate back from its exclusion is not taken back: the rule, or its cause."""
        return (f"rejoin rule {self.rule!r}" if self.rule != "rejoin"
                else f"isolated for a {cause} fault")

    async def _refuse(self, transport: Transport, brain: Brain, event_key: str, t: float,
                      why: str, short: str, how: str) -> bool:
        """Refused back: say why (log, event, its Status's ``excluded``, re-sent for
        :data:`REFUSED_LINGER_S`), then leave the team (exit code 3)."""
        i = self.robot
        _log.warning("robot %d: %s, but %s; leaving the team", i, how, why)
        self._event(transport, event_key, "refused", i, t, brain.members, short)
        self.refused = True
        k = round(t / self.spec.scenario.dt)
        self._status_beat(transport, brain, k, t)
        try:
            await self.waker.wait(lambda: self.stop, REFUSED_LINGER_S)
        finally:
            self._stop_beat()
        return False

    async def _ask_teammates(self, transport: Transport, brain: Brain, cmd: ProcCommand,
                             want: set[int] | None = None, persist: bool = True
                             ) -> list[ProcInfo] | None:
        """Ask every teammate's queryable, once their liveliness tokens are back (a router
        that restarted has none of their queryables until they reconnect, so an early
        query reaches nobody). Asked again while a teammate whose token is up has not
        answered. Nobody answering is no evidence of anything: with ``persist`` this robot
        then goes on holding (its status says so) and asks again every
        :data:`QUERY_TIMEOUT_S` until one does. None: told to stop meanwhile."""
        i, team = self.robot, self.spec.team
        if want is None:
            want = {j for j in brain.members if j != i and j not in self.gone}
        got: dict[int, ProcInfo] = {}
        said = False
        while not self.stop:
            # Readiness from their tokens, not a sleep; bounded: one may really be gone.
            await self.waker.wait(lambda: self.stop or want <= self.alive, RECONNECT_GRACE_S)
            if not self.alive and not self.stopping():
                await self.waker.wait(lambda: self.stop or bool(self.alive))
            for _attempt in range(QUERY_TRIES):
                if self.stopping():
                    return None
                replies, _errors = await in_thread(transport.query_all,
                                                   keys.proc_all(team, "robot"), cmd,
                                                   QUERY_TIMEOUT_S)
                for _key, m in replies:
                    if isinstance(m, ProcInfo) and m.robot != i:
                        got[m.robot] = m
                if (want & self.alive) <= set(got):
                    break
            if got or not persist:
                # Tokens that went with the link and came back: those robots are not gone.
                for rid in list(self.gone):
                    if rid in self.alive:
                        self.gone.pop(rid, None)
                return list(got.values())
            if not said:
                said = True
                _log.warning("robot %d: no teammate answered (%s alive): still holding, "
                             "asking again every %g s", i, sorted(self.alive), QUERY_TIMEOUT_S)
            self.holding = True
            await self.waker.wait(lambda: self.stop, QUERY_TIMEOUT_S)  # a retry period
        return None

    def _yhat(self, est: Estimate, step: int, stamp: float) -> YHat:
        """The y_hat message of ``est``: the step's own estimate (``StepResult.estimate``),
        not a second ``Brain.estimate()``."""
        self.seq += 1
        return trusted_yhat(self.robot, step, stamp, step, est.members, est.y_hat,
                            est.verdicts, est.heard, est.links)

    def _event(
        self,
        transport: Transport,
        key: str,
        kind: EventKind,
        subject: int,
        t: float,
        members: tuple[int, ...],
        cause: str = "",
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
                cause=cause,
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
            "plant_down": self.plant_gone is not None,
            "holding": self.holding,
            "excluded": self.refused or self.excluded,
            "restarted": self._joined is not None,
            "rejoin": self.rule,
            "rejoins": self.rejoins,
        }
        for link, stats in self.emu.counters_dict().items():
            for name in STATUS_LINK_FIELDS:
                counters[f"{link}.{name}"] = stats.get(name, 0)
        for link, state in self.emu.link_states().items():  # the radio: distance, loss now
            for name, value in state.items():
                counters[f"{link}.{name}"] = round(value, 4)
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
            unreachable=tuple(sorted(brain.unreachable)),
        )


def main(spec: RunSpec, robot: int) -> int:
    """Entry point of ``fdir agent``: run until done, stopped, SIGTERM or SIGINT. Exit code
    0, or :data:`EXIT_REFUSED` when the team refused this robot back after its link was
    down or its process was restarted, or :data:`EXIT_CUT_OFF` when a lockstep robot lost
    the plant mid-run."""
    proc = AgentProcess(spec, robot)
    code = run_process(proc)
    return EXIT_REFUSED if proc.refused else EXIT_CUT_OFF if proc.cut_off else code
