"""Multi-process recovery (issue 8) on a real `fdir up` team (team.toml: 'agreement').

A hung robot (SIGSTOP keeps its zenoh liveliness token) is excluded by its silence; a stop
under a bad network still ends with every healthy robot on the same members. Readiness and
outcomes come from Status and Event messages (TeamMonitor), never a sleep; the team_env
fixture (tests/test_team_cli.py) kills every process group the test started.
"""

from __future__ import annotations

import os
import signal

import pytest
from fdir.cli.scenario.model import load_scenario
from fdir.cli.view.live import Snapshot

from tests.test_team_cli import TeamEnv, _why, monitor, team_env  # noqa: F401

pytestmark = pytest.mark.multiprocess


def _running(s: Snapshot) -> bool:
    return all(rv.status is not None for rv in s.robots.values())


def _skip_if_not_kept_up(s: Snapshot) -> None:
    """A robot whose ticks run seconds late looks silent to the others, rightly: on a
    machine that cannot keep up the outcome says nothing about the scheme (the summary of
    `fdir run` warns the same way)."""
    late = [rv.status.counters.get("lateness_p99_ms") for rv in s.robots.values()
            if rv.status is not None]
    worst = max((float(v) for v in late if isinstance(v, int | float)), default=0.0)
    if worst > 250.0:
        pytest.skip(f"the machine did not keep up: tick lateness p99 {worst:.0f} ms")


def _dropped_by_all(s: Snapshot, gone: int) -> bool:
    return all(
        (st_ := rv.status) is not None and gone in st_.isolated and gone not in st_.members
        for i, rv in s.robots.items() if i != gone
    )


@pytest.mark.timeout(150)
def test_a_hung_robot_is_excluded_by_its_silence(team_env: TeamEnv) -> None:  # noqa: F811
    silence = load_scenario("scenarios/team.toml").detection.silence_s
    state = team_env.up()
    victim = next(c for c in state.children if c.name == "robot 5")
    with monitor(state) as m:
        assert m.wait_for(_running, 30)
        os.kill(victim.pid, signal.SIGSTOP)
        # Its token stays (the process is alive, only stopped): the others go by silence.
        ok = m.wait_for(lambda s: _dropped_by_all(s, 5), silence + 30)
        if not ok:
            _skip_if_not_kept_up(m.snapshot())
        assert ok, _why(m.snapshot())
        events = " ".join(m.snapshot().events)
        for i in (1, 4):  # its neighbours at least; the others may be told by liveliness
            assert f"robot {i} isolated robot 5: communication fault" in events, events


@pytest.mark.timeout(180)
def test_a_stop_under_delay_and_loss_ends_with_the_same_members(
    team_env: TeamEnv,  # noqa: F811
) -> None:
    state = team_env.up()
    with monitor(state) as m:
        assert m.wait_for(_running, 30)
        r = team_env.fdir("net", "delay=200ms,loss=30%")
        assert r.returncode == 0, r.stdout + r.stderr
        r = team_env.fdir("inject", "3", "stop")
        assert r.returncode == 0, r.stdout + r.stderr
        ok = m.wait_for(lambda s: _dropped_by_all(s, 3), 60)
        snap = m.snapshot()
        if not ok or len({rv.status.members for rv in snap.robots.values()
                          if rv.status is not None}) > 2:
            _skip_if_not_kept_up(snap)
        assert ok, _why(snap)
        members = {rv.status.members for i, rv in snap.robots.items()
                   if i != 3 and rv.status is not None}
        assert members == {(1, 2, 4, 5)}, _why(snap)
