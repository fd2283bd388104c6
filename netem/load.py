"""The team's offered load on each link, against the link's rate.

Robot ``j`` publishes one y_hat per step to its neighbours, so link ``j > i`` is offered

    offered_{j>i} = s_j / dt   bytes/s,

with ``s_j`` the encoded size of ``j``'s y_hat: its members, its estimate rows (``dim``
floats per member), the heartbeats (one float per member) and its neighbours, as
:func:`yhat_bytes` measures on a message of that shape. A link whose ``rate`` is below that
serialises more slowly than messages come: its queue grows by ``(offered - rate) / s_j``
messages a second until it holds ``limit`` messages (netem's queue limit), after about
``limit * s_j / (offered - rate)`` seconds; from then on it delays each message by about
``limit * s_j / rate`` seconds and drops at its tail what it cannot hold (``tail_drops``).
:func:`overloads` names those links, so a run can say so before it starts.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from fdir.netem.config import NetworkConfig
from fdir.netem.wire import encode, trusted_yhat


def yhat_bytes(sender: int, members: Sequence[int], dim: int, links: Sequence[int],
               step: int = 1 << 20) -> int:
    """The encoded size of ``sender``'s y_hat for a team of ``members`` in ``dim``
    dimensions with neighbours ``links``, with no verdicts, at step ``step`` (the sequence
    number and step take more bytes as they grow: the default is a long run's)."""
    n = len(members)
    msg = trusted_yhat(sender, step, step * 0.01, step, tuple(members), np.zeros((n, dim)),
                       (), tuple(float(step) * 0.01 for _ in range(n)), tuple(links))
    return len(encode(msg))


class LinkLoadWarning(UserWarning):
    """A link's rate is below the team's offered load on it (the message names both)."""


@dataclass(frozen=True)
class Overload:
    """Link ``link`` ("j>i") carries ``rate`` bytes/s, the team offers it ``offered``."""

    link: str
    rate: float
    offered: float
    size: int  # bytes per y_hat message
    hz: float  # y_hat messages a second
    limit: int  # the link's queue limit (messages)

    @property
    def fill_s(self) -> float:
        """Seconds until the queue holds ``limit`` messages (from empty)."""
        return self.limit * self.size / (self.offered - self.rate)

    @property
    def full_delay_s(self) -> float:
        """The delay a message waits behind a full queue."""
        return self.limit * self.size / self.rate


def overloads(config: NetworkConfig, ids: Sequence[int], edges: Iterable[tuple[int, int]],
              dim: int, dt: float, steps: int = 1 << 20) -> list[Overload]:
    """Every directed link of the graph ``edges`` whose rate is below its offered load
    (``steps``: the run's length in steps, for the size of the messages' numbers)."""
    nbrs: dict[int, list[int]] = {i: [] for i in ids}
    for a, b in edges:
        nbrs[a].append(b)
        nbrs[b].append(a)
    hz = 1.0 / dt
    sizes: dict[int, int] = {}
    out: list[Overload] = []
    for j in sorted(nbrs):
        for i in sorted(nbrs[j]):
            s = config.settings_for(j, i)
            if s.rate is None or s.down:
                continue
            size = sizes.get(j)
            if size is None:
                size = sizes[j] = yhat_bytes(j, ids, dim, sorted(nbrs[j]), steps)
            if s.rate < size * hz:
                out.append(Overload(f"{j}>{i}", s.rate, size * hz, size, hz, s.limit))
    return out


def _rate_text(bytes_per_s: float) -> str:
    return f"{bytes_per_s * 8 / 1000:.4g} kbit/s ({bytes_per_s:.6g} B/s)"


def describe(found: Sequence[Overload]) -> list[str]:
    """One line per group of links with the same rate and offered load (both named)."""
    groups: dict[tuple[float, float, int], list[Overload]] = {}
    for o in found:
        groups.setdefault((o.rate, o.offered, o.limit), []).append(o)
    lines = []
    for (rate, offered, limit), group in groups.items():
        first = group[0]
        names = ", ".join(o.link for o in group[:8]) + (
            f" and {len(group) - 8} more" if len(group) > 8 else "")
        lines.append(
            f"link{'s' if len(group) > 1 else ''} {names}: rate {_rate_text(rate)} is below "
            f"the team's offered load {_rate_text(offered)} ({first.size} B y_hat messages "
            f"at {first.hz:g} Hz, {offered / rate:.3g}x the rate): the queue fills in about "
            f"{first.fill_s:.3g} s, then holds {limit} messages (limit), delays each by about "
            f"{first.full_delay_s:.3g} s and drops the rest at its tail (tail_drops)")
    return lines


def tail_drop_problem(counters: Mapping[str, Mapping[str, int]],
                      found: Sequence[Overload] = ()) -> str | None:
    """The summary's problem when full queues dropped messages: every such link named, with
    its tail drops, and the rate against the offered load where that explains it (``found``:
    :func:`overloads` of the run's network); None when no queue was ever full."""
    full = [(link, c.get("tail_drops", 0)) for link, c in counters.items()
            if c.get("tail_drops", 0) > 0]
    if not full:
        return None
    why = {o.link: o for o in found}
    names = ", ".join(f"{link} ({n})" for link, n in full[:8]) + (
        f" and {len(full) - 8} more" if len(full) > 8 else "")
    text = (f"{sum(n for _l, n in full)} messages dropped at full link queues (tail_drops) on "
            f"{'link' if len(full) == 1 else 'links'} {names}")
    slow = [why[link] for link, _n in full if link in why]
    if slow:
        o = max(slow, key=lambda o: o.offered / o.rate)
        text += (f": rate {_rate_text(o.rate)} below the offered load {_rate_text(o.offered)}"
                 f" (link {o.link})")
    return text
