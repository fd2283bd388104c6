"""What one wake-up costs on this machine: the floor under every realtime tick and message.

A bare loop that sleeps to a 100 Hz deadline, with nothing else to do, as asyncio and as
time.sleep; prints the CPU time each tick costs. A robot process wakes at least once per
tick (realtime) or per message (lockstep), so this bounds what any process-per-robot design
can reach here.

    python bench/bench_wakeup.py [--ticks 500]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import time


async def _asyncio_ticks(n: int, dt: float) -> float:
    loop = asyncio.get_running_loop()
    c0, t0 = time.process_time(), loop.time()
    for k in range(1, n + 1):
        await asyncio.sleep(max(0.0, t0 + k * dt - loop.time()))
    return (time.process_time() - c0) / n


def _sleep_ticks(n: int, dt: float) -> float:
    c0, t0 = time.process_time(), time.monotonic()
    for k in range(1, n + 1):
        time.sleep(max(0.0, t0 + k * dt - time.monotonic()))
    return (time.process_time() - c0) / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=500)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    dt = 0.01
    out = {
        "asyncio_cpu_us_per_tick": round(1e6 * asyncio.run(_asyncio_ticks(args.ticks, dt)), 1),
        "time_sleep_cpu_us_per_tick": round(1e6 * _sleep_ticks(args.ticks, dt), 1),
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"an idle 100 Hz loop costs {out['asyncio_cpu_us_per_tick']:.0f} us of CPU per tick "
            f"with asyncio, {out['time_sleep_cpu_us_per_tick']:.0f} us with time.sleep"
        )


if __name__ == "__main__":
    main()
