"""What a run records while it runs: the sinks the runner and the processes call each step.

A sink only keeps references or copies into preallocated arrays (no per-step JSON, no I/O):
the recording is written once the run is over (cli/record/recording.py). The in-process
runner's sink (:class:`RunTrace`) is called once per step for the whole team and writes one
row per quantity for all robots at once; a robot process copies its own step
(:meth:`RobotTrace.step`).

Per robot step k it keeps, for replay (cli/record/replay.py):

- the measurement x_{i,m} the brain was stepped on, and its first measurement (the brain's
  initial estimate);
- which message of each neighbour it used: the step of that neighbour's y_hat (the wire
  ``step``/``seq``), or -1 for none;
- the teammates whose liveliness went away and were excluded before that step;

and, for the figures and the score: the input u_i, phi_hat_i, the residual rows ^i r_k (23)
(NaN for non-members), and every ``est_every`` steps the estimate ^i x_hat.
"""

from __future__ import annotations

import itertools
import operator
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from itertools import chain as _chain
from typing import Any, TypeVar, get_args

import numpy as np
from fdir.agents.brain import Brain, Cause, EstimateLike, Isolation, Resize
from fdir.netem.emulator import LINK_STATS_FIELDS
from fdir.netem.wire import YHat
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
AnyArray = NDArray[Any]
IntArray = NDArray[np.int64]

#: An isolation's cause, stored as its index here (numpy archives hold no pickles).
CAUSES: tuple[Cause, ...] = get_args(Cause)

EST_EVERY_S = 0.1  # the estimate is kept at 10 Hz (its error is a figure, not a replay input)


@dataclass
class RobotTrace:
    """One robot's per-step record (rows 0..steps-1; unused rows stay NaN / -1)."""

    robot: int
    ids: tuple[int, ...]
    dim: int
    steps: int
    est_every: int
    x_m0: FloatArray = field(init=False)
    x_m: FloatArray = field(init=False)
    u: FloatArray = field(init=False)
    phi_hat: FloatArray = field(init=False)
    residual: FloatArray = field(init=False)
    used: IntArray = field(init=False)
    x_hat: FloatArray = field(init=False)
    silent: list[tuple[int, int]] = field(default_factory=list)  # (step, robot) excluded
    count: int = 0
    t_fault: float | None = None  # when the robot noticed a local fault (compensation)
    # A process's own decisions (the in-process runner's are in its RunResult).
    isolations: list[Isolation] = field(default_factory=list)
    resizes: list[Resize] = field(default_factory=list)

    def __post_init__(self) -> None:
        n, s, d = len(self.ids), self.steps, self.dim
        self.x_m0 = np.full(d, np.nan)
        self.x_m = np.full((s, d), np.nan)
        self.u = np.full((s, d), np.nan)
        self.phi_hat = np.full((s, d), np.nan)
        self.residual = np.full((s, n, d), np.nan)
        self.used = np.full((s, n), -1, dtype=np.int64)
        self.x_hat = np.full(((s + self.est_every - 1) // self.est_every, n, d), np.nan)
        self._col = {r: p for p, r in enumerate(self.ids)}
        self._full = self.ids
        self._team: RunTrace | None = None  # in-process: its rows come from the team's sink

    def unfilled(self, steps: int) -> None:
        """Arrays of ``steps`` rows left unfilled (``np.empty``), for a writer that sets
        every element of every row it uses (:meth:`RunTrace.flush`): no NaN / -1 fill
        pass over ~3 MB per robot that the writer would overwrite anyway."""
        n, d, e = len(self.ids), self.dim, self.est_every
        self.x_m, self.u, self.phi_hat = (np.empty((steps, d)) for _ in range(3))
        self.residual = np.empty((steps, n, d))
        self.used = np.empty((steps, n), dtype=np.int64)
        self.x_hat = np.empty(((steps + e - 1) // e, n, d))
        self.steps = steps

    def start(self, x_m0: FloatArray) -> None:
        self.x_m0[:] = x_m0

    def exclude(self, k: int, robot: int) -> None:
        self.silent.append((k, robot))

    def step(self, k: int, x_m: FloatArray, used: Mapping[int, int], brain: Brain,
             u: FloatArray) -> None:
        """After ``brain.step(k dt, x_m, inbox)``: ``used`` is the inbox's step per sender."""
        if k >= self.steps:  # a run until stopped (fdir up --record) outgrew its arrays
            self._grow(k)
        self.x_m[k] = x_m
        self.u[k] = u
        self.phi_hat[k] = brain.phi_hat
        col = self._col
        row = self.used[k]
        for j, s in used.items():
            row[col[j]] = s
        if brain.members == self._full:
            self.residual[k] = brain.last_residual
            if k % self.est_every == 0:
                self.x_hat[k // self.est_every] = brain.y_hat + brain.U
        else:
            idx = [col[m] for m in brain.members]
            self.residual[k, idx] = brain.last_residual
            if k % self.est_every == 0:
                self.x_hat[k // self.est_every, idx] = brain.y_hat + brain.U
        self.count = k + 1
        if self.t_fault is None and brain.t_fault is not None:
            self.t_fault = brain.t_fault

    def _grow(self, k: int) -> None:
        """A run until stopped: double the arrays (amortised; never in a fixed-length run)."""
        new = max(2 * self.steps, k + 1, 1024)
        old = self.steps
        pad = new - old

        def more(a: AnyArray, fill: float | int) -> AnyArray:
            ext = np.full((pad, *a.shape[1:]), fill, dtype=a.dtype)
            return np.concatenate([a, ext])

        self.x_m, self.u, self.phi_hat = more(self.x_m, np.nan), more(self.u, np.nan), more(
            self.phi_hat, np.nan)
        self.residual = more(self.residual, np.nan)
        self.used = more(self.used, -1)
        rows = (new + self.est_every - 1) // self.est_every - self.x_hat.shape[0]
        if rows > 0:
            self.x_hat = np.concatenate(
                [self.x_hat, np.full((rows, *self.x_hat.shape[1:]), np.nan)])
        self.steps = new

    def trimmed(self) -> RobotTrace:
        """The rows actually stepped."""
        if self._team is not None:
            self._team.flush()
        k = self.count
        out = RobotTrace(self.robot, self.ids, self.dim, 0, self.est_every)  # views below
        out.steps = k
        out.x_m0 = self.x_m0
        out.x_m, out.u, out.phi_hat = self.x_m[:k], self.u[:k], self.phi_hat[:k]
        out.residual, out.used = self.residual[:k], self.used[:k]
        out.x_hat = self.x_hat[: (k + self.est_every - 1) // self.est_every]
        out.silent = list(self.silent)
        out.count = k
        out.t_fault = self.t_fault
        return out

    # ---- a process's part, saved for the launcher to merge (cli/record/parts.py)
    def to_npz(self) -> dict[str, AnyArray]:
        t = self.trimmed()
        return {
            "robot": np.array([t.robot]), "ids": np.array(t.ids), "est_every": np.array(
                [t.est_every]), "x_m0": t.x_m0, "x_m": t.x_m, "u": t.u, "phi_hat": t.phi_hat,
            "residual": t.residual, "used": t.used, "x_hat": t.x_hat,
            "silent": np.array(t.silent, dtype=np.int64).reshape(-1, 2),
            "t_fault": np.array([np.nan if t.t_fault is None else t.t_fault]),
            "isolations": np.array([[d.robot, d.t] for d in self.isolations],
                                   dtype=np.float64).reshape(-1, 2),
            "isolation_causes": np.array([CAUSES.index(d.cause) for d in self.isolations],
                                         dtype=np.int64),
            "resizes": np.array([[z.removed, z.t] for z in self.resizes],
                                dtype=np.float64).reshape(-1, 2),
        }

    @classmethod
    def from_npz(cls, z: Mapping[str, AnyArray]) -> RobotTrace:
        ids = tuple(int(v) for v in z["ids"])
        x_m = np.asarray(z["x_m"], dtype=np.float64)
        out = cls(int(z["robot"][0]), ids, x_m.shape[1], 0, int(z["est_every"][0]))
        out.x_m0 = np.asarray(z["x_m0"], dtype=np.float64)
        out.x_m, out.u = x_m, np.asarray(z["u"], dtype=np.float64)
        out.phi_hat = np.asarray(z["phi_hat"], dtype=np.float64)
        out.residual = np.asarray(z["residual"], dtype=np.float64)
        out.used = np.asarray(z["used"], dtype=np.int64)
        out.x_hat = np.asarray(z["x_hat"], dtype=np.float64)
        out.silent = [(int(a), int(b)) for a, b in np.asarray(z["silent"]).reshape(-1, 2)]
        out.steps = out.count = x_m.shape[0]
        tf = float(z["t_fault"][0])
        out.t_fault = None if np.isnan(tf) else tf
        if "isolations" in z:
            # Recordings made before causes were stored: "residual", as they were read.
            causes = (z["isolation_causes"] if "isolation_causes" in z
                      else np.zeros(len(z["isolations"]), dtype=np.int64))
            out.isolations = [Isolation(out.robot, int(r), float(t), CAUSES[int(c)])
                              for (r, t), c in zip(z["isolations"], causes, strict=True)]
            members = list(ids)
            pairs = [(int(r), float(t)) for r, t in z["resizes"]]
            for r, t in pairs:
                # One resize drops every robot of the same step (the brain's records).
                gone = {q for q, tq in pairs if tq == t}
                members = [m for m in members if m not in gone]
                out.resizes.append(Resize(out.robot, r, t, tuple(members)))
        return out


_JOIN: Callable[[list[Any]], bytes] = b"".join  # arrays' buffers (ndarray is not typed a Buffer)
_RESIDUAL = operator.attrgetter("last_residual")
_PHI_HAT = operator.attrgetter("phi_hat")


def used_steps(received: Mapping[int, EstimateLike]) -> dict[int, int]:
    """The wire step of each estimate a robot is about to use (a process's snapshot)."""
    return {j: e.step for j, e in received.items() if isinstance(e, YHat)}


def est_every(dt: float) -> int:
    return max(1, round(EST_EVERY_S / dt))


class RunTrace:
    """The in-process runner's sink: every robot's trace, filled from team-wide rows.

    ``x`` (truth) comes from the run's result; ``phi`` is the plant's fault after step k
    (the value the summary's phi_hat tracking compares with).

    It is called once per step (:meth:`team_step`), after every robot and the plant have
    stepped, and writes the whole team's step as one row: the measurements, the inputs,
    the plant's phi, every brain's phi_hat and residual rows, joined from the arrays'
    buffers (``bytes.join``) and copied with one memoryview assignment; every ``est_every``
    steps x_hat (one ``np.concatenate`` into its row); and the inbox steps of every robot,
    appended to one growing list (one ``list.extend`` of a chain of the inboxes' live value
    views). Robot by robot (:meth:`flush`, before the traces are read)
    those rows are cut into each :class:`RobotTrace`. Rows of a brain follow its members:
    each step where any brain's members changed (a resize, a rejoin) starts a new layout.

    Measured (Dec 13, cachegrind's instruction counts, which load does not change): a
    numpy assignment costs some 3,000 to 5,000 instructions whatever its size, so the
    cost is the number of array operations per step, not the bytes. The previous version
    (3 row assignments and 2 concatenates of 5 arrays: 13 copies) added 69,700
    instructions per step to the plain run's 1,581,500 (4.4 %); its copies alone cost
    about 37,000, the join about 7,800. Keeping references and copying them every 64 steps
    saved only 5,000 instructions per step and doubled the extra D1 cache misses (each
    kept array is new memory): dropped. Then (second pass, same measure, 1,000 steps from
    step 500 of the paper experiment, plain run 1,580,700 per step): the sink added 44,400;
    the link counters as plain tuples (``counter_rows``, not a pydantic model per link
    every simulated second), the inbox steps onto a list, and the t_fault watch as a plain
    loop bring it to 35,800. What is left: the join (about 17,700: numpy builds the buffer
    info of each fresh array), the inboxes (5,500), the call and the plant's phi copy.
    """

    def __init__(self, ids: tuple[int, ...], dim: int, dt: float, steps: int) -> None:
        every = est_every(dt)
        n = len(ids)
        self.robots = {i: RobotTrace(i, ids, dim, 0, every) for i in ids}
        for tr in self.robots.values():
            tr.unfilled(steps)  # flush sets every element of the rows it cuts
            tr._team = self
        self.ids = ids
        self.dim = dim
        self.every = every
        # One row per step holds the whole team's step, in this order: the plant's
        # measurements x_m, the inputs u the robots sent, the plant's fault phi, every
        # brain's phi_hat, then every brain's residual rows (members) one after another.
        # It is filled here, at once: left to np.empty, its pages would fault in one by one
        # during the run, which costs more (measured: ~0.1 s per 160 s run under load).
        nd = n * dim
        self._row = np.full((steps, 4 * nd + n * n * dim), np.nan)
        self._views()
        self._stride = self._row.shape[1] * 8  # bytes per step
        self._head = 4 * nd * 8  # bytes of a row before its residual rows
        self._nbytes = self._head  # bytes of a row in the current layout
        self._links: list[tuple[float, dict[str, dict[str, int]]]] = []
        self._link_rows: list[tuple[float, list[tuple[str, tuple[int, ...]]]]] = []
        # Every est_every-th step: every brain's x_hat (members).
        self._xh = np.full(((steps + every - 1) // every, n * n, dim), np.nan)
        self._used: list[int] = []  # steps _k0.._k1-1, each robot's senders in order
        self._members: list[tuple[int, ...]] = []  # every brain's members, the current layout
        self._rows = 0  # residual rows of the current layout
        self._layouts: list[tuple[int, tuple[tuple[int, ...], ...]]] = []  # (from step, members)
        self._width = -1  # inbox senders of the current layout
        self._widths: list[tuple[int, tuple[int, ...]]] = []  # (from step, senders per robot)
        self._k0 = 0  # the first step not yet cut into the robots' traces
        self._k1 = 0  # one past the last step recorded
        self._brains: list[Brain] = []
        self._inboxes: list[Mapping[int, int]] = []
        self._unnoticed: list[tuple[RobotTrace, Brain]] = []
        self._watched: list[Brain] = []
        self._values: list[Any] = []

    def _views(self) -> None:
        """The team's arrays, as views of the rows' columns; the rows as bytes."""
        steps, n, d = self._row.shape[0], len(self.ids), self.dim
        nd = n * d
        self._bytes = self._row.data.cast("B")
        self.x_m = self._row[:, :nd].reshape(steps, n, d)  # the plant's measurements
        self.u = self._row[:, nd:2 * nd].reshape(steps, n, d)  # the inputs the robots sent
        self._phi = self._row[:, 2 * nd:3 * nd].reshape(steps, n, d)
        self._ph = self._row[:, 3 * nd:4 * nd]
        self._res = self._row[:, 4 * nd:].reshape(steps, n * n, d)

    def __getstate__(self) -> dict[str, Any]:  # copy.deepcopy (InProcessRun.fork)
        state = dict(self.__dict__)
        for name in ("_bytes", "x_m", "u", "_phi", "_ph", "_res"):
            del state[name]  # views of _row: made again from the copy's own _row
        state["_values"] = []  # dict views (no copy of them): remade by attach()
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._views()

    def attach(self, brains: Mapping[int, Brain], used: Mapping[int, Mapping[int, int]]) -> None:
        """The runner's brains and each robot's inbox steps per sender (``used[i]``: the
        same mapping for the whole run, updated in place, which only ever gains senders,
        in the order they were first heard; cli/engine/exchange.py). Inboxes change only
        when the runner delivers, before the robots step: so after every robot stepped,
        ``used[i]`` is still what robot i used."""
        self._brains = [brains[i] for i in self.ids]
        self._inboxes = [used[i] for i in self.ids]
        self._values = [d.values() for d in self._inboxes]  # live views of the mappings
        self._unnoticed = [(tr, b) for tr, b in zip(self.robots.values(), self._brains,
                                                    strict=True) if tr.t_fault is None]
        self._watched = [b for _tr, b in self._unnoticed]

    def team_step(self, k: int, x_m: FloatArray, u: FloatArray, phi: FloatArray,
                  team: tuple[FloatArray, FloatArray, FloatArray, FloatArray] | None = None,
                  ) -> None:
        """After step ``k`` (t = k dt) of every robot and of the plant: ``x_m`` the
        measurements the robots were stepped on, ``u`` their inputs, ``phi`` the plant's
        fault (rows in ``ids`` order). ``team`` (the in-process batch, when every robot
        holds every member and is in its arrays): every brain's phi_hat, residuals, y_hat
        and U as (N, n), (N, N, n), (N, N, n), (N, N, n) arrays in id order, the very values
        the brains hold, so the row is made from 5 buffers instead of 2 N + 3 and nothing
        needs writing back into the brains."""
        brains = self._brains
        members = [b.members for b in brains]  # (cheaper than a map of an attrgetter)
        if members != self._members:  # a tuple equals itself at once: cheap while unchanged
            self._members = members
            self._rows = sum(len(m) for m in members)
            self._nbytes = self._head + self._rows * self.dim * 8
            self._layouts.append((k, tuple(members)))
        # The step's row, made by one bytes.join of the arrays' buffers and copied with one
        # memoryview assignment: one array operation per step instead of one per array (a
        # numpy assignment costs some 5,000 instructions, whatever its size). A buffer of
        # another size than the layout's (an array not float64) is a ValueError here, and a
        # non-contiguous array a BufferError: never a silently wrong row.
        o = k * self._stride
        self._bytes[o:o + self._nbytes] = _JOIN(
            [x_m, u, phi, *map(_PHI_HAT, brains), *map(_RESIDUAL, brains)] if team is None
            else [x_m, u, phi, team[0], team[1]])
        # t_fault: the first local fault each robot noticed (a plain loop over the robots
        # that have not: 1,300 instructions, against 4,000 for a map and a list compare).
        for b in self._watched:
            if b.t_fault is not None:
                self._noticed()
                break
        used = self._used
        n0 = len(used)
        # Every robot's inbox steps, in ids order, onto a list (the ints themselves are the
        # inboxes'): 5,500 instructions a step, against 9,900 for array('q').extend.
        used.extend(_chain(*self._values))
        if len(used) - n0 != self._width:
            self._width = len(used) - n0
            self._widths.append((k, tuple(len(d) for d in self._inboxes)))
        if k % self.every == 0:  # x_hat = y_hat + U, and U is updated in place: sum it now
            row = self._xh[k // self.every, : self._rows]
            if team is None:
                np.concatenate([b.y_hat for b in brains], out=row)
                row += np.concatenate([b.U for b in brains])
            else:
                np.add(team[2].reshape(row.shape), team[3].reshape(row.shape), out=row)
        self._k1 = k + 1

    def _noticed(self) -> None:
        for tr, b in list(self._unnoticed):
            if b.t_fault is not None:
                tr.t_fault = b.t_fault
                self._unnoticed.remove((tr, b))
        self._watched = [b for _tr, b in self._unnoticed]

    @property
    def phi(self) -> FloatArray:
        """The plant's fault after each step (steps, robots, dim)."""
        return np.ascontiguousarray(self._phi)

    def flush(self) -> None:
        """Cut the team's rows since the last flush into the robots' traces."""
        a, b = self._k0, self._k1
        if b <= a:
            return
        d, every = self.dim, self.every
        traces = list(self.robots.values())
        for tr in traces:
            if b > tr.steps:
                tr._grow(b - 1)
        for p, tr in enumerate(traces):
            tr.x_m[a:b] = self.x_m[a:b, p]
            tr.u[a:b] = self.u[a:b, p]
            tr.phi_hat[a:b] = self._ph[a:b, p * d:(p + 1) * d]
        for s, e, members in _spans(self._layouts, a, b):
            qs, qe = -(-s // every), -(-e // every)  # the x_hat rows of steps s..e-1
            off = 0
            for tr, m in zip(traces, members, strict=True):
                if m == tr.ids:
                    tr.residual[s:e] = self._res[s:e, off:off + len(m)]
                    tr.x_hat[qs:qe] = self._xh[qs:qe, off:off + len(m)]
                else:  # a non-member's rows are NaN
                    cols = [tr._col[r] for r in m]
                    rest = [c for c in range(len(tr.ids)) if c not in cols]
                    tr.residual[s:e, cols] = self._res[s:e, off:off + len(m)]
                    tr.residual[s:e, rest] = np.nan
                    tr.x_hat[qs:qe, cols] = self._xh[qs:qe, off:off + len(m)]
                    tr.x_hat[qs:qe, rest] = np.nan
                off += len(m)
        logged = np.array(self._used, dtype=np.int64)  # steps a..b-1
        q = 0
        for s, e, widths in _spans(self._widths, a, b):
            total = sum(widths)
            rows = logged[q:q + (e - s) * total].reshape(e - s, total)
            q += (e - s) * total
            off = 0
            for tr, w, inbox in zip(traces, widths, self._inboxes, strict=True):
                senders = [tr._col[j] for j in itertools.islice(inbox, w)]
                if w:
                    tr.used[s:e, senders] = rows[:, off:off + w]
                rest = [c for c in range(len(tr.ids)) if c not in senders]
                tr.used[s:e, rest] = -1  # not heard from (yet): no message used
                off += w
        self._used = []
        for tr in traces:
            tr.count = b
        self._k0 = b

    def link_sample(self, t: float, counters: dict[str, dict[str, int]]) -> None:
        self._links.append((t, counters))

    def link_rows(self, t: float, rows: list[tuple[str, tuple[int, ...]]]) -> None:
        """:meth:`link_sample` from ``TransportExchange.counter_rows`` (made into dicts
        when read: the runner samples every simulated second)."""
        self._link_rows.append((t, rows))

    @property
    def links(self) -> list[tuple[float, dict[str, dict[str, int]]]]:
        """The link counters sampled during the run, (t, {link: counters}) in time order."""
        if self._link_rows:
            names = LINK_STATS_FIELDS
            self._links.extend((t, {k: dict(zip(names, v, strict=True)) for k, v in rows})
                               for t, rows in self._link_rows)
            self._links.sort(key=_first_float)
            self._link_rows = []
        return self._links


def _first_float(row: tuple[float, Any]) -> float:
    return row[0]


_Layout = TypeVar("_Layout")


def _spans(changes: list[tuple[int, _Layout]], a: int, b: int) -> list[tuple[int, int, _Layout]]:
    """The parts of steps a..b-1 under each layout (``changes``: (first step, layout))."""
    out = []
    for n, (start, layout) in enumerate(changes):
        end = changes[n + 1][0] if n + 1 < len(changes) else b
        s, e = max(a, start), min(b, end)
        if s < e:
            out.append((s, e, layout))
    return out
