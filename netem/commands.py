"""Commands a team receives over the network (``fdir net``, ``fdir inject``), checked exactly as
the command line checks them, refused with a reason, counted and logged once per reason.

The wire codec (fdir.netem.wire) already refuses a payload that is no well-formed
NetCommand / FaultCommand. What it cannot know is the team: which robots exist, which pairs
are edges, the state dimension. :func:`net_command_error` and :func:`fault_command_spec`
add those checks with the same functions the command line uses
(:func:`fdir.netem.config.check_selectors`, :func:`fdir.plant.faults.fault_from_fields`), so
a command refused by ``fdir net`` is refused by a robot too, whoever sent it.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterable
from typing import Any

from fdir.netem.config import check_selectors
from fdir.netem.errors import NetSpecError
from fdir.netem.links import LinkSettings
from fdir.netem.wire import FaultCommand, NetCommand
from fdir.plant.faults import FaultError, FaultSpec, fault_from_fields
from pydantic import ValidationError

_log = logging.getLogger(__name__)

REFUSED = "refused_command"  # the reason a refused command is counted under


def net_command_error(cmd: NetCommand, ids: Iterable[int],
                      edges: Iterable[tuple[int, int]]) -> str | None:
    """Why ``cmd`` cannot apply to this team (None: it can)."""
    try:
        LinkSettings(**cmd.changes)
        check_selectors(cmd.links or (), ids, edges)
    except (NetSpecError, ValidationError, TypeError) as exc:
        text = str(exc).replace("Value error, ", "")
        return " ".join(text.split())[:400]
    return None


def fault_command_spec(cmd: FaultCommand, ids: Iterable[int], dim: int, now: float
                       ) -> FaultSpec:
    """The fault ``cmd`` (an inject) stands for, started ``now`` unless it says when;
    :class:`FaultError` when it is not a valid fault of this team."""
    team = sorted(set(ids))
    if cmd.robot not in team:
        raise FaultError(f"robot {cmd.robot}: the team has robots {team[0]}..{team[-1]}")
    fields: dict[str, Any] = dict(cmd.fault)
    fields["robot"] = cmd.robot
    try:
        duration = fields.pop("duration", None)
        if fields.get("t_start") is None:
            start = round(now, 6)  # k * dt, without its float residue in messages
            fields["t_start"] = start
            if fields.get("t_end") is None and duration is not None:
                fields["t_end"] = start + float(duration)
        return fault_from_fields(fields, dim)
    except FaultError:
        raise
    except (ValueError, TypeError, OverflowError) as exc:
        raise FaultError(" ".join(str(exc).replace("Value error, ", "").split())[:400]
                         ) from None


class CommandGate:
    """Counts the commands a process refused and logs each of the first ``log_first`` (an
    operator's mistakes are rare and each worth a line; a flood is only counted).
    Thread-safe."""

    def __init__(self, name: str, logger: logging.Logger | None = None,
                 log_first: int = 20) -> None:
        self._name = name
        self._log = logger or _log
        self._log_first = log_first
        self._count = 0
        self._lock = threading.Lock()

    def refuse(self, key: str, what: str) -> None:
        with self._lock:
            self._count += 1
            n = self._count
        if n <= self._log_first:
            self._log.warning("%s: refused a command on %s: %s%s", self._name, key, what,
                              " (further refusals are counted, not logged)"
                              if n == self._log_first else "")

    def counts(self) -> dict[str, int]:
        with self._lock:
            return {REFUSED: self._count} if self._count else {}
