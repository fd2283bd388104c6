"""A radio whose losses follow the distance between the robots (the link model's second kind).

``[network.radio] model = "log_distance"``. The packet error rate of a frame from robot j to
robot i, at distance d = ||x_i - x_j|| (the true positions, which only the plant knows: it
hands them to the link emulators, never to a brain), is a logistic function of the path-loss
margin over the 50 % point:

    (R1)  m_ij = 10 eta log10(d / R) + S_ij                       (dB)
    (R2)  PER_ij = 1 / (1 + exp(-m_ij / w))

with R = ``range`` (the distance at which PER = 1/2 without shadowing), eta = ``exponent``
(the path-loss exponent of the log-distance model: received power falls 10 eta dB a decade),
w = ``width`` (dB: PER goes from 12 % to 88 % over m = -2w ... 2w) and S_ij the shadowing, in
dB. d is floored at :data:`MIN_DISTANCE` (log10 of 0).

Shadowing (``shadowing`` = sigma in dB, ``decorrelation`` = d_c in m). The link {a, b}
(a < b: both directions share it, the channel is reciprocal) has its own zero-mean random
field over the pair's positions q = (x_a, x_b) in R^{2n}, with Gudmundson's exponential
correlation over the distance its two ends have moved:

    (R3)  E[S(q) S(q')] = sigma^2 exp(-||q - q'|| / d_c)

realised by random Fourier features: S(q) = sigma sqrt(2/M) sum_m cos(Omega_m . q + phi_m),
M = :data:`FEATURES`, phi_m uniform on [0, 2 pi), Omega_m multivariate Cauchy of scale
1/d_c (its characteristic function is exactly exp(-||.||/d_c), so (R3) holds for every M;
the marginal of S is a sum of M cosines, normal to within the central limit at M = 64). The
features are drawn from a generator seeded by (seed, a, b): S is a pure function of the seed
and the positions, so every process that knows the positions computes the same loss, in
process and in lockstep alike, and nothing depends on the order of evaluation.

A frame's fate: the link's netem stages first (fdir.netem.links), then, as it leaves the
link at time t, the radio: received with probability 1 - PER_ij at the positions of t
(:class:`RadioLink`), one uniform of the link's own radio generator per frame, so the netem
draws are the same with and without the radio. "The positions of t": those of step
round(t / dt) when the channel knows its step dt (in process and in lockstep, where a frame
may be run a step after it was due: its verdict does not depend on that), else the newest.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterable
from typing import Literal

import numpy as np
from fdir.netem.links import Decision, LinkSettings, NetemLink
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

FloatArray = NDArray[np.float64]

FEATURES = 64  # random Fourier features per link's shadowing field
MIN_DISTANCE = 1e-3  # m: d below this counts as this (log10 d is finite)
_RADIO_TAG = 0x5AD10  # keeps the radio's generators apart from the links' netem ones


class RadioConfig(BaseModel):
    """``[network.radio]``: the log-distance radio, (R1)-(R3) of the module docstring."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    model: Literal["log_distance"] = "log_distance"
    range: float = Field(gt=0, le=1e6, description="R (m): PER = 50 % here, no shadowing")
    exponent: float = Field(2.0, gt=0, le=10.0, description="eta, the path-loss exponent")
    width: float = Field(2.0, gt=0, le=100.0, description="w (dB), the logistic's width")
    shadowing: float = Field(0.0, ge=0, le=50.0, description="sigma of S (dB)")
    decorrelation: float = Field(1.0, gt=0, le=1e6,
                                 description="d_c (m): S decorrelates over this movement")

    @model_validator(mode="after")
    def _finite(self) -> RadioConfig:
        for name in ("range", "exponent", "width", "shadowing", "decorrelation"):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise ValueError(f"network.radio.{name} = {v!r}: must be a finite number")
        return self

    def per(self, d: float, s: float = 0.0) -> float:
        """(R1)-(R2): the packet error rate at distance ``d`` (m) with shadowing ``s`` (dB)."""
        m = 10.0 * self.exponent * math.log10(max(d, MIN_DISTANCE) / self.range) + s
        z = -m / self.width
        if z > 700.0:  # exp overflows: PER is 0 to double precision
            return 0.0
        return 1.0 / (1.0 + math.exp(z))

    def distance_for(self, per: float) -> float:
        """The distance (m) at which PER = ``per`` without shadowing (R2 inverted)."""
        if not 0.0 < per < 1.0:
            raise ValueError(f"per = {per!r}: must be in (0, 1)")
        m = self.width * math.log(per / (1.0 - per))
        return float(self.range * 10.0 ** (m / (10.0 * self.exponent)))


def radio_rng(seed: int, src: int, dst: int) -> np.random.Generator:
    """The generator of link ``src -> dst``'s radio draws (one uniform per frame)."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(
        [seed, src, dst, _RADIO_TAG])))


class Shadowing:
    """The shadowing field S of one link {a, b} (R3): a fixed function of q = (x_a, x_b)."""

    def __init__(self, config: RadioConfig, seed: int, a: int, b: int, dim: int) -> None:
        lo, hi = min(a, b), max(a, b)
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence(
            [seed, lo, hi, _RADIO_TAG, 1])))
        z = rng.standard_normal((FEATURES, 2 * dim))
        g = rng.standard_normal(FEATURES)
        # Multivariate Cauchy: a normal vector over |a normal|, scaled by 1 / d_c.
        self._omega: FloatArray = z / (np.abs(g)[:, None] * config.decorrelation)
        self._phase: FloatArray = rng.uniform(0.0, 2.0 * math.pi, FEATURES)
        self._scale = config.shadowing * math.sqrt(2.0 / FEATURES)

    def __call__(self, q: FloatArray) -> float:
        """S(q) in dB, q = (x_a, x_b) with a < b."""
        v = self._omega @ q
        v += self._phase
        np.cos(v, out=v)
        return self._scale * float(v.sum())


class Positions:
    """The true positions the plant hands to the link emulators (never to a brain), by the
    step they are of (the last :data:`KEEP` steps). ``update`` is called once a step (in
    process: from the plant itself; a robot process: from the plant's positions message),
    before that step's deliveries."""

    KEEP = 256

    def __init__(self) -> None:
        self.step = -1
        self._rows: dict[int, list[float]] = {}
        self._by_step: dict[int, dict[int, list[float]]] = {}
        self._lock = threading.Lock()

    def update(self, step: int, ids: Iterable[int], x: ArrayLike) -> None:
        rows = dict(zip(ids, np.asarray(x, dtype=np.float64).tolist(), strict=True))
        with self._lock:
            self._by_step[step] = rows
            self._by_step.pop(step - self.KEEP, None)
            if step >= self.step:
                self._rows, self.step = rows, step

    def at(self, step: int | None) -> tuple[int, dict[int, list[float]]]:
        """The positions of ``step`` (the newest when None or not held) and their step."""
        if step is not None:
            rows = self._by_step.get(step)
            if rows is not None:
                return step, rows
        return self.step, self._rows

    def of(self, robot: int) -> list[float] | None:
        """Robot ``robot``'s newest position (a list of n floats), None if not handed over."""
        return self._rows.get(robot)


class RadioChannel:
    """The team's radio as one process sees it: the config, the seed, the positions it was
    handed, and each link's shadowing field. Losses are cached per positions update and
    shared by both directions of a link."""

    def __init__(self, config: RadioConfig, seed: int, positions: Positions | None = None,
                 dt: float | None = None) -> None:
        self.config = config
        self.seed = seed
        self.positions = positions if positions is not None else Positions()
        self.dt = dt  # the step of the positions' steps (None: always the newest)
        self._fields: dict[tuple[int, int], Shadowing] = {}
        self._cache: dict[tuple[int, int], tuple[int, float, float]] = {}

    def _field(self, a: int, b: int, dim: int) -> Shadowing:
        f = self._fields.get((a, b))
        if f is None:
            f = self._fields[(a, b)] = Shadowing(self.config, self.seed, a, b, dim)
        return f

    def state(self, src: int, dst: int, t: float | None = None) -> tuple[float, float] | None:
        """(distance in m, PER) of link ``src -> dst`` at the positions of time ``t`` (see
        the module docstring; None: the newest); None before the first positions (or for a
        robot they do not hold)."""
        a, b = (src, dst) if src < dst else (dst, src)
        want = None if t is None or self.dt is None else round(t / self.dt)
        step, rows = self.positions.at(want)
        hit = self._cache.get((a, b))
        if hit is not None and hit[0] == step:
            return hit[1], hit[2]
        xa, xb = rows.get(a), rows.get(b)
        if xa is None or xb is None:
            return None
        d = math.dist(xa, xb)
        s = 0.0
        if self.config.shadowing:
            s = self._field(a, b, len(xa))(np.array(xa + xb))
        per = self.config.per(d, s)
        self._cache[(a, b)] = (step, d, per)
        return d, per


class RadioLink:
    """A link through the radio: the netem stages of ``inner`` (fdir.netem.links), then the
    radio at the exit (:meth:`arrives`). Implements fdir.netem.links.LinkModel."""

    exit_stage = True

    def __init__(self, inner: NetemLink, channel: RadioChannel, src: int, dst: int,
                 rng: np.random.Generator) -> None:
        self.inner = inner
        self.channel = channel
        self.src, self.dst = src, dst
        self._rng = rng

    @property
    def settings(self) -> LinkSettings:
        return self.inner.settings

    @settings.setter
    def settings(self, value: LinkSettings) -> None:
        self.inner.settings = value

    @property
    def is_ideal(self) -> bool:
        return False  # the exit stage draws for every frame

    def transmit(self, t: float, size: int) -> Decision:
        return self.inner.transmit(t, size)

    def arrives(self, t: float) -> bool:
        """The radio's verdict on a frame leaving the link at ``t``: one uniform, received
        when it is at least PER at the current positions (all received before any)."""
        u = float(self._rng.random())
        st = self.channel.state(self.src, self.dst, t)
        return st is None or u >= st[1]

    def state(self) -> dict[str, float]:
        st = self.channel.state(self.src, self.dst)
        if st is None:
            return {}
        return {"distance": st[0], "loss": st[1]}
