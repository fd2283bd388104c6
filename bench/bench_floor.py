"""The floor under a robot process: the same team with the robots' work taken out.

A robot process does, per 100 Hz tick: wake up, read what arrived (the measurement, its
neighbours' y_hat), step its brain and its link emulation, send its Input and its y_hat, and
now and then a Status. How much of its CPU is the runtime (waking, zenoh, Python), whatever
the robot computes? This bench runs, side by side in one run, three teams of the same size
and shape (a ring, a plant, the embedded zenoh router in this process, every process a
client of it on 127.0.0.1 with the settings ``fdir up`` gives its children):

* ``bare``: skeleton processes. Each robot sleeps to its tick, drains its subscribers (ring
  channels, as the robots' mailboxes) and puts two pre-encoded payloads of the real sizes
  (its Input and its y_hat, express, the robots' QoS); the plant drains the Inputs and puts
  one Measurements payload per tick. No brain, no decoding, no asyncio.
* ``wire``: the same, plus what the wire costs: every payload received is decoded and
  validated (``fdir.netem.wire.decode``) and every payload sent is encoded from its message.
* ``core``: the same, plus the real work: each robot steps its real brain (the team
  scenario's, thresholds fixed as in bench_realtime) on what it decoded and sends its real
  Input and y_hat; the plant steps the real plant on the Inputs. What any robot process of
  this design must do, without the asyncio loop, the link emulation, the Status or the
  bookkeeping.
* ``robots``: the real team (``bench_realtime.measure``: what ``fdir up`` runs).

For each it prints the CPU a robot process costs per tick (all its threads: the median over
the robots), the plant's and the router's, and the load average. With ``--lockstep`` it also
runs the lockstep floor: skeleton robots that wait (blocking, no asyncio) for the plant's
measurement of each step and their neighbours' y_hat, and a plant that waits for every
Input, as fast as they go (bare, wire, core as above; ``--direct``: also bare and wire as
zenoh peers linked directly, not through the router: their first messages can be lost while
the peers' links form, and such a team is reported STALLED), against the real lockstep run of the
same team (``fdir run --mode lockstep``); it prints the real-time factor of each.

    python bench/bench_floor.py [--sizes 5,16] [--seconds 10] [--rounds 2] [--lockstep [--direct]]
        [--no-real] [--json]

Everything stays on 127.0.0.1; every child is this script (``--child``), started and reaped
here.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from fdir.cli.launch import launcher as ln
from fdir.cli.scenario.build import Streams, make_brain, make_plant, thresholds_from_table
from fdir.cli.scenario.model import load_scenario, packaged_scenario
from fdir.cli.scenario.overrides import apply_overrides
from fdir.netem import keys
from fdir.netem.wire import (
    Input,
    Measurements,
    YHat,
    decode,
    encode,
    trusted_input,
    trusted_measurements,
    trusted_yhat,
)
from fdir.netem.zconfig import Mode as ZMode
from fdir.netem.zconfig import ZenohSettings, free_port

HERE = Path(__file__).resolve()
TEAM = "floor"
DIM = 2  # the team scenario's


def _key(kind: str, i: int | str) -> str:
    if kind == "meas":
        return keys.measurements(TEAM)
    if i == "*":
        return keys.all_robots(TEAM, keys.Channel.INPUT)
    return keys.yhat(TEAM, int(i)) if kind == "yhat" else keys.input_(TEAM, int(i))


def _messages(n: int, i: int, k: int) -> tuple[Input, YHat, Measurements]:
    ids = tuple(range(1, n + 1))
    y = np.linspace(0.0, 1.0, n * DIM).reshape(n, DIM)
    return (trusted_input(i, k, 0.01 * k, k, np.array([0.1, -0.2])),
            trusted_yhat(i, k, 0.01 * k, k, ids, y, (), (), ()),
            trusted_measurements(k, 0.01 * k, k, ids, y))


def _open(endpoint: str, direct: bool = False) -> zenoh.Session:
    if not direct:
        return zenoh.open(ln.child_settings(endpoint).to_config())
    # a zenoh peer that also listens: the router's gossip links the team's peers directly
    return zenoh.open(ZenohSettings(mode=ZMode.PEER, connect=(endpoint,),
                                    listen=("tcp/127.0.0.1:0",)).to_config())


def _pub(s: zenoh.Session, key: str, lockstep: bool, best_effort: bool) -> zenoh.Publisher:
    cc = zenoh.CongestionControl.BLOCK if lockstep else zenoh.CongestionControl.DROP
    rel = (zenoh.Reliability.BEST_EFFORT if best_effort and not lockstep
           else zenoh.Reliability.RELIABLE)
    return s.declare_publisher(key, congestion_control=cc, reliability=rel, express=True)


def _child(args: argparse.Namespace) -> int:
    n, i, role, wire, lockstep = args.n, args.i, args.role, args.wire, args.lockstep
    s = _open(args.endpoint, args.direct)
    ring: Any = zenoh.handlers.FifoChannel(1024) if lockstep else zenoh.handlers.RingChannel(1)
    if role == "robot":
        left, right = (i - 2) % n + 1, i % n + 1
        subs = [s.declare_subscriber(_key("meas", "all"), ring)]
        subs += [s.declare_subscriber(_key("yhat", j), zenoh.handlers.FifoChannel(1024)
                                      if lockstep else zenoh.handlers.RingChannel(1))
                 for j in sorted({left, right} - {i})]
        pubs = [_pub(s, _key("input", i), lockstep, False), _pub(s, _key("yhat", i), lockstep,
                                                                   True)]
    else:
        subs = [s.declare_subscriber(_key("input", "*"), zenoh.handlers.FifoChannel(1024)
                                     if lockstep else zenoh.handlers.RingChannel(n))]
        pubs = [_pub(s, _key("meas", "all"), lockstep, False)]
    core = _Core(n, i, role, args.hz) if args.core else None
    inp, yh, ms = _messages(n, i, 0)
    payloads = [encode(inp), encode(yh)] if role == "robot" else [encode(ms)]
    # Ready once every publisher reaches a subscriber (zenoh's matching status: a client
    # sends nothing on a key before it knows of a subscriber, so a put before that is lost).
    deadline = time.monotonic() + 30.0
    while not all(getattr(p.matching_status, "matching", False) for p in pubs):
        if time.monotonic() > deadline:
            print("no subscriber matched", flush=True)
            return 1
        time.sleep(0.005)
    print("ready", flush=True)
    line = sys.stdin.readline().split()  # "go EPOCH TICKS"
    epoch, ticks, dt = float(line[1]), int(line[2]), 1.0 / args.hz
    got = 0

    def drain(sub: Any) -> None:
        nonlocal got
        while (x := sub.try_recv()) is not None:
            b = x.payload.to_bytes()
            if wire:
                decode(b, str(x.key_expr))
            got += 1

    def put() -> None:
        if core is not None:
            for p, b in zip(pubs, core.out(), strict=False):  # none before a measurement
                p.put(b)
        elif wire:
            if role == "robot":
                pubs[0].put(encode(inp))
                pubs[1].put(encode(yh))
            else:
                pubs[0].put(encode(ms))
        else:
            for p, b in zip(pubs, payloads, strict=True):
                p.put(b)

    cpu0, wall0 = time.process_time(), time.monotonic()
    late: list[float] = []
    if lockstep:
        def take(x: Any) -> None:
            nonlocal got
            got += 1
            if core is not None:
                core.take(decode(x.payload.to_bytes(), str(x.key_expr)))
            elif wire:
                decode(x.payload.to_bytes(), str(x.key_expr))

        if role == "plant":
            put()
        elif core is not None:  # the first measurement makes the brain, then its y_hat 0
            take(subs[0].recv())
            core.step(0, first=True)
            pubs[1].put(core.out()[0])
        else:  # y_hat 0: each robot's step k waits for its neighbours' y_hat k
            pubs[1].put(encode(yh) if wire else payloads[1])
        for k in range(ticks):
            if role == "robot":
                # the measurement of this step (step 0's is in already with a brain), each
                # neighbour's y_hat
                for sub in subs[1:] if core is not None and k == 0 else subs:
                    take(sub.recv())
                if core is not None:
                    core.step(k)
                put()
            else:
                for _r in range(n):
                    take(subs[0].recv())
                if core is not None:
                    core.step(k + 1)
                put()
    else:
        for k in range(ticks):
            wait = epoch + k * dt - time.time()
            if wait > 0:
                time.sleep(wait)
            else:
                late.append(-wait)
            if core is not None:
                for sub in subs:
                    while (y := sub.try_recv()) is not None:
                        core.take(decode(y.payload.to_bytes(), str(y.key_expr)))
                        got += 1
                core.step(k)
            else:
                for sub in subs:
                    drain(sub)
            put()
    cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
    late_sorted = sorted(late) + [0.0] * (ticks - len(late))
    late_sorted.sort()
    print(json.dumps({"role": role, "i": i, "cpu_us": 1e6 * cpu / ticks, "wall_s": wall,
                      "got": got, "p99_ms": 1e3 * late_sorted[int(0.99 * (ticks - 1))]}),
          flush=True)
    sys.stdin.readline()  # "end": every child stays until all are done
    s.close()  # type: ignore[no-untyped-call]
    return 0


class _Core:
    """What every robot (plant) process of this design must do, and no more: decode what
    arrived, step the real brain (plant) of the team scenario, encode and send; thresholds
    fixed as in bench_realtime (the bench measures time, not decisions)."""

    def __init__(self, n: int, i: int, role: str, hz: float) -> None:
        sc = apply_overrides(load_scenario(packaged_scenario("team")), robots=n)
        self.sc = sc.with_overrides(**{"dt": 1.0 / hz})
        self.topo = self.sc.topology()
        self.i, self.role, self.dt = i, role, self.sc.dt
        self.th = thresholds_from_table(self.sc, self.topo, [[1.0] * n for _ in range(n)])
        self.plant = make_plant(self.sc, Streams.from_seed(1)) if role == "plant" else None
        self.brain: Any = None
        self.x_m: Any = None
        self.received: dict[int, Any] = {}
        self.u = np.zeros((n, self.sc.dim))
        self.k = 0
        self.res: Any = None
        self.first: bytes | None = None

    def take(self, msg: Any) -> None:
        if isinstance(msg, Measurements):
            self.x_m = msg.x_m[msg.ids.index(self.i)]
        elif isinstance(msg, YHat):
            self.received[msg.sender] = msg
        elif isinstance(msg, Input):
            self.u[msg.sender - 1] = msg.u

    def step(self, k: int, first: bool = False) -> None:
        """Step ``k`` (the plant: to step ``k``); ``first``: only make the brain."""
        self.k, t = k, k * self.dt
        if self.plant is not None:
            if k:
                self.plant.step(t - self.dt, self.dt, self.u)
            return
        if self.x_m is None:
            return
        if self.brain is None:
            self.brain = make_brain(self.sc, self.topo, self.i, self.th[self.i], self.x_m)
        if first:
            est = self.brain.estimate()
            self.first = encode(trusted_yhat(self.i, 0, 0.0, 0, est.members, est.y_hat,
                                             est.verdicts, est.heard, est.links))
            return
        self.res = self.brain.step(t, self.x_m, self.received)

    def out(self) -> list[bytes]:
        k, t = self.k, self.k * self.dt
        if self.plant is not None:
            return [encode(trusted_measurements(k, t, k, self.sc.ids, self.plant.measure(t)))]
        if self.res is None:
            return [] if self.first is None else [self.first]
        est = self.brain.estimate()
        return [encode(trusted_input(self.i, k, t, k, self.res.u)),
                encode(trusted_yhat(self.i, k + 1, t + self.dt, k + 1, est.members, est.y_hat,
                                    est.verdicts, est.heard, est.links))]


def _team(n: int, ticks: int, hz: float, wire: bool, lockstep: bool,
          direct: bool = False, core: bool = False) -> dict[str, Any]:
    port = free_port()
    router = zenoh.open(ln.router_settings(port).to_config())
    endpoint = f"tcp/127.0.0.1:{port}"
    procs: list[subprocess.Popen[str]] = []
    load0 = os.getloadavg()[0]
    try:
        for role, i in [("plant", 0)] + [("robot", i) for i in range(1, n + 1)]:
            cmd = [sys.executable, str(HERE), "--child", "--role", role, "--i", str(i),
                   "--n", str(n), "--endpoint", endpoint, "--hz", str(hz)]
            cmd += ["--wire"] * wire + ["--lockstep"] * lockstep + ["--direct"] * direct
            cmd += ["--core"] * core
            procs.append(subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                          text=True, start_new_session=True))
        for p in procs:
            assert p.stdout is not None
            if p.stdout.readline().strip() != "ready":
                raise RuntimeError("a child did not start")
        epoch = time.time() + 0.5
        cpu0, wall0 = time.process_time(), time.monotonic()
        for p in procs:
            assert p.stdin is not None
            p.stdin.write(f"go {epoch} {ticks}\n")
            p.stdin.flush()
        # A team that has not finished in 20x its time plus 30 s is stalled (in lockstep: a
        # message lost, so somebody waits for ever): reported as such, its processes killed.
        limit = wall0 + 20.0 * ticks / hz + 30.0
        lines: list[str] = []
        readers = [threading.Thread(target=lambda p=p: lines.append(p.stdout.readline()),
                                    daemon=True) for p in procs]
        for t in readers:
            t.start()
        for t in readers:
            t.join(max(0.0, limit - time.monotonic()))
        if len(lines) < len(procs) or not all(lines):
            return {"stalled": True, "load": round(load0, 2)}
        rows = [json.loads(line) for line in lines]
        wall = time.monotonic() - wall0
        router_us = 1e6 * (time.process_time() - cpu0) / ticks
        for p in procs:
            assert p.stdin is not None
            p.stdin.write("end\n")
            p.stdin.flush()
        for p in procs:
            p.wait(timeout=20)
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, 9)
                p.wait()
        router.close()  # type: ignore[no-untyped-call]
    robots = [r for r in rows if r["role"] == "robot"]
    plant = next(r for r in rows if r["role"] == "plant")
    return {"robot_cpu_us": statistics.median(r["cpu_us"] for r in robots),
            "plant_cpu_us": plant["cpu_us"], "router_cpu_us": router_us,
            "p99_ms_max": max(r["p99_ms"] for r in robots), "wall_s": wall,
            "rtf": ticks / hz / wall, "load": round(load0, 2)}


def _real_realtime(n: int, seconds: float, hz: float) -> dict[str, Any]:
    # the bench beside this one, loaded from its file (bench/ is not a package)
    spec = importlib.util.spec_from_file_location("bench_realtime", HERE.parent /
                                                  "bench_realtime.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_realtime"] = mod  # its dataclasses look their module up
    spec.loader.exec_module(mod)
    r = mod.measure(n, seconds, hz, 1.0, 60.0)
    return {"robot_cpu_us": r.cpu_us_per_step, "plant_cpu_us": None,
            "router_cpu_us": 1e4 / hz * r.router_cpu_pct, "p99_ms_max": r.p99_ms_max,
            "load": r.load_before, "holds": r.holds}


def _real_lockstep(n: int, seconds: float) -> dict[str, Any]:
    from fdir.cli.launch.distributed import run_distributed
    from fdir.cli.procs.runspec import Mode
    from fdir.cli.study.calibrate import resolve_thresholds

    sc = apply_overrides(load_scenario(packaged_scenario("team")), robots=n, duration=seconds)
    th = resolve_thresholds(sc)
    table = tuple(tuple(th[i].constant[k] for k in sc.ids) for i in sc.ids)
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as work:
        res = run_distributed(sc, table, mode=Mode.LOCKSTEP, seed=1, port=free_port(),
                              workdir=Path(work))
    return {"rtf": sc.duration / res.wall_s, "load": round(load, 2)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="5,16")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--hz", type=float, default=100.0)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--lockstep", action="store_true")
    ap.add_argument("--no-real", action="store_true", help="only the skeleton teams")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--role", default="robot", help=argparse.SUPPRESS)
    ap.add_argument("--i", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, default=5, help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", default="", help=argparse.SUPPRESS)
    ap.add_argument("--wire", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--core", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--direct", action="store_true",
                    help="also the lockstep skeletons as zenoh peers linked directly")
    args = ap.parse_args()
    if args.child:
        return _child(args)
    ticks = round(args.seconds * args.hz)
    out: list[dict[str, Any]] = []

    def show(row: dict[str, Any]) -> None:
        out.append(row)
        if not args.json:
            if row.get("stalled"):
                print(f"{row['robots']:>3} robots  round {row['round']}  {row['kind']:<20} "
                      f"STALLED (not done in 20x its time: a message lost)  load "
                      f"{row['load']:.2f}", flush=True)
                return
            extra = (f"  {row['rtf']:6.1f}x real time" if "rtf" in row and args.lockstep
                     and row["kind"].startswith("lockstep") else "")
            plant = row.get("plant_cpu_us")
            late = ("" if row["kind"].startswith("lockstep")
                    else f"  p99 lateness {row['p99_ms_max']:7.2f} ms")
            cpu = (f"robot {row['robot_cpu_us']:6.0f} us  plant "
                   f"{'-' if plant is None else round(plant):>6} us  router "
                   f"{row['router_cpu_us']:6.0f} us per tick{late}"
                   if "robot_cpu_us" in row else "")
            print(f"{row['robots']:>3} robots  round {row['round']}  {row['kind']:<20} "
                  f"{cpu}{extra}  load {row['load']:.2f}", flush=True)

    for n in [int(s) for s in args.sizes.split(",")]:
        for rnd in range(args.rounds):
            kinds = ["bare", "wire", "core"] + ([] if args.no_real else ["robots"])
            if rnd % 2:
                kinds.reverse()
            for kind in kinds:
                row = (_real_realtime(n, args.seconds, args.hz) if kind == "robots"
                       else _team(n, ticks, args.hz, kind == "wire", False,
                                  core=kind == "core"))
                show({"robots": n, "round": rnd, "kind": kind, **row})
            if args.lockstep:
                for kind in ["lockstep bare", "lockstep wire", "lockstep core"] + (
                        ["lockstep bare direct", "lockstep wire direct"] * args.direct) + (
                        [] if args.no_real else ["lockstep robots"]):
                    row = (_real_lockstep(n, args.seconds) if kind == "lockstep robots"
                           else _team(n, ticks, args.hz, "wire" in kind, True,
                                      "direct" in kind, core="core" in kind))
                    show({"robots": n, "round": rnd, "kind": kind, **row})
    ratios = _ratios(out)
    if args.json:
        print(json.dumps({"rows": out, "ratios": ratios}))
        return 0
    for r in ratios:
        print(f"{r['robots']:>3} robots  round {r['round']}  {r['what']}: {r['ratio']:.3f}"
              f"{r['aim']}", flush=True)
    return 0


def _ratios(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The real team against its core floor, per size and round, from one run's rows: in
    lockstep the real-time factors (issue 21's aim: 0.85 or more), in real time the robot
    CPU per tick (core over real: 1 would be the floor)."""
    out: list[dict[str, Any]] = []
    keys = sorted({(r["robots"], r["round"]) for r in rows})
    for n, rnd in keys:
        got = {r["kind"]: r for r in rows if r["robots"] == n and r["round"] == rnd
               and not r.get("stalled")}
        real, core = got.get("lockstep robots"), got.get("lockstep core")
        if real and core and "rtf" in real and "rtf" in core:
            out.append({"robots": n, "round": rnd, "what": "lockstep: real team / core floor "
                        "(real-time factors)", "ratio": real["rtf"] / core["rtf"],
                        "aim": "  (aim: 0.85 or more)"})
        real, core = got.get("robots"), got.get("core")
        if real and core and real.get("robot_cpu_us") and core.get("robot_cpu_us"):
            out.append({"robots": n, "round": rnd, "what": "realtime: core floor / real "
                        "robot (CPU per tick)", "ratio": core["robot_cpu_us"] /
                        real["robot_cpu_us"], "aim": ""})
    return out


if __name__ == "__main__":
    sys.exit(main())
