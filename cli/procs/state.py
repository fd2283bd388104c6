"""Where a running team can be found: one small JSON file per team.

``$FDIR_STATE`` (a directory) or ``~/.local/state/fdir``, holding ``<team>.json`` (a
:class:`TeamState`), ``<team>.spec.json`` (the RunSpec every process read),
``<team>.request.json`` (what ``fdir up --detach`` handed its supervisor) and
``<team>.logs/`` (one log file per process; ``<team>.supervisor.log`` beside it for a
detached team). ``fdir status``, ``inject``, ``net`` and ``down`` read the state file to
find the team's endpoint and the processes it started; nothing here talks to zenoh.

Once a team has stopped (``fdir down``, ``fdir up`` leaving), :func:`remove_team_files`
leaves only its logs: one folder per team name, emptied when a team of that name starts
again (cli/launch/launcher.py), so the directory does not grow with every session.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from fdir.netem.config import NetworkConfig
from pydantic import BaseModel, ConfigDict, ValidationError


class StateError(RuntimeError):
    """No usable state for a team (none running, or a stale file); the message says which."""


class SurvivorsError(StateError):
    """The team's supervisor is gone but processes it started still run (``survivors``:
    name and pid of each)."""

    def __init__(self, message: str, survivors: list[tuple[str, int]]) -> None:
        super().__init__(message)
        self.survivors = survivors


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
    credentials_dir: str | None = None  # --secure: the team's credentials (secure.py)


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


def request_path(team: str) -> Path:
    return state_dir() / f"{team}.request.json"


def remove_team_files(team: str) -> None:
    """A stopped team's state, spec and request (its logs stay: see the module docstring)."""
    for path in (state_path(team), spec_path(team), request_path(team)):
        path.unlink(missing_ok=True)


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
        left = survivors(team, state)
        if left:
            raise SurvivorsError(
                f"team {team!r}: its supervisor (pid {state.supervisor_pid}) is gone but "
                f"{describe(left)} still run; end them with `fdir down --team {team}`", left)
        remove_team_files(team)
        raise StateError(f"no team {team!r} is running (its supervisor, pid "
                         f"{state.supervisor_pid}, is gone; removed the stale {path})")
    return state


def describe(procs: list[tuple[str, int]]) -> str:
    return ", ".join(f"{name} (pid {pid})" for name, pid in procs)


def _cmdline(pid: int) -> list[str]:
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return []
    return raw.decode(errors="replace").split("\0")


def _proc_name(argv: list[str]) -> str:
    if "agent" in argv and "--id" in argv:
        k = argv.index("--id")
        if k + 1 < len(argv):
            return f"robot {argv[k + 1]}"
    return "plant" if "plant" in argv else "process"


def survivors(team: str, state: TeamState | None = None) -> list[tuple[str, int]]:
    """Processes of team ``team`` still running without their supervisor: the children the
    state file names (if their pid still runs fdir), and any ``fdir.cli agent|plant`` whose
    command line reads this team's spec file. Empty while the supervisor lives."""
    if state is not None and pid_alive(state.supervisor_pid):
        return []
    found: dict[int, str] = {}
    for c in state.children if state is not None else ():
        if is_ours(c.pid):
            found[c.pid] = c.name
    spec = str(spec_path(team))
    me = os.getpid()
    with contextlib.suppress(OSError):
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit() or int(entry.name) == me:
                continue
            argv = _cmdline(int(entry.name))
            if "fdir.cli" in argv and spec in argv and pid_alive(int(entry.name)):
                found.setdefault(int(entry.name), _proc_name(argv))
    return sorted(((name, pid) for pid, name in found.items()), key=lambda x: x[1])


def remove_state(team: str) -> None:
    with contextlib.suppress(FileNotFoundError):
        state_path(team).unlink()


def list_teams() -> list[str]:
    d = state_dir()
    if not d.is_dir():
        return []
    return sorted(p.name.removesuffix(".json") for p in d.glob("*.json")
                  if not p.name.endswith(".spec.json"))
