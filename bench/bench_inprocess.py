"""Real-time factor of the in-process runner on the paper's experiment, side by side.

In one run, alternating so that all see the same machine load: the in-process runner on its
batch path (cli/engine/batch.py: the whole team's arithmetic as arrays, every decision by
the robots' Brains), the same runner on its reference path (``reference=True``: each
robot's Brain.step and the emulated in-memory transport, as the robot processes run them),
and the naive centralised numpy script (bench/naive_centralised.py). Reports each one's
real-time factor (simulated seconds per wall second, median over the rounds), the ratios to
the script, and the load average with each round. The machine is shared and noisy: trust
the ratios more than any figure. Every round checks that both paths made the same run (the
same isolations, resizes and true states, bit for bit).

    python bench/bench_inprocess.py [--rounds 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import naive_centralised
import numpy as np
from fdir.cli.engine.inprocess import run_inprocess
from fdir.cli.scenario.model import load_scenario, packaged_scenario
from fdir.cli.study.calibrate import resolve_thresholds


def _load() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    sc = load_scenario(packaged_scenario("paper_experiment"))
    thresholds = resolve_thresholds(sc)
    steps = round(sc.duration / sc.dt)
    rtf: dict[str, list[float]] = {"batch": [], "reference": [], "naive": []}
    loads: list[str] = []
    for r in range(args.rounds):
        order = ["batch", "reference", "naive"]
        if r % 2:
            order.reverse()
        runs = {}
        for what in order:
            if what == "naive":
                rtf[what].append(sc.duration / naive_centralised.run(steps=steps, seed=r))
                continue
            t0 = time.perf_counter()
            runs[what] = run_inprocess(sc, thresholds, seed=r, record_truth=True,
                                       reference=what == "reference")
            rtf[what].append(sc.duration / (time.perf_counter() - t0))
        a, b = runs["batch"], runs["reference"]
        assert a.engine["path"] == "batch" and b.engine["path"] == "reference"
        assert any(d.robot == 5 for d in a.isolations)
        assert a.isolations == b.isolations and a.resizes == b.resizes
        assert np.array_equal(a.x, b.x), "the two paths made different runs"
        loads.append(_load())
        if not args.json:
            print(f"round {r}: batch {rtf['batch'][-1]:6.1f}x, reference "
                  f"{rtf['reference'][-1]:6.1f}x, naive {rtf['naive'][-1]:6.1f}x real time  "
                  f"(load average {loads[-1]})", flush=True)
    med = {k: statistics.median(v) for k, v in rtf.items()}
    out = {
        "scenario": sc.name,
        "rounds": args.rounds,
        "batch_rtf": round(med["batch"], 1),
        "reference_rtf": round(med["reference"], 1),
        "naive_rtf": round(med["naive"], 1),
        "ratio": round(med["batch"] / med["naive"], 2),
        "reference_ratio": round(med["reference"] / med["naive"], 2),
        "batch_over_reference": round(med["batch"] / med["reference"], 2),
        "all": {k: [round(x, 1) for x in v] for k, v in rtf.items()},
        "load": loads,
    }
    if args.json:
        print(json.dumps(out))
        return
    print(f"paper_experiment, {sc.duration:g} s simulated at dt = {sc.dt:g} s, "
          f"{args.rounds} rounds (median):")
    print(f"  fdir in-process, batch path      {out['batch_rtf']:8.1f} x real time")
    print(f"  fdir in-process, reference path  {out['reference_rtf']:8.1f} x real time")
    print(f"  naive centralised script         {out['naive_rtf']:8.1f} x real time")
    print(f"  ratio batch / naive              {out['ratio']:8.2f}")
    print(f"  ratio reference / naive          {out['reference_ratio']:8.2f}")
    print(f"  batch / reference                {out['batch_over_reference']:8.2f}")


if __name__ == "__main__":
    main()
