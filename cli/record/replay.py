"""Replay: re-run every brain in-process on exactly what the recording says each robot used.

For robot i at step k the recording holds the measurement x_{i,m} it was stepped on and,
for each neighbour j, the step s of the y_hat of j it held (-1: none). Replay rebuilds each
brain from its first measurement and steps it at t = k dt on that measurement and on the
estimate brain j published after its own step s - 1 (s = 0: j's initial estimate). A
realtime run's order of steps across robots is whatever the network made it; replay only
needs each step's inputs to exist, so it advances every robot as far as the estimates it
needs allow, round after round (causality guarantees progress).

The brain is pure and deterministic, so replay reproduces the run's inputs u_i, its
isolations and its resizes bit for bit; where it does not, the recording or the code
changed, and :class:`ReplayResult` says at which robot and step.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from fdir.agents.brain import Brain, Estimate, Isolation, Resize
from fdir.cli.record.recording import Recording
from fdir.cli.scenario.build import make_brain, make_reference


class ReplayError(ValueError):
    """A recording that cannot be replayed (a robot used an estimate nobody produced)."""


@dataclass
class ReplayResult:
    isolations: list[Isolation]
    resizes: list[Resize]
    steps: dict[int, int]
    first_u_mismatch: dict[int, int] = field(default_factory=dict)  # robot -> step
    isolations_match: bool = True
    resizes_match: bool = True

    @property
    def reproduced(self) -> bool:
        return self.isolations_match and self.resizes_match and not self.first_u_mismatch


def _key_iso(d: Isolation) -> tuple[float, int, int, str]:
    return (d.t, d.by, d.robot, d.cause)


def _key_rz(z: Resize) -> tuple[float, int, int]:
    return (z.t, z.by, z.removed)


def replay(rec: Recording) -> ReplayResult:
    sc = rec.scenario
    topo = sc.topology()
    ids = rec.ids
    col = {r: p for p, r in enumerate(ids)}
    th = rec.thresholds_by_robot()
    ref = make_reference(sc)
    brains: dict[int, Brain] = {}
    published: dict[int, dict[int, Estimate]] = {}
    for i, tr in rec.robots.items():
        if np.isnan(tr.x_m0).any():
            raise ReplayError(f"robot {i}: the recording has no first measurement")
        brains[i] = make_brain(sc, topo, i, th[i], tr.x_m0, ref)
        published[i] = {0: brains[i].estimate()}
    k_next = {i: 0 for i in rec.robots}
    silent = {i: {} for i in rec.robots}  # type: dict[int, dict[int, list[int]]]
    for i, tr in rec.robots.items():
        for k, r in tr.silent:
            silent[i].setdefault(k, []).append(r)
    isolations: list[Isolation] = []
    resizes: list[Resize] = []
    mismatch: dict[int, int] = {}
    dt = sc.dt
    pending = {i for i, tr in rec.robots.items() if tr.count > 0}
    while pending:
        progressed = False
        for i in sorted(pending):
            tr, b = rec.robots[i], brains[i]
            k = k_next[i]
            while k < tr.count:
                row = tr.used[k]
                received: dict[int, Estimate] = {}
                blocked = False
                for j in b.neighbours:  # what the brain reads (a dropped robot no longer)
                    s = int(row[col[j]])
                    if s < 0:
                        continue
                    est = published.get(j, {}).get(s)
                    if est is None:
                        if j not in rec.robots or s > rec.robots[j].count:
                            raise ReplayError(
                                f"robot {i} step {k} used robot {j}'s estimate of step {s}, "
                                "which the recording does not have")
                        blocked = True
                        break
                    received[j] = est
                if blocked:
                    break
                t = k * dt
                for r in silent[i].get(k, ()):
                    isolations.extend(b.exclude(r, t))
                res = b.step(t, tr.x_m[k], received)
                if i not in mismatch and not np.array_equal(res.u, tr.u[k]):
                    mismatch[i] = k
                isolations.extend(res.isolations)
                resizes.extend(res.resizes)
                published[i][k + 1] = res.estimate
                k += 1
                progressed = True
            k_next[i] = k
            if k >= tr.count:
                pending.discard(i)
        if not progressed and pending:
            raise ReplayError(f"replay is stuck: robots {sorted(pending)} wait for estimates "
                              "that are never produced (a damaged recording)")
    iso_ok = sorted(isolations, key=_key_iso) == sorted(rec.isolations, key=_key_iso)
    rz_ok = sorted(resizes, key=_key_rz) == sorted(rec.resizes, key=_key_rz)
    return ReplayResult(
        isolations=sorted(isolations, key=_key_iso), resizes=sorted(resizes, key=_key_rz),
        steps=dict(k_next), first_u_mismatch=mismatch, isolations_match=iso_ok,
        resizes_match=rz_ok,
    )
