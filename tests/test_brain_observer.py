"""Observer (6): every block's estimation error decays at least at lambda; y_hat -> y.

Noise-free and fault-free, y = x - int u_nom is constant (docs/scheme.md §3), and since robot k's own
row of U integrates exactly the input the plant applies, y_k = x_k(0). The error of block k
stacked over the robots, y~*_k = [^1 y_hat_k - y_k; ...; ^N y_hat_k - y_k], obeys
d y~*_k/dt = -k_o (L + e_k e_k^T) y~*_k, so ||y~*_k(t)|| <= ||y~*_k(0)|| e^{-lambda t} with
lambda = k_o min_k lambda_min(L + e_k e_k^T) (agents/thresholds.decay_rate).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from fdir.agents.formation import SinePath
from fdir.agents.params import Gains
from fdir.agents.thresholds import decay_rate
from fdir.agents.topology import Topology, make_topology

from tests._brains import FloatArray, lockstep, team

DT = 0.01


def _run(
    kind: str, n_robots: int, dim: int, seconds: float, seed: int = 0
) -> tuple[Topology, FloatArray, FloatArray, FloatArray]:
    topo = make_topology(kind, n_robots)
    rng = np.random.default_rng(seed)
    x0: FloatArray = rng.uniform(-1.0, 1.0, (n_robots, dim))
    # The prior sits away from everybody: every block starts with a real error.
    prior = np.full(dim, 0.7)
    path = SinePath(start=(0.0,) * dim, velocity=(0.05,) + (0.0,) * (dim - 1))
    brains = team(topo, x0, path=path, prior=prior, gains=Gains(k_o=5.0))
    ids = topo.ids
    steps = round(seconds / DT)
    err = np.empty((steps + 1, n_robots))  # ||y~*_k|| per block k
    x = x0.copy()
    xhat_err = np.empty(steps + 1)

    def record(m: int) -> None:
        stacked = np.stack([brains[i].y_hat for i in ids])  # (robot i, block k, dim)
        err[m] = np.sqrt(((stacked - x0[None, :, :]) ** 2).sum(axis=(0, 2)))
        xhat = np.stack([brains[i].x_hat() for i in ids])
        xhat_err[m] = float(np.abs(xhat - x[None, :, :]).max())

    record(0)
    for m in range(steps):
        x, _ = lockstep(brains, x, m * DT, DT)
        record(m + 1)
    return topo, err, xhat_err, x


@pytest.mark.parametrize(
    ("kind", "n_robots", "dim"), [("ring", 4, 2), ("ring", 5, 2), ("line", 5, 2), ("line", 4, 3)]
)
def test_every_block_decays_at_least_at_lambda(kind: str, n_robots: int, dim: int) -> None:
    topo, err, _, _ = _run(kind, n_robots, dim, seconds=20.0)
    lam = decay_rate(topo, 5.0)
    t = np.arange(err.shape[0]) * DT
    bound = err[0][None, :] * np.exp(-lam * t)[:, None]
    assert np.all(err[0] > 0.1), "every block must start with an error for the test to mean much"
    # Explicit Euler at k_o dt = 0.05 contracts at least as fast as the continuous flow.
    excess = err - (1.0 + 1e-3) * bound - 1e-12
    assert excess.max() <= 0.0, f"block error above the e^(-lambda t) envelope by {excess.max()}"


@pytest.mark.parametrize(("kind", "n_robots"), [("ring", 5), ("line", 5)])
def test_lambda_is_the_slowest_rate_actually_seen(kind: str, n_robots: int) -> None:
    """The bound is tight: the slowest block decays at lambda (not much faster)."""
    topo, err, _, _ = _run(kind, n_robots, 2, seconds=30.0)
    lam = decay_rate(topo, 5.0)
    a, b = round(20.0 / DT), round(30.0 / DT)
    rates = -np.log(err[b] / err[a]) / (10.0)
    assert rates.min() == pytest.approx(lam, rel=0.03)


@pytest.mark.parametrize(("kind", "n_robots"), [("ring", 5), ("line", 5), ("ring", 4)])
def test_y_hat_converges_to_y_and_x_hat_to_x(kind: str, n_robots: int) -> None:
    topo, err, xhat_err, _ = _run(kind, n_robots, 2, seconds=40.0)
    lam = decay_rate(topo, 5.0)
    assert err[-1].max() < err[0].max() * math.exp(-lam * 40.0) * 1.01 + 1e-12
    assert err[-1].max() < 1e-2
    # x_hat = y_hat + U tracks the moving robots as well.
    assert xhat_err[-1] < 1e-2
    assert xhat_err[-1] < 1e-2 * xhat_err[0]
