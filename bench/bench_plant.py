"""Cost of one plant step + measurement, beside a straightforward numpy step, side by side.

For each team size, in interleaved rounds so both see the same machine load:

* plant: fdir.plant.dynamics.Plant, ``measure(t)`` then ``step(t, dt, u)`` (a stop fault
  scheduled far in the future, so fault bookkeeping runs but changes nothing, and a speed
  limit, as in the paper's experiment);
* naive: the same healthy arithmetic as a first numpy draft writes it (one standard-normal
  draw for ``x + sigma eta``, the norm clip of u with ``np.linalg.norm``, explicit Euler
  ``x += dt u``), with no validation and no fault model.

Reports microseconds per step (best of the rounds), the ratio plant / naive (below 1: the
plant, faults and checks included, is cheaper than the draft), and the load
average (1 min) with each row. The plant used to be held to "< 50 us a step" by a test;
wall-clock figures belong here, where the load beside them says what they are worth.

    python bench/bench_plant.py [--sizes 5,16,32] [--steps 5000] [--rounds 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
from fdir.plant.dynamics import Plant
from fdir.plant.faults import FaultKind, FaultSpec

DT, SIGMA, SPEED = 0.01, 0.01, 1.0


def plant_us(n_rob: int, steps: int) -> float:
    ids = tuple(range(1, n_rob + 1))
    far = FaultSpec(robot=n_rob, kind=FaultKind("stop"), t_start=1e6)
    p = Plant(ids, np.zeros((n_rob, 2)), SIGMA, np.random.default_rng(0), (far,),
              speed_limit=SPEED)
    u = np.full((n_rob, 2), 0.1)
    t0 = time.perf_counter()
    for k in range(steps):
        t = k * DT
        p.measure(t)
        p.step(t, DT, u)
    return (time.perf_counter() - t0) / steps * 1e6


def naive_us(n_rob: int, steps: int) -> float:
    rng = np.random.default_rng(0)
    x = np.zeros((n_rob, 2))
    u = np.full((n_rob, 2), 0.1)
    v = np.empty_like(u)
    t0 = time.perf_counter()
    for _ in range(steps):
        _xm = x + SIGMA * rng.standard_normal(x.shape)
        norm = np.linalg.norm(u, axis=1, keepdims=True)
        np.multiply(u, np.minimum(1.0, SPEED / np.maximum(norm, 1e-12)), out=v)
        x += DT * v
    return (time.perf_counter() - t0) / steps * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="5,16,32")
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = []
    for n_rob in (int(s) for s in args.sizes.split(",")):
        ours: list[float] = []
        naive: list[float] = []
        for _ in range(args.rounds):
            ours.append(plant_us(n_rob, args.steps))
            naive.append(naive_us(n_rob, args.steps))
        row = {"robots": n_rob, "plant_us": round(min(ours), 2),
               "naive_us": round(min(naive), 2), "ratio": round(min(ours) / min(naive), 2),
               "load_1min": round(os.getloadavg()[0], 2)}
        rows.append(row)
        if not args.json:
            print(f"{n_rob:3d} robots: plant {row['plant_us']:7.2f} us/step, naive numpy "
                  f"{row['naive_us']:6.2f} us/step, ratio {row['ratio']:5.2f}  "
                  f"(load {row['load_1min']:.2f}, {os.cpu_count()} cpus)")
    if args.json:
        print(json.dumps({"steps": args.steps, "rounds": args.rounds, "rows": rows}))


if __name__ == "__main__":
    main()
