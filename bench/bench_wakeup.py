"""What one wake-up costs on this machine: the floor under every realtime tick and message.

A bare loop that sleeps to a 100 Hz deadline, with nothing else to do, as asyncio, as
asyncio on uvloop (if installed), as time.sleep, and through the processes' own
``RealtimeClock.wait_step`` both ways (``clock``: a loop timer; ``clock_block``: what a
process that owns its loop does, time.sleep and then one pass of the loop), interleaved
round by round so they all see the same machine; prints the CPU time each tick costs (median of the rounds) and
the load average. A robot process wakes at least once per
tick (realtime) or per message (lockstep), so this bounds what any process-per-robot design
can reach here.

    python bench/bench_wakeup.py [--ticks 500] [--rounds 3]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import time
from collections.abc import Callable


async def _asyncio_ticks(n: int, dt: float) -> float:
    loop = asyncio.get_running_loop()
    c0, t0 = time.process_time(), loop.time()
    for k in range(1, n + 1):
        await asyncio.sleep(max(0.0, t0 + k * dt - loop.time()))
    return (time.process_time() - c0) / n


async def _clock_ticks(n: int, dt: float, block: bool) -> float:
    from fdir.netem.aio import Waker
    from fdir.netem.clock import RealtimeClock

    clock = RealtimeClock(dt, block=block)
    waker = Waker()
    clock.start(time.time())
    c0 = time.process_time()
    for k in range(1, n + 1):
        await clock.wait_step(k, _true, waker)
    return (time.process_time() - c0) / n


def _true() -> bool:
    return True


def _sleep_ticks(n: int, dt: float) -> float:
    c0, t0 = time.process_time(), time.monotonic()
    for k in range(1, n + 1):
        time.sleep(max(0.0, t0 + k * dt - time.monotonic()))
    return (time.process_time() - c0) / n


def _uvloop_run() -> Callable[[int, float], float] | None:
    try:
        import uvloop
    except ImportError:
        return None
    return lambda n, dt: uvloop.run(_asyncio_ticks(n, dt))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=500)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    dt = 0.01
    kinds: dict[str, Callable[[int, float], float]] = {
        "asyncio": lambda n, d: asyncio.run(_asyncio_ticks(n, d)),
        "time_sleep": _sleep_ticks,
        "clock": lambda n, d: asyncio.run(_clock_ticks(n, d, False)),
        "clock_block": lambda n, d: asyncio.run(_clock_ticks(n, d, True)),
    }
    uv = _uvloop_run()
    if uv is not None:
        kinds["uvloop"] = uv
    got: dict[str, list[float]] = {k: [] for k in kinds}
    load0 = os.getloadavg()[0]
    for _ in range(max(1, args.rounds)):
        for name, fn in kinds.items():
            got[name].append(fn(args.ticks, dt))
    out: dict[str, float | None] = {
        f"{k}_cpu_us_per_tick": round(1e6 * statistics.median(v), 1) for k, v in got.items()
    }
    out.setdefault("uvloop_cpu_us_per_tick", None)
    out["load_before"], out["load_after"] = round(load0, 2), round(os.getloadavg()[0], 2)
    if args.json:
        print(json.dumps(out))
        return
    uvs = out["uvloop_cpu_us_per_tick"]
    print(
        f"an idle 100 Hz loop costs {out['asyncio_cpu_us_per_tick']:.0f} us of CPU per tick "
        f"with asyncio, " + (f"{uvs:.0f} us with uvloop, " if uvs is not None else
                             "(uvloop not installed), ")
        + f"{out['time_sleep_cpu_us_per_tick']:.0f} us with time.sleep; a RealtimeClock tick "
        f"{out['clock_cpu_us_per_tick']:.0f} us on a loop timer, "
        f"{out['clock_block_cpu_us_per_tick']:.0f} us with block=True "
        f"(median of {args.rounds} interleaved rounds; load {out['load_before']:.1f} before, "
        f"{out['load_after']:.1f} after)"
    )


if __name__ == "__main__":
    main()
