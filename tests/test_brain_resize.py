"""Exclusion and resize (Section IV.D), and alignment of blocks by member id.

Robot 1 of a ring of 5 (neighbours 2 and 5) is made to isolate robot 5 with a crafted
residual (as in test_brain_isolation.py), then the resize rule decides when it drops block 5.
"""

from __future__ import annotations

import copy
from typing import cast

import numpy as np
import pytest
from fdir.agents.brain import Brain, Estimate, Resize, StepResult
from fdir.agents.params import Detection
from fdir.agents.topology import make_topology

from tests._brains import flat, team

DT = 0.01
IDS = (1, 2, 3, 4, 5)
X0 = np.array([[0.5, 0.0], [0.15, 0.48], [-0.4, 0.3], [-0.4, -0.3], [0.15, -0.48]])


def _approx(expected: float, tol: float | None = None) -> float:
    """``pytest.approx`` (absolute ``tol``) typed as the float it compares equal to.

    ``Resize.t`` is a ``float``; the approx object stands in for it in ``==`` comparisons.
    """
    return cast(float, pytest.approx(expected, abs=tol))


def robot(i: int = 1, **detection: float | str) -> Brain:
    topo = make_topology("ring", 5)
    det = Detection(**{"persistence_s": 0.2, "warmup_s": 1.0, "silence_s": 0.0, **detection})
    return team(topo, X0, detection=det, thresholds=flat(IDS, 1.0))[i]


def step_with(b: Brain, t: float, over: tuple[int, ...] = ()) -> StepResult:
    d = np.zeros_like(b.y_hat)
    for k in over:
        if k in b.members:
            d[b.members.index(k)] = (2.0, 0.0)
    est = Estimate(b.members, b.y_hat + d)
    res = b.step(t, b.x_hat()[b.members.index(b.id)], {2: est})
    return res


def isolate_5(b: Brain) -> tuple[float, list[tuple[float, StepResult]]]:
    """Drive until robot 5 is isolated; return t_d and the step results seen."""
    results: list[tuple[float, StepResult]] = []
    t = 0.0
    while not b.isolated:
        results.append((t, step_with(b, t, (5,))))
        t += DT
        assert t < 5.0
    return b.isolated[5], results


def test_paper_rule_keeps_the_full_vector_until_t_d_plus_delta() -> None:
    b = robot(resize="paper", delta_d_max=3.0)
    t_d, _ = isolate_5(b)
    t = t_d + DT
    published: list[tuple[float, StepResult]] = []
    while t < t_d + 5.0:
        res = step_with(b, t)
        published.append((t, res))
        t += DT
    resized = [(t, r) for t, r in published if r.resizes]
    assert len(resized) == 1
    _, res_r = resized[0]
    assert res_r.resizes == [Resize(1, 5, _approx(t_d + 3.0, 1e-9), (1, 2, 3, 4))]
    for t, r in published:
        if t + DT < t_d + 3.0 - 1e-9:  # estimate for t + dt still before t_d + delta
            assert r.estimate.members == IDS and r.estimate.y_hat.shape == (5, 2)
        else:
            assert r.estimate.members == (1, 2, 3, 4) and r.estimate.y_hat.shape == (4, 2)
    assert b.members == (1, 2, 3, 4)
    assert b.neighbours == (2,)
    assert b.U.shape == (4, 2) and b.last_residual.shape == (4, 2)
    assert len(b.threshold(10.0)) == 4


def test_resize_drops_exactly_the_isolated_row() -> None:
    b = robot(resize="paper", delta_d_max=0.5)
    t_d, _ = isolate_5(b)
    t = t_d + DT
    while True:
        twin = copy.deepcopy(b)
        twin._pending.clear()  # the same brain, never resizing
        res = step_with(b, t)
        step_with(twin, t)
        if res.resizes:
            break
        np.testing.assert_array_equal(b.y_hat, twin.y_hat)
        t += DT
    # The step that resized: the Euler update ran on five rows, then row 5 went.
    np.testing.assert_array_equal(b.y_hat, twin.y_hat[:4])
    np.testing.assert_array_equal(b.U, twin.U[:4])
    np.testing.assert_array_equal(b.last_residual, twin.last_residual[:4])
    assert res.estimate.members == (1, 2, 3, 4)
    np.testing.assert_array_equal(res.estimate.y_hat, twin.y_hat[:4])


def test_immediate_rule_resizes_in_the_isolation_step() -> None:
    b = robot(resize="immediate", delta_d_max=18.0)
    t_d, results = isolate_5(b)
    t_last, res = results[-1]
    assert t_last == pytest.approx(t_d)
    assert [(i.by, i.robot) for i in res.isolations] == [(1, 5)]
    assert res.resizes == [Resize(1, 5, _approx(t_d + DT), (1, 2, 3, 4))]
    assert res.estimate.members == (1, 2, 3, 4)
    assert b.neighbours == (2,)


def test_the_new_team_re_plans_a_square() -> None:
    b = robot(resize="immediate")
    isolate_5(b)
    off = b.formation.offsets(4, 2)
    # The 4-gon's offsets now drive u_hat: with x_hat on the slots, u_hat is the path velocity.
    b.y_hat = off.copy()
    b.U = np.zeros_like(off)
    before = b.U.copy()
    b.step(20.0, b.z.copy(), {})
    np.testing.assert_allclose((b.U - before) / DT, 0.0, atol=1e-12)  # hold path at 0


# ---- alignment by id ------------------------------------------------------------------------


def _quiet_step(b: Brain, received: dict[int, Estimate]) -> np.ndarray:
    b.step(0.0, b.x_hat()[b.members.index(b.id)], received)
    return b.last_residual.copy()


def test_neighbour_with_fewer_members_is_aligned_by_id() -> None:
    b = robot()  # five members, neighbours 2 and 5
    y = b.y_hat.copy()
    rng = np.random.default_rng(1)
    theirs = rng.normal(size=(4, 2))
    r = _quiet_step(b, {2: Estimate((1, 2, 3, 4), theirs)})
    np.testing.assert_allclose(r[:4], theirs - y[:4], atol=1e-12)
    np.testing.assert_allclose(r[4], 0.0, atol=1e-12)  # nobody told robot 1 about block 5


def test_ids_not_positions_decide_the_alignment() -> None:
    """A neighbour that dropped robot 2: its rows are (1, 3, 4, 5), not (1, 2, 3, 4)."""
    b = robot()
    y = b.y_hat.copy()
    theirs = np.arange(8.0).reshape(4, 2)
    full = np.arange(10.0).reshape(5, 2) + 100.0
    r = _quiet_step(b, {2: Estimate((1, 3, 4, 5), theirs), 5: Estimate(IDS, full)})
    expected = full - y
    for row, k in enumerate((1, 3, 4, 5)):
        expected[k - 1] += theirs[row] - y[k - 1]
    np.testing.assert_allclose(r, expected, atol=1e-12)


def test_a_resized_robot_reads_a_full_vector_by_id() -> None:
    b = robot(resize="immediate")
    isolate_5(b)
    assert b.members == (1, 2, 3, 4)
    y = b.y_hat.copy()
    full = np.arange(10.0).reshape(5, 2)
    r = _quiet_step(b, {2: Estimate(IDS, full)})
    np.testing.assert_allclose(r, full[:4] - y, atol=1e-12)


def test_estimates_of_matching_members_are_summed_as_the_consensus() -> None:
    b = robot()
    y = b.y_hat.copy()
    a2, a5 = np.full((5, 2), 1.0), np.full((5, 2), -3.0)
    r = _quiet_step(b, {2: Estimate(IDS, a2), 5: Estimate(IDS, a5)})
    np.testing.assert_allclose(r, (a2 - y) + (a5 - y), atol=1e-12)


def test_an_absent_neighbour_is_left_out() -> None:
    b = robot()
    y = b.y_hat.copy()
    a5 = np.full((5, 2), 2.0)
    r = _quiet_step(b, {5: Estimate(IDS, a5)})
    np.testing.assert_allclose(r, a5 - y, atol=1e-12)
