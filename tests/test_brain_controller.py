"""Controller (13): the brain's x_d form equals the literal J^+ expression; sigma -> sigma_d.

J = [J_1; J_2] of (10)-(12) is built here entry by entry, independently of the brain:
J_1 = (1/N) 1_N^T (x) I_n (centroid), J_2 the consecutive differences x_{i+1} - x_i.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from fdir.agents.formation import CentroidPath, Formation, SinePath
from fdir.agents.params import Detection, Gains
from fdir.agents.topology import make_topology
from fdir.cli.engine.inprocess import run_inprocess
from fdir.cli.scenario.model import Scenario

from tests._brains import FloatArray, never, team


def literal_J(n_robots: int, dim: int) -> FloatArray:
    J = np.zeros((n_robots * dim, n_robots * dim))
    for i in range(n_robots):  # (11)
        for c in range(dim):
            J[c, i * dim + c] = 1.0 / n_robots
    for r in range(n_robots - 1):  # (12): row block r is x_{r+2} - x_{r+1}
        for c in range(dim):
            J[dim + r * dim + c, (r + 1) * dim + c] = 1.0
            J[dim + r * dim + c, r * dim + c] = -1.0
    return J


def test_literal_J_is_square_and_invertible() -> None:
    J = literal_J(5, 2)
    assert J.shape == (10, 10)
    assert abs(np.linalg.det(J)) > 1e-6
    x = np.arange(10.0)
    s = J @ x
    np.testing.assert_allclose(s[:2], [4.0, 5.0])  # mean of x_i = (2i, 2i+1)
    np.testing.assert_allclose(s[2:], 2.0)  # every consecutive difference is (2, 2)


@pytest.mark.parametrize(("n_robots", "dim"), [(3, 1), (3, 2), (4, 2), (5, 2), (5, 3), (7, 2)])
@pytest.mark.parametrize("t", [0.0, 13.7])
def test_u_hat_equals_literal_J_pinv(n_robots: int, dim: int, t: float) -> None:
    rng = np.random.default_rng(100 * n_robots + dim)
    k_c = 3.0
    spec = SinePath(
        start=tuple(rng.uniform(-1, 1, dim)),
        velocity=tuple(rng.uniform(-0.1, 0.1, dim)),
        amplitude=0.4,
        period_s=30.0,
    )
    formation = Formation(radius=0.5)
    topo = make_topology("ring", n_robots)
    x0 = rng.uniform(-1, 1, (n_robots, dim))
    brains = team(topo, x0, path=spec, gains=Gains(k_c=k_c))
    b = brains[2]
    # A random estimate, split between y_hat and U as the brain keeps it.
    b.y_hat = rng.normal(size=(n_robots, dim))
    b.U = rng.normal(size=(n_robots, dim))
    x_hat = b.x_hat().reshape(-1)

    centroid, centroid_dot = CentroidPath(spec, dim)(t)
    x_d = (centroid[None, :] + formation.offsets(n_robots, dim)).reshape(-1)
    x_d_dot = np.tile(centroid_dot, n_robots)
    J = literal_J(n_robots, dim)
    sigma_d, sigma_d_dot = J @ x_d, J @ x_d_dot
    u_literal = np.linalg.pinv(J) @ (sigma_d_dot + k_c * (sigma_d - J @ x_hat))

    U_before = b.U.copy()
    # Measure exactly the local observer's z: e = 0, so no local fault and u = Gamma_i u_hat.
    res = b.step(t, b.z.copy(), {})
    assert b.t_fault is None
    u_hat = ((b.U - U_before) / b.dt).reshape(-1)  # U += dt u_hat (6)
    np.testing.assert_allclose(u_hat, u_literal, rtol=1e-9, atol=1e-9)
    # (14): the robot applies its own block (no fault compensation yet).
    np.testing.assert_allclose(res.u, u_literal.reshape(n_robots, dim)[1], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize(("n_robots", "kind", "dim"), [(5, "ring", 2), (4, "line", 3)])
def test_noise_free_run_drives_sigma_to_sigma_d(n_robots: int, kind: str, dim: int) -> None:
    sc = Scenario.model_validate(
        {
            "dim": dim,
            "duration": 40.0,
            "team": {"robots": n_robots, "topology": kind},
            "noise": {"sigma": 0.0},
            "formation": {"radius": 0.5},
            "path": {"kind": "sine", "start": [0.0] * dim, "velocity": [0.05] + [0.0] * (dim - 1)},
            "detection": Detection(warmup_s=1e9).model_dump(),
        }
    )
    ids = sc.ids
    res = run_inprocess(sc, {i: never(ids) for i in ids}, seed=3)
    J = literal_J(n_robots, dim)
    path = CentroidPath(sc.path, dim)

    def task_error(k: int) -> float:
        c, _ = path(float(res.times[k]))
        x_d = (c[None, :] + sc.formation.offsets(n_robots, dim)).reshape(-1)
        return float(np.linalg.norm(J @ res.x[k].reshape(-1) - J @ x_d))

    start, end = task_error(0), task_error(len(res.times) - 1)
    assert start > 0.05  # the start spread puts the team off its formation
    assert end < 1e-6
    assert end < start * math.exp(-5.0)
