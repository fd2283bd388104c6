"""One robot's brain: observer, controller, local fault accommodation, residuals, isolation, resize.

Pure math: arrays and small value objects in, arrays out. No clock, no I/O, no randomness;
the caller (the in-process runner or a robot process) owns time and the network. Discrete
time: at step time ``t`` the brain consumes its measurement x_{i,m}(t) and the latest
estimates its neighbours published, and produces its input u_i(t) and its estimate for the
next step, y_hat(t + dt) (explicit Euler on (6), (16), (17)).

Equations (the paper's numbering, as docs/scheme.md states them):

- (6)  d y_hat/dt = k_o [ sum_j (y_hat^j - y_hat) + Pi_i (y_m - y_hat) ],  y_{m,i} = x_{i,m} - Gamma_i U
- (13) u_hat = J^+ (d sigma_d/dt + k_c (sigma_d - J x_hat)) = x_d_dot + k_c (x_d - x_hat)
       (J square and invertible, J^{-1} sigma_d = x_d; see agents/formation.py)
- (15) u_i = Gamma_i u_hat - phi_hat_i
- (16) dz/dt = Gamma_i u_hat + K (x_{i,m} - z)
- (17)/(18) phi_hat = G^{-1} (e + K int_{t_f}^t e), e = x_{i,m} - z, then a first-order
       low-pass of time constant ``phi_filter_tau`` (the noise pitfall of docs/scheme.md §5)
- (22)/(23) r = the innovation of (6); r_k its block k
- (28) mu_k = (2 d_i + delta_ik) ||y~*_k(0)|| e^{-lambda t} + c_ik (c_ik analytic or calibrated)
- (24') isolate every k with ||r_k|| > mu_k held for ``persistence_s`` (the persistence
       rule), after ``warmup_s``, block by block: the paper's (24) also asks every other
       residual to be under its threshold, which can only see one fault at a time
       (docs/scheme.md §9.2; with one residual over at a time they are the same)
- IV.D exclusion: drop block l and re-plan from t_d + Delta_{d,max} ('paper'), at t_d
       ('immediate'), or ('agreement') once this robot has isolated l and knows that every
       other member it can still hear of has isolated l too, together with every other
       robot so agreed, once no isolation is waiting (agreement on sets, one resize: 9.4);
       neighbours' blocks are aligned by the member ids each estimate carries.

The decision logic, in one place (a batched path must reproduce it): the residual test
(24'), :meth:`Brain._over` (which members are over their thresholds at this step) then
:meth:`Brain._count` (streaks and isolations, on those hits alone); the links and silence
rules :meth:`Brain._check_links`, :meth:`Brain._check_silence` and
:meth:`Brain._judge_silence`; the team's decision :meth:`Brain._agree`; and the resize
:meth:`Brain._drop` with healing (:meth:`Brain._heal`) and the components
(:meth:`Brain._update_components`). They run in that order in :meth:`Brain.step`.

What the paper does not model, closed here (docs/scheme.md §7, "the gaps of the paper"):

- Verdicts. Each estimate carries, for every robot l some member isolated, the ids known
  to have isolated l (merged from the neighbours' estimates, so the knowledge spreads past
  them). Under 'agreement' nobody drops l on someone else's word: a robot needs its own
  evidence (an isolation, or an ambiguous detection that names l), and Delta_{d,max} is only
  a bound for a member that never confirms: at t_d + Delta_{d,max} l is dropped if a strict
  majority of the members still heard of has confirmed, otherwise the isolation is reported
  as unconfirmed and l stays. Each verdict also names which of those ids isolated l for a
  communication fault (silence, liveliness), merged the same way. An ambiguous detection
  that every other member confirmed is then a communication fault (cause "silence", not
  "agreement") when every one of them isolated l for one, so the rule for a robot that
  comes back judges by what the team saw.
- Several faults. Each block is its own test (24'); the robots agreed on are dropped in one
  resize (:meth:`Brain._agree`). While the team's verdicts name other members too (a set
  being dropped), an excluded robot, whose radio and computer may work, keeps relaying:
  its observer keeps running and it passes on the verdicts and heartbeats it hears
  (:meth:`Brain._relay`, :meth:`Brain._relay_step`), so the teammates that still hold it
  keep a live neighbour. With one fault it parks frozen, as before.
- Links down. A neighbour heard of through others but not directly for ``silence_s``: the
  link is down (:meth:`Brain._check_links`); the estimates' ``links`` then leave it out, so
  the neighbours know too, and the components follow. A robot cut off by links (it still
  has neighbours) keeps listening and its heartbeat going while it parks
  (:meth:`Brain._cut_step`): once a link is up it goes on.
- The graph. With ``graph`` (the team's communication graph as configured), each robot
  holds it with the edges healing made and its excluded set; members outside its
  component among its members are unreachable (a cut): kept as members (their slots
  stay), not waited for, not isolated for silence; it notes the cut ("cut", naming them).
- Silence. Each estimate carries heartbeats (the newest time its sender has heard of each
  member, directly or through its own neighbours). A member not heard of for
  ``silence_s`` is isolated as a communication fault when a robot that would relay its
  heartbeats is heard (with the graph: it is next to this robot, or next to a member heard
  of through heard members held healthy; without it: it is a neighbour, or the only silent
  member); otherwise it is suspected (ambiguous: it may be cut off behind silent robots),
  which counts as this robot's evidence about it.
- Exclusion of oneself. A robot that learns it was excluded (every other member confirmed
  it, or every neighbour's estimate has dropped its block) stops acting on the formation,
  parks (u = 0) and reports it.
- Healing. With ``heal``, the members next to each cluster of dropped robots connect to
  each other (from the graph, and the neighbour list each estimate carries); a robot left
  with no neighbour reports that the graph is cut, and parks.
- Rejoining (the inverse of the resize). A robot excluded for a communication fault that is
  back, once the caller has agreed it with the team (the scenario's rule), re-initialises
  (:meth:`Brain.rejoin`): every block from its neighbours' estimates, aligned by id, its own
  from its measurement with U_i = 0, so its block starts afresh (y_i = x_{i,m}); every
  teammate told (:meth:`Brain.expect`) inserts that block at the first step a neighbour's
  estimate holds it with a heartbeat from the new start on (so blocks never mix: a block
  held before the exclusion is never taken for the new one). Verdicts about the robot from
  before its return are ignored: a neighbour's verdicts on it count from the first estimate
  that holds its new block (taking it back, that neighbour forgot its old ones), so a second
  exclusion spreads past teammates that already dropped it again; the thresholds are the calibrated ones for the larger
  member set; no isolation for ``warmup_s`` while the new block's consensus settles.
  The other rows of U only shape x_hat of the others, never u_i or any residual, so they
  need no agreement.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np
from fdir.agents.formation import CentroidPath, Formation, Reference
from fdir.agents.params import Detection, Gains
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class BrainError(ValueError):
    """A brain built or fed with inconsistent data (sizes, ids)."""


Verdicts = tuple[tuple[int, tuple[int, ...], tuple[int, ...]], ...]
"""(l, ids known to have isolated l, those of them that did for a communication fault),
sorted by l; each id tuple sorted, the second a subset of the first."""


@dataclass(frozen=True, slots=True)
class Estimate:
    """A robot's published estimate ^j y_hat: one row per member id (sorted).

    ``verdicts``: who is known to have isolated whom (and who for a communication
    fault); ``heard``: per member (same order), the newest time the sender has heard of it;
    ``links``: the sender's neighbours.
    """

    members: tuple[int, ...]
    y_hat: FloatArray
    verdicts: Verdicts = ()
    heard: tuple[float, ...] = ()
    links: tuple[int, ...] = ()


class EstimateLike(Protocol):
    """Anything holding a neighbour's estimate: an :class:`Estimate` or a wire YHat."""

    @property
    def members(self) -> tuple[int, ...]: ...

    @property
    def y_hat(self) -> FloatArray: ...

    @property
    def verdicts(self) -> Verdicts: ...

    @property
    def heard(self) -> tuple[float, ...]: ...

    @property
    def links(self) -> tuple[int, ...]: ...


#: Why a robot isolated another: its residual (24'); an ambiguous detection confirmed by
#: every other member ("agreement"; "silence" when each of them isolated it for a
#: communication fault); silence past ``silence_s``; its liveliness token gone.
Cause = Literal["residual", "agreement", "silence", "liveliness"]

#: Communication faults: the residuals cannot see them (only robot l corrects block l).
COMM_CAUSES: frozenset[str] = frozenset({"silence", "liveliness"})


@dataclass(frozen=True, slots=True)
class Isolation:
    """Robot ``by`` decided at time ``t`` that robot ``robot`` has an unrecoverable fault."""

    by: int
    robot: int
    t: float
    cause: Cause = "residual"


NoteKind = Literal["ambiguous", "unconfirmed", "excluded", "cut", "healed", "rejoined"]


@dataclass(frozen=True, slots=True)
class Note:
    """Something robot ``by`` found at ``t`` that is not an isolation or a resize.

    ``ambiguous``: ``robots`` went silent where nothing tells whether they are faulty or
    cut off behind other silent robots; ``unconfirmed``: Delta_{d,max} passed without a
    majority confirming this robot's isolation of ``robots[0]``, which it keeps;
    ``excluded``: this robot learnt it was excluded (it parks); ``cut``: ``robots`` are
    members it can no longer reach (another component of the graph; all the others: no
    neighbour left, it parks); ``healed``: new neighbours
    ``robots`` after a removal; ``rejoined``: ``robots[0]`` is a member again (this robot
    re-initialised, or it inserted that robot's block).
    """

    by: int
    kind: NoteKind
    robots: tuple[int, ...]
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
    resize unchanged for the remaining members. ``after`` holds the constants for smaller
    teams: for each set of removed robots, the constant about every robot left (calibrated
    for that team, cli/study/calibrate.py). A resize to a team with an entry uses it; to
    a team without one, ``constant`` carries over (scaled with the degree after healing).
    """

    constant: Mapping[int, float]
    transient: Mapping[int, float]
    decay: float
    source: str = "calibrated"
    after: Mapping[frozenset[int], Mapping[int, float]] = field(default_factory=dict)


@dataclass(slots=True)
class StepResult:
    """What one step produces."""

    u: FloatArray
    estimate: Estimate
    isolations: list[Isolation] = field(default_factory=list)
    resizes: list[Resize] = field(default_factory=list)
    notes: list[Note] = field(default_factory=list)
    #: The neighbour set changed this step (healing): the caller must listen to the new ones.
    neighbours_changed: bool = False


_NO_ESTIMATE = Estimate((), np.zeros((0, 0)))
_ZERO = np.zeros(0)
_add_reduce = np.add.reduce
#: Relative margin of the Python-float screening in Brain._over: a comparison closer than
#: this is left to numpy (the two sums of squares differ by 1e-15 relative at most).
_SCREEN = 1e-9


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
        heal: bool = False,
        graph: Mapping[int, Iterable[int]] | None = None,
    ) -> None:
        """``graph``: the team's communication graph (every member's neighbours), as the
        team was configured; it is what the thresholds (28) were designed on (lambda is
        its Laplacian's). Without it the robot knows its own neighbours and what their
        estimates say of theirs (``links``), and it can tell a cut graph only when it has
        no neighbour left."""
        x0, pri = self._checked(robot_id, members, neighbours, path, thresholds, dt,
                                first_measurement, prior)
        self.id = robot_id
        self.gains = gains
        self.detection = detection
        self.formation = formation
        self.path = path
        self.thresholds = thresholds
        self.dt = dt
        self._init_rates(gains, detection, thresholds, dt, path, reference)
        self._init_estimates(members, x0, pri)
        self._init_team(members, neighbours, heal, graph)
        self._set_members(tuple(members))

    def _checked(self, robot_id: int, members: tuple[int, ...], neighbours: tuple[int, ...],
                 path: CentroidPath, thresholds: Thresholds, dt: float,
                 first_measurement: FloatArray, prior: FloatArray,
                 ) -> tuple[FloatArray, FloatArray]:
        """The constructor's arguments checked; the first measurement and the prior as
        float vectors (sets ``dim``)."""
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
        return x0, pri

    def _init_rates(self, gains: Gains, detection: Detection, thresholds: Thresholds,
                    dt: float, path: CentroidPath, reference: Reference | None) -> None:
        """What the step uses of the gains and rules, precomputed once."""
        self._kodt = gains.k_o * dt
        self._ginv = 1.0 / gains.G
        self._phi_alpha = 1.0 if gains.phi_filter_tau <= 0 else min(1.0, dt / gains.phi_filter_tau)
        self._ef_alpha = (
            1.0 if detection.local_filter_tau <= 0 else min(1.0, dt / detection.local_filter_tau)
        )
        self._persist_steps = max(1, math.ceil(detection.persistence_s / dt - 1e-9))
        self._kc = gains.k_c
        self._dtK = dt * gains.K
        self.reference = reference if reference is not None else Reference(path, self.formation,
                                                                           gains.k_c)
        if self.reference.k_c != gains.k_c:
            raise BrainError(f"reference has k_c = {self.reference.k_c}, gains say {gains.k_c}")
        self._lt_sq = detection.local_threshold**2
        self._warmup = detection.warmup_s
        self._decay = thresholds.decay
        self._agreement = detection.resize == "agreement"
        self._silence = detection.silence_s

    def _init_estimates(self, members: tuple[int, ...], x0: FloatArray, pri: FloatArray) -> None:
        """The observer (6), the local accommodation (15)-(18) and the residuals, at t = 0."""
        # Observer state (6): ^i y_hat and U_i = int ^i u_hat, one row per member.
        m = len(members)
        y0 = np.tile(pri, (m, 1))
        y0[members.index(self.id)] = x0
        self.y_hat: FloatArray = y0
        self.U: FloatArray = np.zeros((m, self.dim))
        # Local fault accommodation (15)-(18).
        # z of (16) and the low-passed x_m - z: Python floats (see step).
        self._z: list[float] = x0.tolist()
        self._e_int: FloatArray = np.zeros(self.dim)
        self._e_filt: list[float] = [0.0] * self.dim
        self._phi_raw: FloatArray = np.zeros(self.dim)
        self.phi_hat: FloatArray = np.zeros(self.dim)
        self.t_fault: float | None = None
        self.last_residual: FloatArray = np.zeros((m, self.dim))

    def _init_team(self, members: tuple[int, ...], neighbours: tuple[int, ...], heal: bool,
                   graph: Mapping[int, Iterable[int]] | None) -> None:
        """Isolation (24'), the decisions on sets, the graph, silence, healing, rejoining."""
        self.members: tuple[int, ...] = ()
        self.neighbours: tuple[int, ...] = tuple(sorted(neighbours))
        self._topology_neighbours = self.neighbours
        # Isolation (24') and exclusion (IV.D).
        self.isolated: dict[int, float] = {}
        self.cause: dict[int, Cause] = {}
        self._pending: dict[int, float] = {}  # robot -> time its block is dropped
        self._streak: dict[int, int] = {}
        self._streaking: set[int] = set()
        # Verdicts, ambiguity, silence, healing, own exclusion (module docstring).
        self.heal = heal
        self.known: dict[int, set[int]] = {}  # l -> ids known to have isolated l
        self.known_comm: dict[int, set[int]] = {}  # l -> those of them for a comm fault
        self._verdicts: Verdicts = ()
        #: l -> when this robot first learnt that a teammate it holds healthy isolated l
        self.told_of: dict[int, float] = {}
        self.suspects: dict[int, float] = {}  # l -> first ambiguous detection naming l
        self._reported_ambiguous: set[frozenset[int]] = set()
        self.unconfirmed: dict[int, float] = {}
        self.dropped: dict[int, float] = {}
        self.heard: dict[int, float] = dict.fromkeys(members, 0.0)
        self.links: dict[int, tuple[int, ...]] = {}
        self.excluded_at: float | None = None
        self.cut = False
        # The graph: every member's neighbours as configured, plus the edges healing made.
        # Members outside this robot's component of it (among its members) are unreachable.
        self._graph_known = graph is not None
        self._graph: dict[int, set[int]] = {}
        for a, nbrs in (graph or {}).items():
            for b in nbrs:
                self._graph.setdefault(a, set()).add(b)
                self._graph.setdefault(b, set()).add(a)
        for b in self.neighbours:
            self._graph.setdefault(self.id, set()).add(b)
            self._graph.setdefault(b, set()).add(self.id)
        self.unreachable: frozenset[int] = frozenset()
        # The configured graph (design), whose edges a neighbour's links can report down;
        # each neighbour's own newest heartbeat as it came directly; the neighbours whose
        # link to this robot is down (heard of through others, nothing directly).
        self._design = {a: set(b) for a, b in self._graph.items()}
        self._direct: dict[int, float] = {}
        self.links_down: frozenset[int] = frozenset()
        self._links_changed = False
        # Healing changes d_i: (28) scales with 2 d_i (+ 1 for the own block), so the
        # constants about the others scale with the degree; and no isolation for warmup_s
        # while the new neighbours' estimates are merged in (a consensus transient).
        self._degree0 = max(1, len(neighbours))
        self._scale = 1.0
        self._quiet_until = 0.0
        # Rejoining: robot -> time from which it is a member again (its new start), robots
        # expected back, and (this robot, after its own return) until when a neighbour's
        # estimate without its block is taken for one sent before the team took it back.
        self.rejoined: dict[int, float] = {}
        # l -> the neighbours seen holding l's new block (they forgot their verdicts on l
        # from before its return when they took it back, so every verdict on l they carry
        # since is about the new member, also once they dropped it again).
        self._back: dict[int, set[int]] = {}
        self.expected: dict[int, float] = {}
        self._rejoining_until = -math.inf
        self._ids0 = frozenset(members)
        #: False once a resize left a team without thresholds of its own (carried over).
        self.thresholds_for_team = True

    # ----------------------------------------------------------------- bookkeeping
    def _set_members(self, members: tuple[int, ...]) -> None:
        self.members = members
        self._index = {k: p for p, k in enumerate(members)}
        self._self = self._index[self.id]
        removed = self._ids0.difference(members)
        table = self.thresholds.after.get(removed) if removed else None
        if table is not None and all(k in table for k in members):
            # Calibrated for this very team (healing included): no degree scaling.
            self._mu_c: FloatArray = np.array([float(table[k]) for k in members])
        else:
            self._mu_c = np.array([self.thresholds.constant[k] * (1.0 if k == self.id else
                                                                  self._scale) for k in members])
        self.thresholds_for_team = not removed or table is not None
        self._mu_a: FloatArray = np.array([self.thresholds.transient.get(k, 0.0) for k in members])
        # Only members not yet isolated by this robot compete in (24).
        self._watch = np.array([k not in self.isolated for k in members])
        self._refresh_watch()
        self._streak = {k: 0 for k in members}
        self._streaking = set()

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
        # The same values as Python floats, for the screening in _isolate.
        self._mu_sq_list: list[float] = self._mu_sq_watch.tolist()
        self._mu_ca_list: list[tuple[float, float, bool]] = list(
            zip(self._mu_c.tolist(), self._mu_a.tolist(), self._watch.tolist(), strict=True))

    @property
    def z(self) -> FloatArray:
        """z of (16), the local observer's estimate of this robot's state (a copy)."""
        return np.array(self._z)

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
        return Estimate(self.members, self.y_hat, self._verdicts,
                        tuple(map(self.heard.__getitem__, self.members)), self._live_links())

    def _live_links(self) -> tuple[int, ...]:
        """The neighbours this robot hears directly (all of them unless a link is down):
        what its estimates carry as ``links``."""
        if not self.links_down:
            return self.neighbours
        return tuple(j for j in self.neighbours if j not in self.links_down)

    # ----------------------------------------------------------------- the step
    def step(self, t: float, x_m: FloatArray, received: Mapping[int, EstimateLike]) -> StepResult:
        """Advance from ``t`` to ``t + dt``.

        ``received`` maps neighbour id to the latest estimate that arrived from it (stale or
        absent entries are the network's business; an absent neighbour is left out of the
        consensus sum). Returns u_i(t) and the estimate to publish for ``t + dt``.
        """
        if self.excluded_at is not None or self.cut:
            # Excluded, or cut off from every teammate: park, and stop acting on the
            # team's formation (nothing it would do could be coordinated any more). An
            # excluded robot's radio may still work: it passes on the team's verdicts.
            if self.excluded_at is not None and self._agreement and self._relay(received):
                return self._relay_step(t, x_m, received)
            if self.excluded_at is None and self.listens_while_cut():
                return self._cut_step(t, received)
            return StepResult(np.zeros(self.dim), self.estimate())
        self.heard[self.id] = t + self.dt
        result = StepResult(_ZERO, _NO_ESTIMATE)
        if self.expected:
            self._admit(t, received, result)
        if self._listen(t, received, result):
            result.u = np.zeros(self.dim)
            result.estimate = self.estimate()
            return result
        s = self._self
        y = self.y_hat
        kc = self._kc

        # (13): u_hat = x_d_dot + k_c (x_d - x_hat), whole team, from this robot's estimate.
        x_hat = y + self.U
        u_hat = self.reference.feedforward(t, self.members) - kc * x_hat
        u_nom = u_hat[s]

        # (16)-(18) with the noise filter. The vectors of this robot's own state are a few
        # floats: on Python floats, element by element, the same IEEE operations in the
        # same order as numpy's elementwise ones (so the same bits), without a numpy call
        # (about 5,000 instructions each) per operation.
        xm = x_m.tolist()
        un = u_nom.tolist()
        z = self._z
        ef = self._e_filt
        a_ef, dt, dtK = self._ef_alpha, self.dt, self._dtK
        e = [p - q for p, q in zip(xm, z, strict=True)]
        for d, ed in enumerate(e):
            ef[d] += a_ef * (ed - ef[d])
            z[d] = (z[d] + dt * un[d]) + dtK * ed  # z += dt u_nom; z += dt K e
        # Not before warmup_s: z starts at one noisy measurement, so e carries -eta(0), which
        # decays at rate K only and which no low-pass removes; a third of healthy robots would
        # otherwise "notice" a fault in their first tenths of a second.
        if self.t_fault is None and t >= self._warmup and self._local_fault(ef):
            self.t_fault = t
        if self.t_fault is None:
            u = u_nom  # a row of this step's fresh u_hat, never written to afterwards
        else:
            ea = np.array(e)
            self._e_int += self.dt * ea
            self._phi_raw = self._ginv * (ea + self.gains.K * self._e_int)
            self.phi_hat = self.phi_hat + self._phi_alpha * (self._phi_raw - self.phi_hat)
            u = u_nom - self.phi_hat  # (15)

        # (22): consensus over the neighbours' aligned blocks, plus the own-block innovation
        # y_{m,i} - y_hat_i = x_{i,m} - x_hat_i (since x_hat = y_hat + U).
        r = self._consensus(y, received)
        r[s] += x_m - x_hat[s]
        self.last_residual = r

        result.u = u
        if t >= self._warmup and t >= self._quiet_until:
            self._isolate(t, r, result)
            if self._silence > 0:
                self._check_silence(t, result)
            if self._agreement and (self.isolated or self.suspects or self.known):
                self._agree(t, result)

        # Euler updates of (6) and of U = int u_hat.
        self.y_hat = y + self._kodt * r
        self.U += self.dt * u_hat

        if self._pending:
            self._apply_resizes(t + self.dt, result)
        members = self.members
        result.estimate = Estimate(members, self.y_hat, self._verdicts,
                                   tuple(map(self.heard.__getitem__, members)),
                                   self._live_links())
        return result

    def _listen(self, t: float, received: Mapping[int, EstimateLike], result: StepResult) -> bool:
        """Merge the neighbours' heartbeats, verdicts and links; True once this robot learns
        it was excluded."""
        heard = self.heard
        known = self.known
        known_comm = self.known_comm
        changed = False
        dropped_me = 0
        present = 0
        rejoined = self.rejoined
        me_id = self.id
        for j in self.neighbours:
            est = received.get(j)
            if est is None:
                continue
            present += 1
            est_members = est.members
            if me_id not in est_members:
                dropped_me += 1
            hb = est.heard
            if rejoined:
                back = self._back
                for l, since in rejoined.items():
                    seen = back.setdefault(l, set())
                    if l == j or j in seen:
                        continue
                    if _holds_since(est, l, since):
                        seen.add(j)  # it took l back: its verdicts on l are new from now
                    else:
                        est = _without_verdicts_on(est, l)
            if len(hb) == len(est.members):
                inf = math.inf
                for k, h in zip(est_members, hb, strict=True):
                    if h > heard.get(k, inf):
                        heard[k] = h
                if j in est_members:
                    own = hb[est_members.index(j)]
                    if own > self._direct.get(j, -inf):
                        self._direct[j] = own  # j's own heartbeat, as it came from j
            elif t > heard[j]:
                heard[j] = t  # an estimate without heartbeats (hand-made): heard of now
                self._direct[j] = t
            for l, conf, comm in est.verdicts:
                changed = _merge_ids(known, l, conf) or changed
                if comm:
                    changed = _merge_ids(known_comm, l, comm) or changed
            if est.links:
                if self.links.get(j) != est.links:
                    self._links_changed = True
                self.links[j] = est.links
        if changed:
            self._publish_verdicts()
        me = known.get(self.id)
        # Under 'agreement' every remaining member's confirmation is the drop itself; under
        # the other rules the team drops l later (Δ_d,max), and until then this robot keeps
        # its observer running, so the residuals about the others stay decoupled (22)-(23).
        told = self._agreement and me is not None and me >= self._needed(self.id, t)
        # Every neighbour that still talks to this robot has dropped its block (right after
        # this robot rejoined, its neighbours' estimates lack it until they take it back).
        if t < self._rejoining_until:
            dropped_me = 0
        if told or (present and dropped_me == present):
            self.excluded_at = t
            result.notes.append(Note(self.id, "excluded", (self.id,), t))
            return True
        return False

    def _relay(self, received: Mapping[int, EstimateLike]) -> bool:
        """A parked robot merges its neighbours' verdicts, so that teammates that have not
        dropped it yet still learn the team's confirmations through it: excluding several
        robots at once must not leave a robot whose only paths to the others run through
        excluded ones waiting for them. While the team's verdicts name other robots too (a
        set being dropped), it passes on their heartbeats as well (it still hears them), so
        such a robot does not take the others for silent meanwhile; its own stays frozen.
        True while the verdicts name other members (see :meth:`_relay_step`)."""
        changed = False
        known, known_comm, heard = self.known, self.known_comm, self.heard
        others = any(l != self.id for l in known if l in self._index)
        for j in self.neighbours:
            est = received.get(j)
            if est is None:
                continue
            for l, conf, comm in est.verdicts:
                if l in self.rejoined:
                    continue
                changed = _merge_ids(known, l, conf) or changed
                if comm:
                    changed = _merge_ids(known_comm, l, comm) or changed
            if others and len(est.heard) == len(est.members):
                for k, h in zip(est.members, est.heard, strict=True):
                    if k != self.id and h > heard.get(k, math.inf):
                        heard[k] = h
        if changed:
            self._publish_verdicts()
        return others

    def _relay_step(self, t: float, x_m: FloatArray,
                    received: Mapping[int, EstimateLike]) -> StepResult:
        """A parked robot while a set is being dropped: it keeps its observer (6) running
        (its input stays 0), so that the teammates that still hold it, waiting for the rest
        of the set, keep a live neighbour rather than a frozen estimate (which would hold
        their estimates back, and every residual with them)."""
        y = self.y_hat
        x_hat = y + self.U
        u_hat = self.reference.feedforward(t, self.members) - self._kc * x_hat
        r = self._consensus(y, received)
        s = self._self
        r[s] += x_m - x_hat[s]
        self.last_residual = r
        self.y_hat = y + self._kodt * r
        self.U += self.dt * u_hat
        return StepResult(np.zeros(self.dim), self.estimate())

    def listens_while_cut(self) -> bool:
        """Whether this robot, cut off, may be so by links that come back: it still has
        neighbours (with the graph, alone means every link to them is known down: its own,
        or as their estimates report), so it keeps listening (:meth:`_cut_step`). A robot
        cut by exclusions has none left."""
        return bool(self.neighbours) and self._graph_known and self._silence > 0

    def _cut_step(self, t: float, received: Mapping[int, EstimateLike]) -> StepResult:
        """A robot cut off by links known down: it parks (u = 0; its observer stays as it
        was), but keeps its heartbeat going and listens, so that its neighbours hear it
        directly again and it hears them: links are down only until a direct message
        comes (:meth:`_check_links`). Once one is up it is no longer alone, not ``cut``,
        and goes on with the formation from its next step. (A transient outage of every
        link at once must not park it for good: a parked robot that neither listened nor
        beat would keep its neighbours' links to it down, and they its, for ever.) No
        decision about anybody meanwhile; it still learns that it was excluded."""
        self.heard[self.id] = t + self.dt
        result = StepResult(np.zeros(self.dim), _NO_ESTIMATE)
        if not self._listen(t, received, result):
            self._check_links(t, t - self._silence, result)
        result.estimate = self.estimate()
        return result

    def hear_all(self, t: float) -> None:
        """Every member counts as heard of at ``t``, every neighbour as heard directly (a
        caller's grace: this robot's own outage, or the team's reconnection after it, is no
        silence, and no link down either)."""
        heard, direct = self.heard, self._direct
        for k in heard:
            heard[k] = max(heard[k], t)
        for j in self.neighbours:
            direct[j] = max(direct.get(j, -math.inf), t)

    def _publish_verdicts(self) -> None:
        comm = self.known_comm
        self._verdicts = tuple((l, tuple(sorted(c)), tuple(sorted(c & comm.get(l, set()))))
                               for l, c in sorted(self.known.items()))

    def _reachable(self, k: int, t: float) -> bool:
        return self._silence <= 0 or t - self.heard.get(k, -math.inf) <= self._silence

    def _needed(self, l: int, t: float) -> set[int]:
        """The members whose confirmation dropping l waits for: all but l, this robot, the
        robots this robot isolated itself, those it no longer hears of, and those in
        another component of the graph (unreachable)."""
        return {
            k for k in self.members
            if k != l and k != self.id and k not in self.isolated and self._reachable(k, t)
            and k not in self.unreachable
        }

    def _check_silence(self, t: float, result: StepResult) -> None:
        """Members not heard of for ``silence_s``: a communication fault (module docstring)."""
        limit = t - self._silence
        heard = self.heard
        if self._graph_known:
            self._check_links(t, limit, result)
        if self.suspects:
            self._clear_suspects(limit)
        if min(heard.values()) >= limit:
            return  # nobody (this robot included) last heard of before the limit
        silent = [
            k for k in self.members
            if k != self.id and self.heard[k] < limit and k not in self.isolated
            and k not in self.unreachable  # in another component: cut off, not silent
        ]
        if not silent:
            return
        if self._graph_known:
            self._judge_silence(silent, t, result)
            return
        # A silent neighbour is direct evidence; silent robots further away may be alive
        # behind it (cut off), so they are isolated only when nothing else explains them.
        direct = [k for k in silent if k in self.neighbours]
        for k in direct:
            self._decide(k, t, result, "silence")
        rest = [k for k in silent if k not in self.neighbours]
        if not rest:
            return
        fresh_neighbour = any(j not in silent for j in self.neighbours)
        if len(rest) == 1 and fresh_neighbour and not direct:
            self._decide(rest[0], t, result, "silence")
        else:
            self._suspect(frozenset(rest), t, result)

    def _check_links(self, t: float, limit: float, result: StepResult) -> None:
        """A neighbour heard of through others but not directly for ``silence_s``: the
        link between them is down (not the neighbour). Its estimates then say so to its
        neighbours (``links`` leaves it out), and the components follow (a cut made by a
        link). A link that a neighbour's links report down counts too (from there on)."""
        heard, direct, was = self.heard, self._direct, self.links_down
        # Down once heard of through others and not directly; down until it comes directly.
        down = frozenset(j for j in self.neighbours if direct.get(j, 0.0) < limit
                         and (j in was or heard.get(j, -math.inf) >= limit))
        if down != self.links_down or self._links_changed:
            self.links_down = down
            self._links_changed = False
            self._update_components(t, result.notes)

    def _judge_silence(self, silent: list[int], t: float, result: StepResult) -> None:
        """With the graph: a silent member k is a communication fault when a robot that
        would relay its heartbeats is heard, through robots that are heard: k is next to
        this robot, or next to a member heard of whose every path here runs through heard
        members this robot holds healthy. Otherwise k may be alive behind robots that are
        silent, or that this robot isolated (they may have parked and stopped relaying):
        it is suspected (ambiguous), not isolated, and the team's verdicts decide."""
        quiet = set(silent) | set(self.isolated) | self.unreachable
        quiet.discard(self.id)
        reach = self._reach(set(self.members) - quiet)
        rest = []
        for k in silent:
            if reach.isdisjoint(self._adjacent(k)):
                rest.append(k)
            else:
                self._decide(k, t, result, "silence")
        if rest:
            self._suspect(frozenset(rest), t, result)

    def _clear_suspects(self, limit: float) -> None:
        """Suspects heard of again (a path through live robots came back, e.g. by healing)
        are no longer suspected."""
        back = [k for k in self.suspects if self.heard.get(k, -math.inf) >= limit
                and k not in self.isolated]
        for k in back:
            del self.suspects[k]
        if back:
            self._reported_ambiguous = {g for g in self._reported_ambiguous
                                        if g.isdisjoint(back)}

    def _suspect(self, robots: frozenset[int], t: float, result: StepResult) -> None:
        for k in robots:
            self.suspects.setdefault(k, t)
        if robots not in self._reported_ambiguous:
            self._reported_ambiguous.add(robots)
            result.notes.append(Note(self.id, "ambiguous", tuple(sorted(robots)), t))

    def _agree(self, t: float, result: StepResult) -> None:
        """'agreement', on sets: drop together every robot that each member still heard of
        (and reachable) is known to have isolated, once no isolation is waiting.

        A robot l is *agreed* here when this robot has evidence of its own (its isolation,
        or an ambiguous detection naming l) and every member it still hears of has isolated
        l; or, Delta_{d,max} after this robot's own isolation of l, when a strict majority
        of them has (otherwise l stays, "unconfirmed", until every one of them has). An
        isolation is *waiting* while this robot has evidence of it that the team has not
        confirmed yet, or while a teammate it holds healthy has isolated l and it has no
        evidence of its own, for at most
        Delta_{d,max} from when it learnt of it (the paper's bound on the spread of
        detection times). The agreed robots are dropped in one resize when nothing is
        waiting: faults seen while the team confirms the first are removed with it, not in
        a cascade of resizes. With one fault this is the single-robot rule, step for step.
        """
        bound = self.detection.delta_d_max
        index = self._index
        mine = self.isolated
        faulty = set(mine)
        agreed: list[int] = []
        waiting = False
        for l in sorted(faulty | set(self.suspects) | set(self.known)):
            if l == self.id or l not in index or l in self._pending:
                continue
            if l in self.unconfirmed:
                # Kept for want of a majority at Delta_{d,max}; dropped once every member
                # heard of has isolated it too (teammates that resized before the verdicts
                # reached them, and saw l late): else it stays here and goes elsewhere.
                if l in mine and self._needed(l, t) <= self.known.get(l, set()):
                    agreed.append(l)
                continue
            own = l in mine
            conf = self.known.get(l, set())
            if not own and l not in self.suspects:
                if conf - faulty - {l}:
                    # A teammate this robot holds healthy isolated l: wait for its own view.
                    waiting = waiting or t < self.told_of.setdefault(l, t) + bound
                continue
            needed = self._needed(l, t)
            if needed <= conf and (own or needed):
                if not own:
                    # Ambiguous evidence of its own, confirmed by every other member: a
                    # communication fault if each of them saw one (the cause is theirs).
                    comm = self.known_comm.get(l, set())
                    others = conf - {self.id}
                    why: Cause = "silence" if others and others <= comm else "agreement"
                    self._decide(l, t, result, why)
                agreed.append(l)
                continue
            if not own:
                continue  # a suspicion of silence waits for the team, but holds up nothing
            if t < mine[l] + bound:
                waiting = True
                continue
            # Delta_{d,max} passed: a strict majority of the members heard of (this robot
            # included) decides; otherwise the isolation stays unconfirmed, and l stays.
            voters = needed | {self.id}
            if 2 * len(voters & (conf | {self.id})) > len(voters):
                agreed.append(l)
            else:
                self.unconfirmed[l] = t
                result.notes.append(Note(self.id, "unconfirmed", (l,), t))
        if agreed and not waiting:
            for l in agreed:
                self._pending[l] = t

    def _consensus(self, y: FloatArray, received: Mapping[int, EstimateLike]) -> FloatArray:
        """sum_{j in N_i} (^j y_hat - ^i y_hat), block by block over the blocks j holds."""
        total: FloatArray | None = None
        count = 0
        partial: list[EstimateLike] | None = None
        members = self.members
        for j in self.neighbours:
            est = received.get(j)
            if est is None:
                continue
            if est.members == members:
                # No copy: the sums below always make new arrays.
                total = est.y_hat if total is None else total + est.y_hat
                count += 1
            elif partial is None:
                partial = [est]
            else:
                partial.append(est)
        if partial is None:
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

    def _local_fault(self, ef: list[float]) -> bool:
        """float(ef @ ef) > local_threshold^2 (ef as a numpy vector), screened on Python
        floats as in :meth:`_over` (numpy's dot goes to BLAS, whose rounding a Python sum
        does not reproduce: a close call is left to it)."""
        q = 0.0
        for v in ef:
            q += v * v
        lt = self._lt_sq
        if q > lt * (1.0 + _SCREEN):
            return True
        if q < lt * (1.0 - _SCREEN):
            return False
        a = np.array(ef)
        return float(a @ a) > lt

    def _over(self, t: float, r: FloatArray) -> list[int]:
        """Positions of the watched members whose ||r_k||^2 exceeds mu_k(t)^2 (24).

        Screened on Python floats (a numpy call on these tiny arrays costs as much as a
        whole row of Python arithmetic): the sum of squares is computed in another order
        than numpy's, so it may differ from numpy's by a few ulps (relative 1e-15 at most
        for dim <= 6), and only a comparison that is clear by far more than that
        (``_SCREEN``) is decided here. Any closer call is decided by the numpy expression
        itself, so the decisions are numpy's, bit for bit.
        """
        rows = r.tolist()
        if self.dim == 2:
            sq = [a * a + b * b for a, b in rows]
        else:
            sq = [sum([v * v for v in row]) for row in rows]
        if t < self._transient_end:
            ex = math.exp(-self._decay * t)
            mu_sq = [(c + a * ex) * (c + a * ex) if w else math.inf
                     for c, a, w in self._mu_ca_list]
        else:
            mu_sq = self._mu_sq_list
        lo = 1.0 - _SCREEN
        cand = [p for p, (q, m2) in enumerate(zip(sq, mu_sq, strict=True)) if q >= m2 * lo]
        if not cand:
            return cand
        hi = 1.0 + _SCREEN
        if all(sq[p] > mu_sq[p] * hi for p in cand):
            return cand
        exact = _add_reduce(r * r, 1)  # what ndarray.sum calls
        if t < self._transient_end:
            mu = self._mu_c + self._mu_a * math.exp(-self._decay * t)
            over = (exact > mu * mu) & self._watch
        else:
            over = exact > self._mu_sq_watch
        out: list[int] = over.nonzero()[0].tolist()
        return out

    def _isolate(self, t: float, r: FloatArray, result: StepResult) -> None:
        """(24'), block by block, with persistence: robot i isolates every watched member k
        whose residual has been over its threshold for ``persistence_s``, whatever the
        other residuals do. The paper's (24) also asks every other residual to be under
        its threshold, which can only ever see one fault; the observer (6) is decoupled
        block by block, and the coupling between blocks in single-fault runs stays far
        under the thresholds (docs/scheme.md §9.1), so each block is its own test.
        With one residual over at a time (one fault) the two rules decide the same, at the
        same step."""
        self._count(t, self._over(t, r), result)

    def _count(self, t: float, hits: list[int], result: StepResult) -> None:
        """The decision part of (24'), on the positions (in member order) of the watched
        members whose residual is over its threshold at ``t`` (:meth:`_over`): each one's
        streak grows, every other streak ends, and a streak of ``persistence_s`` isolates.
        A batched path that computes the residual norms itself calls this with the same
        hits to decide the same."""
        streak = self._streak
        if not hits:
            if self._streaking:
                self._reset_streaks()
            return
        members = self.members
        over = {members[h] for h in hits}
        for q in self._streaking - over:
            streak[q] = 0
        self._streaking = over
        due = []
        for k in sorted(over):
            n = streak[k] + 1
            streak[k] = n
            if n >= self._persist_steps:
                due.append(k)
        for k in due:
            self._decide(k, t, result)

    def _reset_streaks(self) -> None:
        for q in self._streaking:
            self._streak[q] = 0
        self._streaking = set()

    def _decide(self, k: int, t: float, result: StepResult, cause: Cause = "residual") -> None:
        self.isolated[k] = t
        self.cause[k] = cause
        self._watch[self._index[k]] = False
        self._refresh_watch()
        result.isolations.append(Isolation(self.id, k, t, cause))
        self.known.setdefault(k, set()).add(self.id)
        if cause in COMM_CAUSES:
            self.known_comm.setdefault(k, set()).add(self.id)
        self._publish_verdicts()
        if k == self.id:
            return  # a robot that finds itself faulty reports it; it cannot drop its own block
        if not self._agreement:
            delay = 0.0 if self.detection.resize == "immediate" else self.detection.delta_d_max
            self._pending[k] = t + delay

    def _apply_resizes(self, t_next: float, result: StepResult) -> None:
        due = sorted(k for k, when in self._pending.items() if when <= t_next + 1e-12)
        for k in due:
            del self._pending[k]
        gone = tuple(k for k in due if k in self._index)
        if gone:
            self._drop(gone, t_next, result)

    def _drop(self, gone: tuple[int, ...], t: float, result: StepResult) -> None:
        """One resize: drop the blocks of ``gone`` (however many) from ^i y_hat, U_i and
        the residuals, heal, re-plan for the members left, and tell whether the graph they
        leave is cut. Each removed robot gets a Resize record with the members left."""
        out = set(gone)
        keep = [p for p, q in enumerate(self.members) if q not in out]
        self.y_hat = self.y_hat[keep]
        self.U = self.U[keep]
        self.last_residual = self.last_residual[keep]
        left = tuple(q for q in self.members if q not in out)
        was_neighbour = not out.isdisjoint(self.neighbours)
        nbrs = {j for j in self.neighbours if j not in out}
        if self.heal:
            new = self._heal(out, set(left)) - nbrs
            if was_neighbour and new:
                nbrs |= new
                result.notes.append(Note(self.id, "healed", tuple(sorted(new)), t))
        self.neighbours = tuple(sorted(nbrs))
        result.neighbours_changed = result.neighbours_changed or was_neighbour
        if self.heal and was_neighbour and self.neighbours:
            self._scale = max(1.0, len(self.neighbours) / self._degree0)
            self._quiet_until = t + self._warmup
        for k in gone:
            self.dropped[k] = t
            self.heard.pop(k, None)
            self.suspects.pop(k, None)
        self._set_members(left)
        for k in gone:
            result.resizes.append(Resize(self.id, k, t, self.members))
        self._update_components(t, result.notes)

    def _adjacent(self, k: int) -> set[int]:
        """k's neighbours as far as this robot knows: the graph's, and what k's own
        estimates said (``links``, when k is a neighbour), less the links known to be down:
        this robot's own, and configured links to members it holds healthy that a
        neighbour's estimates leave out."""
        known = self._graph.get(k, set())
        links = self.links.get(k)
        adj = known | set(links) if links else known
        down = self._down_edges()
        if down:
            adj = {x for x in adj if (k, x) not in down}
        return adj

    def _down_edges(self) -> set[tuple[int, int]]:
        """The links known to be down, both ways round: this robot's to the neighbours it
        hears of only through others, and each neighbour's configured links to members this
        robot holds healthy that its last estimate leaves out (the link is down, or that
        neighbour dropped the member)."""
        down: set[tuple[int, int]] = set()
        for j in self.links_down:
            down |= {(self.id, j), (j, self.id)}
        members, faulty = self._index, self.isolated
        for k, links in self.links.items():
            for x in self._design.get(k, ()):
                # A robot this one holds faulty is left out because k dropped it (earlier
                # than this robot will): not a link down.
                if x not in links and x in members and k in members and x not in faulty:
                    down |= {(k, x), (x, k)}
        return down

    def _heal(self, out: set[int], left: set[int]) -> set[int]:
        """``[team] heal``: for each cluster of removed robots (removed robots joined by
        edges), the members left next to it connect to each other. Every robot adds those
        edges to its graph (they are the same at every robot that drops the same set);
        this robot's new neighbours are returned."""
        mine: set[int] = set()
        seen: set[int] = set()
        for k in sorted(out):
            if k in seen:
                continue
            cluster: set[int] = set()
            stack = [k]
            while stack:
                c = stack.pop()
                if c not in cluster:
                    cluster.add(c)
                    stack.extend(n for n in self._adjacent(c) if n in out and n not in cluster)
            seen |= cluster
            border = {n for c in cluster for n in self._adjacent(c) if n in left}
            for a in border:
                self._graph.setdefault(a, set()).update(border - {a})
            if self.id in border:
                mine |= border - {self.id}
        return mine

    def component(self) -> frozenset[int]:
        """The members this robot can reach in its graph (its own component)."""
        return frozenset(self._reach(set(self.members)))

    def _reach(self, through: set[int]) -> set[int]:
        """The robots of ``through`` this robot reaches by edges of its graph among them."""
        comp: set[int] = set()
        stack = [self.id]
        while stack:
            a = stack.pop()
            if a not in comp:
                comp.add(a)
                stack.extend(b for b in self._adjacent(a) if b in through and b not in comp)
        return comp

    def _update_components(self, t: float, notes: list[Note] | None) -> None:
        """Which members are unreachable: those outside this robot's component of the graph
        among its members (a cut made by exclusions). Without the graph, only a robot left
        with no neighbour knows it is cut off. A robot alone parks (``cut``); the others go
        on with every member, reachable or not (their slots in the formation stay)."""
        members = self.members
        alone = not self.neighbours and len(members) > 1
        if self._graph_known:
            mine = self.component()
            unreachable = frozenset(members) - mine
            alone = len(mine) == 1 and len(members) > 1  # no live link left
        else:
            unreachable = frozenset(q for q in members if q != self.id) if alone else frozenset()
        if unreachable and unreachable != self.unreachable and notes is not None:
            notes.append(Note(self.id, "cut", tuple(sorted(unreachable)), t))
        for k in unreachable.intersection(self.suspects):
            del self.suspects[k]  # suspected of silence, now known to be cut off
        self.unreachable = unreachable
        self.cut = alone

    # ----------------------------------------------------------------- external events
    def exclude(self, robot: int, t: float) -> list[Isolation]:
        """Isolate ``robot`` at ``t`` as a communication fault (its process died: its
        liveliness token is gone); the resize policy then applies as to any isolation."""
        if robot not in self._index or robot == self.id or robot in self._pending:
            return []
        if robot in self.isolated:
            return []
        res = StepResult(_ZERO, _NO_ESTIMATE)
        self._decide(robot, t, res, "liveliness")
        return res.isolations

    def drop(self, robot: int, t: float) -> None:
        """Drop ``robot``'s block at the next step as if the whole team had agreed, without
        an isolation of this robot's own (calibration of the smaller teams: a fault-free
        run continued without ``robot``)."""
        if robot in self._index and robot != self.id:
            self._pending[robot] = t

    def isolating(self, t: float) -> bool:
        """Whether the residual test (24) runs at ``t`` (past the warm-up, and past the
        quiet time after healing)."""
        return t >= self._warmup and t >= self._quiet_until

    def force_isolation(self, robot: int, t: float) -> Isolation:
        """Isolate ``robot`` as if (24) had held (tests and fault drills: a mistaken verdict)."""
        res = StepResult(_ZERO, _NO_ESTIMATE)
        self._decide(robot, t, res, "residual")
        return res.isolations[0]

    # ----------------------------------------------------------------- rejoining
    def expect(self, robot: int, since: float) -> None:
        """Robot ``robot`` rejoins as a member from time ``since`` (the team agreed it; the
        caller applies the scenario's rule): its block is inserted at the first step where
        a neighbour's estimate holds it with a heartbeat of ``since`` or later."""
        if robot == self.id:
            raise BrainError(f"robot {self.id} cannot expect itself back (see rejoin)")
        if robot not in self.thresholds.constant:
            raise BrainError(f"robot {self.id}: no threshold for robot {robot}")
        self.expected[robot] = since

    def _admit(self, t: float, received: Mapping[int, EstimateLike], result: StepResult) -> None:
        for k, since in sorted(self.expected.items()):
            rows = []
            heard = since
            for j in self.neighbours + ((k,) if k not in self.neighbours else ()):
                if j != k and j in self.isolated:
                    continue  # a robot this one holds faulty (it may have parked) holds no new block
                est = received.get(j)
                if est is not None and _holds_since(est, k, since):
                    p = est.members.index(k)
                    rows.append(est.y_hat[p])
                    heard = max(heard, est.heard[p])
            if rows:
                del self.expected[k]
                self._insert(k, np.mean(rows, axis=0), since, heard, t, result)

    def _insert(self, k: int, row: FloatArray, since: float, heard: float, t: float,
                result: StepResult) -> None:
        """Make ``k`` a member again with ``row`` as its block of ^i y_hat (U row 0: the
        block starts afresh, as robot k's own does)."""
        members = tuple(sorted(set(self.members) | {k}))
        old = self._index
        y = np.zeros((len(members), self.dim))
        U = np.zeros_like(y)
        r = np.zeros_like(y)
        for p, q in enumerate(members):
            if q == k:
                y[p] = row
            elif q in old:
                y[p], U[p], r[p] = self.y_hat[old[q]], self.U[old[q]], self.last_residual[old[q]]
        self.y_hat, self.U, self.last_residual = y, U, r
        self._forget(k)
        self.rejoined[k] = since
        self._back[k] = set()
        self.heard[k] = heard
        if k in self._topology_neighbours and k not in self.neighbours:
            self.neighbours = tuple(sorted(set(self.neighbours) | {k}))
            result.neighbours_changed = True
        if self.heal:
            self._scale = max(1.0, len(self.neighbours) / self._degree0)
        self._quiet_until = max(self._quiet_until, t + self._warmup)
        self._set_members(members)
        self._update_components(t, None)
        result.notes.append(Note(self.id, "rejoined", (k,), t))

    def _forget(self, k: int) -> None:
        """Drop every decision about ``k`` (it comes back as a new member)."""
        for d in (self.isolated, self.cause, self._pending, self.suspects, self.unconfirmed,
                  self.dropped, self.told_of):
            d.pop(k, None)
        self.known.pop(k, None)
        self.known_comm.pop(k, None)
        for conf in (*self.known.values(), *self.known_comm.values()):
            conf.discard(k)  # its own verdicts from before are forgotten too
        self.known = {l: c for l, c in self.known.items() if c}
        self.known_comm = {l: c for l, c in self.known_comm.items() if c}
        self._publish_verdicts()
        self._reported_ambiguous = {g for g in self._reported_ambiguous if k not in g}

    def rejoin(self, t: float, x_m: FloatArray, received: Mapping[int, EstimateLike],
               window: float) -> Note:
        """This robot, excluded and back, is a member again from ``t`` (the caller agreed
        it with the team). Every decision is forgotten; the members are those its
        neighbours hold (those of its neighbours that the others still hold), plus itself;
        each other block is the mean of the neighbours' rows
        for it (aligned by id; its own old row if none holds it); its own block is
        y_i = x_{i,m} with U_i = 0; the local accommodation (15)-(18) starts again from
        x_{i,m}. For ``window`` seconds a neighbour's estimate without its block does not
        mean it was excluded (they take it back when its first new estimate reaches them)."""
        x0 = np.asarray(x_m, dtype=np.float64)
        if x0.shape != (self.dim,):
            raise BrainError(f"x_m must have shape ({self.dim},), got {x0.shape}")
        heard = {j: e for j in self._topology_neighbours if (e := received.get(j)) is not None}
        # A neighbour that the other neighbours no longer hold (excluded meanwhile: a robot
        # that learnt it was excluded parks and may still hold the whole team) does not
        # speak for the team's members.
        got = [e for j, e in heard.items()
               if all(j in o.members for k, o in heard.items() if k != j)] or list(heard.values())
        members = tuple(sorted({q for e in got for q in e.members} | {self.id}))
        bad = [q for q in members if q not in self.thresholds.constant]
        if bad:
            raise BrainError(f"robot {self.id}: no threshold for members {bad}")
        old = self._index
        y = np.zeros((len(members), self.dim))
        U = np.zeros_like(y)
        for p, q in enumerate(members):
            if q == self.id:
                y[p] = x0
                continue
            rows = [e.y_hat[e.members.index(q)] for e in got if q in e.members]
            if rows:
                y[p] = np.mean(rows, axis=0)
            elif q in old:
                y[p] = self.y_hat[old[q]]
            if q in old:
                U[p] = self.U[old[q]]
        self.y_hat, self.U = y, U
        self.last_residual = np.zeros_like(y)
        for d in (self.isolated, self.cause, self._pending, self.suspects, self.unconfirmed,
                  self.dropped, self.known, self.known_comm, self.expected, self.told_of):
            d.clear()
        self._publish_verdicts()
        self._reported_ambiguous = set()
        self.excluded_at = None
        self.heard = dict.fromkeys(members, t)
        self.neighbours = tuple(j for j in self._topology_neighbours if j in members)
        self._scale = max(1.0, len(self.neighbours) / self._degree0) if self.heal else 1.0
        self._z = x0.tolist()
        self._e_int = np.zeros(self.dim)
        self._e_filt = [0.0] * self.dim
        self._phi_raw = np.zeros(self.dim)
        self.phi_hat = np.zeros(self.dim)
        self.t_fault = None
        self.rejoined = {self.id: t}
        self._back = {self.id: set()}
        self._rejoining_until = t + window
        self._quiet_until = t + self._warmup
        self._set_members(members)
        self._update_components(t, None)
        return Note(self.id, "rejoined", (self.id,), t)


def _merge_ids(known: dict[int, set[int]], l: int, ids: tuple[int, ...]) -> bool:
    """Add ``ids`` to what is known of ``l``; True if that taught anything new."""
    mine = known.get(l)
    if mine is None:
        known[l] = set(ids)
        return True
    if mine.issuperset(ids):
        return False
    mine.update(ids)
    return True


def _holds_since(est: EstimateLike, k: int, since: float) -> bool:
    """``est`` holds a block for ``k`` that it has heard of at ``since`` or later (one from
    after k's return, never one kept from before its exclusion)."""
    members = est.members
    if k not in members:
        return False
    hb = est.heard
    return len(hb) == len(members) and hb[members.index(k)] >= since


@dataclass(frozen=True, slots=True)
class _Verdictless:
    """An estimate whose verdicts about one robot are left out (they predate its return)."""

    members: tuple[int, ...]
    y_hat: FloatArray
    verdicts: Verdicts
    heard: tuple[float, ...]
    links: tuple[int, ...]


def _without_verdicts_on(est: EstimateLike, l: int) -> EstimateLike:
    if not any(v[0] == l for v in est.verdicts):
        return est
    return _Verdictless(est.members, est.y_hat, tuple(v for v in est.verdicts if v[0] != l),
                        est.heard, est.links)
