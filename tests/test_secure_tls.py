"""``--secure --tls``: certificates, mutual TLS, and a team started by hand with the
*Secure teams* commands of docs/deployment.md (multi-process, real Zenoh on loopback).

The quick tests open a router in this process (no child): who gets a link, and whose
messages the router lets through (also from a second router joined to it). The team test
starts both routers, the plant and five robots exactly as docs/deployment.md says
(``HOST=HOST_B=127.0.0.1``, free ports for 7447; robots 4 and 5 on the second router), waits for
``fdir status --watch --json`` to show every robot a member (a signal, never a sleep), tries
intruders, and stops the team with ``fdir down``; every process group is killed and reaped in
a ``finally``.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import shutil
import signal
import stat
import subprocess
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fdir.cli.commands import app
from fdir.cli.launch import launcher as ln
from fdir.cli.launch.remote import find_team
from fdir.cli.launch.secure import OPERATOR, Credential, TeamCredentials, robot_user
from fdir.netem import keys
from fdir.netem.errors import TransportError
from fdir.netem.netns import LineReader
from fdir.netem.wire import Limits, Message, YHat
from fdir.netem.zconfig import Mode, ZenohSettings, free_port
from fdir.netem.zenoh_transport import ZenohTransport
from typer.testing import CliRunner

from tests.netns import FDIR, SECURE, command

TEAM = "lab"


def _client(endpoint: str, extra: dict[str, Any]) -> ZenohTransport:
    return ZenohTransport.open(ZenohSettings(mode=Mode.CLIENT, connect=(endpoint,),
                                             extra=extra),
                               limits=Limits(max_robot=5, dim=2), name="test-client")


def _ca_only(cred: Credential) -> dict[str, Any]:
    """The credential's password and the team's CA, but no certificate of its own."""
    return {k: v for k, v in cred.zenoh_extra().items()
            if "connect_" not in k and "enable_mtls" not in k}


def _yhat(sender: int, seq: int) -> YHat:
    import numpy as np

    return YHat(sender=sender, seq=seq, stamp=0.0, step=seq, members=(1, 2, 3),
                y_hat=np.zeros((3, 2)))


class _Router:
    """A team's router in this process, and what its own subscriber receives (what the
    access control let in)."""

    def __init__(self, tc: TeamCredentials) -> None:
        self.port = free_port()
        self.endpoint = ln.router_endpoint(self.port, tc)
        self.tr = ZenohTransport.open(ln.router_settings(self.port, tc),
                                      limits=Limits(max_robot=5, dim=2), name="router")
        self.got: list[tuple[str, int]] = []
        self.cond = threading.Condition()
        self.tr.subscribe(keys.all_robots(TEAM, keys.Channel.YHAT), self._on)

    def _on(self, key: str, msg: Message) -> None:
        with self.cond:
            if isinstance(msg, YHat):
                self.got.append((key, msg.seq))
            self.cond.notify_all()

    def wait_seq(self, seq: int, timeout: float = 10.0) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: any(s == seq for _k, s in self.got), timeout)


def _accepts(router: _Router, tc: TeamCredentials, user: str, extra: dict[str, Any],
             via: str | None = None) -> None:
    """``user``'s y_hat reaches the router (from ``via``, another router joined to it);
    robot 1's key from ``user`` (a forgery) does not: the forgery goes first on the same
    session, the genuine one after it."""
    me = int(user.split("-")[1])
    with contextlib.closing(_client(via or router.endpoint, extra)) as c:
        c.publish(keys.yhat(TEAM, 1), _yhat(1, 100 + me))
        c.publish(keys.yhat(TEAM, me), _yhat(me, me))
        assert router.wait_seq(me), router.got
    assert (keys.yhat(TEAM, 1), 100 + me) not in router.got


@pytest.mark.timeout(60)
def test_usrpwd_over_tcp_refuses_no_credentials_and_forged_keys(tmp_path: Path) -> None:
    tc = TeamCredentials.create(TEAM, (1, 2, 3), tmp_path / "creds")
    router = _Router(tc)
    try:
        assert router.endpoint.startswith("tcp/")
        with pytest.raises(TransportError):
            _client(router.endpoint, {}).close()
        _accepts(router, tc, robot_user(2), tc.credential(robot_user(2)).zenoh_extra())
    finally:
        router.tr.close()


@pytest.mark.timeout(60)
def test_mutual_tls_needs_a_certificate_of_the_team_and_the_matching_password(
        tmp_path: Path) -> None:
    tc = TeamCredentials.create(TEAM, (1, 2, 3), tmp_path / "creds", tls=True)
    for p in tc.directory.iterdir():
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p
    assert stat.S_IMODE(tc.directory.stat().st_mode) == 0o700
    other = TeamCredentials.create(TEAM, (1, 2, 3), tmp_path / "other", tls=True)
    router = _Router(tc)
    try:
        assert router.endpoint == f"tls/127.0.0.1:{router.port}"
        c2, c3 = tc.credential(robot_user(2)), tc.credential(robot_user(3))
        refused = {
            "nothing": {},
            "password and CA, no certificate": _ca_only(c2),
            "another team's CA and certificate": other.credential(robot_user(2)).zenoh_extra(),
        }
        for what, extra in refused.items():
            with pytest.raises(TransportError):
                _client(router.endpoint, extra).close()
                pytest.fail(f"{what}: the session opened")
        with pytest.raises(TransportError):  # plain tcp to a TLS listener
            _client(f"tcp/127.0.0.1:{router.port}", c2.zenoh_extra()).close()
        _accepts(router, tc, robot_user(2), c2.zenoh_extra())
        # Robot 3's password with robot 2's certificate: a link, but nobody's rights.
        mixed = Credential(c3.user, c3.password, c2.tls).zenoh_extra()
        with contextlib.closing(_client(router.endpoint, mixed)) as m:
            m.publish(keys.yhat(TEAM, 3), _yhat(3, 300))
            m.publish(keys.yhat(TEAM, 2), _yhat(2, 200))
        _accepts(router, tc, robot_user(3), c3.zenoh_extra())
        assert not any(s in (200, 300) for _k, s in router.got), router.got
        # A second router joined to it (two sites): robot 2's y_hat crosses, its forgery
        # is dropped where it enters; the routers' password opens nothing to a client.
        b = free_port()
        site_b = ZenohTransport.open(ZenohSettings(
            mode=Mode.ROUTER, listen=(f"tls/127.0.0.1:{b}",), connect=(router.endpoint,),
            extra=tc.router_extra([f"tls/127.0.0.1:{b}"], joining=True)), name="router-b")
        with contextlib.closing(site_b):
            router.got.clear()
            _accepts(router, tc, robot_user(2), c2.zenoh_extra(), via=f"tls/127.0.0.1:{b}")
        own = tc.router_credential()
        with contextlib.closing(_client(router.endpoint, Credential(
                own.user, own.password, c2.tls).zenoh_extra())) as m:
            m.publish(keys.yhat(TEAM, 2), _yhat(2, 222))
        _accepts(router, tc, robot_user(3), c3.zenoh_extra())
        assert not any(s == 222 for _k, s in router.got), router.got
    finally:
        router.tr.close()


# ---- a team started by hand, with the commands of docs/deployment.md -------------------------


class _Procs:
    def __init__(self, cwd: Path, env: dict[str, str]) -> None:
        self.cwd, self.env = cwd, env
        self.procs: list[tuple[str, subprocess.Popen[bytes], Path]] = []

    def start(self, name: str, argv: list[str], *, pipe: bool = False
              ) -> subprocess.Popen[bytes]:
        log_path = self.cwd / f"{name.replace(' ', '-')}.log"
        with log_path.open("ab") as log:
            p = subprocess.Popen(argv, cwd=self.cwd, env=self.env, stdin=subprocess.DEVNULL,
                                 stdout=subprocess.PIPE if pipe else log, stderr=log,
                                 start_new_session=True)
        self.procs.append((name, p, log_path))
        return p

    def logs(self) -> str:
        return "\n".join(f"--- {n} (exit {p.poll()}):\n"
                         + "\n".join(lp.read_text(errors="replace").splitlines()[-12:])
                         for n, p, lp in self.procs)

    def reap(self) -> None:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            for _n, p, _lp in self.procs:
                if p.poll() is None:
                    with contextlib.suppress(ProcessLookupError, PermissionError):
                        os.killpg(p.pid, sig)
            for _n, p, _lp in self.procs:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.wait(5.0 if sig is signal.SIGTERM else None)
        for _n, p, _lp in self.procs:
            if p.stdout is not None:
                p.stdout.close()


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[_Procs]:
    env = dict(os.environ, FDIR_STATE=str(tmp_path / "state"), PYTHONUNBUFFERED="1")
    env.pop("FDIR_TEAM", None)
    ps = _Procs(tmp_path, env)
    try:
        yield ps
    finally:
        ps.reap()


def _readme(prefix: str, port: int, *, without: str | None = None, **subs: str) -> list[str]:
    argv = command(prefix, without=without, section=SECURE, HOST="127.0.0.1", **subs)
    return [a.replace(":7447", f":{port}") for a in argv]


def _second_router(port: int, port_b: int, creds: Path) -> list[str]:
    """The second router of docs/deployment.md: listening on ``port_b``, joined to ``port``."""
    argv = command("fdir router --secure --tls --connect", section=SECURE, HOST="127.0.0.1",
                   HOST_B="127.0.0.1")
    swap = {"--listen": f":{port_b}", "--connect": f":{port}"}
    out = argv[:1]
    for prev, a in itertools.pairwise(argv):
        if prev == "--credentials":
            a = str(creds)
        out.append(a.replace(":7447", swap.get(prev, ":7447")))
    return out


def _all_members(doc: dict[str, Any]) -> bool:
    robots = doc.get("robots", {})
    return bool(doc.get("plant_alive")) and all(
        (robots.get(str(i)) or {}).get("alive")
        and (robots.get(str(i)) or {}).get("members") == [1, 2, 3, 4, 5] for i in range(1, 6))


@pytest.mark.multiprocess
@pytest.mark.timeout(150)
def test_hand_started_tls_team_comes_up_refuses_intruders_and_goes_down(
        procs: _Procs, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    port, port_b = free_port(), free_port()
    router = procs.start("router", _readme("fdir router --secure --tls --credentials", port),
                         pipe=True)
    lines = LineReader(router)
    said: list[str] = []
    while not any("listening on" in ln for ln in said):
        line = lines.next(60.0)
        assert line is not None, procs.logs()
        said.append(line)
    # It said which files go to which process.
    assert any("robot-3.json" in ln and "robot-3.key" in ln and "ca.pem" in ln
               for ln in said), said
    # The second site's router, with its copy of the directory; robots 4 and 5 use it.
    shutil.copytree(tmp_path / "lab-creds", tmp_path / "site-b" / "lab-creds")
    router_b = LineReader(procs.start("router b", _second_router(
        port, port_b, tmp_path / "site-b" / "lab-creds"), pipe=True))
    while "joined the team's router at" not in (line := router_b.next(60.0) or "?"):
        assert line != "?" and "warning" not in line, procs.logs()
    procs.start("plant", _readme("fdir plant", port, without="tcp/"))
    for i in range(1, 6):
        procs.start(f"robot {i}", _readme("fdir agent", port if i < 4 else port_b,
                                          without="tcp/", ID=str(i)))
    watch = procs.start("status", [*_readme("fdir status", port, without="tcp/"), "--watch",
                                   "--json"], pipe=True)
    snaps = LineReader(watch)
    last: dict[str, Any] = {}
    while not _all_members(last):
        line = snaps.next(90.0)
        assert line is not None, f"last snapshot: {last}\n{procs.logs()}"
        with contextlib.suppress(ValueError):
            last = json.loads(line)

    tc = TeamCredentials.open(tmp_path / "lab-creds")
    endpoint = f"tls/127.0.0.1:{port}"
    for extra in ({}, _ca_only(tc.credential(OPERATOR))):
        with pytest.raises(TransportError):
            _client(endpoint, extra).close()

    # The operator's commands over TLS: the plant acknowledges the fault, and every robot
    # applies the net command and reports it. The page's lines run in this process (the
    # same command, no interpreter start: under load each start cost seconds).
    monkeypatch.chdir(tmp_path)
    cli = CliRunner()
    for line, says in (("fdir inject", "injected stop on robot 3"),
                       ("fdir net", "sent 1 net command")):
        r = cli.invoke(app, _readme(line, port, without="tcp/")[len(FDIR):])
        assert r.exit_code == 0 and says in r.stdout, r.stdout + r.stderr
    # The settings the robots report (what `fdir net --show` prints), asked from here.
    with contextlib.closing(_client(endpoint, tc.credential(OPERATOR).zenoh_extra())) as op:
        found = find_team(op, TEAM, endpoint)
        assert found.network.default.delay == 0.01, found.network

    down = subprocess.run(_readme("fdir down", port, without="tcp/"), cwd=tmp_path,
                          env=procs.env, capture_output=True, text=True, timeout=60,
                          check=False)
    assert down.returncode == 0 and "none left" in down.stdout, down.stdout + down.stderr
    for name, p, _lp in procs.procs:
        if name == "plant" or name.startswith("robot"):
            assert p.wait(30) == 0, f"{name}\n{procs.logs()}"


@pytest.mark.parametrize("args, says", [
    (["router", "--tls"], "--tls is an option of --secure"),
    (["router", "--secure", "--tls", "--credentials", "{d}", "--team", "lab", "--robots", "3",
      "--listen", "tcp/127.0.0.1:7447"], "every --listen endpoint must be tls/"),
    (["router", "--secure", "--tls-name", "h"], "--tls-name is for --tls"),
    (["agent", "--id", "1", "--scenario", "paper_experiment", "--connect",
      "tls/127.0.0.1:7447", "--tls"], "--tls needs --credentials"),
    (["plant", "--scenario", "paper_experiment", "--connect", "tcp/127.0.0.1:7447",
      "--credentials", "{d}/plant.json", "--tls"], "names no TLS certificate"),
    (["status", "--tls"], "--credentials and --tls are for --connect"),
    (["up", "--tls"], "--tls is an option of --secure"),
    (["router", "--secure", "--connect", "tcp/127.0.0.1:7447"], "--connect (a router joining "
     "another) needs --tls"),
    (["run", "paper_experiment", "--mode", "lockstep", "--tls"], "--tls is an option of --secure"),
])
def test_tls_options_refused_with_the_reason(tmp_path: Path, args: list[str], says: str) -> None:
    from fdir.cli.commands import app
    from typer.testing import CliRunner

    TeamCredentials.create(TEAM, (1, 2, 3), tmp_path)  # without TLS
    res = CliRunner().invoke(app, [a.replace("{d}", str(tmp_path)) for a in args])
    assert res.exit_code == 2, res.output
    assert says in res.output, res.output
    assert "Traceback" not in res.output


def test_tls_added_to_credentials_made_without_it_keeps_the_passwords(tmp_path: Path) -> None:
    tc = TeamCredentials.create(TEAM, (1, 2), tmp_path)
    before = {u: tc.credential(u).password for u in tc.users}
    assert not tc.tls and tc.credential(OPERATOR).tls is None
    tls = TeamCredentials.open(tmp_path).with_tls()
    assert tls.tls and TeamCredentials.open(tmp_path).tls
    for u in tls.users:
        c = tls.credential(u)
        assert c.password == before[u] and c.tls is not None
        c.tls.check()
        assert tls.files_of(u) == [tls.path(u), c.tls.cert, c.tls.key, c.tls.ca]
    extra = tls.router_extra(["tls/127.0.0.1:7447"], ["robots.lab"])
    assert extra["transport/link/tls/enable_mtls"] is True
    subjects = {s["id"]: s for s in extra["access_control"]["subjects"]}
    assert subjects[robot_user(2)] == {"id": "robot-2", "usernames": ["robot-2"],
                                       "cert_common_names": ["robot-2"]}
    from cryptography import x509

    cert = x509.load_pem_x509_certificate((tmp_path / "router.pem").read_bytes())
    names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "robots.lab" in names.get_values_for_type(x509.DNSName)
