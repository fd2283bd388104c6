"""Pure models of one directed link's impairments, with ``tc netem`` semantics.

The link-model seam: :class:`LinkModel` is what the emulator (fdir.netem.emulator) asks about
every message on a link: at entry, when its copies come out (``transmit``); at exit, whether
a copy that comes out is received (``arrives``). Two implementations: :class:`NetemLink`
here (every stage at entry, ``arrives`` always true) and fdir.netem.radio.RadioLink (a
NetemLink, then a radio whose losses follow the distance between the robots).

A :class:`NetemLink` decides, for each message offered to it at time ``t``, the times at which
copies of it come out of the link (none: lost; two: duplicated). It owns its random generator,
seeded from ``(seed, src, dst)`` by :func:`link_rng`, so one link's decisions never depend on
another link's traffic or on the order links are evaluated in. Every message consumes exactly
``DRAWS`` uniforms whatever the settings, so changing, say, the loss rate does not shift the
jitter drawn for later messages.

Order of the stages for one message (as in netem): link down -> loss (Bernoulli, then
Gilbert-Elliott) -> duplication -> queue limit -> rate limit (serialisation + queueing) ->
delay, jitter, reordering (with probability ``reorder`` a message skips the delay, netem's
reading).

The queue limit is netem's ``limit``: the link holds at most ``limit`` messages (1000 by
default, as netem), counting every message it holds, those waiting for the rate limiter and
those waiting out their delay alike. A copy offered while it is full is dropped at the tail
(:attr:`Decision.tail_dropped`), before it takes any of the rate limiter's time. A message
counts as held from its offer until it is delivered: its exit time, or with a ``quantum``
(lockstep, in process: delays are whole steps) the first step at or after it, and a message
due at the very time of an offer is still held then (the runners offer a step's messages
before they deliver that step's). So the count at an offer depends only on the offer times
and the link's draws, never on when the receiver happens to deliver (lockstep and the
in-process runner count the same), and the messages in flight never exceed ``limit``.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass
from typing import Annotated, Literal, Protocol

import numpy as np
from fdir.netem.clock import quantise
from fdir.netem.units import parse_duration, parse_fraction, parse_rate
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field

Seconds = Annotated[float, BeforeValidator(parse_duration), Field(ge=0)]
Probability = Annotated[float, BeforeValidator(parse_fraction), Field(ge=0, le=1)]
Rate = Annotated[float, BeforeValidator(parse_rate), Field(gt=0)]

_HELD_EPS = 1e-9  # a delivery this close to an offer's time counts as due at it
# Per message: loss, GE transition, GE loss, duplicate, reorder, jitter (2: Box-Muller), and the
# duplicate's own jitter (2) and reorder.
DRAWS = 10


class LinkSettings(BaseModel):
    """Impairments of one directed link. Defaults: an ideal link.

    Gilbert-Elliott (netem ``loss gemodel p r 1-h 1-k``): ``ge_p`` = P(good -> bad) per
    message, ``ge_r`` = P(bad -> good), ``ge_bad`` = loss probability in the bad state (1-h),
    ``ge_good`` = loss probability in the good state (1-k). Off while ``ge_p`` is 0. With
    ``ge_bad = 1, ge_good = 0`` the mean burst length is ``1 / ge_r`` and the stationary loss
    ``ge_p / (ge_p + ge_r)``. Bernoulli ``loss`` applies on top, independently.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    delay: Seconds = 0.0
    jitter: Seconds = 0.0
    jitter_dist: Literal["uniform", "normal"] = "uniform"
    loss: Probability = 0.0
    ge_p: Probability = 0.0
    ge_r: Probability = 1.0
    ge_bad: Probability = 1.0
    ge_good: Probability = 0.0
    reorder: Probability = 0.0
    duplicate: Probability = 0.0
    rate: Rate | None = Field(None, description="bytes/s; None: unlimited")
    limit: int = Field(1000, ge=1, description=(
        "messages the link holds at most (netem's limit, in packets): queued for the rate "
        "and delayed ones alike; a message offered beyond it is dropped at the tail"))
    down: bool = False

    @property
    def is_ideal(self) -> bool:
        """True when the link delivers every message at once, exactly once."""
        return (
            self.delay == 0
            and self.jitter == 0
            and self.loss == 0
            and self.ge_p == 0
            and self.duplicate == 0
            and self.rate is None
            and not self.down
        )


IDEAL = LinkSettings()


def link_rng(seed: int, src: int, dst: int) -> np.random.Generator:
    """The generator of link ``src -> dst``; a function of the three numbers only."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, src, dst])))


@dataclass(frozen=True, slots=True)
class Decision:
    """What the link does with one message: the exit times of its copies (empty: lost)."""

    times: tuple[float, ...]
    lost: bool = False
    down: bool = False
    duplicated: bool = False
    reordered: bool = False
    tail_dropped: int = 0  # copies dropped because the link held ``limit`` messages


def _normal(u1: float, u2: float) -> float:
    # Box-Muller from two uniforms, so the draw count per message is fixed.
    return math.sqrt(-2.0 * math.log(1.0 - u1)) * math.cos(2.0 * math.pi * u2)


class LinkModel(Protocol):
    """One directed link, as the emulator sees it (the seam; see the module docstring).

    ``settings``: its netem settings (the emulator replaces them on ``fdir net``);
    ``is_ideal``: every message leaves at once, exactly once, received (no draws: the
    emulator's fast path); ``exit_stage``: ``arrives`` must be asked for every copy.
    """

    settings: LinkSettings

    @property
    def is_ideal(self) -> bool: ...

    @property
    def exit_stage(self) -> bool: ...

    def transmit(self, t: float, size: int) -> Decision:
        """Offer a message of ``size`` bytes at ``t``: the exit times of its copies."""
        ...

    def arrives(self, t: float) -> bool:
        """Whether a copy leaving the link at ``t`` is received (asked only when
        ``exit_stage``)."""
        ...

    def state(self) -> dict[str, float]:
        """What the link is like now, for ``fdir status`` (the radio: distance, loss)."""
        ...


class NetemLink:
    """One directed link: settings (replaceable while running), generator, GE and queue state."""

    exit_stage = False

    def __init__(self, settings: LinkSettings, rng: np.random.Generator,
                 quantum: float | None = None) -> None:
        self.settings = settings
        self._rng = rng
        self._quantum = quantum  # the emulator delivers at the first multiple of it
        self._bad = False  # Gilbert-Elliott state
        self._busy_until = -math.inf  # rate limiter: when the last byte leaves
        self._held: list[float] = []  # exit times of the messages the link holds (a heap)

    def held(self, t: float) -> int:
        """How many messages the link holds at time ``t`` (offered, not delivered before
        ``t``; see the module docstring)."""
        held = self._held
        while held and held[0] < t - _HELD_EPS:
            heapq.heappop(held)
        return len(held)

    def _latency(self, s: LinkSettings, u_reorder: float, u1: float, u2: float) -> tuple[
        float, bool
    ]:
        if s.reorder > 0 and u_reorder < s.reorder:
            return 0.0, True
        if s.jitter == 0:
            return s.delay, False
        if s.jitter_dist == "normal":
            d = s.delay + s.jitter * _normal(u1, u2)
        else:
            d = s.delay + s.jitter * (2.0 * u1 - 1.0)
        return max(d, 0.0), False

    def transmit(self, t: float, size: int) -> Decision:
        """Offer a message of ``size`` bytes at time ``t``; see the module docstring."""
        s = self.settings
        u = self._rng.random(DRAWS).tolist()
        if s.down:
            return Decision((), lost=True, down=True)
        lost = s.loss > 0 and u[0] < s.loss
        if s.ge_p > 0:
            # Transition first, then lose with the new state's probability (netem order).
            self._bad = (u[1] >= s.ge_r) if self._bad else (u[1] < s.ge_p)
            p_loss = s.ge_bad if self._bad else s.ge_good
            lost = lost or u[2] < p_loss
        if lost:
            return Decision((), lost=True)
        copies = 2 if (s.duplicate > 0 and u[3] < s.duplicate) else 1
        times: list[float] = []
        reordered = False
        tail = 0
        for c in range(copies):
            if self.held(t) >= s.limit:
                tail += 1  # its draws are spent all the same: later messages do not shift
                continue
            start = t
            if s.rate is not None:
                start = max(t, self._busy_until) + size / s.rate
                self._busy_until = start
            base = 4 + 3 * c
            d, skipped = self._latency(s, u[base], u[base + 1], u[base + 2])
            reordered = reordered or skipped
            exit_t = start + d
            times.append(exit_t)
            q = self._quantum
            heapq.heappush(self._held, exit_t if q is None else quantise(exit_t, q))
        return Decision(tuple(times), duplicated=copies == 2, reordered=reordered,
                        tail_dropped=tail)

    @property
    def is_ideal(self) -> bool:
        return self.settings.is_ideal

    def arrives(self, t: float) -> bool:
        return True

    def state(self) -> dict[str, float]:
        return {}
