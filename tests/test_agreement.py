"""Recovery (issue 8), in-process: the 'agreement' resize, silence, several faults, healing.

Short runs of the paper's experiment with the thresholds calibrated for it (resolved once
for the module and handed to shortened copies, as tests/test_brain_residuals.py does).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from fdir.agents.brain import Brain, Estimate, Thresholds
from fdir.agents.topology import TopologyKind
from fdir.cli.engine.exchange import TransportExchange
from fdir.cli.engine.inprocess import Recorder, RunResult, run_inprocess
from fdir.cli.scenario.build import Streams
from fdir.cli.scenario.model import Scenario, load_scenario
from fdir.cli.scenario.overrides import apply_overrides
from fdir.cli.study.calibrate import resolve_thresholds
from fdir.cli.study.summary import EXIT_CLEAN, EXIT_NOT_CLEAN, summarise

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"
# The module calibrates the experiment (shared with other tests in a full session) and a
# short star; on a loaded 2-core machine that alone can pass the default timeout.
pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def base() -> tuple[Scenario, dict[int, Thresholds]]:
    sc = load_scenario(SCENARIOS / "paper_experiment.toml")
    return sc, resolve_thresholds(sc)


def _run(
    base: tuple[Scenario, dict[int, Thresholds]],
    faults: list[str],
    duration: float,
    *,
    recorder: Recorder | None = None,
    exchange_cls: type[TransportExchange] | None = None,
    **over: Any,
) -> tuple[dict[str, Any], RunResult]:
    sc0, th = base
    sc = apply_overrides(sc0, clear_faults=True, faults=faults, duration=duration,
                         resize="agreement", **over)
    ex = None
    if exchange_cls is not None:
        ex = exchange_cls(sc, sc.topology(), Streams.from_seed(sc.seed).net_seed)
    res = run_inprocess(sc, th, recorder=recorder, exchange=ex)
    return summarise(sc, res), res


def test_two_near_simultaneous_stops_are_both_isolated_and_the_ring_heals(
    base: tuple[Scenario, dict[int, Thresholds]],
) -> None:
    """Two stops half a second apart: every healthy robot isolates both on its own
    residuals (24', block by block; the paper's (24) saw them over together and could
    isolate neither), and drops both in one resize; with healing robot 3 (between 2 and 4)
    stays in the team."""
    s, _ = _run(base, ["2:stop@40", "4:stop@40.5"], 60.0, heal=True)
    assert s["members_agree"] and s["member_sets"] == [[1, 3, 5]]
    assert not s["false_alarms"] and not s["missed"] and not s["wrong_exclusions"]
    assert not any(n["kind"] == "ambiguous" for n in s["notes"])
    healthy = {1, 3, 5}
    assert {(d["by"], d["robot"]) for d in s["isolations"] if d["by"] in healthy} == {
        (i, k) for i in healthy for k in (2, 4)}
    assert all(d["cause"] == "residual" for d in s["isolations"])
    _together_unless_later(s, healthy, 2, 4)
    assert s["excluded_told"] == [2, 4]
    assert s["outcome"] == "clean" and s["exit_code"] == EXIT_CLEAN
    assert s["graph"]["connected"]


def _together_unless_later(s: dict[str, Any], healthy: set[int], first: int,
                           second: int) -> None:
    """Agreement on sets: each healthy robot dropped ``second`` in the same resize as
    ``first``, unless nobody had isolated ``second`` yet when it dropped ``first`` (then a
    second resize; it could not have known)."""
    began = min(d["t"] for d in s["isolations"] if d["robot"] == second)
    for i in healthy:
        drops = {r["removed"]: r["t"] for r in s["resizes"] if r["robot"] == i}
        assert drops[first] == drops[second] or began > drops[first], (i, began, drops)


def test_without_healing_the_cut_is_reported(base: tuple[Scenario, dict[int, Thresholds]]) -> None:
    """Robot 3, between the two stopped robots, is left alone: it parks; robots 1 and 5 know
    from the graph that it is unreachable (not silent): no isolation of it, no false alarm,
    and the summary names what cut the graph."""
    s, _ = _run(base, ["2:stop@40", "4:stop@40.5"], 60.0)
    assert s["cut_off"] == [3]
    assert s["exit_code"] == EXIT_NOT_CLEAN and s["outcome"] == "not_clean"
    assert any("cut off" in p for p in s["problems"])
    assert not s["wrong_exclusions"] and not s["false_alarms"]
    assert not any(d["robot"] == 3 for d in s["isolations"])
    assert {(n["by"], tuple(n["robots"])) for n in s["notes"] if n["kind"] == "cut"} == {
        (1, (3,)), (5, (3,)), (3, (1, 5))}
    assert s["graph"]["components"] == [[1, 5], [3]]
    assert s["graph"]["cut_by"]["exclusions"] == [2, 4]
    assert any("--heal" in h for h in s["hints"])


def test_two_sequential_stops_leave_a_team_of_three_in_formation(
    base: tuple[Scenario, dict[int, Thresholds]],
) -> None:
    s, _ = _run(base, ["5:stop@15", "4:stop@35"], 60.0)
    assert s["member_sets"] == [[1, 2, 3]] and s["exit_code"] == EXIT_CLEAN
    for f in ("4", "5"):
        lat = s["detection_latency"][f]
        assert lat["by"] == 3 and lat["resized_by"] == 3
    assert s["task_error"]["formation_rms"] < 0.01


def test_a_mistaken_isolation_does_not_get_a_teammate_dropped(
    base: tuple[Scenario, dict[int, Thresholds]],
) -> None:
    """Robot 1 is forced to isolate healthy robot 3: nobody else has evidence, so nobody
    drops 3, robot 1 included (no majority at t_d + delta_d_max: 'unconfirmed')."""
    forced: list[float] = []

    def force(t: float, brains: dict[int, Brain]) -> None:
        if not forced and t >= 10.0:
            forced.append(t)
            brains[1].force_isolation(3, t)

    # delta_d_max = 18 s: the bound passes at 28 s.
    s, res = _run(base, [], 30.0, recorder=Recorder(force))
    assert forced and not res.resizes
    assert s["member_sets"] == [[1, 2, 3, 4, 5]]
    assert [(n["by"], n["kind"], n["robots"]) for n in s["notes"]] == [(1, "unconfirmed", [3])]


def test_an_unconfirmed_isolation_is_dropped_once_the_team_confirms_it(
    base: tuple[Scenario, dict[int, Thresholds]],
) -> None:
    """Robot 1's isolation of robot 3 (forced at 10 s) finds no majority at 28 s and stays
    'unconfirmed'; at 29 s robots 2, 4 and 5 isolate robot 3 too (teammates that saw it
    late: the healed star of 6 losing its hub and a leaf did that, docs/scheme.md 9.4).
    Robot 1 then drops robot 3 with them, not keep it for good: one member list."""
    done: set[float] = set()

    def force(t: float, brains: dict[int, Brain]) -> None:
        if 10.0 not in done and t >= 10.0:
            done.add(10.0)
            brains[1].force_isolation(3, t)
        if 29.0 not in done and t >= 29.0:
            done.add(29.0)
            for i in (2, 4, 5):
                brains[i].force_isolation(3, t)

    s, res = _run(base, [], 34.0, recorder=Recorder(force))
    assert [(n["by"], n["kind"], n["robots"]) for n in s["notes"]
            if n["kind"] == "unconfirmed"] == [(1, "unconfirmed", [3])]
    assert {(r.by, r.removed) for r in res.resizes} >= {(i, 3) for i in (1, 2, 4, 5)}
    assert {i: s["final_members"][str(i)] for i in (1, 2, 4, 5)} == {
        i: [1, 2, 4, 5] for i in (1, 2, 4, 5)}


class _Hangs(TransportExchange):
    """Robot 3's process hangs at 10 s: it publishes nothing from then on."""

    def publish(self, sender: int, step: int, stamp: float, estimate: Estimate) -> None:
        if sender == 3 and stamp > 10.0:
            return
        super().publish(sender, step, stamp, estimate)


def test_a_silent_robot_is_excluded_as_a_communication_fault(
    base: tuple[Scenario, dict[int, Thresholds]],
) -> None:
    s, _ = _run(base, [], 20.0, exchange_cls=_Hangs)
    silence = base[0].detection.silence_s
    iso = [d for d in s["isolations"] if d["robot"] == 3]
    assert {d["by"] for d in iso} == {1, 2, 4, 5}
    assert all(d["cause"] == "silence" and d["fault"] == "communication" for d in iso)
    assert all(10.0 + silence <= d["t"] <= 10.0 + silence + 1.0 for d in iso)
    assert s["communication_faults"]["3"]["causes"] == ["silence"]
    assert {tuple(m) for i, m in s["final_members"].items() if i != "3"} == {(1, 2, 4, 5)}


def test_star_hub_then_leaf_with_healing(base: tuple[Scenario, dict[int, Thresholds]]) -> None:
    """The hub stops, the leaves drop it and connect to each other; a leaf stops later and
    the others still isolate it and re-form (without healing they could not hear it)."""
    sc0, _ = base
    star = apply_overrides(sc0, robots=6, topology=TopologyKind.STAR).with_overrides(
        **{"thresholds.seeds": 2}
    )
    th = resolve_thresholds(star)
    s, _ = _run((star, th), ["1:stop@40", "3:stop@100"], 120.0, heal=True)
    assert s["member_sets"] == [[2, 4, 5, 6]]
    assert s["detection_latency"]["3"]["resized_by"] == 4
    assert s["exit_code"] == EXIT_CLEAN and s["graph"]["connected"]
    assert any(n["kind"] == "healed" for n in s["notes"])


class _TwoHang(TransportExchange):
    """Robots 3 and 4 (next to each other on team.toml's ring) hang at 4 s."""

    strip_comm = False

    def publish(self, sender: int, step: int, stamp: float, estimate: Estimate) -> None:
        if sender in (3, 4) and stamp > 4.0:
            return
        if self.strip_comm:  # as if nobody had said the isolations were communication faults
            estimate = Estimate(estimate.members, estimate.y_hat,
                                tuple((l, c, ()) for l, c, _ in estimate.verdicts),
                                estimate.heard, estimate.links)
        super().publish(sender, step, stamp, estimate)


class _TwoHangNoComm(_TwoHang):
    strip_comm = True


def _two_hang(exchange_cls: type[_TwoHang]) -> RunResult:
    from fdir.cli.scenario.build import thresholds_from_table

    sc = apply_overrides(load_scenario(SCENARIOS / "team.toml"), clear_faults=True,
                         duration=7.5)
    assert sc.detection.resize == "agreement" and sc.thresholds.values is not None  # type: ignore[union-attr]
    th = thresholds_from_table(sc, sc.topology(), sc.thresholds.values)  # type: ignore[union-attr]
    ex = exchange_cls(sc, sc.topology(), Streams.from_seed(sc.seed).net_seed)
    return run_inprocess(sc, th, exchange=ex)


def test_two_hung_neighbours_are_each_isolated_for_silence() -> None:
    """Robots 3 and 4 hang together. Each other robot knows the graph: next to each silent
    robot is a robot it hears of through robots it hears (2 next to 3, 5 next to 4), which
    would relay its heartbeats if it were alive; so both are communication faults, isolated
    by every other robot on its own evidence (no ambiguity) and dropped in one resize."""
    from fdir.agents.brain import COMM_CAUSES

    res = _two_hang(_TwoHang)
    assert not any(n.kind == "ambiguous" for n in res.notes), res.notes
    got = {(d.by, d.robot): d.cause for d in res.isolations if d.by in (1, 2, 5)}
    assert set(got) == {(i, k) for i in (1, 2, 5) for k in (3, 4)}, res.isolations
    assert set(got.values()) <= COMM_CAUSES
    for i in (1, 2, 5):
        assert len({z.t for z in res.resizes if z.by == i}) == 1, res.resizes
    assert {res.final_members[i] for i in (1, 2, 5)} == {(1, 2, 5)}


@pytest.mark.parametrize("exchange_cls, cause", [(_TwoHang, "silence"),
                                                 (_TwoHangNoComm, "agreement")])
def test_an_agreed_isolation_keeps_the_communication_cause_of_the_team(
        exchange_cls: type[_TwoHang], cause: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Robots that know only their neighbours (not the graph): robot 1, whose neighbours
    are 2 and 5, sees 3 and 4 go silent beyond them (ambiguous: either may only be cut off
    behind the other) and drops them on its teammates' agreement. Each of them saw silence,
    and the verdicts say so, so robot 1's cause is "silence" (a communication fault: the
    rejoin rule may take them back), not "agreement". Without that part of the verdicts the
    same run gives "agreement" (residual evidence: refused)."""
    from fdir.agents.brain import COMM_CAUSES
    from fdir.cli.engine import inprocess
    from fdir.cli.scenario.build import make_brain as made

    def without_graph(*args: Any, **kw: Any) -> Brain:
        b = made(*args, **kw)
        b._graph_known = False  # what it knows of the graph: its own links only
        b._graph = {b.id: set(b.neighbours), **{j: {b.id} for j in b.neighbours}}
        return b

    monkeypatch.setattr(inprocess, "make_brain", without_graph)
    res = _two_hang(exchange_cls)
    assert any(n.by == 1 and n.kind == "ambiguous" and n.robots == (3, 4) for n in res.notes)
    by1 = {d.robot: d.cause for d in res.isolations if d.by == 1}
    assert by1 == {3: cause, 4: cause}, res.isolations
    others = {(d.by, d.robot): d.cause for d in res.isolations if d.by in (2, 5)}
    assert set(others) == {(2, 3), (2, 4), (5, 3), (5, 4)}, res.isolations
    assert set(others.values()) <= COMM_CAUSES
    assert {res.final_members[i] for i in (1, 2, 5)} == {(1, 2, 5)}


def test_two_stops_at_once_on_a_complete_graph_reform_as_a_triangle() -> None:
    """`fdir up --robots 5 --topology complete`, then robots 1 and 2 stop together (as
    `fdir inject 1 stop` and `fdir inject 2 stop` within a second): every healthy robot
    isolates both, drops them in one resize, and the three re-form as a triangle."""
    sc = apply_overrides(load_scenario(SCENARIOS / "team.toml"), topology=TopologyKind.COMPLETE,
                         clear_faults=True, faults=["1:stop@10", "2:stop@10.6"], duration=40.0)
    res = run_inprocess(sc, resolve_thresholds(sc))
    s = summarise(sc, res)
    assert s["exit_code"] == EXIT_CLEAN, s["problems"]
    assert {(d["by"], d["robot"]) for d in s["isolations"] if d["by"] > 2} == {
        (i, k) for i in (3, 4, 5) for k in (1, 2)}
    assert s["member_sets"] == [[3, 4, 5]] and not s["false_alarms"]
    _together_unless_later(s, {3, 4, 5}, 1, 2)
    assert s["task_error"]["formation_rms"] < 0.01


def test_a_ring_of_six_cut_by_two_exclusions_is_a_diagnosis_not_false_alarms() -> None:
    """Without healing, dropping 2 and then 5 leaves {1, 6} and {3, 4}: each robot knows from
    the graph that the others are unreachable (no isolation for silence, no false alarm),
    all keep the same members (their slots of the square), and the summary names the
    components and what cut them, suggests --heal, and exits 4 (not 3)."""
    sc = apply_overrides(load_scenario(SCENARIOS / "team.toml"), robots=6, clear_faults=True,
                         faults=["2:stop@8", "5:stop@20"], duration=32.0)
    s = summarise(sc, run_inprocess(sc, resolve_thresholds(sc)))
    assert s["exit_code"] == EXIT_NOT_CLEAN, s["problems"]
    assert not s["false_alarms"] and not s["missed"] and not s["wrong_exclusions"]
    assert s["member_sets"] == [[1, 3, 4, 6]]
    assert s["graph"]["components"] == [[1, 6], [3, 4]]
    assert s["graph"]["cut_by"] == {"exclusions": [2, 5], "links": []}
    assert s["graph"]["members_agree_within_components"]
    assert any("cut by the exclusion of robots [2, 5]" in p for p in s["problems"])
    assert any("--heal" in h for h in s["hints"])
    assert {(n["by"], tuple(n["robots"])) for n in s["notes"] if n["kind"] == "cut"} == {
        (1, (3, 4)), (6, (3, 4)), (3, (1, 6)), (4, (1, 6))}


def test_a_link_down_that_cuts_the_graph_is_named() -> None:
    """Link 1-2 is down from the start and robot 5 stops: once 5 is dropped, robot 1 has no
    live link left. Robots 1 and 2 know the link is down (they hear of each other only
    through the others), robot 3 learns it from 2's estimates: robot 1 parks, cut off, and
    2 and 3 hold it unreachable, not silent. The summary names the link and the exclusion."""
    sc = apply_overrides(load_scenario(SCENARIOS / "team.toml"), clear_faults=True,
                         faults=["5:stop@8"], net=["1-2:down"], duration=20.0)
    s = summarise(sc, run_inprocess(sc, resolve_thresholds(sc)))
    assert s["exit_code"] == EXIT_NOT_CLEAN, s["problems"]
    assert not s["false_alarms"] and not s["wrong_exclusions"] and s["cut_off"] == [1]
    assert not any(d["by"] in (1, 2, 3) and d["robot"] in (1, 2) for d in s["isolations"])
    assert s["graph"]["cut_by"] == {"exclusions": [5], "links": [[1, 2]]}
    cut = {n["by"]: n["robots"] for n in s["notes"] if n["kind"] == "cut"}
    assert cut[1] == [2, 3, 4] and cut[2] == [1] and cut[3] == [1]


@pytest.mark.parametrize("rate, expect", [(0.002, "compensate"), (2.0, "isolate")])
def test_a_ramp_is_compensated_or_isolated_by_all_as_its_expect_says(
        rate: float, expect: str) -> None:
    """A ramp slower than the scheme's rate limit (docs/scheme.md §9.7) is compensated: the
    local test catches it before any residual can (the threshold floor), so nobody isolates
    it. Faster, its steady tracking error G rate is what the residuals see: every healthy
    robot isolates it. Never half-isolated."""
    from fdir.cli.scenario.build import ramp_rate_limit, thresholds_from_table

    sc = apply_overrides(load_scenario(SCENARIOS / "team.toml"), clear_faults=True,
                         faults=[f"2:ramp@8:rate={rate},0"], duration=40.0)
    assert ramp_rate_limit(sc) == pytest.approx(0.845, abs=0.001)
    assert sc.expect(sc.faults[0]) == expect
    th = thresholds_from_table(sc, sc.topology(), sc.thresholds.values)  # type: ignore[union-attr, arg-type]
    s = summarise(sc, run_inprocess(sc, th))
    assert s["faults"][0]["expect"] == expect
    assert s["exit_code"] == EXIT_CLEAN, s["problems"]
    by = {d["by"] for d in s["isolations"] if d["robot"] == 2}
    assert by == (set() if expect == "compensate" else {1, 3, 4, 5})
