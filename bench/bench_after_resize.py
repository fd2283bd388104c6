"""Thresholds after a resize (issue 8): carried over from the full team, or calibrated for it.

For a scenario (default: the paper's experiment, 5 robots on a ring), and for each robot l,
fault-free runs on seeds the calibration never used, continued without l from ``--drop``
(every other robot drops l at once: ``Brain.drop``). Per (l, seed) and per rule
(``carry``: the full team's thresholds; ``calibrate``: those calibrated for the team of
N - 1, ``[thresholds] after_resize = "calibrate"``), the largest ||r_k|| / mu_k over the
robots left about the robots left, before and after the drop. Under 1 the thresholds hold;
the calibration seeds reach 1 / margin (0.4) by construction. ``--pairs`` adds the teams
of N - 2 (two robots dropped at once; no table of their own: the full team's carry over).

Also the CPU cost of the N - 1 calibration beside the full team's (both cold, one process).
Prints one row per (team, seed) with the load average: the ratios are deterministic
outcomes (load cannot change them), only the CPU seconds are not.

    python bench/bench_after_resize.py [--scenario paper_experiment] [--seeds 3] [--pairs]
    python bench/bench_after_resize.py --scenario team --drop 12 --seeds 2 --pairs
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import tempfile
import time
from typing import Any

from fdir.cli.scenario.calibrate import (
    cached_after,
    cached_calibration,
    drop_time,
    headroom_after_drop,
    resolve_thresholds,
)
from fdir.cli.scenario.model import load_scenario, packaged_scenario


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="paper_experiment")
    ap.add_argument("--seeds", type=int, default=3, help="seeds 1..N (not calibration seeds)")
    ap.add_argument("--drop", type=float, default=None,
                    help="drop time, s (default: the scenario's first fault, else 60)")
    ap.add_argument("--duration", type=float, default=None,
                    help="run length, s (default: the calibration runs' length)")
    ap.add_argument("--pairs", action="store_true", help="also the teams of N - 2")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    os.environ.setdefault("FDIR_CACHE", tempfile.mkdtemp(prefix="fdir-bench-after-"))
    base = load_scenario(packaged_scenario(args.scenario))
    sc = base.with_overrides(**{"thresholds.after_resize": "calibrate"})
    carry_sc = base.with_overrides(**{"thresholds.after_resize": "carry"})
    t0 = time.process_time()
    cached_calibration(carry_sc)
    cpu_full = time.process_time() - t0
    t0 = time.process_time()
    cal = cached_after(sc)
    cpu_after = time.process_time() - t0
    print(f"# {sc.name}: full-team calibration {cpu_full:.1f} CPU-s; every team of N - 1 "
          f"{cpu_after:.1f} CPU-s (ratio {cpu_after / max(cpu_full, 1e-9):.2f}); drop at "
          f"{cal.t_drop:.2f} s of {cal.duration:.0f} s; load {os.getloadavg()[0]:.2f}",
          flush=True)
    rules = {"carry": resolve_thresholds(carry_sc), "calibrate": resolve_thresholds(sc)}
    t_drop = args.drop if args.drop is not None else min(
        (f.t_start for f in base.faults), default=60.0)
    duration = args.duration if args.duration is not None else cal.duration
    if not t_drop < duration:
        ap.error(f"--drop {t_drop} s is not before the end of the run ({duration} s)")
    teams: list[tuple[int, ...]] = [(l,) for l in sc.ids]
    if args.pairs:
        teams += list(itertools.combinations(sc.ids, 2))
    rows: list[dict[str, Any]] = []
    print(f"{'removed':>8} {'seed':>4} {'before':>7} {'carry':>7} {'calibrated':>10}  load")
    for removed in teams:
        for seed in range(1, args.seeds + 1):
            row: dict[str, Any] = {"removed": list(removed), "seed": seed}
            for name, th in rules.items():
                before, after = headroom_after_drop(sc, th, removed, seed, t_drop, duration)
                row["before"] = round(before, 4)
                row[name] = round(after, 4)
            row["load"] = round(os.getloadavg()[0], 2)
            rows.append(row)
            print(f"{list(removed)!s:>8} {seed:>4} {row['before']:7.3f} {row['carry']:7.3f} "
                  f"{row['calibrate']:10.3f}  {row['load']:.2f}", flush=True)
    for size in sorted({len(r["removed"]) for r in rows}):
        sel = [r for r in rows if len(r["removed"]) == size]
        print(f"# teams of N - {size}: worst before {max(r['before'] for r in sel):.3f}, "
              f"after: carry {max(r['carry'] for r in sel):.3f}, calibrated "
              f"{max(r['calibrate'] for r in sel):.3f}")
    if args.json:
        print(json.dumps({"scenario": sc.name, "cpu_full_s": cpu_full, "cpu_after_s": cpu_after,
                          "t_drop_cal": cal.t_drop, "t_drop": t_drop, "drop_time": drop_time(sc),
                          "rows": rows}))


if __name__ == "__main__":
    main()
