"""The script a researcher would write first: the paper's equations, centralised, literal.

One loop over time, one loop over robots, every quantity as the paper writes it: the
collective vectors (N n), the selection matrices Gamma_i and Pi_i, the task Jacobian J and
its pseudo-inverse (13), the consensus sum (6), the local estimator (16)-(18), residuals
(22)-(23), thresholds and the persistence rule. No messages, no processes, no resize (the
bench stops at the first isolation's resize time anyway; it measures speed). It is the
reference the in-process runner's speed is compared with (bench/bench_inprocess.py), not
part of fdir.
"""

from __future__ import annotations

import math
import time

import numpy as np


def run(steps: int = 16000, n_rob: int = 5, dim: int = 2, seed: int = 0) -> float:
    """Simulate ``steps`` steps of the paper's experiment; return the wall time (s)."""
    dt, k_o, k_c, K, G, tau = 0.01, 5.0, 3.0, 2.0, 0.05, 0.3
    rng = np.random.default_rng(seed)
    nn = n_rob * dim
    # Ring topology.
    neigh = [[(i - 1) % n_rob, (i + 1) % n_rob] for i in range(n_rob)]
    gamma = [np.kron(np.eye(n_rob)[i : i + 1], np.eye(dim)) for i in range(n_rob)]
    pi = [g.T @ g for g in gamma]
    j1 = np.kron(np.ones((1, n_rob)) / n_rob, np.eye(dim))
    j2 = np.zeros(((n_rob - 1) * dim, nn))
    for k in range(n_rob - 1):
        j2[k * dim : (k + 1) * dim, k * dim : (k + 1) * dim] = -np.eye(dim)
        j2[k * dim : (k + 1) * dim, (k + 1) * dim : (k + 2) * dim] = np.eye(dim)
    J = np.vstack([j1, j2])
    Jp = np.linalg.pinv(J)
    ang = math.pi / 2 + 2 * math.pi * np.arange(n_rob) / n_rob
    offsets = 0.5 * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    sigma2_d = J[dim:] @ offsets.reshape(-1)
    x = offsets.reshape(-1) + rng.uniform(-0.05, 0.05, nn)
    yh = np.zeros((n_rob, nn))
    U = np.zeros((n_rob, nn))
    xm = x + rng.normal(0, 0.01, nn)
    for i in range(n_rob):
        yh[i] = gamma[i].T @ (gamma[i] @ xm)
    z = [gamma[i] @ xm for i in range(n_rob)]
    e_int = [np.zeros(dim) for _ in range(n_rob)]
    phi_hat = [np.zeros(dim) for _ in range(n_rob)]
    mu = np.full((n_rob, n_rob), 0.01)
    np.fill_diagonal(mu, 0.1)
    streak = np.zeros((n_rob, n_rob), dtype=int)
    t0 = time.perf_counter()
    for step in range(steps):
        t = step * dt
        c = np.array([0.025 * t, 0.5 * math.sin(2 * math.pi * t / 80)])
        cd = np.array([0.025, 0.5 * 2 * math.pi / 80 * math.cos(2 * math.pi * t / 80)])
        sigma_d = np.concatenate([c, sigma2_d])
        sigma_d_dot = np.concatenate([cd, np.zeros_like(sigma2_d)])
        xm = x + rng.normal(0, 0.01, nn)
        u = np.zeros(nn)
        new_yh = yh.copy()
        for i in range(n_rob):
            x_hat = yh[i] + U[i]
            u_hat = Jp @ (sigma_d_dot + k_c * (sigma_d - J @ x_hat))
            xmi = gamma[i] @ xm
            e = xmi - z[i]
            if t > 2.0 and np.linalg.norm(e) > 0.015:
                e_int[i] += e * dt
                raw = (e + K * e_int[i]) / G
                phi_hat[i] = phi_hat[i] + dt / tau * (raw - phi_hat[i])
            u += gamma[i].T @ (gamma[i] @ u_hat - phi_hat[i])
            z[i] = z[i] + dt * (gamma[i] @ u_hat + K * e)
            y_m = xm - U[i]
            r = sum(yh[j] - yh[i] for j in neigh[i]) + pi[i] @ (y_m - yh[i])
            for k in range(n_rob):
                over = np.linalg.norm(gamma[k] @ r) > mu[i, k]
                streak[i, k] = streak[i, k] + 1 if over else 0
            new_yh[i] = yh[i] + dt * k_o * r
            U[i] = U[i] + dt * u_hat
        yh = new_yh
        phi = -gamma[4].T @ (gamma[4] @ u) if t >= 60 else np.zeros(nn)
        x = x + dt * (u + phi)
    return time.perf_counter() - t0


if __name__ == "__main__":
    wall = run()
    print(
        f"naive centralised script: 160 s simulated in {wall:.2f} s wall, {160 / wall:.1f}x real time"
    )
