"""Threshold (28), the decay rate lambda, and Appendix A's beta (38).

mu_k(t) = (2 d_i + delta_ik) ||y~*_k(0)|| e^{-lambda t} + (2 d_i + delta_ik) beta + delta_ik eta_bar
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
from fdir.agents.brain import Brain, Thresholds
from fdir.agents.formation import CentroidPath, Formation, HoldPath
from fdir.agents.params import Detection, Gains
from fdir.agents.thresholds import (
    analytic_beta,
    analytic_constants,
    decay_rate,
    lambda_min_tilde,
    min_feasible_k_o,
    transient_coefficients,
    y0_bound,
)
from fdir.agents.topology import Topology, make_topology
from fdir.cli.scenario.build import analytic_thresholds, eta_bar
from fdir.cli.scenario.model import ScenarioError, load_scenario
from fdir.cli.study.calibrate import resolve_thresholds

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"
ETA = 4 * 0.01 * math.sqrt(2)
PHI_D = 0.5


def literal_L_tilde(topo: Topology, dim: int) -> np.ndarray:
    """L~* = L (x) I_{Nn} + Pi*, Pi* = blockdiag(Pi_1, ..., Pi_N), built entry by entry."""
    n = topo.n_robots
    big = n * dim
    pi_star = np.zeros((n * big, n * big))
    for i in range(n):  # robot i's estimate is rows i*big .. ; Pi_i selects its block i
        for c in range(dim):
            r = i * big + i * dim + c
            pi_star[r, r] = 1.0
    return np.kron(topo.laplacian(), np.eye(big)) + pi_star


# ---- lambda ----------------------------------------------------------------------------------


@pytest.mark.parametrize(("n", "value"), [(4, 0.186), (5, 0.139)])
def test_lambda_on_the_paper_rings(n: int, value: float) -> None:
    topo = make_topology("ring", n)
    assert lambda_min_tilde(topo.laplacian()) == pytest.approx(value, abs=5e-4)
    for k_o in (1.0, 5.0, 12.5):
        assert decay_rate(topo, k_o) == pytest.approx(value * k_o, abs=5e-4 * k_o)


@pytest.mark.parametrize(
    ("kind", "n"), [("ring", 4), ("ring", 5), ("line", 5), ("star", 5), ("complete", 4)]
)
def test_lambda_min_tilde_is_that_of_the_literal_L_tilde_star(kind: str, n: int) -> None:
    topo = make_topology(kind, n)
    lit = float(np.linalg.eigvalsh(literal_L_tilde(topo, 2))[0])
    assert lambda_min_tilde(topo.laplacian()) == pytest.approx(lit, rel=1e-9)


def test_a_line_decays_slower_than_a_ring_slower_than_complete() -> None:
    rates = [decay_rate(make_topology(k, 5), 1.0) for k in ("line", "ring", "complete")]
    assert rates[0] < rates[1] < rates[2]


# ---- the coefficients of (28) --------------------------------------------------------------


def test_transient_and_constant_coefficients_on_a_ring() -> None:
    topo = make_topology("ring", 5)  # d_i = 2 everywhere
    y0, beta = 0.7, 0.03
    a = transient_coefficients(topo, 3, y0)
    c = analytic_constants(topo, 3, beta, ETA)
    assert a == pytest.approx({1: 4 * y0, 2: 4 * y0, 3: 5 * y0, 4: 4 * y0, 5: 4 * y0})
    assert c == pytest.approx(
        {1: 4 * beta, 2: 4 * beta, 3: 5 * beta + ETA, 4: 4 * beta, 5: 4 * beta}
    )


def test_coefficients_follow_each_robots_degree_on_a_star() -> None:
    topo = make_topology("star", 5)  # hub 1: d = 4; leaves: d = 1
    y0, beta = 1.0, 0.1
    assert transient_coefficients(topo, 1, y0) == pytest.approx({1: 9.0, 2: 8.0, 3: 8, 4: 8, 5: 8})
    assert transient_coefficients(topo, 4, y0) == pytest.approx({1: 2.0, 2: 2, 3: 2, 4: 3, 5: 2})
    leaf = analytic_constants(topo, 4, beta, ETA)
    assert leaf[4] == pytest.approx(3 * beta + ETA)
    assert leaf[2] == pytest.approx(2 * beta)


def test_y0_bound_stacks_the_other_robots_prior_error_and_own_noise() -> None:
    assert y0_bound(5, 0.6, 0.05) == pytest.approx(math.sqrt(4 * 0.36 + 0.0025))
    assert y0_bound(3, 1.0, 0.0) == pytest.approx(math.sqrt(2.0))


def test_brain_threshold_is_transient_times_exp_plus_constant() -> None:
    ids = (1, 2, 3)
    th = Thresholds({1: 0.5, 2: 0.1, 3: 0.2}, {1: 3.0, 2: 2.0, 3: 0.0}, 0.7)
    b = Brain(
        1, ids, (2, 3), Gains(), Detection(), Formation(), CentroidPath(HoldPath(), 2),
        th, 0.01, np.zeros(2), np.zeros(2),
    )  # fmt: skip
    for t in (0.0, 1.0, 10.0):
        e = math.exp(-0.7 * t)
        np.testing.assert_allclose(b.threshold(t), [0.5 + 3 * e, 0.1 + 2 * e, 0.2])


# ---- Appendix A ----------------------------------------------------------------------------


def test_paper_gains_on_a_4_ring_have_no_analytic_beta() -> None:
    topo = make_topology("ring", 4)
    res = analytic_beta(topo, 5.0, 2.0, 0.05, ETA, PHI_D)
    assert not res.feasible and res.beta is None
    k_min = 4 / ((2 - 1 / 4) * 0.18639)
    assert res.k_o_min == pytest.approx(k_min, rel=1e-3)
    assert "no solution" in res.detail
    assert f"k_o > {res.k_o_min:.3f}" in res.detail  # names the k_o that would work
    assert "k_o = 5" in res.detail


def test_min_feasible_k_o_is_below_the_specs_n_over_2_bound_only_by_the_ab_condition() -> None:
    topo = make_topology("ring", 5)
    lam = lambda_min_tilde(topo.laplacian())
    spec_bound = (5 / 2) / lam  # k_o lambda_min > N / 2
    assert min_feasible_k_o(topo, 2.0) > spec_bound
    assert min_feasible_k_o(topo, 1e6) == pytest.approx(spec_bound, rel=1e-5)


@pytest.mark.parametrize(("kind", "n"), [("ring", 4), ("ring", 5), ("line", 4)])
def test_just_below_and_just_above_min_feasible_k_o(kind: str, n: int) -> None:
    topo = make_topology(kind, n)
    k_min = min_feasible_k_o(topo, 2.0)
    below = analytic_beta(topo, 0.99 * k_min, 2.0, 0.05, ETA, PHI_D)
    assert not below.feasible and below.beta is None
    at = analytic_beta(topo, k_min, 2.0, 0.05, ETA, PHI_D)
    assert not at.feasible
    above = analytic_beta(topo, 1.01 * k_min, 2.0, 0.05, ETA, PHI_D)
    assert above.feasible, above.detail
    assert above.beta is not None and math.isfinite(above.beta) and above.beta > 0


def _check_solution(topo: Topology, k_o: float, K: float, G: float) -> float:
    """Recompute (38) and check (35)-(36) with the literal matrices at the optimiser's point."""
    res = analytic_beta(topo, k_o, K, G, ETA, PHI_D)
    assert res.feasible and res.beta is not None and res.eps is not None
    assert res.gamma5 is not None
    n, dim = topo.n_robots, 2
    e1, e2, e3, e4 = res.eps
    g5 = res.gamma5
    Lt = literal_L_tilde(topo, dim)
    size = Lt.shape[0]
    I = np.eye(size)
    rho1 = float(np.linalg.eigvalsh(k_o * Lt - e1 * I - I / g5)[0])
    assert rho1 > 0
    Ik, Ig = K * I, G * I
    Lam = np.block([[2 * Ik - e4 * I, -I], [-I, (2 - g5 * n) * I - e2 * I - e3 * I]])
    assert float(np.linalg.eigvalsh(Lam)[0]) > 0
    pi_star = Lt - np.kron(topo.laplacian(), np.eye(n * dim))
    g1 = n * float(np.linalg.eigvalsh(pi_star @ (I / e1) @ pi_star)[-1])
    g2 = float(np.linalg.eigvalsh(Ig @ (I / e2) @ Ig)[-1])
    g3 = n * float(np.linalg.eigvalsh(Ik @ (I / e3) @ Ik)[-1])
    g4 = n * float(np.linalg.eigvalsh(Ik @ (I / e4) @ Ik)[-1])
    beta = math.sqrt(((g1 + g3 + g4) * ETA**2 + g2 * PHI_D**2) / rho1)
    assert res.beta == pytest.approx(beta, rel=1e-6)
    return res.beta


@pytest.mark.parametrize(("kind", "n", "k_o"), [("ring", 4, 30.0), ("ring", 5, 50.0)])
def test_feasible_beta_satisfies_appendix_a(kind: str, n: int, k_o: float) -> None:
    _check_solution(make_topology(kind, n), k_o, 2.0, 0.05)


def test_beta_decreases_as_k_o_grows() -> None:
    topo = make_topology("ring", 4)
    k_min = min_feasible_k_o(topo, 2.0)
    betas = []
    for k_o in (1.05 * k_min, 20.0, 40.0, 160.0):
        res = analytic_beta(topo, k_o, 2.0, 0.05, ETA, PHI_D)
        assert res.feasible and res.beta is not None, res.detail
        betas.append(res.beta)
    assert all(a > b for a, b in itertools.pairwise(betas)), betas


def test_beta_grows_with_the_noise_bound_and_the_fault_rate() -> None:
    topo = make_topology("ring", 4)
    base = analytic_beta(topo, 40.0, 2.0, 0.05, ETA, PHI_D).beta
    noisier = analytic_beta(topo, 40.0, 2.0, 0.05, 2 * ETA, PHI_D).beta
    faster = analytic_beta(topo, 40.0, 2.0, 0.05, ETA, 4 * PHI_D).beta
    assert base is not None and noisier is not None and faster is not None
    assert noisier > base and faster > base


# ---- thresholds of a scenario --------------------------------------------------------------


def test_analytic_mode_at_the_paper_gains_is_refused_naming_k_o() -> None:
    sc = load_scenario(SCENARIOS / "paper_sim.toml")
    sc = sc.with_overrides(thresholds={"mode": "analytic"})
    with pytest.raises(ScenarioError, match=r"k_o = 5 .*any k_o > 12\.26"):
        analytic_thresholds(sc, sc.topology())
    with pytest.raises(ScenarioError, match=r"thresholds\.mode = 'analytic'"):
        resolve_thresholds(sc)


def test_analytic_mode_with_a_large_k_o_gives_formula_28() -> None:
    sc = load_scenario(SCENARIOS / "paper_sim.toml")
    sc = sc.with_overrides(**{"thresholds": {"mode": "analytic"}, "gains.k_o": 40.0})
    topo = sc.topology()
    th = resolve_thresholds(sc)
    eb = eta_bar(sc)
    beta = analytic_beta(topo, 40.0, 2.0, 0.05, eb, 0.5).beta
    assert beta is not None
    for i in topo.ids:
        assert th[i].source == "analytic"
        assert th[i].decay == pytest.approx(decay_rate(topo, 40.0))
        for k in topo.ids:
            coeff = 2 * 2 + (1 if i == k else 0)
            assert th[i].constant[k] == pytest.approx(coeff * beta + (eb if i == k else 0.0))
            assert th[i].transient[k] > 0


@pytest.mark.timeout(120)
def test_calibration_on_two_processes_equals_one_process() -> None:
    """The seeds' fault-free runs are independent and their maximum is order-free: on a
    process pool the calibration is the very same as one run after the other."""
    from fdir.cli.study.calibrate import calibrate

    sc = load_scenario(SCENARIOS / "team.toml").with_overrides(
        **{"duration": 4.0, "thresholds.seeds": 3, "thresholds.duration": 4.0,
           "thresholds.values": None, "thresholds.fingerprint": None})
    from fdir.cli.study.calibrate import share_pool

    from tests import _pool

    seen: list[tuple[int, int]] = []
    one = calibrate(sc, jobs=1)
    share_pool(None)  # a pool of its own, as `fdir calibrate` has (conftest.py shares one)
    try:
        two = calibrate(sc, progress=lambda n, of: seen.append((n, of)), jobs=2)
    finally:
        share_pool(_pool.pool)
    assert one == two == calibrate(sc, jobs=2)  # and on the session's shared pool
    assert seen == [(1, 3), (2, 3), (3, 3)]
    assert all(v > 0 for row in one.values for v in row)
