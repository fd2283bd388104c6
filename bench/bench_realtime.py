"""Realtime bench: tick lateness of real robot processes over Zenoh, and the largest team that
holds the rate.

For each team size N it starts the embedded router, the plant and N robot processes
(cli/launcher.py, exactly what `fdir up` runs), runs the default team scenario in realtime
for ``--duration`` simulated seconds at 1/dt ticks per second (100 Hz by default), and
reads each robot's tick lateness p50 / p99 (how late each tick started past
epoch + k dt / speed, over the whole run, from its end-of-run Report; its last Status if
the Report is missing) and the ticks done. A size *holds* the rate
when every robot did every tick and the worst robot's p99 is under one tick (dt / speed).
It also reports the pace: simulated seconds per wall second over --speed, from the start to
the last end-of-run Report. A team paced at --speed is never faster than it (pace <= 1.05;
load can only make it slower): the row says FAST otherwise. (This was an assertion of
tests/test_distributed.py, which asserts on no speed now.)

    .venv/bin/python bench/bench_realtime.py                  # 5 robots, then 8, 16, 24, 32, 40
    .venv/bin/python bench/bench_realtime.py --sizes 5,32 --duration 20 --json

Thresholds are a fixed table (no calibration: the bench measures time, not decisions).
Everything stays on 127.0.0.1.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from fdir.cli.launch import launcher as ln
from fdir.cli.procs.runspec import Mode, RunSpec
from fdir.cli.scenario.model import load_scenario, packaged_scenario
from fdir.cli.scenario.overrides import apply_overrides
from fdir.netem import keys
from fdir.netem.wire import Message, Report, Status
from fdir.netem.zconfig import free_port


@dataclass
class Row:
    robots: int
    hz: float
    ticks_expected: int
    ticks_min: int
    p50_ms_median: float
    p50_ms_max: float
    p99_ms_median: float
    p99_ms_max: float
    startup_s: float
    holds: bool
    note: str = ""
    load_before: float = 0.0
    cpu_us_per_step: float = 0.0  # median over robots, from each robot's last log line
    router_cpu_pct: float = 0.0  # this process (the zenoh router's host) during the run
    load_after: float = 0.0  # 1-min load average when the run ended
    pace: float = 0.0  # simulated s per wall s over --speed, start to the last Report


def _spec(n: int, duration: float, hz: float, speed: float, team: str) -> RunSpec:
    sc = load_scenario(packaged_scenario("team"))
    sc = apply_overrides(sc, robots=n, duration=duration)
    sc = sc.with_overrides(**{"dt": 1.0 / hz})
    table = tuple(tuple(1.0 for _ in range(n)) for _ in range(n))
    return RunSpec(scenario=sc, team=team, mode=Mode.REALTIME, speed=speed, until_stopped=False,
                   thresholds=table, thresholds_source="bench (fixed)")


_CPU = re.compile(r"\((\d+) us cpu/step\)")
PACED = 1.05  # a run paced at --speed is never faster than this (load only slows it)


def measure(n: int, duration: float, hz: float, speed: float, ready_timeout: float,
            nice: int = 0) -> Row:
    team = f"bench{n}_{os.getpid()}"
    spec = _spec(n, duration, hz, speed, team)
    last: dict[int, Status] = {}
    reports: dict[int, Report] = {}
    lock = threading.Condition()

    def on_status(_key: str, msg: Message) -> None:
        with lock:
            if isinstance(msg, Status):
                last[msg.robot] = msg
            elif isinstance(msg, Report):
                reports[msg.sender] = msg
                lock.notify_all()

    load = round(os.getloadavg()[0], 2)
    expected = round(duration * hz)
    tick_ms = 1e3 / (hz * speed)
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="fdir-bench-") as work, ln.start_team(
        spec, port=free_port(), workdir=Path(work)
    ) as handle:
        if nice:
            # The team's process group (and this launcher, the router's host) at a higher
            # priority: how the software does with the CPU it is given, on a shared machine.
            for pgid in handle.pgids:
                os.setpriority(os.PRIO_PGRP, pgid, nice)
        handle.transport.subscribe(keys.all_robots(team, keys.Channel.STATUS), on_status)
        handle.transport.subscribe(keys.all_robots(team, keys.Channel.REPORT), on_status)
        try:
            handle.wait_ready(ready_timeout)
        except ln.NotReadyError as exc:
            return Row(n, hz, expected, 0, 0, 0, 0, 0, time.monotonic() - t0, False,
                       f"not ready: {str(exc).splitlines()[0]}", load)
        startup = time.monotonic() - t0
        handle.start()
        cpu0, wall0 = time.process_time(), time.monotonic()
        # Done when every robot's end-of-run Report is in (each process then stays until
        # told to stop, as under the launcher): that is the run, not the processes' exit.
        with lock:
            finished = lock.wait_for(lambda: len(reports) >= n, duration / speed + 60.0)
        wall_run = time.monotonic() - wall0
        router = 100.0 * (time.process_time() - cpu0) / max(wall_run, 1e-9)
        load_after = round(os.getloadavg()[0], 2)
        handle.stop(grace=15.0)  # a loaded machine closes 30+ zenoh sessions slowly
        dead = [e for e in handle.exited() if e.returncode != 0]
        cpu = [float(m.group(1)) for c in handle.children if c.name != "plant"
               for m in [_CPU.search(c.log_tail(10))] if m]
    with lock:
        got, final = dict(last), dict(reports)
    p50: list[float] = []
    p99: list[float] = []
    ticks: list[int] = []
    for i in spec.scenario.ids:
        # The end-of-run Report (whole-run lateness) first; the last Status otherwise.
        if i in final:
            r = final[i]
            p50.append(1e3 * r.lateness[0])
            p99.append(1e3 * r.lateness[1])
            ticks.append(r.steps)
        elif i in got:
            s = got[i]
            p50.append(float(s.counters.get("lateness_p50_ms") or 0.0))
            p99.append(float(s.counters.get("lateness_p99_ms") or 0.0))
            ticks.append(int(s.counters.get("ticks") or s.step))
    if len(ticks) < n:
        return Row(n, hz, expected, 0, 0, 0, 0, 0, startup, False,
                   f"Report or Status from {len(ticks)}/{n} robots", load)
    note = "" if finished else f"{n - len(final)} robot(s) sent no end-of-run Report in time"
    pace = duration / (wall_run * speed) if finished and wall_run > 0 else 0.0
    if pace > PACED:
        note = (note + "; " if note else "") + f"FAST: pace {pace:.3f} > {PACED}"
    if dead:
        note = (note + "; " if note else "") + "; ".join(e.describe() for e in dead)
    # The run is what the Reports say; a process slow to exit after its Report is noted above
    # but does not change what it measured (one that died during the run sent no Report).
    holds = finished and min(ticks) >= expected and max(p99) < tick_ms
    return Row(n, hz, expected, min(ticks), round(statistics.median(p50), 3),
               round(max(p50), 3), round(statistics.median(p99), 3), round(max(p99), 3),
               round(startup, 1), holds, note, load,
               round(statistics.median(cpu), 1) if cpu else 0.0, round(router, 1), load_after,
               round(pace, 3))


def _share(r: Row, cpus: int) -> float:
    """The robots' CPU time per wall second, as a share of the whole machine (%)."""
    tick_us = 1e6 / r.hz
    return 100.0 * r.robots * r.cpu_us_per_step / (tick_us * cpus)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="5,8,16,24,32,40",
                    help="team sizes to try, in order (stops after two sizes that fail)")
    ap.add_argument("--duration", type=float, default=15.0, help="simulated seconds per run")
    ap.add_argument("--hz", type=float, default=100.0, help="ticks per simulated second")
    ap.add_argument("--speed", type=float, default=1.0, help="simulated s per wall s")
    ap.add_argument("--ready-timeout", type=float, default=180.0)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--keep-going", action="store_true", help="try every size")
    ap.add_argument("--repeat", type=int, default=1,
                    help="runs per size; the row shown is the one with the lowest worst p99 "
                         "(on a shared machine, the run least disturbed by others)")
    ap.add_argument("--nice", type=int, default=0,
                    help="run the team (and the router) at this nice value, e.g. -10 "
                         "(negative needs root); reported with the results")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    if args.nice:
        os.setpriority(os.PRIO_PROCESS, 0, args.nice)
    rows: list[Row] = []
    fails = 0
    for n in sizes:
        if not args.json:
            print(f"  {n} robots ...", file=sys.stderr, flush=True)
        tries = [measure(n, args.duration, args.hz, args.speed, args.ready_timeout, args.nice)
                 for _ in range(max(1, args.repeat))]
        row = min(tries, key=lambda r: (not r.holds, r.ticks_expected - r.ticks_min,
                                        r.p99_ms_max))
        if len(tries) > 1:
            row.note = (row.note + "; " if row.note else "") + (
                f"best of {len(tries)}; worst p99 max of the others "
                f"{max(r.p99_ms_max for r in tries if r is not row):.1f} ms")
        rows.append(row)
        fails = 0 if row.holds else fails + 1
        if fails >= 2 and not args.keep_going:
            break
    held = [r.robots for r in rows if r.holds]
    largest = max(held) if held else None
    doc = {"cpus": os.cpu_count(), "hz": args.hz, "speed": args.speed, "nice": args.nice,
           "repeat": args.repeat,
           "duration_s": args.duration, "tick_ms": 1e3 / (args.hz * args.speed),
           "rows": [asdict(r) for r in rows], "largest_holding": largest}
    if args.json:
        print(json.dumps(doc))
        return 0
    print(f"realtime bench: {args.hz:g} Hz x speed {args.speed:g} (tick "
          f"{doc['tick_ms']:.2f} ms), {args.duration:g} s simulated per run, "
          f"{os.cpu_count()} CPUs, nice {args.nice}; lateness from each robot's end-of-run Report")
    head = (f"{'robots':>6} {'ticks min/exp':>14} {'p50 med':>8} {'p50 max':>8} "
            f"{'p99 med':>8} {'p99 max':>8} {'cpu/step':>9} {'robots cpu':>10} {'startup':>8} "
            f"{'load':>11} {'pace':>6}  holds  note")
    print(head)
    cpus = os.cpu_count() or 1
    for r in rows:
        print(f"{r.robots:>6} {f'{r.ticks_min}/{r.ticks_expected}':>14} "
              f"{r.p50_ms_median:>6.2f}ms {r.p50_ms_max:>6.2f}ms {r.p99_ms_median:>6.2f}ms "
              f"{r.p99_ms_max:>6.2f}ms {r.cpu_us_per_step:>7.0f}us {_share(r, cpus):>9.0f}% "
              f"{r.router_cpu_pct:>5.0f}% "
              f"{r.startup_s:>7.1f}s {r.load_before:>5.1f}/{r.load_after:<5.1f} "
              f"{r.pace:>6.3f}  "
              f"{'yes' if r.holds else 'NO ':5}  {r.note}")
    print("cpu/step: CPU time per tick of one robot (median); robots cpu: N x that per tick, "
          f"as a share of all {cpus} CPUs (over 100%: the rate cannot hold here whatever "
          "else runs); router: CPU of the launcher process (the zenoh router) in % of one "
          "CPU; load: 1-min load average before/after the run; pace: simulated s per wall "
          "s over --speed (start to the last Report; paced: at most 1.05)")
    print(f"largest team holding {args.hz:g} Hz with p99 < one tick: "
          f"{largest if largest is not None else 'none'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
