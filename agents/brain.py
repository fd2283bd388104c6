"""One robot's brain: observer, controller, local fault accommodation, residuals, isolation, resize.

Pure math: arrays and small value objects in, arrays out. No clock, no I/O, no randomness;
the caller (the in-process runner or a robot process) owns time and the network. Discrete
time: at step time ``t`` the brain consumes its measurement x_{i,m}(t) and the latest
estimates its neighbours published, and produces its input u_i(t) and its estimate for the
next step, y_hat(t + dt) (explicit Euler on (6), (16), (17)).

Equations (SPEC.md numbering):

- (6)  d y_hat/dt = k_o [ sum_j (y_hat^j - y_hat) + Pi_i (y_m - y_hat) ],  y_{m,i} = x_{i,m} - Gamma_i U
- (13) u_hat = J^+ (d sigma_d/dt + k_c (sigma_d - J x_hat)) = x_d_dot + k_c (x_d - x_hat)
       (J square and invertible, J^{-1} sigma_d = x_d; see agents/formation.py)
- (15) u_i = Gamma_i u_hat - phi_hat_i
- (16) dz/dt = Gamma_i u_hat + K (x_{i,m} - z)
- (17)/(18) phi_hat = G^{-1} (e + K int_{t_f}^t e), e = x_{i,m} - z, then a first-order
       low-pass of time constant ``phi_filter_tau`` (the SPEC 5 noise pitfall)
- (22)/(23) r = the innovation of (6); r_k its block k
- (28) mu_k = (2 d_i + delta_ik) ||y~*_k(0)|| e^{-lambda t} + c_ik (c_ik analytic or calibrated)
- (24) isolate l when ||r_l|| > mu_l while ||r_k|| <= mu_k for every other k, held for
       ``persistence_s`` (the persistence rule), after ``warmup_s``
- IV.D exclusion: drop block l and re-plan from t_d + Delta_{d,max} ('paper') or at t_d
       ('immediate'); neighbours' blocks are aligned by the member ids each estimate carries.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from fdir.agents.formation import CentroidPath, Formation, Reference
from fdir.agents.params import Detection, Gains
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class BrainError(ValueError):
    """A brain built or fed with inconsistent data (sizes, ids)."""


@dataclass(frozen=True, slots=True)
class Estimate:
    """A robot's published estimate ^j y_hat: one row per member id (sorted)."""

    members: tuple[int, ...]
    y_hat: FloatArray


class EstimateLike(Protocol):
    """Anything holding a neighbour's estimate: an :class:`Estimate` or a wire YHat."""

    @property
    def members(self) -> tuple[int, ...]: ...

    @property
    def y_hat(self) -> FloatArray: ...


@dataclass(frozen=True, slots=True)
class Isolation:
    """Robot ``by`` decided at time ``t`` that robot ``robot`` has an unrecoverable fault."""

    by: int
    robot: int
    t: float


@dataclass(frozen=True, slots=True)
class Resize:
    """Robot ``by`` dropped ``removed`` from its vectors at ``t``; ``members`` is what is left."""

    by: int
    removed: int
    t: float
    members: tuple[int, ...]


@dataclass(frozen=True, slots=True)
class Thresholds:
    """Threshold (28) for one robot about every member: mu_k(t) = a_k e^{-lambda t} + c_k.

    ``constant`` and ``transient`` are indexed by robot id (dicts), so that they survive a
    resize unchanged for the remaining members.
    """

    constant: Mapping[int, float]
    transient: Mapping[int, float]
    decay: float
    source: str = "calibrated"


@dataclass(slots=True)
class StepResult:
    """What one step produces."""

    u: FloatArray
    estimate: Estimate
    isolations: list[Isolation] = field(default_factory=list)
    resizes: list[Resize] = field(default_factory=list)


_NO_ESTIMATE = Estimate((), np.zeros((0, 0)))


class Brain:
    """Robot ``robot_id``'s whole onboard scheme for a team of ``members``."""

    def __init__(
        self,
        robot_id: int,
        members: tuple[int, ...],
        neighbours: tuple[int, ...],
        gains: Gains,
        detection: Detection,
        formation: Formation,
        path: CentroidPath,
        thresholds: Thresholds,
        dt: float,
        first_measurement: FloatArray,
        prior: FloatArray,
        reference: Reference | None = None,
    ) -> None:
        if list(members) != sorted(set(members)):
            raise BrainError(f"members must be sorted distinct ids, got {list(members)}")
        if robot_id not in members:
            raise BrainError(f"robot {robot_id} is not among the members {list(members)}")
        bad = [j for j in neighbours if j not in members or j == robot_id]
        if bad:
            raise BrainError(f"robot {robot_id}: neighbours {bad} are not other team members")
        x0 = np.asarray(first_measurement, dtype=np.float64)
        if x0.ndim != 1:
            raise BrainError(f"first_measurement must be a vector, got shape {x0.shape}")
        self.dim = x0.shape[0]
        if path.dim != self.dim:
            raise BrainError(f"path has dimension {path.dim}, the state has {self.dim}")
        pri = np.asarray(prior, dtype=np.float64)
        if pri.shape != (self.dim,):
            raise BrainError(f"prior must have shape ({self.dim},), got {pri.shape}")
        if dt <= 0:
            raise BrainError(f"dt must be positive, got {dt}")
        missing = [k for k in members if k not in thresholds.constant]
        if missing:
            raise BrainError(f"robot {robot_id}: no threshold for members {missing}")

        self.id = robot_id
        self.gains = gains
        self.detection = detection
        self.formation = formation
        self.path = path
        self.thresholds = thresholds
        self.dt = dt
        self._kodt = gains.k_o * dt
        self._ginv = 1.0 / gains.G
        self._phi_alpha = 1.0 if gains.phi_filter_tau <= 0 else min(1.0, dt / gains.phi_filter_tau)
        self._ef_alpha = (
            1.0 if detection.local_filter_tau <= 0 else min(1.0, dt / detection.local_filter_tau)
        )
        self._persist_steps = max(1, math.ceil(detection.persistence_s / dt - 1e-9))
        self._kc = gains.k_c
        self._dtK = dt * gains.K
        self.reference = reference if reference is not None else Reference(path, formation, gains.k_c)
        if self.reference.k_c != gains.k_c:
            raise BrainError(f"reference has k_c = {self.reference.k_c}, gains say {gains.k_c}")
        self._lt_sq = detection.local_threshold**2
        self._warmup = detection.warmup_s
        self._decay = thresholds.decay

        self.neighbours: tuple[int, ...] = tuple(sorted(neighbours))
        self.members: tuple[int, ...] = ()
        # Observer state (6): ^i y_hat and U_i = int ^i u_hat, one row per member.
        m = len(members)
        y0 = np.tile(pri, (m, 1))
        y0[members.index(robot_id)] = x0
        self.y_hat: FloatArray = y0
        self.U: FloatArray = np.zeros((m, self.dim))
        # Local fault accommodation (15)-(18).
        self.z: FloatArray = x0.copy()
        self._e_int: FloatArray = np.zeros(self.dim)
        self._e_filt: FloatArray = np.zeros(self.dim)
        self._phi_raw: FloatArray = np.zeros(self.dim)
        self.phi_hat: FloatArray = np.zeros(self.dim)
        self.t_fault: float | None = None
        # Isolation (24) and exclusion (IV.D).
        self.isolated: dict[int, float] = {}
        self._pending: dict[int, float] = {}  # robot -> time its block is dropped
        self._streak: dict[int, int] = {}
        self.last_residual: FloatArray = np.zeros((m, self.dim))
        self._set_members(tuple(members))

    # ----------------------------------------------------------------- bookkeeping
    def _set_members(self, members: tuple[int, ...]) -> None:
        self.members = members
        self._index = {k: p for p, k in enumerate(members)}
        self._self = self._index[self.id]
        self._mu_c = np.array([self.thresholds.constant[k] for k in members])
        self._mu_a = np.array([self.thresholds.transient.get(k, 0.0) for k in members])
        # Only members not yet isolated by this robot compete in (24).
        self._watch = np.array([k not in self.isolated for k in members])
        self._refresh_watch()
        self._streak = {k: 0 for k in members}
        self._streaking = False

    def _refresh_watch(self) -> None:
        # Past the transient of (28) the threshold is constant: once a e^{-lambda t} < c 2^-53,
        # c + a e^{-lambda t} == c in float64, so comparing squared norms with a cached mu^2
        # (+inf for members no longer watched) gives bit-identical decisions, cheaper.
        self._mu_sq_watch = np.where(self._watch, self._mu_c * self._mu_c, np.inf)
        ratio = np.divide(
            self._mu_a, self._mu_c * 2.0**-53, out=np.zeros_like(self._mu_a), where=self._mu_c > 0
        )
        worst = float(ratio.max()) if ratio.size else 0.0
        self._transient_end = (
            math.log(worst) / self._decay if worst > 1.0 and self._decay > 0 else 0.0
        )

    def threshold(self, t: float) -> FloatArray:
        """mu_k(t) of (28) for every current member, in member order."""
        return self._mu_c + self._mu_a * math.exp(-self._decay * t)

    def residual_norms(self) -> FloatArray:
        """||^i r_k|| of the last step, in member order."""
        r = self.last_residual
        out: FloatArray = np.sqrt((r * r).sum(axis=1))
        return out

    def x_hat(self) -> FloatArray:
        """^i x_hat = ^i y_hat + U_i, one row per member."""
        return self.y_hat + self.U

    def estimate(self) -> Estimate:
        return Estimate(self.members, self.y_hat)

    # ----------------------------------------------------------------- the step
    def step(self, t: float, x_m: FloatArray, received: Mapping[int, EstimateLike]) -> StepResult:
        """Advance from ``t`` to ``t + dt``.

        ``received`` maps neighbour id to the latest estimate that arrived from it (stale or
        absent entries are the network's business; an absent neighbour is left out of the
        consensus sum). Returns u_i(t) and the estimate to publish for ``t + dt``.
        """
        s = self._self
        y = self.y_hat
        kc = self._kc

        # (13): u_hat = x_d_dot + k_c (x_d - x_hat), whole team, from this robot's estimate.
        x_hat = y + self.U
        u_hat = self.reference.feedforward(t, self.members) - kc * x_hat
        u_nom = u_hat[s]

        # (16)-(18) with the noise filter.
        e = x_m - self.z
        ef = self._e_filt
        ef += self._ef_alpha * (e - ef)
        # Not before warmup_s: z starts at one noisy measurement, so e carries -eta(0), which
        # decays at rate K only and which no low-pass removes; a third of healthy robots would
        # otherwise "notice" a fault in their first tenths of a second.
        if self.t_fault is None and t >= self._warmup and float(ef @ ef) > self._lt_sq:
            self.t_fault = t
        if self.t_fault is None:
            u = u_nom  # a row of this step's fresh u_hat, never written to afterwards
        else:
            self._e_int += self.dt * e
            self._phi_raw = self._ginv * (e + self.gains.K * self._e_int)
            self.phi_hat = self.phi_hat + self._phi_alpha * (self._phi_raw - self.phi_hat)
            u = u_nom - self.phi_hat  # (15)
        z = self.z
        z += self.dt * u_nom
        z += self._dtK * e

        # (22): consensus over the neighbours' aligned blocks, plus the own-block innovation
        # y_{m,i} - y_hat_i = x_{i,m} - x_hat_i (since x_hat = y_hat + U).
        r = self._consensus(y, received)
        r[s] += x_m - x_hat[s]
        self.last_residual = r

        result = StepResult(u, _NO_ESTIMATE)
        if t >= self._warmup:
            self._isolate(t, r, result)

        # Euler updates of (6) and of U = int u_hat.
        self.y_hat = y + self._kodt * r
        self.U += self.dt * u_hat

        if self._pending:
            self._apply_resizes(t + self.dt, result)
        result.estimate = Estimate(self.members, self.y_hat)
        return result

    def _consensus(self, y: FloatArray, received: Mapping[int, EstimateLike]) -> FloatArray:
        """sum_{j in N_i} (^j y_hat - ^i y_hat), block by block over the blocks j holds."""
        total: FloatArray | None = None
        count = 0
        partial: list[EstimateLike] = []
        for j in self.neighbours:
            est = received.get(j)
            if est is None:
                continue
            if est.members == self.members:
                # No copy: the sums below always make new arrays.
                total = est.y_hat if total is None else total + est.y_hat
                count += 1
            else:
                partial.append(est)
        if not partial:
            if total is None:
                return np.zeros_like(y)
            return total - count * y
        # Some neighbour holds other blocks (it resized earlier or later than us): align by id.
        acc = np.zeros_like(y) if total is None else total - count * y
        for est in partial:
            rows = [self._index.get(k) for k in est.members]
            src = [p for p, q in enumerate(rows) if q is not None]
            dst = [q for q in rows if q is not None]
            if dst:
                acc[dst] += est.y_hat[src] - y[dst]
        return acc

    def _isolate(self, t: float, r: FloatArray, result: StepResult) -> None:
        """(24) with persistence: one watched residual over its threshold, all others under."""
        sq = (r * r).sum(axis=1)
        if t < self._transient_end:
            mu = self._mu_c + self._mu_a * math.exp(-self._decay * t)
            over = (sq > mu * mu) & self._watch
        else:
            over = sq > self._mu_sq_watch
        if not over.any():
            if self._streaking:
                self._reset_streaks()
            return
        hits = np.flatnonzero(over)
        if len(hits) > 1:
            self._reset_streaks()
            return
        k = self.members[int(hits[0])]
        streak = self._streak[k] + 1
        self._reset_streaks()
        self._streak[k] = streak
        self._streaking = True
        if streak >= self._persist_steps:
            self._decide(k, t, result)

    def _reset_streaks(self) -> None:
        for q in self._streak:
            self._streak[q] = 0
        self._streaking = False

    def _decide(self, k: int, t: float, result: StepResult) -> None:
        self.isolated[k] = t
        self._watch[self._index[k]] = False
        self._refresh_watch()
        result.isolations.append(Isolation(self.id, k, t))
        if k == self.id:
            return  # a robot that finds itself faulty reports it; it cannot drop its own block
        delay = 0.0 if self.detection.resize == "immediate" else self.detection.delta_d_max
        self._pending[k] = t + delay

    def _apply_resizes(self, t_next: float, result: StepResult) -> None:
        due = sorted(k for k, when in self._pending.items() if when <= t_next + 1e-12)
        for k in due:
            del self._pending[k]
            if k not in self._index:
                continue
            keep = [p for p, q in enumerate(self.members) if q != k]
            self.y_hat = self.y_hat[keep]
            self.U = self.U[keep]
            self.last_residual = self.last_residual[keep]
            self.neighbours = tuple(j for j in self.neighbours if j != k)
            self._set_members(tuple(q for q in self.members if q != k))
            result.resizes.append(Resize(self.id, k, t_next, self.members))

    # ----------------------------------------------------------------- external events
    def exclude(self, robot: int, t: float) -> None:
        """Schedule ``robot``'s exclusion as if isolated at ``t`` (e.g. its process died)."""
        if robot in self._index and robot != self.id and robot not in self._pending:
            self.isolated.setdefault(robot, t)
            self._watch[self._index[robot]] = False
            self._refresh_watch()
            delay = 0.0 if self.detection.resize == "immediate" else self.detection.delta_d_max
            self._pending[robot] = t + delay
