"""`fdir sweep`: a scenario over a grid of network conditions, resize policies and margins.

A **cell** is one network condition (delay, loss, jitter, burst loss); a **group** is a cell
with one resize policy and one threshold margin; a **run** is a group with one seed. Every
run is the deterministic in-process run of the scenario with the cell's ``--net`` settings
on every link, the group's ``[detection] resize`` and the thresholds calibrated for that
cell (the same thresholds ``fdir run --net ...`` would use: one calibration per cell,
cached, computed in parallel with the runs). A margin rescales the cell's calibrated maxima
exactly as ``[thresholds] margin`` does.

Runs end early once their outcome is decided, never by guessing: a run stops when every
healthy robot has dropped every faulty one, ``settle_s + window_s`` later (the task error
is measured over the last ``window_s`` of that, after recovery); a run that has not
recovered by ``fault + tail_s`` stops there and says so. Everything up to the stop is bit
for bit what the full-length run has (the stop only truncates). ``full=True`` runs the
scenario's whole duration instead.

Work is spread over local processes (``jobs``, default every core) or an existing Dask
``distributed`` scheduler (``cluster``). Each finished run is appended to
``DIR/runs.jsonl`` at once, so an interrupted sweep resumes where it stopped; a directory
holding a sweep of another scenario, code version or stopping rule is refused.
"""

from __future__ import annotations

import concurrent.futures as cf
import copy
import csv
import hashlib
import heapq
import json
import math
import multiprocessing
import os
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from fdir.agents.brain import Brain
from fdir.agents.params import CalibratedThresholds
from fdir.cli.engine.inprocess import (
    InProcessRun,
    Recorder,
    RunResult,
    expected_faulty,
    healthy_ids,
    task_errors,
)
from fdir.cli.scenario.build import (
    analytic_thresholds,
    make_brain,
    make_reference,
    threshold_floor,
    thresholds_from_table,
)
from fdir.cli.scenario.model import Scenario, ScenarioError
from fdir.cli.study.calibrate import (
    AfterCalibration,
    Calibration,
    after_depth,
    after_fingerprint,
    after_teams,
    cached_after,
    cached_calibration,
    code_version,
    fingerprint,
    with_after,
)
from fdir.cli.study.summary import summarise
from fdir.netem.config import combine
from fdir.netem.emulator import message_totals
from fdir.netem.errors import NetSpecError
from fdir.plant.faults import format_fault_spec

SCHEMA = 1


class SweepError(ValueError):
    """A sweep that cannot start (bad grid, an output directory of another sweep)."""


# ----------------------------------------------------------------------------- the grid
@dataclass(frozen=True, order=True)
class Cell:
    """One network condition, applied to every link; with a ``[network.radio]``, the
    radio's ``range`` (m) and path-loss ``exponent`` too (None: the scenario's)."""

    delay_ms: float
    loss_pct: float
    jitter_ms: float = 0.0
    burst: str = ""  # a Gilbert-Elliott spec p/r[/1-h[/1-k]] (the --net ge= value), "" for none
    radio_range: float | None = None
    radio_exponent: float | None = None

    @property
    def radio(self) -> dict[str, float]:
        """The radio settings this cell changes (``range``, ``exponent``)."""
        out = {"range": self.radio_range, "exponent": self.radio_exponent}
        return {k: v for k, v in out.items() if v is not None}

    @property
    def key(self) -> str:
        b = self.burst.replace("/", "-").replace("%", "pct") if self.burst else "none"
        key = f"d{self.delay_ms:g}_l{self.loss_pct:g}_j{self.jitter_ms:g}_ge{b}"
        if self.radio:
            key += "".join(f"_{k[0]}{v:g}" for k, v in self.radio.items())  # _r2_e3
        return key

    @property
    def net_spec(self) -> str:
        spec = f"delay={self.delay_ms:g}ms,loss={self.loss_pct:g}%,jitter={self.jitter_ms:g}ms"
        return spec + (f",ge={self.burst}" if self.burst else "")

    def label(self) -> str:
        s = f"{self.delay_ms:g} ms, {self.loss_pct:g}%"
        if self.jitter_ms:
            s += f", jitter {self.jitter_ms:g} ms"
        if self.burst:
            s += f", GE {self.burst}"
        if self.radio_range is not None:
            s += f", radio range {self.radio_range:g} m"
        if self.radio_exponent is not None:
            s += f", exponent {self.radio_exponent:g}"
        return s


@dataclass(frozen=True, order=True)
class Group:
    """A cell with one resize policy and one threshold margin."""

    cell: Cell
    policy: str
    margin: float

    @property
    def key(self) -> str:
        return f"{self.cell.key}_{self.policy}_m{self.margin:g}"


@dataclass(frozen=True)
class Settings:
    """How each run is cut short (see the module docstring)."""

    full: bool = False
    settle_s: float = 5.0
    window_s: float = 10.0
    tail_s: float | None = None  # default: delta_d_max + 30 s + settle + window

    def tail_for(self, sc: Scenario) -> float:
        if self.tail_s is not None:
            return self.tail_s
        return sc.detection.delta_d_max + 30.0 + self.settle_s + self.window_s


@dataclass(frozen=True)
class Grid:
    delays_ms: tuple[float, ...]
    losses_pct: tuple[float, ...]
    jitters_ms: tuple[float, ...] = (0.0,)
    bursts: tuple[str, ...] = ("",)
    policies: tuple[str, ...] = ("paper",)
    margins: tuple[float, ...] = ()  # empty: the scenario's own margin
    seeds: int = 10
    # The radio's range (m) and exponent ([network.radio]); empty: the scenario's.
    ranges: tuple[float, ...] = ()
    exponents: tuple[float, ...] = ()

    def cells(self) -> list[Cell]:
        ranges: tuple[float | None, ...] = self.ranges or (None,)
        exponents: tuple[float | None, ...] = self.exponents or (None,)
        return [
            Cell(d, lo, j, b, r, e)
            for d in self.delays_ms
            for lo in self.losses_pct
            for j in self.jitters_ms
            for b in self.bursts
            for r in ranges
            for e in exponents
        ]


def base_margin(sc: Scenario) -> float:
    th = sc.thresholds
    return th.margin if isinstance(th, CalibratedThresholds) else math.nan


def groups(sc: Scenario, grid: Grid) -> list[Group]:
    margins = grid.margins or (base_margin(sc),)
    return [Group(c, p, m) for c in grid.cells() for p in grid.policies for m in margins]


def run_seeds(sc: Scenario, grid: Grid) -> list[int]:
    return [sc.seed + s for s in range(grid.seeds)]


def cell_scenario(sc: Scenario, cell: Cell) -> Scenario:
    """The scenario with the cell's network on every link (as ``fdir run --net SPEC``),
    and the cell's radio range and exponent."""
    try:
        net = combine(sc.network, [cell.net_spec])
    except NetSpecError as exc:
        raise SweepError(f"network cell {cell.label()}: {exc}") from None
    if cell.radio:
        if net.radio is None:
            raise SweepError(f"--range / --exponent: scenario {sc.name!r} has no "
                             "[network.radio]")
        net = net.model_copy(update={"radio": net.radio.model_copy(update=cell.radio)})
    return sc.model_copy(update={"network": net})


def validate(sc: Scenario, grid: Grid) -> None:
    """Every grid value checked before anything runs: a bad one is an error naming it."""
    if grid.seeds < 1:
        raise SweepError("--seeds must be at least 1")
    for name, vals in (("--delay", grid.delays_ms), ("--loss", grid.losses_pct),
                       ("--jitter", grid.jitters_ms)):
        if not vals:
            raise SweepError(f"{name}: give at least one value")
        if any(not math.isfinite(v) or v < 0 for v in vals):
            raise SweepError(f"{name}: values must be finite and >= 0, got {list(vals)}")
    if any(v > 100 for v in grid.losses_pct):
        raise SweepError(f"--loss: a loss rate is at most 100%, got {list(grid.losses_pct)}")
    for name, vals in (("--range", grid.ranges), ("--exponent", grid.exponents)):
        if any(not math.isfinite(v) or v <= 0 for v in vals):
            raise SweepError(f"{name}: values must be finite and > 0, got {list(vals)}")
    if (grid.ranges or grid.exponents) and sc.network.radio is None:
        raise SweepError(f"--range / --exponent: scenario {sc.name!r} has no [network.radio]")
    if not isinstance(sc.thresholds, CalibratedThresholds) and grid.margins:
        raise SweepError("--margin needs calibrated thresholds; this scenario's are analytic")
    # Below 1 is allowed (the false-alarm side of the trade-off curve; the command warns).
    if any(not math.isfinite(m) or m <= 0.0 for m in grid.margins):
        raise SweepError(f"--margin: each margin must be > 0, got {list(grid.margins)}")
    for p in grid.policies:
        try:
            sc.with_overrides(**{"detection.resize": p})
        except ScenarioError as exc:
            raise SweepError(f"--policy {p}: {exc}") from None
    for c in grid.cells():
        cs = cell_scenario(sc, c)
        try:
            cs.topology()
        except ValueError as exc:  # pragma: no cover - the scenario was validated already
            raise SweepError(str(exc)) from None


# ----------------------------------------------------------------------------- one run
def calibrate_cell(sc: Scenario, cell: Cell) -> dict[str, Any]:
    """The cell's calibration (cache first), as JSON; what a worker returns. With
    ``[thresholds] after_resize = "calibrate"``, the smaller teams' calibration too (key
    ``after``), as ``fdir run --net ...`` would use."""
    cs = cell_scenario(sc, cell)
    # One process per calibration: the sweep already spreads cells over its workers.
    out = cached_calibration(cs, jobs=1).to_json()
    if after_depth(cs) > 0:
        out["after"] = cached_after(cs, jobs=1).to_json()
    return out


def cell_calibration_current(sc: Scenario, cell: Cell, cal: Any) -> bool:
    """Whether a stored cell calibration is for this code and scenario (and holds the
    smaller teams' when the scenario asks for them)."""
    if not isinstance(cal, dict):
        return False
    cs = cell_scenario(sc, cell)
    if cal.get("fingerprint") != fingerprint(cs):
        return False
    if after_depth(cs) == 0:
        return True
    after = cal.get("after")
    return isinstance(after, dict) and after.get("fingerprint") == after_fingerprint(cs)


def thresholds_for(sc: Scenario, cal: dict[str, Any] | None, margin: float) -> dict[int, Any]:
    topo = sc.topology()
    if cal is None:
        return analytic_thresholds(sc, topo)
    maxima = Calibration.from_json(cal).maxima
    # Exactly calibrate()'s rule with the group's margin.
    table = tuple(tuple(float(max(v, 1e-9) * margin) for v in row) for row in maxima)
    out = thresholds_from_table(sc, topo, table)
    if "after" in cal:
        out = with_after(out, AfterCalibration.from_json(cal["after"]).tables(
            margin, floor=threshold_floor(sc)))
    return out


def fault_time(sc: Scenario) -> float | None:
    """When the last fault the scheme should isolate starts (within the run), or None."""
    bad = set(expected_faulty(sc))
    ts = [f.t_start for f in sc.faults if f.robot in bad and f.t_start < sc.duration]
    return max(ts) if ts else None


class _Watch:
    """Per-step observer: when every healthy robot has dropped every faulty one, and
    whether any consensus step combined blocks of different robots."""

    def __init__(self, sc: Scenario, faulty: set[int], healthy: list[int]) -> None:
        self.faulty = faulty
        self.healthy = healthy
        self.t_recovered: float | None = None
        self.mixed_steps = 0  # steps where a robot combined an estimate with other members
        self.misaligned_steps = 0
        self.max_misalignment = 0.0
        self.ex: Any = None  # the run's exchange (its inboxes are what the brains read)
        self._kodt = sc.gains.k_o * sc.dt
        self._prev: dict[int, tuple[tuple[int, ...], np.ndarray]] = {}

    def __call__(self, t: float, brains: dict[int, Brain]) -> None:
        if self.t_recovered is None and self.faulty and all(
            not (self.faulty & set(brains[h].members)) for h in self.healthy
        ):
            self.t_recovered = t
        # The healthy robots only: an excluded robot is told and parks (it stops its
        # consensus), which is not a misalignment.
        for i in self.healthy:
            b = brains[i]
            prev = self._prev.get(i)
            if prev is not None and prev[0] == b.members:
                self._check(i, b, prev[1])
            self._prev[i] = (b.members, b.y_hat.copy())

    def _check(self, i: int, b: Brain, y_prev: np.ndarray) -> None:
        """Recompute, by member id, the consensus sum the brain used this step; a block
        combined with another robot's block shows as a mismatch. Only steps where some
        neighbour held another member list are checked (the others need no alignment)."""
        inbox = self.ex.inbox(i)
        ests = [inbox[j] for j in b.neighbours if j in inbox]
        if all(e.members == b.members for e in ests):
            return
        self.mixed_steps += 1
        index = {k: p for p, k in enumerate(b.members)}
        expect = np.zeros_like(y_prev)
        for e in ests:
            for p, k in enumerate(e.members):
                q = index.get(k)
                if q is not None:
                    expect[q] += e.y_hat[p] - y_prev[q]
        used = (b.y_hat - y_prev) / self._kodt  # the residual r of (22), own row included
        own = index[b.id]
        rows = [q for q in range(len(b.members)) if q != own]
        err = float(np.max(np.abs(used[rows] - expect[rows]))) if rows else 0.0
        self.max_misalignment = max(self.max_misalignment, err)
        if err > 1e-6 * (1.0 + float(np.max(np.abs(expect)))):
            self.misaligned_steps += 1


def _pct(values: Sequence[float | None], q: float) -> float | None:
    """Percentile over runs, a missing value (never happened) counting as infinitely late;
    an actual sample (no interpolation), so ``inf`` means: more than 100-q % never did."""
    if not values:
        return None
    arr = np.array([math.inf if v is None else v for v in values], dtype=float)
    return float(np.percentile(arr, q, method="inverted_cdf"))


def _capped(cs: Scenario, settings: Settings) -> tuple[Scenario, float | None]:
    t_fault = fault_time(cs)
    if settings.full or t_fault is None:
        return cs, None
    cap = min(cs.duration, t_fault + settings.tail_for(cs))
    return cs.model_copy(update={"duration": cap}), cap


def _same(a: Any, b: Any) -> bool:
    """Deep equality of two attribute values (arrays, containers, models, anything)."""
    if a is b:
        return True
    if type(a) is not type(b):
        return False
    if isinstance(a, np.ndarray):
        return a.shape == b.shape and a.dtype == b.dtype and bool(
            np.array_equal(a, b, equal_nan=a.dtype.kind in "fc")
        )
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    try:
        return bool(a == b)
    except (ValueError, TypeError):
        return False


def _state(obj: Any) -> dict[str, Any]:
    names = list(getattr(obj, "__dict__", {}))
    for cls in type(obj).__mro__:
        names += [n for n in getattr(cls, "__slots__", ()) if n not in names]
    return {n: getattr(obj, n) for n in names if hasattr(obj, n)}


def _set_policy(
    run: InProcessRun, old_sc: Scenario, sc: Scenario, thresholds: dict[int, Any]
) -> None:
    """Switch a forked run's brains from the detection settings of ``old_sc`` (what they
    were built with) to those of ``sc`` (its resize policy).

    Without reaching into the brain's internals: two fresh brains are built, one with the
    run's settings and one with ``sc``'s, and every attribute in which they differ (the
    settings and whatever the brain derives from them at construction) is taken from the
    new one; all the rest (the state the run has built up) is kept.
    """
    run.sc = sc
    if _same(old_sc.detection, sc.detection):
        return
    topo = sc.topology()
    ref = make_reference(old_sc)
    for p, (i, b) in enumerate(run.brains.items()):
        x0 = np.zeros(sc.dim) + p  # any first measurement, the same for both
        was = _state(make_brain(old_sc, topo, i, thresholds[i], x0, ref))
        new = _state(make_brain(sc, topo, i, thresholds[i], x0, ref))
        for name, value in new.items():
            if name not in was or not _same(was[name], value):
                setattr(b, name, value)


def run_point(
    sc: Scenario,
    cell: Cell,
    margin: float,
    seed: int,
    policies: tuple[str, ...],
    cal: dict[str, Any] | None,
    settings: Settings,
) -> list[dict[str, Any]]:
    """The runs of one (cell, margin, seed), one per policy: rows for the tables.

    Before any isolation the resize policy changes nothing (it only says when to drop a
    robot already isolated), so the runs share their beginning up to the fault: it is run
    once and forked, each copy continuing under its policy. When something is isolated
    before the fault (a false alarm), the policies differ from there, and each policy's
    run is done from the start instead. Either way each row is bit for bit the run
    ``fdir run`` would do with that policy (a test checks it).
    """
    cell_sc = cell_scenario(sc, cell)
    scs = {p: _capped(cell_sc.with_overrides(**{"detection.resize": p}), settings) for p in policies}
    first = scs[policies[0]][0]
    thresholds = thresholds_for(first, cal, margin)
    t_fault = fault_time(first)
    faulty = set(expected_faulty(first)) if t_fault is not None else set()
    healthy = healthy_ids(first) if t_fault is not None else list(first.ids)
    watch = _Watch(first, faulty, healthy)
    after = settings.settle_s + settings.window_s

    def stopper(w: _Watch) -> Callable[[float], bool]:
        def stop(t: float) -> bool:
            return (not settings.full) and w.t_recovered is not None and (
                t >= w.t_recovered + after - 1e-9
            )
        return stop

    shared = 0.0
    if t_fault is not None and len(policies) > 1:
        base = InProcessRun(first, thresholds, seed=seed, recorder=Recorder(watch))
        watch.ex = base.exchange
        # Up to the first fault the scheme should isolate (several faults: the earliest).
        t_first = min(f.t_start for f in first.faults if f.robot in faulty)
        base.advance(until=round(t_first / first.dt), stop=lambda t: bool(base.isolations))
        shared = base.t if not base.isolations else 0.0
        base.recorder = None
        watch.ex = None  # each fork gets its own copy of the watch, bound to its exchange
    rows = []
    for p in policies:
        psc, cap = scs[p]
        if shared > 0.0:
            w = copy.deepcopy(watch)
            run = base.fork(psc, Recorder(w))
            w.ex = run.exchange
            _set_policy(run, first, psc, thresholds)
        else:
            w = _Watch(psc, faulty, healthy)
            run = InProcessRun(psc, thresholds, seed=seed, recorder=Recorder(w))
            w.ex = run.exchange
        t0 = time.process_time()
        run.advance(stop=stopper(w))
        res = run.result()
        row = _row(psc, Group(cell, p, margin), seed, res, w, t_fault, faulty, healthy,
                   settings, cap)
        row["shared_prefix_s"] = round(shared, 3)
        row["cpu_s"] = round(time.process_time() - t0, 3)
        rows.append(row)
    return rows


def _row(
    sc: Scenario,
    group: Group,
    seed: int,
    res: RunResult,
    watch: _Watch,
    t_fault: float | None,
    faulty: set[int],
    healthy: list[int],
    settings: Settings,
    cap: float | None,
) -> dict[str, Any]:
    end = res.stopped_at if res.stopped_at is not None else sc.duration
    false_alarms = [(d.by, d.robot, d.t, d.cause) for d in res.isolations
                    if d.robot not in faulty]
    first: float | None = None
    last: float | None = None
    isolated_all = bool(faulty)
    if t_fault is not None:
        # Each isolation from its own robot's fault (several faults: each its own start).
        starts = {f: min(x.t_start for x in sc.faults if x.robot == f) for f in faulty}
        found = {(d.by, d.robot): d.t for d in res.isolations if d.robot in faulty}
        times = [t - starts[f] for (by, f), t in found.items() if by in healthy]
        first = min(times) if times else None
        per = [found[(h, f)] - starts[f] if (h, f) in found else None
               for h in healthy for f in faulty if h != f]
        isolated_all = all(v is not None for v in per)
        last = max(v for v in per if v is not None) if isolated_all and per else None
    finals = {h: res.final_members[h] for h in healthy}
    agree = len(set(finals.values())) == 1
    th = sc.thresholds
    own = after_teams(sc) if after_depth(sc) > 0 else set()
    reached = sorted({tuple(sorted(set(sc.ids) - set(r.members))) for r in res.resizes},
                     key=lambda t: (len(t), t))
    expected_members = tuple(i for i in sc.ids if i not in faulty)
    members_ok = agree and next(iter(finals.values())) == expected_members
    recovered = watch.t_recovered is not None
    if recovered and not settings.full:
        win_sc = sc.model_copy(update={"duration": end})
        centroid, formation = task_errors(win_sc, res, settings.window_s)
    else:
        win_sc = sc.model_copy(update={"duration": end})
        centroid, formation = task_errors(win_sc, res, min(settings.window_s, end))

    def rel(v: float | None) -> float | None:
        return None if v is None else round(v, 4)

    # What `fdir run` would say of the run as far as it went (several faults, a cut graph).
    summary = summarise(sc.model_copy(update={"duration": end}), res, mode="sweep")
    graph = summary["graph"]

    return {
        "key": f"{group.key}_s{seed}",
        **group_fields(group),
        "seed": seed,
        "fault_t": t_fault,
        "faulty": sorted(faulty),
        "healthy": healthy,
        "false_alarms": len(false_alarms),
        # [by, robot, t, cause]: "silence" and "liveliness" are communication-fault verdicts,
        # not residuals over their thresholds.
        "false_alarm_list": [[by, r, round(t, 3), c] for by, r, t, c in false_alarms],
        "false_alarm_causes": sorted({c for *_, c in false_alarms}),
        # None: nothing to isolate in this scenario (then neither rate means anything).
        "isolated_by_all": (isolated_all and not false_alarms) if faulty else None,
        "first_isolation_s": rel(first),
        "last_isolation_s": rel(last),
        "resized_all_s": rel(None if watch.t_recovered is None or t_fault is None
                             else watch.t_recovered - t_fault),
        "members_agree": agree,
        "members_expected": members_ok,
        "final_members": sorted({tuple(v) for v in finals.values()}),
        # Which thresholds the smaller teams ran with (as the run summary's
        # thresholds_after_resize): their own down to N - depth, else carried over.
        "after_resize": th.after_resize if isinstance(th, CalibratedThresholds) else "carry",
        "thresholds_carried_over": [list(t) for t in reached if frozenset(t) not in own],
        "mixed_steps": watch.mixed_steps,
        "misaligned_steps": watch.misaligned_steps,
        "consistent": agree and watch.misaligned_steps == 0,
        "recovered": recovered if faulty else None,
        "centroid_rms": round(centroid, 6),
        "formation_rms": round(formation, 6),
        "observed_s": round(end, 3),
        # Messages lost on the links (netem and radio), percent of those sent.
        "messages_lost_pct": message_totals(res.link_counters)["loss_pct"],
        "stopped_early": res.stopped_at is not None,
        "cap_s": cap,
        "exit_code": summary["exit_code"],
        "problems": summary["problems"],
        "components": graph["components"],
        "cut_by": graph["cut_by"],
        "members_agree_within_components": graph["members_agree_within_components"],
        "wall_s": round(res.wall_s, 3),
    }


# ----------------------------------------------------------------------------- aggregation
RATE_METRICS = ("false_alarm_rate", "correct_isolation_rate", "consistency_rate")
TIME_METRICS = ("first_isolation", "last_isolation", "resized_all")


def group_fields(group: Group) -> dict[str, Any]:
    """The columns that name a row's group: its network condition, policy and margin."""
    return {
        "group": group.key,
        "cell": group.cell.key,
        "delay_ms": group.cell.delay_ms,
        "loss_pct": group.cell.loss_pct,
        "jitter_ms": group.cell.jitter_ms,
        "burst": group.cell.burst,
        **({"radio_range": group.cell.radio_range, "radio_exponent": group.cell.radio_exponent}
           if group.cell.radio else {}),
        "policy": group.policy,
        "margin": group.margin,
    }


def _rate(rows: list[dict[str, Any]], key: str) -> float | None:
    vals = [r[key] for r in rows if r[key] is not None]
    return sum(bool(v) for v in vals) / len(vals) if vals else None


def aggregate(group: Group, rows: list[dict[str, Any]]) -> dict[str, Any]:
    n = len(rows)
    out: dict[str, Any] = {
        **group_fields(group),
        "runs": n,
        "false_alarm_rate": sum(r["false_alarms"] > 0 for r in rows) / n,
        "false_alarms": sum(r["false_alarms"] for r in rows),
        "false_alarm_causes": sorted({c for r in rows for c in r.get("false_alarm_causes", ())}),
        "correct_isolation_rate": _rate(rows, "isolated_by_all"),
        "consistency_rate": sum(bool(r["consistent"]) for r in rows) / n,
        "members_expected_rate": sum(bool(r["members_expected"]) for r in rows) / n,
        "misaligned_runs": sum(r["misaligned_steps"] > 0 for r in rows),
        "recovered_rate": _rate(rows, "recovered"),
        # Runs in which a smaller team ran on the full team's thresholds, carried over.
        "thresholds_carried_runs": sum(bool(r.get("thresholds_carried_over")) for r in rows),
    }
    for m in TIME_METRICS:
        vals = [r[f"{m}_s"] for r in rows]
        out[f"{m}_n"] = sum(v is not None for v in vals)
        for q in (50, 95):
            v = _pct(vals, q)
            out[f"{m}_p{q}"] = None if v is None or not math.isfinite(v) else round(v, 4)
            out[f"{m}_p{q}_never"] = v is not None and not math.isfinite(v)
    # After recovery; a scenario with nothing to isolate: its last window.
    form = [r["formation_rms"] for r in rows if r["recovered"] is not False]
    cent = [r["centroid_rms"] for r in rows if r["recovered"] is not False]
    out["formation_rms_p50"] = round(float(np.median(form)), 6) if form else None
    out["formation_rms_max"] = round(float(np.max(form)), 6) if form else None
    out["centroid_rms_p50"] = round(float(np.median(cent)), 6) if cent else None
    out["observed_s_mean"] = round(float(np.mean([r["observed_s"] for r in rows])), 2)
    lost = [r["messages_lost_pct"] for r in rows if r.get("messages_lost_pct") is not None]
    out["messages_lost_pct_p50"] = round(float(np.median(lost)), 3) if lost else None
    return out


# ----------------------------------------------------------------------------- executors
class _Pool(Protocol):
    def width(self, local: int) -> int: ...
    def submit(self, fn: Callable[..., Any], *args: Any) -> Any: ...
    def wait_any(self, futures: set[Any]) -> tuple[set[Any], set[Any]]: ...
    def close(self) -> None: ...


class _Inline:
    """jobs=1: everything in this process, in order (no pickling, no children)."""

    def width(self, local: int) -> int:
        return 1

    def submit(self, fn: Callable[..., Any], *args: Any) -> Any:
        f: cf.Future[Any] = cf.Future()
        try:
            f.set_result(fn(*args))
        except Exception as exc:
            f.set_exception(exc)
        return f

    def wait_any(self, futures: set[Any]) -> tuple[set[Any], set[Any]]:
        return set(futures), set()

    def close(self) -> None:
        pass


class _Local:
    def width(self, local: int) -> int:
        return local

    def __init__(self, jobs: int) -> None:
        # spawn: the parent runs rich's refresh thread; forking a threaded process is unsafe.
        self._ex = cf.ProcessPoolExecutor(
            max_workers=jobs, mp_context=multiprocessing.get_context("spawn")
        )

    def submit(self, fn: Callable[..., Any], *args: Any) -> Any:
        return self._ex.submit(fn, *args)

    def wait_any(self, futures: set[Any]) -> tuple[set[Any], set[Any]]:
        done, rest = cf.wait(futures, return_when=cf.FIRST_COMPLETED)
        return set(done), set(rest)

    def close(self) -> None:
        self._ex.shutdown(wait=True, cancel_futures=True)


class _Dask:
    def __init__(self, address: str) -> None:
        try:
            import distributed
        except ImportError:
            raise SweepError(
                "--cluster needs the 'distributed' package: pip install 'fdir[cluster]'"
            ) from None
        self._d = distributed
        try:
            self._client = distributed.Client(address, timeout="10s")  # type: ignore[no-untyped-call]
        except (OSError, TimeoutError) as exc:
            raise SweepError(f"--cluster {address}: cannot reach the scheduler ({exc})") from None

    def width(self, local: int) -> int:
        threads = self._client.nthreads()  # type: ignore[no-untyped-call]
        return max(1, sum(int(v) for v in threads.values()))

    def submit(self, fn: Callable[..., Any], *args: Any) -> Any:
        return self._client.submit(fn, *args, pure=False)

    def wait_any(self, futures: set[Any]) -> tuple[set[Any], set[Any]]:
        done, rest = self._d.wait(list(futures), return_when="FIRST_COMPLETED")  # type: ignore[no-untyped-call]
        return set(done), set(rest)

    def close(self) -> None:
        self._client.close()  # type: ignore[no-untyped-call]


# ----------------------------------------------------------------------------- the sweep
@dataclass
class SweepResult:
    out: Path
    rows: list[dict[str, Any]]
    cells: list[dict[str, Any]]
    ran: int
    skipped: int
    failed: list[str]
    calibrated: int
    wall_s: float
    meta: dict[str, Any] = field(default_factory=dict)


def manifest(sc: Scenario, settings: Settings) -> dict[str, Any]:
    """What a directory's runs depend on: a re-run with another is refused."""
    data = sc.model_dump(mode="json")
    blob = json.dumps({"scenario": data, "settings": asdict(settings),
                       "code": code_version()}, sort_keys=True).encode()
    return {
        "schema": SCHEMA,
        "scenario": sc.name,
        "scenario_hash": hashlib.sha256(blob).hexdigest()[:16],
        "code": code_version(),
        "settings": asdict(settings),
    }


def _read_rows(path: Path) -> dict[str, dict[str, Any]]:
    rows: dict[str, dict[str, Any]] = {}
    if not path.exists():
        return rows
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            r = json.loads(line)
            rows[str(r["key"])] = r
        except (ValueError, KeyError, TypeError):
            continue  # a line cut by an interrupted write: that run is simply redone
    return rows


Progress = Callable[[str, int, int], None]


def sweep(
    sc: Scenario,
    grid: Grid,
    out: Path,
    settings: Settings = Settings(),
    jobs: int | None = None,
    cluster: str | None = None,
    progress: Progress | None = None,
) -> SweepResult:
    """Run (or resume) the sweep into ``out`` and write its tables; figures are separate
    (:func:`fdir.cli.report.sweep_figures.draw`)."""
    validate(sc, grid)
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    man = _claim(out, manifest(sc, settings))
    cal_dir = out / "calibration"
    cal_dir.mkdir(exist_ok=True)
    runs_path = out / "runs.jsonl"
    have = _read_rows(runs_path)
    todo, skipped = _plan(sc, grid, have)
    cals, need_cal = _stored_calibrations(sc, todo, cal_dir)
    workers = jobs if jobs is not None else (os.cpu_count() or 1)
    pool: _Pool
    if cluster is not None:
        pool = _Dask(cluster)
    elif workers <= 1 or len(todo) + len(need_cal) <= 1:
        pool = _Inline()
    else:
        pool = _Local(workers)
    work = _Work(sc, settings, grid, todo, cals, cal_dir, have, pool, workers, progress)
    try:
        work.run(need_cal, runs_path)
    finally:
        pool.close()
    wall = time.perf_counter() - t0
    grps = groups(sc, grid)
    seeds = run_seeds(sc, grid)
    rows = [have[f"{g.key}_s{s}"] for g in grps for s in seeds if f"{g.key}_s{s}" in have]
    by_group: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by_group.setdefault(r["group"], []).append(r)
    cells = [aggregate(g, by_group[g.key]) for g in grps if g.key in by_group]
    ran = work.done_runs - sum(1 for x in work.failed if not x.startswith("calibration of"))
    meta = {
        **man,
        "grid": {
            "delay_ms": list(grid.delays_ms), "loss_pct": list(grid.losses_pct),
            "jitter_ms": list(grid.jitters_ms), "burst": list(grid.bursts),
            "policy": list(grid.policies),
            "margin": list(grid.margins) or [base_margin(sc)], "seeds": seeds,
        },
        "faults": [format_fault_spec(f) for f in sc.faults],
        "runs_total": len(grps) * len(seeds),
        "runs_done_now": ran,
        "runs_skipped": skipped,
        "calibrations_now": len(need_cal),
        "failed": work.failed,
        "complete": len(rows) == len(grps) * len(seeds),
        "wall_s": round(wall, 2),
        "workers": "cluster " + cluster if cluster else workers,
        "load_avg": list(os.getloadavg()),
    }
    write_tables(out, rows, cells, meta)
    return SweepResult(out, rows, cells, ran, skipped, work.failed, len(need_cal), wall, meta)


def _claim(out: Path, man: dict[str, Any]) -> dict[str, Any]:
    """``out``'s manifest: written if new, and a directory of another sweep refused."""
    man_path = out / "manifest.json"
    if man_path.exists():
        try:
            old = json.loads(man_path.read_text(encoding="utf-8"))
        except ValueError:
            old = None
        if not isinstance(old, dict) or old.get("scenario_hash") != man["scenario_hash"]:
            raise SweepError(
                f"{out} holds a sweep of another scenario, fdir version or stopping rule "
                f"(manifest {None if not isinstance(old, dict) else old.get('scenario_hash')}, "
                f"this sweep {man['scenario_hash']}): use another --out, or remove it"
            )
    else:
        man_path.write_text(json.dumps(man, indent=1), encoding="utf-8")
    return man


Todo = dict[Cell, list[tuple[float, int, tuple[str, ...]]]]


def _plan(sc: Scenario, grid: Grid, have: dict[str, dict[str, Any]]) -> tuple[Todo, int]:
    """The points still to run, per cell: (margin, seed, the policies missing); and how many
    runs are already there. A point is (cell, margin, seed): its policies' runs share their
    beginning (run_point)."""
    todo: Todo = {}
    skipped = 0
    for cell in grid.cells():
        for m in grid.margins or (base_margin(sc),):
            for s in run_seeds(sc, grid):
                missing = tuple(
                    p for p in grid.policies if f"{Group(cell, p, m).key}_s{s}" not in have
                )
                skipped += len(grid.policies) - len(missing)
                if missing:
                    todo.setdefault(cell, []).append((m, s, missing))
    return todo, skipped


def _stored_calibrations(sc: Scenario, todo: Todo, cal_dir: Path
                         ) -> tuple[dict[Cell, dict[str, Any] | None], list[Cell]]:
    """The cells' calibrations already in ``cal_dir`` (current ones), and the cells that
    need one (none with analytic thresholds)."""
    cals: dict[Cell, dict[str, Any] | None] = {}
    need_cal: list[Cell] = []
    for cell in todo:
        if not isinstance(sc.thresholds, CalibratedThresholds):
            cals[cell] = None
            continue
        p = cal_dir / f"{cell.key}.json"
        try:
            c = json.loads(p.read_text(encoding="utf-8"))
            if cell_calibration_current(sc, cell, c):
                cals[cell] = c
                continue
        except (OSError, ValueError):
            pass
        need_cal.append(cell)
    return cals, need_cal


class _Work:
    """The sweep's runs and calibrations on a pool: calibrations first (each unblocks its
    cell's runs), then runs, seed by seed across the cells (the first seed of every cell,
    then the second...), with a few in flight: a sweep cut short has every cell it reached
    with some seeds rather than some cells with all of them. Each finished run is appended
    to the runs file at once."""

    def __init__(self, sc: Scenario, settings: Settings, grid: Grid, todo: Todo,
                 cals: dict[Cell, dict[str, Any] | None], cal_dir: Path,
                 have: dict[str, dict[str, Any]], pool: _Pool, workers: int,
                 progress: Progress | None) -> None:
        self.sc, self.settings, self.todo, self.cals = sc, settings, todo, cals
        self.cal_dir, self.have, self.pool, self.progress = cal_dir, have, pool, progress
        self.failed: list[str] = []
        self.done_runs = 0
        self.done_cal = 0
        self.total = sum(len(pts[2]) for v in todo.values() for pts in v)
        self.n_cal = 0
        self.pending: dict[Any, tuple[str, Cell, float, int, tuple[str, ...]]] = {}
        self.order = {c: n for n, c in enumerate(grid.cells())}
        self.seed_rank = {s: n for n, s in enumerate(run_seeds(sc, grid))}
        self.ready: list[tuple[int, int, float, Cell, int, tuple[str, ...]]] = []
        self.in_flight = max(2, 2 * pool.width(workers))

    def run(self, need_cal: list[Cell], runs_path: Path) -> None:
        self.n_cal = len(need_cal)
        if self.progress is not None:
            self.progress("start", 0, self.total + self.n_cal)
        for cell in need_cal:
            self.pending[self.pool.submit(calibrate_cell, self.sc, cell)] = ("cal", cell, 0.0,
                                                                             0, ())
        for cell in self.todo:
            if cell in self.cals:
                self._launch(cell)
        self._fill()
        with runs_path.open("a", encoding="utf-8") as sink:
            while self.pending:
                finished, _ = self.pool.wait_any(set(self.pending))
                for f in finished:
                    self._finished(f, sink)
                self._fill()

    def _keys(self, cell: Cell, m: float, s: int, pols: tuple[str, ...]) -> list[str]:
        return [f"{Group(cell, p, m).key}_s{s}" for p in pols]

    def _launch(self, cell: Cell) -> None:
        for m, s, pols in self.todo[cell]:
            heapq.heappush(self.ready, (self.seed_rank[s], self.order[cell], m, cell, s, pols))

    def _fill(self) -> None:
        running = sum(1 for v in self.pending.values() if v[0] == "run")
        while self.ready and running < self.in_flight:
            _, _, m, cell, s, pols = heapq.heappop(self.ready)
            f = self.pool.submit(run_point, self.sc, cell, m, s, pols, self.cals[cell],
                                 self.settings)
            self.pending[f] = ("run", cell, m, s, pols)
            running += 1

    def _finished(self, f: Any, sink: Any) -> None:
        kind, cell, m, s, pols = self.pending.pop(f)
        exc = f.exception()
        if kind == "cal":
            self.done_cal += 1
            if exc is not None:
                self.failed.append(f"calibration of {cell.label()}: {exc!r}")
                for mm, ss, pp in self.todo[cell]:
                    self.failed.extend(f"{k}: not run (no calibration)"
                                       for k in self._keys(cell, mm, ss, pp))
            else:
                cal = f.result()
                self.cals[cell] = cal
                (self.cal_dir / f"{cell.key}.json").write_text(json.dumps(cal))
                self._launch(cell)
        else:
            self.done_runs += len(pols)
            if exc is not None:
                self.failed.extend(f"{k}: {exc!r}" for k in self._keys(cell, m, s, pols))
            else:
                for row in f.result():
                    self.have[row["key"]] = row
                    sink.write(json.dumps(row) + "\n")
                sink.flush()
        if self.progress is not None:
            self.progress(kind, self.done_runs + self.done_cal, self.total + self.n_cal)


def _flat(v: Any) -> Any:
    if isinstance(v, list | tuple):
        return json.dumps(v)
    return "" if v is None else v


def _write_csv(path: Path, rows: Iterable[dict[str, Any]]) -> None:
    rows = list(rows)
    if not rows:
        path.write_text("", encoding="utf-8")
        return
    # Every column any row has, in order of first appearance (a resumed directory may hold
    # rows written by an fdir with fewer columns: those cells stay empty).
    names = list(dict.fromkeys(k for r in rows for k in r))
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=names)
        w.writeheader()
        for r in rows:
            w.writerow({k: _flat(v) for k, v in r.items()})


def write_tables(
    out: Path, rows: list[dict[str, Any]], cells: list[dict[str, Any]], meta: dict[str, Any]
) -> None:
    _write_csv(out / "runs.csv", rows)
    _write_csv(out / "cells.csv", cells)
    (out / "runs.json").write_text(json.dumps(rows, indent=1), encoding="utf-8")
    (out / "cells.json").write_text(json.dumps(cells, indent=1), encoding="utf-8")
    (out / "sweep.json").write_text(json.dumps(meta, indent=1), encoding="utf-8")


def parse_list(text: str, unit: str, name: str) -> tuple[float, ...]:
    """``"0,50,100ms"`` -> (0, 50, 100) in ``unit`` ("ms", "%", or "" for bare numbers);
    a unit may be written on each value or once at the end."""
    out: list[float] = []
    for part in text.split(","):
        p = part.strip()
        if unit and p.endswith(unit):
            p = p[: -len(unit)].strip()
        if unit == "ms" and p.endswith("s") and not p.endswith("ms"):
            try:
                out.append(float(p[:-1]) * 1000.0)
                continue
            except ValueError:
                pass
        try:
            v = float(p)
        except ValueError:
            raise SweepError(
                f"{name} {text!r}: {part.strip()!r} is not a number"
                + (f" (optionally with {unit})" if unit else "")
            ) from None
        out.append(v)
    if len(set(out)) != len(out):
        raise SweepError(f"{name} {text!r}: a value is repeated")
    return tuple(out)


def iter_groups_of(cells: list[dict[str, Any]]) -> Iterator[tuple[tuple[Any, ...], list[dict[str, Any]]]]:
    """Cells grouped by everything but delay and loss (one heat-map panel each)."""
    def keyf(c: dict[str, Any]) -> tuple[Any, ...]:
        return (c["policy"], c["margin"], c["jitter_ms"], c["burst"],
                c.get("radio_range"), c.get("radio_exponent"))

    seen: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for c in cells:
        seen.setdefault(keyf(c), []).append(c)
    yield from seen.items()
