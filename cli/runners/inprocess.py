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

import copy
import copyreg
import functools
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from fdir.agents.brain import Brain, Estimate, Isolation, Resize, Thresholds
from fdir.agents.formation import CentroidPath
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
    # Set when a ``stop`` hook ended the run before ``scenario.duration``: the time reached.
    stopped_at: float | None = None


def run_inprocess(
    sc: Scenario,
    thresholds: dict[int, Thresholds],
    seed: int | None = None,
    progress: Callable[[float], None] | None = None,
    recorder: Recorder | None = None,
    record_truth: bool = True,
    exchange: TransportExchange | None = None,
    stop: Callable[[float], bool] | None = None,
) -> RunResult:
    """Run ``sc`` with ``thresholds``.

    ``stop(t)``, when given, is asked after each step (``t`` the time reached, after the
    recorder saw that step): True ends the run there, and the result holds the steps done
    (``stopped_at`` says when); everything up to ``t`` is exactly what the full run has.
    """
    run = InProcessRun(sc, thresholds, seed, recorder, record_truth, exchange)
    run.advance(progress=progress, stop=stop)
    return run.result()


class InProcessRun:
    """One in-process run as an object: :meth:`advance` steps it (to the end, to a given
    step, or until ``stop`` says so), :meth:`fork` copies it whole (brains, plant, links,
    generators) so that a sweep can share the common beginning of several runs."""

    def __init__(
        self,
        sc: Scenario,
        thresholds: dict[int, Thresholds],
        seed: int | None = None,
        recorder: Recorder | None = None,
        record_truth: bool = True,
        exchange: TransportExchange | None = None,
    ) -> None:
        self.sc = sc
        self.seed = sc.seed if seed is None else seed
        topo = sc.topology()
        self.ids = ids = topo.ids
        n_rob, dim = len(ids), sc.dim
        streams = Streams.from_seed(self.seed)
        self.plant = plant = Plant(
            ids,
            initial_positions(sc, streams.start),
            sc.noise.sigma,
            streams.noise,
            sc.faults,
            sc.speed_limit,
        )
        self.steps = steps = round(sc.duration / sc.dt)
        self.exchange = ex = (
            exchange if exchange is not None else make_exchange(sc, topo, streams.net_seed)
        )
        self._xm = xm = plant.measure(0.0)
        shared = make_reference(sc)
        self.brains = {
            i: make_brain(sc, topo, i, thresholds[i], xm[p], shared) for p, i in enumerate(ids)
        }
        for i, b in self.brains.items():
            ex.publish(i, 0, 0.0, b.estimate())
        healthy = healthy_ids(sc)
        self._ref = min(healthy) if healthy else ids[0]
        self._comp = {
            f.robot: f.t_start + 5.0
            for f in sc.faults
            if f.expected_with(sc.speed_limit) == "compensate" and f.kind != "sensor_bias"
        }
        self.phi_err = {r: np.full((steps, dim), np.nan) for r in self._comp}
        self.record_truth = record_truth
        self.xs = np.empty((steps + 1, n_rob, dim)) if record_truth else np.empty((0, n_rob, dim))
        if record_truth:
            self.xs[0] = plant.x
        self.isolations: list[Isolation] = []
        self.resizes: list[Resize] = []
        self.team_members: list[tuple[float, tuple[int, ...]]] = [(0.0, ids)]
        self._u = np.zeros((n_rob, dim))
        self.recorder = recorder
        self.k = 0  # steps done
        self.stopped_at: float | None = None
        self.wall_s = 0.0
        self._source = next(iter(thresholds.values())).source

    @property
    def t(self) -> float:
        return self.k * self.sc.dt

    def advance(
        self,
        until: int | None = None,
        progress: Callable[[float], None] | None = None,
        stop: Callable[[float], bool] | None = None,
    ) -> None:
        """Step up to step ``until`` (default: the end), or until ``stop(t)`` is True."""
        sc, plant, ex, brains = self.sc, self.plant, self.exchange, self.brains
        dt = sc.dt
        end = self.steps if until is None else min(until, self.steps)
        xs, phi_err, u, recorder = self.xs, self.phi_err, self._u, self.recorder
        isolations, resizes, team_members = self.isolations, self.resizes, self.team_members
        ref, record_truth = self._ref, self.record_truth
        order = list(enumerate(self.ids))
        tick = max(1, self.steps // 200)
        xm = self._xm
        t0 = time.perf_counter()
        for k in range(self.k, end):
            t = k * dt
            if k:
                xm = plant.measure(t)
            ex.deliver_until(t)
            for p, i in order:
                b = brains[i]
                res = b.step(t, xm[p], ex.inbox(i))
                u[p] = res.u
                if res.isolations:
                    isolations.extend(res.isolations)
                if res.resizes:
                    resizes.extend(res.resizes)
                    if i == ref:
                        team_members.append((res.resizes[-1].t, b.members))
                ex.publish(i, k + 1, t + dt, res.estimate)
            plant.step(t, dt, u)
            for r, arr in phi_err.items():
                arr[k] = brains[r].phi_hat - plant.phi[plant.row(r)]
            if record_truth:
                xs[k + 1] = plant.x
            if recorder is not None and k % recorder.every == 0:
                recorder.callback(t, brains)
            if progress is not None and k % tick == 0:
                progress(t)
            self.k = k + 1
            if stop is not None and k + 1 < self.steps and stop(t + dt):
                self.stopped_at = (k + 1) * dt
                self._truncate(k + 1)
                break
        self._xm = xm
        self.wall_s += time.perf_counter() - t0
        if progress is not None:
            progress(self.t)

    def _truncate(self, steps: int) -> None:
        self.steps = steps
        if self.record_truth:
            self.xs = self.xs[: steps + 1]
        self.phi_err = {r: arr[:steps] for r, arr in self.phi_err.items()}

    def fork(self, sc: Scenario | None = None, recorder: Recorder | None = None) -> InProcessRun:
        """A deep copy that continues independently (``sc``: a scenario of another duration
        or detection settings for the rest, same team, faults and network; ``recorder``:
        the copy's own, the original's is not copied)."""
        rec, self.recorder = self.recorder, None
        try:
            twin = _deepcopy_with_fresh_locks(self)
        finally:
            self.recorder = rec
        twin.recorder = recorder
        if sc is not None:
            twin.sc = sc
            steps = round(sc.duration / sc.dt)
            if steps < twin.k:
                raise ValueError(f"fork: duration {sc.duration} s is before t = {twin.t} s")
            n_rob, dim = len(self.ids), sc.dim
            if twin.record_truth:
                xs = np.empty((steps + 1, n_rob, dim))
                xs[: twin.k + 1] = twin.xs[: twin.k + 1]
                twin.xs = xs
            for r, arr in twin.phi_err.items():
                grown = np.full((steps, dim), np.nan)
                grown[: twin.k] = arr[: twin.k]
                twin.phi_err[r] = grown
            twin.steps = steps
        return twin

    def result(self) -> RunResult:
        sc, steps = self.sc, self.steps
        return RunResult(
            scenario=sc,
            seed=self.seed,
            ids=self.ids,
            times=np.arange(steps + 1, dtype=np.float64) * sc.dt,
            x=self.xs,
            isolations=self.isolations,
            resizes=self.resizes,
            final_members={i: self.brains[i].members for i in self.ids},
            phi_err={r: (self._comp[r], self.phi_err[r]) for r in self._comp},
            team_members=self.team_members,
            wall_s=self.wall_s,
            link_counters=self.exchange.counters(),
            thresholds_source=self._source,
            stopped_at=self.stopped_at,
        )


_LOCK_TYPES = {type(threading.Lock()): threading.Lock, type(threading.RLock()): threading.RLock}


def _fresh_lock(make: Callable[[], object], lock: object) -> tuple[Callable[[], object], tuple[()]]:
    return make, ()


def _deepcopy_with_fresh_locks(obj: InProcessRun) -> InProcessRun:
    """``copy.deepcopy`` where each lock (the link emulators guard their counters with
    one) becomes a new, free lock: the run is single-threaded, so none is held here."""
    saved = {t: copyreg.dispatch_table.get(t) for t in _LOCK_TYPES}
    for t, make in _LOCK_TYPES.items():
        copyreg.dispatch_table[t] = functools.partial(_fresh_lock, make)
    try:
        return copy.deepcopy(obj)
    finally:
        for t, old in saved.items():
            if old is None:
                del copyreg.dispatch_table[t]
            else:
                copyreg.dispatch_table[t] = old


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


__all__ = ["Estimate", "InProcessRun", "Recorder", "RunResult", "run_inprocess", "task_errors"]
