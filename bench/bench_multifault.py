"""Several faults at once: the coupling between blocks, and success rates over seeds.

Three subcommands (every run in process, seeded, so the figures do not depend on the
machine's load: they may run beside other work; the sweep's process pool spreads them):

``cases``: the five cases of issue 18, each as the issue states it, at the largest number
of faulty robots f the method guarantees for its graph, and at f + 1, over ``--seeds``
seeds, on an ideal network and at 100 ms + 20 % loss. Each case is
``scenarios/paper_experiment.toml`` with ``resize = "agreement"``, 120 s, its team, graph
and fault set, run by :func:`fdir.cli.study.sweep.sweep` (``fdir sweep`` takes the same
fault set: ``--fault``). Prints a markdown table and writes it (and every row) to ``--out``.

A run succeeds when:
- *isolated* (a case within f): exit code 0 (every faulty robot isolated by every
  healthy one, no false alarm, one member list, no cut) and the formation back within
  0.01 m (RMS over the window after recovery);
- *diagnosed* (a graph the faults cut, without healing): exit code 4 with the cut named
  (the exclusions that cut it), no false alarm, and the members agreeing within each
  component.

``cases --ramps``: a ramp on robot 2 at rates from 0.0005 to 2 m/s², the same way: slower
than the scheme's rate limit it must be compensated (no robot isolates it), faster isolated.

``coupling``: single-fault runs (each robot of each graph stopping in turn), and the
largest ||^i r_j|| / ^i mu_j of the other blocks j while the fault acts, against the same
before the fault: the measurement that chose the block-by-block isolation rule (24').

``figure``: docs/figures/multifault.png, from the complete-5 case (seed 1, 100 ms + 20 %):
the residual ratios at one healthy robot about every robot, with its isolations and its one
resize; and the coupling table's peaks, if ``--coupling`` names its JSON.

    python bench/bench_multifault.py cases --seeds 20 --out /tmp/bench-multifault
    python bench/bench_multifault.py coupling --out /tmp/bench-multifault
    python bench/bench_multifault.py figure --coupling /tmp/bench-multifault/coupling.json
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import multiprocessing
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from fdir.agents.brain import Brain
from fdir.agents.topology import TopologyKind
from fdir.cli.engine.inprocess import InProcessRun, Recorder
from fdir.cli.scenario.model import Scenario, load_scenario, packaged_scenario
from fdir.cli.scenario.overrides import apply_overrides
from fdir.cli.study.calibrate import resolve_thresholds
from fdir.cli.study.sweep import Cell, Grid, Settings, cell_scenario, sweep

ROOT = Path(__file__).resolve().parents[1]
NETS = {"ideal": (0.0, 0.0), "100 ms + 20 %": (100.0, 20.0)}
NET_CELLS = {"": Cell(0.0, 0.0), "delay=100ms,loss=20%": Cell(100.0, 20.0)}


@dataclass(frozen=True)
class Case:
    """One row of the table: a team, a graph and a fault set."""

    name: str
    robots: int
    topology: str
    heal: bool
    faults: tuple[str, ...]
    expect: str  # "isolated" or "diagnosed"
    f: str  # "case", "f = 3", "f + 1 = 4"

    def scenario(self) -> Scenario:
        sc = load_scenario(packaged_scenario("paper_experiment"))
        return apply_overrides(sc, robots=self.robots, topology=TopologyKind(self.topology),
                               heal=self.heal, clear_faults=True, faults=self.faults,
                               duration=120.0, resize="agreement")


def _stops(robots: list[int], t0: float, step: float = 0.0) -> tuple[str, ...]:
    return tuple(f"{r}:stop@{t0 + n * step:g}" for n, r in enumerate(robots))


#: The issue's five cases, each with its graph's bound f (docs/scheme.md §9.6): with
#: healing any set of up to N - 2 faulty robots leaves the others connected; without it,
#: up to kappa(G) - 1 (the graph's vertex connectivity less one). At f + 1, a team of one
#: is left (with healing), or a cut graph (without).
CASES: tuple[Case, ...] = (
    Case("complete 5", 5, "complete", False, _stops([1, 2], 40), "isolated", "case"),
    Case("complete 5", 5, "complete", False, _stops([1, 2, 3], 40), "isolated", "f = 3"),
    Case("complete 5", 5, "complete", False, _stops([1, 2, 3, 4], 40), "isolated", "f + 1 = 4"),
    Case("ring 8, healed", 8, "ring", True, _stops([2, 5, 7], 30, 1.0), "isolated", "case"),
    Case("ring 8, healed", 8, "ring", True, _stops([2, 3, 4, 6, 7, 8], 30, 0.4), "isolated",
         "f = 6"),
    Case("ring 8, healed", 8, "ring", True, _stops([2, 3, 4, 5, 6, 7, 8], 30, 0.3),
         "isolated", "f + 1 = 7"),
    Case("star 6, healed", 6, "star", True, _stops([1, 3], 40), "isolated", "case"),
    Case("star 6, healed", 6, "star", True, _stops([1, 2, 3, 4], 40), "isolated", "f = 4"),
    Case("star 6, healed", 6, "star", True, _stops([1, 2, 3, 4, 5], 40), "isolated",
         "f + 1 = 5"),
    Case("ring 5, healed", 5, "ring", True, _stops([2, 4], 40), "isolated", "case"),
    Case("ring 5, healed", 5, "ring", True, _stops([2, 3, 4], 40), "isolated", "f = 3"),
    Case("ring 5, healed", 5, "ring", True, _stops([2, 3, 4, 5], 40), "isolated", "f + 1 = 4"),
    Case("ring 6, not healed", 6, "ring", False, ("2:stop@30",), "isolated", "f = 1"),
    Case("ring 6, not healed", 6, "ring", False, ("2:stop@30", "5:stop@60"), "diagnosed",
         "case, f + 1 = 2"),
)


#: Ramps on robot 2 of the paper's experiment from 40 s (no speed limit): slower than the
#: scheme's rate limit rho* = K (l_t + 3 sigma_e) / G (0.84 m/s^2 for the paper's gains),
#: compensated; faster, isolated (docs/scheme.md §9.7).
RAMPS: tuple[Case, ...] = tuple(
    Case("ramp, ring 5", 5, "ring", False, (f"2:ramp@40:rate={rate},0",),
         "compensated" if rate < 0.84 else "isolated", f"{rate} m/s²")
    for rate in (0.0005, 0.002, 0.01, 0.05, 0.2, 2.0)
)


def succeeded(row: dict[str, Any], expect: str) -> bool:
    """A sweep row's run as the case asks (module docstring)."""
    if expect == "compensated":
        return bool(row["exit_code"] == 0 and row["false_alarms"] == 0)
    if expect == "isolated":
        return bool(row["exit_code"] == 0 and row["false_alarms"] == 0
                    and row["formation_rms"] <= 0.01)
    return bool(row["exit_code"] == 4 and row["false_alarms"] == 0
                and row["cut_by"]["exclusions"] and row["members_agree_within_components"])


def cmd_cases(args: argparse.Namespace) -> None:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    pick = [c for c in (RAMPS if args.ramps else CASES)
            if args.only in c.name and args.rows in c.f]
    results: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    load0 = os.getloadavg()
    for case in pick:
        sc = case.scenario()
        row: dict[str, Any] = {"case": case.name, "f": case.f, "faults": list(case.faults),
                               "expect": case.expect}
        for label, (delay, loss) in NETS.items():
            key = (f"{case.name}_{case.f}_{label}".replace(" ", "").replace(",", "")
                   .replace("+", "p").replace("=", ""))
            res = sweep(sc, Grid((delay,), (loss,), policies=("agreement",), seeds=args.seeds),
                        out / key, Settings(), jobs=args.jobs)
            ok = [succeeded(r, case.expect) for r in res.rows]
            fails = [(r["seed"], r["exit_code"], r["problems"]) for r, good in
                     zip(res.rows, ok, strict=True) if not good]
            # A run that raised has no row: it counts against the case, named.
            fails += [(None, None, [f"run failed: {f}"]) for f in res.failed]
            runs = len(ok) + len(res.failed)
            row[label] = {"ok": sum(ok), "runs": runs, "fails": fails[:5]}
            print(f"{case.name:20s} {case.f:16s} {label:14s} {sum(ok)}/{runs}"
                  f"  (load {' '.join(f'{v:.1f}' for v in os.getloadavg())})", flush=True)
        results.append(row)
    table = _table(results)
    print(table)
    meta = {"seeds": args.seeds, "wall_s": round(time.perf_counter() - t0, 1),
            "load_before": load0, "load_after": os.getloadavg()}
    name = "ramps" if args.ramps else "cases"
    (out / f"{name}.json").write_text(json.dumps({"meta": meta, "cases": results}, indent=1))
    (out / f"{name}.md").write_text(table + "\n")


def _table(results: list[dict[str, Any]]) -> str:
    lines = ["| case | faulty robots | faults | a success is | ideal | 100 ms + 20 % |",
             "|---|---|---|---|---|---|"]
    for r in results:
        cells = []
        for label in NETS:
            v = r[label]
            cells.append(f"{v['ok']}/{v['runs']} ({100 * v['ok'] / max(1, v['runs']):.0f} %)")
        what = {"isolated": "all isolated, exit 0", "diagnosed": "cut named, exit 4",
                "compensated": "none isolates, exit 0"}[r["expect"]]
        lines.append(f"| {r['case']} | {r['f']} | {' '.join(r['faults'])} | {what} | "
                     f"{cells[0]} | {cells[1]} |")
    return "\n".join(lines)


# ---- coupling ---------------------------------------------------------------------------------

SHAPES = (("ring", 5, False), ("complete", 5, False), ("ring", 8, True), ("star", 6, True),
          ("ring", 6, False))


def coupling_run(topo: str, robots: int, heal: bool, net: str, k: int,
                 t0: float = 40.0) -> dict[str, Any]:
    """Robot k stops at t0: the peak ratio ||^i r_j|| / ^i mu_j over the healthy robots i
    for the faulty block (j = k), the own block (j = i) and the other blocks, before the
    fault and from it to the resize."""
    sc = load_scenario(packaged_scenario("paper_experiment"))
    sc = apply_overrides(sc, clear_faults=True, duration=120.0, resize="agreement",
                         robots=robots, topology=TopologyKind(topo), heal=heal,
                         faults=[f"{k}:stop@{t0:g}"])
    sc = cell_scenario(sc, NET_CELLS[net])  # as the sweep's cells: their calibrations serve
    th = resolve_thresholds(sc)
    peak = dict.fromkeys(("before", "other", "own", "faulty"), 0.0)

    def rec(t: float, brains: dict[int, Brain]) -> None:
        for i, b in brains.items():
            if i == k or not b.isolating(t) or b.excluded_at is not None or b.cut:
                continue
            if t >= t0 and k not in b.members:
                continue  # resized: the fault no longer acts on this robot's observer
            ratio = b.residual_norms() / b.threshold(t)
            for p, j in enumerate(b.members):
                key = ("before" if t < t0 else "faulty" if j == k else "own" if j == i
                       else "other")
                peak[key] = max(peak[key], float(ratio[p]))

    run = InProcessRun(sc, th, recorder=Recorder(rec), record_truth=False)
    run.advance()
    wrong = sorted({(d.by, d.robot) for d in run.isolations if d.robot != k})
    return {"topology": topo, "robots": robots, "heal": heal, "net": net or "ideal", "k": k,
            "peak": {a: round(v, 3) for a, v in peak.items()}, "wrong": wrong}


def cmd_coupling(args: argparse.Namespace) -> None:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    nets = ["", "delay=100ms,loss=20%"]
    jobs = [(t, n, h, net, k) for t, n, h in SHAPES for net in nets for k in range(1, n + 1)]
    rows: list[dict[str, Any]] = []
    with cf.ProcessPoolExecutor(args.jobs or os.cpu_count() or 1,
                                mp_context=multiprocessing.get_context("spawn")) as ex:
        for f in [ex.submit(coupling_run, *j) for j in jobs]:
            rows.append(f.result())
    lines = ["| graph | network | before the fault: peak | while it acts: other blocks | "
             "own block | faulty block | wrong isolations |", "|---|---|---|---|---|---|---|"]
    for t, n, h in SHAPES:
        for net in ("ideal", "delay=100ms,loss=20%"):
            rs = [r for r in rows if (r["topology"], r["robots"], r["heal"], r["net"])
                  == (t, n, h, net)]
            pk = {a: max(r["peak"][a] for r in rs) for a in ("before", "other", "own")}
            lo = min(r["peak"]["faulty"] for r in rs)
            hi = max(r["peak"]["faulty"] for r in rs)
            wrong = sum(len(r["wrong"]) for r in rs)
            lines.append(f"| {t} {n}{', healed' if h else ''} | {net} | {pk['before']:.2f} | "
                         f"{pk['other']:.2f} | {pk['own']:.2f} | {lo:.1f} to {hi:.1f} | "
                         f"{wrong} |")
    table = "\n".join(lines)
    print(table)
    (out / "coupling.json").write_text(json.dumps(rows, indent=1))
    (out / "coupling.md").write_text(table + "\n")


# ---- the figure -------------------------------------------------------------------------------

def cmd_figure(args: argparse.Namespace) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    case = CASES[0]
    sc = cell_scenario(case.scenario(), Cell(100.0, 20.0))
    th = resolve_thresholds(sc)
    who = 3
    ts: list[float] = []
    ratios: list[list[float]] = []

    def rec(t: float, brains: dict[int, Brain]) -> None:
        if t < 30.0 or t > 60.0:
            return
        b = brains[who]
        r = b.residual_norms() / b.threshold(t)
        ts.append(t)
        ratios.append([float(r[b.members.index(k)]) if k in b.members else np.nan
                       for k in sc.ids])

    run = InProcessRun(sc, th, recorder=Recorder(rec), record_truth=False)
    run.advance(until=round(60.0 / sc.dt))
    panels = 2 if args.coupling else 1
    fig, axes = plt.subplots(1, panels, figsize=(6.4 * panels, 4.0), squeeze=False)
    ax = axes[0][0]
    arr = np.array(ratios)
    for p, k in enumerate(sc.ids):
        if k == who:
            continue
        ax.plot(ts, arr[:, p], lw=1.2 if k in (1, 2) else 0.8,
                label=f"about robot {k}" + (" (stopped at 40 s)" if k in (1, 2) else ""))
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    for d in run.isolations:
        if d.by == who:
            ax.axvline(d.t, color="tab:red", lw=0.8, ls=":")
    drops = sorted({z.t for z in run.resizes if z.by == who})
    for t in drops:
        ax.axvline(t, color="tab:green", lw=1.0)
    ax.set_yscale("symlog", linthresh=1.0)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(f"robot {who}: ||r_k|| / mu_k")
    ax.set_title("complete 5, robots 1 and 2 stop at 40 s (100 ms + 20 %):\n"
                 "each block crosses on its own (red: isolations), one resize (green)",
                 fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    if args.coupling:
        rows = json.loads(Path(args.coupling).read_text())
        ax2 = axes[0][1]
        labels: list[str] = []
        before: list[float] = []
        other: list[float] = []
        for topo, n, h in SHAPES:
            for net in ("ideal", "delay=100ms,loss=20%"):
                rs = [r for r in rows if (r["topology"], r["robots"], r["heal"], r["net"])
                      == (topo, n, h, net)]
                if not rs:
                    continue
                labels.append(f"{topo} {n}{'h' if h else ''}\n{'ideal' if net == 'ideal' else '100/20'}")
                before.append(max(r["peak"]["before"] for r in rs))
                other.append(max(r["peak"]["other"] for r in rs))
        x = np.arange(len(labels))
        ax2.bar(x - 0.2, before, 0.4, label="fault-free (before the stop)")
        ax2.bar(x + 0.2, other, 0.4, label="other blocks while a robot is stopped")
        ax2.axhline(1.0, color="k", lw=0.8, ls="--")
        ax2.set_xticks(x, labels, fontsize=6)
        ax2.set_ylabel("peak ||r_j|| / mu_j")
        ax2.set_title("coupling between blocks, single stops (each robot in turn)", fontsize=9)
        ax2.legend(fontsize=7)
    fig.tight_layout()
    dest = Path(args.png)
    dest.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(dest, dpi=110)
    print(f"wrote {dest}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("cases", help="success rates of the five cases at f and f + 1")
    c.add_argument("--seeds", type=int, default=20)
    c.add_argument("--jobs", type=int, default=None)
    c.add_argument("--only", default="", help="only the cases whose name holds this")
    c.add_argument("--rows", default="",
                   help="only the rows whose faulty-robot column holds this ('case', 'f =')")
    c.add_argument("--ramps", action="store_true",
                   help="the ramps of several rates instead of the five cases")
    c.add_argument("--out", default="/tmp/bench-multifault")
    k = sub.add_parser("coupling", help="the coupling between blocks in single-fault runs")
    k.add_argument("--jobs", type=int, default=None)
    k.add_argument("--out", default="/tmp/bench-multifault")
    f = sub.add_parser("figure", help="docs/figures/multifault.png")
    f.add_argument("--coupling", default="", help="coupling.json of the coupling command")
    f.add_argument("--png", default=str(ROOT / "docs" / "figures" / "multifault.png"))
    args = ap.parse_args()
    {"cases": cmd_cases, "coupling": cmd_coupling, "figure": cmd_figure}[args.cmd](args)


if __name__ == "__main__":
    main()
