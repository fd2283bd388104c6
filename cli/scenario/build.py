"""Turn a Scenario into brains, a plant and initial conditions (shared by every run mode)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from fdir.agents.brain import Brain, Thresholds
from fdir.agents.formation import CentroidPath, Reference
from fdir.agents.params import AnalyticThresholds, CalibratedThresholds
from fdir.agents.thresholds import (
    analytic_beta,
    analytic_constants,
    decay_rate,
    local_floor,
    local_noise,
    transient_coefficients,
    y0_bound,
)
from fdir.agents.topology import Topology
from fdir.cli.scenario.model import Scenario, ScenarioError
from fdir.plant.dynamics import Plant
from fdir.plant.faults import FaultSpec
from fdir.plant.models import PlantModel, UnicycleConfig, make_model
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Streams:
    """The run's seeded generators, one per concern, so adding one never shifts another."""

    start: np.random.Generator
    noise: np.random.Generator
    net_seed: int

    @classmethod
    def from_seed(cls, seed: int) -> Streams:
        ss = np.random.SeedSequence(seed)
        a, b, c = ss.spawn(3)
        return cls(
            np.random.default_rng(a),
            np.random.default_rng(b),
            int(c.generate_state(1, dtype=np.uint32)[0]),
        )


def eta_bar(sc: Scenario) -> float:
    """Noise bound used by the thresholds: 4 sigma per component, as a norm."""
    th = sc.thresholds
    if isinstance(th, AnalyticThresholds) and th.eta_bar is not None:
        return th.eta_bar
    return 4.0 * sc.noise.sigma * math.sqrt(sc.dim)


def start_radius(sc: Scenario) -> float:
    """Radius of the known start area about the path's start (the prior)."""
    return sc.formation.circumradius(sc.team.robots) + sc.start.spread


def initial_positions(sc: Scenario, rng: np.random.Generator) -> FloatArray:
    """Formation slots about the path's start, each moved by up to ``start.spread``."""
    n, dim = sc.team.robots, sc.dim
    c0, _ = CentroidPath(sc.path, dim)(0.0)
    x0 = c0 + sc.formation.offsets(n, dim)
    d = rng.standard_normal((n, dim))
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    radius = sc.start.spread * rng.random((n, 1)) ** (1.0 / dim)
    return np.asarray(x0 + d * radius, dtype=np.float64)


def initial_headings(sc: Scenario, rng: np.random.Generator) -> FloatArray | None:
    """A unicycle's start headings: the path's direction at t = 0 (0 when it holds still)
    plus a uniform offset up to ``[plant] heading_spread``; None for a body without one.
    Drawn from the start stream after the positions (an integrator draws nothing more)."""
    cfg = sc.plant
    if not isinstance(cfg, UnicycleConfig):
        return None
    _, v0 = CentroidPath(sc.path, sc.dim)(0.0)
    base = math.atan2(float(v0[1]), float(v0[0])) if np.any(v0[:2]) else 0.0
    spread = rng.uniform(-1.0, 1.0, sc.team.robots) * cfg.heading_spread
    out: FloatArray = base + spread
    return out


def plant_model(sc: Scenario) -> PlantModel:
    """The body of the scenario's robots (``[plant]``; fdir.plant.models)."""
    return make_model(sc.plant, sc.dim)


def plant_from(sc: Scenario, x0: ArrayLike, rng: np.random.Generator,
               faults: tuple[FaultSpec, ...] | list[FaultSpec] | None = None,
               heading0: ArrayLike | None = None, sigma: float | None = None) -> Plant:
    """A plant of ``sc``'s body, speed limit and noise (``sigma`` overrides it), from the
    outputs ``x0`` (and headings ``heading0``, for a body that has them)."""
    return Plant(sc.ids, x0, sc.noise.sigma if sigma is None else sigma, rng,
                 sc.faults if faults is None else faults, sc.speed_limit,
                 model=plant_model(sc), heading0=heading0)


def make_plant(sc: Scenario, streams: Streams) -> Plant:
    """The team's plant (its body's dynamics, faults, measurements (3)) from the run's
    streams: the same one in the in-process runner and the plant process."""
    x0 = initial_positions(sc, streams.start)
    return plant_from(sc, x0, streams.noise, heading0=initial_headings(sc, streams.start))


def transient_and_decay(sc: Scenario, topo: Topology) -> tuple[dict[int, dict[int, float]], float]:
    y0 = y0_bound(sc.team.robots, start_radius(sc), eta_bar(sc))
    trans = {i: transient_coefficients(topo, i, y0) for i in topo.ids}
    return trans, decay_rate(topo, sc.gains.k_o)


def analytic_thresholds(sc: Scenario, topo: Topology) -> dict[int, Thresholds]:
    th = sc.thresholds
    assert isinstance(th, AnalyticThresholds)
    eb = eta_bar(sc)
    res = analytic_beta(topo, sc.gains.k_o, sc.gains.K, sc.gains.G, eb, th.phi_d)
    if not res.feasible or res.beta is None:
        raise ScenarioError(f"thresholds.mode = 'analytic': {res.detail}")
    trans, lam = transient_and_decay(sc, topo)
    if th.y0_bound is not None:
        trans = {i: transient_coefficients(topo, i, th.y0_bound) for i in topo.ids}
    return {
        i: Thresholds(analytic_constants(topo, i, res.beta, eb), trans[i], lam, "analytic")
        for i in topo.ids
    }


def thresholds_from_table(
    sc: Scenario, topo: Topology, table: tuple[tuple[float, ...], ...] | list[list[float]]
) -> dict[int, Thresholds]:
    ids = topo.ids
    if len(table) != len(ids) or any(len(row) != len(ids) for row in table):
        raise ScenarioError(
            f"thresholds.values must be a {len(ids)} x {len(ids)} table, got {len(table)} rows"
        )
    trans, lam = transient_and_decay(sc, topo)
    floor = threshold_floor(sc)
    return {
        i: Thresholds({k: float(table[a][b]) if k == i else max(float(table[a][b]), floor)
                       for b, k in enumerate(ids)}, trans[i], lam)
        for a, i in enumerate(ids)
    }


def ramp_rate_limit(sc: Scenario) -> float:
    """The fastest ramp the scheme compensates (:meth:`Scenario.ramp_rate_limit`)."""
    return sc.ramp_rate_limit()


def threshold_floor(sc: Scenario) -> float:
    """The floor of every calibrated threshold about another robot
    (agents/thresholds.py :func:`local_floor`; 0 with ``[thresholds] floor = "none"`` or
    analytic thresholds)."""
    th = sc.thresholds
    if not isinstance(th, CalibratedThresholds) or th.floor == "none":
        return 0.0
    g, det = sc.gains, sc.detection
    noise = local_noise(sc.noise.sigma, sc.dt, g.K, det.local_filter_tau)
    return local_floor(g.K, g.k_o, det.local_threshold, noise)


def make_brain(
    sc: Scenario,
    topo: Topology,
    robot: int,
    thresholds: Thresholds,
    first_measurement: FloatArray,
    reference: Reference | None = None,
) -> Brain:
    """Robot ``robot``'s brain; brains of one process may share one ``reference`` (memoised)."""
    reference = make_reference(sc) if reference is None else reference
    path = reference.path
    prior = path(0.0)[0].copy()
    return Brain(
        robot_id=robot,
        members=topo.ids,
        neighbours=topo.neighbours(robot),
        gains=sc.gains,
        detection=sc.detection,
        formation=sc.formation,
        path=path,
        thresholds=thresholds,
        dt=sc.dt,
        first_measurement=first_measurement,
        prior=prior,
        reference=reference,
        heal=sc.team.heal,
        graph={i: topo.neighbours(i) for i in topo.ids},
    )


def make_reference(sc: Scenario) -> Reference:
    """The task reference (path, formation, k_c) a process's brains share."""
    return Reference(CentroidPath(sc.path, sc.dim), sc.formation, sc.gains.k_c)
