"""Every Zenoh key expression fdir uses, under a team prefix so two teams never mix.

    fdir/<team>/robot/<id>/yhat      YHat        robot -> neighbours
    fdir/<team>/robot/<id>/input     Input       robot -> plant
    fdir/<team>/robot/<id>/meas      Measurement plant -> robot
    fdir/<team>/robot/<id>/status    Status      robot -> CLI / recorder
    fdir/<team>/plant/truth          Truth       plant -> recorder / display
    fdir/<team>/plant/positions      Measurements plant -> robots' link emulators (radio): the
                                     true x (no noise), every step; never read by a brain
    fdir/<team>/plant/fault          queryable: FaultCommand -> FaultAck
    fdir/<team>/net/cmd              NetCommand  CLI -> every emulator
    fdir/<team>/robot/<id>/event     Event       robot -> CLI / recorder (isolations, resizes)
    fdir/<team>/robot/<id>/report    Report      robot -> launcher, at the end of a run
    fdir/<team>/plant/report         PlantReport plant -> launcher, at the end of a run
    fdir/<team>/ctl                  Control     launcher -> every process (start, stop)
    fdir/<team>/alive/<role>/<id>    liveliness tokens (readiness)
    fdir/<team>/proc/<role>/<id>     queryable: ProcCommand -> ProcInfo (every process:
                                     what it runs, or stop; `fdir status|down --connect`)
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import StrEnum
from functools import lru_cache

ROOT = "fdir"
_TEAM = re.compile(r"^[A-Za-z0-9_.-]+$")


class Channel(StrEnum):
    YHAT = "yhat"
    INPUT = "input"
    MEAS = "meas"
    MEAS_ALL = "measurements"
    STATUS = "status"
    TRUTH = "truth"
    FAULT = "fault"
    NET_CMD = "cmd"
    EVENT = "event"
    REPORT = "report"
    PLANT_REPORT = "plant_report"
    CONTROL = "ctl"
    PROC = "proc"


def _team(team: str) -> str:
    if not _TEAM.match(team):
        raise ValueError(f"team {team!r}: use letters, digits, '_', '-', '.' only")
    return team


def _robot(robot: int) -> int:
    if isinstance(robot, bool) or not isinstance(robot, int) or robot < 1:
        raise ValueError(f"robot id {robot!r}: must be an int >= 1")
    return robot


def prefix(team: str) -> str:
    return f"{ROOT}/{_team(team)}"


def robot_key(team: str, robot: int, channel: Channel) -> str:
    if channel not in _PER_ROBOT:
        raise ValueError(f"channel {channel!r} is not a per-robot channel")
    return f"{prefix(team)}/robot/{_robot(robot)}/{channel.value}"


_PER_ROBOT = (
    Channel.YHAT, Channel.INPUT, Channel.MEAS, Channel.STATUS, Channel.EVENT, Channel.REPORT,
)


def yhat(team: str, robot: int) -> str:
    return robot_key(team, robot, Channel.YHAT)


def input_(team: str, robot: int) -> str:
    return robot_key(team, robot, Channel.INPUT)


def meas(team: str, robot: int) -> str:
    return robot_key(team, robot, Channel.MEAS)


def status(team: str, robot: int) -> str:
    return robot_key(team, robot, Channel.STATUS)


def event(team: str, robot: int) -> str:
    return robot_key(team, robot, Channel.EVENT)


def report(team: str, robot: int) -> str:
    return robot_key(team, robot, Channel.REPORT)


def plant_report(team: str) -> str:
    return f"{prefix(team)}/plant/report"


def control(team: str) -> str:
    return f"{prefix(team)}/ctl"


def all_robots(team: str, channel: Channel) -> str:
    """Key expression matching ``channel`` of every robot."""
    return f"{prefix(team)}/robot/*/{channel.value}"


def truth(team: str) -> str:
    return f"{prefix(team)}/plant/truth"


def positions(team: str) -> str:
    """The plant's true positions, every step, for the link emulators' radio: a
    Measurements message whose ``x_m`` is the noise-free x (its hot, fast-decoded kind)."""
    return f"{prefix(team)}/plant/positions"


def measurements(team: str) -> str:
    """Every robot's measurement of one step, in one message (the plant's one put a step)."""
    return f"{prefix(team)}/plant/measurements"


def fault(team: str) -> str:
    return f"{prefix(team)}/plant/fault"


def net_cmd(team: str) -> str:
    return f"{prefix(team)}/net/cmd"


def alive(team: str, role: str, ident: int | str) -> str:
    if not _TEAM.match(role) or not _TEAM.match(str(ident)):
        raise ValueError(f"liveliness role/id {role!r}/{ident!r}: no '/', '*', '$' or spaces")
    return f"{prefix(team)}/alive/{role}/{ident}"


def alive_all(team: str, role: str | None = None) -> str:
    return f"{prefix(team)}/alive/{role}/*" if role else f"{prefix(team)}/alive/**"


def proc(team: str, role: str, ident: int | str) -> str:
    """The queryable of one process (``role`` plant or robot) of the team."""
    if not _TEAM.match(role) or not _TEAM.match(str(ident)):
        raise ValueError(f"process role/id {role!r}/{ident!r}: no '/', '*', '$' or spaces")
    return f"{prefix(team)}/proc/{role}/{ident}"


def proc_all(team: str, role: str | None = None) -> str:
    """Key expression matching the queryable of every process of the team (of ``role``)."""
    return f"{prefix(team)}/proc/{role}/*" if role else f"{prefix(team)}/proc/**"


@dataclass(frozen=True, slots=True)
class KeyInfo:
    """A parsed fdir key. ``robot`` is None on plant and net keys; for liveliness keys
    ``role`` and ``ident`` are set."""

    team: str
    channel: Channel | None
    robot: int | None = None
    role: str | None = None
    ident: str | None = None


@lru_cache(maxsize=4096)  # pure; receivers parse the same few keys on every message
def parse(key: str) -> KeyInfo | None:
    """Parse a concrete fdir key; None for anything that is not one."""
    parts = key.split("/")
    if len(parts) == 3 and parts[0] == ROOT and parts[2] == "ctl":
        return KeyInfo(parts[1], Channel.CONTROL)
    if len(parts) < 4 or parts[0] != ROOT:
        return None
    team = parts[1]
    kind = parts[2]
    if kind == "robot" and len(parts) == 5:
        ident = parts[3]
        if not ident.isdigit() or ident[0] == "0":
            return None
        try:
            channel = Channel(parts[4])
        except ValueError:
            return None
        return KeyInfo(team, channel, int(ident)) if channel in _PER_ROBOT else None
    if kind == "plant" and len(parts) == 4 and parts[3] in ("truth", "fault", "measurements"):
        return KeyInfo(team, Channel(parts[3]))
    if kind == "plant" and len(parts) == 4 and parts[3] == "positions":
        return KeyInfo(team, Channel.MEAS_ALL)
    if kind == "plant" and len(parts) == 4 and parts[3] == "report":
        return KeyInfo(team, Channel.PLANT_REPORT)
    if kind == "net" and len(parts) == 4 and parts[3] == "cmd":
        return KeyInfo(team, Channel.NET_CMD)
    if kind == "alive" and len(parts) == 5:
        return KeyInfo(team, None, role=parts[3], ident=parts[4])
    if kind == "proc" and len(parts) == 5:
        return KeyInfo(team, Channel.PROC, role=parts[3], ident=parts[4])
    return None


def robot_id(key: str) -> int | None:
    """The robot id in a per-robot key (or a liveliness key whose id is a number), else None."""
    info = parse(key)
    if info is None:
        return None
    if info.robot is not None:
        return info.robot
    if info.ident is not None and info.ident.isdigit():
        return int(info.ident)
    return None
