"""Real-time factor of the in-process runner on the paper's experiment, side by side.

In one run, alternating so that both see the same machine load: the in-process runner
(every brain, the plant and the y_hat messages through the emulated in-memory transport) and
the naive centralised numpy script (bench/naive_centralised.py). Reports each one's
real-time factor (simulated seconds per wall second, median over the rounds) and their
ratio. The machine is shared and noisy: trust the ratio more than either figure.

    python bench/bench_inprocess.py [--rounds 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import naive_centralised
from fdir.cli.engine.inprocess import run_inprocess
from fdir.cli.scenario.model import load_scenario, packaged_scenario
from fdir.cli.study.calibrate import resolve_thresholds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    sc = load_scenario(packaged_scenario("paper_experiment"))
    thresholds = resolve_thresholds(sc)
    steps = round(sc.duration / sc.dt)
    ours: list[float] = []
    naive: list[float] = []
    for r in range(args.rounds):
        t0 = time.perf_counter()
        res = run_inprocess(sc, thresholds, seed=r, record_truth=True)
        ours.append(sc.duration / (time.perf_counter() - t0))
        assert any(d.robot == 5 for d in res.isolations)
        naive.append(sc.duration / naive_centralised.run(steps=steps, seed=r))
    out = {
        "scenario": sc.name,
        "rounds": args.rounds,
        "inprocess_rtf": round(statistics.median(ours), 1),
        "naive_rtf": round(statistics.median(naive), 1),
        "ratio": round(statistics.median(ours) / statistics.median(naive), 2),
        "inprocess_rtf_all": [round(v, 1) for v in ours],
        "naive_rtf_all": [round(v, 1) for v in naive],
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"paper_experiment, {sc.duration:g} s simulated at dt = {sc.dt:g} s, "
            f"{args.rounds} rounds (median):"
        )
        print(f"  fdir in-process runner   {out['inprocess_rtf']:8.1f} x real time")
        print(f"  naive centralised script {out['naive_rtf']:8.1f} x real time")
        print(f"  ratio                    {out['ratio']:8.2f}")


if __name__ == "__main__":
    main()
