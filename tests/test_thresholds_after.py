"""Thresholds after a resize (issue 8): ``[thresholds] after_resize = "calibrate"``.

Every team of N - 1 and N - 2 is calibrated (cli/study/calibrate.py ``calibrate_after``:
the full team's calibration runs, forked a third of the way through and continued without
each robot, each of those forked again two thirds of the way through and continued without
each second robot). Shown here on `fdir up`'s team (5-robot ring, a line once a robot is
dropped) with a short calibration (2 seeds of 20 s, as the other short tests): on a seed
the calibration never saw, fault-free runs continued without each robot in turn keep every
residual of the smaller team under its threshold with margin; the brains use the smaller
team's own thresholds after one stop and after two; the summary says which teams had
their own; the tables reach the robot processes unchanged; and ``fdir sweep`` calibrates
its cells' smaller teams the same way.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from fdir.agents.brain import Thresholds
from fdir.cli.engine.inprocess import InProcessRun
from fdir.cli.procs.runspec import RunSpec, TeamThresholds, after_tables, attach_after
from fdir.cli.scenario.build import threshold_floor
from fdir.cli.scenario.model import Scenario, load_scenario, packaged_scenario
from fdir.cli.scenario.overrides import apply_overrides
from fdir.cli.study.calibrate import (
    AfterCalibration,
    after_depth,
    after_teams,
    cached_after,
    drop_time,
    drop_times,
    headroom_after_drop,
    resolve_thresholds,
    stays_connected,
)
from fdir.cli.study.summary import render, summarise
from fdir.cli.study.sweep import (
    Cell,
    Grid,
    Settings,
    calibrate_cell,
    cell_scenario,
    sweep,
    thresholds_for,
)
from fdir.netem.zconfig import free_port

from tests.test_sweep import ROOT, short_toml

# Largest ||r|| / mu allowed, before and after the drop: the thresholds hold with at least
# 25 % to spare. The calibration seeds reach 1 / margin = 0.4 by construction; seen on seed
# 1 here, drop at 6 s: 0.17 before, 0.45-0.48 after (0.48-0.55 carried over). The peaks
# are one-step noise spikes; isolation needs 0.5 s in a row over the threshold.
HEADROOM = 0.8


@pytest.fixture(scope="module")
def team() -> tuple[Scenario, dict[int, Thresholds]]:
    sc = load_scenario(packaged_scenario("team")).with_overrides(**{
        "thresholds.seeds": 2, "thresholds.duration": 20.0,
        "thresholds.after_resize": "calibrate"})
    return sc, resolve_thresholds(sc)


def test_every_team_of_n_minus_1_and_n_minus_2_is_calibrated(
    team: tuple[Scenario, dict[int, Thresholds]],
) -> None:
    sc, th = team
    cal = cached_after(sc)
    assert after_depth(sc) == cal.depth == 2
    assert cal.t_drops == drop_times(sc) == pytest.approx((8.0, 14.0))
    assert cal.t_drop == pytest.approx(drop_time(sc))
    # Every team of four (lines), and the teams of three that stay connected without
    # healing: two neighbours on the ring removed (two apart would leave one robot alone).
    adjacent = [(1, 2), (1, 5), (2, 3), (3, 4), (4, 5)]
    floor = threshold_floor(sc)
    assert 0.0 < floor < math.inf
    assert [t.removed for t in cal.teams] == [(l,) for l in sc.ids] + adjacent
    assert after_teams(sc) == {frozenset(t.removed) for t in cal.teams}
    assert not stays_connected(sc, (1, 3)) and stays_connected(sc, (1, 2))
    assert stays_connected(sc.with_overrides(**{"team.heal": True}), (1, 3))
    for t in cal.teams:
        assert t.ids == tuple(i for i in sc.ids if i not in t.removed)
        assert all(0 < v < math.inf for row in t.values for v in row)
        for i, row in zip(t.ids, t.values, strict=True):
            # The calibrated values, with the floor of the thresholds about other robots.
            assert th[i].after[frozenset(t.removed)] == {
                k: v if k == i else max(v, floor) for k, v in zip(t.ids, row, strict=True)}
    # The line left by a ring is not the ring: some thresholds differ from the full team's.
    full = {(i, k): th[i].constant[k] for i in sc.ids for k in sc.ids}
    assert any(v != full[i, k] for t in cal.teams
               for i, row in zip(t.ids, t.values, strict=True)
               for k, v in zip(t.ids, row, strict=True))


def test_the_smaller_teams_residuals_stay_under_their_thresholds(
    team: tuple[Scenario, dict[int, Thresholds]],
) -> None:
    sc, th = team
    seed = sc.seed  # not a calibration seed (those are 10000 and 10001)
    t_drop, duration = 6.0, 20.0  # not the calibration's drop time either
    seen = {}
    for l in sc.ids:
        before, after = headroom_after_drop(sc, th, (l,), seed, t_drop, duration)
        seen[l] = (round(before, 3), round(after, 3))
        assert 0.05 < before < HEADROOM and 0.05 < after < HEADROOM, seen


def test_a_resize_switches_to_the_smaller_teams_thresholds(
    team: tuple[Scenario, dict[int, Thresholds]],
) -> None:
    sc, th = team
    free = sc.model_copy(update={"faults": (), "duration": 8.0})
    run = InProcessRun(free, th, record_truth=False)
    run.advance(until=500)
    for i in (1, 2, 4, 5):
        run.brains[i].drop(3, 5.0)
    run.advance()
    for i in (1, 2, 4, 5):
        b = run.brains[i]
        assert b.members == (1, 2, 4, 5) and b.thresholds_for_team
        want = [th[i].after[frozenset({3})][k] for k in b.members]
        assert list(b.threshold(1e6)) == want
    # Without the smaller team's table, the full team's constants carry over (as before).
    carry = {i: Thresholds(t.constant, t.transient, t.decay, t.source) for i, t in th.items()}
    run = InProcessRun(free, carry, record_truth=False)
    run.advance(until=500)
    for i in (1, 2, 4, 5):
        run.brains[i].drop(3, 5.0)
    run.advance()
    b = run.brains[1]
    assert not b.thresholds_for_team
    assert list(b.threshold(1e6)) == [th[1].constant[k] for k in b.members]


def test_two_sequential_stops_run_on_the_n_minus_2_teams_own_thresholds(
    team: tuple[Scenario, dict[int, Thresholds]],
) -> None:
    sc, th = team
    sc2 = apply_overrides(sc, faults=["5:stop@4", "4:stop@9"], duration=12.0)
    run = InProcessRun(sc2, th)
    run.advance()
    s = summarise(sc2, run.result())
    assert s["member_sets"] == [[1, 2, 3]] and s["outcome"] == "clean", s["problems"]
    for i in (1, 2, 3):
        b = run.brains[i]
        assert b.members == (1, 2, 3) and b.thresholds_for_team
        assert list(b.threshold(1e6)) == [th[i].after[frozenset({4, 5})][k] for k in (1, 2, 3)]
    assert s["thresholds_after_resize"] == {
        "rule": "calibrate", "depth": 2, "teams_reached": [[5], [4, 5]],
        "own_thresholds": [[5], [4, 5]], "carried_over": []}
    # Calibrated one level only (after_resize_depth = 1), the team of three carries over,
    # and the summary says so.
    one = sc2.with_overrides(**{"thresholds.after_resize_depth": 1})
    th1 = {i: Thresholds(t.constant, t.transient, t.decay, t.source,
                         {r: v for r, v in t.after.items() if len(r) == 1})
           for i, t in th.items()}
    run = InProcessRun(one, th1)
    run.advance()
    assert not run.brains[1].thresholds_for_team
    s1 = summarise(one, run.result())
    assert s1["thresholds_after_resize"] == {
        "rule": "calibrate", "depth": 1, "teams_reached": [[5], [4, 5]],
        "own_thresholds": [[5]], "carried_over": [[4, 5]]}
    assert "carried over from the full team for the teams without [[4, 5]]" in render(s1)


def test_the_n_minus_2_teams_residuals_stay_under_their_thresholds(
    team: tuple[Scenario, dict[int, Thresholds]],
) -> None:
    """Two robots dropped one after the other (not at the calibration's times), seed 1."""
    sc, th = team
    carry = {i: Thresholds(t.constant, t.transient, t.decay, t.source) for i, t in th.items()}
    seen = {}
    for pair in ((5, 4), (3, 2)):  # two ways to a line of three
        before, own = headroom_after_drop(sc, th, pair, sc.seed, (6.0, 11.0), 20.0)
        _, carried = headroom_after_drop(sc, carry, pair, sc.seed, (6.0, 11.0), 20.0)
        seen[pair] = (round(before, 3), round(own, 3), round(carried, 3))
        assert 0.05 < before < HEADROOM and 0.05 < own < HEADROOM, seen
        assert own != carried, seen  # the team of three really has other thresholds


def test_the_tables_reach_the_processes_unchanged(
    team: tuple[Scenario, dict[int, Thresholds]],
) -> None:
    sc, th = team
    spec = RunSpec(scenario=sc).with_thresholds()
    assert len(spec.thresholds_after) == 5 + 5  # every team of N - 1, connected ones of N - 2
    back = RunSpec.model_validate_json(spec.model_dump_json()).resolved_thresholds()
    for i in sc.ids:
        assert dict(back[i].constant) == dict(th[i].constant)
        assert {r: dict(v) for r, v in back[i].after.items()} == {
            r: dict(v) for r, v in th[i].after.items()}
    tables = after_tables(th)
    assert attach_after(th, tables).keys() == th.keys()
    assert all(isinstance(t, TeamThresholds) for t in tables)


@pytest.mark.timeout(300)
def test_the_sweep_calibrates_its_cells_smaller_teams(tmp_path: Path) -> None:
    """A tiny grid (one cell, one seed; the stop of the paper's experiment at 8 s): the
    cell's calibration holds the smaller teams', the run uses them, the row says so, the
    file's margin gives the thresholds `fdir run` would use, and another margin rescales the
    smaller teams' too."""
    short = load_scenario(short_toml(tmp_path)).with_overrides(**{
        "thresholds.after_resize": "calibrate"})
    grid = Grid(delays_ms=(0.0,), losses_pct=(0.0,), policies=("agreement",), seeds=1)
    res = sweep(short, grid, tmp_path / "out", Settings(settle_s=1.0, window_s=2.0,
                                                         tail_s=12.0), jobs=1)
    assert not res.failed and res.calibrated == 1
    (row,) = res.rows
    assert row["after_resize"] == "calibrate" and row["thresholds_carried_over"] == []
    assert row["isolated_by_all"] and row["false_alarms"] == 0
    assert res.cells[0]["thresholds_carried_runs"] == 0
    cell = Cell(0.0, 0.0)
    cal = calibrate_cell(short, cell)  # from the cache now
    assert len(cal["after"]["teams"]) == 5 + 5
    sc = cell_scenario(short, cell)
    at_file, at_3 = thresholds_for(sc, cal, 2.5), thresholds_for(sc, cal, 3.0)
    assert at_file == resolve_thresholds(sc)  # the file's margin: what `fdir run --net` uses
    # Another margin rescales the smaller teams' thresholds as it does the full team's (the
    # calibrated values; the floor of the thresholds about the others stays).
    assert len(at_3[1].after) == 4 + 3  # robot 1 is in 4 teams of four, 3 of three
    after = AfterCalibration.from_json(cal["after"])
    raw_file, raw_3, floor = after.tables(2.5), after.tables(3.0), threshold_floor(sc)
    for i, t in at_3.items():
        for removed, row in t.after.items():
            assert raw_3[i][removed] == pytest.approx(
                {k: v * 3.0 / 2.5 for k, v in raw_file[i][removed].items()}, rel=1e-12)
            assert row == {k: v if k == i else max(v, floor)
                           for k, v in raw_3[i][removed].items()}


@pytest.mark.multiprocess
@pytest.mark.timeout(300)
def test_lockstep_on_the_smaller_teams_thresholds_equals_inprocess(tmp_path: Path) -> None:
    """Two sequential stops: the processes get the teams of four and three's tables through
    the run's spec and decide bit for bit as the in-process run does (one short calibration,
    1 seed of 12 s, made by the first run and taken from the session's cache by the second)."""
    from tests.test_distributed import SAME, fdir_json, inprocess_json

    text = (ROOT / "scenarios" / "team.toml").read_text()
    head, _, _ = text.partition("[thresholds]")
    path = tmp_path / "team_after.toml"
    path.write_text(head + '[thresholds]\nmode = "calibrated"\nmargin = 2.5\nseeds = 1\n'
                    'seed_base = 10000\nduration = 12\nafter_resize = "calibrate"\n')
    args = (str(path), "--fault", "5:stop@4", "--fault", "4:stop@8", "--duration", "11",
            "--resize", "agreement")
    inproc = inprocess_json(*args)
    lock = fdir_json(*args, "--mode", "lockstep", "--port", str(free_port()), timeout=250,
                     env_dir=tmp_path)
    assert inproc["thresholds_after_resize"]["own_thresholds"] == [[5], [4, 5]]
    assert inproc["outcome"] == "clean", inproc["problems"]
    assert lock["calibration_s"] == 0.0  # the first run's calibration, from the cache
    for key in (*SAME, "links", "notes", "outcome", "thresholds_after_resize"):
        assert lock[key] == inproc[key], key
