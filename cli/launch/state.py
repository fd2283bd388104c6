"""Where a running team can be found: one small JSON file per team.

``$FDIR_STATE`` (a directory) or ``~/.local/state/fdir``, holding ``<team>.json`` (a
:class:`TeamState`), ``<team>.spec.json`` (the RunSpec every process read) and
``<team>.logs/`` (one log file per process). ``fdir status``, ``inject``, ``net`` and ``down``
read the state file to find the team's endpoint and the processes it started; nothing here
talks to zenoh.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from fdir.netem.config import NetworkConfig
from pydantic import BaseModel, ConfigDict, ValidationError


class StateError(RuntimeError):
    """No usable state for a team (none running, or a stale file); the message says which."""


class ChildInfo(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str  # "plant" or "robot 3"
    pid: int
    pgid: int


class TeamState(BaseModel):
    """What ``fdir up`` leaves behind for the other commands."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    team: str
    endpoint: str
    port: int
    supervisor_pid: int
    supervisor_pgid: int
    robots: tuple[int, ...]
    children: tuple[ChildInfo, ...] = ()
    spec_path: str
    log_dir: str
    detached: bool = False
    started: float = 0.0
    network: NetworkConfig = NetworkConfig()
    exits: dict[str, int] = {}  # child name -> exit code, as the supervisor saw it


def state_dir() -> Path:
    base = os.environ.get("FDIR_STATE") or os.path.join(
        os.environ.get("XDG_STATE_HOME") or os.path.expanduser("~/.local/state"), "fdir"
    )
    return Path(base)


def state_path(team: str) -> Path:
    return state_dir() / f"{team}.json"


def spec_path(team: str) -> Path:
    return state_dir() / f"{team}.spec.json"


def log_dir(team: str) -> Path:
    return state_dir() / f"{team}.logs"


def write_state(state: TeamState) -> Path:
    path = state_path(state.team)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    # exclude_unset: a link override keeps only the settings it was given (see NetworkConfig).
    tmp.write_text(state.model_dump_json(indent=1, exclude_unset=True), encoding="utf-8")
    tmp.replace(path)
    return path


def pid_alive(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True  # no /proc: trust kill(0)
    return stat.rsplit(")", 1)[-1].split()[0] != "Z"


def is_ours(pid: int) -> bool:
    """``pid`` is alive and runs fdir (guards against a recycled pid before we signal it)."""
    if not pid_alive(pid):
        return False
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return True
    return b"fdir.cli" in cmdline or b"fdir" in cmdline


def read_state(team: str) -> TeamState:
    """The team's state; :class:`StateError` when it is not running (a stale file, whose
    supervisor is gone, is removed)."""
    path = state_path(team)
    try:
        raw = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise StateError(f"no team {team!r} is running (no {path}); start one with "
                         f"`fdir up --team {team} --detach`") from None
    try:
        state = TeamState.model_validate_json(raw)
    except ValidationError as exc:
        raise StateError(f"{path}: unreadable team state ({exc.error_count()} errors); "
                         "remove it by hand") from None
    if not pid_alive(state.supervisor_pid):
        remove_state(team)
        raise StateError(f"no team {team!r} is running (its supervisor, pid "
                         f"{state.supervisor_pid}, is gone; removed the stale {path})")
    return state


def remove_state(team: str) -> None:
    with contextlib.suppress(FileNotFoundError):
        state_path(team).unlink()


def list_teams() -> list[str]:
    d = state_dir()
    if not d.is_dir():
        return []
    return sorted(p.name.removesuffix(".json") for p in d.glob("*.json")
                  if not p.name.endswith(".spec.json"))
