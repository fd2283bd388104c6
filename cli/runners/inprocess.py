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
from dataclasses import dataclass

import numpy as np
from fdir.agents.brain import Brain, Estimate, Isolation, Note, Resize, Thresholds
from fdir.cli.runners.exchange import TransportExchange, make_exchange
from fdir.cli.runners.result import (
    RunResult,
    build_result,
    compensated,
    expected_faulty,
    healthy_ids,
    task_errors,
)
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


def run_inprocess(
    sc: Scenario,
    thresholds: dict[int, Thresholds],
    seed: int | None = None,
    progress: Callable[[float], None] | None = None,
    recorder: Recorder | None = None,
    record_truth: bool = True,
    exchange: TransportExchange | None = None,
) -> RunResult:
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

    comp = compensated(sc)
    phi_hat = {r: np.empty((steps, dim)) for r in comp}
    phi = {r: np.empty((steps, dim)) for r in comp}
    xs = np.empty((steps + 1, n_rob, dim)) if record_truth else np.empty((0, n_rob, dim))
    if record_truth:
        xs[0] = plant.x
    isolations: list[Isolation] = []
    resizes: list[Resize] = []
    notes: list[Note] = []
    u = np.zeros((n_rob, dim))
    order = list(enumerate(ids))
    tick = max(1, steps // 200)
    t0 = time.perf_counter()
    for k in range(steps):
        t = k * dt
        if k:
            xm = plant.measure(t)
        ex.deliver_until(t)
        for p, i in order:
            res = brains[i].step(t, xm[p], ex.inbox(i))
            u[p] = res.u
            if res.isolations:
                isolations.extend(res.isolations)
            if res.resizes:
                resizes.extend(res.resizes)
            if res.notes:
                notes.extend(res.notes)
            if res.neighbours_changed:
                ex.listen(i, b.neighbours)
            ex.publish(i, k + 1, t + dt, res.estimate)
        plant.step(t, dt, u)
        for r in comp:
            phi_hat[r][k] = brains[r].phi_hat
            phi[r][k] = plant.phi[plant.row(r)]
        if record_truth:
            xs[k + 1] = plant.x
        if recorder is not None and k % recorder.every == 0:
            recorder.callback(t, brains)
        if progress is not None and k % tick == 0:
            progress(t)
    wall = time.perf_counter() - t0
    if progress is not None:
        progress(sc.duration)
    return build_result(
        sc,
        seed=seed,
        steps=steps,
        x=xs,
        isolations=isolations,
        resizes=resizes,
        final_members={i: brains[i].members for i in ids},
        phi_hat=phi_hat,
        phi=phi,
        wall_s=wall,
        link_counters=ex.counters(),
        thresholds_source=next(iter(thresholds.values())).source,
        notes=notes,
        final_neighbours={i: brains[i].neighbours for i in ids},
    )


__all__ = ["Estimate", "Recorder", "RunResult", "expected_faulty", "healthy_ids", "run_inprocess",
           "task_errors"]
