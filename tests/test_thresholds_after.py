"""Thresholds after a resize (issue 8): ``[thresholds] after_resize = "calibrate"``.

Every team of N - 1 is calibrated (cli/scenario/calibrate.py ``calibrate_after``: the
full team's calibration runs, forked when a third of the way through, each continued
without one robot). Shown here on `fdir up`'s team (5-robot ring, a line once a robot is
dropped) with a short calibration (2 seeds of 20 s, as the other short tests): on a seed
the calibration never saw, fault-free runs continued without each robot in turn keep every
residual of the smaller team under its threshold with margin, and the brains use the
smaller team's own thresholds; the tables reach the robot processes unchanged.
"""

from __future__ import annotations

import math

import pytest
from fdir.agents.brain import Thresholds
from fdir.cli.procs.runspec import RunSpec, TeamThresholds, after_tables, attach_after
from fdir.cli.runners.inprocess import InProcessRun, run_inprocess
from fdir.cli.runners.summary import summarise
from fdir.cli.runners.sweep import Grid, SweepError, validate
from fdir.cli.scenario.calibrate import (
    cached_after,
    drop_time,
    headroom_after_drop,
    resolve_thresholds,
)
from fdir.cli.scenario.model import Scenario, load_scenario, packaged_scenario
from fdir.cli.scenario.overrides import apply_overrides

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


def test_every_team_of_n_minus_1_is_calibrated(
    team: tuple[Scenario, dict[int, Thresholds]],
) -> None:
    sc, th = team
    cal = cached_after(sc)
    assert cal.t_drop == pytest.approx(drop_time(sc)) and 2.0 < cal.t_drop < 20.0
    assert [t.removed for t in cal.teams] == [(l,) for l in sc.ids]
    for t in cal.teams:
        assert t.ids == tuple(i for i in sc.ids if i not in t.removed)
        assert all(0 < v < math.inf for row in t.values for v in row)
        for i, row in zip(t.ids, t.values, strict=True):
            assert th[i].after[frozenset(t.removed)] == dict(zip(t.ids, row, strict=True))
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


def test_the_summary_says_which_teams_ran_on_carried_over_thresholds(
    team: tuple[Scenario, dict[int, Thresholds]],
) -> None:
    sc, th = team
    run = apply_overrides(sc, faults=["5:stop@4", "4:stop@9"], duration=12.0)
    s = summarise(run, run_inprocess(run, th))
    assert s["member_sets"] == [[1, 2, 3]]
    # The team of four has its own thresholds; the team of three (N - 2) does not.
    assert s["thresholds_after_resize"] == {
        "rule": "calibrate", "teams_reached": [[4, 5], [5]], "carried_over": [[4, 5]]}


def test_the_tables_reach_the_processes_unchanged(
    team: tuple[Scenario, dict[int, Thresholds]],
) -> None:
    sc, th = team
    spec = RunSpec(scenario=sc).with_thresholds()
    assert len(spec.thresholds_after) == len(sc.ids)
    back = RunSpec.model_validate_json(spec.model_dump_json()).resolved_thresholds()
    for i in sc.ids:
        assert dict(back[i].constant) == dict(th[i].constant)
        assert {r: dict(v) for r, v in back[i].after.items()} == {
            r: dict(v) for r, v in th[i].after.items()}
    tables = after_tables(th)
    assert attach_after(th, tables).keys() == th.keys()
    assert all(isinstance(t, TeamThresholds) for t in tables)


def test_the_sweep_refuses_what_it_would_not_honour(
    team: tuple[Scenario, dict[int, Thresholds]],
) -> None:
    """Its cells calibrate the full team only: silently carrying over would mislabel a grid."""
    sc, _ = team
    with pytest.raises(SweepError, match="after_resize"):
        validate(sc, Grid(delays_ms=(0.0,), losses_pct=(0.0,)))
