"""Multi-process: the emulator survives its own faults.

One team (launcher in this process, so the test can restart its router) goes through a
router restart, a robot stopped with SIGSTOP and resumed, the plant killed and started again
(the bodies resume where they were, a live fault is applied again), and a robot killed and
started again by hand (refused under the rule "refuse"; a member again under "rejoin"); a
detached team's supervisor is killed with SIGKILL. Readiness and
every outcome come from signals (Status, Truth, liveliness tokens, exit codes), never a
sleep; every process a test starts is reaped, even when it fails.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest
from fdir.cli.launch import launcher as ln
from fdir.cli.procs import state as st
from fdir.cli.procs.runspec import RunSpec
from fdir.cli.scenario.build import Streams, initial_positions
from fdir.cli.scenario.model import load_scenario, packaged_scenario
from fdir.cli.view.live import Snapshot, TeamMonitor
from fdir.netem import keys
from fdir.netem.wire import FaultAck, FaultCommand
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


def _fdir_proc(tmp_path: Path, log: str, *args: str) -> subprocess.Popen[bytes]:
    """A process of the team started by hand (``fdir agent`` / ``fdir plant``)."""
    return subprocess.Popen([sys.executable, "-m", "fdir.cli", *args],
                            stdout=(tmp_path / log).open("wb"), stderr=subprocess.STDOUT,
                            start_new_session=True)


def _spread(p: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Pairwise distances of points (a formation's shape, wherever it is)."""
    q = np.asarray(p, dtype=np.float64)
    d: npt.NDArray[np.float64] = np.linalg.norm(q[:, None, :] - q[None, :, :], axis=2)
    return d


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


def _stop_until_excluded(m: TeamMonitor, pid: int, robot: int, others: tuple[int, ...]) -> None:
    """SIGSTOP a robot until every other robot has dropped it, then SIGCONT it (always)."""
    os.kill(pid, signal.SIGSTOP)
    try:
        assert m.wait_for(lambda s: all(
            (x := s.robots[i].status) is not None and robot not in x.members
            for i in others), 40), _why(m.snapshot())
    finally:
        os.kill(pid, signal.SIGCONT)


@pytest.mark.timeout(180)
def test_router_restart_stopped_robot_plant_death_and_dead_robot(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FDIR_STATE", str(tmp_path / "state"))  # the plant's fault journal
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

        # -- the plant dies: robots hold still; a plant is back: it resumes the bodies
        # where they were (not at the scenario's start), with the live fault it had ------
        ack = h.transport.query(keys.fault(team), FaultCommand(
            action="inject", robot=2, fault={"kind": "stop", "t_start": 3000.0}))
        assert isinstance(ack, FaultAck) and ack.ok, ack  # a fault far ahead: no effect now
        plant = next(c for c in h.children if c.name == "plant")
        # A calm team first (every residual well under its threshold after the router's
        # restart), so no persistence count of before the outage goes on after it; and
        # bodies far enough from the scenario's start (where the old code restarted them)
        # for the distance bound below to tell the two apart.
        x0 = initial_positions(sc, Streams.from_seed(spec.seed).start)
        pentagon = _spread(sc.formation.offsets(len(sc.ids), sc.dim))

        def from_start(s: Snapshot) -> float:
            return min(float(np.linalg.norm(x0[p] - np.asarray(s.robots[i].position)))
                       if s.robots[i].position is not None else 0.0
                       for p, i in enumerate(sc.ids))

        def off_shape(s: Snapshot) -> float:  # m: the bodies' distances less the pentagon's
            where = [p for i in sc.ids if (p := s.robots[i].position) is not None]
            if len(where) < len(sc.ids):
                return math.inf
            return float(np.abs(_spread(where) - pentagon).max())

        # ... and in formation (the router's outage above moved the bodies apart).
        assert wait(lambda s: all((x := rv.status) is not None and x.members == sc.ids
                                  and float(np.max(x.ratio, initial=0.0)) < 0.5
                                  for rv in s.robots.values()) and from_start(s) > 0.25
                    and off_shape(s) < 0.05, 30), (off_shape(m.snapshot()), _why(m.snapshot()))
        before = m.snapshot()
        os.kill(plant.pid, signal.SIGKILL)
        assert wait(lambda s: all(_counters(s, i).get("holding")
                                  and _counters(s, i).get("plant_down")
                                  for i in sc.ids), 30), _why(m.snapshot())
        t_kill = m.snapshot().sim_t or 0.0
        extra.append(_fdir_proc(tmp_path, "plant2.log", "plant", "--spec", str(h.spec_path)))
        with h._cond:
            assert h._cond.wait_for(lambda: h.plant_key in h._alive, 60)
        h.restart_if_plant_back()  # a plant that resumed the team ignores this start
        t_held = {i: _counters(m.snapshot(), i).get("ticks", 0) for i in sc.ids}
        proc = {i: next(c for c in h.children if c.name == f"robot {i}") for i in sc.ids}
        assert wait(lambda s: (s.sim_t or 0.0) > t_kill + 0.1, 30)  # the new plant's Truth
        s = m.snapshot()
        moved = {i: float(np.linalg.norm(np.subtract(s.robots[i].position or (),
                                                     before.robots[i].position or ())))
                 for i in sc.ids}
        # What is left: a Truth of the old plant up to 0.1 s old, and the noise.
        assert max(moved.values()) < 0.1, (moved, _why(s))
        text = (tmp_path / "plant2.log").read_text()
        assert "resuming it at" in text and "the 1 of the previous plant" in text, text

        def resumed(s: Snapshot, i: int) -> bool:
            c = _counters(s, i)
            return (not c.get("holding") and not c.get("plant_down")
                    and int(str(c.get("ticks", 0))) > int(str(t_held[i])))

        # Every robot goes on, nobody isolates anybody over the outage, and the team keeps
        # its formation (the pentagon's pairwise distances) once it has caught up with its
        # path, which went on during the outage.
        assert wait(lambda s: all(resumed(s, i) for i in sc.ids), 60), _why(m.snapshot())
        t_on = m.snapshot().sim_t or 0.0
        assert wait(lambda s: (s.sim_t or 0.0) > t_on + 2.0, 30)
        s = m.snapshot()
        assert [i for i in sc.ids if proc[i].popen.poll() is not None] == [], _why(s)
        for i in sc.ids:
            x = s.robots[i].status
            assert x is not None and x.members == sc.ids and not x.isolated, (i, x)
        assert off_shape(s) < 0.1, (off_shape(s), _why(s))
        assert "holding until it is back" in proc[1].log_path.read_text()

        # -- SIGSTOP robot 3: excluded; SIGCONT: it learns it, says so, is refused ------
        r3 = proc[3]
        others = (1, 2, 4, 5)
        _stop_until_excluded(m, r3.pid, 3, others)
        assert wait(lambda s: bool(_counters(s, 3).get("excluded")), 40), _counters(
            m.snapshot(), 3)
        assert r3.popen.wait(30) == 3  # refused back: it leaves the team, exit code 3
        assert "refused" in r3.log_path.read_text()
        # (After the resize without robot 3 a teammate may isolate another for a while: a
        # transient of the residuals, which is not what this test is about.)
        going = [i for i in others if proc[i].popen.poll() is None]
        assert len(going) >= 2, _why(m.snapshot())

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
        # From the plant's own time of the stop: a robot's Status (5 Hz) and the Truth
        # (10 Hz) each lag a little behind the plant.
        found = re.search(rf"robot {victim} went away at t=([0-9.]+)", plant_log.read_text())
        assert found is not None
        t_dead = float(found.group(1))
        assert wait(lambda s: t_of(s) > t_dead + 0.5, 30)  # a Truth after the stop
        p1 = m.snapshot().robots[victim].position
        assert wait(lambda s: t_of(s) > t_dead + 1.5, 30)
        p2 = m.snapshot().robots[victim].position
        assert p1 is not None and p1 == p2, (p1, p2)

        # -- ... and is started again by hand: it learns the team excluded it, says so
        # (its Status), and is refused under the rule "refuse" (exit code 3) ------------
        assert wait(lambda s: all((x := s.robots[i].status) is not None
                                  and victim not in x.members
                                  for i in going if i != victim), 30), _why(m.snapshot())
        again = _fdir_proc(tmp_path, "again.log", "agent", "--spec", str(h.spec_path),
                           "--id", str(victim))
        extra.append(again)
        assert wait(lambda s: bool(_counters(s, victim).get("restarted")
                                   and _counters(s, victim).get("excluded")), 40), _counters(
            m.snapshot(), victim)
        assert again.wait(30) == 3
        text = (tmp_path / "again.log").read_text()
        assert "restarted as a new process of a running team" in text, text
        assert "refused (rejoin rule 'refuse'); leaving the team" in text, text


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
        _stop_until_excluded(m, r3.pid, 3, others)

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

        # -- robot 5 killed with SIGKILL and started again by hand, as a new process: it
        # learns the team's time and its exclusion from its teammates and is a member again
        r5 = next(c for c in h.children if c.name == "robot 5")
        os.kill(r5.pid, signal.SIGKILL)
        assert wait(lambda s: all((x := s.robots[i].status) is not None and 5 not in x.members
                                  for i in (1, 2, 3, 4)), 30), _why(m.snapshot())
        with _reaped(extra := [_fdir_proc(tmp_path, "again.log", "agent", "--spec",
                                          str(h.spec_path), "--id", "5")]):
            assert wait(lambda s: bool(_counters(s, 5).get("restarted"))
                        and int(str(_counters(s, 5).get("rejoins", 0))) >= 1
                        and member_everywhere(s), 40), _why(m.snapshot())
            t_in = m.snapshot().sim_t or 0.0
            # ... and stays one past the warm-up after its return (nobody isolates then).
            assert wait(lambda s: (s.sim_t or 0.0) > t_in + quiet, 30)
            assert member_everywhere(m.snapshot()), _why(m.snapshot())
            assert extra[0].poll() is None, "a robot taken back stays in the team"
            text = (tmp_path / "again.log").read_text()
            assert "restarted as a new process of a running team" in text, text
            assert "rejoined the team as a member" in text, text
            events = m.snapshot().events
            assert any("robot 5: is a new process of the running team" in e
                       for e in events), events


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
