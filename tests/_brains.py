"""Helpers shared by the brain tests: brains built by hand and stepped in lockstep."""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
from fdir.agents.brain import Brain, Estimate, StepResult, Thresholds
from fdir.agents.formation import CentroidPath, Formation, HoldPath, PathSpec
from fdir.agents.params import Detection, Gains
from fdir.agents.topology import Topology
from fdir.cli.scenario.model import Scenario
from fdir.plant.dynamics import Plant
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def never(ids: tuple[int, ...]) -> Thresholds:
    """Thresholds that no residual crosses: the brain never isolates anybody."""
    return Thresholds(dict.fromkeys(ids, math.inf), {}, 0.0)


def flat(ids: tuple[int, ...], value: float = 1.0) -> Thresholds:
    """mu_k(t) = value for every k, no transient."""
    return Thresholds(dict.fromkeys(ids, value), {}, 0.0)


def team(
    topo: Topology,
    x0: FloatArray,
    *,
    gains: Gains | None = None,
    detection: Detection | None = None,
    path: PathSpec | None = None,
    thresholds: Thresholds | None = None,
    dt: float = 0.01,
    prior: FloatArray | None = None,
) -> dict[int, Brain]:
    """One brain per robot of ``topo``; robot i's first measurement is x0[i - 1] exactly."""
    dim = x0.shape[1]
    cpath = CentroidPath(path if path is not None else HoldPath(), dim)
    pri = np.zeros(dim) if prior is None else prior
    return {
        i: Brain(
            robot_id=i,
            members=topo.ids,
            neighbours=topo.neighbours(i),
            gains=gains or Gains(),
            detection=detection or Detection(),
            formation=Formation(radius=0.5),
            path=cpath,
            thresholds=thresholds or never(topo.ids),
            dt=dt,
            first_measurement=x0[p],
            prior=pri,
            graph={j: topo.neighbours(j) for j in topo.ids},
        )
        for p, i in enumerate(topo.ids)
    }


def lockstep(
    brains: Mapping[int, Brain], x: FloatArray, t: float, dt: float
) -> tuple[FloatArray, dict[int, StepResult]]:
    """One noise-free, fault-free step of every brain at t (Jacobi: all see the estimates of t).

    Returns the true positions at t + dt (plant (1) with phi = 0) and each brain's result.
    """
    ids = sorted(brains)
    published: dict[int, Estimate] = {i: brains[i].estimate() for i in ids}
    out: dict[int, StepResult] = {}
    u = np.zeros_like(x)
    for p, i in enumerate(ids):
        b = brains[i]
        inbox = {j: published[j] for j in b.neighbours}
        res = b.step(t, x[p].copy(), inbox)
        u[p] = res.u
        out[i] = res
    return x + dt * u, out


def calibrated_team(seed: int = 3) -> tuple[Scenario, Topology, Plant, dict[int, Brain],
                                            dict[int, Estimate]]:
    """team.toml's five robots (a ring) with their calibrated thresholds, noise and the
    plant, for tests that step the brains in lockstep by hand: the scenario, its topology,
    the plant, the brains and what each published at t = 0."""
    from fdir.cli.scenario.build import (
        Streams,
        initial_positions,
        make_brain,
        make_reference,
        thresholds_from_table,
    )
    from fdir.cli.scenario.model import load_scenario

    sc = load_scenario("scenarios/team.toml")
    topo = sc.topology()
    assert sc.thresholds.values is not None  # type: ignore[union-attr]
    th = thresholds_from_table(sc, topo, sc.thresholds.values)  # type: ignore[union-attr]
    streams = Streams.from_seed(seed)
    plant = Plant(topo.ids, initial_positions(sc, streams.start), sc.noise.sigma,
                  streams.noise, (), sc.speed_limit)
    ref = make_reference(sc)
    xm = plant.measure(0.0)
    brains = {i: make_brain(sc, topo, i, th[i], xm[p], ref) for p, i in enumerate(topo.ids)}
    return sc, topo, plant, brains, {i: b.estimate() for i, b in brains.items()}
