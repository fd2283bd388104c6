"""Thresholds after a resize (issue 8): carried over from the full team, or calibrated for it.

For a scenario (default: the paper's experiment, 5 robots on a ring), fault-free runs on
seeds the calibration never used (1..S; the calibration's are 10000 and up), continued
without robot l from ``--drop`` (every other robot drops l at once: ``Brain.drop``) and,
with ``--pairs``, without a second robot m from ``--drop2`` (one after the other, as a run
with two sequential faults reaches the team of N - 2; the pair (l, m) in the order of
``itertools.combinations``; pairs that cut the graph are left out, as the calibration
leaves them). Per (team, seed) and per rule (``carry``: the full team's
thresholds; ``calibrate``: those calibrated for that very team, ``[thresholds] after_resize
= "calibrate"``, depth 2), the largest ||r_k|| / mu_k over the robots left about the robots
left: ``before`` while the full team is together, then once the team is the smaller one.
Under 1 the thresholds hold; the calibration seeds reach 1 / margin (0.4) by construction,
and unseen seeds more (the maximum over K seeds underestimates the maximum over others).
The drop times differ from the calibration's on purpose (those are a third and two thirds
of the way from the warm-up to the end of the calibration run).

Also the CPU cost of the smaller teams' calibration beside the full team's (both cold).
Prints one row per (team, seed) with the load average: the ratios are deterministic
outcomes (load cannot change them), only the CPU seconds are not.

    python bench/bench_after_resize.py --pairs --jobs 2             # paper experiment
    python bench/bench_after_resize.py --scenario team --drop 12 --drop2 24 --pairs
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import itertools
import json
import multiprocessing
import os
import resource
import tempfile
from typing import Any

from fdir.cli.scenario.model import load_scenario, packaged_scenario
from fdir.cli.study.calibrate import (
    after_runs,
    cached_after,
    cached_calibration,
    headroom_after_drop,
    resolve_thresholds,
    stays_connected,
)


def _cpu() -> float:
    """CPU seconds of this process and its finished children (the calibration's pool)."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--scenario", default="paper_experiment")
    ap.add_argument("--seeds", type=int, default=2, help="seeds 1..S (not calibration seeds)")
    ap.add_argument("--drop", type=float, default=None,
                    help="first drop, s (default: the scenario's first fault, else 60)")
    ap.add_argument("--drop2", type=float, default=None,
                    help="second drop (--pairs), s (default: half way from --drop to the end)")
    ap.add_argument("--duration", type=float, default=None,
                    help="run length, s (default: the calibration runs' length)")
    ap.add_argument("--pairs", action="store_true", help="also the teams of N - 2")
    ap.add_argument("--jobs", type=int, default=1,
                    help="processes for the fault-free runs (the calibration uses every core)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    os.environ.setdefault("FDIR_CACHE", tempfile.mkdtemp(prefix="fdir-bench-after-"))
    base = load_scenario(packaged_scenario(args.scenario))
    sc = base.with_overrides(**{"thresholds.after_resize": "calibrate",
                                "thresholds.after_resize_depth": 2})
    carry_sc = base.with_overrides(**{"thresholds.after_resize": "carry"})
    print(f"# load before {os.getloadavg()}", flush=True)
    t0 = _cpu()
    cached_calibration(carry_sc)
    cpu_full = _cpu() - t0
    t0 = _cpu()
    cal = cached_after(sc)
    cpu_after = _cpu() - t0
    print(f"# {sc.name}: full-team calibration {cpu_full:.1f} CPU-s; every team of N - 1 and "
          f"N - 2 ({after_runs(sc)} continuations per seed) {cpu_after:.1f} CPU-s (ratio "
          f"{cpu_after / max(cpu_full, 1e-9):.2f}); drops at {cal.t_drops} s of "
          f"{cal.duration:.0f} s; load {os.getloadavg()[0]:.2f}", flush=True)
    rules = {"carry": resolve_thresholds(carry_sc), "calibrate": resolve_thresholds(sc)}
    t_drop = args.drop if args.drop is not None else min(
        (f.t_start for f in base.faults), default=60.0)
    duration = args.duration if args.duration is not None else cal.duration
    t_drop2 = args.drop2 if args.drop2 is not None else (t_drop + duration) / 2
    if not t_drop < t_drop2 < duration:
        ap.error(f"drops at {t_drop} and {t_drop2} s: not in order before the end ({duration} s)")
    teams: list[tuple[tuple[int, ...], float | tuple[float, ...]]] = [
        ((l,), t_drop) for l in sc.ids]
    if args.pairs:
        pairs = list(itertools.combinations(sc.ids, 2))
        cut = [p for p in pairs if not stays_connected(sc, p)]
        teams += [(p, (t_drop, t_drop2)) for p in pairs if p not in cut]
        if cut:
            print(f"# teams of N - 2 left cut (no thresholds of their own, not measured: their "
                  f"cut-off robots park and are excluded): without {cut}")
    rows: list[dict[str, Any]] = []
    print(f"{'removed':>8} {'seed':>4} {'before':>7} {'carry':>7} {'calibrated':>10}  load")
    points = [(removed, times, seed) for removed, times in teams
              for seed in range(1, args.seeds + 1)]
    with cf.ProcessPoolExecutor(max_workers=max(1, args.jobs),
                                mp_context=multiprocessing.get_context("spawn")) as ex:
        futures = {(removed, seed, name): ex.submit(headroom_after_drop, sc, th, removed, seed, times,
                                                    duration)
                   for removed, times, seed in points for name, th in rules.items()}
        for removed, _, seed in points:
            row: dict[str, Any] = {"removed": list(removed), "seed": seed}
            for name in rules:
                before, after = futures[removed, seed, name].result()
                row["before"] = round(before, 4)
                row[name] = round(after, 4)
            row["load"] = round(os.getloadavg()[0], 2)
            rows.append(row)
            print(f"{list(removed)!s:>8} {seed:>4} {row['before']:7.3f} {row['carry']:7.3f} "
                  f"{row['calibrate']:10.3f}  {row['load']:.2f}", flush=True)
    for size in sorted({len(r["removed"]) for r in rows}):
        sel = [r for r in rows if len(r["removed"]) == size]
        lower = sum(r["calibrate"] < r["carry"] for r in sel)
        print(f"# teams of N - {size}: worst before {max(r['before'] for r in sel):.3f}, "
              f"after: carry {max(r['carry'] for r in sel):.3f}, calibrated "
              f"{max(r['calibrate'] for r in sel):.3f} (calibrated lower in {lower} of "
              f"{len(sel)} team-seeds; designed 1 / margin = {1 / cal.margin:.3f})")
    print(f"# load after {os.getloadavg()}")
    if args.json:
        print(json.dumps({"scenario": sc.name, "cpu_full_s": cpu_full, "cpu_after_s": cpu_after,
                          "t_drops_cal": list(cal.t_drops), "t_drop": t_drop,
                          "t_drop2": t_drop2, "rows": rows}))


if __name__ == "__main__":
    main()
