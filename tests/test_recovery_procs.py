"""Recovery (issue 8) across real processes, realtime: the in-process cases of
tests/test_agreement.py, each robot and the plant its own OS process over Zenoh.

- two sequential stops: both excluded, and the team of N - 2 is in formation;
- a star's hub stops, then a leaf, with healing: the leaves connect to each other, still
  isolate the leaf and re-form;
- a robot forced to isolate a healthy teammate (``RunSpec.forced_isolations``, a drill):
  under 'agreement' nobody drops it.

Short runs of `fdir up`'s team (scenarios/team.toml: 'agreement', resize bound 3 s,
warm-up 2 s) with the faults soon after the warm-up, at twice real time. The thresholds are
the file's calibrated ones (the 5-robot ring) or, for the star, a 2-seed calibration as in
the other short tests (tests/_short.py). Every run goes through ``run_distributed``: it
waits for each process's Report (a message, never a sleep), has a timeout, and the
launcher reaps every child even when the test fails. A robot whose ticks ran late acted
on stale estimates, so the recovery checks need a run that kept up; one that did not must
say so, with a summary that tells one story, and the checks it failed are named in a
warning (tests/_realtime.py), never skipped in silence.
"""

from __future__ import annotations

import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from fdir.agents.topology import TopologyKind
from fdir.cli.engine.result import RunResult, task_errors
from fdir.cli.launch.distributed import run_distributed
from fdir.cli.procs.runspec import ForcedIsolation, Mode
from fdir.cli.scenario.model import Scenario, load_scenario, packaged_scenario
from fdir.cli.scenario.overrides import apply_overrides
from fdir.cli.study.calibrate import resolve_thresholds
from fdir.cli.study.summary import EXIT_NOT_CLEAN, summarise
from fdir.netem.zconfig import free_port

from tests._realtime import assert_clean_but_for_lateness, assert_says_it_did_not_keep_up

pytestmark = pytest.mark.multiprocess

SPEED = 2.0  # simulated seconds per wall second
FORMATION_M = 0.01  # formation RMS over the last 2 s (seen: in-process 0.0008-0.0013 m, realtime 0.0038 m)


def _team(**over: Any) -> Scenario:
    return apply_overrides(load_scenario(packaged_scenario("team")), clear_faults=True, **over)


def _run(sc: Scenario, table_from: Scenario, tmp_path: Path,
         forced: tuple[ForcedIsolation, ...] = ()) -> tuple[dict[str, Any], RunResult]:
    """``sc`` across processes, realtime, with the thresholds calibrated for ``table_from``
    (the same team, shape and network: only faults and duration differ)."""
    th = resolve_thresholds(table_from)
    ids = sc.ids
    table = tuple(tuple(th[i].constant[k] for k in ids) for i in ids)
    res = run_distributed(sc, table, mode=Mode.REALTIME, seed=sc.seed, port=free_port(),
                          speed=SPEED, workdir=tmp_path, timeout=60.0 + sc.duration / SPEED,
                          forced_isolations=forced)
    return summarise(sc, res, mode="realtime"), res


def _check(s: dict[str, Any], checks: Callable[[], None]) -> None:
    """``checks()`` must pass on a run that kept up. On one that did not, they are still
    run; what fails is named in a warning, and the run must say it did not keep up."""
    try:
        checks()
    except AssertionError as exc:
        if s.get("kept_up") is not False:
            raise
        failed = traceback.extract_tb(exc.__traceback__)[-1]
        assert_says_it_did_not_keep_up(
            s, f"the recovery checks at --speed {SPEED}, from the first that failed on stale "
               f"estimates (line {failed.lineno}: {failed.line})")


@pytest.mark.timeout(150)
def test_two_sequential_stops_leave_a_team_of_three_in_formation(tmp_path: Path) -> None:
    base = _team()
    sc = _team(faults=["5:stop@4", "4:stop@9"], duration=14.0)
    s, res = _run(sc, base, tmp_path)

    def checks() -> None:
        assert s["member_sets"] == [[1, 2, 3]], s["problems"]
        for f in (4, 5):  # every healthy robot isolated each, on its own residuals
            by = {d["by"]: d["cause"] for d in s["isolations"] if d["robot"] == f}
            assert {1, 2, 3} <= set(by) <= {1, 2, 3, 4}, s["isolations"]
            assert set(by.values()) == {"residual"}, s["isolations"]
            lat = s["detection_latency"][str(f)]
            assert lat["by"] == 3 and lat["resized_by"] == 3, lat
        assert not s["false_alarms"] and not s["missed"] and not s["wrong_exclusions"], s
        assert s["excluded_told"] == [4, 5], s["notes"]
        assert_clean_but_for_lateness(s)
        assert s["thresholds_after_resize"] == {
            "rule": "carry", "depth": 0, "teams_reached": [[5], [4, 5]], "own_thresholds": [],
            "carried_over": [[5], [4, 5]]}
        # The last resize is about 1.5 s after the second stop: the triangle has formed.
        assert max(r["t"] for r in s["resizes"]) < sc.duration - 3.0, s["resizes"]
        formation = task_errors(sc, res, window=2.0)[1]
        assert formation < FORMATION_M, formation

    _check(s, checks)


@pytest.mark.timeout(150)
def test_star_hub_then_leaf_with_healing(tmp_path: Path) -> None:
    """The hub stops; the leaves (whose only neighbour it was) drop it and connect to each
    other over subscriptions made at run time; a leaf stops later, and the others, who now
    hear only each other, isolate it too and re-form."""
    star = _team(robots=6, topology=TopologyKind.STAR, heal=True).with_overrides(
        **{"thresholds.seeds": 2, "thresholds.duration": 20.0})
    sc = apply_overrides(star, faults=["1:stop@4", "3:stop@12"], duration=20.0)
    s, res = _run(sc, star, tmp_path)

    def checks() -> None:
        assert s["member_sets"] == [[2, 4, 5, 6]], s["problems"]
        assert {d["by"] for d in s["isolations"] if d["robot"] == 1} == {2, 3, 4, 5, 6}, s
        # Robot 3 is isolated by the other leaves: they can only hear it through healing.
        assert {d["by"] for d in s["isolations"] if d["robot"] == 3} == {2, 4, 5, 6}, s
        assert s["detection_latency"]["3"]["resized_by"] == 4
        healed = {n["by"] for n in s["notes"] if n["kind"] == "healed"}
        assert healed == {2, 3, 4, 5, 6}, s["notes"]
        assert not s["false_alarms"] and not s["wrong_exclusions"] and not s["cut_off"], s
        assert s["graph"]["connected"] and len(s["graph"]["edges"]) == 6, s["graph"]
        assert_clean_but_for_lateness(s)
        formation = task_errors(sc, res, window=2.0)[1]
        assert formation < FORMATION_M, formation

    _check(s, checks)


@pytest.mark.timeout(150)
def test_a_mistaken_isolation_does_not_get_a_teammate_dropped(tmp_path: Path) -> None:
    """Robot 1 is forced to isolate healthy robot 3 at 4 s. Nobody else has evidence, so
    nobody drops 3; at 4 s + delta_d_max (3 s) robot 1 finds no majority and reports its
    isolation as unconfirmed, and keeps 3."""
    base = _team()
    sc = _team(duration=8.0)
    bound = sc.detection.delta_d_max
    s, _ = _run(sc, base, tmp_path, forced=(ForcedIsolation(by=1, robot=3, at=4.0),))

    def checks() -> None:
        assert [(d["by"], d["robot"], d["t"]) for d in s["isolations"]] == [(1, 3, 4.0)], s
        assert not s["resizes"] and s["member_sets"] == [[1, 2, 3, 4, 5]], s
        notes = [(n["by"], n["kind"], n["robots"]) for n in s["notes"]]
        assert notes == [(1, "unconfirmed", [3])], notes
        (t_note,) = [n["t"] for n in s["notes"]]
        assert t_note == pytest.approx(4.0 + bound, abs=0.02)
        # Said, not hidden: the forced verdict is a false alarm, and the run is not clean.
        assert [(d["by"], d["robot"]) for d in s["false_alarms"]] == [(1, 3)]
        assert s["exit_code"] == EXIT_NOT_CLEAN and not s["wrong_exclusions"], s["problems"]

    _check(s, checks)
