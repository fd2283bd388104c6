"""The deterministic in-process runner: every brain and the plant in one process, in lockstep.

Per step k (t = k dt), exactly what the distributed lockstep version does:

1. the plant publishes each robot's measurement x_{i,m}(t);
2. every y_hat message due by t (after link emulation) is delivered to its receiver;
3. each robot steps its brain on its measurement and the latest estimate of each neighbour,
   sends u_i(t) to the plant and publishes y_hat(t + dt) to its neighbours;
4. the plant integrates to t + dt with the inputs and the active faults.

Seeded (one SeedSequence split per concern) and bit-for-bit reproducible.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from fdir.agents.brain import Brain, Estimate, Isolation, Resize, Thresholds
from fdir.agents.formation import CentroidPath
from fdir.cli.record.trace import RunTrace
from fdir.cli.runners.exchange import TransportExchange, make_exchange
from fdir.cli.scenario.build import Streams, initial_positions, make_brain, make_reference
from fdir.cli.scenario.model import Scenario
from fdir.plant.dynamics import Plant
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass
class Recorder:
    """Optional per-step hook (calibration, plots); ``every`` thins the calls."""

    callback: Callable[[float, dict[int, Brain]], None]
    every: int = 1


@dataclass
class RunResult:
    scenario: Scenario
    seed: int
    ids: tuple[int, ...]
    times: FloatArray
    x: FloatArray  # (steps + 1, N, n) true positions
    isolations: list[Isolation]
    resizes: list[Resize]
    final_members: dict[int, tuple[int, ...]]
    phi_err: dict[int, tuple[float, FloatArray]]  # robot -> (t_from, (steps, n) phi_hat - phi)
    team_members: list[tuple[float, tuple[int, ...]]]  # reference team over time
    wall_s: float
    link_counters: dict[str, dict[str, int]] = field(default_factory=dict)
    thresholds_source: str = "calibrated"
    # Realtime runs: each robot's tick lateness (p50, p99, max) in seconds.
    lateness: dict[int, tuple[float, float, float]] = field(default_factory=dict)


def run_inprocess(
    sc: Scenario,
    thresholds: dict[int, Thresholds],
    seed: int | None = None,
    progress: Callable[[float], None] | None = None,
    recorder: Recorder | None = None,
    record_truth: bool = True,
    exchange: TransportExchange | None = None,
    sink: RunTrace | None = None,
) -> RunResult:
    """One seeded run; ``sink`` (optional) records every robot step for ``--record``."""
    seed = sc.seed if seed is None else seed
    topo = sc.topology()
    ids = topo.ids
    n_rob, dim, dt = len(ids), sc.dim, sc.dt
    streams = Streams.from_seed(seed)
    plant = Plant(
        ids,
        initial_positions(sc, streams.start),
        sc.noise.sigma,
        streams.noise,
        sc.faults,
        sc.speed_limit,
    )
    steps = round(sc.duration / dt)
    ex = exchange if exchange is not None else make_exchange(sc, topo, streams.net_seed)

    xm = plant.measure(0.0)
    shared = make_reference(sc)
    brains = {i: make_brain(sc, topo, i, thresholds[i], xm[p], shared) for p, i in enumerate(ids)}
    for i, b in brains.items():
        ex.publish(i, 0, 0.0, b.estimate())
    traces = sink.robots if sink is not None else None
    if traces is not None:
        for p, i in enumerate(ids):
            traces[i].start(xm[p])

    healthy = healthy_ids(sc)
    ref = min(healthy) if healthy else ids[0]
    comp = {
        f.robot: f.t_start + 5.0
        for f in sc.faults
        if f.expected_with(sc.speed_limit) == "compensate" and f.kind != "sensor_bias"
    }
    phi_err = {r: np.full((steps, dim), np.nan) for r in comp}
    xs = np.empty((steps + 1, n_rob, dim)) if record_truth else np.empty((0, n_rob, dim))
    if record_truth:
        xs[0] = plant.x
    isolations: list[Isolation] = []
    resizes: list[Resize] = []
    team_members: list[tuple[float, tuple[int, ...]]] = [(0.0, ids)]
    u = np.zeros((n_rob, dim))
    order = list(enumerate(ids))
    tick = max(1, steps // 200)
    sample_links = max(1, round(1.0 / dt))
    t0 = time.perf_counter()
    for k in range(steps):
        t = k * dt
        if k:
            xm = plant.measure(t)
        ex.deliver_until(t)
        for p, i in order:
            b = brains[i]
            res = b.step(t, xm[p], ex.inbox(i))
            u[p] = res.u
            if traces is not None:
                traces[i].step(k, xm[p], ex.used(i), b, res.u)
            if res.isolations:
                isolations.extend(res.isolations)
            if res.resizes:
                resizes.extend(res.resizes)
                if i == ref:
                    team_members.append((res.resizes[-1].t, b.members))
            ex.publish(i, k + 1, t + dt, res.estimate)
        plant.step(t, dt, u)
        if sink is not None:
            sink.plant_step(k, plant.phi)
            if k % sample_links == 0:
                sink.link_sample(t, ex.counters())
        for r, arr in phi_err.items():
            arr[k] = brains[r].phi_hat - plant.phi[plant.row(r)]
        if record_truth:
            xs[k + 1] = plant.x
        if recorder is not None and k % recorder.every == 0:
            recorder.callback(t, brains)
        if progress is not None and k % tick == 0:
            progress(t)
    wall = time.perf_counter() - t0
    if progress is not None:
        progress(sc.duration)
    return RunResult(
        scenario=sc,
        seed=seed,
        ids=ids,
        times=np.arange(steps + 1, dtype=np.float64) * dt,
        x=xs,
        isolations=isolations,
        resizes=resizes,
        final_members={i: brains[i].members for i in ids},
        phi_err={r: (comp[r], phi_err[r]) for r in comp},
        team_members=team_members,
        wall_s=wall,
        link_counters=ex.counters(),
        thresholds_source=next(iter(thresholds.values())).source,
    )


def task_errors(sc: Scenario, res: RunResult, window: float = 20.0) -> tuple[float, float]:
    """(centroid_rms, formation_rms) over the last ``window`` seconds, in metres.

    The team at time t is the reference healthy robot's member list then; the centroid error
    is ||mean_k x_k - sigma_1d(t)||, the formation error the RMS over members of
    ||(x_k - mean x) - offset_k|| (the polygon slot of k), both RMS over time.
    """
    path = CentroidPath(sc.path, sc.dim)
    t_from = max(0.0, sc.duration - window)
    c_sq: list[float] = []
    f_sq: list[float] = []
    idx = {r: p for p, r in enumerate(res.ids)}
    changes = res.team_members
    for k, t in enumerate(res.times):
        if t < t_from - 1e-9:
            continue
        team = changes[0][1]
        for when, members in changes:
            if when <= t + 1e-9:
                team = members
        rows = res.x[k, [idx[r] for r in team]]
        centre = rows.mean(axis=0)
        c_sq.append(float(np.sum((centre - path(float(t))[0]) ** 2)))
        off = sc.formation.offsets(len(team), sc.dim)
        f_sq.append(float(np.mean(np.sum((rows - centre - off) ** 2, axis=1))))
    return float(np.sqrt(np.mean(c_sq))), float(np.sqrt(np.mean(f_sq)))


def expected_faulty(sc: Scenario) -> list[int]:
    """Robots whose faults the scheme should isolate (not compensate)."""
    return sorted({f.robot for f in sc.faults if f.expected_with(sc.speed_limit) == "isolate"})


def healthy_ids(sc: Scenario) -> list[int]:
    bad = set(expected_faulty(sc))
    return [i for i in sc.ids if i not in bad]


__all__ = ["Estimate", "Recorder", "RunResult", "run_inprocess", "task_errors"]
