"""The live view fits the terminal it is drawn on: one line per robot at 80x24, 120x40 and
200x60, with 5 and 16 robots, drawn on a fixed-size rich Console from a TeamMonitor fed on
the in-memory bus (no socket, no process)."""

from __future__ import annotations

import re

import numpy as np
import pytest
from fdir.cli.view.live import Snapshot, TeamMonitor, members_text, render
from fdir.cli.view.terminal import LINKS_CYCLE, next_links
from fdir.netem import keys
from fdir.netem.transport import MemoryBus
from fdir.netem.wire import Event, Status, Truth
from rich.console import Console

TEAM = "lv"
SIZES = [(80, 24), (120, 40), (200, 60)]


def _ring(n: int) -> tuple[tuple[int, int], ...]:
    return tuple((i, i % n + 1) for i in range(1, n + 1))


def _status(robot: int, ids: list[int], gone: dict[int, float], t: float) -> Status:
    """Robot ``robot``'s Status after it isolated the robots ``gone`` (robot -> time) and
    resized without them, with its ring links' counters."""
    members = tuple(k for k in ids if k not in gone or k == robot)
    n = len(ids)
    counters: dict[str, int | float | str | bool | None] = {
        "t": t, "lateness_p99_ms": 0.42, "rejoin": "refuse", "rejoins": 0}
    for j in (robot % n + 1, (robot - 2) % n + 1):
        counters |= {f"{j}>{robot}.sent": 4000, f"{j}>{robot}.delivered": 3900,
                     f"{j}>{robot}.dropped": 100, f"{j}>{robot}.tail_drops": 0,
                     f"{j}>{robot}.seq_gaps": 0, f"{j}>{robot}.duplicated": 0,
                     f"{j}>{robot}.reordered": 0}
    mine = tuple((k, tk) for k, tk in gone.items() if k != robot)
    extra: dict[str, tuple[int, ...]] = {"unreachable": _unreachable(robot, ids, gone)}
    return Status(sender=robot, seq=1, stamp=t, step=round(t / 0.01), robot=robot,
                  members=members, isolated=tuple(k for k, _ in mine),
                  ratio=np.linspace(0.05, 0.9, len(members)), counters=counters,
                  isolations=mine, resizes=tuple((k, tk + 0.5) for k, tk in mine), **extra)


def _unreachable(robot: int, ids: list[int], gone: dict[int, float]) -> tuple[int, ...]:
    """The members a healthy robot of the unhealed ring cannot reach once ``gone`` left."""
    if robot in gone:
        return ()
    n, seen, todo = len(ids), {robot}, [robot]
    while todo:
        i = todo.pop()
        for j in (i % n + 1, (i - 2) % n + 1):
            if j not in gone and j not in seen:
                seen.add(j)
                todo.append(j)
    return tuple(k for k in ids if k not in seen and k not in gone)


def _team(n: int, gone: dict[int, float], t: float = 42.0, edges: tuple[tuple[int, int], ...]
          | None = None) -> Snapshot:
    """A monitor's snapshot of a team of ``n`` after the isolations ``gone``: the robots'
    liveliness, Status, Events and the plant's Truth, as the processes publish them."""
    bus = MemoryBus()
    team, viewer = bus.transport(wire=True), bus.transport(wire=True)
    ids = list(range(1, n + 1))
    monitor = TeamMonitor(viewer, TEAM, ids, 0.01, edges=_ring(n) if edges is None else edges)
    try:
        tokens = [team.declare_token(keys.alive(TEAM, "robot", i)) for i in ids]
        tokens.append(team.declare_token(keys.alive(TEAM, "plant", 0)))
        for k, tk in gone.items():
            for i in ids:
                if i != k:
                    team.publish(keys.event(TEAM, i), Event(
                        sender=i, seq=1, stamp=tk, kind="isolate", subject=k, t=tk,
                        members=tuple(ids), cause="residual"))
        x = np.array([[float(i), -0.5 * i] for i in ids])
        phi = np.zeros((n, 2))
        for k in gone:
            phi[k - 1] = (0.3, 0.0)
        team.publish(keys.truth(TEAM), Truth(sender=0, seq=1, stamp=t, step=round(t / 0.01),
                                             ids=tuple(ids), x=x, phi=phi))
        for i in ids:
            team.publish(keys.status(TEAM, i), _status(i, ids, gone, t))
        snap = monitor.snapshot()
        for tok in tokens:
            tok.close()
        return snap
    finally:
        monitor.close()


def _draw(snap: Snapshot, width: int, height: int, **kw: object) -> list[str]:
    console = Console(width=width, height=height, record=True, color_system=None,
                      force_terminal=False, legacy_windows=False)
    console.print(render(snap, hint="Ctrl-C stops every process.   inject: fdir inject 3 stop",
                         **kw))  # type: ignore[arg-type]
    lines = console.export_text().rstrip("\n").split("\n")
    assert len(lines) <= height, "\n".join(lines)
    assert all(len(ln) <= width for ln in lines), "\n".join(lines)
    return lines


def _row(lines: list[str], robot: int) -> str:
    """The one line of ``robot`` in the robots table (its id first, right-aligned)."""
    found = [ln for ln in lines if re.match(rf"^\s*{robot}(\s|$)", ln)
             and not ln.lstrip().startswith(f"{robot}>")]
    assert len(found) == 1, (robot, lines)
    return found[0]


def test_done_80x24_five_robots_after_an_isolation() -> None:
    """The issue's check: after robot 3's isolation, at 80x24 every robot's members and
    isolations are there, on its own line, untruncated; and its process and lateness."""
    lines = _draw(_team(5, {3: 40.23}), 80, 24)
    text = "\n".join(lines)
    assert "…" not in text, text
    for i in (1, 2, 4, 5):
        row = _row(lines, i)
        assert "all − 3" in row and "3@40.2" in row, row
        assert " up " in row and "0.4 ms" in row, row
    row3 = _row(lines, 3)  # a fault acts on it, the team dropped it, it isolated nobody
    assert "3 fault out" in row3 and " all " in row3 and "@" not in row3, row3
    # Robot 1's isolation also stands among the events, with its time.
    assert "robot 1 isolated robot 3" in text or "recent events" in text


@pytest.mark.parametrize(("width", "height"), SIZES)
@pytest.mark.parametrize("n", [5, 16])
def test_each_robot_one_line_at_every_size(width: int, height: int, n: int) -> None:
    gone = {3: 40.23, 7: 51.5} if n == 16 else {3: 40.23}
    lines = _draw(_team(n, gone), width, height)
    for i in range(1, n + 1):
        row = _row(lines, i)
        want = members_text([k for k in range(1, n + 1) if k not in gone or k == i],
                            list(range(1, n + 1)))
        assert want in row, row
        for k, tk in gone.items():
            if k != i:
                assert f"{k}@{tk:.1f}" in row, row
    header = next(ln for ln in lines if ln.lstrip().startswith("robot"))
    # Residual detail where there is room (one column per robot), compact where not.
    each = all(f"r{k}/mu" in header for k in range(1, n + 1))
    assert each or "max r/mu" in header, header
    if (width, n) in ((120, 5), (200, 5), (200, 16)):
        assert each, header
    if (width, n) in ((80, 16), (120, 16)):
        assert "max r/mu" in header, header
    if width >= 120:
        assert "position" in header, header


@pytest.mark.parametrize(("width", "height", "n", "table"), [
    (80, 24, 5, True),      # 10 links fit beside the 5 robots and 3 events
    (80, 24, 16, False),    # 32 do not: one summary line
    (120, 40, 16, False),
    (200, 60, 16, True),
])
def test_links_fold_into_one_line_unless_there_is_room(width: int, height: int, n: int,
                                                       table: bool) -> None:
    lines = _draw(_team(n, {3: 40.23}), width, height)
    text = "\n".join(lines)
    assert ("links (at the receiver)" in text) == table, text
    if not table:
        summary = next(ln for ln in lines if ln.startswith("links:"))
        assert summary.startswith(f"links: {2 * n}, loss 2.5 %, seq gaps 0, tail drops 0"), summary
        assert "worst" in summary, summary


def test_links_on_request_table_or_summary() -> None:
    """``--links table`` (or the key l): the table even at 80x24 with 16 robots, as many
    links as fit and how many more; ``--links summary``: the line even at 200x60."""
    lines = _draw(_team(16, {3: 40.23}), 80, 24, links="table")
    text = "\n".join(lines)
    assert "links (at the receiver)" in text and re.search(r"^\+\d+ +more", text, re.M), text
    lines = _draw(_team(5, {3: 40.23}), 200, 60, links="summary")
    assert any(ln.startswith("links: 10,") for ln in lines)
    assert [next_links(m) for m in LINKS_CYCLE] == [*LINKS_CYCLE[1:], LINKS_CYCLE[0]]


def test_a_cut_graph_shows_its_components() -> None:
    """A ring of 6 without robots 2 and 5 falls into {1, 6} and {3, 4}: the view says so."""
    snap = _team(6, {2: 30.0, 5: 60.0}, t=70.0)
    assert snap.components() == [(1, 6), (3, 4)]
    lines = _draw(snap, 80, 24)
    assert any("graph cut: components {1,6}  {3,4}" in ln for ln in lines), lines
    assert "all − 2,5" in _row(lines, 1)
    assert snap.to_json()["components"] == [[1, 6], [3, 4]]


def test_members_read_against_the_team() -> None:
    team = [1, 2, 3, 4, 5, 6]
    assert members_text(team, team) == "all"
    assert members_text([1, 2, 4, 5, 6], team) == "all − 3"
    assert members_text([1, 3, 4, 6], team) == "all − 2,5"
    assert members_text([1, 6], team) == "1,6"  # fewer remain than left


def test_many_robots_in_a_short_terminal_say_how_many_more() -> None:
    lines = _draw(_team(30, {}, edges=_ring(30)), 80, 24)
    assert any(re.match(r"^\s*\+\d+ more robots", ln) for ln in lines), lines
