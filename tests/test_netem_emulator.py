"""Emulation over the in-memory transport: reproducible, counted, changeable while running."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable

import numpy as np
import pytest
from fdir.netem import keys
from fdir.netem.clock import Clock, RealtimeClock, quantise
from fdir.netem.config import NetworkConfig, combine, parse_net_spec, partition
from fdir.netem.emulator import LINK_STATS_FIELDS, EmulatedTransport
from fdir.netem.errors import NetSpecError, TransportClosedError
from fdir.netem.links import LinkSettings
from fdir.netem.transport import MemoryBus, keyexpr_matches
from fdir.netem.wire import Measurement, Message, NetCommand, YHat

T = "e"
DT = 0.01


def _yhat(j: int, k: int) -> YHat:
    return YHat(sender=j, seq=k, stamp=k * DT, step=k, members=(1, 2, 3),
                y_hat=np.full((3, 2), float(k)))


def _run(seed: int, wire: bool = False, specs: tuple[str, ...] = (
        "delay=30ms,jitter=20ms,loss=10%,duplicate=5%,reorder=10%", "3>1:ge=0.1/0.3"),
         steps: int = 300, skip: frozenset[int] = frozenset()) -> tuple[
             list[tuple[float, str, int, int]], dict[str, dict[str, int]]]:
    bus = MemoryBus()
    sched = Clock()
    rx = EmulatedTransport(bus.transport(wire=wire), team=T, robot=1, scheduler=sched,
                           config=combine(NetworkConfig(), specs), seed=seed, quantum=DT)
    got: list[tuple[float, str, int, int]] = []

    def on(key: str, msg: Message) -> None:
        assert isinstance(msg, YHat)
        got.append((sched.now(), key, msg.seq, msg.step))

    rx.subscribe(keys.all_robots(T, keys.Channel.YHAT), on)
    tx = bus.transport()
    for k in range(steps):
        sched.run_until(k * DT)
        for j in (1, 2, 3):
            if (j, k) not in {(2, s) for s in skip}:
                tx.publish(keys.yhat(T, j), _yhat(j, k))
    sched.run_until(steps * DT + 1.0)
    counters = rx.counters_dict()
    # The recording's cheap sample (plain tuples) says the same as the models.
    assert {k: dict(zip(LINK_STATS_FIELDS, v, strict=True))
            for k, v in rx.counter_rows()} == counters
    return got, counters


def test_bit_for_bit_reproducible_and_codec_path_identical() -> None:
    a = _run(seed=11)
    assert a == _run(seed=11)
    assert a == _run(seed=11, wire=True)
    assert a != _run(seed=12)


def test_counters_add_up() -> None:
    got, counters = _run(seed=4)
    assert set(counters) == {"2>1", "3>1"}  # own y_hat: no link
    for c in counters.values():
        assert c["sent"] == c["arrived"] == 300 and c["seq_gaps"] == 0
        assert c["delivered"] == c["arrived"] - c["dropped"] + c["duplicated"]
        assert c["in_flight"] == 0 and c["dropped"] > 0
    assert counters["3>1"]["dropped"] > counters["2>1"]["dropped"]  # GE on top of loss
    assert sum(1 for _, k, _, _ in got if k.endswith("/1/yhat")) == 300
    # Whole-step delays: every delivery falls on a step time.
    assert all(abs(t / DT - round(t / DT)) < 1e-6 for t, *_ in got)


def test_transport_losses_are_gaps_not_drops() -> None:
    _, counters = _run(seed=1, specs=(), skip=frozenset({5, 6, 100}))
    c = counters["2>1"]
    assert (c["sent"], c["arrived"], c["seq_gaps"], c["dropped"]) == (300, 297, 3, 0)


def test_ideal_network_delivers_at_once() -> None:
    bus = MemoryBus()
    rx = EmulatedTransport(bus.transport(), team=T, robot=1, scheduler=Clock())
    got: list[int] = []
    rx.subscribe(keys.yhat(T, 2), lambda _k, m: got.append(m.seq))
    bus.transport().publish(keys.yhat(T, 2), _yhat(2, 0))
    assert got == [0]


def test_other_kinds_pass_untouched_and_commands_apply() -> None:
    bus = MemoryBus()
    sched = Clock()
    rx = EmulatedTransport(bus.transport(), team=T, robot=1, scheduler=sched,
                           config=combine(NetworkConfig(), ["down"]))
    seen: list[str] = []
    rx.subscribe(f"fdir/{T}/**", lambda k, _m: seen.append(k))
    tx = bus.transport()
    tx.publish(keys.meas(T, 1), Measurement(step=0, robot=1, x_m=[0.0, 0.0]))
    tx.publish(keys.yhat(T, 2), _yhat(2, 0))
    assert seen == [keys.meas(T, 1)]
    tx.publish(keys.net_cmd(T), NetCommand.from_spec("2>1:up"))
    tx.publish(keys.yhat(T, 2), _yhat(2, 1))
    tx.publish(keys.yhat(T, 3), _yhat(3, 1))
    assert seen[-2:] == [keys.net_cmd(T), keys.yhat(T, 2)]
    assert rx.counters()["2>1"].dropped_down == 1 and rx.counters()["3>1"].dropped_down == 1
    rx.apply(LinkSettings(delay=0.05))
    tx.publish(keys.yhat(T, 3), _yhat(3, 2))
    assert seen[-1] == keys.yhat(T, 2)
    sched.run_until(0.05)
    assert seen[-1] == keys.yhat(T, 3)
    rx.apply({"delay": 0.0}, links=[(3, 1)])
    assert rx.settings_for(3).delay == 0.0 and rx.settings_for(2).delay == 0.05
    rx.close()
    with pytest.raises(TransportClosedError):
        rx.publish(keys.yhat(T, 1), _yhat(1, 0))


def test_lockstep_has_step() -> None:
    bus = MemoryBus()
    rx = EmulatedTransport(bus.transport(), team=T, robot=1, scheduler=Clock(),
                           clock="stamp")
    tx = bus.transport()
    tx.publish(keys.yhat(T, 2), _yhat(2, 3))
    assert rx.has_step(3, [1, 2]) and not rx.has_step(3, [2, 3]) and rx.arrived_step(3) == -1


def test_asyncio_scheduler_and_stream() -> None:
    async def main() -> list[int]:
        bus = MemoryBus()
        sched = RealtimeClock(speed=10.0, timers=True)
        rx = EmulatedTransport(bus.transport(), team=T, robot=1, scheduler=sched,
                               config=combine(NetworkConfig(), ["delay=100ms"]))
        out: list[int] = []
        async with rx.stream(keys.all_robots(T, keys.Channel.YHAT)) as stream:
            for k in range(3):
                bus.transport().publish(keys.yhat(T, 2), _yhat(2, k))
            for _ in range(3):
                _key, msg = await stream.get(timeout=5)
                out.append(msg.seq)
        return out

    assert asyncio.run(main()) == [0, 1, 2]


def test_ideal_link_on_arrival_delivers_at_once_and_counts() -> None:
    """Realtime's common case (arrival clock, ideal link): each y_hat is delivered from the
    arrival itself, in arrival order, and counted (an older one after a newer: out of
    order), the same counters as any other delivery."""
    bus = MemoryBus()
    rx = EmulatedTransport(bus.transport(wire=True), team=T, robot=1, scheduler=Clock(),
                           clock="arrival", sources=[2])
    got: list[int] = []
    rx.subscribe(keys.yhat(T, 2), lambda _k, m: got.append(m.seq))
    tx = bus.transport()
    for k in (0, 1, 3, 2, 4):
        tx.publish(keys.yhat(T, 2), _yhat(2, k))
    assert got == [0, 1, 3, 2, 4]
    c = rx.counters()["2>1"]
    assert (c.sent, c.arrived, c.delivered, c.out_of_order, c.in_flight, c.dropped) == (
        5, 5, 5, 1, 0, 0)


def test_blocking_realtime_clock_still_runs_the_loop() -> None:
    """block=True (a process that owns its loop) sleeps to each tick outside the loop, yet
    what other threads hand the loop, and its timers, still run between ticks; a wait
    longer than BLOCK_MAX_S (a team's start) goes through the loop."""
    from fdir.netem.aio import Waker
    from fdir.netem.clock import BLOCK_MAX_S

    async def main() -> tuple[list[int], list[int], int]:
        loop = asyncio.get_running_loop()
        clock = RealtimeClock(DT, speed=10.0, block=True)
        clock.start(time.time() + 2 * BLOCK_MAX_S)  # a start beyond the cap
        waker = Waker(loop)
        handed: list[int] = []
        timer: list[int] = []
        ran_during_first = False
        loop.call_later(BLOCK_MAX_S, lambda: timer.append(0))  # due before step 0
        for k in range(20):
            # Another thread hands the loop work during the tick's sleep.
            loop.call_soon_threadsafe(handed.append, k)
            await clock.wait_step(k, lambda: True, waker)
            if k == 0:
                ran_during_first = bool(timer)
            assert handed == list(range(k + 1)), "the loop ran what it was handed"
        assert ran_during_first, "a wait beyond BLOCK_MAX_S kept the loop free"
        return handed, timer, clock._count

    handed, timer, count = asyncio.run(main())
    assert handed == list(range(20)) and timer == [0] and count == 20


def test_blocking_lockstep_clock_is_woken_by_the_poke_alone() -> None:
    """Clock(block=True): a lockstep step waits in the kernel and the poke that completes it
    (from another thread, as zenoh's) wakes it with no pass of the loop (Waker.wakeups stays
    0); what other threads hand the loop still runs, and a wait longer than BLOCK_MAX_S
    gives the loop its passes (its timers run)."""
    import threading

    from fdir.netem.aio import Waker
    from fdir.netem.clock import BLOCK_MAX_S

    async def main() -> tuple[int, list[int], list[int]]:
        loop = asyncio.get_running_loop()
        clock = Clock(DT, block=True)
        waker = Waker(loop)
        arrived: set[int] = set()
        handed: list[int] = []
        timer: list[int] = []
        def deliver(k: int) -> None:
            arrived.add(k)
            waker.poke()

        def came(k: int) -> Callable[[], bool]:
            return lambda: k in arrived

        for k in range(20):
            threading.Timer(0.002, deliver, (k,)).start()
            loop.call_soon_threadsafe(handed.append, k)
            await clock.wait_step(k, came(k), waker)
            assert k in arrived
        # A long wait: the loop's timer, due meanwhile, runs.
        loop.call_later(BLOCK_MAX_S / 2, lambda: timer.append(1))
        threading.Timer(3 * BLOCK_MAX_S, deliver, (99,)).start()
        await clock.wait_step(99, came(99), waker)
        await asyncio.sleep(0)
        return waker.wakeups, handed, timer

    wakeups, handed, timer = asyncio.run(main())
    assert wakeups == 0, "a blocked step needs no pass of the loop to wake"
    assert handed == list(range(20)) and timer == [1]
    # And a plain wait that nothing completes returns at its timeout.
    async def alone() -> bool:
        return Waker(asyncio.get_running_loop()).block(lambda: False, 0.01)

    assert asyncio.run(alone()) is False


def test_spec_parsing_and_combining() -> None:
    cfg = combine(NetworkConfig(), ["delay=50ms,jitter=10ms,loss=10%", "1-2:down",
                                    "1>2:loss=5%", "ge=0.01/0.2/0.9/0.01", "rate=100kbit",
                                    "reorder=25%,duplicate=1%,jitter_dist=normal"])
    s12, s21, s31 = cfg.settings_for(1, 2), cfg.settings_for(2, 1), cfg.settings_for(3, 1)
    assert s12.down and s21.down and not s31.down
    assert (s12.loss, s21.loss, s31.loss) == (0.05, 0.1, 0.1)
    assert s31.delay == 0.05 and s31.rate == 12_500 and s31.ge_bad == 0.9
    assert s31.jitter_dist == "normal" and s31.reorder == 0.25
    assert combine(cfg, ["delay=0"]).settings_for(1, 2).delay == 0
    assert combine(cfg, ["reset"]).is_ideal
    assert parse_net_spec("ge_p=1%,ge_r=20%,ge_h=0.1").changes == {
        "ge_p": 0.01, "ge_r": 0.2, "ge_bad": pytest.approx(0.9)}
    assert NetworkConfig().is_ideal
    toml_like = {"default": {"delay": "100ms", "jitter": 0.01, "loss": "20%"},
                 "links": [{"link": "1-2", "down": True}]}
    cfg2 = NetworkConfig.model_validate(toml_like)
    assert cfg2.settings_for(2, 1).down and cfg2.settings_for(2, 3).delay == 0.1
    assert partition([1, 2], [3]) == ("1-3", "2-3")


@pytest.mark.parametrize("bad", ["delay=5x", "1=2:down", "foo=1", "loss=120%", "1>2:",
                                 "ge=1/2/3/4/5", "1>1:down", "rate=-3kbit", "down=maybe", ""])
def test_bad_specs_name_the_bad_part(bad: str) -> None:
    with pytest.raises(NetSpecError, match=r"--net|link"):
        parse_net_spec(bad)


def test_keys_and_matching() -> None:
    assert keys.yhat("a", 3) == "fdir/a/robot/3/yhat"
    assert keys.robot_id(keys.meas("a", 12)) == 12 and keys.robot_id(keys.truth("a")) is None
    assert keys.robot_id(keys.alive("a", "robot", 4)) == 4
    assert keyexpr_matches("fdir/a/**", "fdir/a/robot/1/yhat")
    assert keyexpr_matches("fdir/*/robot/*/yhat", "fdir/a/robot/1/yhat")
    assert not keyexpr_matches("fdir/a/robot/*/yhat", "fdir/b/robot/1/yhat")
    assert not keyexpr_matches("fdir/a/*", "fdir/a/robot/1")
    assert quantise(0.1 + 0.03, 0.01) == pytest.approx(0.13)
    with pytest.raises(ValueError):
        keys.yhat("a/b", 1)
