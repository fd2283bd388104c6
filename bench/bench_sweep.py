"""`fdir sweep` on the paper's experiment: the issue's grid, timed, and the shortcuts' gain.

1. **The grid** (the acceptance run): ``fdir sweep scenarios/paper_experiment.toml`` with
   its defaults, 4 delays x 4 losses x 10 seeds x 2 policies = 320 runs, in a fresh output
   directory and with an empty calibration cache (the 16 per-cell calibrations are part of
   the time), on every core. Prints the wall time, the runs per minute, the CPU time of the
   workers and the load average before and after. Then the same command again: a re-run
   that has nothing to do (resumption).
2. **The shortcuts, side by side** (``--compare``): one cell (100 ms, 20 %) x ``--seeds``
   seeds, both policies, once as the sweep runs them (runs stop once decided, the policies
   share the run up to the fault) and once with ``--full`` (every run to the scenario's end,
   each policy from the start), one after the other on one worker, calibration cached. The
   ratio of their CPU times is the gain, and the detection and resize times of both must be
   the same. It also gives the CPU seconds of one cell's calibration and of one run, from
   which the grid's CPU time can be estimated on a machine too busy to time it.

    python bench/bench_sweep.py [--policy paper,agreement] [--jobs N] [--compare] [--seeds 3] [--json] [--keep DIR]

The machine this was written on is shared: give the load average with every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

FDIR = [sys.executable, "-m", "fdir.cli"]


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _run(args: list[str], env: dict[str, str]) -> tuple[float, float, str]:
    load = os.getloadavg()[0]
    c0, t0 = _children_cpu(), time.perf_counter()
    p = subprocess.run([*FDIR, *args], env=env, capture_output=True, text=True, check=False)
    wall, cpu = time.perf_counter() - t0, _children_cpu() - c0
    if p.returncode != 0:
        sys.stderr.write(p.stdout + p.stderr)
        raise SystemExit(f"fdir {' '.join(args)}: exit {p.returncode}")
    print(f"  [load average {load:.2f} -> {os.getloadavg()[0]:.2f}]", file=sys.stderr)
    return wall, cpu, p.stdout


def grid(policy: str, jobs: int | None, work: Path) -> dict[str, Any]:
    env = dict(os.environ, FDIR_CACHE=str(work / "cache"))
    out = work / "grid"
    args = ["sweep", "scenarios/paper_experiment.toml", "--policy", policy, "--out", str(out)]
    if jobs:
        args += ["--jobs", str(jobs)]
    load0 = os.getloadavg()
    wall, cpu, text = _run(args, env)
    load1 = os.getloadavg()
    meta = json.loads((out / "sweep.json").read_text())
    runs = meta["runs_done_now"]
    again_wall, _, again = _run([*args, "--no-figures"], env)
    return {
        "command": "fdir sweep scenarios/paper_experiment.toml --policy " + policy,
        "runs": runs,
        "calibrations": meta["calibrations_now"],
        "wall_s": round(wall, 1),
        "runs_per_min": round(60 * runs / wall, 1),
        "cpu_s": round(cpu, 1),
        "workers": meta["workers"],
        "load_before": [round(v, 2) for v in load0],
        "load_after": [round(v, 2) for v in load1],
        "complete": meta["complete"],
        "rerun_wall_s": round(again_wall, 1),
        "rerun_says": next((ln for ln in again.splitlines() if " runs in " in ln), ""),
        "summary": text.strip().splitlines()[-3:],
    }


def compare(policy: str, seeds: int, work: Path) -> dict[str, Any]:
    env = dict(os.environ, FDIR_CACHE=str(work / "cache"))
    base = ["sweep", "scenarios/paper_experiment.toml", "--policy", policy, "--delay", "100ms",
            "--loss", "20%", "--seeds", str(seeds), "--jobs", "1", "--no-figures"]
    # The first run calibrates the cell (then cached for the others): its extra CPU time
    # over the second, identical run is the calibration's.
    _, cold_cpu, _ = _run([*base, "--out", str(work / "cold")], env)
    fast_wall, fast_cpu, _ = _run([*base, "--out", str(work / "fast")], env)
    full_wall, full_cpu, _ = _run([*base, "--full", "--out", str(work / "full")], env)
    fast = json.loads((work / "fast" / "runs.json").read_text())
    full = json.loads((work / "full" / "runs.json").read_text())
    keys = ("first_isolation_s", "last_isolation_s", "resized_all_s", "false_alarms",
            "isolated_by_all")
    same = all(a[k] == b[k] for a, b in zip(fast, full, strict=True) for k in keys)
    return {
        "cell": "100 ms, 20 %",
        "runs": len(fast),
        "sweep_cpu_s": round(fast_cpu, 2),
        "full_cpu_s": round(full_cpu, 2),
        "sweep_wall_s": round(fast_wall, 2),
        "full_wall_s": round(full_wall, 2),
        "cpu_ratio_full_over_sweep": round(full_cpu / fast_cpu, 2),
        "calibration_cpu_s": round(cold_cpu - fast_cpu, 2),
        "cpu_s_per_run_sweep": round(fast_cpu / len(fast), 2),
        "observed_s_sweep": [r["observed_s"] for r in fast],
        "same_detection_and_resize": same,
        "load": [round(v, 2) for v in os.getloadavg()],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default="paper,agreement")
    ap.add_argument("--jobs", type=int, default=None)
    ap.add_argument("--compare", action="store_true", help="only the side-by-side shortcut ratio")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--keep", type=Path, default=None,
                    help="work in this (new or empty) directory and keep it: the grid's tables "
                         "and heat maps are in KEEP/grid")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="fdir-bench-sweep-") as tmp:
        work = Path(tmp)
        if args.keep is not None:
            if args.keep.exists() and any(args.keep.iterdir()):
                raise SystemExit(f"--keep {args.keep}: not empty (the bench times a cold run)")
            args.keep.mkdir(parents=True, exist_ok=True)
            work = args.keep
        res = (compare(args.policy, args.seeds, work) if args.compare
               else grid(args.policy, args.jobs, work))
    if args.json:
        print(json.dumps(res))
        return
    for k, v in res.items():
        print(f"  {k:28s} {v}")


if __name__ == "__main__":
    main()
