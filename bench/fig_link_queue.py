"""docs/figures/link_queue.png: a rate-limited link's queue, bounded (netem's limit) or not.

The paper's experiment in process at ``--net rate=20kbit``: each y_hat is 161 bytes at
100 Hz, 16,100 B/s offered against 2,500 B/s. The figure shows what link 1>2 holds (its
``in_flight``) and what it dropped at its tail, every 0.1 s of simulated time, with the
default ``limit=1000`` and with the queue unbounded (the emulator before the limit), beside
the figures of docs/links.md: the queue fills after limit * s / (offered - rate) seconds,
then drops (offered - rate) / s messages a second. The thresholds are the ideal network's
(they do not change what the links do).

    python bench/fig_link_queue.py [--duration 40] [--out docs/figures/link_queue.png]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from fdir.cli.engine.inprocess import InProcessRun
from fdir.cli.scenario.model import Scenario, load_scenario, overloads_of
from fdir.cli.scenario.overrides import apply_overrides
from fdir.cli.study.calibrate import resolve_thresholds

ROOT = Path(__file__).resolve().parents[1]
LINK = "1>2"


def _series(sc: Scenario, every: float) -> tuple[list[float], list[int], list[int]]:
    base = apply_overrides(load_scenario(ROOT / "scenarios" / "paper_experiment.toml"),
                           clear_faults=True)
    run = InProcessRun(sc, resolve_thresholds(base), None, None, False, None, None)
    ts: list[float] = []
    held: list[int] = []
    tail: list[int] = []
    step = max(1, round(every / sc.dt))

    def sample(t: float) -> bool:
        if run.k % step == 0:
            c = run.exchange.counters().get(LINK, {})
            ts.append(t)
            held.append(c.get("in_flight", 0))
            tail.append(c.get("tail_drops", 0))
        return False

    run.advance(stop=sample)
    return ts, held, tail


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "figures" / "link_queue.png")
    args = ap.parse_args()
    exp = apply_overrides(load_scenario(ROOT / "scenarios" / "paper_experiment.toml"),
                          clear_faults=True, duration=args.duration)
    bounded = apply_overrides(exp, net=["rate=20kbit"])
    unbounded = apply_overrides(exp, net=["rate=20kbit,limit=1000000000"])
    (o,) = [x for x in overloads_of(bounded) if x.link == LINK]
    t, held, tail = _series(bounded, 0.1)
    tu, heldu, _ = _series(unbounded, 0.1)
    fig, (a, b) = plt.subplots(2, 1, figsize=(7.5, 6.0), sharex=True)
    a.plot(tu, heldu, color="0.6", label="unbounded queue (before the limit)")
    a.plot(t, held, color="C0", label=f"limit = {o.limit} (netem's default)")
    a.axhline(o.limit, color="C3", lw=0.8, ls=":")
    a.axvline(o.fill_s, color="C3", lw=0.8, ls="--",
              label=f"fills after limit·s/(offered − rate) = {o.fill_s:.1f} s")
    a.set_ylabel(f"messages held by link {LINK}")
    a.set_title(f"--net rate=20kbit: {o.rate:.0f} B/s against {o.offered:.0f} B/s offered "
                f"({o.size} B at {o.hz:g} Hz)", fontsize=10)
    a.legend(loc="upper left", fontsize=8)
    slope = (o.offered - o.rate) / o.size
    b.plot(t, tail, color="C0", label="tail drops (limit 1000)")
    b.plot(t, [max(0.0, slope * (x - o.fill_s)) for x in t], color="C3", lw=0.8, ls="--",
           label=f"(offered − rate)/s = {slope:.1f} messages/s after the fill")
    b.set_xlabel("simulated time (s)")
    b.set_ylabel("tail drops (cumulative)")
    b.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"{args.out}: link {LINK} held at most {max(held)} (unbounded: {max(heldu)}), "
          f"{tail[-1]} tail drops by t = {t[-1]:.1f} s; predicted fill {o.fill_s:.2f} s, "
          f"{slope:.1f} drops/s")


if __name__ == "__main__":
    main()
