"""A distributed run's recording: each process writes its own part, the launcher merges them.

Every robot process keeps its :class:`~fdir.cli.engine.trace.RobotTrace` in memory while it
runs and saves it (``robot<i>.npz``) to the run's record folder before it sends its report;
the plant saves its truth and faults (``plant.npz``). Nothing per step crosses the network
for the recording, so recording does not load the links it measures. A part that is missing
makes the recording say it is incomplete (and which one).
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
from fdir.agents.brain import Thresholds
from fdir.cli.engine.result import RunResult, healthy_ids
from fdir.cli.engine.trace import RobotTrace
from fdir.cli.record.recording import Recording, scenario_faults, table_of
from fdir.cli.scenario.model import Scenario
from fdir.plant.faults import FaultError, FaultSpec, fault_from_fields
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def robot_part(folder: Path, robot: int) -> Path:
    return folder / f"robot{robot}.npz"


def plant_part(folder: Path) -> Path:
    return folder / "plant.npz"


def save_robot(folder: Path, trace: RobotTrace) -> None:
    tmp = folder / f"robot{trace.robot}.tmp.npz"
    np.savez(tmp, allow_pickle=False, **trace.to_npz())
    tmp.replace(robot_part(folder, trace.robot))


def save_plant(folder: Path, x: FloatArray, phi: FloatArray, faults: list[dict[str, Any]],
               epoch: float, heading: FloatArray | None = None) -> None:
    """The plant's part: truth ``x`` and ``phi``, the faults, the epoch, and the headings of
    a body that has them."""
    tmp = folder / "plant.tmp.npz"
    arrays: dict[str, Any] = {"x": x, "phi": phi, "faults": np.array(json.dumps(faults)),
                              "epoch": np.array([epoch])}
    if heading is not None:
        arrays["heading"] = heading
    np.savez(tmp, **arrays)
    tmp.replace(plant_part(folder))


def fault_rows(faults: Iterable[FaultSpec], sc: Scenario) -> list[dict[str, Any]]:
    """The plant's faults (the scenario's and those injected live) as the recording's rows;
    ``spec``: the fault itself, so a session's summary can count a live one."""
    return [
        {"t": f.t_start, "robot": f.robot, "kind": f.kind.value, "label": f.label,
         "t_start": f.t_start, "t_end": f.t_end, "expect": sc.expect(f),
         "spec": f.model_dump(mode="json", exclude_none=True)}
        for f in faults
    ]


def _live_faults(sc: Scenario, rows: list[dict[str, Any]]) -> tuple[FaultSpec, ...]:
    """The faults of the plant's rows that are not the scenario's (injected live)."""
    known = {(f.robot, f.label) for f in sc.faults}
    out = []
    for r in rows:
        spec = r.get("spec")
        if isinstance(spec, dict) and (r["robot"], r["label"]) not in known:
            try:
                out.append(fault_from_fields(spec, sc.dim))
            except FaultError:
                continue  # (a row this fdir cannot read: the summary goes without it)
    return tuple(out)


def from_parts(sc: Scenario, res: RunResult, folder: Path, thresholds: dict[int, Thresholds],
               mode: str) -> Recording:
    ids, dim = sc.ids, sc.dim
    notes: list[str] = []
    robots: dict[int, RobotTrace] = {}
    for i in ids:
        p = robot_part(folder, i)
        if not p.is_file():
            notes.append(f"robot {i}'s part is missing")
            continue
        with np.load(p) as z:
            robots[i] = RobotTrace.from_npz(z)
    faults = scenario_faults(sc)
    epoch_ns = 0
    pp = plant_part(folder)
    if pp.is_file():
        with np.load(pp) as z:
            x = np.asarray(z["x"], dtype=np.float64).reshape(-1, len(ids), dim)
            phi = np.asarray(z["phi"], dtype=np.float64).reshape(-1, len(ids), dim)
            live = json.loads(str(z["faults"][()]))
            epoch_ns = round(float(z["epoch"][0]) * 1e9)
            heading = (np.asarray(z["heading"], dtype=np.float64) if "heading" in z.files
                       else None)
        known = {(f["robot"], f["label"]) for f in faults}
        faults += [f for f in live if (f["robot"], f["label"]) not in known]
    else:
        notes.append("the plant's part is missing")
        x, phi = res.x, np.full((res.x.shape[0] - 1, len(ids), dim), np.nan)
        heading = None
    steps = round(sc.duration / sc.dt)
    short = [i for i, t in robots.items() if t.count < steps]
    if short and not sc.duration <= 0:
        notes += [f"robot {i} stepped {robots[i].count} of {steps} steps" for i in short]
    return Recording(
        scenario=sc, mode=mode, seed=res.seed, thresholds=table_of(thresholds, ids),
        thresholds_source=res.thresholds_source, x=x, phi=phi, robots=robots,
        isolations=list(res.isolations), resizes=list(res.resizes),
        final_members=dict(res.final_members), team_members=list(res.team_members),
        links=res.link_counters, wall_s=res.wall_s, lateness=dict(res.lateness),
        faults=faults, network=[(0.0, sc.network.model_dump(mode="json"))],
        epoch_ns=epoch_ns, complete=not notes, notes=notes, brain_notes=list(res.notes),
        final_neighbours=dict(res.final_neighbours), stopped_at=res.stopped_at,
        heading=heading,
    )


def result_from_parts(sc: Scenario, folder: Path, thresholds_source: str, wall_s: float,
                      seed: int) -> tuple[Scenario, RunResult]:
    """A team run until stopped (``fdir up --record``) has no report: its result from the
    parts alone (the scenario's duration becomes the time the team ran)."""
    ids, dim = sc.ids, sc.dim
    robots: dict[int, RobotTrace] = {}
    for i in ids:
        p = robot_part(folder, i)
        if p.is_file():
            with np.load(p) as z:
                robots[i] = RobotTrace.from_npz(z)
    steps = min((t.count for t in robots.values()), default=0)
    pp = plant_part(folder)
    live: tuple[FaultSpec, ...] = ()
    if pp.is_file():
        with np.load(pp) as z:
            x = np.asarray(z["x"], dtype=np.float64).reshape(-1, len(ids), dim)
            live = _live_faults(sc, json.loads(str(z["faults"][()])))
        steps = min(steps, x.shape[0] - 1)
    else:
        x = np.full((steps + 1, len(ids), dim), np.nan)
    if steps <= 0:
        raise ValueError("the team stopped before its first step: nothing to record")
    # The session's own faults: the scenario's and those injected live (fdir inject), so
    # that the summary expects what the team was asked to find.
    sc = sc.model_copy(update={"duration": steps * sc.dt, "faults": (*sc.faults, *live)})
    isolations = sorted((d for t in robots.values() for d in t.isolations),
                        key=lambda d: (d.t, d.by))
    resizes = sorted((z for t in robots.values() for z in t.resizes), key=lambda z: (z.t, z.by))
    final = {i: (t.resizes[-1].members if t.resizes else ids) for i, t in robots.items()}
    healthy = healthy_ids(sc)
    ref = min(healthy) if healthy else ids[0]
    team = [(0.0, ids), *((z.t, z.members) for z in resizes if z.by == ref)]
    res = RunResult(
        scenario=sc, seed=seed, ids=ids, times=np.arange(steps + 1, dtype=np.float64) * sc.dt,
        x=x[: steps + 1],
        isolations=isolations, resizes=resizes, final_members=final, phi_err={},
        team_members=team, wall_s=wall_s, thresholds_source=thresholds_source,
    )
    return sc, res
