"""Mailboxes: what a realtime loop reads once per tick, with no callback per arrival.

Readiness without sleeping: the Zenoh case waits for the subscriber to match
(wait_matching), then for the last message through a callback subscription on the same key.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from fdir.netem import keys
from fdir.netem.clock import Clock
from fdir.netem.emulator import EmulatedTransport
from fdir.netem.transport import MemoryBus
from fdir.netem.wire import Limits, Measurement, Message, YHat
from fdir.netem.zconfig import peer_pair
from fdir.netem.zenoh_transport import ZenohTransport

T = "mb"


def _meas(k: int) -> Measurement:
    return Measurement(seq=k, stamp=k * 0.01, step=k, robot=1, x_m=np.full(2, float(k)))


def test_memory_mailbox_keeps_the_newest_and_counts_bad_payloads() -> None:
    bus = MemoryBus()
    tx, rx = bus.transport(), bus.transport(wire=True, limits=Limits(5, 2))
    box = rx.mailbox(keys.meas(T, 1), capacity=2)
    assert box.drain() == []
    for k in range(5):
        tx.publish(keys.meas(T, 1), _meas(k))
    tx.inject(keys.meas(T, 1), b"\x00junk")
    got = box.drain()
    assert [m.step for _, m in got if isinstance(m, Measurement)] == [3, 4]
    assert box.drain() == [] and sum(rx.rejected().values()) == 1
    box.close()
    tx.publish(keys.meas(T, 1), _meas(9))
    assert box.drain() == []


def test_polled_emulator_sees_arrivals_only_when_pumped() -> None:
    bus = MemoryBus()
    tx = bus.transport()
    emu = EmulatedTransport(bus.transport(wire=True), team=T, robot=1, scheduler=Clock(),
                            sources=[2], poll=True)
    got: list[int] = []
    emu.subscribe(keys.yhat(T, 2), lambda _k, m: got.append(m.seq))
    for k in range(3):
        tx.publish(keys.yhat(T, 2), YHat(sender=2, seq=k, stamp=k * 0.01, step=k,
                                         members=(1, 2), y_hat=np.zeros((2, 2))))
    assert got == [] and emu.arrived_step(2) == -1
    assert emu.pump() == 3 and got == [0, 1, 2]
    assert emu.counters()["2>1"].delivered == 3
    emu.close()


@pytest.mark.timeout(60)
def test_zenoh_mailbox_drains_decoded_messages() -> None:
    a_conf, b_conf = peer_pair()
    with ZenohTransport.open(a_conf, limits=Limits(5, 2)) as a, \
            ZenohTransport.open(b_conf, limits=Limits(5, 2)) as b:
        box = b.mailbox(keys.meas(T, 1), capacity=8)
        # A ring of one (a robot's measurement) and one on a key expression (its samples'
        # keys are asked for, not taken from the mailbox's).
        one = b.mailbox(keys.meas(T, 1), capacity=1)
        wild = b.mailbox(keys.all_robots(T, keys.Channel.MEAS), capacity=8)
        last = threading.Event()

        def on(_key: str, msg: Message) -> None:
            if isinstance(msg, Measurement) and msg.step == 4:
                last.set()

        b.subscribe(keys.meas(T, 1), on)
        assert a.wait_matching(keys.meas(T, 1), timeout=20)
        a._session.put(keys.meas(T, 1), b"\x00junk")  # rejected and counted, nothing else
        for k in range(5):
            a.publish(keys.meas(T, 1), _meas(k))
        assert last.wait(20)
        got = box.drain()
        # The callback saw step 4; the ring may still be filling from the same sample batch.
        steps = [m.step for _, m in got if isinstance(m, Measurement)]
        deadline = time.monotonic() + 10
        while len(steps) < 5 and time.monotonic() < deadline:
            more = box.drain()
            steps += [m.step for _, m in more if isinstance(m, Measurement)]
        assert steps == [0, 1, 2, 3, 4]
        assert all(k == keys.meas(T, 1) for k, _ in got)
        # Each subscriber decodes the junk on its own: the callback's and the ring of 8 saw it.
        assert sum(b.rejected().values()) >= 2
        newest: list[int] = []
        while (not newest or newest[-1] != 4) and time.monotonic() < deadline:
            drained = one.drain()
            assert len(drained) <= 1
            newest += [m.step for _, m in drained if isinstance(m, Measurement)]
        assert newest and newest[-1] == 4 and newest == sorted(newest)
        wild_steps: list[int] = []
        while len(wild_steps) < 5 and time.monotonic() < deadline:
            drained = wild.drain()
            assert all(k == keys.meas(T, 1) for k, _ in drained)
            wild_steps += [m.step for _, m in drained if isinstance(m, Measurement)]
        assert wild_steps == [0, 1, 2, 3, 4]
        box.close()
