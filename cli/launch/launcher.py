"""Start, supervise and stop a team: an embedded Zenoh router, the plant and N robot processes.

    handle = start_team(spec, port=7447)      # router up, spec written, children spawned
    with handle:                              # leaving the block always stops and reaps
        handle.wait_ready(timeout=30)         # every liveliness token seen (never a sleep)
        handle.start()                        # Control(start, epoch) to every process
        ...                                   # handle.exited() reports children that died
    # __exit__: Control(stop), then SIGTERM to the group, then SIGKILL; every child reaped

The router is a zenoh session in router mode in this process, listening on
``tcp/127.0.0.1:<port>`` (``tls/`` with ``--secure --tls``) with multicast scouting off; the children connect to it as clients.
The children run ``python -m fdir.cli agent|plant --spec FILE`` in one process group of their
own (the plant leads it), so a terminal's Ctrl-C reaches only the launcher, which then stops
them in order. Signals go only to that group or to pids this module started.

``fdir up --detach`` must return while the team runs, so the router and the children then
live in a supervisor process (``fdir _serve``, a new session) that reports readiness on a
pipe and leaves a state file (cli/state.py) for ``status``, ``inject``, ``net`` and ``down``.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

from fdir.agents.params import CalibratedThresholds
from fdir.cli.launch.secure import PLANT, TeamCredentials, robot_user
from fdir.cli.procs import lifeline
from fdir.cli.procs import state as st
from fdir.cli.procs.runspec import RunSpec
from fdir.cli.scenario.model import Scenario
from fdir.cli.study.calibrate import _cache_dir, fingerprint, needs_after_calibration
from fdir.netem import keys
from fdir.netem.errors import TransportError
from fdir.netem.wire import Control
from fdir.netem.zconfig import Mode, ZenohSettings, loopback
from fdir.netem.zenoh_transport import ZenohTransport

_log = logging.getLogger(__name__)

DEFAULT_PORT = 7447


class LauncherError(RuntimeError):
    """A team that cannot be started or stopped; the message says what and who."""


class PortBusyError(LauncherError):
    pass


class NotReadyError(LauncherError):
    """Some processes never declared their liveliness token (they are named)."""


def check_port(port: int) -> None:
    """Raise :class:`PortBusyError` when something listens on 127.0.0.1:``port``."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise PortBusyError(
                    f"port {port} on 127.0.0.1 is already in use (another team? see "
                    "`fdir status`, stop it with `fdir down`, or pick another --port)"
                ) from None
            raise LauncherError(f"cannot use port {port} on 127.0.0.1: {exc}") from None


def needs_calibration(sc: Scenario) -> bool:
    """True when resolving ``sc``'s thresholds will run fault-free calibration runs (the
    first time a team shape is seen: about ten seconds), so the terminal can say so."""
    th = sc.thresholds
    if not isinstance(th, CalibratedThresholds):
        return False
    if needs_after_calibration(sc):
        return True
    fp = fingerprint(sc)
    if th.values is not None and th.fingerprint == fp:
        return False
    return not (_cache_dir() / f"{fp}.json").is_file()


LEASE_KEY = "transport/link/tx/lease"


def child_settings(endpoint: str, lease_ms: int | None = None) -> ZenohSettings:
    """How every child reaches the launcher's router. ``lease_ms``: zenoh's session lease
    (default 10 s): how long a silent process (stopped, hung) keeps its liveliness token."""
    extra: dict[str, object] = {} if lease_ms is None else {LEASE_KEY: int(lease_ms)}
    return ZenohSettings(mode=Mode.CLIENT, connect=(endpoint,), multicast_scouting=False,
                         extra=extra)


def router_endpoint(port: int, credentials: TeamCredentials | None = None) -> str:
    """``tcp/127.0.0.1:<port>``, or ``tls/...`` for a team secured with ``--tls``."""
    return loopback(port, "tls" if credentials is not None and credentials.tls else "tcp")


def router_settings(port: int, credentials: TeamCredentials | None = None) -> ZenohSettings:
    """The launcher's router; with ``credentials`` (``--secure``) it authenticates every
    session and applies the team's access control (cli/launch/secure.py), and with TLS
    among them (``--tls``) it listens on ``tls/`` and requires a client certificate."""
    endpoint = router_endpoint(port, credentials)
    extra = {} if credentials is None else credentials.router_extra([endpoint])
    return ZenohSettings(mode=Mode.ROUTER, listen=(endpoint,), multicast_scouting=False,
                         extra=extra)


def prepare_spec(spec: RunSpec, endpoint: str, lease_ms: int | None = None) -> RunSpec:
    """The spec handed to every child: thresholds resolved once, zenoh pointed at the
    router."""
    return spec.with_thresholds().model_copy(
        update={"zenoh": child_settings(endpoint, lease_ms)})


@dataclass
class Child:
    """One process the launcher started."""

    name: str  # "plant" or "robot 3"
    alive_key: str
    popen: subprocess.Popen[bytes]
    log_path: Path
    pgid: int
    reported: bool = False

    @property
    def pid(self) -> int:
        return self.popen.pid

    def log_tail(self, lines: int = 8) -> str:
        try:
            text = self.log_path.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""
        return "\n".join(text.strip().splitlines()[-lines:])


@dataclass(frozen=True)
class ChildExit:
    name: str
    pid: int
    returncode: int

    def describe(self) -> str:
        rc = self.returncode
        how = f"killed by {signal.Signals(-rc).name}" if rc < 0 else f"exit code {rc}"
        return f"{self.name} (pid {self.pid}) died: {how}"


def _child_env(extra: Mapping[str, str] | None) -> dict[str, str]:
    env = dict(os.environ)
    env.pop(lifeline.PARENT_ENV, None)  # set per spawn, only where the child must follow us
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra or {})
    return env


@dataclass
class TeamHandle:
    """A running team (see the module docstring). Create with :func:`start_team`."""

    spec: RunSpec
    spec_path: Path
    port: int
    transport: ZenohTransport
    log_dir: Path
    children: list[Child] = field(default_factory=list)
    credentials: TeamCredentials | None = None  # --secure
    epoch: float | None = None
    _alive: set[str] = field(default_factory=set)
    _cond: threading.Condition = field(default_factory=threading.Condition)
    _stopped: bool = False
    _plant_lost: bool = False
    _plant_back: bool = False

    @property
    def endpoint(self) -> str:
        return router_endpoint(self.port, self.credentials)

    @property
    def team(self) -> str:
        return self.spec.team

    @property
    def pgids(self) -> set[int]:
        return {c.pgid for c in self.children}

    def _on_liveliness(self, key: str, alive: bool) -> None:
        with self._cond:
            if alive:
                if key == self.plant_key and self._plant_lost:
                    self._plant_back = True
                self._alive.add(key)
            else:
                if key == self.plant_key and self.epoch is not None:
                    self._plant_lost = True
                self._alive.discard(key)
            self._cond.notify_all()

    @property
    def plant_key(self) -> str:
        return keys.alive(self.team, "plant", 0)

    def restart_if_plant_back(self) -> bool:
        """When the plant process died and a plant is back (started again, by hand or by a
        test), send a new Control(start): a plant that found the team running has resumed
        it already and ignores it (see fdir.cli.procs.plant), one that found no robot to
        ask starts with it. True if it sent one."""
        with self._cond:
            back = self._plant_back
            if back:
                self._plant_back = self._plant_lost = False
        if back:
            _log.warning("team %r: a plant is back (a new start sent, for a plant that could "
                         "not resume the team)", self.team)
            self.start()
        return back

    def alive_keys(self) -> set[str]:
        with self._cond:
            return set(self._alive)

    def missing(self) -> list[Child]:
        alive = self.alive_keys()
        return [c for c in self.children if c.alive_key not in alive]

    def restart_router(self, down_for: float = 0.0) -> None:
        """Close the team's router and open it again on the same port after ``down_for``
        seconds (the children reconnect by themselves): how a test, or an operator's
        tooling, exercises a router restart without stopping the team."""
        self.transport.close()
        if down_for > 0:
            time.sleep(down_for)  # the outage itself, not a wait for readiness
        try:
            self.transport = ZenohTransport.open(router_settings(self.port, self.credentials),
                                                 name="launcher")
        except TransportError as exc:
            raise LauncherError(f"cannot reopen the zenoh router on {self.endpoint}: "
                                f"{exc}") from None
        self.transport.subscribe_liveliness(keys.alive_all(self.team), self._on_liveliness)

    def wait_ready(self, timeout: float = 30.0) -> None:
        """Return once every child's liveliness token is seen. On a timeout, or when a
        child exits first, stop and reap the whole team and raise :class:`NotReadyError`
        naming who is missing."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                missing = [c for c in self.children if c.alive_key not in self._alive]
                if not missing:
                    return
                dead = [c for c in self.children if c.popen.poll() is not None]
                left = deadline - time.monotonic()
                if dead or left <= 0:
                    break
                self._cond.wait(min(left, 0.1))  # 0.1: also notice a child that exits
        names = ", ".join(c.name for c in missing)
        lines = [f"team {self.team!r} not ready after {timeout:g} s: {names} never "
                 f"declared its liveliness token" if not dead else
                 f"team {self.team!r} not ready: {names} not up"]
        for c in dead:
            lines.append(f"  {ChildExit(c.name, c.pid, c.popen.returncode).describe()}; "
                         f"log {c.log_path}:")
            tail = c.log_tail()
            lines.extend("    " + ln for ln in tail.splitlines())
        self.stop()
        raise NotReadyError("\n".join(lines))

    def start(self, lead: float = 0.25) -> float:
        """Publish Control(start) with an epoch ``lead`` seconds ahead (wall time), so every
        process receives it before its first tick; returns the epoch."""
        epoch = time.time() + lead
        self.transport.publish(keys.control(self.team), Control(action="start", epoch=epoch,
                                                                stamp=time.time()))
        self.epoch = epoch
        return epoch

    def exited(self) -> list[ChildExit]:
        """Children that exited since the last call (each reported once)."""
        out = []
        for c in self.children:
            rc = c.popen.poll()
            if rc is not None and not c.reported:
                c.reported = True
                out.append(ChildExit(c.name, c.pid, rc))
        return out

    def running(self) -> list[Child]:
        return [c for c in self.children if c.popen.poll() is None]

    def wait_exit(self, timeout: float | None = None) -> bool:
        """Wait for every child to exit on its own (lockstep runs end so); True if they did."""
        deadline = None if timeout is None else time.monotonic() + timeout
        for c in self.children:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                c.popen.wait(left)
            except subprocess.TimeoutExpired:
                return False
        return True

    def _signal_groups(self, sig: signal.Signals) -> None:
        # Only groups that still hold an unreaped child of ours: such a pgid cannot have
        # been recycled by somebody else's process.
        for pgid in {c.pgid for c in self.running()}:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(pgid, sig)

    def stop(self, grace: float = 3.0) -> dict[str, int]:
        """Control(stop), then SIGTERM to the group, then SIGKILL after ``grace`` s; every
        child reaped and the router closed; the team's credentials (``--secure``: passwords,
        keys) removed. Idempotent. Returns each child's exit code."""
        if not self._stopped:
            self._stopped = True
            try:
                self._stop(grace)
            except KeyboardInterrupt:  # a second Ctrl-C: no more patience, but still reap
                self._signal_groups(signal.SIGKILL)
                self.wait_exit(None)
                raise
            finally:
                self.transport.close()
                if self.credentials is not None:  # no private key outlives its team
                    shutil.rmtree(self.credentials.directory, ignore_errors=True)
        return {c.name: c.popen.returncode for c in self.children}

    def _stop(self, grace: float) -> None:
        if not self.running():
            return
        with contextlib.suppress(TransportError):
            self.transport.publish(keys.control(self.team),
                                   Control(action="stop", stamp=time.time()))
        if not self.wait_exit(grace):
            self._signal_groups(signal.SIGTERM)
            if not self.wait_exit(grace):
                self._signal_groups(signal.SIGKILL)
                self.wait_exit(None)

    def __enter__(self) -> TeamHandle:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()


def _spawn(argv: Sequence[str], log_path: Path, pgid: int, env: dict[str, str]
           ) -> subprocess.Popen[bytes]:
    with log_path.open("ab") as log:
        return subprocess.Popen(
            list(argv), stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
            env=env, process_group=pgid, close_fds=True,
        )


def start_team(
    spec: RunSpec,
    *,
    port: int = DEFAULT_PORT,
    workdir: Path | None = None,
    env: Mapping[str, str] | None = None,
    extra_args: Sequence[str] = (),
    lease_ms: int | None = None,
    secure: bool = False,
    tls: bool = False,
) -> TeamHandle:
    """Open the router on ``port``, write the child spec into ``workdir`` (default: the
    state directory) and spawn the plant and every robot. ``secure``: credentials per
    process and access control; ``tls`` (with ``secure``): over mutual TLS, a team CA and a
    certificate per process. Raises :class:`PortBusyError` or :class:`LauncherError`; on
    any failure nothing is left running."""
    if tls and not secure:
        raise LauncherError("--tls is an option of --secure (the certificates are among "
                            "the team's credentials)")
    check_port(port)
    workdir = workdir or st.state_dir()
    workdir.mkdir(parents=True, exist_ok=True)
    creds = (TeamCredentials.create(spec.team, spec.scenario.ids, workdir / f"{spec.team}.creds",
                                    tls=tls)
             if secure else None)
    endpoint = router_endpoint(port, creds)
    child_spec = prepare_spec(spec, endpoint, lease_ms)
    team = child_spec.team
    spec_file = workdir / f"{team}.spec.json"
    child_spec.write(spec_file)
    logs = workdir / f"{team}.logs"
    shutil.rmtree(logs, ignore_errors=True)  # an earlier team's of this name (see state.py)
    logs.mkdir(parents=True, exist_ok=True)
    try:
        transport = ZenohTransport.open(router_settings(port, creds), name="launcher")
    except TransportError as exc:
        if creds is not None:
            shutil.rmtree(creds.directory, ignore_errors=True)
        raise LauncherError(f"cannot start the zenoh router on {endpoint}: {exc}") from None
    handle = TeamHandle(child_spec, spec_file, port, transport, logs, credentials=creds)
    try:
        transport.subscribe_liveliness(keys.alive_all(team), handle._on_liveliness)
        cenv = _child_env(env)
        # Every child dies with this process, even on SIGKILL (lifeline.py); the signal
        # follows the thread that forks, so that thread must be the one that stays.
        cenv[lifeline.PARENT_ENV] = str(os.getpid())
        if threading.current_thread() is not threading.main_thread():
            _log.warning("start_team from a thread other than the main one: the team dies "
                         "when that thread ends (PR_SET_PDEATHSIG follows the forking thread)")
        base = [sys.executable, "-m", "fdir.cli"]

        def creds_of(user: str) -> list[str]:
            if creds is None:
                return []
            return ["--credentials", str(creds.path(user)), *(["--tls"] if creds.tls else [])]

        jobs: list[tuple[str, str, list[str]]] = [
            ("plant", keys.alive(team, "plant", 0),
             [*base, "plant", "--spec", str(spec_file), *creds_of(PLANT), *extra_args])]
        jobs += [(f"robot {i}", keys.alive(team, "robot", i),
                  [*base, "agent", "--spec", str(spec_file), "--id", str(i),
                   *creds_of(robot_user(i)), *extra_args])
                 for i in child_spec.scenario.ids]
        leader = 0
        for name, alive_key, argv in jobs:
            log_path = logs / f"{name.replace(' ', '-')}.log"
            log_path.write_bytes(b"")
            try:
                p = _spawn(argv, log_path, leader, cenv)
            except (PermissionError, OSError) as exc:
                if leader == 0:
                    raise
                _log.debug("joining process group %d failed (%s); new group", leader, exc)
                p = _spawn(argv, log_path, 0, cenv)
            pgid = leader or p.pid
            leader = leader or p.pid
            handle.children.append(Child(name, alive_key, p, log_path, pgid))
    except BaseException:
        handle.stop(grace=1.0)
        raise
    return handle


# ---- the detached supervisor ---------------------------------------------------------------


def state_of(handle: TeamHandle, *, detached: bool) -> st.TeamState:
    return st.TeamState(
        team=handle.team, endpoint=handle.endpoint, port=handle.port,
        supervisor_pid=os.getpid(), supervisor_pgid=os.getpgrp(),
        robots=handle.spec.scenario.ids,
        children=tuple(st.ChildInfo(name=c.name, pid=c.pid, pgid=c.pgid)
                       for c in handle.children),
        spec_path=str(handle.spec_path), log_dir=str(handle.log_dir), detached=detached,
        started=time.time(), network=handle.spec.scenario.network,
        credentials_dir=(None if handle.credentials is None
                         else str(handle.credentials.directory)),
    )


def install_stop_signals() -> Callable[[], None]:
    """SIGTERM / SIGHUP raise :class:`KeyboardInterrupt` in the main thread like SIGINT
    (one shutdown path); returns a function that restores the previous handlers."""
    previous = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGHUP)}

    def handler(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    for s in previous:
        signal.signal(s, handler)

    def restore() -> None:
        for s, h in previous.items():
            signal.signal(s, h)

    return restore


def serve(spec_path: Path, port: int, ready_timeout: float = 60.0,
          report: Callable[[dict[str, object]], None] | None = None,
          secure: bool = False, tls: bool = False) -> int:
    """The supervisor (``fdir _serve``): start the team, report readiness once through
    ``report``, then supervise until SIGTERM / SIGINT / SIGHUP; always stops and reaps."""
    install_stop_signals()
    spec = RunSpec.read(spec_path)
    say = report or (lambda _d: None)
    try:
        handle = start_team(spec, port=port, secure=secure, tls=tls)
    except LauncherError as exc:
        say({"ready": False, "error": str(exc)})
        return 1
    token = None
    try:
        with handle:
            # Written before readiness, so `down` (or a test's cleanup) finds every pid even
            # while the team is still coming up.
            state = state_of(handle, detached=True)
            st.write_state(state)
            try:
                handle.wait_ready(ready_timeout)
            except NotReadyError as exc:
                say({"ready": False, "error": str(exc)})
                return 1
            epoch = handle.start()
            token = handle.transport.declare_token(keys.alive(handle.team, "launcher", 0))
            say({"ready": True, "epoch": epoch, "state": state.model_dump(mode="json")})
            exits: dict[str, int] = {}

            def record() -> None:
                nonlocal state
                new = handle.exited()
                for ex in new:
                    _log.warning("%s", ex.describe())
                    exits[ex.name] = ex.returncode
                if new:
                    state = state.model_copy(update={"exits": dict(exits)})
                    st.write_state(state)

            while handle.running():
                record()
                handle.restart_if_plant_back()
                time.sleep(0.2)  # supervision poll, not a readiness signal
            record()
            _log.warning("every process of team %r has exited", handle.team)
    except KeyboardInterrupt as exc:
        _log.info("stopping team %r (%s)", spec.team, exc or "SIGINT")
    finally:
        if token is not None:
            with contextlib.suppress(TransportError):
                token.close()
        # The state belongs to this supervisor only; a newer team of the same name keeps its.
        with contextlib.suppress(st.StateError, OSError, ValueError):
            raw = json.loads(st.state_path(spec.team).read_text())
            if raw.get("supervisor_pid") == os.getpid():
                st.remove_team_files(spec.team)
    return 0


def serve_main(spec_path: Path, port: int, ready_timeout: float, secure: bool = False,
               tls: bool = False) -> int:
    """``fdir _serve`` entry: the readiness line goes to stdout (a pipe to ``fdir up
    --detach``), which is then pointed at /dev/null so a parent that has gone cannot
    break us with EPIPE."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s",
                        stream=sys.stderr)

    def report(d: dict[str, object]) -> None:
        try:
            sys.stdout.write(json.dumps(d) + "\n")
            sys.stdout.flush()
        except (BrokenPipeError, OSError):
            pass
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 1)
        os.close(devnull)

    return serve(spec_path, port, ready_timeout, report, secure, tls)


def start_detached(spec: RunSpec, port: int, ready_timeout: float = 60.0,
                   secure: bool = False, tls: bool = False) -> st.TeamState:
    """Start ``fdir _serve`` in a session of its own and return its state once the team is
    ready; raise :class:`LauncherError` with the supervisor's reason otherwise."""
    check_port(port)
    d = st.state_dir()
    d.mkdir(parents=True, exist_ok=True)
    path = st.request_path(spec.team)
    spec.write(path)
    log_path = d / f"{spec.team}.supervisor.log"
    with log_path.open("wb") as log:  # this session's (kept after it, as its logs are)
        p = subprocess.Popen(
            [sys.executable, "-m", "fdir.cli", "_serve", "--spec", str(path), "--port",
             str(port), "--ready-timeout", str(ready_timeout), *(["--secure"] if secure else []),
             *(["--tls"] if tls else [])],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=log,
            env=_child_env(None), start_new_session=True,
        )
    assert p.stdout is not None
    line = b""
    deadline = time.monotonic() + ready_timeout + 15.0
    fd = p.stdout.fileno()
    while not line.endswith(b"\n"):
        left = deadline - time.monotonic()
        ready, _, _ = select.select([fd], [], [], max(0.0, left))
        if not ready:
            _kill_group(p.pid)
            p.wait()
            raise LauncherError(f"the supervisor said nothing within {ready_timeout + 15:g} s"
                                f"; log: {log_path}")
        chunk = os.read(fd, 65536)
        if not chunk:
            break
        line += chunk
    p.stdout.close()
    try:
        answer = json.loads(line.decode() or "{}")
    except ValueError:
        answer = {}
    if not answer.get("ready"):
        try:
            p.wait(10.0)
        except subprocess.TimeoutExpired:
            _kill_group(p.pid)
            p.wait()
        reason = answer.get("error") or f"it exited with code {p.returncode}; log: {log_path}"
        raise LauncherError(str(reason))
    return st.TeamState.model_validate(answer["state"])


def _kill_group(pgid: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pgid, signal.SIGKILL)


def stop_detached(state: st.TeamState, timeout: float = 15.0) -> list[str]:
    """Stop a detached team: SIGTERM to its supervisor (which stops and reaps its children),
    then check every pid is gone; whatever remains after ``timeout`` is SIGKILLed by
    process group. Returns the processes that had to be killed."""
    if st.is_ours(state.supervisor_pid):
        with contextlib.suppress(ProcessLookupError):
            os.kill(state.supervisor_pid, signal.SIGTERM)
    pids = [("supervisor", state.supervisor_pid)] + [(c.name, c.pid) for c in state.children]
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and any(st.pid_alive(p) for _, p in pids):
        time.sleep(0.05)  # waiting for processes that are not our children to go
    killed = [name for name, p in pids if st.is_ours(p)]
    if killed:
        members = [(state.supervisor_pgid, state.supervisor_pid)]
        members += [(c.pgid, c.pid) for c in state.children]
        # A group is signalled only while one of the processes we started is still in it.
        for g in {g for g, p in members if st.is_ours(p)}:
            _kill_group(g)
        end = time.monotonic() + 5.0
        while time.monotonic() < end and any(st.pid_alive(p) for _, p in pids):
            time.sleep(0.05)
    st.remove_team_files(state.team)
    return killed


def end_processes(pids: Sequence[int], grace: float = 5.0) -> set[int]:
    """SIGTERM each pid that still runs fdir, SIGKILL what is left after ``grace`` s; the
    pids that are gone at the end. For survivors of a dead supervisor (not our children,
    so they cannot be waited for: their end is observed through /proc)."""
    for pid in pids:
        if st.is_ours(pid):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, signal.SIGTERM)
    for sig in (signal.SIGKILL, None):
        end = time.monotonic() + grace
        while time.monotonic() < end and any(st.pid_alive(p) for p in pids):
            time.sleep(0.05)  # not our children: nothing to wait() on
        if sig is not None:
            for pid in pids:
                if st.is_ours(pid):
                    with contextlib.suppress(ProcessLookupError, PermissionError):
                        os.kill(pid, sig)
    return {p for p in pids if not st.pid_alive(p)}
