"""The plant: the true robot states, integrated with the faults acting on them (docs/scheme.md §1).

    (1)  dx_i/dt = u_i + phi_i        integrated by explicit Euler at the caller's step:
                                      x_{k+1} = x_k + dt v_k,  v_k = u_k + phi_k
    (3)  x_{i,m} = x_i + eta_i        eta_i ~ Normal(0, sigma) per component, uncorrelated

That is the default body, the :class:`~fdir.plant.models.Integrator`; the body is a
:class:`~fdir.plant.models.PlantModel` (the seam: fdir.plant.models also has the
:class:`~fdir.plant.models.Unicycle`, whose output x_i is a point ahead of its axle). The
plant itself is the same for every body: it turns the commanded input into the velocity v_i
the body is driven with, and the body moves (``advance``) and reports the velocity it really
had, so phi_i = v_real - u_i.

Only the plant knows x; robots see ``measure``. The fault formulas are in plant/faults.py.
Optional actuator saturation: the commanded input is first clipped to
||u_i|| <= speed_limit, then the faults act on it (so phi_i = v_i - u_i includes the clipping,
and an additive fault larger than the limit can no longer be cancelled by the input). Wheel
faults (a wheeled body only) act inside the body, on its wheel speeds.

Randomness: exactly one ``rng.standard_normal((N, n))`` draw per ``measure`` call, whatever
faults exist, so runs with one seed are identical and adding a fault does not shift the noise
(a body with ``sense_width`` w > 0, the unicycle's heading, draws (N, n + w) instead).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from fdir.plant.faults import WHEEL_KINDS, FaultError, FaultKind, FaultSpec, check_fault
from fdir.plant.models import WHEELS, Integrator, PlantModel, PlantModelError, WheelFaults
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


class PlantError(ValueError):
    """A plant that cannot be built or stepped; the message names the bad argument."""


@dataclass(eq=False)
class _Active:
    """A fault as the plant runs it: its row, its time window, its vectors as arrays."""

    spec: FaultSpec
    seq: int
    row: int
    t_start: float
    t_end: float
    value: FloatArray | None
    rate: FloatArray | None
    frozen: FloatArray | None = None  # stuck: the input held since t_start

    @property
    def sort_key(self) -> tuple[float, int]:
        return (self.t_start, self.seq)


class Plant:
    """N robots of dimension n following (1), measured through (3).

    ``ids`` are the robot ids (rows of every array are in this order); ``x0`` the initial
    outputs (N, n); ``noise_sigma`` the std of eta per component; ``rng`` the Generator all
    noise comes from; ``faults`` the scheduled faults; ``speed_limit`` the actuator saturation
    (None: none); ``model`` the body (default: the integrator (1) of dimension n);
    ``heading0`` the start headings of a body that has one. Everything is validated here;
    errors name the bad argument.
    """

    def __init__(
        self,
        ids: tuple[int, ...],
        x0: ArrayLike,
        noise_sigma: float,
        rng: np.random.Generator,
        faults: Sequence[FaultSpec] = (),
        speed_limit: float | None = None,
        model: PlantModel | None = None,
        heading0: ArrayLike | None = None,
    ) -> None:
        ids = tuple(ids)
        if not ids:
            raise PlantError("ids = (): the team needs at least one robot")
        for r in ids:
            if isinstance(r, bool) or not isinstance(r, int | np.integer) or r < 1:
                raise PlantError(f"ids = {ids}: robot id {r!r} is not an integer >= 1")
        if len(set(ids)) != len(ids):
            raise PlantError(f"ids = {ids}: robot ids must be distinct")
        try:
            x = np.array(x0, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise PlantError(f"x0 is not a numeric array: {exc}") from None
        if x.ndim == 1 and len(ids) == 1:
            x = x.reshape(1, -1)
        if x.ndim != 2 or x.shape[0] != len(ids) or x.shape[1] < 1:
            raise PlantError(
                f"x0 has shape {x.shape}: needs ({len(ids)}, n) with n >= 1, one row per robot"
            )
        if not np.all(np.isfinite(x)):
            raise PlantError(f"x0 = {x.tolist()} must be finite")
        if not (isinstance(noise_sigma, int | float) and math.isfinite(noise_sigma)):
            raise PlantError(f"noise_sigma = {noise_sigma!r} must be a finite number")
        if noise_sigma < 0:
            raise PlantError(f"noise_sigma = {noise_sigma} must be >= 0")
        if not isinstance(rng, np.random.Generator):
            raise PlantError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        if speed_limit is not None and not (
            isinstance(speed_limit, int | float) and math.isfinite(speed_limit) and speed_limit > 0
        ):
            raise PlantError(f"speed_limit = {speed_limit!r} must be a finite number > 0 or None")
        if model is None:
            model = Integrator(x.shape[1])
        if not isinstance(model, PlantModel):
            raise PlantError(f"model must be a PlantModel, got {type(model).__name__}")
        if model.dim != x.shape[1]:
            raise PlantError(f"x0 has n = {x.shape[1]} columns: the {model.name} model "
                             f"needs n = {model.dim}")
        try:
            state = model.initial_state(
                x, None if heading0 is None else np.asarray(heading0, dtype=np.float64))
        except PlantModelError as exc:
            raise PlantError(str(exc)) from None

        self._ids = tuple(int(r) for r in ids)
        self._row = {r: k for k, r in enumerate(self._ids)}
        self._shape: tuple[int, int] = (x.shape[0], x.shape[1])
        self._model = model
        self._plain = isinstance(model, Integrator)  # the state is the output: no copy, no h
        self._s: FloatArray = state
        self._sensed: FloatArray | None = None  # the body's own measurement errors (sense)
        self._wheels: WheelFaults | None = None
        self._phi: FloatArray = np.zeros(self._shape)
        self._u_last: FloatArray = np.zeros(self._shape)  # last (clipped) command, for stuck
        self._sigma = float(noise_sigma)
        self._rng = rng
        self._limit = None if speed_limit is None else float(speed_limit)
        self._sqrt_n = math.sqrt(self._shape[1])
        self._faults: list[_Active] = []
        self._seq = 0
        # Active faults are cached for the window [_valid_from, _valid_until) in which the set
        # cannot change; outside it (or after inject/clear) they are recomputed.
        self._valid_from = math.inf
        self._valid_until = -math.inf
        self._motion: list[_Active] = []
        self._sensor: list[_Active] = []
        for k, f in enumerate(faults):
            try:
                self.inject(f)
            except FaultError as exc:
                raise FaultError(f"faults[{k}]: {exc}") from None

    # ---- read-only views -------------------------------------------------------------------

    @property
    def ids(self) -> tuple[int, ...]:
        return self._ids

    @property
    def dim(self) -> int:
        """n, the state dimension of each robot."""
        return self._shape[1]

    @property
    def x(self) -> FloatArray:
        """A copy of the true outputs (N, n): the points the robots measure and steer."""
        y = self._model.output(self._s)
        return y.copy() if y is self._s else y

    @property
    def model(self) -> PlantModel:
        return self._model

    @property
    def state(self) -> FloatArray:
        """A copy of the body states (N, model.n_states) (the integrator's: ``x``)."""
        return self._s.copy()

    @property
    def heading(self) -> FloatArray | None:
        """Each robot's true heading (rad), None for a body without one."""
        return self._model.heading(self._s)

    @property
    def phi(self) -> FloatArray:
        """The fault actually applied at the last step, phi = v - u_commanded (N, n)."""
        return self._phi.copy()

    @property
    def noise_sigma(self) -> float:
        return self._sigma

    @property
    def speed_limit(self) -> float | None:
        return self._limit

    @property
    def faults(self) -> tuple[FaultSpec, ...]:
        """Every fault injected so far, in start order (t_end set by ``clear`` if it was)."""
        return tuple(a.spec for a in self._faults)

    def row(self, robot: int) -> int:
        """The 0-based row of ``robot`` in every array."""
        try:
            return self._row[robot]
        except KeyError:
            raise PlantError(f"robot {robot} is not in the plant {list(self._ids)}") from None

    # ---- faults ------------------------------------------------------------------------------

    def inject(self, fault: FaultSpec) -> None:
        """Schedule ``fault`` (live or up front); it composes after earlier-starting ones.

        A fault whose t_start has already passed acts from the next step; a stuck one then
        holds the input of the last step taken.
        """
        check_fault(fault, self.dim)
        if fault.kind in WHEEL_KINDS and not self._model.wheeled:
            raise FaultError(f"fault {fault.label}: {fault.kind.value} acts on a wheel, and "
                             f"the {self._model.name} plant has none ([plant] model = "
                             "'unicycle' has)")
        if fault.robot not in self._row:
            raise FaultError(
                f"fault {fault.label}: robot = {fault.robot} is not in the plant {list(self._ids)}"
            )
        value = None if fault.value is None else np.array(fault.value, dtype=np.float64)
        rate = None if fault.rate is None else np.array(fault.rate, dtype=np.float64)
        active = _Active(
            spec=fault,
            seq=self._seq,
            row=self._row[fault.robot],
            t_start=fault.t_start,
            t_end=math.inf if fault.t_end is None else fault.t_end,
            value=value,
            rate=rate,
        )
        self._seq += 1
        self._faults.append(active)
        self._faults.sort(key=lambda a: a.sort_key)
        self._invalidate()

    def clear(self, robot: int, t: float) -> int:
        """End every fault of ``robot`` active at ``t`` (t_end = t); return how many.

        Faults scheduled to start after ``t`` stay scheduled.
        """
        row = self.row(robot)
        n = 0
        for a in self._faults:
            if a.row == row and a.t_start <= t < a.t_end:
                a.t_end = t
                a.spec = a.spec.model_copy(update={"t_end": t})
                n += 1
        if n:
            self._invalidate()
        return n

    def active_faults(self, t: float) -> list[FaultSpec]:
        """The faults acting at ``t`` (t_start <= t < t_end), in start order."""
        return [a.spec for a in self._faults if a.t_start <= t < a.t_end]

    def _invalidate(self) -> None:
        self._valid_from = math.inf
        self._valid_until = -math.inf

    def _refresh(self, t: float) -> None:
        motion: list[_Active] = []
        sensor: list[_Active] = []
        wheel: list[_Active] = []
        lo, hi = -math.inf, math.inf
        for a in self._faults:
            for edge in (a.t_start, a.t_end):
                if edge <= t:
                    lo = max(lo, edge)
                else:
                    hi = min(hi, edge)
            if a.t_start <= t < a.t_end:
                kind = a.spec.kind
                (sensor if kind is FaultKind.SENSOR_BIAS else
                 wheel if kind in WHEEL_KINDS else motion).append(a)
        self._motion, self._sensor = motion, sensor
        self._wheels = self._wheel_faults(wheel) if wheel else None
        self._valid_from, self._valid_until = lo, hi

    def _wheel_faults(self, active: list[_Active]) -> WheelFaults:
        """The active wheel faults, composed in start order on each wheel's speed w:
        stop w <- 0 (for good), gain w <- (1 - a) w, bias w <- w + b."""
        wf = WheelFaults.none(self._shape[0])
        for a in active:
            spec = a.spec
            assert spec.wheel is not None
            r, c = a.row, WHEELS[spec.wheel]
            if spec.kind is FaultKind.WHEEL_STOP:
                wf.stopped[r, c] = True
            elif spec.kind is FaultKind.WHEEL_GAIN:
                assert spec.gain is not None
                wf.gain[r, c] *= 1.0 - spec.gain
                wf.bias[r, c] *= 1.0 - spec.gain
            else:
                assert a.value is not None
                wf.bias[r, c] += a.value[0]
        return wf

    # ---- (1) and (3) -------------------------------------------------------------------------

    def measure(self, t: float) -> FloatArray:
        """x_{i,m} = x_i + eta_i (3), plus the offset of any active sensor_bias (N, n)."""
        model = self._model
        if self._plain:
            y: FloatArray = self._rng.standard_normal(self._shape)
            y *= self._sigma
            y += self._s
        else:
            n_rob, n = self._shape
            z = self._rng.standard_normal((n_rob, n + model.sense_width))
            y = z[:, :n] * self._sigma
            y += model.output(self._s)
            self._sensed = model.sense(self._s, z[:, n:])
        if not self._valid_from <= t < self._valid_until:
            self._refresh(t)
        for a in self._sensor:
            assert a.value is not None
            y[a.row] += a.value
        return y

    def step(self, t: float, dt: float, u: ArrayLike) -> None:
        """Advance from t to t + dt: v = faulted(saturated(u)) at time t, then the body
        moves under v (the integrator: x <- x + dt v, (1); the unicycle: (U1)-(U5) with the
        wheel faults), and phi = the velocity it really had - u.

        ``u`` holds the commanded inputs (N, n), rows in ``ids`` order.
        """
        uc = np.asarray(u, dtype=np.float64)
        if uc.shape != self._shape:
            raise PlantError(f"u has shape {uc.shape}: needs {self._shape}, rows in ids order")
        if not dt > 0:
            raise PlantError(f"dt = {dt!r} must be > 0")
        u_sat = uc
        # ||u_i|| <= sqrt(n) max|u_ij|: the cheap bound skips the norms when nothing clips.
        if self._limit is not None and np.abs(uc).max() * self._sqrt_n > self._limit:
            norm = np.sqrt(np.square(uc).sum(axis=1))
            if norm.max() > self._limit:
                np.maximum(norm, self._limit, out=norm)
                u_sat = uc * np.divide(self._limit, norm, out=norm)[:, None]
        if not self._valid_from <= t < self._valid_until:
            self._refresh(t)
        v = self._faulted(t, u_sat) if self._motion else u_sat
        np.copyto(self._u_last, u_sat)  # after _faulted: stuck holds the previous step's
        v_real = self._model.advance(self._s, v, dt, self._sensed, self._wheels)
        np.subtract(v_real, uc, out=self._phi)

    def _faulted(self, t: float, u_sat: FloatArray) -> FloatArray:
        """Apply the active motion faults, in start order, to the (clipped) input."""
        v = u_sat.copy()
        for a in self._motion:
            r, kind, spec = a.row, a.spec.kind, a.spec
            if kind is FaultKind.BIAS:
                assert a.value is not None
                v[r] += a.value
            elif kind is FaultKind.ONSET:
                assert a.value is not None and spec.tau is not None
                v[r] += a.value * -math.expm1(-(t - a.t_start) / spec.tau)
            elif kind is FaultKind.RAMP:
                assert a.rate is not None
                v[r] += a.rate * (t - a.t_start)
            elif kind is FaultKind.STOP:
                v[r] = 0.0
            elif kind is FaultKind.STUCK:
                if a.frozen is None:
                    a.frozen = self._u_last[r].copy()
                v[r] = a.frozen
            elif kind is FaultKind.GAIN:
                assert spec.gain is not None
                v[r] *= 1.0 - spec.gain
            elif kind is FaultKind.INTERMITTENT:
                assert a.value is not None and spec.period is not None and spec.duty is not None
                if _switched_on(t - a.t_start, spec.period, spec.duty):
                    v[r] += a.value
        return v


def _switched_on(elapsed: float, period: float, duty: float) -> bool:
    """(elapsed mod period) < duty period, with phases within 1e-9 of an edge snapped to it.

    The snap keeps a step time such as 0.3 (= 3 x 0.1 in floating point) on the right side
    of the edge it is meant to sit on.
    """
    phase = elapsed / period
    frac = phase - math.floor(phase + 1e-9)
    return frac < duty - 1e-9
