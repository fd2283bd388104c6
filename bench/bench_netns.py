"""Across hosts: how soon a robot whose cable is pulled is excluded, per lease.

For each lease L (``--lease L``: the deadline for the exclusion, cli/procs/lease.py) it makes a lab of network namespaces (fdir.netem.netns: a router host, a
plant host and five robot hosts on a bridge; root only), starts the router (lease 2 L) and
the team (`scenarios/team.toml`, realtime, every process with lease L) exactly as the
*Across machines* section of docs/deployment.md does, waits until every robot reports, sets
robot 4's interface down, and reads from the robots' own logs (same machine clock) when each
teammate excluded it (its liveliness token gone) and when robot 4 knew it was cut off
(its "cut off from the team" line), then sets the link up again and times
until robot 4 is refused (its process exits with code 3) or, with ``--rule rejoin``, until
it is a member again (its log says it rejoined). Every process is reaped and every
namespace deleted, whatever happens.

    sudo .venv/bin/python bench/bench_netns.py                 # leases 1, 2, 4 s
    sudo .venv/bin/python bench/bench_netns.py --leases 2,10 --json
    sudo .venv/bin/python bench/bench_netns.py --leases 2 --rule rejoin

Expected: exclusion within the lease, about 0.2 s before it: zenoh's session lease is
L - 0.5 s, then the router's close (at most its keep-alive interval, 0.1 s), a teammate's
0.2 s confirmation and a tick; robot 4 holds about 2 s after the pull (nothing came).

Each row prints the load average: a busy machine delays every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path

from fdir.cli.scenario.model import load_scenario, packaged_scenario
from fdir.cli.study.calibrate import resolve_thresholds
from fdir.netem import netns
from fdir.netem.netns import Lab, LineReader, Procs

FDIR = [sys.executable, "-m", "fdir.cli"]
_SILENT = re.compile(r"^(\S+ \S+) fdir\.agent WARNING robot (\d+): robot 4 went silent")
_DROPS = re.compile(r"^(\S+ \S+) fdir\.agent INFO robot (\d+) drops robot 4 at")
_CUT_OFF = re.compile(r"^(\S+ \S+) fdir\.agent WARNING robot 4: cut off from the team",
                      re.M)
_REJOINED = re.compile(r"^(\S+ \S+) fdir\.agent WARNING robot 4: rejoined the team", re.M)


@dataclass
class Row:
    lease_s: float
    excluded_after_s: dict[int, float]  # teammate -> s from the cut to its exclusion
    reformed_after_s: dict[int, float]  # teammate -> s from the cut to its resize without 4
    rule: str
    back_after_s: float | None  # s from the link back up to robot 4's exit (code 3, refuse)
    #                             or to its "rejoined" (rejoin)
    robot4_exit: int | None  # None: still running (as it should under rejoin)
    load: str
    cut_off_after_s: float | None = None  # s from the cut to robot 4's own "cut off"
    within_lease: bool = False  # every teammate excluded it before L had passed


def _stamp(text: str) -> float:
    return datetime.strptime(text, "%Y-%m-%d %H:%M:%S,%f").timestamp()


def _wait_line(reader: LineReader, pred: object, timeout: float) -> dict[str, object] | None:
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        line = reader.next(left)
        if line is None:
            return None
        try:
            doc = json.loads(line)
        except ValueError:
            continue
        if callable(pred) and pred(doc):
            return dict(doc)
    return None


def _running(doc: dict[str, object]) -> bool:
    robots = doc.get("robots")
    return isinstance(robots, dict) and bool(doc.get("plant_alive")) and all(
        (robots.get(str(i)) or {}).get("members") for i in range(1, 6))


def run_one(lease: float, workdir: Path, rule: str) -> Row:
    text = packaged_scenario("team").read_text(encoding="utf-8")
    ring = 'topology = "ring"\n'
    path = workdir / "team.toml"
    path.write_text(text.replace(ring, f'{ring}rejoin = "{rule}"\n'), encoding="utf-8")
    sc = str(path)
    lab = Lab.create(["router", "plant", "r1", "r2", "r3", "r4", "r5"], subnet="10.47.90")
    procs = Procs(lab, workdir)
    try:
        addr = lab.addr("router")
        ep = f"tcp/{addr}:7447"
        common = ["--team", "lab", "--connect", ep, "--allow-remote", "--lease", f"{lease:g}"]
        router = procs.start("router", "router", [*FDIR, "router", "--listen", ep,
                                                  "--allow-remote", "--lease", f"{2 * lease:g}"],
                             pipe=True)
        line = LineReader(router.popen).next(30)
        if line is None or "listening" not in line:
            raise RuntimeError(f"router: {line!r}\n{router.tail()}")
        procs.start("plant", "plant", [*FDIR, "plant", "--scenario", sc, *common,
                                       "--until-stopped"])
        for i in range(1, 6):
            procs.start(f"robot {i}", f"r{i}", [*FDIR, "agent", "--id", str(i), "--scenario", sc,
                                                *common, "--until-stopped"])
        watch = procs.start("watch", "router", [*FDIR, "status", "--connect", ep,
                                                "--allow-remote", "--team", "lab", "--watch",
                                                "--json"], pipe=True)
        if _wait_line(LineReader(watch.popen), _running, 90) is None:
            raise RuntimeError("the team did not come up\n" + procs.logs())
        cut = time.time()
        lab.link("r4", up=False)
        by_robot = {p.name: p for p in procs.procs}
        excluded: dict[int, float] = {}
        reformed: dict[int, float] = {}
        deadline = time.monotonic() + 10 * lease + 20
        while (len(excluded) < 4 or len(reformed) < 4) and time.monotonic() < deadline:
            for i in (1, 2, 3, 5):
                for ln in by_robot[f"robot {i}"].log().splitlines():
                    for pat, got in ((_SILENT, excluded), (_DROPS, reformed)):
                        m = pat.match(ln)
                        if m and i not in got:
                            got[i] = round(_stamp(m.group(1)) - cut, 3)
            time.sleep(0.1)  # polling log files the processes write; not a readiness signal
        back = time.time()
        lab.link("r4", up=True)
        r4 = by_robot["robot 4"]
        code: int | None = None
        after: float | None = None
        if rule == "refuse":
            try:
                code = r4.popen.wait(30 + 4 * lease)
                after = round(time.time() - back, 3)
            except subprocess.TimeoutExpired:
                print(f"lease {lease:g} s: robot 4 did not leave after its link came back:\n"
                      f"{r4.tail(8)}", file=sys.stderr)
        else:
            deadline = time.monotonic() + 30 + 4 * lease
            while after is None and time.monotonic() < deadline and r4.popen.poll() is None:
                m = _REJOINED.search(r4.log())
                if m:
                    after = round(_stamp(m.group(1)) - back, 3)
                time.sleep(0.1)  # polling a log file; not a readiness signal
            code = r4.popen.poll()
        m = _CUT_OFF.search(r4.log())
        cut_off = round(_stamp(m.group(1)) - cut, 3) if m else None
        within = len(excluded) == 4 and max(excluded.values()) < lease
        return Row(lease, excluded, reformed, rule, after, code, _load(), cut_off, within)
    finally:
        procs.reap()
        lab.close()


def _load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--leases", default="1,2,4",
                    help="the processes' --lease in s (at least 1), comma-separated")
    ap.add_argument("--rule", choices=("refuse", "rejoin"), default="refuse",
                    help="the scenario's [team] rejoin rule (default: refuse)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    why = netns.unavailable()
    if why is not None:
        print(f"bench_netns: cannot make network namespaces: {why}", file=sys.stderr)
        return 2
    netns.remove_leftovers()
    # Once here, not in each of the seven processes (they find it in the same cache).
    resolve_thresholds(load_scenario(packaged_scenario("team")))
    rows = []
    with tempfile.TemporaryDirectory(prefix="fdir-bench-netns-") as tmp:
        for n, lease in enumerate(float(x) for x in args.leases.split(",")):
            d = Path(tmp) / f"run{n}"
            d.mkdir()
            row = run_one(lease, d, args.rule)
            rows.append(row)
            if not args.json:
                ex = row.excluded_after_s
                worst = max(ex.values()) if ex else float("nan")
                print(f"lease {lease:4g} s: robot 4 excluded by {sorted(ex)} after "
                      f"{min(ex.values()) if ex else float('nan'):.2f}..{worst:.2f} s "
                      f"({worst - lease:+.2f} s: {'within' if row.within_lease else 'PAST'}"
                      f" the lease), robot 4 cut off after {row.cut_off_after_s} s, re-formed "
                      f"without it after {max(row.reformed_after_s.values(), default=0):.2f} s"
                      f"; link back -> "
                      f"{'refused' if args.rule == 'refuse' else 'rejoined'} after "
                      f"{row.back_after_s} s (exit {row.robot4_exit})   load {row.load}",
                      flush=True)
    if args.json:
        print(json.dumps([asdict(r) for r in rows]))
    ok = all(len(r.excluded_after_s) == 4 and r.back_after_s is not None
             and r.robot4_exit == (3 if r.rule == "refuse" else None) for r in rows)
    if not ok:
        print(f"bench_netns: some run did not exclude robot 4 and then "
              f"{'refuse' if args.rule == 'refuse' else 're-admit'} it (see rows)",
              file=sys.stderr)
    late = [r.lease_s for r in rows if not r.within_lease]
    if late:
        print(f"bench_netns: with --lease {late}, robot 4 was not excluded within the lease "
              "(a busy machine?)", file=sys.stderr)
        ok = False
    return 0 if ok else 1


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    raise SystemExit(main())
