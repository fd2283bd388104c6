"""Isolation (24) with persistence, driven with crafted residuals.

Robot 1 of a ring of 5 (neighbours 2 and 5) hears only robot 2, whose estimate is made
to be robot 1's own plus D, and measures exactly its own x_hat: so its residual (22) is
exactly D, row by row. Every threshold is 1.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from fdir.agents.brain import Brain, Estimate, Isolation, StepResult, Thresholds
from fdir.agents.params import Detection
from fdir.agents.topology import make_topology

from tests._brains import flat, team

DT = 0.01
IDS = (1, 2, 3, 4, 5)


def robot1(thresholds: Thresholds | None = None, **detection: float | str) -> Brain:
    topo = make_topology("ring", 5)
    x0 = np.array([[0.5, 0.0], [0.15, 0.48], [-0.4, 0.3], [-0.4, -0.3], [0.15, -0.48]])
    det = Detection(**{"persistence_s": 0.5, "warmup_s": 2.0, "silence_s": 0.0, **detection})
    return team(topo, x0, detection=det, thresholds=thresholds or flat(IDS, 1.0))[1]


def drive(b: Brain, t: float, over: tuple[int, ...] = (), size: float = 2.0) -> StepResult:
    """One step at t with ||r_k|| = size for k in ``over`` and r_k = 0 for the others."""
    d = np.zeros_like(b.y_hat)
    for k in over:
        if k in b.members:
            d[b.members.index(k)] = (size, 0.0)
    est = Estimate(b.members, b.y_hat + d)
    own = b.x_hat()[b.members.index(b.id)]
    res = b.step(t, own, {2: est})
    np.testing.assert_allclose(b.residual_norms(), np.linalg.norm(d, axis=1), atol=1e-12)
    return res


def run(b: Brain, t0: float, seconds: float, over: tuple[int, ...]) -> list[Isolation]:
    out: list[Isolation] = []
    for m in range(round(seconds / DT)):
        out += drive(b, t0 + m * DT, over).isolations
    return out


def test_quiet_residuals_isolate_nobody() -> None:
    b = robot1()
    assert run(b, 0.0, 10.0, ()) == []
    assert b.isolated == {}


def test_over_threshold_shorter_than_persistence_does_not_isolate() -> None:
    b = robot1()
    t = 5.0
    for _ in range(5):  # bursts of 0.45 s over, each followed by one quiet step
        assert run(b, t, 0.45, (3,)) == []
        assert run(b, t + 0.45, DT, ()) == []
        t += 0.45 + DT
    assert b.isolated == {}


def test_over_threshold_for_the_persistence_time_isolates() -> None:
    b = robot1()
    run(b, 0.0, 5.0, ())
    found = run(b, 5.0, 1.0, (3,))
    assert len(found) == 1
    iso = found[0]
    assert (iso.by, iso.robot) == (1, 3)
    # 50 consecutive steps over (5.00 .. 5.49): decided on the 50th.
    assert iso.t == pytest.approx(5.0 + 0.5 - DT, abs=1e-9)
    assert b.isolated == {3: iso.t}


@pytest.mark.parametrize("persistence", [0.1, 0.5, 1.3])
def test_isolation_time_follows_persistence(persistence: float) -> None:
    b = robot1(persistence_s=persistence)
    found = run(b, 3.0, persistence + 0.5, (4,))
    assert [i.robot for i in found] == [4]
    assert found[0].t == pytest.approx(3.0 + persistence - DT, abs=1e-9)


def test_two_residuals_over_at_once_isolate_both() -> None:
    """(24') is block by block: two faults at once are two isolations, at the step each
    residual has been over for the persistence time (the paper's (24) isolated neither)."""
    b = robot1(delta_d_max=100.0)
    found = run(b, 3.0, 1.0, (3, 4))
    assert sorted(i.robot for i in found) == [3, 4]
    assert [i.t for i in found] == [pytest.approx(3.0 + 0.5 - DT, abs=1e-9)] * 2


def test_residuals_over_in_turn_build_no_streak() -> None:
    """Each block keeps its own streak: two residuals taking turns over their thresholds,
    each for less than the persistence time, isolate nobody."""
    b = robot1()
    t = 8.0
    for _ in range(20):
        assert run(b, t, 0.3, (3,)) == []
        assert run(b, t + 0.3, 0.3, (4,)) == []
        t += 0.6
    assert b.isolated == {}


def test_nothing_before_warmup() -> None:
    b = robot1(warmup_s=2.0)
    found = run(b, 0.0, 4.0, (5,))
    assert [i.robot for i in found] == [5]
    # The streak starts counting at warmup: 2.0 + 0.5 - dt, not 0.5 - dt.
    assert found[0].t == pytest.approx(2.0 + 0.5 - DT, abs=1e-9)


def test_an_isolated_robot_no_longer_competes() -> None:
    """After 3 is isolated, 3 and 4 both over is 'only 4 over' among the watched ones."""
    b = robot1(delta_d_max=100.0)
    run(b, 3.0, 1.0, (3,))
    found = run(b, 4.0, 1.0, (3, 4))
    assert [i.robot for i in found] == [4]
    assert set(b.isolated) == {3, 4}


def test_a_robot_can_find_itself_faulty_but_keeps_its_own_block() -> None:
    b = robot1(resize="immediate")
    found = run(b, 3.0, 2.0, (1,))
    assert [(i.by, i.robot) for i in found] == [(1, 1)]
    assert b.members == IDS


def test_threshold_transient_delays_isolation() -> None:
    """mu_k(t) = a e^{-lambda t} + c: a residual of 2 is under mu while a e^{-lambda t} > 1."""
    b = robot1(Thresholds(dict.fromkeys(IDS, 1.0), dict.fromkeys(IDS, 8.0), 1.0), warmup_s=0.0)
    found = run(b, 0.0, 5.0, (2,))
    # mu(t) = 1 + 8 e^{-t} < 2 from t = ln 8 = 2.079 s on, then 0.5 s of persistence.
    assert [i.robot for i in found] == [2]
    assert found[0].t == pytest.approx(np.log(8.0) + 0.5, abs=2 * DT)


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_the_python_screening_decides_as_numpy_does(dim: int,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """Brain._over and Brain._local_fault screen on Python floats and leave close calls to
    numpy: on residuals at, next to and far from the thresholds (the transient of (28)
    included, and an unwatched member) they name exactly what the numpy expressions name,
    and the close calls did go to numpy."""
    import fdir.agents.brain as brain_mod

    exact = [0]

    def counting(a: np.ndarray, axis: int) -> np.ndarray:
        exact[0] += 1
        out: np.ndarray = np.add.reduce(a, axis)
        return out

    monkeypatch.setattr(brain_mod, "_add_reduce", counting)
    rng = np.random.default_rng(dim)
    topo = make_topology("ring", 5)
    th = Thresholds(dict(zip(IDS, (0.3, 0.5, 0.7, 0.2, 0.4), strict=True)),
                    dict.fromkeys(IDS, 2.0), 1.5)
    b = team(topo, rng.normal(size=(5, dim)), thresholds=th)[1]
    b._watch[3] = False
    b._refresh_watch()
    for trial in range(400):
        t = float(rng.choice([0.5, 3.0, 30.0]))
        mu = b.threshold(t)
        scale = rng.choice([0.1, 1.0, 1.0 + 1e-15, 1.0 - 1e-15, 1.0 + 1e-10, 3.0], size=5)
        r = rng.normal(size=(5, dim))
        r *= (mu * scale / np.linalg.norm(r, axis=1))[:, None]
        if trial % 7 == 0:  # exactly on the threshold: r_k = (mu_k, 0, ...)
            r[trial % 5] = 0.0
            r[trial % 5, 0] = mu[trial % 5]
        sq = (r * r).sum(axis=1)
        over = (sq > mu * mu) & b._watch if t < b._transient_end else sq > b._mu_sq_watch
        assert b._over(t, r) == np.flatnonzero(over).tolist()
        v = r[trial % 5]
        lt = float(v @ v)
        for b._lt_sq in (lt, math.nextafter(lt, 0.0), math.nextafter(lt, 1.0), 2 * lt, lt / 2):
            assert b._local_fault(v.tolist()) == (float(v @ v) > b._lt_sq)
    assert 0 < exact[0] < 400
