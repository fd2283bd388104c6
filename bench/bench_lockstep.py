"""Lockstep distributed run versus the in-process runner, side by side, on one scenario.

The same scenario and seed, once in-process and once as one OS process per robot plus the
plant over a Zenoh router on 127.0.0.1 (lockstep clock); reports each one's real-time factor
(simulated seconds per wall second, process start-up excluded), their ratio, and whether
the two runs made the same decisions (they must: lockstep is bit-for-bit the in-process run).

A lockstep team's processes link to each other directly (peers; the router stays for
discovery and liveliness: cli/launch/launcher.py ``child_settings``). ``--via-router`` adds,
side by side in the same run, lockstep with every process a client of the router (each
message two hops, as a ``--secure`` team and real time run), alternating with the direct
run for ``--rounds`` rounds, with the load average on every row.

    python bench/bench_lockstep.py [--duration 160] [--robots 5] [--json]
    python bench/bench_lockstep.py --duration 40 --via-router --rounds 3
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

from fdir.cli.launch import launcher as ln
from fdir.cli.procs.runspec import Mode
from fdir.cli.runners.distributed import run_distributed
from fdir.cli.runners.inprocess import run_inprocess
from fdir.cli.runners.result import RunResult
from fdir.cli.runners.summary import summarise
from fdir.cli.scenario.calibrate import resolve_thresholds
from fdir.cli.scenario.model import Scenario, load_scenario, packaged_scenario
from fdir.cli.scenario.overrides import apply_overrides
from fdir.netem.zconfig import ZenohSettings, free_port


@dataclass
class Row:
    round: int
    links: str  # "direct" or "via router"
    lockstep_rtf: float
    ms_per_step: float
    ratio: float  # in-process wall / this run's wall
    same_decisions: bool
    load_before: float
    load_after: float


SAME = ("isolations", "resizes", "final_members", "task_error", "phi_hat_rms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(packaged_scenario("paper_experiment")))
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--robots", type=int, default=None)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--via-router", action="store_true",
                    help="also run lockstep with every process a client of the router")
    ap.add_argument("--rounds", type=int, default=1)
    args = ap.parse_args()
    sc = apply_overrides(load_scenario(args.scenario), duration=args.duration, robots=args.robots)
    th = resolve_thresholds(sc)
    ids = sc.ids
    table = tuple(tuple(th[i].constant[k] for k in ids) for i in ids)
    load0 = os.getloadavg()[0]
    inproc = run_inprocess(sc, th, seed=args.seed)
    load1 = os.getloadavg()[0]
    a = summarise(sc, inproc)
    steps = round(sc.duration / sc.dt)
    rows: list[Row] = []
    variants = ("direct", "via router") if args.via_router else ("direct",)
    for rnd in range(args.rounds):
        for links in variants:
            l0 = os.getloadavg()[0]
            dist = _lockstep(sc, table, args.seed, via_router=links == "via router")
            b = summarise(sc, dist, mode="lockstep")
            rows.append(Row(rnd, links, round(sc.duration / dist.wall_s, 2),
                            round(1e3 * dist.wall_s / steps, 3),
                            round(inproc.wall_s / dist.wall_s, 3),
                            all(a[k] == b[k] for k in SAME),
                            round(l0, 2), round(os.getloadavg()[0], 2)))
    direct = [r for r in rows if r.links == "direct"]
    out = {
        "scenario": sc.name,
        "robots": len(ids),
        "duration_s": sc.duration,
        "inprocess_rtf": round(sc.duration / inproc.wall_s, 1),
        "lockstep_rtf": statistics.median(r.lockstep_rtf for r in direct),
        "ratio": statistics.median(r.ratio for r in direct),
        "same_decisions": all(r.same_decisions for r in rows),
        "load": {"before": round(load0, 2), "after_inprocess": round(load1, 2),
                 "after_lockstep": round(os.getloadavg()[0], 2)},
        "rows": [asdict(r) for r in rows],
    }
    if args.via_router:
        via = [r for r in rows if r.links == "via router"]
        out["direct_over_via_router"] = round(statistics.median(
            d.lockstep_rtf / v.lockstep_rtf for d, v in zip(direct, via, strict=True)), 3)
    if args.json:
        print(json.dumps(out))
        return
    print(f"{sc.name}: {len(ids)} robots, {sc.duration:g} s simulated, seed {args.seed}")
    print(f"  in-process          {out['inprocess_rtf']:8.1f} x real time"
          f"   (load {load0:.1f} -> {load1:.1f})")
    for r in rows:
        print(f"  lockstep, {r.links:10s} {r.lockstep_rtf:6.2f} x real time, "
              f"{r.ms_per_step:.2f} ms a step; same decisions {r.same_decisions}   "
              f"(round {r.round}, load {r.load_before:.1f} -> {r.load_after:.1f})")
    print(f"  lockstep (direct) / in-process speed {out['ratio']:.3f}; same decisions: "
          f"{out['same_decisions']}")
    if args.via_router:
        print(f"  direct / via router speed (median of the rounds' pairs): "
              f"{out['direct_over_via_router']:.3f}")


def _lockstep(sc: Scenario, table: tuple[tuple[float, ...], ...], seed: int, *,
              via_router: bool) -> RunResult:
    """One lockstep run; ``via_router``: every process a client of the router (the links a
    ``--secure`` team has), else the team's own (direct) links."""
    original = ln.child_settings

    def client(endpoint: str, lease_ms: int | None = None, *,
               direct: bool = False) -> ZenohSettings:
        return original(endpoint, lease_ms, direct=False)

    if via_router:
        ln.child_settings = client
    try:
        with tempfile.TemporaryDirectory() as work:
            return run_distributed(sc, table, mode=Mode.LOCKSTEP, seed=seed, port=free_port(),
                                   workdir=Path(work))
    finally:
        ln.child_settings = original

if __name__ == "__main__":
    main()
