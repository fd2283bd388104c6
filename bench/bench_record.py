"""What recording costs: the same run recorded (--record) and not, side by side.

In one run, alternating so that both see the same machine load, on the paper's experiment
(160 s at dt = 10 ms, in-process): the run alone, and the run with the recording sink plus
building and writing the MCAP file (everything `fdir run --record` adds). Reports the wall
time of each (median over the rounds), their ratio (the aim: under 1.10), where the recorded
run's time goes (stepping with the sink, building the recording, writing the file), the
ratio of CPU times (less sensitive to other load than wall time), the
file's size, and the load average with each round. The machine is shared and noisy: trust
the ratio more than either figure.

    python bench/bench_record.py [--rounds 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

from fdir.cli.record.recording import from_inprocess, write_mcap
from fdir.cli.record.trace import RunTrace
from fdir.cli.runners.inprocess import run_inprocess
from fdir.cli.scenario.calibrate import resolve_thresholds
from fdir.cli.scenario.model import load_scenario, packaged_scenario


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--scenario", default="paper_experiment")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    sc = load_scenario(packaged_scenario(args.scenario))
    thresholds = resolve_thresholds(sc)
    steps = round(sc.duration / sc.dt)
    plain: list[float] = []
    recorded: list[float] = []
    parts: list[tuple[float, float, float]] = []
    plain_cpu: list[float] = []
    recorded_cpu: list[float] = []
    rows = []
    size = 0
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run.mcap"
        for r in range(args.rounds):
            load = os.getloadavg()[0]
            c0 = time.process_time()
            t0 = time.perf_counter()
            run_inprocess(sc, thresholds, seed=r)
            plain.append(time.perf_counter() - t0)
            plain_cpu.append(time.process_time() - c0)
            c0 = time.process_time()
            t0 = time.perf_counter()
            trace = RunTrace(sc.ids, sc.dim, sc.dt, steps)
            res = run_inprocess(sc, thresholds, seed=r, sink=trace)
            t1 = time.perf_counter()
            rec = from_inprocess(sc, res, trace, thresholds)
            t2 = time.perf_counter()
            write_mcap(out, rec)
            t3 = time.perf_counter()
            recorded.append(t3 - t0)
            recorded_cpu.append(time.process_time() - c0)
            parts.append((t1 - t0, t2 - t1, t3 - t2))
            size = out.stat().st_size
            rows.append({"round": r, "plain_s": round(plain[-1], 3),
                         "recorded_s": round(recorded[-1], 3),
                         "ratio": round(recorded[-1] / plain[-1], 3),
                         "cpu_ratio": round(recorded_cpu[-1] / plain_cpu[-1], 3),
                         "load_1min": round(load, 2)})
            if not args.json:
                print(f"  round {r}: plain {plain[-1]:6.2f} s  recorded {recorded[-1]:6.2f} s  "
                      f"ratio {recorded[-1] / plain[-1]:5.3f}  cpu ratio "
                      f"{recorded_cpu[-1] / plain_cpu[-1]:5.3f}  (load average {load:.2f})",
                      flush=True)
    p, q = statistics.median(plain), statistics.median(recorded)
    step_s, build_s, write_s = (statistics.median(v) for v in zip(*parts, strict=True))
    summary = {
        "scenario": sc.name, "simulated_s": sc.duration, "rounds": args.rounds,
        "plain_s": round(p, 3), "recorded_s": round(q, 3), "ratio": round(q / p, 3),
        "cpu_ratio": round(statistics.median(recorded_cpu) / statistics.median(plain_cpu), 3),
        "recorded_parts_s": {"run_with_sink": round(step_s, 3),
                             "build_recording": round(build_s, 3),
                             "write_mcap": round(write_s, 3)},
        "file_bytes": size, "rows": rows, "load_1min_end": round(os.getloadavg()[0], 2),
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{sc.name}, {sc.duration:g} s simulated, in-process, {args.rounds} rounds "
              "(median):")
        print(f"  run                      {p:8.2f} s")
        print(f"  run, recorded            {q:8.2f} s   ratio {q / p:.3f} (aim: under 1.10), "
              f"cpu ratio {summary['cpu_ratio']:.3f}")
        print(f"    stepping with the sink {step_s:8.2f} s, building {build_s:.2f} s, "
              f"writing {write_s:.2f} s ({size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
