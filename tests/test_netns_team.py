"""A team across hosts: every host a network namespace of its own (tests/netns.py), the
processes started with the *Across machines* commands of docs/deployment.md, found by name through
their router(s) (multi-process, real Zenoh over veth pairs and a bridge).

The experiment is the paper's, shortened (robot 5 stops at 3 s instead of 60 s, Delta_d,max
1 s instead of 18 s, thresholds calibrated over 20 s runs) and run in realtime. Readiness
and every check come from the team's own messages (``fdir status --watch --json``, one
snapshot a line), the routers' "listening" line and the processes' exit codes; never a
sleep. The ``ns_lab`` fixture reaps every process and deletes every namespace, even when a
test fails.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from datetime import datetime
from pathlib import Path
from typing import Any

import pytest
from fdir.cli.procs.lease import ACT_S, session_lease
from fdir.cli.scenario.model import load_scenario
from fdir.cli.study.calibrate import resolve_thresholds
from fdir.netem import netns
from fdir.netem.netns import niced

from tests.netns import NICE, NsTeam, Watch, command

pytestmark = pytest.mark.multiprocess

ROOT = Path(__file__).resolve().parents[1]
LEASE = 2.0  # docs/deployment.md's --lease
FAULTY = 5
HEALTHY = (1, 2, 3, 4)


@pytest.fixture(scope="module")
def scenarios(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The paper experiment, shortened, under each rejoin rule (``[team] rejoin``; the
    default is "refuse"), with its thresholds calibrated once here (the processes find them
    in the session's $FDIR_CACHE instead of calibrating each; the rule is not part of the
    calibration)."""
    why = netns.unavailable()
    if why is not None:
        pytest.skip(f"no network namespaces here: {why}")
    text = (ROOT / "scenarios" / "paper_experiment.toml").read_text(encoding="utf-8")
    for old, new in (("t_start = 60.0", "t_start = 3.0"),
                     ("delta_d_max = 18.0", "delta_d_max = 1.0"),
                     ("seeds = 6\n", "seeds = 6\nduration = 20\n")):
        assert old in text, old
        text = text.replace(old, new)
    d = tmp_path_factory.mktemp("netns")
    paths = {"refuse": d / "lab.toml", "rejoin": d / "lab-rejoin.toml"}
    paths["refuse"].write_text(text, encoding="utf-8")
    ring = 'topology = "ring"\n'
    assert ring in text
    paths["rejoin"].write_text(text.replace(ring, ring + 'rejoin = "rejoin"\n'),
                               encoding="utf-8")
    # Calibrated in a process of its own, at the lab's priority (a busy machine made this
    # take a minute at ours); the processes and the checks below read it from the cache.
    code = ("import sys; from fdir.cli.study.calibrate import resolve_thresholds; "
            "from fdir.cli.scenario.model import load_scenario; "
            "resolve_thresholds(load_scenario(sys.argv[1]))")
    subprocess.run(niced([sys.executable, "-c", code, str(paths["refuse"])], NICE),
                   check=True, timeout=120)
    for rule, path in paths.items():
        sc = load_scenario(path)
        assert sc.team.rejoin == rule
        resolve_thresholds(sc)
    return paths


def _team_up(t: NsTeam, sc: Path, plant_router: str, robot_router: dict[int, str]) -> None:
    t.start("plant", "plant", command("fdir plant", SCENARIO=str(sc), ROUTER=plant_router))
    for i, router in robot_router.items():
        t.start(f"robot {i}", f"r{i}",
                command("fdir agent", SCENARIO=str(sc), ROUTER=router, ID=str(i)))


def _robot(doc: dict[str, Any], i: int) -> dict[str, Any]:
    r: dict[str, Any] = doc.get("robots", {}).get(str(i)) or {}
    return r


def _counters(doc: dict[str, Any], i: int) -> dict[str, Any]:
    c: dict[str, Any] = _robot(doc, i).get("counters") or {}
    return c


def _running(doc: dict[str, Any]) -> bool:
    return bool(doc.get("plant_alive")) and all(
        _robot(doc, i).get("alive") and _robot(doc, i).get("members") for i in range(1, 6))


def _isolated_by_all(faulty: int, healthy: Sequence[int], members: list[int]
                     ) -> Callable[[dict[str, Any]], bool]:
    def pred(doc: dict[str, Any]) -> bool:
        for i in healthy:
            r = _robot(doc, i)
            if r.get("members") != members or faulty not in (r.get("isolated") or ()):
                return False
        return True

    return pred


def _why(t: NsTeam, w: Watch) -> str:
    return f"last snapshot: {w.last}\n{t.procs.logs()}"


_ISOLATES = re.compile(r"fdir\.agent INFO robot (\d+) isolates robot (\d+) at")


def _experiment(t: NsTeam, w: Watch) -> None:
    """The paper's result: every healthy robot isolates robot 5, by its residuals, and
    nobody else, and the members end as [1, 2, 3, 4]. Members and isolations from the
    robots' Status (periodic: the latest counts), the residual decisions from each robot's
    own log (the Events that say the same are best effort for a watcher in real time)."""
    assert w.wait_for(_running, 60), _why(t, w)
    assert w.wait_for(_isolated_by_all(FAULTY, HEALTHY, [1, 2, 3, 4]), 40), _why(t, w)
    logs = {p.name: p.log() for p in t.procs.procs}
    for i in HEALTHY:
        decided = {(int(a), int(b)) for a, b in _ISOLATES.findall(logs[f"robot {i}"])}
        assert decided == {(i, FAULTY)}, (i, decided, _why(t, w))


_STAMP = r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) "


def _logged_at(log: str, pattern: str) -> float | None:
    """Wall time of the first log line matching ``pattern`` (the processes' logging
    stamps, this machine's clock), or None."""
    m = re.search(_STAMP + pattern, log, flags=re.M)
    if m is None:
        return None
    return datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()


def _pull_cable(t: NsTeam, w: Watch, robot: int, teammates: Sequence[int],
                members: Sequence[int]) -> None:
    """Robot ``robot``'s cable is pulled: its router hears nothing from it for a lease,
    drops the link and withdraws its liveliness token; every teammate excludes it (its
    own log says when, measured here from the moment the link went down) and the rest of
    the ``members`` re-form without it."""
    host = f"r{robot}"
    cut = time.time()
    t.lab.link(host, up=False)
    assert w.wait_for(lambda d: all(robot in (_robot(d, i).get("isolated") or ())
                                    for i in teammates), 30), _why(t, w)
    procs = {p.name: p for p in t.procs.procs}
    after = {}
    for i in teammates:
        at = _logged_at(procs[f"robot {i}"].log(),
                        rf"fdir\.agent WARNING robot {i}: robot {robot} went silent "
                        r"\(liveliness lost\)")
        assert at is not None, (i, _why(t, w))
        after[i] = round(at - cut, 3)
    print(f"robot {robot}'s link down: excluded after {after} s (lease {LEASE} s)")
    # --lease is the deadline for the exclusion: zenoh's session lease is shorter by what
    # the router's drop, each teammate's confirmation and its next tick take (cli/procs/
    # lease.py). Not before the session lease: until then nobody can tell a pulled cable
    # from a quiet one (the lower bound shows that the lease did it, nothing sooner).
    # The promise holds for hosts that keep up (a tick not later than ACT_S); on a machine
    # too busy for that (as test_distributed does with its realtime values) the deadline is
    # not judged, only that it was the lease and about one lease.
    session = session_lease(LEASE)
    late = max(float(_counters(w.last, i).get("lateness_p99_ms") or 0) for i in teammates)
    kept_up = late < ACT_S * 1e3
    if not kept_up:
        print(f"the robots did not keep up (lateness p99 {late:.0f} ms, load "
              f"{os.getloadavg()[0]:.1f}): the {LEASE} s deadline is not judged")
    deadline = LEASE if kept_up else LEASE + 0.75
    assert all(session - 0.05 < a < deadline for a in after.values()), (after, session, late)
    # Re-formed without it (only that: a realtime team on a busy machine may make more
    # decisions of its own meanwhile, which this test does not judge).
    assert w.wait_for(lambda d: all(robot not in (_robot(d, i).get("members") or [robot])
                                    for i in members), 20), _why(t, w)


def _down(t: NsTeam, host: str, router: str, expect: Sequence[str], team: str = "lab"
          ) -> None:
    """``fdir down`` of ``team``: it says none is left, the ``expect``-ed processes exit 0."""
    if team == "lab":  # (the realtime team's: t.watched)
        late = {i: (c.get("lateness_p50_ms"), c.get("lateness_p99_ms")) for i in range(1, 6)
                if (c := _counters(t.watched.last if t.watched else {}, i))}
        print(f"lateness p50/p99 ms per robot: {late}, load {os.getloadavg()[0]:.1f}")
    down = command("fdir down", ROUTER=router)
    assert down[-2:] == ["--team", "lab"], down
    t0 = time.monotonic()
    [(rc, out, err)] = t.run(host, [*down[:-1], team])
    print(f"fdir down --team {team}: {time.monotonic() - t0:.1f} s")
    assert rc == 0, out + err
    assert "none left" in out, out + err
    for p in t.procs.procs:
        if p.name in expect:
            assert p.popen.wait(20) == 0, f"{p.name}: {p.tail()}"


@pytest.mark.timeout(150)
def test_paper_experiment_across_seven_hosts_status_inject_a_pulled_cable_refused_down(
        ns_lab: Callable[[Sequence[str]], NsTeam], scenarios: dict[str, Path]) -> None:
    t = ns_lab(["router", "plant", "r1", "r2", "r3", "r4", "r5"])
    router = t.lab.addr("router")
    t.router("router", "router", command("fdir router", without="--connect", ROUTER=router))
    _team_up(t, scenarios["refuse"], router, dict.fromkeys(range(1, 6), router))
    w = t.watch("router", router)
    _experiment(t, w)

    # Side by side (the realtime team does not wait for us): the status and the links.
    (rc, out, err), (nrc, nout, nerr) = t.run(
        "router", [*command("fdir status", ROUTER=router), "--json"],
        [*command("fdir net", ROUTER=router), "--json"])
    assert nrc == 0, nout + nerr
    net = json.loads(nout)
    assert net["settings"]["links"] == [] and len(net["links"]) == 10, net  # ring: 2 x 5
    assert rc == 0, out + err
    doc = json.loads(out)
    assert doc["all_alive"] is True
    assert set(doc["pids"]) == {"plant", *(f"robot {i}" for i in range(1, 6))}
    for i in HEALTHY:  # (what else a realtime team decides meanwhile is not judged here)
        r = doc["robots"][str(i)]
        assert FAULTY in r["isolated"] and FAULTY not in r["members"], doc["robots"]

    # Robot 4's cable is pulled, then put back: under the default rule ("refuse") it is
    # refused, says why, and leaves (exit 3); its teammates say they refused it.
    _pull_cable(t, w, 4, (1, 2, 3, 5), (1, 2, 3))
    t.lab.link("r4", up=True)
    robot = {p.name: p for p in t.procs.procs}
    assert robot["robot 4"].popen.wait(40) == 3, robot["robot 4"].tail()
    log4 = robot["robot 4"].log()
    # It knew it was the one cut off (nothing came: no measurement, no estimate) and held
    # long before its own session noticed (the router's lease): no verdict on the others.
    assert re.search(r"robot 4: cut off from the team at t=[\d.]+: no measurement and no "
                     r"teammate's estimate for \d\.\d s", log4), log4
    decided = {(int(a), int(b)) for a, b in _ISOLATES.findall(log4)}
    assert decided == {(4, FAULTY)}, (decided, log4)
    assert re.search(r"robots \[1, 2, 3, 5\] excluded it while it was cut off: refused "
                     r"\(rejoin rule 'refuse'\); leaving the team", log4), log4
    assert w.wait_for(lambda d: all(_robot(d, i).get("members") == [1, 2, 3]
                                    for i in (1, 2, 3)), 20), _why(t, w)

    # Its process started again on its host (its own command line): a new process of a
    # running team, which excluded it; the same rule refuses it, and it says why.
    # (Meanwhile, a fault through the router: the plant acts on it, its Truth shows phi_3.)
    again = t.start("robot 4 restarted", "r4", command("fdir agent", SCENARIO=str(
        scenarios["refuse"]), ROUTER=router, ID="4"))
    [(irc, iout, ierr)] = t.run("router", command("fdir inject", ROUTER=router))
    assert irc == 0, iout + ierr
    assert "injected stop on robot 3" in iout
    assert w.wait_for(lambda d: any("fault acting on robot 3" in e for e in d["events"]), 20), \
        _why(t, w)
    assert again.popen.wait(60) == 3, again.tail()
    assert re.search(r"robot 4: restarted as a new process of a running team, but robots "
                     r"\[[\d, ]+\] excluded it when its old process went: refused \(rejoin "
                     r"rule 'refuse'\); leaving the team", again.log()), again.log()

    _down(t, "router", router, ["plant", *(f"robot {i}" for i in (1, 2, 3, 5))])
    for i in (1, 2, 3, 5):
        assert re.search(r"robot 4 is back \(its liveliness token returned\) but was excluded "
                         r"at t=[\d.]+: refused \(rejoin rule 'refuse'\)",
                         robot[f"robot {i}"].log()), robot[f"robot {i}"].tail()
    assert [p.name for p in t.procs.running()] == ["router", "watch"]


@pytest.mark.timeout(150)
def test_two_routers_a_pulled_cable_and_the_robot_rejoins(
        ns_lab: Callable[[Sequence[str]], NsTeam], scenarios: dict[str, Path]) -> None:
    t = ns_lab(["sitea", "siteb", "plant", "r1", "r2", "r3", "r4", "r5"])
    a, b = t.lab.addr("sitea"), t.lab.addr("siteb")
    t.router("router A", "sitea", command("fdir router", without="--connect", ROUTER=a))
    t.router("router B", "siteb", command("fdir router --listen tcp/$ROUTER_B", ROUTER_A=a,
                                          ROUTER_B=b))
    routers = {1: a, 2: a, 3: a, 4: b, 5: b}
    _team_up(t, scenarios["rejoin"], b, routers)
    w = t.watch("sitea", a)
    _experiment(t, w)

    # Robot 4 (on router B) loses its link; robots 1-3 (on router A) and 5 exclude it.
    _pull_cable(t, w, 4, (1, 2, 3, 5), (1, 2, 3))
    # The link comes back: under the rule "rejoin" (it was excluded for a communication
    # fault) robot 4 asks to be taken back and is a member again at every healthy robot.
    t.lab.link("r4", up=True)
    back = [1, 2, 3, 4]

    def member_again(d: dict[str, Any]) -> bool:
        return int(_counters(d, 4).get("rejoins") or 0) >= 1 and all(
            _robot(d, i).get("members") == back and 4 not in (_robot(d, i).get("isolated")
                                                              or ()) for i in back)

    assert w.wait_for(member_again, 40), _why(t, w)
    # ... and stays one once the warm-up after its return is over (no false alarm).
    sc = load_scenario(scenarios["rejoin"])
    t_in = max(float(_counters(w.last, i).get("t") or 0) for i in back)
    quiet = sc.detection.warmup_s + 1.0
    assert w.wait_for(lambda d: all(float(_counters(d, i).get("t") or 0) > t_in + quiet
                                    for i in back), 30), _why(t, w)
    assert member_again(w.last), _why(t, w)
    robot = {p.name: p for p in t.procs.procs}
    assert robot["robot 4"].popen.poll() is None, robot["robot 4"].tail()
    assert _counters(w.last, 4).get("excluded") is False
    assert _counters(w.last, 4).get("rejoin") == "rejoin"
    assert "rejoined the team as a member" in robot["robot 4"].log()
    for i in (1, 2, 3):
        assert "takes robot 4 back as a member" in robot[f"robot {i}"].log(), \
            robot[f"robot {i}"].tail()
    _down(t, "sitea", a, ["plant", *(f"robot {i}" for i in range(1, 6))])

    # The same hosts, now as a lockstep team (each step waits for the plant's measurement
    # and every neighbour's estimate; a team of its own name, so nothing of the one before
    # is in its view), and robot 4's cable pulled mid-run. Its teammates exclude it through
    # its token and step on without it; robot 4 itself, once its session notices (the link
    # is back: its router closed its side), says that a lockstep team cannot go on without
    # the plant and stops (exit 4) instead of waiting forever.
    sc_path = str(scenarios["rejoin"])

    def lockstep(argv: list[str]) -> list[str]:
        at = argv.index("--team")
        assert argv[at + 1] == "lab" and "--until-stopped" in argv, argv
        argv = [*argv[:at + 1], "lockstep", *argv[at + 2:]]
        return [*(x for x in argv if x != "--until-stopped"), "--mode", "lockstep"]

    t.start("lockstep plant", "plant", lockstep(command("fdir plant", SCENARIO=sc_path,
                                                        ROUTER=b)))
    for i, router in routers.items():
        t.start(f"lockstep robot {i}", f"r{i}", lockstep(command(
            "fdir agent", SCENARIO=sc_path, ROUTER=router, ID=str(i))))
    lw = t.watch("sitea", a, team="lockstep")
    assert lw.wait_for(lambda d: _running(d) and all(
        float(_counters(d, i).get("t") or 0) > 0.5 for i in range(1, 6)), 60), _why(t, lw)
    t.lab.link("r4", up=False)
    assert lw.wait_for(lambda d: all(4 in (_robot(d, i).get("isolated") or ()) and float(
        _counters(d, i).get("t") or 0) > float(_counters(d, 4).get("t") or 0) + 0.5
        for i in (1, 2, 3)), 30), _why(t, lw)
    t.lab.link("r4", up=True)
    robot = {p.name: p for p in t.procs.procs}
    r4 = robot["lockstep robot 4"]
    assert r4.popen.wait(30) == 4, r4.tail()
    assert re.search(r"robot 4: lost the plant at step \d+ \(t=[\d.]+\): "
                     r"this host is cut off, or the plant stopped; a lockstep team cannot go "
                     r"on without it", r4.log()), r4.log()
    for i in (1, 2, 3):
        assert "robot 4 went silent (liveliness lost)" in robot[f"lockstep robot {i}"].log()
    _down(t, "sitea", a, ["lockstep plant", *(f"lockstep robot {i}" for i in (1, 2, 3, 5))],
          team="lockstep")
    assert sorted(p.name for p in t.procs.running()) == [
        "router A", "router B", "watch", "watch lockstep"]
