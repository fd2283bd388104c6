"""A team found by name through its router, wherever its processes run.

Every plant and robot process answers ``ProcCommand`` on ``fdir/<team>/proc/<role>/<id>``
(cli/procs/remote.py). One wildcard query reaches them all: :func:`find_team` learns what
the team runs (its robots, dim, dt, link settings) from the answers, :func:`stop_team` asks
each process to stop and watches their liveliness tokens go. Nothing here needs the state
file that ``fdir up`` writes, so it serves teams started by hand on several hosts.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

from fdir.netem import keys
from fdir.netem.config import NetworkConfig
from fdir.netem.transport import Transport
from fdir.netem.wire import ProcCommand, ProcInfo


class TeamNotFoundError(RuntimeError):
    """No process of the team answered; the message says where it was asked."""


def proc_name(info: ProcInfo) -> str:
    return "plant" if info.role == "plant" else f"robot {info.robot}"


@dataclass(frozen=True)
class RemoteTeam:
    team: str
    endpoint: str
    procs: dict[str, ProcInfo]  # "plant" / "robot 3" -> its answer
    errors: tuple[str, ...] = ()

    @property
    def plant(self) -> ProcInfo | None:
        return self.procs.get("plant")

    @property
    def first(self) -> ProcInfo:
        return self.plant or next(iter(self.procs.values()))

    @property
    def robots(self) -> tuple[int, ...]:
        return self.first.robots

    @property
    def network(self) -> NetworkConfig:
        """The link settings as the robots report them (the first robot that answered)."""
        for name in sorted(self.procs):
            info = self.procs[name]
            if info.role == "robot" and info.network:
                return NetworkConfig.model_validate_json(info.network)
        return NetworkConfig()

    def inconsistent(self) -> list[str]:
        """Processes that run a different team shape than the first (a mixed-up host)."""
        ref = self.first
        return [n for n, p in sorted(self.procs.items())
                if (p.robots, p.dim, p.dt, p.mode) != (ref.robots, ref.dim, ref.dt, ref.mode)]


def ask_all(transport: Transport, team: str, action: str, timeout: float
            ) -> tuple[dict[str, ProcInfo], list[str]]:
    cmd = ProcCommand(action="stop" if action == "stop" else "info", stamp=time.time())
    replies, errors = transport.query_all(keys.proc_all(team), cmd, timeout=timeout)
    procs: dict[str, ProcInfo] = {}
    for key, msg in replies:
        if isinstance(msg, ProcInfo):
            procs[proc_name(msg)] = msg
        else:
            errors.append(f"{key}: answered with a {type(msg).__name__}")
    return procs, errors


def find_team(transport: Transport, team: str, endpoint: str, timeout: float = 2.0
              ) -> RemoteTeam:
    procs, errors = ask_all(transport, team, "info", timeout)
    if not procs:
        raise TeamNotFoundError(
            f"no process of team {team!r} answered through {endpoint} within {timeout:g} s "
            "(is it running, under that --team name, on that router?)"
            + (f"; errors: {'; '.join(errors)}" if errors else ""))
    return RemoteTeam(team, endpoint, procs, tuple(errors))


@dataclass
class StopResult:
    asked: dict[str, ProcInfo]  # the processes that acknowledged the stop
    errors: list[str]
    left: list[str] = field(default_factory=list)  # liveliness tokens still there


def stop_team(transport: Transport, team: str, timeout: float = 20.0) -> StopResult:
    """Ask every process of ``team`` to stop and wait (at most ``timeout`` s) until every
    liveliness token of the team's plant and robots is gone."""
    lock = threading.Condition()
    alive: set[str] = set()

    def on_alive(key: str, up: bool) -> None:
        info = keys.parse(key)
        if info is None or info.role not in ("plant", "robot"):
            return
        with lock:
            (alive.add if up else alive.discard)(key)
            lock.notify_all()

    # The tokens alive before the stop (a liveliness get first: right after a subscriber
    # is declared on a fresh session, zenoh 1.10 answers it with none), then their going.
    for key in transport.alive(keys.alive_all(team), timeout=min(timeout, 2.0)):
        on_alive(key, True)
    sub = transport.subscribe_liveliness(keys.alive_all(team), on_alive)
    try:
        asked, errors = ask_all(transport, team, "stop", min(timeout, 5.0))
        deadline = time.monotonic() + timeout
        with lock:
            while alive and (left := deadline - time.monotonic()) > 0:
                lock.wait(left)
            still = sorted(alive)
    finally:
        sub.close()
    return StopResult(asked, errors, still)
