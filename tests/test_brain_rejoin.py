"""Rejoining (the inverse of the resize), on the brains alone: team.toml's five robots with
their calibrated thresholds, noise and the plant, stepped in lockstep by hand so that one
robot can be cut off and brought back.

Robot 3 goes silent at 6 s (its process is stopped: it neither steps nor publishes, and its
body stops); its teammates exclude it by liveliness and agree to drop its block. At 12 s it
is back: it re-initialises (Brain.rejoin) and every teammate is told (Brain.expect). Each
then holds five blocks again, aligned by id, the formation is the pentagon again, and nobody
isolates anybody afterwards.
"""

from __future__ import annotations

import numpy as np
import pytest
from fdir.agents.brain import Brain, BrainError, Estimate, Isolation, Note
from fdir.cli.scenario.build import (
    make_brain,
    thresholds_from_table,
)
from fdir.cli.scenario.model import load_scenario
from fdir.plant.dynamics import Plant

from tests._brains import calibrated_team

GONE, BACK, END = 6.0, 12.0, 22.0
VICTIM = 3
#: The second stop ("excluded twice"): robot 1 sees the token go one step after the others.
AGAIN, LATE = 15.0, 1


def _run(rejoin: bool, again: bool = False,
         end: float = END) -> tuple[dict[int, Brain], Plant, list[Isolation], list[Note], float]:
    sc, topo, plant, brains, published = calibrated_team()
    isolations: list[Isolation] = []
    notes: list[Note] = []
    dt = sc.dt
    u = np.zeros((len(topo.ids), sc.dim))
    t_back = -1.0
    for k in range(round(end / dt)):
        t = k * dt
        xm = plant.measure(t)
        gone = GONE <= t < BACK or (again and t >= AGAIN) or (not rejoin and t >= BACK)
        if rejoin and t_back < 0 and t >= BACK:
            t_back = t
            # Excluded first: every teammate dropped its block, and it learnt so.
            assert all(b.members == (1, 2, 4, 5) for i, b in brains.items() if i != VICTIM)
            b3 = brains[VICTIM]
            notes.append(b3.rejoin(t, xm[VICTIM - 1], {j: published[j] for j in b3.neighbours
                                                       if j in published}, window=3.0))
            for i, b in brains.items():
                if i != VICTIM:
                    b.expect(VICTIM, t)
        out: dict[int, Estimate] = {}
        for p, i in enumerate(topo.ids):
            b = brains[i]
            if i == VICTIM and gone:
                u[p] = 0.0  # stopped: its body stops (the plant's on_gone)
                continue
            if i != VICTIM and (t == GONE + 0.5 or (
                    again and k == round((AGAIN + 0.5) / dt) + (LATE if i == 1 else 0))):
                isolations.extend(b.exclude(VICTIM, t))  # its liveliness token went
            # What its process is subscribed to: its graph neighbours, dropped ones too.
            inbox = {j: published[j] for j in topo.neighbours(i) if j in published
                     and not (j == VICTIM and gone)}
            res = b.step(t, xm[p], inbox)
            u[p] = res.u
            isolations.extend(res.isolations)
            notes.extend(res.notes)
            out[i] = res.estimate
        published.update(out)
        plant.step(t, dt, u)
    return brains, plant, isolations, notes, t_back


@pytest.fixture(scope="module")
def rejoined() -> tuple[dict[int, Brain], Plant, list[Isolation], list[Note], float]:
    return _run(rejoin=True)


def test_every_robot_holds_every_block_again_aligned_by_id(
        rejoined: tuple[dict[int, Brain], Plant, list[Isolation], list[Note], float]) -> None:
    brains, _plant, isolations, notes, _t_back = rejoined
    ids = (1, 2, 3, 4, 5)
    # It was excluded first: by liveliness, dropped by all (agreement).
    assert {iso.by for iso in isolations if iso.robot == VICTIM} == {1, 2, 4, 5}
    assert sorted(n.by for n in notes if n.kind == "rejoined") == [1, 2, 3, 4, 5]
    for b in brains.values():
        assert b.members == ids
        assert b.y_hat.shape == (5, 2) and b.U.shape == (5, 2)
        assert not b.isolated and b.excluded_at is None and not b.cut
        assert b.neighbours == brains[b.id]._topology_neighbours
        # The thresholds are the full team's calibrated ones again.
        np.testing.assert_array_equal(b.threshold(1e6),
                                      [b.thresholds.constant[k] for k in ids])
    # Blocks never mixed: each block agrees across the team (consensus), row by row.
    for q in range(5):
        rows = np.array([b.y_hat[q] for b in brains.values()])
        assert np.ptp(rows, axis=0).max() < 0.02, (q, rows)


def test_the_formation_is_the_pentagon_again_and_no_false_alarm(
        rejoined: tuple[dict[int, Brain], Plant, list[Isolation], list[Note], float]) -> None:
    brains, plant, isolations, notes, t_back = rejoined
    after = [iso for iso in isolations if iso.t >= t_back]
    assert after == [], after
    assert not [n for n in notes if n.t >= t_back and n.kind != "rejoined"]
    b = brains[1]
    x_d = b.reference.feedforward(END, b.members)  # k_c (c + offsets) + c_dot
    c, cd = b.reference.path(END)
    offsets = (x_d - cd) / b.gains.k_c - c
    assert offsets.shape == (5, 2)
    err = np.linalg.norm(plant.x - (c + offsets), axis=1)
    assert err.max() < 0.05, err  # every robot back on its slot of the pentagon


def test_excluded_twice() -> None:
    """Stopped, rejoined, stopped again: everybody excludes it both times and drops it at
    once, with the same members everywhere. Robot 1 sees the second token loss one step
    late, so robot 5 learns its confirmation in the step it drops robot 3's block, and
    robot 4 (its other neighbour is robot 3) hears of it only from an estimate of robot 5
    that no longer holds robot 3. Before the fix in Brain._listen, robot 4 took that for a
    verdict from before robot 3's return, ignored it, and kept robot 3 ("unconfirmed" at
    Delta_d,max: no majority); robot 2 dropped it only at Delta_d,max."""
    brains, _plant, isolations, notes, t_back = _run(rejoin=True, again=True, end=AGAIN + 1.5)
    first = {iso.by for iso in isolations if iso.robot == VICTIM and iso.t < t_back}
    second = [iso for iso in isolations if iso.robot == VICTIM and iso.t > AGAIN]
    assert first == {1, 2, 4, 5}
    assert {iso.by for iso in second} == {1, 2, 4, 5}
    assert {iso.cause for iso in second} == {"liveliness"}
    assert not [n for n in notes if n.kind == "unconfirmed"], notes
    for i, b in brains.items():
        if i != VICTIM:
            assert b.members == (1, 2, 4, 5), (i, b.members)
            # Dropped on the team's agreement, long before Delta_d,max (3 s) could do it.
            assert AGAIN + 0.5 < b.dropped[VICTIM] < AGAIN + 0.7, (i, b.dropped)


def test_refused_robot_stays_out_and_the_rest_keep_four() -> None:
    brains, _plant, _isolations, notes, _t = _run(rejoin=False, end=BACK + 2.0)
    assert all(b.members == (1, 2, 4, 5) for i, b in brains.items() if i != VICTIM)
    assert not [n for n in notes if n.kind == "rejoined"]


def test_a_robot_cannot_expect_itself_or_an_unknown_robot() -> None:
    sc = load_scenario("scenarios/team.toml")
    topo = sc.topology()
    th = thresholds_from_table(sc, topo, sc.thresholds.values)  # type: ignore[union-attr, arg-type]
    b = make_brain(sc, topo, 1, th[1], np.zeros(2))
    with pytest.raises(BrainError, match="itself"):
        b.expect(1, 1.0)
    with pytest.raises(BrainError, match="no threshold"):
        b.expect(9, 1.0)


def test_a_rejoining_robot_takes_no_members_from_an_excluded_neighbour() -> None:
    """Robot 4 comes back after robot 5 was excluded: robot 5 (its neighbour, parked) still
    holds the whole team, robot 3 holds (1, 2, 3). The members are robot 3's and its own:
    a neighbour the other neighbours no longer hold does not speak for the team."""
    sc = load_scenario("scenarios/team.toml")
    topo = sc.topology()
    th = thresholds_from_table(sc, topo, sc.thresholds.values)  # type: ignore[union-attr, arg-type]
    b = make_brain(sc, topo, 4, th[4], np.zeros(2))
    assert list(b.neighbours) == [3, 5]
    r3 = Estimate((1, 2, 3), np.ones((3, 2)), heard=(1.0, 1.0, 1.0))
    r5 = Estimate((1, 2, 3, 4, 5), np.full((5, 2), 9.0), heard=(1.0,) * 5)
    b.rejoin(1.0, np.array([0.5, 0.5]), {3: r3, 5: r5}, window=3.0)
    assert b.members == (1, 2, 3, 4)
    assert list(b.neighbours) == [3]
    assert np.allclose(b.y_hat, np.array([[1.0, 1.0], [1.0, 1.0], [1.0, 1.0], [0.5, 0.5]]))
    # Both neighbours members (the usual return): the members are everything they hold.
    b = make_brain(sc, topo, 4, th[4], np.zeros(2))
    r5 = Estimate((1, 2, 3, 5), np.ones((4, 2)), heard=(1.0,) * 4)
    b.rejoin(1.0, np.array([0.5, 0.5]), {3: Estimate((1, 2, 3, 5), np.ones((4, 2))), 5: r5},
             window=3.0)
    assert b.members == (1, 2, 3, 4, 5) and b.neighbours == (3, 5)
