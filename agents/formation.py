"""Task references (docs/scheme.md §4): the desired centroid path sigma_{1,d}(t) and the formation.

Because J = [J_1; J_2] of (10)-(12) is square and invertible, J^{-1} sigma_d is simply the
vector of desired positions x_d (centroid plus each member's polygon offset), and (13)
reduces exactly to ``u_hat = x_d_dot + k_c (x_d - x_hat)`` (J^{-1} J = I). The brain uses
that form; ``tests/test_brain_controller.py`` checks it against the literal J^+ expression.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

Vec = tuple[float, ...]


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class CirclePath(_Frozen):
    """A circle of ``radius`` about ``center`` in the first two axes, one lap per ``period_s``."""

    kind: Literal["circle"] = "circle"
    center: Vec = (0.0, 0.0)
    radius: float = Field(1.0, gt=0)
    period_s: float = Field(60.0, gt=0)


class Figure8Path(_Frozen):
    """A Lissajous figure eight (closed, smooth): x = a sin(wt), y = b sin(2wt) / 2."""

    kind: Literal["figure8"] = "figure8"
    center: Vec = (0.0, 0.0)
    a: float = Field(1.5, gt=0)
    b: float = Field(1.0, gt=0)
    period_s: float = Field(60.0, gt=0)


class SinePath(_Frozen):
    """An open path: ``start + velocity t`` plus a sideways sine of ``amplitude`` (first two axes)."""

    kind: Literal["sine"] = "sine"
    start: Vec = (0.0, 0.0)
    velocity: Vec = (0.05, 0.0)
    amplitude: float = 0.5
    period_s: float = Field(80.0, gt=0)


class HoldPath(_Frozen):
    """A fixed centroid."""

    kind: Literal["hold"] = "hold"
    center: Vec = (0.0, 0.0)


PathSpec = Annotated[CirclePath | Figure8Path | SinePath | HoldPath, Field(discriminator="kind")]


def _embed(v: Vec, dim: int) -> NDArray[np.float64]:
    out = np.zeros(dim)
    k = min(dim, len(v))
    out[:k] = v[:k]
    return out


class CentroidPath:
    """sigma_{1,d}(t) and its time derivative, evaluated in closed form (no state)."""

    def __init__(self, spec: CirclePath | Figure8Path | SinePath | HoldPath, dim: int) -> None:
        self.spec = spec
        self.dim = dim
        origin = spec.start if isinstance(spec, SinePath) else spec.center
        self._base = _embed(origin, dim)
        if isinstance(spec, SinePath):
            self._vel = _embed(spec.velocity, dim)
            speed = float(np.linalg.norm(self._vel[:2]))
            # Sideways direction: the velocity turned by +90 degrees in the first two axes.
            perp = np.zeros(dim)
            if dim >= 2 and speed > 0:
                perp[0], perp[1] = -self._vel[1] / speed, self._vel[0] / speed
            self._perp = perp
            self._vel_list: list[float] = self._vel.tolist()
            self._perp_list: list[float] = perp.tolist()

        self._last_t = math.nan
        self._last: tuple[NDArray[np.float64], NDArray[np.float64]] = (self._base, self._base)
        # The circle's per-step arithmetic on Python floats (the same IEEE operations, in the
        # same order, as on numpy's float64 elements; no numpy call per element).
        self._w = 2 * math.pi / spec.period_s if not isinstance(spec, HoldPath) else 0.0
        self._base_list: list[float] = self._base.tolist()

    def __call__(self, t: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(sigma_1d(t), d sigma_1d/dt (t)); the arrays returned must not be modified.

        The last value is memoised: the robots of one process share one path and ask for
        the same t in turn.
        """
        if t == self._last_t:
            return self._last
        out = self._evaluate(t)
        self._last_t, self._last = t, out
        return out

    def _evaluate(self, t: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        p, v = self._floats(t)
        return np.array(p), np.array(v)

    def block(self, ts: list[float]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(sigma_1d, its derivative) at each of ``ts``, as (len(ts), dim) arrays: the same
        values as one call per time (in-process runs ask for a block of steps at once)."""
        rows = [self._floats(t) for t in ts]
        return np.array([p for p, _ in rows]), np.array([v for _, v in rows])

    def _floats(self, t: float) -> tuple[list[float], list[float]]:
        # Every path on Python floats: the same IEEE operations, in the same order, as the
        # numpy expressions in the comments (so the same bits), without a numpy call per
        # operation (about 5,000 instructions each; this runs once a step).
        s = self.spec
        b = self._base_list
        dim = self.dim
        if isinstance(s, CirclePath):
            w = self._w
            c, sn = math.cos(w * t), math.sin(w * t)
            rad = s.radius
            if dim == 2:
                return [b[0] + rad * c, b[1] + rad * sn], [-rad * w * sn, rad * w * c]
            p = b.copy()
            v = [0.0] * dim
            p[0] += rad * c
            v[0] = -rad * w * sn
            if dim >= 2:
                p[1] += rad * sn
                v[1] = rad * w * c
            return p, v
        if isinstance(s, SinePath):
            # pos = base + (vel t + perp (amplitude sin(w t))),
            # vel' = vel + perp (amplitude w cos(w t))
            w = 2 * math.pi / s.period_s
            a = s.amplitude * math.sin(w * t)
            aw = s.amplitude * w * math.cos(w * t)
            vl, pl = self._vel_list, self._perp_list
            return ([bc + (vc * t + pc * a) for bc, vc, pc in zip(b, vl, pl, strict=True)],
                    [vc + pc * aw for vc, pc in zip(vl, pl, strict=True)])
        p = b.copy()
        v = [0.0] * dim
        if isinstance(s, Figure8Path):
            w = 2 * math.pi / s.period_s
            p[0] += s.a * math.sin(w * t)
            v[0] = s.a * w * math.cos(w * t)
            if dim >= 2:
                p[1] += 0.5 * s.b * math.sin(2 * w * t)
                v[1] = s.b * w * math.cos(2 * w * t)
        return p, v


class Formation(_Frozen):
    """A regular polygon about the centroid, vertices in member order (sorted ids).

    Give ``side`` (the paper's simulation: 0.42 m) or ``radius`` (circumradius). In one
    dimension the members sit on a line ``side`` apart; beyond two dimensions the polygon
    lies in the first two axes.
    """

    shape: Literal["polygon"] = "polygon"
    side: float | None = Field(None, gt=0)
    radius: float | None = Field(None, gt=0)
    phase_deg: float = 90.0

    def circumradius(self, m: int) -> float:
        if self.radius is not None:
            return self.radius
        side = 0.42 if self.side is None else self.side
        return side / (2 * math.sin(math.pi / m)) if m >= 2 else 0.0

    def offsets(self, m: int, dim: int) -> NDArray[np.float64]:
        """(m, dim) offsets of a regular m-gon, zero mean (so J_1 x_d is the centroid)."""
        out = np.zeros((m, dim))
        if m <= 1:
            return out
        if dim == 1:
            spacing = self.side if self.side is not None else 2 * self.circumradius(m) / (m - 1)
            out[:, 0] = (np.arange(m) - (m - 1) / 2) * spacing
            return out
        r = self.circumradius(m)
        ang = math.radians(self.phase_deg) + 2 * math.pi * np.arange(m) / m
        out[:, 0] = r * np.cos(ang)
        out[:, 1] = r * np.sin(ang)
        out -= out.mean(axis=0)  # exact zero mean despite rounding
        return out


class Reference:
    """The feed-forward part of (13) for a member list: ``k_c x_d(t) + x_d_dot(t)``.

    With it, (13) is ``u_hat = ff - k_c x_hat``. A pure function of (t, members), memoised
    per member list for the last t: the brains of one process share one Reference.
    """

    def __init__(self, path: CentroidPath, formation: Formation, k_c: float) -> None:
        self.path = path
        self.formation = formation
        self.k_c = k_c
        self._offsets: dict[tuple[int, ...], NDArray[np.float64]] = {}
        self._last: dict[tuple[int, ...], tuple[float, NDArray[np.float64]]] = {}

    def offsets(self, members: tuple[int, ...]) -> NDArray[np.float64]:
        off = self._offsets.get(members)
        if off is None:
            off = self.formation.offsets(len(members), self.path.dim)
            off.setflags(write=False)
            self._offsets[members] = off
        return off

    def feedforward(self, t: float, members: tuple[int, ...]) -> NDArray[np.float64]:
        """k_c (sigma_1d(t) + offsets) + d sigma_1d/dt, one row per member (read-only)."""
        last = self._last.get(members)
        if last is not None and last[0] == t:
            return last[1]
        c, cd = self.path(t)
        off = self._offsets.get(members)
        if off is None:
            off = self.offsets(members)
        ff = self.k_c * (off + c) + cd
        ff.setflags(write=False)
        self._last[members] = (t, ff)
        return ff

    def feedforward_block(self, ts: list[float], members: tuple[int, ...]
                          ) -> NDArray[np.float64]:
        """:meth:`feedforward` at each of ``ts``, as one (len(ts), members, dim) array (the
        same values: the same operations element by element, broadcast)."""
        c, cd = self.path.block(ts)
        off = self.offsets(members)
        ff = self.k_c * (off[None, :, :] + c[:, None, :]) + cd[:, None, :]
        ff.setflags(write=False)
        return ff
