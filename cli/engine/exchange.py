"""How y_hat estimates travel between robots inside one process: the netem in-memory
transport, each robot behind its own receiver-side link emulator, exactly as in the
distributed lockstep run (stamp clock, delays quantised to whole steps, one seeded generator
per link), so an in-process run and a lockstep run over Zenoh make the same decisions.
With a ``[network.radio]`` every emulator goes through one shared radio channel, whose
positions the runner hands over from the plant once a step (:meth:`TransportExchange.
positions`), before that step's deliveries, as the plant process does to each robot process.
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import partial

from fdir.agents.brain import Estimate, EstimateLike
from fdir.agents.topology import Topology
from fdir.cli.scenario.model import Scenario
from fdir.netem import keys
from fdir.netem.clock import Clock
from fdir.netem.emulator import EmulatedTransport
from fdir.netem.radio import RadioChannel
from fdir.netem.transport import MemoryBus, MemoryTransport
from fdir.netem.wire import Message, YHat, trusted_yhat

TEAM = "inprocess"


class Inbox:
    """The newest estimate from each neighbour (a stale, reordered one never replaces it).

    ``newest`` (each sender's newest step) only ever gains senders, in the order they were
    first heard: the recording's sink keeps just its values per step (cli/engine/trace.py).
    """

    __slots__ = ("estimates", "newest", "stale")

    def __init__(self) -> None:
        self.estimates: dict[int, EstimateLike] = {}
        self.newest: dict[int, int] = {}
        self.stale = 0

    def put(self, key: str, msg: Message) -> None:
        if type(msg) is not YHat:
            return
        j = msg.sender
        if msg.step <= self.newest.get(j, -1):
            self.stale += 1
            return
        self.newest[j] = msg.step
        self.estimates[j] = msg  # a YHat is an estimate: it has .members and .y_hat


class TransportExchange:
    """All robots on one :class:`MemoryBus`, one virtual Clock for the run."""

    def __init__(
        self, sc: Scenario, topology: Topology, net_seed: int, *, wire: bool = False
    ) -> None:
        self.bus = MemoryBus()
        self.scheduler = Clock(sc.dt)
        self._pub: dict[int, MemoryTransport] = {}
        self._emu: dict[int, EmulatedTransport] = {}
        self._inbox: dict[int, Inbox] = {}
        self._key = {i: keys.yhat(TEAM, i) for i in topology.ids}
        self._sources: dict[int, set[int]] = {}
        radio = sc.network.radio
        self.radio = None if radio is None else RadioChannel(radio, net_seed, dt=sc.dt)
        for i in topology.ids:
            self._pub[i] = self.bus.transport(wire=wire, name=f"robot{i}")
            emu = EmulatedTransport(
                self.bus.transport(wire=wire, name=f"robot{i}-rx"),
                team=TEAM,
                robot=i,
                scheduler=self.scheduler,
                config=sc.network,
                seed=net_seed,
                quantum=sc.dt,
                clock="stamp",
                listen_commands=False,
                sources=topology.neighbours(i),
                radio=self.radio,
            )
            box = Inbox()
            for j in topology.neighbours(i):
                emu.subscribe(self._key[j], partial(Inbox.put, box))
            self._emu[i] = emu
            self._inbox[i] = box
            self._sources[i] = set(topology.neighbours(i))

    def publish(self, sender: int, step: int, stamp: float, estimate: Estimate) -> None:
        msg = trusted_yhat(sender, step, stamp, step, estimate.members, estimate.y_hat,
                           estimate.verdicts, estimate.heard, estimate.links)
        self._pub[sender].publish(self._key[sender], msg)

    def listen(self, robot: int, neighbours: tuple[int, ...], from_step: int = 0) -> None:
        """Healing: ``robot`` starts receiving the y_hat of the ``neighbours`` it is new to,
        from their messages of step ``from_step`` on (see EmulatedTransport.add_source)."""
        for j in neighbours:
            if j not in self._sources[robot]:
                self._sources[robot].add(j)
                self._emu[robot].add_source(j, from_step)
                self._emu[robot].subscribe(self._key[j], partial(Inbox.put, self._inbox[robot]))

    def deliver_until(self, t: float) -> None:
        self.scheduler.run_until(t)

    def link_states(self) -> dict[str, dict[str, float]]:
        """Each link's state now (the radio's distance and loss), ``"j>i"`` -> fields."""
        out: dict[str, dict[str, float]] = {}
        for emu in self._emu.values():
            out.update(emu.link_states())
        return dict(sorted(out.items()))

    def inbox(self, robot: int) -> Mapping[int, EstimateLike]:
        return self._inbox[robot].estimates

    def used(self, robot: int) -> Mapping[int, int]:
        """The step of each neighbour's estimate in ``robot``'s inbox (what it uses): the
        same mapping for the whole run, updated in place."""
        return self._inbox[robot].newest

    def counters(self) -> dict[str, dict[str, int]]:
        out: dict[str, dict[str, int]] = {}
        for emu in self._emu.values():
            out.update(emu.counters_dict())
        return dict(sorted(out.items()))

    def counter_rows(self) -> list[tuple[str, tuple[int, ...]]]:
        """:meth:`counters` as sorted (link, values) rows, values in
        ``fdir.netem.emulator.LINK_STATS_FIELDS`` order (cheap: no model per link)."""
        rows: list[tuple[str, tuple[int, ...]]] = []
        for emu in self._emu.values():
            rows.extend(emu.counter_rows())
        rows.sort(key=_first)
        return rows

    def close(self) -> None:
        for emu in self._emu.values():
            emu.close()
        for pub in self._pub.values():
            pub.close()


def _first(row: tuple[str, tuple[int, ...]]) -> str:
    return row[0]


def make_exchange(sc: Scenario, topology: Topology, net_seed: int) -> TransportExchange:
    return TransportExchange(sc, topology, net_seed)
