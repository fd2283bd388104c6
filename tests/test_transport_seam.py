"""The Transport protocol is one seam with two implementations: every member the processes,
the launcher and the commands call behaves alike on the in-memory bus (plain, and wrapped in
the link emulator) and over two real zenoh sessions on loopback.

Queries (one queryable, or every one matching an expression, with their error replies),
liveliness and its readiness, subscription matching and whom an end reaches: the same calls,
the same answers. (tests/test_procs_memory.py drives the robot processes' rejoin, which
needs ``query_all``, on the bus.)"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager

import numpy as np
import pytest
from fdir.netem import keys
from fdir.netem.clock import Clock
from fdir.netem.emulator import EmulatedTransport
from fdir.netem.errors import QueryFailedError, QueryTimeoutError, TransportClosedError
from fdir.netem.transport import MemoryBus, Transport
from fdir.netem.wire import FaultAck, Limits, Message, ProcCommand, YHat
from fdir.netem.zconfig import peer_pair
from fdir.netem.zenoh_transport import ZenohTransport

T = "seam"
LIM = Limits(5, 2)


@contextmanager
def _memory(emulated: bool) -> Iterator[tuple[Transport, Transport]]:
    bus = MemoryBus()
    a: Transport = bus.transport(wire=True, limits=LIM, name="a")
    b: Transport = bus.transport(wire=True, limits=LIM, name="b")
    if emulated:  # the emulator forwards every member that is not y_hat traffic
        a = EmulatedTransport(a, team=T, robot=1, scheduler=Clock())
        b = EmulatedTransport(b, team=T, robot=2, scheduler=Clock())
    try:
        yield a, b
    finally:
        b.close()
        a.close()


@contextmanager
def _zenoh() -> Iterator[tuple[Transport, Transport]]:
    a_conf, b_conf = peer_pair()
    with ZenohTransport.open(a_conf, limits=LIM, name="a") as a, \
            ZenohTransport.open(b_conf, limits=LIM, name="b") as b:
        yield a, b


PAIRS: dict[str, Callable[[], AbstractContextManager[tuple[Transport, Transport]]]] = {
    "memory": lambda: _memory(False),
    "emulated": lambda: _memory(True),
    "zenoh": _zenoh,
}


@pytest.mark.timeout(60)
@pytest.mark.parametrize("kind", list(PAIRS))
def test_every_member_of_the_protocol_behaves_alike(kind: str) -> None:
    with PAIRS[kind]() as (a, b):
        assert isinstance(a, Transport) and isinstance(b, Transport)

        def answer(key: str, req: Message) -> Message:
            assert isinstance(req, ProcCommand)
            return FaultAck(ok=True, message=f"{req.action} at {key}")

        def broken(_key: str, _req: Message) -> Message:
            raise RuntimeError("boom")

        procs = [keys.proc(T, "robot", i) for i in (1, 2)]
        for key in procs:
            a.declare_queryable(key, answer)
        a.declare_queryable(keys.proc(T, "robot", 3), broken)
        a.declare_queryable(keys.proc(T, "plant", 0), answer)  # not a robot: not asked
        # Readiness: a token declared after the queryables (zenoh keeps the order).
        a.declare_token(keys.alive(T, "robot", 1))
        assert b.wait_alive([keys.alive_all(T, "robot")], timeout=10)
        assert b.alive(keys.alive_all(T)) == [keys.alive(T, "robot", 1)]
        assert b.alive(keys.alive_all(T, "plant")) == []

        ok, errors = b.query_all(keys.proc_all(T, "robot"), ProcCommand(action="info"),
                                 timeout=5.0)
        assert sorted(ok, key=lambda r: r[0]) == [
            (k, FaultAck(ok=True, message=f"info at {k}")) for k in procs]
        assert errors == ["RuntimeError: boom"]
        assert b.query(procs[1], ProcCommand(action="stop")) == FaultAck(
            ok=True, message=f"stop at {procs[1]}")
        with pytest.raises(QueryFailedError, match="boom"):
            b.query(keys.proc(T, "robot", 3), ProcCommand(action="info"))
        with pytest.raises(QueryTimeoutError):
            b.query(keys.proc("nobody", "robot", 1), ProcCommand(action="info"), timeout=0.3)
        assert b.query_all(keys.proc_all("nobody"), ProcCommand(action="info"),
                           timeout=0.3) == ([], [])

        # Matching: a subscription on the other end, then a publisher's readiness on it.
        got = threading.Event()
        b.subscribe(keys.yhat(T, 1), lambda _k, _m: got.set())
        assert a.wait_matching(keys.yhat(T, 1), timeout=10)
        a.publish(keys.yhat(T, 1), YHat(sender=1, step=0, members=(1,), y_hat=np.zeros((1, 2))))
        assert got.wait(10)

        assert a.links(), "each end reaches the other"
        if kind != "zenoh":
            assert a.links() == ("bus",)

        a.close()
        for call in (lambda: a.query_all(keys.proc_all(T), ProcCommand(action="info")),
                     lambda: a.alive(keys.alive_all(T)), a.links,
                     lambda: a.wait_matching(keys.yhat(T, 1))):
            with pytest.raises(TransportClosedError):
                call()
        if kind != "zenoh":  # its tokens and queryables went with it (zenoh: in its time)
            assert b.alive(keys.alive_all(T)) == []
            assert b.query_all(keys.proc_all(T), ProcCommand(action="info")) == ([], [])


def test_a_bad_reply_on_the_bus_is_an_error_reply_as_over_zenoh() -> None:
    """A reply that does not survive the wire (here: too many robots for the asker's limits)
    is one of ``query_all``'s errors, and ``query`` raises QueryFailedError."""
    bus = MemoryBus()
    a, b = bus.transport(wire=True, limits=LIM), bus.transport(wire=True, limits=Limits(1, 2))
    key = keys.proc(T, "robot", 1)
    a.declare_queryable(key, lambda _k, _m: YHat(sender=1, step=0, members=(1, 2),
                                                   y_hat=np.zeros((2, 2))))
    ok, errors = b.query_all(keys.proc_all(T), ProcCommand(action="info"))
    assert ok == [] and len(errors) == 1 and errors[0].startswith(f"{key}: bad reply:"), errors
    with pytest.raises(QueryFailedError, match="bad reply"):
        b.query(key, ProcCommand(action="info"))
