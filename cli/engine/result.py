"""What a run produced: one result type for every runner, and the one way to build it.

The in-process runner (fdir.cli.engine.inprocess) and the distributed one
(fdir.cli.launch.distributed) collect the same raw record, each in its own way: the true
states, the decisions (isolations, resizes), each robot's final members, and phi_hat next to
the applied fault phi for the robots whose faults are to be compensated. :func:`build_result`
derives everything else from it (the reference team over time, phi_hat - phi, the time
axis), so both runners give the same RunResult for the same record, and the summary
(fdir.cli.study.summary) is the same JSON whichever ran.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np
from fdir.agents.brain import Isolation, Note, Resize
from fdir.agents.formation import CentroidPath
from fdir.cli.scenario.model import Scenario
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

COMPENSATION_SETTLE_S = 5.0
"""phi_hat tracking is scored from this long after a compensated fault starts."""


@dataclass
class RunResult:
    scenario: Scenario
    seed: int
    ids: tuple[int, ...]
    times: FloatArray
    x: FloatArray  # (steps + 1, N, n) true positions; (0, N, n) when not recorded
    isolations: list[Isolation]
    resizes: list[Resize]
    final_members: dict[int, tuple[int, ...]]
    phi_err: dict[int, tuple[float, FloatArray]]  # robot -> (t_from, (steps, n) phi_hat - phi)
    team_members: list[tuple[float, tuple[int, ...]]]  # reference team over time
    wall_s: float
    link_counters: dict[str, dict[str, int]] = field(default_factory=dict)
    thresholds_source: str = "calibrated"
    # Realtime runs: each robot's tick lateness (p50, p99, max) in seconds.
    lateness: dict[int, tuple[float, float, float]] = field(default_factory=dict)
    # Ambiguous detections, unconfirmed isolations, exclusions, cuts, healing (Note kinds).
    notes: list[Note] = field(default_factory=list)
    # Each robot's neighbours at the end (healing changes them).
    final_neighbours: dict[int, tuple[int, ...]] = field(default_factory=dict)
    # In-process runs ended by a ``stop`` hook before ``scenario.duration``: the time reached.
    stopped_at: float | None = None
    # In-process runs: which path stepped the team ("batch" or "reference", and why), and
    # on the batch how many robot-steps its Brains took (cli/engine/batch.py).
    engine: dict[str, object] = field(default_factory=dict)
    # (steps + 1, N) true headings, for a body that has them (the unicycle), when recorded.
    heading: FloatArray | None = None


def expected_faulty(sc: Scenario) -> list[int]:
    """Robots whose faults the scheme should isolate (not compensate)."""
    return sorted({f.robot for f in sc.faults if sc.expect(f) == "isolate"})


def healthy_ids(sc: Scenario) -> list[int]:
    bad = set(expected_faulty(sc))
    return [i for i in sc.ids if i not in bad]


def reference_robot(sc: Scenario) -> int:
    """The healthy robot whose member list stands for "the team" in the task error."""
    healthy = healthy_ids(sc)
    return min(healthy) if healthy else sc.ids[0]


def compensated(sc: Scenario) -> dict[int, float]:
    """Robot -> the time from which its phi_hat tracking is scored, for every robot whose
    actuator fault the scheme should compensate (a sensor bias has no phi to track)."""
    return {
        f.robot: f.t_start + COMPENSATION_SETTLE_S
        for f in sc.faults
        if sc.expect(f) == "compensate" and f.kind != "sensor_bias"
    }


def build_result(
    sc: Scenario,
    *,
    seed: int,
    steps: int,
    x: FloatArray,
    isolations: Iterable[Isolation],
    resizes: Iterable[Resize],
    final_members: Mapping[int, tuple[int, ...]],
    phi_hat: Mapping[int, FloatArray],
    phi: Mapping[int, FloatArray],
    wall_s: float,
    link_counters: Mapping[str, Mapping[str, int]],
    thresholds_source: str,
    lateness: Mapping[int, tuple[float, float, float]] | None = None,
    notes: Iterable[Note] = (),
    final_neighbours: Mapping[int, tuple[int, ...]] | None = None,
    heading: FloatArray | None = None,
) -> RunResult:
    """The RunResult of a run of ``steps`` steps.

    ``phi_hat[r]`` and ``phi[r]`` are (steps, n) for every robot of :func:`compensated`;
    when they differ in length (realtime: the robot's and the plant's step counts may
    differ by a tick or two) the shorter one counts. Decisions are ordered by (t, robot).
    """
    ids = sc.ids
    isolations = sorted(isolations, key=lambda d: (d.t, d.by))
    resizes = sorted(resizes, key=lambda z: (z.t, z.by))
    ref = reference_robot(sc)
    team_members: list[tuple[float, tuple[int, ...]]] = [(0.0, ids)]
    team_members += [(z.t, z.members) for z in resizes if z.by == ref]
    phi_err: dict[int, tuple[float, FloatArray]] = {}
    for r, t_from in compensated(sc).items():
        m = min(len(phi_hat[r]), len(phi[r]))
        phi_err[r] = (t_from, phi_hat[r][:m] - phi[r][:m])
    return RunResult(
        scenario=sc,
        seed=seed,
        ids=ids,
        times=np.arange(steps + 1, dtype=np.float64) * sc.dt,
        x=x,
        isolations=isolations,
        resizes=resizes,
        final_members={i: tuple(final_members[i]) for i in ids},
        phi_err=phi_err,
        team_members=team_members,
        wall_s=wall_s,
        link_counters={k: dict(v) for k, v in sorted(link_counters.items())},
        thresholds_source=thresholds_source,
        lateness=dict(sorted((lateness or {}).items())),
        notes=sorted(notes, key=lambda n: (n.t, n.by)),
        final_neighbours=dict(final_neighbours or {}),
        heading=heading,
    )


def task_errors(sc: Scenario, res: RunResult, window: float = 20.0) -> tuple[float, float]:
    """(centroid_rms, formation_rms) over the last ``window`` seconds, in metres.

    The team at time t is the reference healthy robot's member list then; the centroid error
    is ||mean_k x_k - sigma_1d(t)||, the formation error the RMS over members of
    ||(x_k - mean x) - offset_k|| (the polygon slot of k), both RMS over time.
    """
    path = CentroidPath(sc.path, sc.dim)
    t_from = max(0.0, sc.duration - window)
    c_sq: list[float] = []
    f_sq: list[float] = []
    idx = {r: p for p, r in enumerate(res.ids)}
    changes = res.team_members
    for k, t in enumerate(res.times):
        if t < t_from - 1e-9:
            continue
        team = changes[0][1]
        for when, members in changes:
            if when <= t + 1e-9:
                team = members
        rows = res.x[k, [idx[r] for r in team]]
        centre = rows.mean(axis=0)
        c_sq.append(float(np.sum((centre - path(float(t))[0]) ** 2)))
        off = sc.formation.offsets(len(team), sc.dim)
        f_sq.append(float(np.mean(np.sum((rows - centre - off) ** 2, axis=1))))
    return float(np.sqrt(np.mean(c_sq))), float(np.sqrt(np.mean(f_sq)))
