"""Plant models: the dynamics of one robot body, behind one interface (the plant-model seam).

The plant (fdir.plant.dynamics.Plant) owns the team's state, the noise, the saturation of the
commanded point velocity and the fault schedule; a :class:`PlantModel` owns only the body:
how a state moves under a velocity command over one step, and which point of it the brain
sees. Two implementations:

:class:`Integrator`, the paper's (1): the body is the point.

    (1)   dx_i/dt = v_i,   v_i = u_i + phi_i             state x_i in R^n, output y_i = x_i
          x_{k+1} = x_k + dt v_k                         (explicit Euler: exact for constant v)

:class:`Unicycle`, a differential drive (Khepera III defaults, see :class:`UnicycleConfig`):
axle centre (a, b), heading theta, wheel rim speeds w_L, w_R, track L, point offset o.

    (U1)  da/dt = c cos theta,  db/dt = c sin theta,  dtheta/dt = omega
          c = (w_R + w_L) / 2,  omega = (w_R - w_L) / L
    (U2)  y = p = (a + o cos theta, b + o sin theta)     the point the brain sees and commands

Differentiating (U2) along (U1):

    (U3)  dp/dt = M(theta) [c; omega],   M(theta) = [[cos theta, -o sin theta],
                                                      [sin theta,  o cos theta]],  det M = o

so for o > 0 the low-level controller (the robot's own, on the plant side) inverts it
(feedback linearisation) for the commanded point velocity v, with the heading it measures,
theta_hat = theta + e (e: the heading error of the last measurement, carried between
measurements by the robot's odometry):

    (U4)  c* = cos theta_hat v_x + sin theta_hat v_y,   omega* = (-sin theta_hat v_x + cos theta_hat v_y) / o
          w_R* = c* + omega* L / 2,   w_L* = c* - omega* L / 2
    (U5)  both scaled by s = max(1, max(|w_L*|, |w_R*|) / w_max) (the direction of dp/dt is
          kept, its size cut: wheel saturation)

Then the wheel faults act on each wheel (w <- 0 stopped, w <- (1 - a) w, w <- w + b; a wheel
never turns faster than w_max, |w| <= w_max), and (U1) is integrated exactly over each
internal step h (constant wheel speeds: an arc of radius c / omega, or a straight line). The
controller runs at that internal step (``step``), holding the command v for the control
step dt. With e = 0, no saturation and no wheel fault, dp/dt = v exactly in continuous
time: the brain sees the integrator (1); the step-held controller leaves an O(h |v| |omega|)
error, which the plant reports in phi with the rest. The realised velocity the plant reports
(phi = v_real - u) is the chord (p_{k+1} - p_k) / dt.

Only dim = 2 (the plane) is a unicycle. Randomness: a model draws nothing; the plant hands it
``sense_width`` standard normals per robot with each measurement (the unicycle: one, for the
heading) so that the integrator's single draw per measurement is unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Any, Literal, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

LEFT, RIGHT = 0, 1  # wheel columns of the (N, 2) wheel arrays
WHEELS: dict[str, int] = {"left": LEFT, "right": RIGHT}


class PlantModelError(ValueError):
    """A plant model that cannot be built; the message names the parameter."""


# ---- configuration (the scenario's [plant] section) ----------------------------------------


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class IntegratorConfig(_Frozen):
    """``[plant] model = "integrator"``: the paper's (1) (the default)."""

    model: Literal["integrator"] = "integrator"

    def summary(self) -> dict[str, Any]:
        return {"model": "integrator"}


# The Khepera III figures (sources in docs/robots.md):
#   wheel circumference 128.8 mm (K-Team, Khepera III user manual v2.2, section 3.2.1 Speed)
#   -> radius 128.8 / (2 pi) = 20.5 mm; top speed 298 mm/s in speed-regulation mode (333 mm/s
#   open loop, same section); track 88.5 mm (no K-Team figure found: Sim.I.am's Khepera III
#   model, Georgia Tech, and its ROS odometry driver).
KHEPERA_WHEEL_RADIUS = 0.1288 / (2.0 * math.pi)
KHEPERA_TRACK = 0.0885
KHEPERA_WHEEL_SPEED_MAX = 0.298


class UnicycleConfig(_Frozen):
    """``[plant] model = "unicycle"``: a differential drive, Khepera III by default."""

    model: Literal["unicycle"]
    wheel_radius: float = Field(KHEPERA_WHEEL_RADIUS, gt=0, le=1.0,
                                description="wheel radius (m); wheel speeds are at the rim")
    track: float = Field(KHEPERA_TRACK, gt=0, le=5.0,
                         description="distance between the wheels, L (m)")
    wheel_speed_max: float = Field(KHEPERA_WHEEL_SPEED_MAX, gt=0, le=20.0,
                                   description="top wheel speed at the rim, w_max (m/s)")
    offset: float = Field(0.05, gt=0, le=1.0,
                          description="the controlled point, o (m) ahead of the axle")
    step: float = Field(0.002, gt=0, le=0.1,
                        description="internal integration and low-level control step (s)")
    heading_sigma: float = Field(0.01, ge=0, le=1.0,
                                 description="std of the heading measurement (rad)")
    heading_spread: float = Field(0.5, ge=0, le=math.pi,
                                  description="start headings: the path's direction plus a "
                                              "uniform offset up to this (rad)")

    @model_validator(mode="after")
    def _finite(self) -> UnicycleConfig:
        for name, v in self.model_dump().items():
            if isinstance(v, float) and not math.isfinite(v):
                raise ValueError(f"plant.{name} = {v!r}: must be a finite number")
        return self

    @property
    def wheel_rate_max(self) -> float:
        """The top wheel speed in rad/s (w_max / r)."""
        return self.wheel_speed_max / self.wheel_radius

    def rim_speed_bound(self, point_speed: float) -> float:
        """The largest wheel rim speed (U4) asks for a point speed ``point_speed``, over
        every heading: with v at an angle a to the heading, |w| = |v| |cos a| + |v| |sin a|
        L / (2 o), at most |v| sqrt(1 + (L / (2 o))^2)."""
        return point_speed * math.hypot(1.0, self.track / (2.0 * self.offset))

    def summary(self) -> dict[str, Any]:
        return {"model": "unicycle", **self.model_dump(exclude={"model"}),
                "wheel_rate_max": round(self.wheel_rate_max, 6)}


PlantConfig = Annotated[IntegratorConfig | UnicycleConfig, Field(discriminator="model")]


# ---- the seam -------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class WheelFaults:
    """The wheel faults acting over one step, per robot and wheel (N, 2), LEFT, RIGHT:
    the wheel turns at ``stopped ? 0 : gain * command + bias`` (then |w| <= w_max)."""

    gain: FloatArray
    bias: FloatArray
    stopped: BoolArray

    @classmethod
    def none(cls, n: int) -> WheelFaults:
        return cls(np.ones((n, 2)), np.zeros((n, 2)), np.zeros((n, 2), dtype=np.bool_))


@runtime_checkable
class PlantModel(Protocol):
    """One robot body's dynamics, vectorised over the team (rows: robots).

    ``dim``: the output dimension n (what the brain measures and commands); ``n_states``:
    the state size per robot; ``sense_width``: standard normals the model takes per robot
    with each measurement (beyond the output's own noise).
    """

    @property
    def name(self) -> str: ...

    @property
    def dim(self) -> int: ...

    @property
    def n_states(self) -> int: ...

    @property
    def sense_width(self) -> int: ...

    @property
    def wheeled(self) -> bool:
        """Whether the body has wheels (wheel faults apply)."""
        ...

    def initial_state(self, y0: FloatArray, heading0: FloatArray | None) -> FloatArray:
        """The (N, n_states) state whose output is ``y0`` (N, n)."""
        ...

    def output(self, s: FloatArray) -> FloatArray:
        """y = h(s), (N, n): the point the brain sees. May return ``s`` itself (no copy)."""
        ...

    def sense(self, s: FloatArray, z: FloatArray) -> FloatArray:
        """The low-level controller's measurement errors from ``z`` (N, sense_width)
        standard normals (N, sense_width)."""
        ...

    def advance(self, s: FloatArray, v: FloatArray, dt: float, sensed: FloatArray | None,
                wheels: WheelFaults | None) -> FloatArray:
        """Move ``s`` in place over ``dt`` under the commanded point velocity ``v`` (N, n);
        return the realised point velocity (N, n) (the plant's phi is it minus u)."""
        ...

    def heading(self, s: FloatArray) -> FloatArray | None:
        """Each robot's heading (rad), None for a body without one."""
        ...

    def summary(self) -> dict[str, Any]:
        """The model's name and parameters (the run summary's ``plant``)."""
        ...


class Integrator:
    """The paper's (1): the state is the point, x_{k+1} = x_k + dt v_k."""

    name = "integrator"
    sense_width = 0
    wheeled = False

    def __init__(self, dim: int) -> None:
        if isinstance(dim, bool) or not isinstance(dim, int) or dim < 1:
            raise PlantModelError(f"dim = {dim!r}: the integrator needs an integer dim >= 1")
        self.dim = self.n_states = dim

    def initial_state(self, y0: FloatArray, heading0: FloatArray | None) -> FloatArray:
        if heading0 is not None:
            raise PlantModelError("heading0: the integrator has no heading")
        return y0

    def output(self, s: FloatArray) -> FloatArray:
        return s

    def sense(self, s: FloatArray, z: FloatArray) -> FloatArray:
        return z

    def advance(self, s: FloatArray, v: FloatArray, dt: float, sensed: FloatArray | None,
                wheels: WheelFaults | None) -> FloatArray:
        s += dt * v
        return v

    def heading(self, s: FloatArray) -> FloatArray | None:
        return None

    def summary(self) -> dict[str, Any]:
        return {"model": "integrator"}


class Unicycle:
    """A differential drive under feedback linearisation, (U1)-(U5) of the module docstring.

    State rows (a, b, theta): axle centre and heading; output p = (a, b) + o (cos, sin).
    """

    name = "unicycle"
    dim = 2
    n_states = 3
    sense_width = 1
    wheeled = True

    def __init__(self, config: UnicycleConfig) -> None:
        if not isinstance(config, UnicycleConfig):
            raise PlantModelError(f"config must be a UnicycleConfig, got {type(config).__name__}")
        self.config = config
        self._o = config.offset
        self._turn = config.track / (2.0 * config.offset)  # (omega* L / 2) per unit v_perp
        self._l = config.track
        self._w_max = config.wheel_speed_max
        self._sigma = config.heading_sigma
        self._h = config.step

    def substeps(self, dt: float) -> int:
        """Internal steps per control step dt (each at most ``step`` long)."""
        return max(1, math.ceil(dt / self._h - 1e-9))

    def initial_state(self, y0: FloatArray, heading0: FloatArray | None) -> FloatArray:
        y0 = np.asarray(y0, dtype=np.float64)
        if y0.ndim != 2 or y0.shape[1] != 2:
            raise PlantModelError(f"y0 has shape {y0.shape}: the unicycle needs (N, 2)")
        th = np.zeros(len(y0)) if heading0 is None else np.asarray(heading0, dtype=np.float64)
        if th.shape != (len(y0),) or not np.all(np.isfinite(th)):
            raise PlantModelError(f"heading0 = {th.tolist()}: needs {len(y0)} finite angles")
        s = np.empty((len(y0), 3))
        s[:, 0] = y0[:, 0] - self._o * np.cos(th)
        s[:, 1] = y0[:, 1] - self._o * np.sin(th)
        s[:, 2] = th
        return s

    def output(self, s: FloatArray) -> FloatArray:
        th = s[:, 2]
        p = np.empty((len(s), 2))
        p[:, 0] = s[:, 0] + self._o * np.cos(th)
        p[:, 1] = s[:, 1] + self._o * np.sin(th)
        return p

    def sense(self, s: FloatArray, z: FloatArray) -> FloatArray:
        return z * self._sigma

    def wheel_commands(self, theta_hat: float, vx: float, vy: float) -> tuple[float, float]:
        """(U4)-(U5): the rim speeds (left, right) for the point velocity (vx, vy)."""
        c, sn = math.cos(theta_hat), math.sin(theta_hat)
        fwd = c * vx + sn * vy
        turn = (c * vy - sn * vx) * self._turn  # omega* L / 2
        wl, wr = fwd - turn, fwd + turn
        peak = max(abs(wl), abs(wr))
        if peak > self._w_max:
            f = self._w_max / peak
            wl, wr = wl * f, wr * f
        return wl, wr

    def advance(self, s: FloatArray, v: FloatArray, dt: float, sensed: FloatArray | None,
                wheels: WheelFaults | None) -> FloatArray:
        # One robot at a time on Python floats: a team's rows are few, and numpy's per-call
        # cost on arrays of five would be most of the step (8 times slower, measured).
        m = self.substeps(dt)
        h = dt / m
        o, length, w_max = self._o, self._l, self._w_max
        rows = s.tolist()
        vel = v.tolist()
        errs = [0.0] * len(rows) if sensed is None else sensed[:, 0].tolist()
        out = np.empty((len(rows), 2))
        for r, ((a, b, th), (vx, vy), e) in enumerate(zip(rows, vel, errs, strict=True)):
            px, py = a + o * math.cos(th), b + o * math.sin(th)
            if wheels is None:
                g_l = g_r = 1.0
                b_l = b_r = 0.0
                stop_l = stop_r = False
            else:
                g_l, g_r = wheels.gain[r]
                b_l, b_r = wheels.bias[r]
                stop_l, stop_r = wheels.stopped[r]
            for _ in range(m):
                wl, wr = self.wheel_commands(th + e, vx, vy)
                if wheels is not None:
                    wl = 0.0 if stop_l else min(w_max, max(-w_max, g_l * wl + b_l))
                    wr = 0.0 if stop_r else min(w_max, max(-w_max, g_r * wr + b_r))
                c = 0.5 * (wr + wl)
                half = 0.5 * (wr - wl) / length * h
                # Exact over h for constant wheel speeds: the chord of the arc, along the
                # mean heading, is h c sin(dth/2) / (dth/2) long.
                chord = h * c * (math.sin(half) / half if half else 1.0)
                mid = th + half
                a += chord * math.cos(mid)
                b += chord * math.sin(mid)
                th = mid + half
            s[r, 0], s[r, 1], s[r, 2] = a, b, th
            out[r, 0] = (a + o * math.cos(th) - px) / dt
            out[r, 1] = (b + o * math.sin(th) - py) / dt
        return out

    def heading(self, s: FloatArray) -> FloatArray | None:
        return s[:, 2].copy()

    def summary(self) -> dict[str, Any]:
        return self.config.summary()


def make_model(config: IntegratorConfig | UnicycleConfig, dim: int) -> PlantModel:
    """The model a scenario's ``[plant]`` section names, for state dimension ``dim``."""
    if isinstance(config, IntegratorConfig):
        return Integrator(dim)
    if dim != 2:
        raise PlantModelError(f"plant.model = 'unicycle' moves in the plane: dim = {dim}, "
                              "needs dim = 2")
    return Unicycle(config)

