"""Real zenoh sessions on loopback (two in this process, peer mode, scouting off): the same
messages, in the same order, as over the in-memory transport, with and without emulation."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import numpy as np
import pytest
from fdir.netem import keys
from fdir.netem.clock import Clock
from fdir.netem.config import NetworkConfig, combine
from fdir.netem.emulator import EmulatedTransport
from fdir.netem.errors import QueryTimeoutError, TransportClosedError
from fdir.netem.transport import MemoryBus, Transport
from fdir.netem.wire import FaultAck, FaultCommand, Limits, Message, YHat, encode
from fdir.netem.zconfig import ZenohSettings, peer_pair
from fdir.netem.zenoh_transport import ZenohTransport

TEAM = "zt"
N_MSG = 60


@pytest.fixture
def pair() -> Iterator[tuple[ZenohTransport, ZenohTransport]]:
    a_conf, b_conf = peer_pair()
    a = ZenohTransport.open(a_conf, limits=Limits(5, 2))
    try:
        b = ZenohTransport.open(b_conf, limits=Limits(5, 2))
    except BaseException:
        a.close()
        raise
    try:
        yield a, b
    finally:
        b.close()
        a.close()


def _messages() -> list[tuple[str, YHat]]:
    out = []
    for k in range(N_MSG):
        for j in (2, 3):
            y = np.arange(10.0).reshape(5, 2) * k + j
            out.append((keys.yhat(TEAM, j), YHat(sender=j, seq=k, stamp=k * 0.01, step=k,
                                                 members=(1, 2, 3, 4, 5), y_hat=y)))
    return out


def _collect(tx: Transport, rx: Transport, ready: threading.Event | None = None,
             wait_for: int = 2 * N_MSG, sched: Clock | None = None) -> list[
                 tuple[str, Message]]:
    got: list[tuple[str, Message]] = []
    done = threading.Event()

    def on(key: str, msg: Message) -> None:
        got.append((key, msg))
        if len(got) >= wait_for:
            done.set()

    sub = rx.subscribe(keys.all_robots(TEAM, keys.Channel.YHAT), on)
    for j in (2, 3):  # (on the memory bus: the receiver's subscription, there already)
        assert tx.wait_matching(keys.yhat(TEAM, j), timeout=10)
    for key, msg in _messages():
        tx.publish(key, msg)
    if sched is not None:  # memory: synchronous; deliveries come out of the scheduler
        sched.run_until(10.0)
    assert done.wait(10), f"received {len(got)} of {wait_for}"
    sub.close()
    return got


@pytest.mark.timeout(30)
def test_same_order_and_content_as_memory(pair: tuple[ZenohTransport, ZenohTransport]) -> None:
    a, b = pair
    bus = MemoryBus()
    expected = _collect(bus.transport(), bus.transport(wire=True))
    got = _collect(a, b)
    assert [k for k, _ in got] == [k for k, _ in expected]
    assert got == expected
    assert b.rejected() == {}


@pytest.mark.timeout(30)
def test_emulated_same_as_memory(pair: tuple[ZenohTransport, ZenohTransport]) -> None:
    """A lockstep-style run (clock = stamp, whole-step delays) gives the same deliveries
    over zenoh as in memory, since decisions depend on the link's draws and stamps only."""
    a, b = pair
    cfg = combine(NetworkConfig(), ["loss=20%", "2>1:duplicate=10%"])

    def emulated(inner: Transport) -> tuple[EmulatedTransport, Clock]:
        sched = Clock()
        return EmulatedTransport(inner, team=TEAM, robot=1, scheduler=sched, config=cfg,
                                 seed=3, clock="stamp", quantum=0.01), sched

    bus = MemoryBus()
    mem_rx, mem_sched = emulated(bus.transport(wire=True))
    expected = _collect(bus.transport(), mem_rx, sched=mem_sched, wait_for=0)
    expected_counts = mem_rx.counters()
    z_rx, z_sched = emulated(b)
    arrived = threading.Event()
    z_rx.add_arrival_listener(lambda _s, _m: arrived.set() if z_rx.has_step(N_MSG - 1, (2, 3))
                              else None)
    got: list[tuple[str, Message]] = []
    z_rx.subscribe(keys.all_robots(TEAM, keys.Channel.YHAT), lambda k, m: got.append((k, m)))
    for j in (2, 3):
        assert a.wait_matching(keys.yhat(TEAM, j), timeout=10)
    for key, msg in _messages():
        a.publish(key, msg)
    # Lockstep: every raw message is in (readiness from the arrivals, not a sleep); only
    # then does the run's clock move, on this thread.
    assert arrived.wait(10)
    z_sched.run_until(10.0)
    assert 0 < len(got) < 2 * N_MSG * 1.1
    assert got == expected
    assert z_rx.counters() == expected_counts
    assert all(c.seq_gaps == 0 for c in expected_counts.values())


@pytest.mark.timeout(30)
def test_query_liveliness_and_bad_payloads(pair: tuple[ZenohTransport, ZenohTransport]) -> None:
    a, b = pair
    plant_key = keys.fault(TEAM)

    def handle(_key: str, req: Message) -> Message:
        assert isinstance(req, FaultCommand)
        return FaultAck(ok=True, message=f"{req.action} robot {req.robot}")

    a.declare_queryable(plant_key, handle)
    a.declare_token(keys.alive(TEAM, "plant", 0))
    assert b.wait_alive([keys.alive_all(TEAM, "plant")], timeout=10)
    assert b.alive(keys.alive_all(TEAM)) == [keys.alive(TEAM, "plant", 0)]
    ack = b.query(plant_key, FaultCommand(action="inject", robot=2, fault={"kind": "stop"}))
    assert ack == FaultAck(ok=True, message="inject robot 2")
    with pytest.raises(QueryTimeoutError):
        b.query(keys.fault("nobody"), FaultCommand(action="clear", robot=1), timeout=0.3)

    # Garbage and a spoofed sender on a robot key: dropped and counted, nothing raised.
    got: list[Message] = []
    done = threading.Event()

    def on_yhat(_k: str, m: Message) -> None:
        got.append(m)
        done.set()

    b.subscribe(keys.all_robots(TEAM, keys.Channel.YHAT), on_yhat)
    key2 = keys.yhat(TEAM, 2)
    assert a.wait_matching(key2, timeout=10)
    good = YHat(sender=2, seq=0, stamp=0.0, step=0, members=(1, 2), y_hat=np.zeros((2, 2)))
    spoof = YHat(sender=3, seq=0, stamp=0.0, step=0, members=(2, 3), y_hat=np.zeros((2, 2)))
    # (the raw session underneath: bytes that no transport would send)
    a._session.put(key2, b"\xc1garbage")
    a._session.put(key2, encode(spoof))
    a.publish(key2, good)  # zenoh keeps per-key order: this one arrives last
    assert done.wait(10)
    assert got == [good]
    assert b.rejected() == {"not_msgpack": 1, "sender_mismatch": 1}


@pytest.mark.timeout(30)
def test_closed_transport_cannot_be_reused() -> None:
    t = ZenohTransport.open(ZenohSettings())
    t.close()
    t.close()  # idempotent
    with pytest.raises(TransportClosedError):
        t.publish(keys.yhat(TEAM, 1), YHat(sender=1, step=0, members=(1,),
                                           y_hat=np.zeros((1, 2))))
    with pytest.raises(TransportClosedError):
        t.subscribe("fdir/**", lambda _k, _m: None)
