"""Multi-process: `fdir up --detach`, `inject`, `net`, `status`, `down` on a real team.

Each test has its own team name, port and $FDIR_STATE; readiness is always a signal (the
supervisor's readiness line, a liveliness token, a Status or an Event), never a sleep; the
``team_env`` fixture kills every process group the test started, even when it fails.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from fdir.cli.launch import launcher as ln
from fdir.cli.procs import state as st
from fdir.cli.view.live import Snapshot, TeamMonitor
from fdir.netem.zconfig import free_port
from fdir.netem.zenoh_transport import ZenohTransport

pytestmark = pytest.mark.multiprocess

FAULTY = 3


@dataclass
class TeamEnv:
    team: str
    port: int
    state_dir: Path
    env: dict[str, str]

    def fdir(self, *args: str, timeout: float = 90.0) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "fdir.cli", *args, "--team", self.team],
            env=self.env, capture_output=True, text=True,
            timeout=timeout, check=False,
        )

    def up(self, *extra: str) -> st.TeamState:
        r = self.fdir("up", "--detach", "--port", str(self.port), *extra)
        assert r.returncode == 0, r.stdout + r.stderr
        return self.state()

    def state(self) -> st.TeamState:
        return st.TeamState.model_validate_json(
            (self.state_dir / f"{self.team}.json").read_text())

    def all_pids(self, state: st.TeamState) -> list[int]:
        return [state.supervisor_pid, *(c.pid for c in state.children)]


def _kill_everything(state_dir: Path) -> None:
    for path in state_dir.glob("*.json"):
        if path.name.endswith((".spec.json", ".request.json")):
            continue
        with contextlib.suppress(ValueError, OSError):
            s = st.TeamState.model_validate_json(path.read_text())
            for pgid, pid in [(s.supervisor_pgid, s.supervisor_pid),
                              *((c.pgid, c.pid) for c in s.children)]:
                if st.is_ours(pid):
                    with contextlib.suppress(ProcessLookupError, PermissionError):
                        os.killpg(pgid, signal.SIGKILL)


@pytest.fixture
def team_env(tmp_path: Path) -> Iterator[TeamEnv]:
    state_dir = tmp_path / "state"
    env = dict(os.environ, FDIR_STATE=str(state_dir))
    env.pop("FDIR_TEAM", None)
    e = TeamEnv(f"t{uuid.uuid4().hex[:8]}", free_port(), state_dir, env)
    old = os.environ.get("FDIR_STATE")
    os.environ["FDIR_STATE"] = str(state_dir)
    try:
        yield e
    finally:
        _kill_everything(state_dir)
        if old is None:
            os.environ.pop("FDIR_STATE", None)
        else:
            os.environ["FDIR_STATE"] = old


@contextlib.contextmanager
def monitor(state: st.TeamState) -> Iterator[TeamMonitor]:
    tr = ZenohTransport.open(ln.child_settings(state.endpoint), name="test")
    m = TeamMonitor(tr, state.team, state.robots, 0.01)
    try:
        yield m
    finally:
        m.close()
        tr.close()


def _isolated_and_resized(s: Snapshot) -> bool:
    for i, rv in s.robots.items():
        if i == FAULTY:
            continue
        if rv.status is None or FAULTY in rv.status.members:
            return False
        if not (any(k == FAULTY for k, _t in rv.isolations)
                and any(k == FAULTY for k, _t, _m in rv.resizes)):
            return False
    return True


def _no_other_isolation(s: Snapshot) -> bool:
    # What the healthy robots decide (the faulty one's own opinions do not count: it is out).
    return all(k == FAULTY for i, rv in s.robots.items() if i != FAULTY
               for k, _t in rv.isolations)


def _why(s: Snapshot) -> str:
    late = {i: rv.status.counters.get("lateness_p99_ms") for i, rv in s.robots.items()
            if rv.status is not None}
    return f"events: {s.events}\nlateness p99 (ms) per robot: {late}"


def _down_and_gone(e: TeamEnv, state: st.TeamState) -> None:
    r = e.fdir("down")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "none left" in r.stdout
    assert [p for p in e.all_pids(state) if st.pid_alive(p)] == []
    assert not (e.state_dir / f"{e.team}.json").exists()


def _stop_three_and_check(e: TeamEnv, state: st.TeamState, m: TeamMonitor) -> None:
    # A Status from every robot: the team runs and the monitor hears it.
    assert m.wait_for(lambda s: all(rv.status is not None for rv in s.robots.values()), 20)
    r = e.fdir("inject", str(FAULTY), "stop")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "injected stop on robot 3" in r.stdout
    assert m.wait_for(_isolated_and_resized, 40), _why(m.snapshot())
    assert _no_other_isolation(m.snapshot()), _why(m.snapshot())


@pytest.mark.timeout(150)
def test_up_inject_stop_isolates_and_resizes_then_down(team_env: TeamEnv) -> None:
    state = team_env.up()
    assert state.robots == (1, 2, 3, 4, 5)
    with monitor(state) as m:
        _stop_three_and_check(team_env, state, m)
    _down_and_gone(team_env, state)


@pytest.mark.timeout(150)
def test_same_over_a_lossy_delayed_network(team_env: TeamEnv) -> None:
    state = team_env.up()
    with monitor(state) as m:
        assert m.wait_for(lambda s: all(rv.status is not None for rv in s.robots.values()), 20)
        r = team_env.fdir("net", "delay=50ms,loss=10%")
        assert r.returncode == 0, r.stdout + r.stderr

        # The command is applied once the receivers count drops on their links.
        def dropping(s: Snapshot) -> bool:
            links = s.link_counters()
            return bool(links) and sum(c.get("dropped", 0) for c in links.values()) > 20

        assert m.wait_for(dropping, 20), m.snapshot().link_counters()
        shown = team_env.fdir("net", "--show", "--json")
        assert shown.returncode == 0, shown.stderr
        doc = json.loads(shown.stdout)
        assert doc["settings"]["default"]["delay"] == pytest.approx(0.05)
        assert doc["settings"]["default"]["loss"] == pytest.approx(0.1)
        assert any(c["dropped"] > 0 for c in doc["links"].values())
        _stop_three_and_check(team_env, state, m)
    _down_and_gone(team_env, state)


@pytest.mark.timeout(120)
def test_status_and_status_json_then_down_leaves_nothing(team_env: TeamEnv) -> None:
    state = team_env.up()
    text = team_env.fdir("status")
    assert text.returncode == 0, text.stdout + text.stderr
    assert "6/6 processes alive" in text.stdout
    r = team_env.fdir("status", "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["all_alive"] is True
    assert set(doc["processes"]) == {"plant", *(f"robot {i}" for i in range(1, 6))}
    assert all(doc["processes"].values())
    assert all(v["members"] == [1, 2, 3, 4, 5] for v in doc["robots"].values())
    assert doc["links"], "link counters from Status"
    assert set(doc["pids"].values()) == {c.pid for c in state.children}
    # A robot that dies is reported: its liveliness token goes, the supervisor its exit code.
    victim = next(c for c in state.children if c.name == "robot 5")
    with monitor(state) as m:
        assert m.wait_for(lambda s: s.robots[5].alive, 10)
        os.kill(victim.pid, signal.SIGKILL)
        assert m.wait_for(lambda s: not s.robots[5].alive, 20)
        # Silent robots are invisible to the residuals (only robot 5 corrects block 5): the
        # others exclude it because its liveliness token went, and re-form without it.
        def excluded(s: Snapshot) -> bool:
            return all(
                (st_ := s.robots[i].status) is not None
                and 5 in st_.isolated and 5 not in st_.members
                for i in (1, 2, 3, 4)
            )

        assert m.wait_for(excluded, 30), _why(m.snapshot())
    r = team_env.fdir("status")
    assert r.returncode == 3, r.stdout + r.stderr
    assert "5/6 processes alive; DOWN: robot 5 (exit code -9)" in " ".join(r.stdout.split())
    _down_and_gone(team_env, state)
    again = team_env.fdir("status")
    assert again.returncode == 1
    assert "no team" in again.stderr


@pytest.mark.timeout(120)
def test_a_second_up_on_a_busy_port_fails_clearly(team_env: TeamEnv) -> None:
    # The team is a --secure --tls one: `fdir up`'s own path to mutual TLS, and `status`
    # reaching it with the operator's certificate from the state.
    state = team_env.up("--secure", "--tls")
    assert state.endpoint == f"tls/127.0.0.1:{team_env.port}"
    assert state.credentials_dir is not None
    creds = Path(state.credentials_dir)
    assert (creds / "ca.pem").is_file() and (creds / "operator.key").is_file()
    text = team_env.fdir("status")
    assert text.returncode == 0 and "6/6 processes alive" in text.stdout, text.stdout + text.stderr
    other = TeamEnv(team_env.team + "b", team_env.port, team_env.state_dir, team_env.env)
    r = other.fdir("up", "--detach", "--port", str(team_env.port))
    assert r.returncode == 1
    assert f"port {team_env.port}" in r.stderr and "in use" in r.stderr
    same = team_env.fdir("up", "--detach", "--port", str(free_port()))
    assert same.returncode == 1
    assert "already running" in same.stderr
    _down_and_gone(team_env, state)
    assert not creds.exists(), "the team's keys outlived it"


@pytest.mark.timeout(120)
def test_attached_up_prints_plain_lines_and_ctrl_c_stops_everything(team_env: TeamEnv) -> None:
    # Secure over TLS (the plain attached `fdir up` runs in tests/test_record_foxglove.py):
    # the live lines come through the TLS router, `inject` uses the operator's certificate
    # from the state, and Ctrl-C leaves no key behind.
    p = subprocess.Popen(
        [sys.executable, "-m", "fdir.cli", "up", "--team", team_env.team, "--port",
         str(team_env.port), "--secure", "--tls"],
        env=team_env.env, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True, start_new_session=True,
    )
    try:
        assert p.stdout is not None
        first = p.stdout.readline()  # the first event line: the team started
        assert "started: plant + 5 robots" in first, first + (p.stderr.read() if p.stderr
                                                              else "")
        state = team_env.state()
        assert not state.detached
        assert state.endpoint == f"tls/127.0.0.1:{team_env.port}"
        assert state.credentials_dir is not None
        creds = Path(state.credentials_dir)
        assert (creds / "operator.pem").is_file()
        r = team_env.fdir("inject", str(FAULTY), "stop")
        assert r.returncode == 0, r.stderr
        for line in p.stdout:  # plain event lines, not a live view
            if "fault acting on robot 3" in line:
                break
        p.send_signal(signal.SIGINT)
        assert p.wait(60) == 0
        assert [q for q in team_env.all_pids(state)[1:] if st.pid_alive(q)] == []
        assert not (team_env.state_dir / f"{team_env.team}.json").exists()
        assert not creds.exists(), "the team's keys outlived it"
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
