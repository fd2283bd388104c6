"""Lockstep distributed run versus the in-process runner, side by side, on one scenario.

The same scenario and seed, once in-process and once as one OS process per robot plus the
plant over a Zenoh router on 127.0.0.1 (lockstep clock); reports each one's real-time factor
(simulated seconds per wall second, process start-up excluded), their ratio, and whether
the two runs made the same decisions (they must: lockstep is bit-for-bit the in-process run).

    python bench/bench_lockstep.py [--duration 160] [--robots 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

from fdir.cli.engine.inprocess import run_inprocess
from fdir.cli.launch.distributed import run_distributed
from fdir.cli.procs.runspec import Mode
from fdir.cli.scenario.model import load_scenario, packaged_scenario
from fdir.cli.scenario.overrides import apply_overrides
from fdir.cli.study.calibrate import resolve_thresholds
from fdir.cli.study.summary import summarise
from fdir.netem.zconfig import free_port

SAME = ("isolations", "resizes", "final_members", "task_error", "phi_hat_rms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(packaged_scenario("paper_experiment")))
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--robots", type=int, default=None)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    sc = apply_overrides(load_scenario(args.scenario), duration=args.duration, robots=args.robots)
    th = resolve_thresholds(sc)
    ids = sc.ids
    table = tuple(tuple(th[i].constant[k] for k in ids) for i in ids)
    load0 = os.getloadavg()[0]
    inproc = run_inprocess(sc, th, seed=args.seed)
    load1 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as work:
        dist = run_distributed(
            sc, table, mode=Mode.LOCKSTEP, seed=args.seed, port=free_port(), workdir=Path(work)
        )
    load2 = os.getloadavg()[0]
    a, b = summarise(sc, inproc), summarise(sc, dist, mode="lockstep")
    out = {
        "scenario": sc.name,
        "robots": len(ids),
        "duration_s": sc.duration,
        "inprocess_rtf": round(sc.duration / inproc.wall_s, 1),
        "lockstep_rtf": round(sc.duration / dist.wall_s, 1),
        "ratio": round(inproc.wall_s / dist.wall_s, 3),
        "same_decisions": all(a[k] == b[k] for k in SAME),
        "load": {"before": round(load0, 2), "after_inprocess": round(load1, 2),
                 "after_lockstep": round(load2, 2)},
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{sc.name}: {len(ids)} robots, {sc.duration:g} s simulated, seed {args.seed}")
        print(f"  in-process          {out['inprocess_rtf']:8.1f} x real time"
              f"   (load {load0:.1f} -> {load1:.1f})")
        print(f"  lockstep processes  {out['lockstep_rtf']:8.1f} x real time"
              f"   (load {load1:.1f} -> {load2:.1f})")
        print(
            f"  lockstep / in-process speed {out['ratio']:.3f}; same decisions: "
            f"{out['same_decisions']}"
        )


if __name__ == "__main__":
    main()
