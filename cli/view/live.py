"""What a running team is doing, from the messages it publishes anyway.

:class:`TeamMonitor` subscribes to every robot's Status and Event, the plant's Truth and the
team's liveliness tokens, and keeps the latest of each (zenoh's threads only update plain
data under a lock; nothing here calls zenoh from a callback). :func:`render` draws one
frame of the live view (rich); :meth:`TeamMonitor.drain` gives the event lines that the
plain, non-terminal output prints instead.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from fdir.netem import keys
from fdir.netem.transport import Subscription, Transport
from fdir.netem.wire import Event, Message, Status, Truth
from rich.console import Group
from rich.table import Table
from rich.text import Text

_FAULT_ON = 1e-6  # ||phi_i|| above this (m/s): a fault acts on robot i
LINK_FIELDS = ("sent", "delivered", "dropped", "seq_gaps", "duplicated", "reordered")


@dataclass
class RobotView:
    robot: int
    alive: bool = False
    ever_alive: bool = False
    status: Status | None = None
    status_wall: float = 0.0
    position: tuple[float, ...] | None = None
    phi_norm: float = 0.0
    isolations: list[tuple[int, float]] = field(default_factory=list)
    resizes: list[tuple[int, float, tuple[int, ...]]] = field(default_factory=list)


@dataclass
class Snapshot:
    team: str
    robots: dict[int, RobotView]
    plant_alive: bool
    launcher_alive: bool
    sim_t: float | None
    events: list[str]

    def link_counters(self) -> dict[str, dict[str, int]]:
        """``"j>i"`` -> counter name -> value, from each receiver i's latest Status."""
        out: dict[str, dict[str, int]] = {}
        for rv in self.robots.values():
            if rv.status is None:
                continue
            for name, value in rv.status.counters.items():
                if ">" not in name or "." not in name:
                    continue
                link, counter = name.rsplit(".", 1)
                if isinstance(value, int | float) and not isinstance(value, bool):
                    out.setdefault(link, {})[counter] = int(value)
        return dict(sorted(out.items(), key=lambda kv: _link_order(kv[0])))

    def components(self) -> list[tuple[int, ...]]:
        """The components of the team's graph as its robots report them (each robot's
        members less those it cannot reach): one per group of robots that reach each other.
        Empty when no robot reports a cut."""
        reach = {i: set(rv.status.members) - set(rv.status.unreachable)
                 for i, rv in self.robots.items() if rv.status is not None}
        if not any(rv.status is not None and rv.status.unreachable
                   for rv in self.robots.values()):
            return []
        comps: list[set[int]] = []
        for i in sorted(reach):
            group = {i} | {j for j in reach[i] if j in reach}
            merged = [c for c in comps if c & group]
            for c in merged:
                comps.remove(c)
                group |= c
            comps.append(group)
        return sorted(tuple(sorted(c)) for c in comps)

    def to_json(self) -> dict[str, Any]:
        robots = {}
        for i, rv in sorted(self.robots.items()):
            s = rv.status
            robots[str(i)] = {
                "alive": rv.alive,
                "position": list(rv.position) if rv.position is not None else None,
                "members": list(s.members) if s else None,
                "isolated": list(s.isolated) if s else None,
                "unreachable": list(s.unreachable) if s else None,
                "ratio": ({str(m): round(float(r), 4) for m, r in zip(s.members, s.ratio,
                                                                      strict=True)}
                          if s else None),
                "counters": {k: v for k, v in s.counters.items() if ">" not in k} if s else None,
                "isolations": [[k, t] for k, t in rv.isolations],
                "resizes": [[k, t, list(m)] for k, t, m in rv.resizes],
            }
        return {"team": self.team, "plant_alive": self.plant_alive,
                "launcher_alive": self.launcher_alive, "t": self.sim_t, "robots": robots,
                "links": self.link_counters(), "events": self.events,
                "components": [list(c) for c in self.components()]}


def _link_order(link: str) -> tuple[int, int]:
    a, _, b = link.partition(">")
    try:
        return int(b), int(a)
    except ValueError:
        return (1 << 30, 0)


_CAUSE_TEXT = {
    "silence": ": communication fault (silent too long)",
    "liveliness": ": communication fault (its process is gone)",
    "agreement": " (ambiguous detection, confirmed by the team)",
}
_NOTE_TEXT = {
    "ambiguous": "suspects robots {r}: silent, maybe cut off behind silent robots",
    "unconfirmed": "kept robot {r}: its isolation was not confirmed by a majority",
    "excluded": "learnt it was excluded: parked",
    "cut": "cannot reach robots {r}: the communication graph is cut",
    "healed": "connected to robots {r} (healing)",
}


def _merge_decisions(rv: RobotView, msg: Status) -> None:
    """Add the decisions a Status carries that no Event brought (a monitor that joined after
    them, or an Event lost): the Status holds every decision of the robot, with its time."""
    new = [(k, t) for k, t in msg.isolations if (k, t) not in rv.isolations]
    if new:
        rv.isolations.extend(new)
        rv.isolations.sort(key=lambda d: d[1])
    known = {(k, t) for k, t, _ in rv.resizes}
    added = False
    for k, t in msg.resizes:
        if (k, t) not in known:
            # A resize only removes: the members right after it are today's members plus
            # whoever later resizes removed.
            later = {kk for kk, tt in msg.resizes if tt > t}
            rv.resizes.append((k, t, tuple(sorted(set(msg.members) | later))))
            added = True
    if added:
        rv.resizes.sort(key=lambda d: d[1])


class TeamMonitor:
    """Follows one team over ``transport`` (any session on the team's router)."""

    def __init__(self, transport: Transport, team: str, robots: Sequence[int],
                 dt: float, *, max_events: int = 200) -> None:
        self.team = team
        self.dt = dt
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._robots = {i: RobotView(i) for i in robots}
        self._plant_alive = False
        self._launcher_alive = False
        self._sim_t: float | None = None
        self._events: deque[str] = deque(maxlen=max_events)
        self._pending: deque[str] = deque()
        self._subs: list[Subscription] = [
            transport.subscribe(keys.all_robots(team, keys.Channel.STATUS), self._on_status),
            transport.subscribe(keys.all_robots(team, keys.Channel.EVENT), self._on_event),
            transport.subscribe(keys.truth(team), self._on_truth),
            transport.subscribe_liveliness(keys.alive_all(team), self._on_alive),
        ]

    # ---- zenoh-thread side: quick, plain data only ----------------------------------------

    def note(self, line: str) -> None:
        """Add an event line (also used for what the launcher sees: a child that died)."""
        with self._changed:
            self._add(line)

    def _add(self, line: str) -> None:
        stamp = f"t={self._sim_t:7.2f}" if self._sim_t is not None else "t=      -"
        text = f"{stamp}  {line}"
        self._events.append(text)
        self._pending.append(text)
        self._changed.notify_all()

    def _robot(self, i: int) -> RobotView:
        rv = self._robots.get(i)
        if rv is None:
            rv = self._robots[i] = RobotView(i)
        return rv

    def _on_status(self, _key: str, msg: Message) -> None:
        if not isinstance(msg, Status):
            return
        with self._changed:
            rv = self._robot(msg.robot)
            before = rv.status
            for flag, on, off in _FLAG_NOTES:
                was = bool(before.counters.get(flag)) if before is not None else False
                now = bool(msg.counters.get(flag))
                if now != was and (now or before is not None):
                    self._add(f"robot {msg.robot}: {on if now else off}")
            if before is not None and (msg.counters.get("restarts")
                                       != before.counters.get("restarts")):
                self._sim_t = None  # the team started again (a new plant): time from 0
            rv.status = msg
            rv.status_wall = time.monotonic()
            _merge_decisions(rv, msg)
            t = msg.counters.get("t")
            if isinstance(t, int | float) and (self._sim_t is None or t > self._sim_t):
                self._sim_t = float(t)
            self._changed.notify_all()

    def _on_event(self, _key: str, msg: Message) -> None:
        if not isinstance(msg, Event):
            return
        with self._changed:
            if msg.kind == "isolate":
                rv = self._robot(msg.sender)
                if (msg.subject, msg.t) not in rv.isolations:  # a Status may have brought it
                    rv.isolations.append((msg.subject, msg.t))
                why = _CAUSE_TEXT.get(msg.cause, "")
                line = (f"robot {msg.sender} isolated robot {msg.subject}{why} "
                        f"(at t={msg.t:.2f})")
            elif msg.kind == "resize":
                rv = self._robot(msg.sender)
                rv.resizes = [r for r in rv.resizes if r[:2] != (msg.subject, msg.t)]
                rv.resizes.append((msg.subject, msg.t, msg.members))
                rv.resizes.sort(key=lambda d: d[1])
                members = ",".join(map(str, msg.members))
                line = (f"robot {msg.sender} resized without robot {msg.subject}: members "
                        f"{members} (at t={msg.t:.2f})")
            elif msg.kind == "local_fault":
                line = (f"robot {msg.sender} noticed a local fault and compensates "
                        f"(at t={msg.t:.2f})")
            elif msg.kind in _NOTE_TEXT:
                names = ",".join(map(str, msg.members))
                line = (f"robot {msg.sender} " + _NOTE_TEXT[msg.kind].format(r=names)
                        + f" (at t={msg.t:.2f})")
            elif msg.kind == "cut_off":
                line = (f"robot {msg.sender} lost the plant and its teammates: its link is "
                        f"down, holding (at t={msg.t:.2f})")
            elif msg.kind == "refused" and msg.subject == msg.sender:
                why = f" ({msg.cause})" if msg.cause else ""
                line = (f"robot {msg.sender} is back but was excluded: refused{why}, it "
                        f"leaves the team (at t={msg.t:.2f})")
            elif msg.kind == "refused":
                line = (f"robot {msg.sender} refuses robot {msg.subject}, back after its "
                        f"exclusion (at t={msg.t:.2f})")
            elif msg.kind == "rejoined" and msg.subject != msg.sender:
                members = ",".join(map(str, msg.members))
                line = (f"robot {msg.sender} took robot {msg.subject} back as a member: "
                        f"members {members} (at t={msg.t:.2f})")
            elif msg.kind == "rejoined" and msg.cause == "readmitted":
                line = (f"robot {msg.sender} was excluded and is back: it rejoined the team "
                        f"as a member (rejoin rule) (at t={msg.t:.2f})")
            else:
                line = (f"robot {msg.sender} is back and was never excluded: carries on "
                        f"(at t={msg.t:.2f})")
            self._add(line)

    def _on_truth(self, _key: str, msg: Message) -> None:
        if not isinstance(msg, Truth):
            return
        phi = np.linalg.norm(msg.phi, axis=1)
        with self._changed:
            self._sim_t = max(self._sim_t or 0.0, msg.step * self.dt)
            for i, x, p in zip(msg.ids, msg.x.tolist(), phi.tolist(), strict=True):
                rv = self._robot(i)
                rv.position = tuple(x)
                was = rv.phi_norm > _FAULT_ON
                rv.phi_norm = float(p)
                if rv.phi_norm > _FAULT_ON and not was:
                    self._add(f"fault acting on robot {i} (||phi|| = {p:.3f} m/s)")
                elif was and rv.phi_norm <= _FAULT_ON:
                    self._add(f"fault on robot {i} ended")
            self._changed.notify_all()

    def _on_alive(self, key: str, alive: bool) -> None:
        info = keys.parse(key)
        if info is None or info.role is None:
            return
        with self._changed:
            if info.role == "plant":
                if self._plant_alive and not alive:
                    self._add("plant process gone (liveliness lost)")
                self._plant_alive = alive
            elif info.role == "launcher":
                self._launcher_alive = alive
            elif info.role == "robot" and info.ident and info.ident.isdigit():
                rv = self._robot(int(info.ident))
                if rv.alive and not alive:
                    self._add(f"robot {rv.robot} process gone (liveliness lost)")
                rv.alive = alive
                rv.ever_alive = rv.ever_alive or alive
            self._changed.notify_all()

    # ---- reader side ----------------------------------------------------------------------

    def snapshot(self) -> Snapshot:
        with self._lock:
            robots = {i: RobotView(rv.robot, rv.alive, rv.ever_alive, rv.status,
                                   rv.status_wall, rv.position, rv.phi_norm,
                                   list(rv.isolations), list(rv.resizes))
                      for i, rv in self._robots.items()}
            return Snapshot(self.team, robots, self._plant_alive, self._launcher_alive,
                            self._sim_t, list(self._events))

    def drain(self) -> list[str]:
        """Event lines not handed out yet."""
        with self._lock:
            out = list(self._pending)
            self._pending.clear()
            return out

    def wait(self, timeout: float) -> None:
        """Block until something changed or ``timeout`` passed."""
        with self._changed:
            self._changed.wait(timeout)

    def wait_for(self, predicate: Any, timeout: float) -> bool:
        """Block until ``predicate(snapshot)`` holds (re-checked on every change)."""
        deadline = time.monotonic() + timeout
        while True:
            if predicate(self.snapshot()):
                return True
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            self.wait(min(left, 0.25))

    def close(self) -> None:
        for s in self._subs:
            s.close()
        self._subs.clear()


# ---- rendering -------------------------------------------------------------------------------


def ratio_style(r: float) -> str:
    if not math.isfinite(r) or r >= 1.0:
        return "bold red"
    if r >= 0.5:
        return "yellow"
    return "green"


def _fmt_pos(p: tuple[float, ...] | None) -> str:
    return "-" if p is None else "(" + ", ".join(f"{v:+.2f}" for v in p[:3]) + ")"


# Status flags a robot raises, and what the view says when one goes on / off.
_FLAG_NOTES = (
    ("holding", "holds still: no measurements (plant gone?)", "measurements again"),
    ("excluded", "learned that the team excluded it", "is a member again"),
    ("restarted", "is a new process of the running team (restarted)", "-"),
)


def _proc_cell(alive: bool, ever: bool, s: Status | None) -> Text:
    if not alive:
        return Text("DOWN" if ever else "-", "bold red")
    flags = [name for name in ("holding", "excluded", "restarted")
             if s is not None and s.counters.get(name)]
    rejoins = s.counters.get("rejoins") if s is not None else None
    back = f" REJOINED{'' if rejoins == 1 else f'x{rejoins}'}" if (
        isinstance(rejoins, int) and not isinstance(rejoins, bool) and rejoins > 0) else ""
    return Text("up" + "".join(f" {f.upper()}" for f in flags) + back,
                "yellow" if flags else "green")


def _rule(snap: Snapshot) -> str:
    rules = {str(rv.status.counters.get("rejoin")) for rv in snap.robots.values()
             if rv.status is not None and "rejoin" in rv.status.counters}
    return f"   rejoin rule {'/'.join(sorted(rules))}" if rules else ""


def robots_table(snap: Snapshot) -> Table:
    ids = sorted(snap.robots)
    t = Table(title=f"team {snap.team}   t = "
              f"{'-' if snap.sim_t is None else f'{snap.sim_t:.1f} s'}   plant "
              f"{'up' if snap.plant_alive else 'DOWN'}{_rule(snap)}", title_justify="left",
              expand=False, pad_edge=False)
    t.add_column("robot", justify="right")
    t.add_column("proc")
    t.add_column("position")
    t.add_column("members")
    many = len(ids) > 12
    if not many:
        for k in ids:
            t.add_column(f"r{k}/mu", justify="right")
    else:
        t.add_column("max r/mu (about)", justify="right")
    t.add_column("isolated")
    t.add_column("late p99", justify="right")
    for i in ids:
        rv = snap.robots[i]
        s = rv.status
        proc = _proc_cell(rv.alive, rv.ever_alive, s)
        members = ",".join(map(str, s.members)) if s else "-"
        ratios: dict[int, float] = ({m: float(r) for m, r in zip(s.members, s.ratio,
                                                                 strict=True)} if s else {})
        cells: list[Text | str] = []
        if not many:
            for k in ids:
                r = ratios.get(k)
                cells.append(Text("·", "dim") if r is None else Text(f"{r:.2f}", ratio_style(r)))
        elif ratios:
            k, r = max(ratios.items(), key=lambda kv: kv[1])
            cells.append(Text(f"{r:.2f} ({k})", ratio_style(r)))
        else:
            cells.append("-")
        iso = ",".join(f"{k}@{tt:.1f}" for k, tt in rv.isolations) or (
            ",".join(map(str, s.isolated)) if s and s.isolated else "")
        late = s.counters.get("lateness_p99_ms") if s else None
        late_txt = f"{late:.1f} ms" if isinstance(late, int | float) else "-"
        fault = Text(" fault", "bold magenta") if rv.phi_norm > _FAULT_ON else Text("")
        t.add_row(Text(str(i)) + fault, proc, _fmt_pos(rv.position), members, *cells,
                  Text(iso, "bold red") if iso else "", late_txt)
    return t


def links_table(snap: Snapshot, limit: int = 24) -> Table:
    t = Table(title="links (at the receiver)", title_justify="left", pad_edge=False)
    t.add_column("link")
    for name in LINK_FIELDS:
        t.add_column(name, justify="right")
    links = snap.link_counters()
    for link, c in list(links.items())[:limit]:
        cells = [str(c.get(n, 0)) for n in LINK_FIELDS]
        style = "yellow" if c.get("dropped", 0) or c.get("seq_gaps", 0) else ""
        t.add_row(link, *cells, style=style)
    if len(links) > limit:
        t.add_row(f"... {len(links) - limit} more", *[""] * len(LINK_FIELDS))
    return t


def render(snap: Snapshot, events: int = 10, hint: str = "") -> Group:
    """One frame of the live view."""
    ev = Text("\n".join(snap.events[-events:]) or "(no events yet)")
    parts: list[Any] = [robots_table(snap)]
    comps = snap.components()
    if len(comps) > 1:
        parts.append(Text("graph cut: components " + " | ".join(map(str, map(list, comps))),
                          "bold yellow"))
    parts += [links_table(snap), Text("recent events", "bold"), ev]
    if hint:
        parts.append(Text(hint, "dim"))
    return Group(*parts)
