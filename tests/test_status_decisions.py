"""`fdir status` while running: the decisions, with their times, come in each robot's Status,
so a monitor that joins after the isolation Events still shows them (in-memory bus)."""

from __future__ import annotations

import numpy as np
from fdir.cli.view.live import TeamMonitor
from fdir.netem import keys
from fdir.netem.transport import MemoryBus
from fdir.netem.wire import Event, Limits, Status, decode, encode

TEAM = "st"


def _status(robot: int, members: tuple[int, ...], isolations: tuple[tuple[int, float], ...],
            resizes: tuple[tuple[int, float], ...]) -> Status:
    return Status(sender=robot, seq=7, stamp=9.0, step=900, robot=robot, members=members,
                  isolated=tuple(k for k, _ in isolations),
                  ratio=np.zeros(len(members)), counters={"t": 9.0},
                  isolations=isolations, resizes=resizes)


def test_status_carries_decisions_over_the_wire() -> None:
    s = _status(1, (1, 2, 4, 5), ((3, 8.61),), ((3, 9.0),))
    back = decode(encode(s), keys.status(TEAM, 1), Limits(max_robot=5, dim=2))
    assert isinstance(back, Status)
    assert back.isolations == ((3, 8.61),) and back.resizes == ((3, 9.0),)


def test_a_monitor_that_joins_late_shows_the_isolations() -> None:
    bus = MemoryBus()
    robot, viewer = bus.transport(wire=True), bus.transport(wire=True)
    # The Events went out before anyone watched: this monitor never sees them.
    robot.publish(keys.event(TEAM, 1), Event(sender=1, seq=1, stamp=8.61, kind="isolate",
                                             subject=3, t=8.61, members=(1, 2, 3, 4, 5)))
    monitor = TeamMonitor(viewer, TEAM, [1, 2, 3, 4, 5], 0.01)
    try:
        robot.publish(keys.status(TEAM, 1),
                      _status(1, (1, 2, 4), ((3, 8.61), (5, 12.5)), ((3, 9.0), (5, 13.0))))
        doc = monitor.snapshot().to_json()["robots"]["1"]
        assert doc["isolated"] == [3, 5]
        assert doc["isolations"] == [[3, 8.61], [5, 12.5]]
        assert doc["resizes"] == [[3, 9.0, [1, 2, 4, 5]], [5, 13.0, [1, 2, 4]]]
        # A later Event of the same decision is not counted twice.
        robot.publish(keys.event(TEAM, 1), Event(sender=1, seq=2, stamp=12.5, kind="isolate",
                                                 subject=5, t=12.5, members=(1, 2, 4)))
        assert monitor.snapshot().to_json()["robots"]["1"]["isolations"] == [[3, 8.61],
                                                                             [5, 12.5]]
    finally:
        monitor.close()


def test_status_shows_the_components_of_a_cut_graph() -> None:
    """The ring of 6 without healing once 2 and 5 are dropped: each robot's Status names the
    members it cannot reach (over the wire), and the snapshot groups the robots into the
    components `fdir status` and the live view show."""
    bus = MemoryBus()
    viewer = bus.transport(wire=True)
    monitor = TeamMonitor(viewer, TEAM, [1, 2, 3, 4, 5, 6], 0.01)
    senders = {i: bus.transport(wire=True) for i in (1, 3, 4, 6)}
    try:
        assert monitor.snapshot().components() == []
        for i, cut in ((1, (3, 4)), (6, (3, 4)), (3, (1, 6)), (4, (1, 6))):
            s = _status(i, (1, 3, 4, 6), ((2, 31.6), (5, 61.7)), ((2, 34.2), (5, 65.9)))
            senders[i].publish(keys.status(TEAM, i), s.model_copy(update={"unreachable": cut}))
        snap = monitor.snapshot()
        assert snap.components() == [(1, 6), (3, 4)]
        doc = snap.to_json()
        assert doc["components"] == [[1, 6], [3, 4]] and doc["robots"]["3"]["unreachable"] == [1, 6]
    finally:
        monitor.close()
