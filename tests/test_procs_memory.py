"""The robot and plant processes' loops on the in-memory bus (no Zenoh, no OS processes).

The very classes `fdir agent` and `fdir plant` run, each on its own MemoryBus participant
(every message encoded and decoded, as over the network), all in one asyncio loop. Readiness
comes from their liveliness tokens; the test plays the launcher (start, collect the reports,
stop).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable

import numpy as np
import pytest
from fdir.agents.brain import COMM_CAUSES
from fdir.agents.params import CalibratedThresholds
from fdir.cli.engine.inprocess import run_inprocess
from fdir.cli.procs.agent import AgentProcess
from fdir.cli.procs.base import ProcessBase
from fdir.cli.procs.plant import PlantProcess
from fdir.cli.procs.runspec import Mode, RunSpec
from fdir.cli.scenario.model import Scenario, load_scenario
from fdir.cli.scenario.overrides import apply_overrides
from fdir.netem import keys
from fdir.netem.transport import MemoryBus, Transport
from fdir.netem.wire import Control, Event, Limits, Message, PlantReport, Report, Status

TEAM = "mem"


def _spec(mode: Mode, speed: float = 1.0, **overrides: object) -> RunSpec:
    base = load_scenario("team")
    # The thresholds stored in the file, as a constant table: no calibration in this test
    # (on a loaded machine one would outlast its timeout), the same numbers in both runs.
    th = base.thresholds
    assert isinstance(th, CalibratedThresholds) and th.values is not None
    table = tuple(tuple(row) for row in th.values)
    sc: Scenario = apply_overrides(base, **overrides)  # type: ignore[arg-type]
    return RunSpec(scenario=sc, thresholds=table, team=TEAM, mode=mode, speed=speed, seed=4)


class _Team:
    """The launcher's part for processes on one MemoryBus (each on a participant of its own,
    every message encoded and decoded, as over the network): their transports, readiness from
    their tokens, and what they say (Status, Event, Report)."""

    def __init__(self, spec: RunSpec) -> None:
        sc = spec.scenario
        self.spec = spec
        self.bus = MemoryBus()
        self._limits = Limits(max_robot=sc.team.robots, dim=sc.dim)
        self.ctl = self.bus.transport(name="launcher")
        self.tokens: set[str] = set()
        self.status: dict[int, Status] = {}
        self.events: list[Event] = []
        self.reports: dict[int, Report] = {}
        self.plant: list[PlantReport] = []
        self.tasks: list[asyncio.Task[None]] = []
        self._changed = asyncio.Event()
        self.ctl.subscribe_liveliness(keys.alive_all(TEAM), self._on_alive)
        for channel in (keys.Channel.STATUS, keys.Channel.EVENT, keys.Channel.REPORT):
            self.ctl.subscribe(keys.all_robots(TEAM, channel), self._on_msg)
        self.ctl.subscribe(keys.plant_report(TEAM), self._on_msg)

    def transport(self, name: str) -> Transport:
        return self.bus.transport(wire=True, limits=self._limits, name=name)

    def _on_alive(self, key: str, alive: bool) -> None:
        (self.tokens.add if alive else self.tokens.discard)(key)
        self._changed.set()

    def _on_msg(self, _key: str, msg: Message) -> None:
        if isinstance(msg, Status):
            self.status[msg.sender] = msg
        elif isinstance(msg, Event):
            self.events.append(msg)
        elif isinstance(msg, Report):
            self.reports[msg.sender] = msg
        elif isinstance(msg, PlantReport):
            self.plant.append(msg)
        self._changed.set()

    async def until(self, what: Callable[[], bool]) -> None:
        """Wait (on what the team says, never a sleep) until ``what()`` holds."""
        while not what():
            self._changed.clear()
            await self._changed.wait()

    def run(self, proc: ProcessBase) -> asyncio.Task[None]:
        task = asyncio.create_task(proc.run())
        self.tasks.append(task)
        return task

    async def start(self, procs: list[ProcessBase]) -> None:
        """Run ``procs``, and start the team once every one's token is up."""
        for p in procs:
            self.run(p)
        sc = self.spec.scenario
        want = {keys.alive(TEAM, "plant", 0)} | {keys.alive(TEAM, "robot", i) for i in sc.ids}
        await self.until(lambda: self.tokens >= want)
        self.ctl.publish(keys.control(TEAM), Control(action="start", epoch=time.time()))

    def stop(self) -> None:
        self.ctl.publish(keys.control(TEAM), Control(action="stop"))

    def describe(self) -> str:
        """What each robot said last (for a failure's message): its time, members,
        isolated, and how late its ticks ran."""
        return "; ".join(
            f"robot {i}: t={x.stamp:.2f} members {x.members} isolated {x.isolated} lateness "
            f"p99 {x.counters.get('lateness_p99_ms')} ms" for i, x in sorted(self.status.items()))

    async def reap(self) -> None:
        """Every process ended (cancelled if it has not), the launcher's transport closed."""
        for t in self.tasks:
            t.cancel()
        await asyncio.gather(*self.tasks, return_exceptions=True)
        self.ctl.close()


def _team(spec: RunSpec) -> tuple[_Team, list[ProcessBase]]:
    team = _Team(spec)
    procs: list[ProcessBase] = [PlantProcess(spec, team.transport)]
    procs += [AgentProcess(spec, i, team.transport) for i in spec.scenario.ids]
    return team, procs


async def _run_team(spec: RunSpec) -> tuple[dict[int, Report], PlantReport]:
    team, procs = _team(spec)
    n = len(spec.scenario.ids)
    try:
        async with asyncio.timeout(60):
            await team.start(procs)
            await team.until(lambda: len(team.reports) == n and bool(team.plant))
            team.stop()
            await asyncio.gather(*team.tasks)
    finally:
        await team.reap()
    return team.reports, team.plant[0]


@pytest.mark.timeout(120)
def test_lockstep_processes_on_the_memory_bus_are_the_inprocess_run() -> None:
    spec = _spec(Mode.LOCKSTEP, duration=10.0, clear_faults=True, faults=["5:stop@1"],
                 net=["delay=20ms,loss=10%"])
    reports, plant = asyncio.run(_run_team(spec))
    sc = spec.scenario
    res = run_inprocess(sc, spec.resolved_thresholds(), seed=spec.seed)
    steps = round(sc.duration / sc.dt)
    assert np.array_equal(plant.x, res.x.reshape(steps + 1, -1))  # bit for bit
    got = sorted((i, k, t) for i, r in reports.items() for k, t in r.isolations)
    assert got == sorted((d.by, d.robot, d.t) for d in res.isolations)
    assert {i for i, _, _ in got if i != 5} == {1, 2, 3, 4}  # the fault was isolated
    for i, r in reports.items():
        assert r.steps == steps and r.members == res.final_members[i]
    links = {k: v for r in reports.values() for k, v in r.links.items()}
    for link, counts in res.link_counters.items():
        for name in ("delivered", "dropped"):
            assert links[f"{link}.{name}"] == counts[name], (link, name)


@pytest.mark.timeout(60)
def test_realtime_processes_on_the_memory_bus_finish_every_tick() -> None:
    # 2 simulated seconds at 10x: the loops' own timers, whatever arrived (no assertion on
    # speed: only that every tick ran and the run is recorded).
    spec = _spec(Mode.REALTIME, speed=10.0, duration=2.0, clear_faults=True)
    reports, plant = asyncio.run(_run_team(spec))
    steps = round(spec.scenario.duration / spec.scenario.dt)
    assert plant.x.shape[0] == steps + 1 and np.isfinite(plant.x).all()
    for r in reports.values():
        assert r.steps == steps and not r.isolations
        assert len(r.lateness) == 3 and r.lateness[2] >= 0.0


@pytest.mark.timeout(60)
def test_lockstep_robots_leave_when_the_plant_goes_instead_of_waiting() -> None:
    """No plant resume in lockstep (each step waits for every process): when the plant's
    token goes mid-run, every robot says why and stops (exit code 4) instead of waiting for
    a measurement that never comes."""
    spec = _spec(Mode.LOCKSTEP, duration=30.0, clear_faults=True)
    sc = spec.scenario

    async def main() -> list[ProcessBase]:
        team, procs = _team(spec)
        try:
            async with asyncio.timeout(40):
                await team.start(procs)
                await team.until(lambda: any(x.stamp >= 0.5 for x in team.status.values()))
                plant = team.tasks[0]
                plant.cancel()  # the plant's process is gone: its token goes with it
                await asyncio.gather(plant, return_exceptions=True)
                await asyncio.gather(*team.tasks[1:])  # every robot leaves by itself
        finally:
            await team.reap()
        lost = {e.sender for e in team.events if e.kind == "cut_off" and "lockstep" in e.cause}
        assert lost == set(sc.ids), team.events
        return procs

    robots = [p for p in asyncio.run(main()) if isinstance(p, AgentProcess)]
    assert all(r.cut_off for r in robots)  # fdir agent exits with EXIT_CUT_OFF


@pytest.mark.timeout(120)
@pytest.mark.parametrize("rule", ["rejoin", "refuse"])
def test_a_robot_restarted_while_its_team_runs_is_taken_back_or_refused_by_the_rule(
        rule: str) -> None:
    """Robot 5's process dies (its token goes with it, so each teammate excludes it) and a new
    process of robot 5 starts while the team runs. It gets no start: it asks its teammates'
    process queryables (``query_all`` on the bus, as over Zenoh) for the team's epoch, then
    whether they excluded it, and the scenario's rule decides. ``"rejoin"``: it asks them to
    take it back, they agree, it is a member everywhere again (Brain.rejoin, Brain.expect)
    and stays one past the warm-up after its return. ``"refuse"``: it says so and leaves
    (``fdir agent`` exits with code 3), the other four go on as a team of four."""
    spec = _spec(Mode.REALTIME, duration=60.0, clear_faults=True, rejoin=rule)
    sc = spec.scenario
    others = tuple(i for i in sc.ids if i != 5)

    def counter(name: str) -> object:
        return team.status[5].counters.get(name)

    def dropped_everywhere() -> bool:
        return all(i in team.status and 5 not in team.status[i].members for i in others)

    def member_everywhere() -> bool:
        # (Robot 5's own place only: on one loop shared by six processes, a loaded machine
        # can make a robot late enough for a teammate to isolate it, which is not this.)
        return (counter("restarted") is True and int(str(counter("rejoins"))) >= 1
                and all(5 in x.members and 5 not in x.isolated for x in team.status.values()))

    async def main() -> AgentProcess:
        try:
            async with asyncio.timeout(100):
                await team.start(procs)
                await team.until(lambda: len(team.status) == len(sc.ids)
                                 and all(x.stamp >= 1.0 for x in team.status.values()))
                team.tasks[-1].cancel()  # robot 5's process is gone, its token with it
                await team.until(dropped_everywhere)
                again = AgentProcess(spec, 5, team.transport)
                new = team.run(again)
                if rule == "rejoin":
                    await team.until(member_everywhere)
                    t_in = max(x.stamp for x in team.status.values())
                    quiet = sc.detection.warmup_s + 1.0
                    await team.until(lambda: all(x.stamp > t_in + quiet
                                                 for x in team.status.values()))
                    assert member_everywhere(), team.describe()
                    assert not new.done(), "a robot taken back stays in the team"
                else:
                    await new  # it leaves by itself
                    assert counter("restarted") is True and counter("excluded") is True
                team.stop()
                reporting = sc.ids if rule == "rejoin" else others
                await team.until(lambda: set(team.reports) >= set(reporting)
                                 and bool(team.plant))
        except TimeoutError:
            raise AssertionError(f"timed out; {team.describe()}; {team.events}") from None
        finally:
            await team.reap()
        return again

    team, procs = _team(spec)  # (the plant, then robots 1..5)
    again = asyncio.run(main())
    rejoined = {e.sender for e in team.events if e.kind == "rejoined" and e.subject == 5}
    for i in others:  # each excluded it once, for its lost token
        r = team.reports[i]
        causes = [c for (k, _), c in zip(r.isolations, r.causes, strict=True) if k == 5]
        assert len(causes) == 1 and causes[0] in COMM_CAUSES, (i, r.isolations, r.causes,
                                                               team.describe())
    if rule == "rejoin":
        assert not again.refused and again.rejoins == 1
        assert rejoined == set(sc.ids), team.events  # it, and each teammate took it back
        for i in sc.ids:
            assert 5 in team.reports[i].members, (i, team.reports[i].members, team.describe())
        assert any(n[0] == "rejoined" and n[2] == (5,) for n in team.reports[5].notes)
    else:
        assert again.refused and not rejoined  # fdir agent exits with EXIT_REFUSED
        refused = [e for e in team.events if e.kind == "refused" and e.sender == 5]
        assert refused and "rule refuse" in refused[0].cause, refused
        for i in others:
            assert 5 not in team.reports[i].members, (i, team.reports[i].members)
