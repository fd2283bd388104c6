"""Thresholds (28) and the Appendix A bound beta (38).

mu_k(t) = (2 d_i + delta_ik) ||y~*_k(0)|| e^{-lambda t} + (2 d_i + delta_ik) beta + delta_ik eta_bar

- lambda = k_o * min_k lambda_min(L + e_k e_k^T): block k of every robot's estimate obeys
  d y~*_k/dt = -k_o (L + e_k e_k^T) y~*_k (decoupled per block, docs/scheme.md §3), so its
  worst mode.
- beta from Appendix A, optimised over the free matrices. With K = k I, G = g I and E_j = eps_j I
  the constants of (35) are gamma_1 = N/eps_1, gamma_2 = g^2/eps_2, gamma_3 = N k^2/eps_3,
  gamma_4 = N k^2/eps_4, rho_1 = k_o lambda_min(L~*) - eps_1 - 1/gamma_5, and Lambda > 0 of (36)
  reads a = 2k - eps_4 > 0, b = 2 - gamma_5 N - eps_2 - eps_3 > 0, a b > 1.
  rho_1 > 0 needs gamma_5 > 1/(k_o lambda_min) and a b > 1 needs gamma_5 < (2 - 1/(2k))/N, so a
  solution exists iff k_o > N / ((2 - 1/(2k)) lambda_min(L~*)) (the N/2 bound of Lambda > 0
  alone, sharpened by the a b > 1 condition). :func:`analytic_beta` says so and names that
  k_o when it fails.

Calibrated thresholds keep the transient term of (28) and replace its constant part by the
largest residual seen in fault-free seeded runs times a stated margin (fdir's calibration;
docs/scheme.md §6).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from fdir.agents.topology import Topology
from numpy.typing import NDArray


class ThresholdError(ValueError):
    """Thresholds that cannot be built (e.g. Appendix A infeasible)."""


def lambda_min_tilde(laplacian: NDArray[np.float64]) -> float:
    """lambda_min(L~*) = min_k lambda_min(L + e_k e_k^T) (L~* is that, block-permuted)."""
    n = laplacian.shape[0]
    best = math.inf
    for k in range(n):
        m = laplacian.copy()
        m[k, k] += 1.0
        best = min(best, float(np.linalg.eigvalsh(m)[0]))
    return best


def decay_rate(topology: Topology, k_o: float) -> float:
    """lambda of (26)/(28): the slowest decay of any block's estimation error."""
    return k_o * lambda_min_tilde(topology.laplacian())


def min_feasible_k_o(topology: Topology, K: float) -> float:
    """Appendix A has a solution for every k_o strictly above this value."""
    lam = lambda_min_tilde(topology.laplacian())
    return topology.n_robots / ((2.0 - 1.0 / (2.0 * K)) * lam)


@dataclass(frozen=True)
class AnalyticResult:
    feasible: bool
    beta: float | None
    k_o_min: float
    lambda_min: float
    detail: str
    eps: tuple[float, float, float, float] | None = None
    gamma5: float | None = None


def analytic_beta(
    topology: Topology, k_o: float, K: float, G: float, eta_bar: float, phi_d: float
) -> AnalyticResult:
    """beta(eta_bar, phi_d) of (38), minimised over eps_1..eps_4 and gamma_5."""
    n_rob = topology.n_robots
    lam = lambda_min_tilde(topology.laplacian())
    k_min = min_feasible_k_o(topology, K)
    if k_o <= k_min:
        return AnalyticResult(
            False,
            None,
            k_min,
            lam,
            (
                f"Appendix A has no solution: k_o = {k_o:g} gives k_o*lambda_min(L~*) = "
                f"{k_o * lam:.3f}, it needs more than N/(2 - 1/(2K)) = "
                f"{n_rob / (2 - 1 / (2 * K)):.3f}; any k_o > {k_min:.3f} would give one"
            ),
        )
    from scipy.optimize import minimize

    c = k_o * lam
    g5_lo = 1.0 / c
    g5_hi = (2.0 - 1.0 / (2.0 * K)) / n_rob

    def unpack(v: NDArray[np.float64]) -> tuple[float, float, float, float, float]:
        # gamma_5 on (g5_lo, g5_hi) by a logistic, eps_j = exp(v_j). The optimiser's steps
        # can be huge near the feasibility bound: clip, so that exp neither overflows nor
        # underflows to an eps of 0.
        w = np.clip(v, -40.0, 40.0)
        g5 = g5_lo + (g5_hi - g5_lo) / (1.0 + math.exp(-w[4]))
        return math.exp(w[0]), math.exp(w[1]), math.exp(w[2]), math.exp(w[3]), g5

    def margins(v: NDArray[np.float64]) -> tuple[float, float, float, float]:
        e1, e2, e3, e4, g5 = unpack(v)
        rho1 = c - e1 - 1.0 / g5
        a = 2.0 * K - e4
        b = 2.0 - g5 * n_rob - e2 - e3
        return rho1, a, b, a * b - 1.0

    def beta_sq(v: NDArray[np.float64]) -> float:
        e1, e2, e3, e4, _ = unpack(v)
        rho1, a, b, ab = margins(v)
        if min(rho1, a, b, ab) <= 0:
            return 1e30
        g1, g2 = n_rob / e1, G * G / e2
        g3, g4 = n_rob * K * K / e3, n_rob * K * K / e4
        return ((g1 + g3 + g4) * eta_bar**2 + g2 * phi_d**2) / rho1

    # A start that is feasible however close k_o is to k_min: gamma_5 mid-interval, each eps
    # a fraction of the margin it eats into (rho_1 > 0, b > 0 and a b > 1 all hold).
    g5_mid = 0.5 * (g5_lo + g5_hi)
    slack = 2.0 - g5_mid * n_rob - 1.0 / (2.0 * K)  # > 0 since g5_mid < g5_hi
    q = 0.1 * (1.5 * K * slack) / (1.0 + 1.5 * K * slack)
    feasible_start = np.array(
        [
            math.log(0.5 * (c - 1.0 / g5_mid)),
            math.log(slack / 8.0),
            math.log(slack / 8.0),
            math.log(2.0 * K * q),
            0.0,
        ]
    )
    cons = [{"type": "ineq", "fun": (lambda v, i=i: margins(v)[i] - 1e-9)} for i in range(4)]
    best: tuple[float, NDArray[np.float64]] | None = None
    for e_start in (-6.0, -3.0, -1.0):
        for g_start in (-2.0, 0.0, 2.0):
            x0 = np.array([e_start, e_start, e_start, e_start, g_start])
            if beta_sq(x0) >= 1e30:
                x0 = np.array([math.log(1e-3 * c)] + [math.log(1e-3)] * 3 + [g_start])
            if beta_sq(x0) >= 1e30:
                x0 = feasible_start
            res = minimize(beta_sq, x0, method="SLSQP", constraints=cons, options={"maxiter": 500})
            val = beta_sq(res.x)
            if val < 1e30 and (best is None or val < best[0]):
                best = (val, res.x)
    if best is None:
        return AnalyticResult(False, None, k_min, lam, "optimiser found no feasible point")
    e1, e2, e3, e4, g5 = unpack(best[1])
    return AnalyticResult(
        True,
        math.sqrt(best[0]),
        k_min,
        lam,
        f"beta = {math.sqrt(best[0]):.4g} (eps = {e1:.3g}, {e2:.3g}, {e3:.3g}, {e4:.3g}; gamma_5 = {g5:.3g})",
        (e1, e2, e3, e4),
        g5,
    )


def transient_coefficients(topology: Topology, robot: int, y0_bound: float) -> dict[int, float]:
    """(2 d_i + delta_ik) ||y~*_k(0)|| for every k (the e^{-lambda t} term of (28))."""
    d = len(topology.neighbours(robot))
    return {k: (2 * d + (1 if k == robot else 0)) * y0_bound for k in topology.ids}


def analytic_constants(
    topology: Topology, robot: int, beta: float, eta_bar: float
) -> dict[int, float]:
    """(2 d_i + delta_ik) beta + delta_ik eta_bar for every k."""
    d = len(topology.neighbours(robot))
    return {
        k: (2 * d + (1 if k == robot else 0)) * beta + (eta_bar if k == robot else 0.0)
        for k in topology.ids
    }


def y0_bound(n_robots: int, start_radius: float, eta_bar: float) -> float:
    """||y~*_k(0)|| for a start area of radius ``start_radius`` about the prior.

    Robot k initialises its own block from its measurement (error <= eta_bar); every other
    robot starts block k at the prior, at most ``start_radius`` away; stacked over N robots.
    """
    return math.sqrt((n_robots - 1) * start_radius**2 + eta_bar**2)


def local_noise(sigma: float, dt: float, K: float, tau: float) -> float:
    """Standard deviation, per component, of the low-passed local innovation x_m - z that
    the local test of (15)-(18) compares with ``local_threshold``, for a healthy robot.

    With no fault, z of (16) tracks x exactly but for the noise: e = x_m - z is the noise
    eta high-passed by s / (s + K) (white, variance sigma^2 dt per step), and the test
    low-passes it with time constant ``tau``: its variance is sigma^2 dt / (2 tau (K tau + 1))
    (at most sigma^2: no filter).
    """
    if tau <= dt:
        return sigma
    return sigma * min(1.0, math.sqrt(dt / (2.0 * tau * (K * tau + 1.0))))


def local_floor(K: float, k_o: float, local_threshold: float, noise: float) -> float:
    """The smallest threshold (28) about another robot that a recoverable fault cannot
    cross before the local test starts compensating it.

    A slow fault phi on robot k (a ramp, a small bias) is uncompensated until the low-passed
    x_m - z passes ``local_threshold``: x_m - z is about phi / K for a slow phi, so the
    test fires once ||phi|| reaches K (local_threshold + 3 noise) at the latest (the noise
    pointing against the fault by 3 standard deviations). Meanwhile every robot's estimate
    of block k moves with y_k at the uncompensated velocity phi, so each robot's residual
    about k (22) is d(^i y_hat_k)/dt / k_o, about ||phi|| / k_o, a little less with the
    consensus lag. A threshold about k below K (local_threshold + 3 noise) / k_o lets the
    residuals see a recoverable fault before the local test does, and only at the robots
    with the lower thresholds: the fault ends half-isolated.
    """
    return K * (local_threshold + 3.0 * noise) / k_o


def as_table(values: Mapping[int, Mapping[int, float]], ids: tuple[int, ...]) -> list[list[float]]:
    return [[float(values[i][k]) for k in ids] for i in ids]
