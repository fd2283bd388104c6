"""The khepera team (unicycle plant, log-distance radio) as processes on the in-memory bus:
the lockstep run is the in-process run bit for bit, radio losses and a wheel fault injected
live included (no Zenoh, no OS processes: the very classes ``fdir agent`` / ``fdir plant``
run, every message encoded and decoded)."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest
from fdir.agents.params import CalibratedThresholds
from fdir.cli.engine.inprocess import run_inprocess
from fdir.cli.procs.runspec import Mode, RunSpec
from fdir.cli.scenario.model import load_scenario
from fdir.cli.scenario.overrides import apply_overrides
from fdir.cli.study.summary import render, summarise
from fdir.netem import keys
from fdir.netem.transport import MemoryTransport, Transport
from fdir.netem.wire import Control, FaultAck, FaultCommand, PlantReport, Report
from fdir.plant.faults import parse_fault_spec

from tests.test_procs_memory import TEAM, _team

WHEEL = "3:wheel_stop@3:wheel=left"


@pytest.mark.timeout(120)
def test_khepera_lockstep_on_the_memory_bus_is_the_inprocess_run() -> None:
    base = load_scenario("khepera")
    th = base.thresholds
    assert isinstance(th, CalibratedThresholds) and th.values is not None
    table = tuple(tuple(row) for row in th.values)  # the file's: no calibration here
    sc = apply_overrides(base, duration=8.0, clear_faults=True)
    spec = RunSpec(scenario=sc, thresholds=table, team=TEAM, mode=Mode.LOCKSTEP, seed=2)
    fault = parse_fault_spec(WHEEL, 2)
    acks: list[object] = []

    def inject(ctl: Transport) -> None:  # as `fdir inject 3 wheel_stop wheel=left --at 3`
        cmd = FaultCommand(action="inject", robot=3,
                           fault=fault.model_dump(mode="json", exclude_none=True))
        assert isinstance(ctl, MemoryTransport)
        acks.append(ctl.query(keys.fault(TEAM), cmd))

    async def run() -> tuple[dict[int, Report], PlantReport]:
        team, procs = _team(spec)
        want = {keys.alive(TEAM, "plant", 0)} | {keys.alive(TEAM, "robot", i) for i in sc.ids}
        try:
            async with asyncio.timeout(90):
                for p in procs:
                    team.run(p)
                await team.until(lambda: team.tokens >= want)
                inject(team.ctl)  # live, before the start: t_start = 3 s is still to come
                team.ctl.publish(keys.control(TEAM), Control(action="start", epoch=time.time()))
                await team.until(lambda: len(team.reports) == len(sc.ids) and bool(team.plant))
                team.stop()
                await asyncio.gather(*team.tasks)
        finally:
            await team.reap()
        return team.reports, team.plant[0]

    reports, plant = asyncio.run(run())
    assert isinstance(acks[0], FaultAck) and acks[0].ok, acks
    ref = apply_overrides(sc, faults=[WHEEL])
    res = run_inprocess(ref, spec.resolved_thresholds(), seed=spec.seed)
    steps = round(sc.duration / sc.dt)
    assert np.array_equal(plant.x, res.x.reshape(steps + 1, -1))  # bit for bit
    got = sorted((i, k, t) for i, r in reports.items() for k, t in r.isolations)
    assert got == sorted((d.by, d.robot, d.t) for d in res.isolations)
    # The live fault acted (robot 3 no longer follows its command), from 3 s on only.
    phi3 = np.linalg.norm(plant.phi.reshape(steps, 5, 2)[:, 2], axis=1)
    k3 = round(3.0 / sc.dt)
    assert phi3[:k3].max() < 0.01 < phi3[k3 + 50:].mean()
    links = {k: v for r in reports.values() for k, v in r.links.items()}
    lost = 0
    for link, counts in res.link_counters.items():
        for name in ("delivered", "dropped", "dropped_radio"):
            assert links[f"{link}.{name}"] == counts[name], (link, name)
        lost += counts["dropped_radio"]
    assert lost > 0  # the radio did lose messages, the same ones in both runs
    # The summary names the plant and counts the messages lost (the radio's among them).
    summary = summarise(ref, res)
    assert summary["plant"]["model"] == "unicycle"
    assert summary["plant"]["wheel_speed_max"] == 0.298
    msgs = summary["messages"]
    assert msgs["lost_radio"] == lost == msgs["lost"]
    assert msgs["loss_pct"] == pytest.approx(100 * lost / msgs["sent"], abs=1e-3)
    assert "unicycle" in render(summary) and "by the radio" in render(summary)


def test_a_session_counts_the_faults_injected_live() -> None:
    """``fdir up --record``: the plant's part keeps every fault it ran, the scenario's and the
    live ones; the session's summary expects the live ones too (else their isolations would
    be false alarms)."""
    from fdir.cli.record.parts import _live_faults, fault_rows

    sc = load_scenario("khepera")
    live = parse_fault_spec("3:wheel_stop@9.1:wheel=left", 2)
    rows = fault_rows([*sc.faults, live], sc)
    assert rows[1]["expect"] == "isolate" and rows[1]["label"] == "3:wheel_stop@9.1"
    assert _live_faults(sc, rows) == (live,)
