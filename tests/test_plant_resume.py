"""A plant started while its team runs resumes it (no processes: the resume itself).

The bodies start where the robots say they are (less an active sensor bias), a robot that
does not answer at the scenario's start; the faults are the old plant's (its journal, for
that run only) or, without a journal, the scenario's, and the log says live ones are lost.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import pytest
from fdir.cli.procs.base import team_epoch
from fdir.cli.procs.plant import PlantProcess
from fdir.cli.procs.runspec import RunSpec
from fdir.cli.scenario.model import load_scenario, packaged_scenario
from fdir.netem import keys
from fdir.netem.wire import Control, FaultAck, FaultCommand, ProcInfo
from fdir.plant.faults import FaultKind, FaultSpec


def _spec(faults: tuple[FaultSpec, ...] = ()) -> RunSpec:
    sc = load_scenario(packaged_scenario("team"))
    sc = sc.model_copy(update={"faults": faults})
    return RunSpec(scenario=sc, team="resume", mode="realtime", seed=sc.seed,
                   until_stopped=True)


def _info(robot: int, epoch: float, position: tuple[float, ...],
          isolated: tuple[int, ...] = (), causes: tuple[str, ...] = ()) -> ProcInfo:
    return ProcInfo(sender=robot, role="robot", robot=robot, pid=1, robots=(1, 2, 3, 4, 5),
                    dim=2, dt=0.01, status_hz=5.0, epoch=epoch, position=position,
                    isolated=isolated, causes=causes)


@pytest.fixture(autouse=True)
def _state(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FDIR_STATE", str(tmp_path))


def test_bodies_resume_where_the_robots_are_and_the_silent_ones_at_the_start(
        caplog: pytest.LogCaptureFixture) -> None:
    bias = FaultSpec(robot=2, kind=FaultKind.SENSOR_BIAS, t_start=0.0, value=(0.2, 0.0))
    p = PlantProcess(_spec((bias,)))
    start = p.plant.x
    epoch = time.time() - 12.0  # the team started 12 s ago
    where = {1: (1.0, 0.5), 2: (0.3, 0.9), 4: (-0.4, 1.1)}
    infos = {r: _info(r, epoch, xy, isolated=(5,), causes=("residual",))
             for r, xy in where.items()}
    infos[3] = _info(3, 0.0, (9.0, 9.0))  # a robot that never started: not believed
    with caplog.at_level(logging.WARNING, "fdir.plant"):
        p._resume(epoch, infos)
    x = p.plant.x
    assert np.allclose(x[0], where[1]) and np.allclose(x[3], where[4])
    assert np.allclose(x[1], np.subtract(where[2], (0.2, 0.0)))  # its sensor's bias
    assert np.allclose(x[2], start[2]) and np.allclose(x[4], start[4])
    assert p.resumed["at_start"] == [3, 5]
    assert 11.9 <= p.t <= 12.2 and p.k0 == round(p.t / 0.01)
    assert p.plant.faults == (bias,)  # no journal: the scenario's
    text = caplog.text
    assert "robots [3, 5] did not answer" in text
    assert "LOST" in text and "robots [5] for a residual fault" in text


def test_live_faults_come_back_from_the_journal_of_the_same_run_only() -> None:
    old = PlantProcess(_spec())
    epoch = time.time() - 5.0
    old.start = Control(action="start", epoch=epoch)
    ack = old._fault(keys.fault("resume"), FaultCommand(
        action="inject", robot=4, fault={"kind": "bias", "value": (0.1, 0.0)}))
    assert isinstance(ack, FaultAck) and ack.ok, ack
    assert old.journal_path.exists()
    live = old.plant.faults

    new = PlantProcess(_spec())
    new._resume(epoch, {1: _info(1, epoch, (0.0, 0.0))})
    assert new.plant.faults == live and new.resumed["journal"] is True

    other = PlantProcess(_spec())  # another run of a team of the same name
    other._resume(epoch + 100.0, {1: _info(1, epoch + 100.0, (0.0, 0.0))})
    assert other.plant.faults == () and other.resumed["journal"] is False

    new.start = Control(action="start", epoch=epoch)
    new._drop_journal()  # the run is over: nothing left to resume
    assert not new.journal_path.exists()


def test_a_team_runs_only_once_a_robot_has_stepped() -> None:
    """At a team's first start a teammate may answer with the epoch it has just received
    (t still 0) before this process has its own copy of the start: not a running team."""
    epoch = time.time()
    just_started = {1: _info(1, epoch, ()), 2: _info(2, 0.0, ())}
    assert team_epoch(just_started) is None
    stepped = {1: _info(1, epoch, (0.0, 0.0)).model_copy(update={"t": 0.01}),
               2: _info(2, epoch, ())}
    assert team_epoch(stepped) == epoch
