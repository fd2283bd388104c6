"""The robot and plant processes' loops on the in-memory bus (no Zenoh, no OS processes).

The very classes `fdir agent` and `fdir plant` run, each on its own MemoryBus participant
(every message encoded and decoded, as over the network), all in one asyncio loop. Readiness
comes from their liveliness tokens; the test plays the launcher (start, collect the reports,
stop).
"""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest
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


async def _run_team(spec: RunSpec) -> tuple[dict[int, Report], PlantReport]:
    sc = spec.scenario
    bus = MemoryBus()
    limits = Limits(max_robot=sc.team.robots, dim=sc.dim)

    def factory(name: str) -> Transport:
        return bus.transport(wire=True, limits=limits, name=name)

    procs: list[ProcessBase] = [PlantProcess(spec, factory)]
    procs += [AgentProcess(spec, i, factory) for i in sc.ids]
    ctl = bus.transport(name="launcher")
    want = {keys.alive(TEAM, "plant", 0)} | {keys.alive(TEAM, "robot", i) for i in sc.ids}
    up: set[str] = set()
    ready = asyncio.Event()
    reports: dict[int, Report] = {}
    plant: list[PlantReport] = []
    done = asyncio.Event()

    def on_alive(key: str, alive: bool) -> None:
        if alive:
            up.add(key)
        if up >= want:
            ready.set()

    def on_report(_key: str, msg: Message) -> None:
        if isinstance(msg, Report):
            reports[msg.sender] = msg
        elif isinstance(msg, PlantReport):
            plant.append(msg)
        if len(reports) == len(sc.ids) and plant:
            done.set()

    ctl.subscribe_liveliness(keys.alive_all(TEAM), on_alive)
    ctl.subscribe(keys.prefix(TEAM) + "/**", on_report)
    tasks = [asyncio.create_task(p.run()) for p in procs]
    try:
        async with asyncio.timeout(60):
            await ready.wait()
            ctl.publish(keys.control(TEAM), Control(action="start", epoch=time.time()))
            await done.wait()
            ctl.publish(keys.control(TEAM), Control(action="stop"))
            await asyncio.gather(*tasks)
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        ctl.close()
    return reports, plant[0]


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
    bus = MemoryBus()
    limits = Limits(max_robot=sc.team.robots, dim=sc.dim)

    def factory(name: str) -> Transport:
        return bus.transport(wire=True, limits=limits, name=name)

    plant = PlantProcess(spec, factory)
    robots = [AgentProcess(spec, i, factory) for i in sc.ids]
    ctl = bus.transport(name="launcher")
    want = {keys.alive(TEAM, "plant", 0)} | {keys.alive(TEAM, "robot", i) for i in sc.ids}
    up: set[str] = set()
    ready, running = asyncio.Event(), asyncio.Event()
    events: list[Event] = []

    def on_alive(key: str, alive: bool) -> None:
        if alive:
            up.add(key)
        if up >= want:
            ready.set()

    def on_msg(_key: str, msg: Message) -> None:
        if isinstance(msg, Status) and msg.stamp >= 0.5:
            running.set()  # the team steps
        elif isinstance(msg, Event):
            events.append(msg)

    ctl.subscribe_liveliness(keys.alive_all(TEAM), on_alive)
    ctl.subscribe(keys.prefix(TEAM) + "/**", on_msg)

    async def main() -> None:
        ptask = asyncio.create_task(plant.run())
        tasks = [asyncio.create_task(p.run()) for p in robots]
        try:
            async with asyncio.timeout(40):
                await ready.wait()
                ctl.publish(keys.control(TEAM), Control(action="start", epoch=time.time()))
                await running.wait()
                ptask.cancel()  # the plant's process is gone: its token goes with it
                await asyncio.gather(ptask, return_exceptions=True)
                await asyncio.gather(*tasks)  # every robot leaves by itself
        finally:
            for t in [ptask, *tasks]:
                t.cancel()
            await asyncio.gather(ptask, *tasks, return_exceptions=True)
            ctl.close()

    asyncio.run(main())
    assert all(r.cut_off for r in robots)  # fdir agent exits with EXIT_CUT_OFF
    lost = {e.sender for e in events if e.kind == "cut_off" and "lockstep" in e.cause}
    assert lost == set(sc.ids), events
