"""What recording costs: the same run recorded (--record) and not, side by side.

On the paper's experiment (160 s at dt = 10 ms, in-process), by default interleaved: the
plain and the recorded run are advanced alternately, ``--chunk`` steps at a time (who goes
first alternates too), and only the CPU time of each is summed; then the recorded run's
MCAP is built and written. The recorded run's CPU counts everything ``fdir run --record``
adds: making the sink (its preallocated arrays), stepping with it, building the recording
and writing the file. Both runs see the same machine within a fraction of a second, which
whole runs one after the other do not (on a shared 2-core machine their CPU times vary by
20% from run to run), so the ratio holds on a loaded machine. Each round prints the ratio
(the aim: under 1.10), where the extra time goes (sink, build, write), the file's size and
the load average.

``--whole-runs`` is the older measure: each round runs the plain run, then the recorded
run, whole, and reports their wall and CPU times and the ratio of the medians (trust it
only on an idle machine).

    python bench/bench_record.py [--rounds 3] [--chunk 100] [--json]
    python bench/bench_record.py --whole-runs [--rounds 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

from fdir.agents.brain import Thresholds
from fdir.cli.engine.inprocess import InProcessRun, run_inprocess
from fdir.cli.engine.trace import RunTrace
from fdir.cli.record.recording import from_inprocess, write_mcap
from fdir.cli.scenario.model import Scenario, load_scenario, packaged_scenario
from fdir.cli.study.calibrate import resolve_thresholds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--scenario", default="paper_experiment")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--interleaved", action="store_true",
                    help="advance both runs alternately, CPU time only (the default)")
    ap.add_argument("--whole-runs", action="store_true",
                    help="whole runs one after the other, wall and CPU time (idle machine)")
    ap.add_argument("--chunk", type=int, default=100, help="steps per turn with --interleaved")
    args = ap.parse_args()
    sc = load_scenario(packaged_scenario(args.scenario))
    thresholds = resolve_thresholds(sc)
    steps = round(sc.duration / sc.dt)
    if not args.whole_runs:
        interleaved(sc, thresholds, steps, args.rounds, args.chunk, args.json)
        return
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


def interleaved(sc: Scenario, thresholds: dict[int, Thresholds], steps: int, rounds: int,
                chunk: int, as_json: bool) -> None:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run.mcap"
        for r in range(rounds):
            load = os.getloadavg()[0]
            c0 = time.process_time()
            plain = InProcessRun(sc, thresholds, seed=r)
            c1 = time.process_time()
            trace = RunTrace(sc.ids, sc.dim, sc.dt, steps)
            rec = InProcessRun(sc, thresholds, seed=r, sink=trace)
            cpu = {"plain": c1 - c0, "recorded": time.process_time() - c1}
            for n, k in enumerate(range(chunk, steps + chunk, chunk)):
                turns = [("plain", plain), ("recorded", rec)]
                for name, run in turns if n % 2 == 0 else turns[::-1]:
                    c0 = time.process_time()
                    run.advance(until=k)
                    cpu[name] += time.process_time() - c0
            c0 = time.process_time()
            plain.result()
            cpu["plain"] += time.process_time() - c0
            c0 = time.process_time()
            recording = from_inprocess(sc, rec.result(), trace, thresholds)
            c1 = time.process_time()
            write_mcap(out, recording)
            c2 = time.process_time()
            sink_s = cpu["recorded"] - cpu["plain"]
            cpu["recorded"] += c2 - c0
            row = {"round": r, "plain_cpu_s": round(cpu["plain"], 3),
                   "recorded_cpu_s": round(cpu["recorded"], 3),
                   "cpu_ratio": round(cpu["recorded"] / cpu["plain"], 3),
                   "sink_cpu_s": round(sink_s, 3), "build_cpu_s": round(c1 - c0, 3),
                   "write_cpu_s": round(c2 - c1, 3), "file_bytes": out.stat().st_size,
                   "load_1min": round(load, 2)}
            rows.append(row)
            if not as_json:
                print(f"  round {r}: plain {cpu['plain']:6.2f} s  recorded {cpu['recorded']:6.2f} s"
                      f"  cpu ratio {row['cpu_ratio']:5.3f}  (sink {sink_s:+.3f} s, build "
                      f"{c1 - c0:.3f} s, write {c2 - c1:.3f} s, {row['file_bytes'] / 1e6:.1f} MB; "
                      f"load average {load:.2f})",
                      flush=True)
    ratios = [float(r["cpu_ratio"]) for r in rows]
    ratio = statistics.median(ratios)
    if as_json:
        print(json.dumps({"scenario": sc.name, "simulated_s": sc.duration, "rounds": rounds,
                          "interleaved_chunk": chunk, "cpu_ratio": round(ratio, 3),
                          "rows": rows, "load_1min_end": round(os.getloadavg()[0], 2)}))
    else:
        print(f"{sc.name}, {sc.duration:g} s simulated, in-process, {rounds} rounds interleaved "
              f"{chunk} steps at a time: cpu ratio {ratio:.3f} (median; rounds "
              f"{min(ratios):.3f} to {max(ratios):.3f}; aim: under 1.10), load average "
              f"{os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()
