"""A team across hosts: every host a network namespace of its own (tests/netns.py), the
processes started with the README's *Across machines* commands, found by name through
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
import re
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import pytest
from fdir.cli.scenario.calibrate import resolve_thresholds
from fdir.cli.scenario.model import load_scenario

from tests.netns import NsTeam, Watch, command

pytestmark = pytest.mark.multiprocess

ROOT = Path(__file__).resolve().parents[1]
LEASE = 2.0  # the README's --lease
FAULTY = 5
HEALTHY = (1, 2, 3, 4)


@pytest.fixture(scope="module")
def scenario(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The paper experiment, shortened, with its thresholds calibrated once here (the
    processes find them in the session's $FDIR_CACHE instead of calibrating each)."""
    text = (ROOT / "scenarios" / "paper_experiment.toml").read_text(encoding="utf-8")
    for old, new in (("t_start = 60.0", "t_start = 3.0"),
                     ("delta_d_max = 18.0", "delta_d_max = 1.0"),
                     ("seeds = 6\n", "seeds = 6\nduration = 20\n")):
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path_factory.mktemp("netns") / "lab.toml"
    path.write_text(text, encoding="utf-8")
    resolve_thresholds(load_scenario(path))
    return path


def _team_up(t: NsTeam, sc: Path, plant_router: str, robot_router: dict[int, str]) -> None:
    t.start("plant", "plant", command("fdir plant", SCENARIO=str(sc), ROUTER=plant_router))
    for i, router in robot_router.items():
        t.start(f"robot {i}", f"r{i}",
                command("fdir agent", SCENARIO=str(sc), ROUTER=router, ID=str(i)))


def _robot(doc: dict[str, Any], i: int) -> dict[str, Any]:
    r: dict[str, Any] = doc.get("robots", {}).get(str(i)) or {}
    return r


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


def _down(t: NsTeam, host: str, router: str, expect: Sequence[str]) -> None:
    [(rc, out, err)] = t.run(host, command("fdir down", ROUTER=router))
    assert rc == 0, out + err
    assert "none left" in out, out + err
    for p in t.procs.procs:
        if p.name in expect:
            assert p.popen.wait(20) == 0, f"{p.name}: {p.tail()}"


@pytest.mark.timeout(150)
def test_paper_experiment_across_seven_hosts_status_inject_down(
        ns_lab: Callable[[Sequence[str]], NsTeam], scenario: Path) -> None:
    t = ns_lab(["router", "plant", "r1", "r2", "r3", "r4", "r5"])
    router = t.lab.addr("router")
    t.router("router", "router", command("fdir router", without="--connect", ROUTER=router))
    _team_up(t, scenario, router, dict.fromkeys(range(1, 6), router))
    w = t.watch("router", router)
    _experiment(t, w)

    # Side by side (the realtime team does not wait for us): the status, and a fault.
    (rc, out, err), (irc, iout, ierr), (nrc, nout, nerr) = t.run(
        "router", [*command("fdir status", ROUTER=router), "--json"],
        command("fdir inject", ROUTER=router), [*command("fdir net", ROUTER=router), "--json"])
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
    assert irc == 0, iout + ierr
    assert "injected stop on robot 3" in iout
    # The plant acts on it (its Truth shows phi_3 on).
    assert w.wait_for(lambda d: any("fault acting on robot 3" in e for e in d["events"]), 20), \
        _why(t, w)

    _down(t, "router", router, ["plant", *(f"robot {i}" for i in range(1, 6))])
    assert [p.name for p in t.procs.running()] == ["router", "watch"]


@pytest.mark.timeout(150)
def test_two_routers_then_a_robot_host_loses_its_link(
        ns_lab: Callable[[Sequence[str]], NsTeam], scenario: Path) -> None:
    t = ns_lab(["sitea", "siteb", "plant", "r1", "r2", "r3", "r4", "r5"])
    a, b = t.lab.addr("sitea"), t.lab.addr("siteb")
    t.router("router A", "sitea", command("fdir router", without="--connect", ROUTER=a))
    t.router("router B", "siteb", command("fdir router --listen tcp/$ROUTER_B", ROUTER_A=a,
                                          ROUTER_B=b))
    _team_up(t, scenario, b, {1: a, 2: a, 3: a, 4: b, 5: b})
    w = t.watch("sitea", a)
    _experiment(t, w)

    # Robot 4's cable is pulled: router B hears nothing from it for a lease and withdraws
    # its liveliness token; robots 1-3 (on router A) exclude it and re-form as a triangle.
    cut = time.monotonic()
    t.lab.link("r4", up=False)
    assert w.wait_for(lambda d: all(4 in (_robot(d, i).get("isolated") or ())
                                    for i in (1, 2, 3)), 30), _why(t, w)
    excluded_after = time.monotonic() - cut
    # Re-formed without robot 4 (only that: a realtime team on a busy machine may make
    # more decisions of its own meanwhile, which this test does not judge).
    assert w.wait_for(lambda d: all(4 not in (_robot(d, i).get("members") or [4])
                                    for i in (1, 2, 3)), 20), _why(t, w)
    robot = {p.name: p for p in t.procs.procs}
    for i in (1, 2, 3):
        assert "robot 4 went silent (liveliness lost)" in robot[f"robot {i}"].log()
    # zenoh checks a link's silence once per lease, so a dead link goes after one to two
    # leases; plus the watch's own delays (Status at 5 Hz, a busy machine). Far under
    # zenoh's default lease of 10 s.
    assert excluded_after < 2 * LEASE + 3.0, excluded_after
    print(f"robot 4 excluded {excluded_after:.2f} s after its link went down (lease {LEASE} s)")

    # The link comes back: robot 4 learns it was excluded and is refused (the default).
    t.lab.link("r4", up=True)
    assert robot["robot 4"].popen.wait(40) == 3, robot["robot 4"].tail()
    assert "refused (rejoin rule 'refuse'); leaving the team" in robot["robot 4"].log()
    assert "holding until it is back" in robot["robot 4"].log()

    _down(t, "sitea", a, ["plant", *(f"robot {i}" for i in (1, 2, 3, 5))])
    for i in (1, 2, 3):
        assert "robot 4 is back" in robot[f"robot {i}"].log(), robot[f"robot {i}"].tail()
    assert sorted(p.name for p in t.procs.running()) == ["router A", "router B", "watch"]
