"""What a run records while it runs: the sinks the runner and the processes call each step.

A sink only keeps references or copies into preallocated arrays (no per-step JSON, no I/O):
the recording is written once the run is over (cli/record/mcap_io.py), so a recorded run
costs a few microseconds per robot step.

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

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, get_args

import numpy as np
from fdir.agents.brain import Brain, Cause, EstimateLike, Isolation, Resize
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

    def start(self, x_m0: FloatArray) -> None:
        self.x_m0[:] = x_m0

    def exclude(self, k: int, robot: int) -> None:
        self.silent.append((k, robot))

    def step(self, k: int, x_m: FloatArray, used: Mapping[int, int], brain: Brain,
             u: FloatArray) -> None:
        """After ``brain.step(k dt, x_m, inbox)``: ``used`` is the inbox's step per sender."""
        if k >= self.steps:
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
        k = self.count
        out = RobotTrace(self.robot, self.ids, self.dim, k, self.est_every)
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
            for r, t in z["resizes"]:
                members.remove(int(r))
                out.resizes.append(Resize(out.robot, int(r), float(t), tuple(members)))
        return out


def used_steps(received: Mapping[int, EstimateLike]) -> dict[int, int]:
    """The wire step of each estimate a robot is about to use (a process's snapshot)."""
    return {j: e.step for j, e in received.items() if isinstance(e, YHat)}


def est_every(dt: float) -> int:
    return max(1, round(EST_EVERY_S / dt))


class RunTrace:
    """The in-process runner's sink: every robot's trace and the plant's phi per step.

    ``x`` (truth) comes from the run's result; ``phi`` is the plant's fault after step k
    (the value the summary's phi_hat tracking compares with).
    """

    def __init__(self, ids: tuple[int, ...], dim: int, dt: float, steps: int) -> None:
        every = est_every(dt)
        self.robots = {i: RobotTrace(i, ids, dim, steps, every) for i in ids}
        self.phi = np.full((steps, len(ids), dim), np.nan)
        self.links: list[tuple[float, dict[str, dict[str, int]]]] = []

    def plant_step(self, k: int, phi: FloatArray) -> None:
        self.phi[k] = phi

    def link_sample(self, t: float, counters: dict[str, dict[str, int]]) -> None:
        self.links.append((t, counters))
