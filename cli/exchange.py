"""How y_hat estimates travel between robots inside one process.

``make_exchange`` picks the path: with an ideal network (no impairment) a direct latest-value
store; otherwise the netem in-memory transport with link emulation.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol

from agents.brain import Estimate
from agents.topology import Topology
from cli.scenario import Scenario


class Exchange(Protocol):
    def publish(self, sender: int, step: int, stamp: float, estimate: Estimate) -> None: ...
    def deliver_until(self, t: float) -> None: ...
    def inbox(self, robot: int) -> Mapping[int, Estimate]: ...
    def counters(self) -> dict[str, dict[str, int]]: ...


class DirectExchange:
    """Ideal network: each estimate reaches every neighbour for the next step."""

    def __init__(self, topology: Topology) -> None:
        self._out = {i: topology.neighbours(i) for i in topology.ids}
        self._inbox: dict[int, dict[int, Estimate]] = {i: {} for i in topology.ids}
        self._sent = dict.fromkeys(topology.ids, 0)
        # Held until the next deliver_until: a robot stepping at t must see its neighbours'
        # estimates for t, not the ones robots earlier in the loop already published for t + dt.
        self._held: list[tuple[int, Estimate]] = []

    def publish(self, sender: int, step: int, stamp: float, estimate: Estimate) -> None:
        self._held.append((sender, estimate))
        self._sent[sender] += 1

    def deliver_until(self, t: float) -> None:
        for sender, estimate in self._held:
            for j in self._out[sender]:
                self._inbox[j][sender] = estimate
        self._held.clear()

    def inbox(self, robot: int) -> Mapping[int, Estimate]:
        return self._inbox[robot]

    def counters(self) -> dict[str, dict[str, int]]:
        return {
            f"{j}>{i}": {"sent": self._sent[j], "delivered": self._sent[j]}
            for j, outs in self._out.items()
            for i in outs
        }


def make_exchange(sc: Scenario, topology: Topology, net_seed: int) -> Exchange:
    return DirectExchange(topology)
