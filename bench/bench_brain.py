"""The brain's share of a step: a bit-for-bit checker and an instruction-count harness.

Three subcommands:

``hash``: runs in-process paper_sim, paper_experiment (seed 3), team.toml (40 s with a
stop fault, and again with healing and with ``--net delay=50ms,loss=10%``) and the rejoin
drill of tests/test_brain_rejoin.py, and hashes every brain's per-step outputs (u, y_hat,
U, z, phi_hat, residuals, thresholds, the published estimate with its verdicts,
heartbeats and links, the decisions and their times) and each run's summary JSON (less the
wall-clock fields, and the fields listed in ``_ADDED``). A change that only removes Python
overhead must print the same hashes.
Thresholds (one set per run, by label) are saved to ``--thresholds`` on the first run
(delete the file to start afresh) and reused, so a change to the
calibration fingerprint's files does not recalibrate (``--fresh`` recalibrates and hashes
the thresholds too: they are fault-free brain runs).

``replay``: records every brain's inputs (t, x_m, the neighbours' estimates) in one
in-process run, then steps deep copies of the brains on them again (``--replay 0``:
record only). Under ``valgrind --tool=cachegrind --cache-sim=no`` the difference between
``--replay 1`` and ``--replay 0`` is the instructions of ``Brain.step`` alone, free of the
machine's load. It also prints the replay's wall time per step (hot caches, load noted).

``profile``: cProfile of the replay, per function (tottime per brain step).

``cold``: one robot's Brain.step timed hot (back to back), after a tick's sleep and after
evicting the caches, side by side: why the same step costs more in a robot process.

    python bench/bench_brain.py hash
    python bench/bench_brain.py replay --robots 5 --steps 2000 --replay 1
    python bench/bench_brain.py cold --robots 16 --steps 1000 --rounds 5
    valgrind --tool=cachegrind --cache-sim=no --cachegrind-out-file=/dev/null \\
        python bench/bench_brain.py replay --robots 16 --steps 1000 --replay 1
"""

from __future__ import annotations

import argparse
import copy
import cProfile
import hashlib
import json
import os
import pickle
import pstats
import statistics
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from fdir.agents.brain import Brain, EstimateLike, StepResult, Thresholds
from fdir.agents.topology import TopologyKind
from fdir.cli.engine.inprocess import InProcessRun
from fdir.cli.scenario.model import Scenario, load_scenario, packaged_scenario
from fdir.cli.scenario.overrides import apply_overrides
from fdir.cli.study.calibrate import resolve_thresholds
from fdir.cli.study.summary import summarise
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

RUNS: dict[str, tuple[str, dict[str, Any]]] = {
    "paper_sim": ("paper_sim", {}),
    "paper_experiment_s3": ("paper_experiment", {"seed": 3}),
    "team_stop": ("team", {"duration": 40.0, "faults": ["3:stop@10"]}),
    "team_heal": ("team", {"duration": 40.0, "faults": ["3:stop@10"], "heal": True}),
    "team_net": ("team", {"duration": 40.0, "faults": ["3:stop@10"],
                          "net": ["delay=50ms,loss=10%"]}),
    "paper_experiment_net": ("paper_experiment", {"net": ["delay=50ms,loss=10%"]}),
}

_WALL = ("wall_s", "rtf", "engine")  # how fast, and which path ran: not what it decided
# Summary fields added after these hashes were first taken (issue 20: the plant model, the
# team's message loss, the radio's drop counter): left out, so the hash of the same outputs
# stays comparable across the change. Everything else of the summary is hashed.
_ADDED = ("plant", "messages")
_ADDED_LINK = ("dropped_radio",)


def _scenario(name: str, over: dict[str, Any]) -> Scenario:
    sc = load_scenario(packaged_scenario(name))
    return apply_overrides(sc, **over) if over else sc


def _feed(h: Any, *items: object) -> None:
    for it in items:
        if isinstance(it, np.ndarray):
            h.update(str(it.shape).encode())
            h.update(np.ascontiguousarray(it).tobytes())
        else:
            h.update(repr(it).encode())


class StepHasher:
    """Wraps ``Brain.step`` (whatever its code) and hashes what each step produced."""

    def __init__(self) -> None:
        self.h: dict[int, Any] = {}
        self._orig = Brain.step

    def __enter__(self) -> StepHasher:
        orig = self._orig
        hashes = self.h

        def step(b: Brain, t: float, x_m: FloatArray,
                 received: Mapping[int, EstimateLike]) -> StepResult:
            res = orig(b, t, x_m, received)
            h = hashes.get(b.id)
            if h is None:
                h = hashes[b.id] = hashlib.sha256()
            est = res.estimate
            _feed(h, t, res.u, est.members, est.y_hat, est.verdicts, est.heard, est.links,
                  res.isolations, res.resizes, res.notes, res.neighbours_changed,
                  b.U, b.z, b.phi_hat, b.last_residual, b.threshold(t), b.members,
                  b.neighbours, sorted(b.isolated.items()), sorted(b.heard.items()),
                  b.t_fault, b.excluded_at, b.cut)
            return res

        Brain.step = step  # type: ignore[method-assign,assignment]
        return self

    def __exit__(self, *exc: object) -> None:
        Brain.step = self._orig  # type: ignore[method-assign]

    def digest(self) -> str:
        top = hashlib.sha256()
        for i in sorted(self.h):
            top.update(self.h[i].digest())
        return top.hexdigest()[:16]


def _thresholds(sc: Scenario, key: str, store: dict[str, Any], fresh: bool) -> dict[int, Thresholds]:
    if not fresh and key in store:
        th: dict[int, Thresholds] = store[key]
        return th
    th = resolve_thresholds(sc)
    store[key] = th
    return th


def _summary_hash(sc: Scenario, run: InProcessRun) -> str:
    s = summarise(sc, run.result())
    for k in (*_WALL, *_ADDED):
        s.pop(k, None)
    for counters in s.get("links", {}).values():
        for k in _ADDED_LINK:
            counters.pop(k, None)
    return hashlib.sha256(json.dumps(s, sort_keys=True, default=repr).encode()).hexdigest()[:16]


def _rejoin_hash() -> str:
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "_rejoin", Path(__file__).resolve().parent.parent / "tests" / "test_brain_rejoin.py")
    assert spec is not None and spec.loader is not None
    rj = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(rj)

    with StepHasher() as hs:
        brains, plant, isolations, notes, t_back = rj._run(rejoin=True, again=True,
                                                          end=rj.AGAIN + 1.5)
    h = hashlib.sha256(hs.digest().encode())
    _feed(h, isolations, notes, t_back, plant.x, {i: b.members for i, b in brains.items()})
    return h.hexdigest()[:16]


def cmd_hash(args: argparse.Namespace) -> None:
    path = Path(args.thresholds)
    store: dict[str, Any] = pickle.loads(path.read_bytes()) if path.exists() else {}
    out: dict[str, dict[str, str]] = {}
    for label, (name, over) in RUNS.items():
        if args.only and label not in args.only:
            continue
        sc = _scenario(name, over)
        th = _thresholds(sc, label, store, args.fresh)
        t0 = time.perf_counter()
        with StepHasher() as hs:
            # The reference path: every robot's Brain.step, each one hashed (the batch,
            # cli/engine/batch.py, leaves most steps to its arrays; tests/test_batch.py
            # holds it to this path bit for bit).
            run = InProcessRun(sc, th, sc.seed, reference=True)
            run.advance()
        row = {"steps": hs.digest(), "summary": _summary_hash(sc, run)}
        if args.fresh:
            h = hashlib.sha256()
            for i in sorted(th):
                t = th[i]
                _feed(h, sorted(t.constant.items()), sorted(t.transient.items()), t.decay,
                      t.source, sorted((sorted(k), sorted(v.items())) for k, v in t.after.items()))
            row["thresholds"] = h.hexdigest()[:16]
        out[label] = row
        print(f"{label:24s} {json.dumps(row)}  ({time.perf_counter() - t0:.1f} s)", flush=True)
    if not args.only or "rejoin" in args.only:
        out["rejoin"] = {"steps": _rejoin_hash()}
        print(f"{'rejoin':24s} {json.dumps(out['rejoin'])}", flush=True)
    if not path.exists():
        path.write_bytes(pickle.dumps(store))
    total = hashlib.sha256(json.dumps(out, sort_keys=True).encode()).hexdigest()[:16]
    print(f"ALL {total}")


def _fake_thresholds(sc: Scenario) -> dict[int, Thresholds]:
    """Large constant thresholds (no calibration for a bench team of any size): the brain
    runs every line of a fault-free step; nobody isolates anybody."""
    ids = sc.topology().ids
    # decay 7: the transient of (28) ends after about 5 s, as a real team's does in 20 s.
    return {i: Thresholds(dict.fromkeys(ids, 1.0), dict.fromkeys(ids, 1.0), 7.0) for i in ids}


def _bench_scenario(robots: int, steps: int) -> Scenario:
    sc = load_scenario(packaged_scenario("team"))
    return apply_overrides(sc, robots=robots, topology=TopologyKind.RING,
                           duration=steps * sc.dt)


Tape = list[tuple[int, float, FloatArray, dict[int, EstimateLike]]]


def record(robots: int, steps: int, own: bool = False) -> tuple[dict[int, Brain], Tape]:
    """``own``: each replayed brain gets its own Reference, as in a robot process (the
    in-process runner's brains share one, which computes the feed-forward once a step)."""
    sc = _bench_scenario(robots, steps)
    run = InProcessRun(sc, _fake_thresholds(sc), sc.seed, record_truth=False, reference=True)
    start = copy.deepcopy(run.brains)
    if own:
        for b in start.values():
            b.reference = copy.deepcopy(b.reference)
    tape: Tape = []
    orig = Brain.step

    def step(b: Brain, t: float, x_m: FloatArray,
             received: Mapping[int, EstimateLike]) -> StepResult:
        tape.append((b.id, t, x_m.copy(), dict(received)))
        return orig(b, t, x_m, received)

    Brain.step = step  # type: ignore[method-assign,assignment]
    try:
        run.advance()
    finally:
        Brain.step = orig  # type: ignore[method-assign]
    return start, tape


def replay(brains: dict[int, Brain], tape: Tape) -> None:
    for i, t, xm, rec in tape:
        brains[i].step(t, xm, rec)


def cmd_replay(args: argparse.Namespace) -> None:
    start, tape = record(args.robots, args.steps, args.own_reference)
    if not args.replay:
        print(f"recorded {len(tape)} brain steps (no replay)")
        return
    best = float("inf")
    for _ in range(args.replay):
        brains = copy.deepcopy(start)
        t0 = time.perf_counter()
        replay(brains, tape)
        best = min(best, time.perf_counter() - t0)
    ref = "own Reference each" if args.own_reference else "one shared Reference"
    print(f"{args.robots} robots ({ref}), {len(tape)} brain steps replayed: "
          f"{1e6 * best / len(tape):.1f} us per Brain.step (best of {args.replay}, hot caches; "
          f"load average {' '.join(f'{v:.2f}' for v in os.getloadavg())})")


def cmd_cold(args: argparse.Namespace) -> None:
    """One robot's Brain.step (robot 1, its own Reference, as in a robot process) on its
    recorded inputs, timed (the thread's CPU clock) four ways side by side, round after
    round: back to back (hot caches, as in process); with a sleep of one tick between
    steps (as a realtime robot: whatever else the machine runs meanwhile takes the caches);
    with a sweep of ``--evict-mb`` MB of memory between steps (the caches taken for sure,
    by this thread); and the sweep alone (its own cost, subtracted). The instructions are
    the same every way (the same code on the same inputs): a difference in time is cycles
    per instruction, i.e. the caches and the core's state."""
    start, tape = record(args.robots, args.steps, own=True)
    mine = [(t, xm, rec) for i, t, xm, rec in tape if i == 1]
    buf = np.zeros(args.evict_mb * (1 << 20) // 8)
    dt = 0.01

    def run(mode: str) -> float:
        b = copy.deepcopy(start[1])
        spent = 0.0
        for t, xm, rec in mine:
            if mode == "sleep":
                time.sleep(dt)
            elif mode in ("evict", "evict_only"):
                np.add(buf, 1.0, out=buf)  # every cache line of the buffer, read and written
            if mode == "evict_only":
                continue
            c0 = time.thread_time()
            b.step(t, xm, rec)
            spent += time.thread_time() - c0
        return 1e6 * spent / len(mine)

    rows: dict[str, list[float]] = {m: [] for m in ("hot", "sleep", "evict")}
    for r in range(args.rounds):
        for mode in (list(rows) if r % 2 == 0 else list(rows)[::-1]):
            rows[mode].append(run(mode))
        load = " ".join(f"{v:.2f}" for v in os.getloadavg())
        print(f"round {r}: " + ", ".join(f"{m} {v[-1]:.1f} us" for m, v in rows.items())
              + f" per Brain.step  (load average {load})", flush=True)
    med = {m: statistics.median(v) for m, v in rows.items()}
    print(f"{args.robots} robots, robot 1's {len(mine)} steps, median of {args.rounds} rounds: "
          f"hot {med['hot']:.1f} us, after a {1e3 * dt:g} ms sleep {med['sleep']:.1f} us "
          f"({med['sleep'] / med['hot']:.2f}x), after evicting {args.evict_mb} MB "
          f"{med['evict']:.1f} us ({med['evict'] / med['hot']:.2f}x)")


def cmd_profile(args: argparse.Namespace) -> None:
    start, tape = record(args.robots, args.steps, args.own_reference)
    brains = copy.deepcopy(start)
    prof = cProfile.Profile()
    prof.enable()
    replay(brains, tape)
    prof.disable()
    st = pstats.Stats(prof)
    rows: list[tuple[float, int, str]] = []
    stats: dict[tuple[str, int, str], tuple[int, int, float, float, Any]] = st.stats  # type: ignore[attr-defined]
    for (fn, line, name), (_cc, nc, tt, _ct, _callers) in stats.items():
        rows.append((tt, nc, f"{os.path.basename(fn)}:{line}({name})"))
    rows.sort(reverse=True)
    n = len(tape)
    print(f"cProfile of {n} brain steps ({args.robots} robots); tottime per brain step "
          "(cProfile inflates small calls):")
    for tt, nc, where in rows[: args.top]:
        print(f"  {1e6 * tt / n:7.2f} us  {nc / n:6.2f} calls/step  {where}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    h = sub.add_parser("hash", help="hash every brain's per-step outputs")
    h.add_argument("--thresholds", default="/tmp/bench_brain_thresholds.pkl")
    h.add_argument("--fresh", action="store_true", help="recalibrate, hash the thresholds")
    h.add_argument("--only", nargs="*", default=[])
    for name in ("replay", "profile", "cold"):
        r = sub.add_parser(name)
        r.add_argument("--robots", type=int, default=5)
        r.add_argument("--steps", type=int, default=2000)
        r.add_argument("--own-reference", action="store_true",
                       help="one Reference per brain, as in a robot process")
        if name == "replay":
            r.add_argument("--replay", type=int, default=1, help="replays (0: record only)")
        elif name == "cold":
            r.add_argument("--rounds", type=int, default=5)
            r.add_argument("--evict-mb", type=int, default=8)
        else:
            r.add_argument("--top", type=int, default=25)
    args = ap.parse_args()
    cmds: dict[str, Callable[[argparse.Namespace], None]] = {
        "hash": cmd_hash, "replay": cmd_replay, "profile": cmd_profile, "cold": cmd_cold}
    cmds[args.cmd](args)


if __name__ == "__main__":
    main()
