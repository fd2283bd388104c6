"""Multi-process: the emulator survives its own faults.

One team (launcher in this process, so the test can restart its router) goes through a
router restart, a robot stopped with SIGSTOP and resumed, the plant killed and started again,
and a robot killed; a detached team's supervisor is killed with SIGKILL. Readiness and
every outcome come from signals (Status, Truth, liveliness tokens, exit codes), never a
sleep; every process a test starts is reaped, even when it fails.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from fdir.cli.launch import launcher as ln
from fdir.cli.launch import state as st
from fdir.cli.procs.runspec import RunSpec
from fdir.cli.scenario.model import load_scenario, packaged_scenario
from fdir.cli.view.live import Snapshot, TeamMonitor
from fdir.netem.zconfig import free_port
from fdir.netem.zenoh_transport import ZenohTransport

pytestmark = pytest.mark.multiprocess

LEASE_MS = 2000  # a stopped process loses its liveliness token after this


def _counters(s: Snapshot, i: int) -> dict[str, object]:
    rv = s.robots[i]
    return dict(rv.status.counters) if rv.status is not None else {}


def _why(s: Snapshot) -> str:
    members = {i: (rv.status.members, rv.status.counters.get("t")) if rv.status else None
               for i, rv in s.robots.items()}
    return f"sim t {s.sim_t}; members (and t) per robot {members}; events {s.events}"


def _links_sum(s: Snapshot, field: str) -> int:
    return sum(c.get(field, 0) for c in s.link_counters().values())


@contextlib.contextmanager
def _reaped(procs: list[subprocess.Popen[bytes]]) -> Iterator[None]:
    try:
        yield
    finally:
        for p in procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
            p.wait()


@contextlib.contextmanager
def _monitored(spec: RunSpec, workdir: Path) -> Iterator[tuple[ln.TeamHandle, TeamMonitor]]:
    """A started team (every child reaped on the way out) and a monitor of it."""
    with ln.start_team(spec, port=free_port(), workdir=workdir, lease_ms=LEASE_MS) as h:
        h.wait_ready(90)
        h.start()
        tr = ZenohTransport.open(ln.child_settings(h.endpoint, LEASE_MS), name="test")
        m = TeamMonitor(tr, spec.team, spec.scenario.ids, spec.scenario.dt)
        try:
            yield h, m
        finally:
            m.close()
            tr.close()


@pytest.mark.timeout(180)
def test_router_restart_stopped_robot_plant_death_and_dead_robot(tmp_path: Path) -> None:
    sc = load_scenario(packaged_scenario("team"))
    team = f"h{uuid.uuid4().hex[:6]}"
    spec = RunSpec(scenario=sc, team=team, mode="realtime", seed=sc.seed, until_stopped=True)
    extra: list[subprocess.Popen[bytes]] = []
    with _reaped(extra), _monitored(spec, tmp_path) as (h, m):
        wait: Callable[[Callable[[Snapshot], bool], float], bool] = m.wait_for
        def running(after: float) -> Callable[[Snapshot], bool]:
            return lambda s: (s.sim_t is not None and s.sim_t > after and all(
                rv.status is not None for rv in s.robots.values()))

        assert wait(running(1.0), 40), _why(m.snapshot())

        # -- the router restarts: everyone reconnects, the gap is transport loss ----------
        gaps0 = _links_sum(m.snapshot(), "seq_gaps")
        h.restart_router(down_for=1.0)
        t_back = m.snapshot().sim_t or 0.0

        def reconnected(s: Snapshot) -> bool:
            return (running(t_back + 2.0)(s) and _links_sum(s, "seq_gaps") > gaps0
                    and all(not _counters(s, i).get("holding") for i in sc.ids))

        assert wait(reconnected, 40), (m.snapshot().link_counters(), _why(m.snapshot()))
        s = m.snapshot()
        left = [(c.name, c.popen.poll()) for c in h.children if c.popen.poll() is not None]
        assert left == [], f"left the team over a router restart: {left}; {_why(s)}"
        assert _links_sum(s, "dropped") == 0, "an outage is not emulated loss"
        assert all(rv.status is not None and rv.status.members == sc.ids
                   for rv in s.robots.values()), "nobody excluded over a router restart"

        # -- SIGSTOP robot 3: excluded; SIGCONT: it learns it, says so, is refused ------
        r3 = next(c for c in h.children if c.name == "robot 3")
        os.kill(r3.pid, signal.SIGSTOP)
        try:
            others = (1, 2, 4, 5)
            assert wait(lambda s: all(
                (x := s.robots[i].status) is not None and 3 not in x.members
                for i in others), 40), _why(m.snapshot())
        finally:
            os.kill(r3.pid, signal.SIGCONT)
        assert wait(lambda s: bool(_counters(s, 3).get("excluded")), 40), _counters(
            m.snapshot(), 3)
        assert r3.popen.wait(30) == 3  # refused back: it leaves the team, exit code 3
        assert "refused" in r3.log_path.read_text()

        # -- the plant dies: robots hold still; a plant is back: they go on ------------
        plant = next(c for c in h.children if c.name == "plant")
        os.kill(plant.pid, signal.SIGKILL)
        assert wait(lambda s: all(_counters(s, i).get("holding")
                                  and _counters(s, i).get("plant_down")
                                  for i in others), 30), _why(m.snapshot())
        extra.append(subprocess.Popen(
            [sys.executable, "-m", "fdir.cli", "plant", "--spec", str(h.spec_path)],
            stdout=(tmp_path / "plant2.log").open("wb"), stderr=subprocess.STDOUT,
            start_new_session=True))
        with h._cond:
            assert h._cond.wait_for(lambda: h.plant_key in h._alive, 60)
        assert h.restart_if_plant_back()
        t_held = {i: _counters(m.snapshot(), i).get("ticks", 0) for i in others}
        proc = {i: next(c for c in h.children if c.name == f"robot {i}") for i in others}

        def resumed(s: Snapshot, i: int) -> bool:
            c = _counters(s, i)
            return (not c.get("holding") and not c.get("plant_down")
                    and int(str(c.get("ticks", 0))) > int(str(t_held[i])))

        # Each goes on, or (if teammates isolated it meanwhile: the residuals after the
        # outages above) is refused back and leaves with exit code 3, saying why.
        assert wait(lambda s: all(resumed(s, i) or proc[i].popen.poll() == 3
                                  for i in others), 60), _why(m.snapshot())
        going = [i for i in others if proc[i].popen.poll() is None]
        assert len(going) >= 2, _why(m.snapshot())
        for i in others:
            if i not in going:
                assert "refused" in proc[i].log_path.read_text()
        s = m.snapshot()
        for i in going:
            x = s.robots[i].status
            assert x is not None and 3 not in x.members, (i, x)  # exclusions kept
        assert "holding until it is back" in proc[going[0]].log_path.read_text()

        # -- a robot dies: the plant stops its body ------------------------------------
        victim, watcher = going[-1], going[0]
        os.kill(proc[victim].pid, signal.SIGKILL)
        assert wait(lambda s: not s.robots[victim].alive, 30)

        def t_of(s: Snapshot) -> float:
            t = _counters(s, watcher).get("t")
            return float(t) if isinstance(t, int | float) else -1.0

        plant_log = tmp_path / "plant2.log"
        # Readiness: the plant says it noticed (a busy plant confirms the loss later).
        assert wait(lambda s: f"robot {victim} went away" in plant_log.read_text(), 30)
        assert "its body stops" in plant_log.read_text()
        t_dead = t_of(m.snapshot())
        assert wait(lambda s: t_of(s) > t_dead + 0.2, 30)  # a Truth after the stop
        p1 = m.snapshot().robots[victim].position
        assert wait(lambda s: t_of(s) > t_dead + 1.2, 30)
        p2 = m.snapshot().robots[victim].position
        assert p1 is not None and p1 == p2, (p1, p2)


# ---- a robot back after SIGSTOP, under the rule "rejoin" ----------------------------------------


@pytest.mark.timeout(150)
def test_a_stopped_robot_comes_back_and_rejoins_under_the_rejoin_rule(tmp_path: Path) -> None:
    base = load_scenario(packaged_scenario("team"))
    sc = base.model_copy(update={"team": base.team.model_copy(update={"rejoin": "rejoin"})})
    team = f"j{uuid.uuid4().hex[:6]}"
    spec = RunSpec(scenario=sc, team=team, mode="realtime", seed=sc.seed, until_stopped=True)
    with _monitored(spec, tmp_path) as (h, m):
        wait: Callable[[Callable[[Snapshot], bool], float], bool] = m.wait_for
        assert wait(lambda s: s.sim_t is not None and s.sim_t > 1.0 and all(
            rv.status is not None for rv in s.robots.values()), 40), _why(m.snapshot())
        r3 = next(c for c in h.children if c.name == "robot 3")
        others = (1, 2, 4, 5)
        os.kill(r3.pid, signal.SIGSTOP)
        try:
            assert wait(lambda s: all(
                (x := s.robots[i].status) is not None and 3 not in x.members
                for i in others), 40), _why(m.snapshot())
        finally:
            os.kill(r3.pid, signal.SIGCONT)

        def member_everywhere(s: Snapshot) -> bool:
            return (int(str(_counters(s, 3).get("rejoins", 0))) >= 1 and all(
                (x := rv.status) is not None and x.members == sc.ids and 3 not in x.isolated
                for rv in s.robots.values()))

        assert wait(member_everywhere, 40), _why(m.snapshot())
        # ... and stays one: no false alarm once the warm-up after its return is over.
        t_in = m.snapshot().sim_t or 0.0
        quiet = sc.detection.warmup_s + 1.0
        assert wait(lambda s: all(
            rv.status is not None and float(str(rv.status.counters.get("t", 0))) > t_in
            + quiet for rv in s.robots.values()), 30), _why(m.snapshot())
        assert member_everywhere(m.snapshot()), _why(m.snapshot())
        assert r3.popen.poll() is None, "a robot taken back stays in the team"
        s = m.snapshot()
        assert _counters(s, 3).get("excluded") is False
        assert _counters(s, 3).get("rejoin") == "rejoin"
        assert "rejoined the team as a member" in r3.log_path.read_text()
        for i in others:
            log = next(c for c in h.children if c.name == f"robot {i}").log_path.read_text()
            assert "takes robot 3 back as a member" in log, (i, log)
        assert any("took robot 3 back" in e for e in s.events), s.events


# ---- the supervisor killed with SIGKILL ---------------------------------------------------------


def _fdir(env: dict[str, str], *args: str, timeout: float = 120.0
          ) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "fdir.cli", *args], env=env,
                          capture_output=True, text=True, timeout=timeout, check=False)


def _gone_within(pids: list[int], seconds: float) -> list[int]:
    """The pids still running after ``seconds`` (they are not our children: observed)."""
    end = time.monotonic() + seconds
    while time.monotonic() < end and any(st.pid_alive(p) for p in pids):
        time.sleep(0.05)
    return [p for p in pids if st.pid_alive(p)]


@pytest.mark.timeout(240)
def test_kill_9_supervisor_leaves_no_survivors_and_a_new_team_starts(tmp_path: Path) -> None:
    state_dir = tmp_path / "state"
    env = dict(os.environ, FDIR_STATE=str(state_dir))
    env.pop("FDIR_TEAM", None)
    team, port = f"k{uuid.uuid4().hex[:6]}", free_port()
    fake: list[subprocess.Popen[bytes]] = []
    started: list[st.TeamState] = []

    def up() -> st.TeamState:
        r = _fdir(env, "up", "--detach", "--team", team, "--port", str(port))
        assert r.returncode == 0, r.stdout + r.stderr
        s = st.TeamState.model_validate_json((state_dir / f"{team}.json").read_text())
        started.append(s)
        return s

    try:
        with _reaped(fake):
            s = up()
            children = [c.pid for c in s.children]
            os.kill(s.supervisor_pid, signal.SIGKILL)
            assert _gone_within(children, 5.0) == [], "children outlived their supervisor"
            log = Path(s.log_dir, "robot-1.log").read_text()
            assert "SIGTERM: stopping" in log  # the parent-death signal, nothing else

            # A survivor of an earlier team (as a hand-started or older process would be):
            # a new `up` refuses to start beside it and names it; `down` ends it.
            spec = str(state_dir / f"{team}.spec.json")
            fake.append(subprocess.Popen(
                [sys.executable, "-c", "import time; time.sleep(120)", "fdir.cli", "agent",
                 "--spec", spec, "--id", "2"], start_new_session=True))
            r = _fdir(env, "up", "--detach", "--team", team, "--port", str(port))
            assert r.returncode == 1
            assert f"robot 2 (pid {fake[0].pid})" in r.stderr and "fdir down" in r.stderr
            r = _fdir(env, "down", "--team", team)
            assert r.returncode == 0, r.stderr
            assert fake[0].wait(10) is not None

            s = up()  # the same name and port: a clean new team
            # Bad link selectors on the live team: refused, nothing sent.
            for bad, part in (("1-9:down", "robot 9 is not in the team"),
                              ("1-3:down", "not neighbours")):
                r = _fdir(env, "net", bad, "--team", team)
                assert r.returncode == 2 and part in " ".join(r.stderr.split()), r.stderr
            r = _fdir(env, "net", "pair:1-3:down", "--team", team)
            assert r.returncode == 0, r.stderr
            r = _fdir(env, "status", "--json", "--team", team)
            doc = json.loads(r.stdout)
            assert r.returncode == 0 and doc["all_alive"], r.stdout + r.stderr
            r = _fdir(env, "down", "--team", team)
            assert r.returncode == 0 and "none left" in r.stdout, r.stderr
    finally:
        for s in started:
            for pid in [s.supervisor_pid, *(c.pid for c in s.children)]:
                if st.is_ours(pid):
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, signal.SIGKILL)
