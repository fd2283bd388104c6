"""A transient outage of a robot's links, on the brains alone: team.toml's five robots (a
ring) with their calibrated thresholds, noise and the plant, stepped in lockstep by hand.

A link is known down once its far end is heard of through others but not directly for
``silence_s`` (Brain._check_links), and down until a direct message comes; a robot whose
every link is known down is cut off and parks. Such an outage may end: the robot must then
hear its links come up, be no longer cut, and rejoin the formation. Before the fix a cut
robot stopped listening and beating (its neighbours' links to it stayed down too), so it
stayed parked for good (tests/test_harden_procs.py's router restart: every robot cut at the
first step after a 3 s hold, the team 1.8 m off its shape 30 s later).

- ``hold``: every robot holds for 3.05 s (its process is cut off: no step, no message; the
  bodies stand), then the caller's reconnection grace counts every teammate as heard of
  (cli/procs/agent.py), as the robot processes do after a router restart. With
  Brain.hear_all (heard of, and each neighbour directly) no link goes down; with a grace
  that only writes ``heard`` (the processes' before the fix) every link goes down at once
  and every robot is cut at its first step back: they come back all the same.
- ``links``: messages 2 -> 1 and 3 -> 2 are lost for 3.5 s: robot 2 hears of 3 only through
  1, and 1 reports its link to 2 down: robot 2 is cut off, then back.
- ``down``: link 1-2 down for good: known down by both ends, nobody cut, nobody isolated.
"""

from __future__ import annotations

import numpy as np
import pytest
from fdir.agents.brain import Brain, Estimate, EstimateLike, Isolation, Note

from tests._brains import calibrated_team

T0, HOLD, LOSS, GRACE, END = 3.0, 3.05, 3.5, 5.0, 12.0
LOST = {(2, 1), (3, 2)}  # (from, to): the links mode's one-way losses
DOWN = {(1, 2), (2, 1)}


def _run(mode: str, grace: str = "hear_all"
         ) -> tuple[dict[int, Brain], float, list[Isolation], list[Note], set[int]]:
    """The brains at END, the formation's error then (m: the bodies' pairwise distances
    less the pentagon's), every isolation and note, and the robots ever cut off."""
    sc, topo, plant, brains, published = calibrated_team()
    inbox: dict[int, dict[int, EstimateLike]] = {i: {} for i in topo.ids}
    isolations: list[Isolation] = []
    notes: list[Note] = []
    ever_cut: set[int] = set()
    dt = sc.dt
    u = np.zeros((len(topo.ids), sc.dim))
    for k in range(round(END / dt)):
        t = k * dt
        xm = plant.measure(t)
        out: dict[int, Estimate] = {}
        for p, i in enumerate(topo.ids):
            b = brains[i]
            if mode == "hold" and T0 <= t < T0 + HOLD:
                u[p] = 0.0  # its process holds: no step, nothing sent; its body stands
                continue
            if mode == "hold" and T0 + HOLD <= t < T0 + HOLD + GRACE:
                if grace == "hear_all":
                    b.hear_all(t)
                else:  # heard of only, as the processes' grace was
                    for m in b.heard:
                        b.heard[m] = max(b.heard[m], t)
            for j in topo.neighbours(i):
                if (mode == "links" and T0 <= t < T0 + LOSS and (j, i) in LOST) or (
                        mode == "down" and t >= T0 and (j, i) in DOWN):
                    continue  # lost: the inbox keeps the last estimate that came
                inbox[i][j] = published[j]
            res = b.step(t, xm[p], dict(inbox[i]))
            u[p] = res.u
            isolations.extend(res.isolations)
            notes.extend(res.notes)
            out[i] = res.estimate
            if b.cut:
                ever_cut.add(i)
        published.update(out)
        plant.step(t, dt, u)
    q = plant.measure(END)
    o = np.asarray(sc.formation.offsets(len(topo.ids), sc.dim))
    dist = np.linalg.norm(q[:, None] - q[None], axis=2)
    want = np.linalg.norm(o[:, None] - o[None], axis=2)
    return brains, float(np.abs(dist - want).max()), isolations, notes, ever_cut


@pytest.mark.parametrize("mode, grace, cut", [
    ("hold", "hear_all", set()), ("hold", "heard", {1, 2, 3, 4, 5}), ("links", "", {2})])
def test_a_transient_outage_ends_with_every_link_up_and_the_team_in_formation(
        mode: str, grace: str, cut: set[int]) -> None:
    brains, off, isolations, notes, ever_cut = _run(mode, grace)
    assert ever_cut == cut
    assert {n.by for n in notes if n.kind == "cut"} == cut
    assert isolations == [], isolations  # nobody excluded over it, the cut robot neither
    for b in brains.values():
        assert b.members == (1, 2, 3, 4, 5) and b.excluded_at is None
        assert not b.cut and b.links_down == frozenset() and b.unreachable == frozenset()
    assert off < 0.05, off  # (0.029 m: the formation's error with no outage at all)


def test_a_link_down_for_good_stays_known_down() -> None:
    brains, off, isolations, notes, ever_cut = _run("down")
    assert brains[1].links_down == {2} and brains[2].links_down == {1}
    assert all(not b.links_down for i, b in brains.items() if i not in (1, 2))
    assert ever_cut == set() and isolations == [] and not notes
    assert off < 0.1, off  # (0.057 m: a ring less one link converges more slowly)
