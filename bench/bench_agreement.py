"""Issue 8's acceptance grid: the paper's experiment with the 'agreement' resize, per seed.

For each network condition (ideal; delay 100 ms + loss 20 %, the worst the issue names) and
each seed, one in-process run of scenarios/paper_experiment.toml with
``[detection] resize = "agreement"``; optionally the paper's rule side by side. Per run:

- ``resize_last_s``: from robot 5's stop to the last healthy robot's drop of robot 5
  (every healthy robot has resized), and ``resize_after_iso_s``: from the last healthy
  robot's own isolation of robot 5 to that last drop;
- false alarms, and whether every healthy robot isolated robot 5 (correct isolation);
- whether every healthy robot ends with the same members;
- ``headroom``: the largest ||r_k|| / mu_k seen after the first resize, over healthy robots
  about healthy members: below 1 means the thresholds calibrated for the team of five still
  hold for the team of four (docs/scheme.md §6; a value near 1 would be a false alarm waiting).

Prints p50/p95 per condition (and policy) with the load average; the machine is shared, so
these are outcomes of deterministic runs (load cannot change them), only ``wall_s`` is not.

    python bench/bench_agreement.py [--seeds 20] [--jobs 2] [--paper] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np
from fdir.agents.brain import Brain
from fdir.cli.engine.inprocess import Recorder, run_inprocess
from fdir.cli.scenario.model import Scenario, load_scenario, packaged_scenario
from fdir.cli.scenario.overrides import apply_overrides
from fdir.cli.study.calibrate import resolve_thresholds
from fdir.cli.study.summary import summarise

CONDITIONS = {"ideal": (), "delay100_loss20": ("delay=100ms,loss=20%",)}
FAULTY = 5


def scenario(net: tuple[str, ...], policy: str) -> Scenario:
    sc = load_scenario(packaged_scenario("paper_experiment"))
    return apply_overrides(sc, net=net, resize=policy)


def one(args: tuple[str, str, int]) -> dict[str, Any]:
    cond, policy, seed = args
    sc = scenario(CONDITIONS[cond], policy)
    thresholds = resolve_thresholds(sc)
    worst = [0.0]
    state = {"resized": False}

    def record(t: float, brains: dict[int, Brain]) -> None:
        if not state["resized"]:
            state["resized"] = any(FAULTY not in b.members for b in brains.values())
            return
        for i, b in brains.items():
            if i == FAULTY or b.excluded_at is not None:
                continue
            ratio = b.residual_norms() / b.threshold(t)
            for p, k in enumerate(b.members):
                if k != FAULTY and ratio[p] > worst[0]:
                    worst[0] = float(ratio[p])

    t0 = time.perf_counter()
    res = run_inprocess(sc, thresholds, seed=seed, recorder=Recorder(record, every=5),
                        record_truth=True)
    wall = time.perf_counter() - t0
    s = summarise(sc, res)
    lat = s["detection_latency"].get(str(FAULTY), {})
    healthy = [i for i in sc.ids if i != FAULTY]
    return {
        "condition": cond, "policy": policy, "seed": seed,
        "resize_last_s": lat.get("resized_last_s", math.inf)
        if lat.get("resized_by") == len(healthy) else math.inf,
        "resize_after_iso_s": lat.get("resize_after_last_isolation_s", math.inf),
        "iso_last_s": lat.get("last_s", math.inf),
        "false_alarms": len(s["false_alarms"]),
        "correct": lat.get("by") == len(healthy) and not s["false_alarms"],
        "agree": s["members_agree"],
        "headroom": round(worst[0], 4),
        "formation_rms": s["task_error"]["formation_rms"],
        "wall_s": round(wall, 2),
    }


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.array(values, dtype=float), q))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--paper", action="store_true", help="also run the paper's rule")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    policies = ["agreement"] + (["paper"] if args.paper else [])
    # Calibrate once per condition up front (cached on disk), not once per worker.
    for cond in CONDITIONS:
        resolve_thresholds(scenario(CONDITIONS[cond], "agreement"))
    jobs = [(c, p, s) for c in CONDITIONS for p in policies for s in range(args.seeds)]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        rows = list(pool.map(one, jobs))
    wall = time.perf_counter() - t0
    cells = []
    for c in CONDITIONS:
        for p in policies:
            rs = [r for r in rows if r["condition"] == c and r["policy"] == p]
            cells.append({
                "condition": c, "policy": p, "runs": len(rs),
                "resize_last_p50_s": round(pct([r["resize_last_s"] for r in rs], 50), 3),
                "resize_last_p95_s": round(pct([r["resize_last_s"] for r in rs], 95), 3),
                "resize_after_iso_p95_s": round(pct([r["resize_after_iso_s"] for r in rs], 95), 3),
                "resize_after_iso_max_s": round(max(r["resize_after_iso_s"] for r in rs), 3),
                "iso_last_p95_s": round(pct([r["iso_last_s"] for r in rs], 95), 3),
                "false_alarms": sum(r["false_alarms"] for r in rs),
                "correct_rate": sum(r["correct"] for r in rs) / len(rs),
                "agree_rate": sum(r["agree"] for r in rs) / len(rs),
                "headroom_max": max(r["headroom"] for r in rs),
                "load_avg": [round(v, 2) for v in os.getloadavg()],
            })
    out = {"seeds": args.seeds, "wall_s": round(wall, 1), "cells": cells, "runs": rows}
    if args.json:
        print(json.dumps(out))
        return
    print(f"paper_experiment, robot 5 stops at 60 s, {args.seeds} seeds per cell, "
          f"{len(rows)} runs in {wall:.0f} s ({args.jobs} jobs)")
    print(f"{'condition':17s} {'policy':9s} {'resize p50':>10s} {'p95':>7s} "
          f"{'after-iso p95':>13s} {'max':>6s} {'FA':>3s} {'correct':>7s} {'agree':>5s} "
          f"{'headroom':>8s}  load")
    for cell in cells:
        print(f"{cell['condition']:17s} {cell['policy']:9s} {cell['resize_last_p50_s']:10.2f} "
              f"{cell['resize_last_p95_s']:7.2f} {cell['resize_after_iso_p95_s']:13.2f} "
              f"{cell['resize_after_iso_max_s']:6.2f} {cell['false_alarms']:3d} "
              f"{cell['correct_rate']:7.0%} {cell['agree_rate']:5.0%} {cell['headroom_max']:8.3f}  "
              f"{cell['load_avg']}")


if __name__ == "__main__":
    main()
