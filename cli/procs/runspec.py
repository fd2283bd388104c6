"""What every process of a distributed run needs, in one frozen model (written by the launcher).

The launcher resolves the scenario (overrides applied) and its thresholds once, writes a
RunSpec as JSON and starts each process with ``--spec FILE``, so every robot uses the very
same numbers. A process started on its own (another machine) builds the same RunSpec from
``--scenario`` and the same options; calibration is deterministic, so it gets the same
thresholds.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from enum import StrEnum
from pathlib import Path

from fdir.agents.brain import Thresholds
from fdir.cli.scenario.build import thresholds_from_table
from fdir.cli.scenario.model import Scenario
from fdir.cli.study.calibrate import resolve_thresholds
from fdir.netem.zconfig import ZenohSettings
from pydantic import BaseModel, ConfigDict, Field, model_validator


class Mode(StrEnum):
    """How the processes of a team keep time (fdir.netem.clock)."""

    REALTIME = "realtime"  # each on its own timer, wall clock times the speed
    LOCKSTEP = "lockstep"  # step k starts when what it needs has arrived


class ForcedIsolation(BaseModel):
    """A drill, for tests only: robot ``by`` isolates robot ``robot`` at simulated time
    ``at`` as if its own residual test (24) had held (``Brain.force_isolation``): the way
    to show across real processes that one robot's mistaken verdict does not get a healthy
    teammate dropped. No command line option sets it; the in-process runner does the same
    with a ``Recorder`` callback (tests/test_agreement.py)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    by: int
    robot: int
    at: float = Field(ge=0.0, description="simulated time of the forced isolation, s")


class TeamThresholds(BaseModel):
    """The constant thresholds of the team left without ``removed`` (rows and columns
    ``ids``): ``Thresholds.after``, for ``[thresholds] after_resize = "calibrate"``."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    removed: tuple[int, ...]
    ids: tuple[int, ...]
    values: tuple[tuple[float, ...], ...]


def after_tables(th: Mapping[int, Thresholds]) -> tuple[TeamThresholds, ...]:
    """The smaller teams' thresholds of ``th`` as tables (the inverse of :func:`attach_after`)."""
    every = sorted(th)
    sets = sorted({r for t in th.values() for r in t.after}, key=lambda r: sorted(r))
    out = []
    for removed in sets:
        ids = tuple(i for i in every if i not in removed)
        out.append(TeamThresholds(removed=tuple(sorted(removed)), ids=ids, values=tuple(
            tuple(float(th[i].after[removed][k]) for k in ids) for i in ids)))
    return tuple(out)


def attach_after(th: dict[int, Thresholds], tables: tuple[TeamThresholds, ...]
                 ) -> dict[int, Thresholds]:
    """``th`` with the smaller teams' ``tables`` as ``Thresholds.after``."""
    if not tables:
        return th
    per: dict[int, dict[frozenset[int], dict[int, float]]] = {}
    for team in tables:
        for i, row in zip(team.ids, team.values, strict=True):
            per.setdefault(i, {})[frozenset(team.removed)] = dict(zip(team.ids, row, strict=True))
    return {i: Thresholds(t.constant, t.transient, t.decay, t.source, per.get(i, {}))
            for i, t in th.items()}


class RunSpec(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    scenario: Scenario
    thresholds: tuple[tuple[float, ...], ...] | None = Field(
        None, description="constant thresholds table (row i about column k); None: resolve"
    )
    thresholds_source: str = "calibrated"
    thresholds_after: tuple[TeamThresholds, ...] = Field(
        (), description="the smaller teams' thresholds (after_resize = 'calibrate')"
    )
    team: str = "default"
    mode: Mode = Mode.REALTIME
    speed: float = Field(1.0, gt=0, description="realtime: simulated seconds per wall second")
    seed: int = 0
    zenoh: ZenohSettings = ZenohSettings()
    until_stopped: bool = Field(
        False, description="realtime: ignore the scenario's duration, run until told to stop"
    )
    autostart: bool = Field(
        False,
        description=(
            "the plant starts the team itself once every robot's liveliness token is seen "
            "(processes started by hand, without a launcher)"
        ),
    )
    record_dir: str | None = Field(
        None, description="each process saves its part of the recording in this folder"
    )
    status_hz: float = Field(5.0, gt=0, description="Status messages per wall second")
    truth_hz: float = Field(10.0, gt=0, description="Truth messages per wall second (realtime)")
    forced_isolations: tuple[ForcedIsolation, ...] = Field(
        (), description="tests only: mistaken isolations forced at given times (ForcedIsolation)"
    )

    @model_validator(mode="after")
    def _drills_name_team_members(self) -> RunSpec:
        ids = self.scenario.ids
        for f in self.forced_isolations:
            if f.by not in ids or f.robot not in ids or f.by == f.robot:
                raise ValueError(
                    f"forced isolation {f.by} -> {f.robot}: both must be distinct robots of "
                    f"the team {list(ids)}")
        return self

    def resolved_thresholds(self) -> dict[int, Thresholds]:
        sc = self.scenario
        if self.thresholds is None:
            return resolve_thresholds(sc)
        out = thresholds_from_table(sc, sc.topology(), self.thresholds)
        return attach_after({
            i: Thresholds(t.constant, t.transient, t.decay, self.thresholds_source)
            for i, t in out.items()
        }, self.thresholds_after)

    def with_thresholds(self, progress: Callable[[int, int], None] | None = None) -> RunSpec:
        """A copy with the threshold table filled in (what the launcher hands out);
        ``progress(done, total)`` after each calibration run, if one is needed."""
        if self.thresholds is not None:
            return self
        th = resolve_thresholds(self.scenario, progress)
        ids = self.scenario.ids
        table = tuple(tuple(th[i].constant[k] for k in ids) for i in ids)
        source = next(iter(th.values())).source
        return self.model_copy(update={"thresholds": table, "thresholds_source": source,
                                       "thresholds_after": after_tables(th)})

    def write(self, path: Path) -> None:
        tmp = path.with_suffix(".tmp")
        tmp.write_text(self.model_dump_json(indent=1), encoding="utf-8")
        tmp.replace(path)

    @classmethod
    def read(cls, path: Path) -> RunSpec:
        return cls.model_validate_json(path.read_text(encoding="utf-8"))
