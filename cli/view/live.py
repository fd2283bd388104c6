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
from typing import Any, Literal

import numpy as np
from fdir.netem import keys
from fdir.netem.emulator import STATUS_LINK_FIELDS
from fdir.netem.transport import Subscription, Transport
from fdir.netem.wire import Event, Message, Status, Truth
from rich.console import Console, ConsoleOptions, RenderResult
from rich.measure import Measurement
from rich.table import Table
from rich.text import Text

_FAULT_ON = 1e-6  # ||phi_i|| above this (m/s): a fault acts on robot i
# A body with a heading (the unicycle) never realises its command exactly: its step-held
# controller and heading noise leave ||phi|| up to about 2e-3 m/s when healthy (measured,
# tests/test_plant_models.py); a wheel at half speed gives about 0.02 m/s.
_FAULT_ON_WHEELED = 0.01
LINK_FIELDS = STATUS_LINK_FIELDS
# A radio's links also say how far apart their robots are (m) and their loss now (the PER).
RADIO_FIELDS = ("distance", "loss")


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
    #: The topology's edges and whether the team heals (for :func:`components`).
    edges: tuple[tuple[int, int], ...] = ()
    heal: bool = False
    fault_on: float = _FAULT_ON  # ||phi|| above this marks a robot as faulty (the body's)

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
                if counter in RADIO_FIELDS:
                    continue
                if isinstance(value, int | float) and not isinstance(value, bool):
                    out.setdefault(link, {})[counter] = int(value)
        return dict(sorted(out.items(), key=lambda kv: _link_order(kv[0])))

    def link_states(self) -> dict[str, dict[str, float]]:
        """``"j>i"`` -> the radio's ``distance`` (m) and ``loss`` (PER) now, from each
        receiver's latest Status; empty without a radio."""
        out: dict[str, dict[str, float]] = {}
        for rv in self.robots.values():
            if rv.status is None:
                continue
            for name, value in rv.status.counters.items():
                link, _, field = name.rpartition(".")
                if field in RADIO_FIELDS and ">" in link and isinstance(value, int | float):
                    out.setdefault(link, {})[field] = float(value)
        return dict(sorted(out.items(), key=lambda kv: _link_order(kv[0])))

    def components(self) -> list[tuple[int, ...]]:
        """The components of the team's graph when it is cut (empty when it is whole, or
        when nothing says it is cut).

        From the robots: each Status carries whom its robot cannot reach (``unreachable``,
        the members in another component of its graph); each robot's members less those,
        merged over the robots that reach each other. A robot no other robot holds as a
        member (excluded: parked, its own member list stale) is in no component."""
        reported = {i: rv.status for i, rv in self.robots.items() if rv.status is not None}
        if not any(s.unreachable for s in reported.values()):
            return []
        reported = {i: s for i, s in reported.items()
                    if any(i in o.members for j, o in reported.items() if j != i)}
        reach = {i: set(s.members) - set(s.unreachable) for i, s in reported.items()}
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
        radio = self.link_states()
        return {"team": self.team, "plant_alive": self.plant_alive,
                "launcher_alive": self.launcher_alive, "t": self.sim_t, "robots": robots,
                "links": self.link_counters(), "events": self.events,
                "components": [list(c) for c in self.components()],
                **({"radio": radio} if radio else {})}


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
    "ambiguous": "sees robots {r} over their thresholds at once: ambiguous",
    "unconfirmed": "kept robot {r}: its isolation was not confirmed by a majority",
    "excluded": "learnt it was excluded: parked",
    "cut": "has no neighbour left: the communication graph is cut",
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
                 dt: float, *, max_events: int = 200,
                 edges: Sequence[tuple[int, int]] = (), heal: bool = False) -> None:
        self.team = team
        self.dt = dt
        self.edges = tuple((int(a), int(b)) for a, b in edges)
        self.heal = heal
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._robots = {i: RobotView(i) for i in robots}
        self._plant_alive = False
        self._launcher_alive = False
        self._sim_t: float | None = None
        self._fault_on = _FAULT_ON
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
        on = _FAULT_ON_WHEELED if msg.heading else _FAULT_ON
        with self._changed:
            self._fault_on = on
            self._sim_t = max(self._sim_t or 0.0, msg.step * self.dt)
            for i, x, p in zip(msg.ids, msg.x.tolist(), phi.tolist(), strict=True):
                rv = self._robot(i)
                rv.position = tuple(x)
                was = rv.phi_norm > on
                rv.phi_norm = float(p)
                if rv.phi_norm > on and not was:
                    self._add(f"fault acting on robot {i} (||phi|| = {p:.3f} m/s)")
                elif was and rv.phi_norm <= on:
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
                            self._sim_t, list(self._events), self.edges, self.heal,
                            self._fault_on)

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


# ---- the team's graph and members --------------------------------------------------------------


def dropped_by_most(snap: Snapshot) -> set[int]:
    """The robots that more than half of the other robots reporting have dropped from their
    members (robots that say they were excluded do not count)."""
    views = {i: set(rv.status.members) for i, rv in snap.robots.items()
             if rv.status is not None and not rv.status.counters.get("excluded")}
    out: set[int] = set()
    for k in snap.robots:
        others = [m for i, m in views.items() if i != k]
        if others and 2 * sum(k not in m for m in others) > len(others):
            out.add(k)
    return out


def members_text(members: Sequence[int], team: Sequence[int]) -> str:
    """``members`` read against the full ``team``: ``all``, ``all − 3``, ``all − 3,5``, or the
    members themselves when fewer robots remain than left (``1,6`` of a team of 6)."""
    have = set(members)
    gone = [k for k in team if k not in have]
    extra = [k for k in members if k not in set(team)]
    listed = ",".join(map(str, members))
    if extra:
        return listed
    if not gone:
        return "all"
    return listed if len(members) < len(gone) else "all − " + ",".join(map(str, gone))


# ---- rendering -------------------------------------------------------------------------------
#
# One frame fits the terminal it is drawn on (its width and height, read at each refresh, so
# a resized terminal gets a new layout): each robot on one line, the columns that matter first
# (robot, process, members, isolations, lateness), then the residuals one column per robot
# where there is room (else the largest one), then the positions. Below: the components when
# the graph is cut, the links as a table when the height allows (else one summary line), and
# as many recent events as fit.


def ratio_text(r: float) -> str:
    """A residual ratio in a few characters, however large (a diverged team's are 1e16)."""
    return f"{r:.2f}" if r < 100 else f"{r:.3g}"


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


def _title(snap: Snapshot) -> Text:
    t = "-" if snap.sim_t is None else f"{snap.sim_t:.1f} s"
    return Text(f"team {snap.team}   t = {t}   plant {'up' if snap.plant_alive else 'DOWN'}"
                f"{_rule(snap)}", "bold")


LinksMode = Literal["auto", "table", "summary"]
#: The fewest event lines the automatic links choice leaves room for before it shows the table.
MIN_EVENTS = 3


@dataclass(frozen=True)
class _Cells:
    """Every column a robot's row can show, already formatted."""

    robot: Text
    proc: Text
    position: str
    members: str
    isolated: Text
    late: str
    ratios: dict[int, float]


def _cells(snap: Snapshot, i: int, out: set[int]) -> _Cells:
    rv = snap.robots[i]
    s = rv.status
    iso = " ".join(f"{k}@{tt:.1f}" for k, tt in rv.isolations) or (
        " ".join(map(str, s.isolated)) if s and s.isolated else "")
    late = s.counters.get("lateness_p99_ms") if s else None
    fault = Text(" fault", "bold magenta") if rv.phi_norm > snap.fault_on else Text("")
    gone = Text(" out", "bold red") if i in out else Text("")  # the team dropped it
    return _Cells(
        robot=Text(str(i)) + fault + gone,
        proc=_proc_cell(rv.alive, rv.ever_alive, s),
        position=_fmt_pos(rv.position),
        members=members_text(s.members, sorted(snap.robots)) if s else "-",
        isolated=Text(iso, "bold red"),
        late=f"{late:.1f} ms" if isinstance(late, int | float) else "-",
        ratios=({m: float(r) for m, r in zip(s.members, s.ratio, strict=True)} if s else {}),
    )


#: Layouts, richest first: the first one that fits the width is drawn. "each": a residual
#: column per robot; "max": the largest residual and whom it is about; "pos": positions.
_LAYOUTS: tuple[tuple[str, ...], ...] = (
    ("each", "pos"), ("each",), ("max", "pos"), ("max",), (),
)


def _table(snap: Snapshot, rows: Sequence[_Cells], extras: tuple[str, ...]) -> Table:
    ids = sorted(snap.robots)
    t = Table(box=None, padding=(0, 1), pad_edge=False, show_edge=False, expand=False,
              header_style="bold")
    t.add_column("robot", justify="right", no_wrap=True)
    t.add_column("proc", no_wrap=True)
    t.add_column("members", no_wrap=True)
    t.add_column("isolated@t")
    t.add_column("late p99", justify="right", no_wrap=True)
    if "each" in extras:
        for k in ids:
            t.add_column(f"r{k}/mu", justify="right", no_wrap=True)
    if "max" in extras:
        t.add_column("max r/mu", justify="right", no_wrap=True)
    if "pos" in extras:
        t.add_column("position", no_wrap=True)
    for c in rows:
        cells: list[Text | str] = [c.robot, c.proc, c.members, c.isolated, c.late]
        if "each" in extras:
            for k in ids:
                r = c.ratios.get(k)
                cells.append(Text("·", "dim") if r is None else Text(ratio_text(r),
                                                                     ratio_style(r)))
        if "max" in extras:
            if c.ratios:
                k, r = max(c.ratios.items(), key=lambda kv: kv[1])
                cells.append(Text(f"{ratio_text(r)} ({k})", ratio_style(r)))
            else:
                cells.append("-")
        if "pos" in extras:
            cells.append(c.position)
        t.add_row(*cells)
    return t


def robots_table(snap: Snapshot, console: Console | None = None, width: int | None = None,
                 rows: int | None = None) -> Table:
    """Every robot on one line, as rich as ``width`` allows (default: the console's); only the
    first ``rows`` robots, and a line saying how many more, when ``rows`` is given."""
    console = console or Console()
    width = width or console.width
    ids = sorted(snap.robots)
    shown = ids if rows is None or rows >= len(ids) else ids[:max(rows - 1, 0)]
    out = dropped_by_most(snap)
    cells = [_cells(snap, i, out) for i in shown]
    # Measured unbounded: a measurement is clamped to the width it is given.
    options = console.options.update_width(1 << 16)
    table = _table(snap, cells, ())
    for extras in _LAYOUTS:
        table = _table(snap, cells, extras)
        if Measurement.get(console, options, table).maximum <= width:
            break
    if len(shown) < len(ids):
        table.caption = f"+{len(ids) - len(shown)} more robots: a taller terminal shows them"
        table.caption_justify = "left"
    return table


def _link_lost(c: dict[str, int]) -> int:
    return c.get("dropped", 0) + c.get("tail_drops", 0) + c.get("seq_gaps", 0)


def links_summary(snap: Snapshot) -> Text:
    """The links in one line: how many, what the emulation dropped, what the transport lost
    (seq gaps), what full queues dropped (tail drops), and the link that lost the most."""
    links = snap.link_counters()
    if not links:
        return Text("links: none reported yet", "dim")
    sent = sum(c.get("sent", 0) for c in links.values())
    dropped = sum(c.get("dropped", 0) for c in links.values())
    gaps = sum(c.get("seq_gaps", 0) for c in links.values())
    tail = sum(c.get("tail_drops", 0) for c in links.values())
    worst, wc = max(links.items(), key=lambda kv: (_link_lost(kv[1]) / max(kv[1].get("sent", 0),
                                                                           1), kv[1].get("sent", 0)))
    text = Text(f"links: {len(links)}, loss {100 * dropped / max(sent, 1):.1f} %, seq gaps "
                f"{gaps}")
    text.append(f", tail drops {tail}", "bold red" if tail else "")
    if _link_lost(wc):
        text.append(f"; worst {worst}: {100 * _link_lost(wc) / max(wc.get('sent', 0), 1):.1f} %"
                    f" of {wc.get('sent', 0)} lost", "yellow")
    return text


def links_table(snap: Snapshot, limit: int = 24) -> Table:
    t = Table(title="links (at the receiver)", title_justify="left", box=None, padding=(0, 1),
              pad_edge=False, show_edge=False, header_style="bold")
    t.add_column("link")
    links = snap.link_counters()
    states = snap.link_states()
    radio = bool(states)
    for name in LINK_FIELDS:
        t.add_column(name, justify="right")
    if radio:  # one column (the narrowest): distance (m), loss now
        t.add_column("radio", justify="right")
    shown = list(links.items())[:limit if len(links) <= limit else max(limit - 1, 0)]
    for link, c in shown:
        cells = [str(c.get(n, 0)) for n in LINK_FIELDS]
        if radio:
            st = states.get(link, {})
            d, p = st.get("distance"), st.get("loss")
            cells.append(" ".join(([] if d is None else [f"{d:.2f} m"])
                                  + ([] if p is None else [f"{100 * p:.1f} %"])))
        style = "yellow" if _link_lost(c) else ""
        t.add_row(link, *cells, style=style)
    if len(shown) < len(links):
        t.add_row(f"+{len(links) - len(shown)}", "more", *[""] * (len(LINK_FIELDS) - 1 + radio))
    return t


def _lines(console: Console, text: Text, width: int) -> int:
    return len(text.wrap(console, width)) if text.plain else 0


class Frame:
    """One frame of the live view, laid out for the console it is drawn on (see above).

    ``links``: ``"auto"`` (the table when the terminal is tall enough to keep
    :data:`MIN_EVENTS` event lines beside it, else the summary line), ``"table"`` or
    ``"summary"``; ``events``: at most this many recent events."""

    def __init__(self, snap: Snapshot, *, events: int = 10, hint: str = "",
                 links: LinksMode = "auto") -> None:
        self.snap = snap
        self.events = events
        self.hint = hint
        self.links = links

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        yield from self.parts(console, options.max_width, options.height or options.size.height)

    def parts(self, console: Console, width: int, height: int) -> list[Any]:
        """The frame's parts, top to bottom, in at most ``height`` lines of ``width``."""
        snap = self.snap
        hint = Text(self.hint, "dim")
        groups = snap.components()
        cut = Text("")
        if len(groups) > 1:
            cut = Text("graph cut: components " + "  ".join(
                "{" + ",".join(map(str, g)) + "}" for g in groups), "bold yellow")
        summary = links_summary(snap)
        s_h = _lines(console, summary, width)
        base = 1 + _lines(console, cut, width) + _lines(console, hint, width) + s_h
        n = len(snap.robots)
        room = max(height - base - 1, 1)  # under the rows' header
        rows = min(n, room)
        left = height - base - 1 - min(n, room)
        links = snap.link_counters()
        shown = 0  # link lines of the table (0: the summary line instead)
        if self.links == "table":
            shown = min(len(links), left + s_h - 2)
        elif self.links == "auto" and 2 + len(links) - s_h + 1 + MIN_EVENTS <= left:
            shown = len(links)
        out: list[Any] = [_title(snap), robots_table(snap, console, width, rows)]
        if cut.plain:
            out.append(cut)
        if shown > 0:
            out.append(links_table(snap, limit=shown))
            left -= 2 + shown - s_h
        else:
            out.append(summary)
        if left >= 2:
            lines: list[str] = []
            budget = left - 1
            for line in reversed(snap.events[-self.events:]):
                need = _lines(console, Text(line), width)
                if need > budget:
                    break
                lines.insert(0, line)
                budget -= need
            out.append(Text("recent events", "bold"))
            out.append(Text("\n".join(lines) or "(no events yet)"))
        if hint.plain:
            out.append(hint)
        return out


def render(snap: Snapshot, events: int = 10, hint: str = "", links: LinksMode = "auto") -> Frame:
    """One frame of the live view (laid out when drawn, for that console's size)."""
    return Frame(snap, events=events, hint=hint, links=links)
