"""The deterministic in-process runner: every brain and the plant in one process, in lockstep.

Per step k (t = k dt), exactly what the distributed lockstep version does:

1. the plant publishes each robot's measurement x_{i,m}(t);
2. every y_hat message due by t (after link emulation) is delivered to its receiver;
3. each robot steps its brain on its measurement and the latest estimate of each neighbour,
   sends u_i(t) to the plant and publishes y_hat(t + dt) to its neighbours;
4. the plant integrates to t + dt with the inputs and the active faults.

Seeded (one SeedSequence split per concern) and bit-for-bit reproducible. Two paths run it:
the batch (fdir.cli.engine.batch: the whole team's arithmetic as arrays, every decision by
the robots' own Brains; the default) and the reference (each robot's ``Brain.step`` and the
emulated in-memory transport, as the robot processes run them; ``reference=True``, and
whatever the batch does not support). Both give the same run bit for bit.
"""

from __future__ import annotations

import copy
import copyreg
import functools
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from fdir.agents.brain import Brain, Estimate, Isolation, Note, Resize, Thresholds
from fdir.cli.engine.batch import TeamBatch, brains_unsupported, unsupported
from fdir.cli.engine.exchange import TransportExchange, make_exchange
from fdir.cli.engine.result import (
    RunResult,
    build_result,
    compensated,
    expected_faulty,
    healthy_ids,
    task_errors,
)
from fdir.cli.engine.trace import RunTrace
from fdir.cli.scenario.build import Streams, make_brain, make_plant, make_reference
from fdir.cli.scenario.model import Scenario
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass
class Recorder:
    """Optional per-step hook (calibration, plots); ``every`` thins the calls.

    On the batch path the callback sees every Brain's decision state, its ``members``,
    ``y_hat``, ``U``, ``last_residual``, ``phi_hat`` and ``t_fault`` as of the step; the
    rest of a Brain's arithmetic state (``heard``, ``z``, ``links``) is written back at the
    end of each advance. It must not change the brains' arithmetic state; a decision it
    makes through a Brain's methods (``force_isolation``, ``drop``, ``expect``) is seen
    (:meth:`TeamBatch.decisions`) and the batch reads the Brains again.
    """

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
    stop: Callable[[float], bool] | None = None,
    sink: RunTrace | None = None,
    reference: bool = False,
) -> RunResult:
    """Run ``sc`` with ``thresholds``.

    ``stop(t)``, when given, is asked after each step (``t`` the time reached, after the
    recorder saw that step): True ends the run there, and the result holds the steps done
    (``stopped_at`` says when); everything up to ``t`` is exactly what the full run has.
    ``reference``: each robot's Brain steps itself (not the batch); the same run.
    """
    run = InProcessRun(sc, thresholds, seed, recorder, record_truth, exchange, sink,
                       reference)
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
        sink: RunTrace | None = None,
        reference: bool = False,
    ) -> None:
        """``sink`` (optional) records every robot step for ``--record`` (cli/record/);
        ``reference``: step each Brain itself instead of the batch (see the module
        docstring)."""
        self.sc = sc
        self.seed = sc.seed if seed is None else seed
        topo = sc.topology()
        self.ids = ids = topo.ids
        n_rob, dim = len(ids), sc.dim
        streams = Streams.from_seed(self.seed)
        self.plant = plant = make_plant(sc, streams)
        self.steps = steps = round(sc.duration / sc.dt)
        self._xm = xm = plant.measure(0.0)
        shared = make_reference(sc)
        self.brains = {
            i: make_brain(sc, topo, i, thresholds[i], xm[p], shared) for p, i in enumerate(ids)
        }
        why = ("asked for" if reference
               else "an exchange given by the caller" if exchange is not None
               else unsupported(sc, topo) or brains_unsupported(self.brains))
        self.engine: dict[str, object] = {"path": "reference" if why else "batch"}
        self.batch: TeamBatch | None = None
        self.exchange: TransportExchange | TeamBatch
        if why:
            self.engine["why"] = why
            self.exchange = ex = (
                exchange if exchange is not None else make_exchange(sc, topo, streams.net_seed)
            )
            for i, b in self.brains.items():
                ex.publish(i, 0, 0.0, b.estimate())
        else:
            self.exchange = self.batch = TeamBatch(sc, topo, self.brains, streams.net_seed)
        self.sink = sink
        if sink is not None:
            for p, i in enumerate(ids):
                sink.robots[i].start(xm[p])
        self._comp = comp = compensated(sc)
        self.phi_hat = {r: np.empty((steps, dim)) for r in comp}
        self.phi = {r: np.empty((steps, dim)) for r in comp}
        self.record_truth = record_truth
        self.xs = np.empty((steps + 1, n_rob, dim)) if record_truth else np.empty((0, n_rob, dim))
        if record_truth:
            self.xs[0] = plant.x
        h0 = plant.heading
        # A body with a heading (the unicycle): its headings beside x, for the recording.
        self.hs = (np.empty((steps + 1, n_rob)) if record_truth and h0 is not None
                   else None)
        if self.hs is not None and h0 is not None:
            self.hs[0] = h0
        self.isolations: list[Isolation] = []
        self.resizes: list[Resize] = []
        self.notes: list[Note] = []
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
        if self.batch is not None:
            self._advance_batch(self.batch, until, progress, stop)
            return
        sc, plant, brains = self.sc, self.plant, self.brains
        ex = self.exchange
        assert isinstance(ex, TransportExchange)
        dt = sc.dt
        end = self.steps if until is None else min(until, self.steps)
        xs, u, recorder, hs = self.xs, self._u, self.recorder, self.hs
        phi_hat, phi, comp = self.phi_hat, self.phi, self._comp
        isolations, resizes, notes = self.isolations, self.resizes, self.notes
        record_truth = self.record_truth
        order = list(enumerate(self.ids))
        tick = max(1, self.steps // 200)
        xm = self._xm
        sink = self.sink
        if sink is not None:
            sink.attach(brains, {i: ex.used(i) for i in self.ids})
        # The radio reads the plant's true positions (never a brain): step k's, before its
        # deliveries, as a robot process gets them from the plant process.
        positions = ex.radio.positions if ex.radio is not None else None
        sample_links = max(1, round(1.0 / dt))
        t0 = time.perf_counter()
        for k in range(self.k, end):
            t = k * dt
            if k:
                xm = plant.measure(t)
            if positions is not None:
                positions.update(k, self.ids, plant.x)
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
                    # A link made at step k takes the messages of step k + 2 on: the first
                    # that a robot process can be sure to receive (cli/procs/agent.py).
                    ex.listen(i, brains[i].neighbours, k + 2)
                ex.publish(i, k + 1, t + dt, res.estimate)
            plant.step(t, dt, u)
            if sink is not None:
                sink.team_step(k, xm, u, plant.phi)
                if k % sample_links == 0:
                    sink.link_rows(t, ex.counter_rows())
            for r in comp:
                phi_hat[r][k] = brains[r].phi_hat
                phi[r][k] = plant.phi[plant.row(r)]
            if record_truth:
                xs[k + 1] = plant.x
                if hs is not None:
                    hs[k + 1] = plant.heading
            if recorder is not None and k % recorder.every == 0:
                recorder.callback(t, brains)
            if progress is not None and k % tick == 0:
                progress(t)
            self.k = k + 1
            if stop is not None and k + 1 < self.steps and stop(t + dt):
                self.stopped_at = (k + 1) * dt
                self._resize_arrays(k + 1)
                break
        self._xm = xm
        self.wall_s += time.perf_counter() - t0
        if progress is not None:
            progress(self.t)

    def _advance_batch(
        self,
        batch: TeamBatch,
        until: int | None,
        progress: Callable[[float], None] | None,
        stop: Callable[[float], bool] | None,
    ) -> None:
        """:meth:`advance` on the batch: the same loop, the team's step as one call."""
        sc, plant, brains = self.sc, self.plant, self.brains
        dt = sc.dt
        end = self.steps if until is None else min(until, self.steps)
        xs, u, recorder = self.xs, self._u, self.recorder
        phi_hat, phi, comp = self.phi_hat, self.phi, self._comp
        isolations, resizes, notes = self.isolations, self.resizes, self.notes
        record_truth = self.record_truth
        tick = max(1, self.steps // 200)
        xm = self._xm
        sink = self.sink
        if sink is not None:
            sink.attach(brains, {i: batch.used(i) for i in self.ids})
        sample_links = max(1, round(1.0 / dt))
        batch.refresh()
        t0 = time.perf_counter()
        try:
            for k in range(self.k, end):
                t = k * dt
                if k:
                    xm = plant.measure(t)
                batch.step(k, t, xm, u, isolations, resizes, notes)
                plant.step(t, dt, u)
                team = None
                if sink is not None:
                    team = batch.team_arrays()
                    if team is None:
                        batch.sync(light=True)
                    sink.team_step(k, xm, u, plant.phi, team)
                    if k % sample_links == 0:
                        sink.link_rows(t, batch.counter_rows())
                for r in comp:
                    phi_hat[r][k] = batch.phi_hat(r)
                    phi[r][k] = plant.phi[plant.row(r)]
                if record_truth:
                    xs[k + 1] = plant.x
                if recorder is not None and k % recorder.every == 0:
                    if sink is None or team is not None:
                        batch.sync(light=True)
                    before = batch.decisions()
                    recorder.callback(t, brains)
                    if batch.decisions() != before:
                        batch.refresh()  # the callback changed a Brain's decisions
                if progress is not None and k % tick == 0:
                    progress(t)
                self.k = k + 1
                if stop is not None and k + 1 < self.steps and stop(t + dt):
                    self.stopped_at = (k + 1) * dt
                    self._resize_arrays(k + 1)
                    break
        finally:
            batch.sync()
        self._xm = xm
        self.wall_s += time.perf_counter() - t0
        if progress is not None:
            progress(self.t)

    def _resize_arrays(self, steps: int) -> None:
        """Cut (or grow) the recorded arrays to ``steps`` steps, keeping the steps done."""
        k, dim, n_rob = self.k, self.sc.dim, len(self.ids)
        if self.record_truth:
            xs = np.empty((steps + 1, n_rob, dim))
            xs[: k + 1] = self.xs[: k + 1]
            self.xs = xs
        if self.hs is not None:
            hs = np.empty((steps + 1, n_rob))
            hs[: k + 1] = self.hs[: k + 1]
            self.hs = hs
        for arrays in (self.phi_hat, self.phi):
            for r, arr in arrays.items():
                grown = np.empty((steps, dim))
                grown[:k] = arr[:k]
                arrays[r] = grown
        self.steps = steps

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
            twin._resize_arrays(steps)
        return twin

    def result(self) -> RunResult:
        res = build_result(
            self.sc,
            seed=self.seed,
            steps=self.steps,
            x=self.xs,
            isolations=self.isolations,
            resizes=self.resizes,
            final_members={i: self.brains[i].members for i in self.ids},
            phi_hat=self.phi_hat,
            phi=self.phi,
            wall_s=self.wall_s,
            link_counters=self.exchange.counters(),
            thresholds_source=self._source,
            notes=self.notes,
            final_neighbours={i: self.brains[i].neighbours for i in self.ids},
            heading=self.hs,
        )
        res.stopped_at = self.stopped_at
        res.engine = dict(self.engine)
        if self.batch is not None:
            res.engine.update(self.batch.stats())
        return res


_LOCK_TYPES = {type(threading.Lock()): threading.Lock, type(threading.RLock()): threading.RLock}


def _fresh_lock(make: Callable[[], object], lock: object) -> tuple[Callable[[], object], tuple[()]]:
    return make, ()


def _deepcopy_with_fresh_locks(obj: InProcessRun) -> InProcessRun:
    """``copy.deepcopy`` where each lock (the link emulators and the clock guard their
    state with one) becomes a new, free lock: the run is single-threaded, none is held."""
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


__all__ = ["Estimate", "InProcessRun", "Recorder", "RunResult", "expected_faulty", "healthy_ids",
           "run_inprocess", "task_errors"]
