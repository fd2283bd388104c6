"""`fdir run --mode lockstep|realtime`: a scenario run headless across OS processes.

The launcher starts the router, the plant and every robot; each robot sends a Report at the
end (its isolations, resizes, members, phi_hat per step), the plant a PlantReport (true
states and faults per step); from those this module builds the same RunResult as the
in-process runner (fdir.cli.engine.result.build_result), so the summary is the same JSON (``mode`` says which).
"""

from __future__ import annotations

import threading
import time
import typing
from collections.abc import Callable
from pathlib import Path

import numpy as np
from fdir.agents.brain import Cause, Isolation, Note, NoteKind, Resize
from fdir.cli.engine.result import RunResult, build_result, compensated
from fdir.cli.launch.launcher import TeamHandle, start_team
from fdir.cli.procs.runspec import ForcedIsolation, Mode, RunSpec, TeamThresholds
from fdir.cli.scenario.model import Scenario
from fdir.netem import keys
from fdir.netem.wire import Message, PlantReport, Report, Status


class DistributedRunError(RuntimeError):
    """A distributed run that did not finish (a process died, a report never came).
    ``processes``: the ones that broke it (name, exit code or None while it still runs,
    log, what happened), for the run's JSON."""

    def __init__(self, message: str, processes: list[dict[str, object]] | None = None) -> None:
        super().__init__(message)
        self.processes = processes or []


#: A lockstep run whose process went: why it cannot go on (said with the process's name).
LOCKSTEP_NO_RESUME = ("a lockstep run has no plant resume and no robot rejoin: each step "
                      "waits for every process")
#: How long a process's liveliness token may be gone while the process still runs before a
#: lockstep run gives up on it (a process that leaves closes its session just before exiting).
LOST_GRACE_S = 2.0


def run_distributed(
    sc: Scenario,
    thresholds_table: tuple[tuple[float, ...], ...],
    *,
    mode: Mode,
    seed: int,
    port: int,
    thresholds_source: str = "calibrated",
    speed: float = 1.0,
    team: str | None = None,
    workdir: Path | None = None,
    timeout: float | None = None,
    progress: Callable[[float], None] | None = None,
    record_dir: Path | None = None,
    secure: bool = False,
    tls: bool = False,
    before_start: Callable[[TeamHandle], None] | None = None,
    forced_isolations: tuple[ForcedIsolation, ...] = (),
    thresholds_after: tuple[TeamThresholds, ...] = (),
) -> RunResult:
    """``record_dir``: every process saves its part of the recording there (cli/record/parts.py);
    ``secure``: credentials per process and the team's access control (``--secure``);
    ``tls`` (with ``secure``): over mutual TLS, a certificate per process (``--tls``);
    ``before_start(handle)``: called once every process is up, before the start;
    ``forced_isolations``: test drills only (``RunSpec.forced_isolations``);
    ``thresholds_after``: the smaller teams' thresholds (``RunSpec.thresholds_after``)."""
    team = team or f"run{port}"
    spec = RunSpec(
        scenario=sc,
        thresholds=thresholds_table,
        thresholds_source=thresholds_source,
        thresholds_after=thresholds_after,
        team=team,
        mode=mode,
        speed=speed,
        seed=seed,
        until_stopped=False,
        record_dir=None if record_dir is None else str(record_dir),
        forced_isolations=forced_isolations,
    )
    ids = sc.ids
    reports: dict[int, Report] = {}
    plant_report: list[PlantReport] = []
    done = threading.Condition()

    def on_report(_key: str, msg: Message) -> None:
        with done:
            if isinstance(msg, Report):
                reports[msg.sender] = msg
            elif isinstance(msg, PlantReport):
                plant_report.append(msg)
            done.notify_all()

    def on_status(_key: str, msg: Message) -> None:
        if isinstance(msg, Status) and progress is not None:
            t = msg.counters.get("t")
            if isinstance(t, float | int):
                progress(float(t))

    budget = timeout if timeout is not None else max(120.0, 4 * sc.duration / speed + 60.0)
    with start_team(spec, port=port, workdir=workdir, secure=secure,
                    tls=tls) as handle:
        tr = handle.transport
        tr.subscribe(keys.all_robots(team, keys.Channel.REPORT), on_report)
        tr.subscribe(keys.plant_report(team), on_report)
        tr.subscribe(keys.all_robots(team, keys.Channel.STATUS), on_status)
        handle.wait_ready(timeout=60.0)
        if before_start is not None:
            before_start(handle)
        t0 = time.perf_counter()
        handle.start()
        deadline = time.monotonic() + budget
        lockstep = mode is Mode.LOCKSTEP
        lost_since: dict[str, float] = {}
        with done:
            while len(reports) < len(ids) or not plant_report:
                dead = [c for c in handle.children if c.popen.poll() not in (None, 0)]
                if not dead and not handle.running():
                    missing = [i for i in ids if i not in reports]
                    raise DistributedRunError(
                        f"{mode} run: every process exited, but reports never came from "
                        f"robots {missing}" + ("" if plant_report else " and the plant")
                    )
                if dead:
                    # The plant named first: a lockstep robot that lost its plant leaves
                    # after it (exit code 4, EXIT_CUT_OFF), so the plant is the cause.
                    dead.sort(key=lambda c: c.name != "plant")
                    names = ", ".join(
                        f"{c.name} (exit {c.popen.returncode}, log {c.log_path})" for c in dead
                    )
                    why = f"; {LOCKSTEP_NO_RESUME}" if lockstep else ""
                    raise DistributedRunError(
                        f"{mode} run failed: {names}{why}",
                        [{"name": c.name, "exit": c.popen.returncode, "log": str(c.log_path),
                          "what": "exited"} for c in dead])
                if lockstep:
                    now = time.monotonic()
                    alive = handle.alive_keys()
                    for c in handle.children:
                        if c.alive_key in alive or c.popen.poll() is not None:
                            lost_since.pop(c.name, None)
                        else:
                            lost_since.setdefault(c.name, now)
                    stuck = [c for c in handle.children
                             if now - lost_since.get(c.name, now) > LOST_GRACE_S]
                    if stuck:
                        names = ", ".join(f"{c.name} (pid {c.pid}, log {c.log_path})"
                                          for c in stuck)
                        raise DistributedRunError(
                            f"{mode} run failed: {names} stopped taking part (its liveliness "
                            f"token went while the process still runs: stopped, hung or cut "
                            f"off); {LOCKSTEP_NO_RESUME}",
                            [{"name": c.name, "exit": None, "log": str(c.log_path),
                              "what": "stopped taking part"} for c in stuck])
                left = deadline - time.monotonic()
                if left <= 0:
                    missing = [i for i in ids if i not in reports]
                    raise DistributedRunError(
                        f"{mode} run: no report after {budget:.0f} s from robots {missing}"
                        + ("" if plant_report else " and the plant")
                    )
                done.wait(min(left, 0.5 if not lost_since else 0.25))
        wall = time.perf_counter() - t0
        handle.stop()  # Control(stop): the processes waited for it, reports delivered
    pr = plant_report[0]
    steps = pr.phi.shape[0]
    x = np.asarray(pr.x, dtype=np.float64).reshape(pr.x.shape[0], len(ids), sc.dim)
    phi = np.asarray(pr.phi, dtype=np.float64).reshape(steps, len(ids), sc.dim)
    resizes: list[Resize] = []
    for i, rep in sorted(reports.items()):
        members = list(ids)  # the Report carries (removed, t); rebuild what was left
        for r, t in rep.resizes:
            # One resize drops every robot of the same step: each record names the
            # members left after all of them (as the brain's Resize records do).
            gone = {int(q) for q, tq in rep.resizes if tq == t}
            members = [m for m in members if m not in gone]
            resizes.append(Resize(i, int(r), float(t), tuple(members)))
    links: dict[str, dict[str, int]] = {}
    for rep in reports.values():
        for flat, count in rep.links.items():
            link, _, name = flat.partition(".")
            links.setdefault(link, {})[name] = count
    row = {r: p for p, r in enumerate(ids)}
    comp = compensated(sc)
    return build_result(
        sc,
        seed=seed,
        steps=steps,
        x=x,
        isolations=[Isolation(i, int(r), float(t), _cause(rep.causes, n))
                    for i, rep in reports.items() for n, (r, t) in enumerate(rep.isolations)],
        resizes=resizes,
        final_members={i: reports[i].members for i in ids},
        phi_hat={r: np.asarray(reports[r].phi_hat, dtype=np.float64) for r in comp},
        phi={r: phi[:, row[r]] for r in comp},
        wall_s=wall,
        link_counters=links,
        thresholds_source=thresholds_source,
        lateness=({i: (rep.lateness[0], rep.lateness[1], rep.lateness[2])
                   for i, rep in reports.items()} if mode == "realtime" else None),
        notes=[Note(i, _note_kind(kind), tuple(robots), float(t))
               for i, rep in reports.items() for kind, t, robots in rep.notes],
        final_neighbours={i: reports[i].neighbours for i in ids},
    )


_CAUSES: tuple[Cause, ...] = ("residual", "agreement", "silence", "liveliness")
_NOTE_KINDS: tuple[NoteKind, ...] = typing.get_args(NoteKind)


def _cause(causes: tuple[str, ...], n: int) -> Cause:
    c = causes[n] if n < len(causes) else "residual"
    return next((k for k in _CAUSES if k == c), "residual")


def _note_kind(kind: str) -> NoteKind:
    k = next((k for k in _NOTE_KINDS if k == kind), None)
    if k is None:
        raise DistributedRunError(f"a robot reported an unknown note kind {kind!r}")
    return k
