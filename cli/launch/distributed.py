"""`fdir run --mode lockstep|realtime`: a scenario run headless across OS processes.

The launcher starts the router, the plant and every robot; each robot sends a Report at the
end (its isolations, resizes, members, phi_hat per step), the plant a PlantReport (true
states and faults per step); from those this module builds the same RunResult as the
in-process runner (fdir.cli.engine.result.build_result), so the summary is the same JSON (``mode`` says which).
"""

from __future__ import annotations

import logging
import shutil
import signal
import threading
import time
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from fdir.agents.brain import Cause, Isolation, Note, NoteKind, Resize
from fdir.cli.engine.result import RunResult, build_result, compensated
from fdir.cli.launch.launcher import Child, LauncherError, TeamHandle, start_team
from fdir.cli.procs import state as st
from fdir.cli.procs.agent import EXIT_CUT_OFF
from fdir.cli.procs.runspec import ForcedIsolation, Mode, RunSpec, TeamThresholds
from fdir.cli.scenario.model import Scenario
from fdir.netem import keys
from fdir.netem.wire import Message, PlantReport, Report, Status

_log = logging.getLogger(__name__)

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
#: How long after a process exited with code 0 its report may still be on its way (a process
#: leaves after its report was delivered: one that exits without one was stopped).
REPORT_GRACE_S = 0.5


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
    ``thresholds_after``: the smaller teams' thresholds (``RunSpec.thresholds_after``).

    The run's own files in ``workdir`` (default: the state directory), ``run<port>.spec.json``
    and ``run<port>.logs/``, are removed when it ends with every report in; when it fails
    they are kept, and the :class:`DistributedRunError` says where."""
    team = team or f"run{port}"
    spec = RunSpec(
        scenario=sc, thresholds=thresholds_table, thresholds_source=thresholds_source,
        thresholds_after=thresholds_after, team=team, mode=mode, speed=speed, seed=seed,
        until_stopped=False, record_dir=None if record_dir is None else str(record_dir),
        forced_isolations=forced_isolations,
    )
    files = RunFiles.of(team, workdir)
    budget = timeout if timeout is not None else max(120.0, 4 * sc.duration / speed + 60.0)
    try:
        with start_team(spec, port=port, workdir=workdir, secure=secure, tls=tls) as handle:
            col = _Collector(handle, progress)
            handle.wait_ready(timeout=60.0)
            if before_start is not None:
                before_start(handle)
            t0 = time.perf_counter()
            handle.start()
            _await_reports(handle, col, mode, budget)
            wall = time.perf_counter() - t0
            handle.stop()  # Control(stop): the processes waited for it, reports delivered
    except (DistributedRunError, LauncherError) as exc:
        raise files.kept(exc) from None
    except KeyboardInterrupt:
        files.say_kept("interrupted")
        raise
    files.remove()
    return _result(sc, col, seed, wall, thresholds_source, mode)


@dataclass(frozen=True)
class RunFiles:
    """What a run leaves in its work directory while it runs (cli/launch/launcher.py)."""

    spec: Path
    logs: Path

    @classmethod
    def of(cls, team: str, workdir: Path | None) -> RunFiles:
        d = workdir or st.state_dir()
        return cls(d / f"{team}.spec.json", d / f"{team}.logs")

    def remove(self) -> None:
        """A run that ended as it should: nothing of it stays behind."""
        self.spec.unlink(missing_ok=True)
        shutil.rmtree(self.logs, ignore_errors=True)

    def where(self) -> str:
        return f"the processes' logs are kept in {self.logs}, the run's spec in {self.spec}"

    def kept(self, exc: DistributedRunError | LauncherError) -> Exception:
        """``exc`` saying where the run's files are kept (as it is when there are none)."""
        if not self.logs.exists() and not self.spec.exists():
            return exc
        if isinstance(exc, DistributedRunError):
            return DistributedRunError(f"{exc}; {self.where()}", exc.processes)
        return type(exc)(f"{exc}; {self.where()}")

    def say_kept(self, why: str) -> None:
        if self.logs.exists():
            _log.warning("%s: %s", why, self.where())


class _Collector:
    """The reports (each robot's Report, the plant's PlantReport) as they arrive, and the
    run's progress from the robots' Status."""

    def __init__(self, handle: TeamHandle, progress: Callable[[float], None] | None) -> None:
        self.reports: dict[int, Report] = {}
        self.plant: list[PlantReport] = []
        self.done = threading.Condition()
        self._progress = progress
        team, tr = handle.team, handle.transport
        tr.subscribe(keys.all_robots(team, keys.Channel.REPORT), self._on_report)
        tr.subscribe(keys.plant_report(team), self._on_report)
        tr.subscribe(keys.all_robots(team, keys.Channel.STATUS), self._on_status)

    def _on_report(self, _key: str, msg: Message) -> None:
        with self.done:
            if isinstance(msg, Report):
                self.reports[msg.sender] = msg
            elif isinstance(msg, PlantReport):
                self.plant.append(msg)
            self.done.notify_all()

    def _on_status(self, _key: str, msg: Message) -> None:
        if isinstance(msg, Status) and self._progress is not None:
            t = msg.counters.get("t")
            if isinstance(t, float | int):
                self._progress(float(t))

    def reported(self, c: Child) -> bool:
        if c.name == "plant":
            return bool(self.plant)
        return int(c.name.split()[-1]) in self.reports

    def missing(self, ids: tuple[int, ...]) -> str:
        robots = [i for i in ids if i not in self.reports]
        return (f"robots {robots}" if robots else "") + (
            "" if self.plant else (" and the plant" if robots else "the plant"))


def _await_reports(handle: TeamHandle, col: _Collector, mode: Mode, budget: float) -> None:
    """Wait for every report; raise :class:`DistributedRunError` naming what failed, first
    the cause (:func:`_failure`), or what never reported within ``budget`` seconds."""
    ids = handle.spec.scenario.ids
    deadline = time.monotonic() + budget
    watch = _Watch(mode is Mode.LOCKSTEP)
    with col.done:
        while len(col.reports) < len(ids) or not col.plant:
            error = _failure(handle, col, mode, watch.failed(handle, col))
            if error is not None:
                raise error
            if not handle.running():
                raise DistributedRunError(f"{mode} run: every process exited, but reports "
                                          f"never came from {col.missing(ids)}")
            left = deadline - time.monotonic()
            if left <= 0:
                raise DistributedRunError(f"{mode} run: no report after {budget:.0f} s from "
                                          f"{col.missing(ids)}")
            col.done.wait(min(left, 0.25 if watch.pending else 0.5))


@dataclass
class _Failed:
    child: Child
    exit: int | None  # None: it still runs
    what: str


@dataclass
class _Watch:
    """The children that failed: exited before their report (at once with a code other
    than 0; after :data:`REPORT_GRACE_S` with 0), or, in lockstep, whose liveliness token
    has been gone for :data:`LOST_GRACE_S` while the process runs (stopped, hung, cut off)."""

    lockstep: bool
    lost_since: dict[str, float] = field(default_factory=dict)
    exited_at: dict[str, float] = field(default_factory=dict)

    @property
    def pending(self) -> bool:
        return bool(self.lost_since or self.exited_at)

    def failed(self, handle: TeamHandle, col: _Collector) -> list[_Failed]:
        now = time.monotonic()
        alive = handle.alive_keys() if self.lockstep else set()
        out: list[_Failed] = []
        for c in handle.children:
            rc = c.popen.poll()
            if rc is not None:
                self.lost_since.pop(c.name, None)
                if col.reported(c) and rc == 0:
                    continue
                since = self.exited_at.setdefault(c.name, now)
                if rc != 0 or now - since > REPORT_GRACE_S:
                    out.append(_Failed(c, rc, _how(rc) + ("" if col.reported(c) else
                                                          " before its report")))
            elif self.lockstep and c.alive_key not in alive:
                if now - self.lost_since.setdefault(c.name, now) > LOST_GRACE_S:
                    out.append(_Failed(c, None, "stopped taking part (its liveliness token "
                                       "went while the process still runs: stopped, hung "
                                       "or cut off)"))
            else:
                self.lost_since.pop(c.name, None)
        return out


def _how(rc: int) -> str:
    return f"killed by {signal.Signals(-rc).name}" if rc < 0 else f"exited with code {rc}"


def _failure(handle: TeamHandle, col: _Collector, mode: Mode, failed: list[_Failed]
             ) -> DistributedRunError | None:
    """The run's error, its cause first: the plant when it failed, or when robots left
    because they lost it (:data:`EXIT_CUT_OFF`), even if its own failure is not yet
    certain (its token gone, or its exit too recent); otherwise the robots that failed,
    each its own cause (``cause`` in ``processes``)."""
    if not failed:
        return None
    plant = next(c for c in handle.children if c.name == "plant")
    lost_plant = any(f.exit == EXIT_CUT_OFF for f in failed)
    if lost_plant and not any(f.child is plant for f in failed):
        rc = plant.popen.poll()
        if rc is not None or plant.alive_key not in handle.alive_keys():
            how = _how(rc) if rc is not None else "its liveliness token went"
            failed.insert(0, _Failed(plant, rc, how + ("" if col.reported(plant) else
                                                       " before its report")))
    failed.sort(key=lambda f: f.child is not plant)
    cause = failed[0].child is plant
    lockstep = mode is Mode.LOCKSTEP
    parts = [f"{f.child.name} (pid {f.child.pid}) {f.what}; log {f.child.log_path}"
             for f in failed]
    if cause:
        head = f"{mode} run failed: the plant stopped: {parts[0]}"
        rest = [f.child.name.removeprefix("robot ") for f in failed[1:]]
        if rest:
            head += (f"; then robot{'s' if len(rest) > 1 else ''} {', '.join(rest)} left" + (
                f" (exit code {EXIT_CUT_OFF}: a lockstep robot cannot go on without the "
                "plant)" if lockstep else ""))
        elif not lockstep:
            head += "; the robots hold without it, and `fdir run` starts no new plant"
    else:
        head = f"{mode} run failed: " + "; ".join(parts)
    why = f"; {LOCKSTEP_NO_RESUME}" if lockstep else ""
    return DistributedRunError(
        head + why,
        [{"name": f.child.name, "pid": f.child.pid, "exit": f.exit, "log": str(f.child.log_path),
          "what": f.what, "cause": n == 0 or not cause} for n, f in enumerate(failed)])


def _result(sc: Scenario, col: _Collector, seed: int, wall: float, thresholds_source: str,
            mode: Mode) -> RunResult:
    """The RunResult of the reports, as the in-process runner builds it."""
    ids = sc.ids
    reports = col.reports
    pr = col.plant[0]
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
