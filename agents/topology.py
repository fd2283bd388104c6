"""Communication graphs (docs/scheme.md §2): undirected, connected, robot ids 1..N.

A robot only ever learns its own neighbour set from a :class:`Topology`; the whole graph is
used by the launcher, the in-process runner and the threshold design (lambda, beta).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray


class TopologyError(ValueError):
    """A graph that cannot be used: unknown name, bad edge, disconnected."""


class TopologyKind(StrEnum):
    RING = "ring"
    LINE = "line"
    STAR = "star"
    COMPLETE = "complete"
    EDGES = "edges"


@dataclass(frozen=True)
class Topology:
    """An undirected graph on robots ``ids`` (sorted), edges as sorted id pairs."""

    ids: tuple[int, ...]
    edges: frozenset[tuple[int, int]]

    def __post_init__(self) -> None:
        known = set(self.ids)
        for a, b in self.edges:
            if a == b:
                raise TopologyError(f"edge ({a}, {b}) is a self-loop")
            if a not in known or b not in known:
                bad = a if a not in known else b
                raise TopologyError(
                    f"edge ({a}, {b}) names robot {bad}, which is not in the team {list(self.ids)}"
                )

    @property
    def n_robots(self) -> int:
        return len(self.ids)

    def neighbours(self, robot: int) -> tuple[int, ...]:
        """N_i: the robots ``robot`` exchanges y_hat with, sorted."""
        if robot not in self.ids:
            raise TopologyError(f"robot {robot} is not in the team {list(self.ids)}")
        out = {b for a, b in self.edges if a == robot} | {a for a, b in self.edges if b == robot}
        return tuple(sorted(out))

    def laplacian(self) -> NDArray[np.float64]:
        """L = D - A in the order of ``ids``."""
        index = {r: k for k, r in enumerate(self.ids)}
        lap = np.zeros((self.n_robots, self.n_robots))
        for a, b in self.edges:
            i, j = index[a], index[b]
            lap[i, j] -= 1.0
            lap[j, i] -= 1.0
            lap[i, i] += 1.0
            lap[j, j] += 1.0
        return lap

    def is_connected(self) -> bool:
        return len(self.components()) <= 1

    def components(self) -> list[tuple[int, ...]]:
        """Connected components, each a sorted tuple of ids."""
        seen: set[int] = set()
        comps: list[tuple[int, ...]] = []
        for start in self.ids:
            if start in seen:
                continue
            stack, comp = [start], set()
            while stack:
                r = stack.pop()
                if r in comp:
                    continue
                comp.add(r)
                stack.extend(n for n in self.neighbours(r) if n not in comp)
            seen |= comp
            comps.append(tuple(sorted(comp)))
        return comps

    def without(self, removed: Iterable[int]) -> Topology:
        """The graph left once ``removed`` robots are excluded (may be disconnected)."""
        gone = set(removed)
        ids = tuple(r for r in self.ids if r not in gone)
        edges = frozenset(e for e in self.edges if e[0] not in gone and e[1] not in gone)
        return Topology(ids, edges)

    def require_connected(self) -> None:
        comps = self.components()
        if len(comps) > 1:
            raise TopologyError(
                "the communication graph must be connected; its components are "
                + ", ".join(str(list(c)) for c in comps)
            )


def _pair(a: int, b: int) -> tuple[int, int]:
    return (a, b) if a < b else (b, a)


def make_topology(
    kind: TopologyKind | str,
    n_robots: int,
    edges: Sequence[Sequence[int]] = (),
    hub: int = 1,
) -> Topology:
    """Build one of the named graphs on robots 1..n_robots; ``hub`` is the star's centre."""
    if n_robots < 3:
        raise TopologyError(f"a team needs at least 3 robots, got {n_robots}")
    try:
        kind = TopologyKind(kind)
    except ValueError:
        names = ", ".join(k.value for k in TopologyKind)
        raise TopologyError(f"unknown topology {kind!r}; choose one of {names}") from None
    ids = tuple(range(1, n_robots + 1))
    pairs: set[tuple[int, int]]
    if kind is TopologyKind.RING:
        pairs = {_pair(i, i % n_robots + 1) for i in ids}
    elif kind is TopologyKind.LINE:
        pairs = {(i, i + 1) for i in ids[:-1]}
    elif kind is TopologyKind.STAR:
        if hub not in ids:
            raise TopologyError(f"star hub {hub} is not in the team {list(ids)}")
        pairs = {_pair(hub, i) for i in ids if i != hub}
    elif kind is TopologyKind.COMPLETE:
        pairs = {(i, j) for i in ids for j in ids if i < j}
    else:
        pairs = set()
        for e in edges:
            if len(e) != 2:
                raise TopologyError(f"an edge is a pair of robot ids, got {list(e)}")
            pairs.add(_pair(int(e[0]), int(e[1])))
        if not pairs:
            raise TopologyError("topology 'edges' needs a non-empty edge list")
    topo = Topology(ids, frozenset(pairs))
    topo.require_connected()
    return topo
