"""Calibrated thresholds: the largest residual of fault-free seeded runs, times a margin.

For robot i about robot k the calibrated constant is

    c_ik = margin * max_{seeds} max_{t >= warmup} ( ||^i r_k(t)|| - a_ik e^{-lambda t} )

where a_ik e^{-lambda t} is the transient term of (28) that the threshold keeps. The runs
are the scenario itself with its faults removed, on seeds ``seed_base + 0 .. seeds - 1``
(never the seeds a user runs by default), with the scenario's network, each as long as the
calibration horizon (:func:`calibration_horizon`: ``[thresholds] duration``, else the
scenario's own ``duration``; ``fdir run --duration`` pins the file's, so a run's length
never changes its thresholds). The result is tied to a fingerprint of everything that
shapes the residuals (team, topology, gains, noise, formation, path, detection warm-up,
network, step, horizon) and to the code that computes them, so a scenario changed on the
command line (``--robots 6``), or a new version of fdir, is recalibrated, not run with stale
values; a run of another length is not (docs/scheme.md §6).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import functools
import hashlib
import importlib.util
import json
import math
import multiprocessing
import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from fdir.agents.brain import Brain, Thresholds
from fdir.agents.params import CalibratedThresholds
from fdir.agents.topology import Topology
from fdir.cli.engine.inprocess import InProcessRun, Recorder, run_inprocess
from fdir.cli.scenario.build import (
    analytic_thresholds,
    threshold_floor,
    thresholds_from_table,
    transient_and_decay,
)
from fdir.cli.scenario.model import Scenario


@dataclass(frozen=True)
class Calibration:
    fingerprint: str
    margin: float
    seeds: tuple[int, ...]
    duration: float
    maxima: tuple[tuple[float, ...], ...]  # worst residual (less transient) per (i, k)
    values: tuple[tuple[float, ...], ...]  # maxima * margin

    def to_json(self) -> dict[str, Any]:
        return {
            "fingerprint": self.fingerprint,
            "margin": self.margin,
            "seeds": list(self.seeds),
            "duration": self.duration,
            "maxima": [list(r) for r in self.maxima],
            "values": [list(r) for r in self.values],
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Calibration:
        return cls(
            str(d["fingerprint"]),
            float(d["margin"]),
            tuple(int(s) for s in d["seeds"]),
            float(d["duration"]),
            tuple(tuple(float(v) for v in r) for r in d["maxima"]),
            tuple(tuple(float(v) for v in r) for r in d["values"]),
        )


# The code that shapes fault-free residuals: a change to any of it invalidates calibrations.
# Modules, not paths, so an installed fdir and a clone of the same code agree.
_CODE = (
    "fdir.agents.brain", "fdir.agents.formation", "fdir.agents.params",
    "fdir.agents.thresholds", "fdir.agents.topology", "fdir.plant.dynamics",
    "fdir.plant.models", "fdir.netem.radio",
    "fdir.cli.scenario.build", "fdir.cli.engine.exchange", "fdir.cli.engine.inprocess",
    "fdir.cli.engine.batch", "fdir.netem.emulator", "fdir.netem.links", "fdir.netem.clock",
)


@functools.cache
def code_version() -> str:
    """Hash of the sources of ``_CODE`` (so a stale cache never outlives a fix)."""
    h = hashlib.sha256()
    for name in _CODE:
        spec = importlib.util.find_spec(name)
        origin = spec.origin if spec is not None else None
        try:
            h.update(Path(origin).read_bytes() if origin else name.encode())
        except OSError:
            h.update(name.encode())
    return h.hexdigest()[:12]


_NOT_IN_FINGERPRINT = ("resize", "delta_d_max", "silence_s")


def calibration_horizon(sc: Scenario) -> float:
    """How long each calibration run lasts: ``[thresholds] duration`` when the scenario
    states one, else its ``duration``. (:func:`fdir.cli.scenario.overrides.apply_overrides`
    states the file's own when ``--duration`` changes the run's length.)"""
    th = sc.thresholds
    assert isinstance(th, CalibratedThresholds)
    return th.duration if th.duration is not None else sc.duration


def fingerprint(sc: Scenario) -> str:
    """Hash of what shapes fault-free residuals: the scenario less its faults, seed, names
    and length, the calibration settings (its horizon among them), and the code
    (:func:`code_version`)."""
    th = sc.thresholds
    assert isinstance(th, CalibratedThresholds)
    # The run's own length is not in it: only the calibration horizon shapes the values.
    data = sc.model_dump(
        mode="json", exclude={"name", "description", "seed", "faults", "thresholds", "duration"}
    )
    # What happens after an isolation (resize policy, its bound, healing, rejoining) and the silence
    # rule (off in calibration runs) cannot shape a fault-free run's residuals: one
    # calibration serves every policy.
    for name in _NOT_IN_FINGERPRINT:
        data["detection"].pop(name, None)
    data["team"].pop("heal", None)
    data["team"].pop("rejoin", None)  # who may come back after an exclusion: not a residual
    data["calibration"] = {
        "margin": th.margin,
        "seeds": th.seeds,
        "seed_base": th.seed_base,
        "horizon": calibration_horizon(sc),
    }
    data["code"] = code_version()
    blob = json.dumps(data, sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def _cache_dir() -> Path:
    base = os.environ.get("FDIR_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "fdir"
    )
    return Path(base) / "calibration"


def _worst_of_seed(free: Scenario, never: dict[int, Thresholds], seed: int, lam: float,
                   a: np.ndarray, warm: float) -> np.ndarray:
    """One fault-free run: the largest residual norm of each robot about each teammate past
    the warm-up, less the transient term (a process-pool task, so top level)."""
    ids = free.topology().ids
    worst = np.zeros((len(ids), len(ids)))

    def record(t: float, brains: dict[int, Brain]) -> None:
        if t < warm:
            return
        decay = math.exp(-lam * t)
        for p, i in enumerate(ids):
            b = brains[i]
            np.maximum(worst[p], b.residual_norms() - a[p] * decay, out=worst[p])

    run_inprocess(free, never, seed=seed, recorder=Recorder(record), record_truth=False)
    return worst


_shared_pool: Callable[[], cf.Executor] | None = None


def share_pool(pool: Callable[[], cf.Executor] | None) -> None:
    """Calibrations in this process submit their seeds' runs to ``pool()`` instead of each
    starting (and tearing down) a process pool of its own; None: the default, a pool each.
    For a process that calibrates many scenarios one after the other, such as a test
    session: each pool's start costs a fresh interpreter and fdir's imports per worker. The
    runs and their maximum are the same wherever they run."""
    global _shared_pool
    _shared_pool = pool


@contextlib.contextmanager
def _pool(n_jobs: int) -> Iterator[cf.Executor]:
    """The shared pool (:func:`share_pool`) or a new one of ``n_jobs`` processes. A
    calibration that fails or is interrupted leaves nothing running on the shared pool: it
    is shut down (its queued runs cancelled), and ``pool()`` must then give a new one."""
    if _shared_pool is not None:
        ex = _shared_pool()
        try:
            yield ex
        except BaseException:
            ex.shutdown(wait=True, cancel_futures=True)
            raise
        return
    # spawn: the caller may run threads (a progress display, zenoh), unsafe to fork.
    with cf.ProcessPoolExecutor(max_workers=n_jobs,
                                mp_context=multiprocessing.get_context("spawn")) as ex:
        yield ex


def calibration_jobs(seeds: int) -> int:
    """How many processes calibrate: one per core, at most one per seed; ``FDIR_JOBS``
    (a positive integer) caps it, e.g. ``FDIR_JOBS=1`` for one process."""
    jobs = os.cpu_count() or 1
    env = os.environ.get("FDIR_JOBS", "")
    if env.isdigit() and int(env) > 0:
        jobs = min(jobs, int(env))
    return max(1, min(jobs, seeds))


def _calibration_setup(sc: Scenario) -> tuple[
    CalibratedThresholds, tuple[int, ...], dict[int, dict[int, float]], float,
    dict[int, Thresholds], float, Scenario,
]:
    """What every calibration starts from: the settings, the ids, the transient terms and
    their decay, thresholds that never fire, the runs' length, and the fault-free scenario
    (no silence rule either: a calibration network with a link down must not exclude
    anybody)."""
    th = sc.thresholds
    assert isinstance(th, CalibratedThresholds)
    topo = sc.topology()
    ids = topo.ids
    trans, lam = transient_and_decay(sc, topo)
    never = {i: Thresholds(dict.fromkeys(ids, math.inf), trans[i], lam) for i in ids}
    duration = calibration_horizon(sc)
    free = sc.model_copy(update={
        "faults": (), "duration": duration,
        "detection": sc.detection.model_copy(update={"silence_s": 0.0}),
    })
    return th, ids, trans, lam, never, duration, free


def calibrate(sc: Scenario, progress: Any = None, jobs: int | None = None) -> Calibration:
    """Calibrate ``sc``'s thresholds. The seeds' runs are independent and their maximum does
    not depend on their order, so they run on ``jobs`` processes (default
    :func:`calibration_jobs`) with the very same result as one after the other."""
    th, ids, trans, lam, never, duration, free = _calibration_setup(sc)
    worst = np.zeros((len(ids), len(ids)))
    a = np.array([[trans[i][k] for k in ids] for i in ids])
    warm = sc.detection.warmup_s
    seeds = tuple(th.seed_base + s for s in range(th.seeds))
    n_jobs = calibration_jobs(len(seeds)) if jobs is None else max(1, min(jobs, len(seeds)))
    if n_jobs <= 1:
        for n, s in enumerate(seeds):
            np.maximum(worst, _worst_of_seed(free, never, s, lam, a, warm), out=worst)
            if progress is not None:
                progress(n + 1, len(seeds))
    else:
        with _pool(n_jobs) as ex:
            futures = [ex.submit(_worst_of_seed, free, never, s, lam, a, warm) for s in seeds]
            for n, f in enumerate(cf.as_completed(futures)):
                np.maximum(worst, f.result(), out=worst)
                if progress is not None:
                    progress(n + 1, len(seeds))
    maxima = tuple(tuple(float(v) for v in row) for row in worst)
    values = tuple(tuple(float(max(v, 1e-9) * th.margin) for v in row) for row in worst)
    return Calibration(fingerprint(sc), th.margin, seeds, duration, maxima, values)


def cached_calibration(sc: Scenario, progress: Any = None,
                       jobs: int | None = None) -> Calibration:
    fp = fingerprint(sc)
    return _cached(_cache_dir() / f"{fp}.json", fp, Calibration.from_json,
                   lambda: calibrate(sc, progress, jobs))


_C = TypeVar("_C", "Calibration", "AfterCalibration")


def _cached(path: Path, fp: str, load: Callable[[dict[str, Any]], _C],
            make: Callable[[], _C]) -> _C:
    """The calibration in ``path`` if it is for ``fp``, else ``make()``, stored there."""
    try:
        cal = load(json.loads(path.read_text()))
        if cal.fingerprint == fp:
            return cal
    except (OSError, ValueError, KeyError, TypeError):
        pass
    cal = make()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(cal.to_json()))
        tmp.replace(path)
    except OSError:
        pass  # a read-only cache only costs a recalibration next time
    return cal


# ---- the teams a run can reach: each team of N - 1, N - 2, ... ----------------------------


@dataclass(frozen=True)
class TeamCalibration:
    """The thresholds of the team left without ``removed``: rows and columns ``ids``."""

    removed: tuple[int, ...]
    ids: tuple[int, ...]
    maxima: tuple[tuple[float, ...], ...]
    values: tuple[tuple[float, ...], ...]

    def to_json(self) -> dict[str, Any]:
        return {"removed": list(self.removed), "ids": list(self.ids),
                "maxima": [list(r) for r in self.maxima], "values": [list(r) for r in self.values]}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> TeamCalibration:
        return cls(tuple(int(v) for v in d["removed"]), tuple(int(v) for v in d["ids"]),
                   tuple(tuple(float(v) for v in r) for r in d["maxima"]),
                   tuple(tuple(float(v) for v in r) for r in d["values"]))


@dataclass(frozen=True)
class AfterCalibration:
    """Thresholds for every team a run can reach, down to N - ``depth``.

    The calibration runs of the full team (same seeds, same length) are forked at
    ``t_drops[0]`` into one continuation per robot l, in which every other robot drops l
    (``Brain.drop``: as after an agreed isolation, healing included) and l, told so by its
    neighbours' estimates, parks. Each continuation is forked again at ``t_drops[1]`` into
    one per second robot m, and so on: a team of N - 2 is reached in both orders (l then m,
    m then l), as a run can reach it. Only teams that stay connected
    (:func:`stays_connected`) are calibrated; a cut one carries over. The worst residual of
    each remaining robot about each remaining robot, from the team's drop to the end (the
    re-forming transient included; not while a healed robot's test is quiet), over every
    seed and order, times the margin."""

    fingerprint: str
    margin: float
    seeds: tuple[int, ...]
    t_drops: tuple[float, ...]
    duration: float
    teams: tuple[TeamCalibration, ...]

    @property
    def depth(self) -> int:
        return len(self.t_drops)

    @property
    def t_drop(self) -> float:
        """When the first robot is dropped."""
        return self.t_drops[0]

    def to_json(self) -> dict[str, Any]:
        return {"fingerprint": self.fingerprint, "margin": self.margin,
                "seeds": list(self.seeds), "t_drops": list(self.t_drops),
                "duration": self.duration, "teams": [t.to_json() for t in self.teams]}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> AfterCalibration:
        return cls(str(d["fingerprint"]), float(d["margin"]),
                   tuple(int(v) for v in d["seeds"]), tuple(float(v) for v in d["t_drops"]),
                   float(d["duration"]), tuple(TeamCalibration.from_json(t) for t in d["teams"]))

    def tables(self, margin: float | None = None, floor: float = 0.0
               ) -> dict[int, dict[frozenset[int], dict[int, float]]]:
        """Robot -> removed set -> its constant about each robot left (``Thresholds.after``);
        ``margin``: the maxima times this one instead (``fdir sweep --margin``), by exactly
        :func:`calibrate`'s rule; ``floor``: the least constant about another robot (as
        fdir.cli.scenario.build.thresholds_from_table applies to the full team's)."""
        out: dict[int, dict[frozenset[int], dict[int, float]]] = {}
        for team in self.teams:
            rows = team.values if margin is None else tuple(
                tuple(float(max(v, 1e-9) * margin) for v in row) for row in team.maxima)
            for row, i in zip(rows, team.ids, strict=True):
                out.setdefault(i, {})[frozenset(team.removed)] = {
                    k: v if k == i else max(v, floor) for k, v in zip(team.ids, row, strict=True)}
        return out


def after_depth(sc: Scenario) -> int:
    """How many robots removed still leave a team with thresholds of its own
    (``[thresholds] after_resize_depth``, never below a team of 2; 0 with ``carry``)."""
    th = sc.thresholds
    if not isinstance(th, CalibratedThresholds):
        return 0
    return th.depth_for(sc.team.robots)


def drop_times(sc: Scenario) -> tuple[float, ...]:
    """When the continuations of :func:`calibrate_after` drop their first, second...
    robot: evenly from the warm-up to the end of the calibration run (depth 2: a third and
    two thirds of the way), each on a step."""
    duration = calibration_horizon(sc)
    warm = sc.detection.warmup_s
    depth = max(1, after_depth(sc))
    return tuple(round((warm + k * (duration - warm) / (depth + 1)) / sc.dt) * sc.dt
                 for k in range(1, depth + 1))


def drop_time(sc: Scenario) -> float:
    """When the continuations of :func:`calibrate_after` drop their first robot."""
    return drop_times(sc)[0]


def stays_connected(sc: Scenario, removed: Iterable[int]) -> bool:
    """Whether the team left without ``removed`` still forms one connected graph: always
    with ``[team] heal``; without it, the topology's edges among the robots left. A cut team
    is no team a run settles in: its cut-off robots park and the others exclude them (a
    smaller team again), so it gets no thresholds of its own (its cut-off robots' residuals
    freeze, and a table of them would be noise)."""
    if sc.team.heal:
        return True
    gone = set(removed)
    topo = sc.topology()
    left = tuple(i for i in topo.ids if i not in gone)
    edges = frozenset(e for e in topo.edges if gone.isdisjoint(e))
    return len(Topology(left, edges).components()) <= 1


def after_sequences(sc: Scenario) -> list[tuple[int, ...]]:
    """The drops a calibration continuation makes, in order (robot l, then m, ...): every
    sequence down to the depth whose every team stays connected."""
    ids, out = sc.ids, []

    def grow(seq: tuple[int, ...]) -> None:
        if len(seq) == after_depth(sc):
            return
        for l in ids:
            nxt = (*seq, l)
            if l not in seq and stays_connected(sc, nxt):
                out.append(nxt)
                grow(nxt)

    grow(())
    return out


def after_teams(sc: Scenario) -> set[frozenset[int]]:
    """The removed sets that :func:`calibrate_after` gives thresholds of their own."""
    return {frozenset(q) for q in after_sequences(sc)}


def after_runs(sc: Scenario) -> int:
    """Continuations per calibration seed (ring of 5, depth 2: 5 + 10)."""
    return len(after_sequences(sc))


def after_fingerprint(sc: Scenario) -> str:
    """:func:`fingerprint`, plus what shapes the smaller teams' runs: healing, the depth."""
    blob = json.dumps({"full": fingerprint(sc), "heal": sc.team.heal,
                       "depth": after_depth(sc), "after": 3})
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _after_of_seed(free: Scenario, never: dict[int, Thresholds], seed: int, lam: float,
                   trans: dict[int, dict[int, float]], t_drops: tuple[float, ...],
                   sequences: tuple[tuple[int, ...], ...],
                   progress: Callable[[], None] | None = None,
                   ) -> dict[tuple[int, ...], np.ndarray]:
    """One seed of :func:`calibrate_after`: the worst residual (less the transient) per
    team reached, keyed by the removed robots (sorted); a process-pool task, so top level.
    The work is shared: the run to the first drop is done once, each continuation to the
    next drop once, and every deeper team forks from its parent's continuation."""
    ids = free.topology().ids
    k_drops = [round(t / free.dt) for t in t_drops]
    worst: dict[tuple[int, ...], np.ndarray] = {}
    wanted = set(sequences)

    def branch(parent: InProcessRun, gone: tuple[int, ...], level: int) -> None:
        for l in ids:
            seq = (*gone, l)
            if seq not in wanted:
                continue
            left = tuple(i for i in ids if i not in seq)
            key = tuple(sorted(seq))
            w = worst.setdefault(key, np.zeros((len(left), len(left))))
            a = np.array([[trans[i][k] for k in left] for i in left])

            def record(t: float, brains: dict[int, Brain], left: tuple[int, ...] = left,
                       w: Any = w, a: Any = a) -> None:
                decay = math.exp(-lam * t)
                for p, i in enumerate(left):
                    b = brains[i]
                    if b.members == left and b.isolating(t):
                        np.maximum(w[p], b.residual_norms() - a[p] * decay, out=w[p])

            twin = parent.fork(recorder=Recorder(record))
            for i in left:
                twin.brains[i].drop(l, t_drops[level])
            if level + 1 < len(k_drops):
                twin.advance(until=k_drops[level + 1])
                branch(twin, seq, level + 1)
            twin.advance()
            if progress is not None:
                progress()

    run = InProcessRun(free, never, seed=seed, record_truth=False)
    run.advance(until=k_drops[0])
    branch(run, (), 0)
    return worst


def calibrate_after(sc: Scenario, progress: Any = None,
                    jobs: int | None = None) -> AfterCalibration:
    """:class:`AfterCalibration` for ``sc``. Cost per seed: one run to the first drop,
    a continuation of N - 1 robots from there per robot, one of N - 2 robots from the
    second drop per ordered pair that leaves the team connected... (depth 2, a ring of 5
    without healing: 5 and 10 continuations, about 5 full-team runs' worth). The seeds are
    independent and the maximum does not depend on their order, so they run on ``jobs``
    processes (default :func:`calibration_jobs`) with the very same result."""
    th, ids, trans, lam, never, duration, free = _calibration_setup(sc)
    depth = after_depth(sc)
    seeds = tuple(th.seed_base + s for s in range(th.seeds))
    if depth == 0:
        return AfterCalibration(after_fingerprint(sc), th.margin, seeds, (), duration, ())
    t_drops = drop_times(sc)
    sequences = tuple(after_sequences(sc))
    per_seed = len(sequences)
    total = len(seeds) * per_seed
    worst: dict[tuple[int, ...], np.ndarray] = {}

    def merge(w: dict[tuple[int, ...], np.ndarray]) -> None:
        for key, v in w.items():
            if key in worst:
                np.maximum(worst[key], v, out=worst[key])
            else:
                worst[key] = v.copy()

    n_jobs = calibration_jobs(len(seeds)) if jobs is None else max(1, min(jobs, len(seeds)))
    if n_jobs <= 1:
        done = 0

        def tick() -> None:
            nonlocal done
            done += 1
            if progress is not None:
                progress(done, total)

        for s in seeds:
            merge(_after_of_seed(free, never, s, lam, trans, t_drops, sequences, tick))
    else:
        with _pool(n_jobs) as ex:
            futures = [ex.submit(_after_of_seed, free, never, s, lam, trans, t_drops,
                                 sequences) for s in seeds]
            for n, f in enumerate(cf.as_completed(futures)):
                merge(f.result())
                if progress is not None:
                    progress((n + 1) * per_seed, total)
    order = sorted(worst, key=lambda r: (len(r), r))
    out = tuple(
        TeamCalibration(removed, tuple(i for i in ids if i not in removed),
                        tuple(tuple(float(v) for v in row) for row in worst[removed]),
                        tuple(tuple(float(max(v, 1e-9) * th.margin) for v in row)
                              for row in worst[removed]))
        for removed in order
    )
    return AfterCalibration(after_fingerprint(sc), th.margin, seeds, t_drops, duration, out)


def headroom_after_drop(sc: Scenario, thresholds: dict[int, Thresholds],
                        removed: tuple[int, ...], seed: int,
                        t_drop: float | tuple[float, ...],
                        duration: float) -> tuple[float, float]:
    """(before, after): the largest ||^i r_k|| / mu_ik(t) of a fault-free run of ``sc`` on
    ``seed``, over the robots and about the robots not in ``removed``, while the full team
    is together and once every robot has dropped ``removed`` (``Brain.drop``), while (24)
    runs. ``t_drop``: one time (all at once), or one per robot of ``removed``, in order (one
    after the other, as a run reaches the team; the teams in between count for neither).
    Under 1 the thresholds hold; 1 / margin is what the calibration seeds reach at most."""
    free = sc.model_copy(update={
        "faults": (), "duration": duration,
        "detection": sc.detection.model_copy(update={"silence_s": 0.0}),
    })
    times = (t_drop,) * len(removed) if isinstance(t_drop, float | int) else tuple(t_drop)
    if len(times) != len(removed) or list(times) != sorted(times):
        raise ValueError(f"drop times {times}: one per removed robot {removed}, in order")
    worst = [0.0, 0.0]
    run = InProcessRun(free, thresholds, seed=seed, record_truth=False)
    left = tuple(i for i in sc.ids if i not in removed)
    keep = set(left)
    full = tuple(sc.ids)

    def record(t: float, brains: dict[int, Brain]) -> None:
        for i in left:
            b = brains[i]
            if not b.isolating(t) or b.members not in (full, left):
                continue
            mask = np.array([k in keep for k in b.members])
            ratio = float(np.max((b.residual_norms() / b.threshold(t))[mask]))
            at = 0 if b.members == full else 1
            worst[at] = max(worst[at], ratio)

    run.recorder = Recorder(record)
    for l, t in zip(removed, times, strict=True):
        k = round(t / sc.dt)
        run.advance(until=k)
        for i in sc.ids:
            if i != l and i not in removed[:removed.index(l)]:
                run.brains[i].drop(l, k * sc.dt)
    run.advance()
    if run.isolations:
        raise RuntimeError(f"isolations in a fault-free run: {run.isolations}")
    return worst[0], worst[1]


def _after_path(sc: Scenario) -> Path:
    return _cache_dir() / f"{after_fingerprint(sc)}.after.json"


def cached_after(sc: Scenario, progress: Any = None,
                 jobs: int | None = None) -> AfterCalibration:
    """:func:`calibrate_after`, cached under $FDIR_CACHE like the full team's."""
    return _cached(_after_path(sc), after_fingerprint(sc), AfterCalibration.from_json,
                   lambda: calibrate_after(sc, progress, jobs))


def needs_after_calibration(sc: Scenario) -> bool:
    """True when resolving ``sc``'s thresholds will run :func:`calibrate_after`."""
    th = sc.thresholds
    return (isinstance(th, CalibratedThresholds) and after_depth(sc) > 0
            and not _after_path(sc).is_file())


def with_after(thresholds: dict[int, Thresholds],
               tables: dict[int, dict[frozenset[int], dict[int, float]]]) -> dict[int, Thresholds]:
    """``thresholds`` with the smaller teams' constants (``Thresholds.after``) added."""
    return {i: Thresholds(t.constant, t.transient, t.decay, t.source, tables.get(i, {}))
            for i, t in thresholds.items()}


def resolve_thresholds(sc: Scenario, progress: Any = None) -> dict[int, Thresholds]:
    """The thresholds a run uses: analytic, or calibrated (from the file, cache, or fresh);
    with ``after_resize = "calibrate"``, those of every team of N - 1 ... N - depth as well."""
    topo = sc.topology()
    th = sc.thresholds
    if not isinstance(th, CalibratedThresholds):
        return analytic_thresholds(sc, topo)
    # One count over both calibrations: the full team's runs, then the smaller teams'.
    ran = [0]

    def full_progress(done: int, total: int) -> None:
        ran[0] = total
        progress(done, total)

    def after_progress(done: int, total: int) -> None:
        progress(ran[0] + done, ran[0] + total)

    if th.values is not None and th.fingerprint == fingerprint(sc):
        out = thresholds_from_table(sc, topo, th.values)
    else:
        out = thresholds_from_table(sc, topo, cached_calibration(
            sc, full_progress if progress is not None else None).values)
    if after_depth(sc) > 0:
        out = with_after(out, cached_after(
            sc, after_progress if progress is not None else None).tables(
                floor=threshold_floor(sc)))
    return out


class CalibrationProgress:
    """``progress(done, total)`` for :func:`resolve_thresholds` that writes one plain line per
    fault-free run to ``write`` (stderr), so a run that calibrates never waits in silence,
    terminal or not; ``seconds`` is the time calibration took (0.0: none was needed)."""

    def __init__(self, write: Any, what: str = "calibrating thresholds") -> None:
        import time

        self._clock = time.perf_counter
        self._write = write
        self._what = what
        self._t0: float | None = None
        self._t1: float | None = None

    def start(self) -> None:
        self._t0 = self._clock()

    def __call__(self, done: int, total: int) -> None:
        now = self._clock()
        if self._t0 is None:
            self._t0 = now
        self._t1 = now
        if self._write is not None:
            self._write(f"{self._what}: fault-free run {done}/{total} done "
                    f"({now - self._t0:.1f} s so far)")

    @property
    def ran(self) -> bool:
        return self._t1 is not None

    @property
    def seconds(self) -> float:
        if self._t0 is None or self._t1 is None:
            return 0.0
        return self._t1 - self._t0


# ---- checking a file's thresholds against the code ---------------------------------------

CHECK_TOLERANCE = 0.01
"""Default relative change a threshold may show under ``fdir calibrate --check`` (1 %; the
file stores 6 significant digits, and a same-code recalibration is bit-for-bit the same)."""


class CalibrationCheckError(ValueError):
    """A scenario whose thresholds cannot be checked (none written, or the wrong shape)."""


@dataclass(frozen=True)
class ThresholdChange:
    """Robot ``robot``'s threshold about robot ``about``: in the file, and recalibrated now."""

    robot: int
    about: int
    file: float
    now: float

    @property
    def change(self) -> float:
        """Relative change, (now - file) / file."""
        return (self.now - self.file) / max(abs(self.file), 1e-300)

    def to_json(self) -> dict[str, Any]:
        return {"robot": self.robot, "about": self.about, "file": self.file, "now": self.now,
                "change": self.change}


@dataclass(frozen=True)
class CalibrationCheck:
    """The file's thresholds beside a recalibration with the code as it is now."""

    file_fingerprint: str | None
    calibration: Calibration
    tolerance: float
    changes: tuple[ThresholdChange, ...]  # every (robot, about) pair, row by row

    @property
    def fingerprint_current(self) -> bool:
        return self.file_fingerprint == self.calibration.fingerprint

    @property
    def moved(self) -> tuple[ThresholdChange, ...]:
        """The thresholds that changed by more than the tolerance."""
        return tuple(c for c in self.changes if not abs(c.change) <= self.tolerance)

    @property
    def largest(self) -> ThresholdChange:
        return max(self.changes, key=lambda c: abs(c.change))

    @property
    def ok(self) -> bool:
        return not self.moved

    def to_json(self) -> dict[str, Any]:
        cal = self.calibration
        return {
            "ok": self.ok,
            "tolerance": self.tolerance,
            "fingerprint": {"file": self.file_fingerprint, "now": cal.fingerprint,
                            "current": self.fingerprint_current},
            "seeds": list(cal.seeds),
            "duration": cal.duration,
            "margin": cal.margin,
            "largest": self.largest.to_json(),
            "moved": [c.to_json() for c in self.moved],
        }


def check_calibration(sc: Scenario, tolerance: float = CHECK_TOLERANCE,
                      progress: Any = None) -> CalibrationCheck:
    """Recalibrate ``sc`` (or reuse the cache of this very code and scenario) and compare
    with the values the scenario file holds, threshold by threshold."""
    th = sc.thresholds
    if not isinstance(th, CalibratedThresholds) or th.values is None:
        raise CalibrationCheckError(
            f"{sc.name}: the file holds no calibrated threshold values to check "
            "(write them with `fdir calibrate FILE --write`)")
    ids = sc.ids
    if len(th.values) != len(ids) or any(len(row) != len(ids) for row in th.values):
        raise CalibrationCheckError(
            f"{sc.name}: [thresholds] values are not {len(ids)} x {len(ids)} for "
            f"{len(ids)} robots (recalibrate with `fdir calibrate FILE --write`)")
    cal = cached_calibration(sc, progress)
    changes = tuple(
        ThresholdChange(i, k, float(th.values[a][b]), cal.values[a][b])
        for a, i in enumerate(ids) for b, k in enumerate(ids)
    )
    return CalibrationCheck(th.fingerprint, cal, tolerance, changes)
