"""`fdir up | inject | net | status | down`: a live team of processes, driven from a terminal.

`up` starts the router, the plant and the robots (cli/launch/launcher.py) and shows the live
view (cli/view/live.py); the other commands find the team through its state file
(cli/procs/state.py) and talk to it over its router as zenoh clients; with ``--connect ENDPOINT --team NAME`` they
find it by name through any router it is on, wherever its processes run (each answers on a
queryable, cli/launch/remote.py). Exit codes: 0 done, 1 no team / the team refused or
failed, 2 bad arguments, 3 (status) some process of the team is down.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer
from fdir.agents.topology import TopologyKind
from fdir.cli.commands.run import (
    RejoinOpt,
    RejoinRule,
    finite_at_least,
    tcp_port,
    warn_overloads,
)
from fdir.cli.launch import launcher as ln
from fdir.cli.launch import remote as rm
from fdir.cli.launch.secure import OPERATOR, TeamCredentials, client_extra
from fdir.cli.procs import state as st
from fdir.cli.procs.runspec import RunSpec
from fdir.cli.scenario.model import (
    Scenario,
    ScenarioError,
    load_scenario,
    packaged_scenario,
    validate_scenario,
)
from fdir.cli.scenario.overrides import apply_overrides
from fdir.cli.study.calibrate import CalibrationProgress
from fdir.cli.view.live import (
    LINK_FIELDS,
    LinksMode,
    Snapshot,
    TeamMonitor,
    links_table,
    robots_table,
)
from fdir.cli.view.terminal import follow
from fdir.netem import keys
from fdir.netem.config import NetworkConfig, check_selectors, combine
from fdir.netem.errors import NetSpecError, TransportError, ZenohConfigError
from fdir.netem.load import LinkLoadWarning, describe, overloads
from fdir.netem.wire import FaultAck, FaultCommand, NetCommand, Truth
from fdir.netem.zconfig import Mode as ZMode
from fdir.netem.zconfig import ZenohSettings
from fdir.netem.zenoh_transport import ZenohTransport
from fdir.plant.faults import FaultError, fault_from_params
from rich.console import Console
from rich.table import Table

app = typer.Typer(help="A live team of processes.")

out = Console(width=None if sys.stdout.isatty() else 160)
err = Console(stderr=True, soft_wrap=True)

DEFAULT_SCENARIO = packaged_scenario("team")

class LinksView(StrEnum):
    AUTO = "auto"
    TABLE = "table"
    SUMMARY = "summary"


LinksOpt = Annotated[LinksView, typer.Option(
    "--links", help="the live view's links: the table when the terminal is tall enough, "
    "else one summary line (auto), always the table, or always the line; the key l steps "
    "through them while the view runs")]
TeamOpt = Annotated[str, typer.Option("--team", envvar="FDIR_TEAM",
                                      help="team name (several teams can run at once)")]
JsonOpt = Annotated[bool, typer.Option("--json", help="one JSON object on stdout")]
ConnectOpt = Annotated[list[str] | None, typer.Option(
    "--connect", help="reach the team by name through this Zenoh router (repeatable), e.g. "
    "tcp/10.0.0.1:7447, instead of the state file of `fdir up`")]
RemoteOpt = Annotated[bool, typer.Option(
    "--allow-remote", help="allow a --connect endpoint that is not on loopback")]
OperatorOpt = Annotated[Path | None, typer.Option(
    "--credentials", help="with --connect, a secure team: the operator's credentials file "
    "(operator.json, from fdir router --secure)")]
TlsConnectOpt = Annotated[bool, typer.Option(
    "--tls", help="with --connect and --credentials: over mutual TLS (tls/HOST:PORT), a "
    "team made with fdir router --secure --tls")]


def _fail(message: str, code: int = 1) -> typer.Exit:
    err.print(f"[red]error:[/red] {message}", markup=True, highlight=False)
    return typer.Exit(code=code)


def _state(team: str, json_out: bool = False) -> st.TeamState:
    """The team's state, or exit 1 saying why (with ``json_out`` also one JSON object on
    stdout, so a script reading it gets an answer)."""
    try:
        return st.read_state(team)
    except st.StateError as exc:
        if json_out:
            sys.stdout.write(json.dumps({"team": team, "running": False,
                                         "error": str(exc)}) + "\n")
        raise _fail(str(exc)) from None


def _connect(state: st.TeamState) -> ZenohTransport:
    settings = ln.child_settings(state.endpoint)
    if state.credentials_dir is not None:  # --secure: the operator's credentials
        try:
            cred = TeamCredentials.open(Path(state.credentials_dir)).credential(OPERATOR)
        except ValueError as exc:
            raise _fail(f"team {state.team!r} is secure: {exc}") from None
        settings = settings.model_copy(update={"extra": cred.zenoh_extra()})
    try:
        return ZenohTransport.open(settings, name="fdir-cli")
    except TransportError as exc:
        raise _fail(f"team {state.team!r}: cannot reach its router at {state.endpoint}: "
                    f"{exc}") from None


def _spec(state: st.TeamState) -> RunSpec:
    try:
        return RunSpec.read(Path(state.spec_path))
    except (OSError, ValueError) as exc:
        raise _fail(f"team {state.team!r}: cannot read its spec {state.spec_path}: "
                    f"{exc}") from None


@dataclass(frozen=True)
class _Target:
    """A running team as the commands need it: from the state file of ``fdir up`` (``state``)
    or found by name through a router (``remote``)."""

    team: str
    endpoint: str
    robots: tuple[int, ...]
    dim: int
    dt: float
    status_hz: float
    network: NetworkConfig
    state: st.TeamState | None = None
    remote: rm.RemoteTeam | None = None
    edges: tuple[tuple[int, int], ...] = ()  # the topology's, when the spec is at hand
    heal: bool = False


def _target(team: str, connect: list[str] | None, allow_remote: bool, timeout: float = 2.0,
            *, wait: bool = False, json_out: bool = False, credentials: Path | None = None,
            tls: bool = False) -> tuple[_Target, ZenohTransport]:
    """The team and an open client session on its router (the caller closes it). ``wait``
    (with ``connect``): until the router and the team are there (Ctrl-C gives up).
    ``credentials`` (``tls``): the operator's, for a secure team reached by ``connect``."""
    if (credentials is not None or tls) and not connect:
        raise _fail("--credentials and --tls are for --connect (a team started with `fdir "
                    "up` uses the credentials in its state)", 2)
    if tls and credentials is None:
        raise _fail("--tls needs --credentials FILE (the certificate is named there)", 2)
    if not connect:
        state = _state(team, json_out)
        spec = _spec(state)
        sc = spec.scenario
        return (_Target(team, state.endpoint, state.robots, sc.dim, sc.dt, spec.status_hz,
                        state.network, state=state, edges=tuple(sorted(sc.topology().edges)),
                        heal=sc.team.heal), _connect(state))
    try:
        extra = {} if credentials is None else client_extra(credentials, tls, connect)
    except ValueError as exc:
        raise _fail(str(exc), 2) from None
    try:
        keys.prefix(team)
        settings = ZenohSettings(mode=ZMode.CLIENT, connect=tuple(connect),
                                 allow_remote=allow_remote, extra=extra)
        settings.to_config()
    except (ValueError, ZenohConfigError) as exc:
        hint = "" if allow_remote else " (add --allow-remote for another host)"
        raise _fail(f"{exc}{hint}", 2) from None
    where = ", ".join(connect)
    said = False
    while True:
        try:
            transport = ZenohTransport.open(settings, name="fdir-cli")
        except TransportError as exc:
            if not wait:
                raise _fail(f"cannot reach the router at {where}: {exc}") from None
            problem = f"no router at {where} yet"
            transport = None
        if transport is not None:
            try:
                found = rm.find_team(transport, team, where, timeout)
                break
            except (rm.TeamNotFoundError, TransportError) as exc:
                transport.close()
                if not wait:
                    raise _fail(str(exc)) from None
                problem = f"no process of team {team!r} answers yet"
        if not said:
            said = True
            err.print(f"waiting for team {team!r} through {where} ({problem}) ...",
                      highlight=False)
        time.sleep(0.5)  # retry pace while nothing is there, not a readiness signal
    odd = found.inconsistent()
    if odd:
        err.print(f"warning: team {team!r}: {', '.join(odd)} run a different team shape "
                  f"than {rm.proc_name(found.first)}", highlight=False)
    f = found.first
    return (_Target(team, where, f.robots, f.dim, f.dt, f.status_hz, found.network,
                    remote=found), transport)


# ---- up ----------------------------------------------------------------------------------


def _scenario(path: Path | None, robots: int | None, topology: TopologyKind | None,
              seed: int | None, net: list[str] | None,
              rejoin: RejoinRule | None = None) -> Scenario:
    try:
        with warnings.catch_warnings():  # said below, of the team as it will run
            warnings.simplefilter("ignore", LinkLoadWarning)
            sc = apply_overrides(load_scenario(path or DEFAULT_SCENARIO), robots=robots,
                                 topology=topology, seed=seed,
                                 rejoin=None if rejoin is None else rejoin.value)
        if net:
            data = sc.model_dump(mode="python")
            data["network"] = combine(sc.network, net).model_dump(mode="python")
            sc = validate_scenario(data, source=f"{sc.name} (with --net)")
    except (ScenarioError, NetSpecError) as exc:
        raise _fail(str(exc), 2) from None
    warn_overloads(sc)
    return sc


@app.command("up")
def up(
    robots: Annotated[int | None, typer.Option("--robots", min=3, help="team size N")] = None,
    topology: Annotated[TopologyKind | None, typer.Option("--topology",
                                                          help="communication graph")] = None,
    scenario: Annotated[Path | None, typer.Option(
        "--scenario", help="scenario TOML (default: scenarios/team.toml)")] = None,
    speed: Annotated[float, typer.Option("--speed", callback=finite_at_least(0.01, "the speed"),
                                         help="simulated seconds per wall second")] = 1.0,
    team: TeamOpt = "default",
    port: Annotated[int, typer.Option("--port", callback=tcp_port,
                                      help="port of the team's router on 127.0.0.1")
                    ] = ln.DEFAULT_PORT,
    detach: Annotated[bool, typer.Option(
        "--detach", help="return once the team is ready; stop it with `fdir down`")] = False,
    seed: Annotated[int | None, typer.Option("--seed", help="seed of the run")] = None,
    net: Annotated[list[str] | None, typer.Option(
        "--net", help="link emulation from the start, e.g. delay=50ms,loss=10%")] = None,
    ready_timeout: Annotated[float, typer.Option(
        "--ready-timeout", min=1, help="seconds to wait for every process to be up")] = 60.0,
    record: Annotated[Path | None, typer.Option(
        "--record", help="record the session to this MCAP file when the team stops "
                         "(score, replay, plot, report read it)")] = None,
    foxglove: Annotated[int | None, typer.Option(
        "--foxglove", min=0, max=65535, metavar="[PORT]",
        help="also serve the team live over the Foxglove WebSocket protocol on "
             "127.0.0.1:PORT (bare --foxglove: 8765, Foxglove's default; 0: any free port)")
    ] = None,
    secure: Annotated[bool, typer.Option(
        "--secure", help="credentials per process and access control: robot i may publish "
        "only its own keys, only the plant measurements, only the operator faults and "
        "network changes")] = False,
    tls: Annotated[bool, typer.Option(
        "--tls", help="with --secure: over mutual TLS (tls/127.0.0.1:PORT); the launcher "
        "makes a team CA and a certificate per process, and a process without one cannot "
        "open a link")] = False,
    rejoin: RejoinOpt = None,
    links: LinksOpt = LinksView.AUTO,
) -> None:
    """Start a team (router, plant, robots) that runs until stopped, with a live view."""
    sc = _scenario(scenario, robots, topology, seed, net, rejoin)
    try:
        keys.prefix(team)
    except ValueError as exc:
        raise _fail(str(exc), 2) from None
    if tls and not secure:
        raise _fail("--tls is an option of --secure: give both (the certificates are among "
                    "the team's credentials)", 2)
    _refuse_beside(team)
    spec = RunSpec(scenario=sc, team=team, mode="realtime", speed=speed,
                   seed=sc.seed, until_stopped=True)
    if ln.needs_calibration(sc):
        err.print(f"calibrating thresholds for a new team shape ({sc.team.robots} robots, "
                  f"{sc.team.topology.value}); the first time takes about 10 s ...",
                  highlight=False)
    try:
        progress = CalibrationProgress(lambda line: err.print(line, highlight=False))
        progress.start()
        spec = spec.with_thresholds(progress)
    except ScenarioError as exc:
        raise _fail(str(exc), 2) from None
    if detach:
        if foxglove is not None or record is not None:
            raise _fail("--foxglove and --record work from the `fdir up` process: use them "
                        "without --detach (or `fdir record` to attach to a detached team)", 2)
        _up_detached(spec, port, ready_timeout, secure, tls)
    elif record is None:
        _up_attached(spec, port, ready_timeout, secure, foxglove, tls, links.value)
    else:
        with tempfile.TemporaryDirectory(prefix="fdir-record-") as parts:
            spec = spec.model_copy(update={"record_dir": parts})
            t0 = time.perf_counter()
            try:
                _up_attached(spec, port, ready_timeout, secure, foxglove, tls, links.value)
            finally:
                _write_session(spec, Path(parts), record, time.perf_counter() - t0)


def _refuse_beside(team: str) -> None:
    """Exit 1 when team ``team`` runs, or when processes of an earlier one survived it
    (named, with the way to end them): a new team would mix with them."""
    try:
        s = st.read_state(team)
    except st.SurvivorsError as exc:
        raise _fail(f"{exc}; not starting a new team beside them") from None
    except st.StateError:
        left = st.survivors(team)
        if left:
            raise _fail(f"team {team!r}: {st.describe(left)} of an earlier team still run "
                        f"(its supervisor is gone); end them with `fdir down --team {team}`; "
                        "not starting a new team beside them") from None
        return
    raise _fail(f"team {team!r} is already running (supervisor pid {s.supervisor_pid}, "
                f"{s.endpoint}); stop it with `fdir down --team {team}` or use --team")


def _hints(team: str) -> str:
    t = "" if team == "default" else f" --team {team}"
    return (f"inject: fdir inject{t} 3 stop   net: fdir net{t} delay=50ms,loss=10%   "
            f"status: fdir status{t}   stop: fdir down{t}")


def _up_detached(spec: RunSpec, port: int, ready_timeout: float, secure: bool,
                 tls: bool = False) -> None:
    try:
        s = ln.start_detached(spec, port, ready_timeout, secure, tls)
    except ln.LauncherError as exc:
        raise _fail(str(exc)) from None
    out.print(f"team {s.team!r} is up: plant + {len(s.robots)} robots on {s.endpoint} "
              f"(supervisor pid {s.supervisor_pid}, logs {s.log_dir})", highlight=False)
    out.print(_hints(s.team), highlight=False)


def _up_attached(spec: RunSpec, port: int, ready_timeout: float, secure: bool = False,
                 foxglove: int | None = None, tls: bool = False,
                 links: LinksMode = "auto") -> None:
    restore = ln.install_stop_signals()
    code = 0
    try:
        try:
            handle = ln.start_team(spec, port=port, secure=secure, tls=tls)
        except ln.LauncherError as exc:
            raise _fail(str(exc)) from None
        with handle:
            st.write_state(ln.state_of(handle, detached=False))  # `down` finds every pid
            try:
                handle.wait_ready(ready_timeout)
            except ln.NotReadyError as exc:
                raise _fail(str(exc)) from None
            monitor = TeamMonitor(handle.transport, spec.team, spec.scenario.ids,
                                  spec.scenario.dt, heal=spec.scenario.team.heal,
                                  edges=sorted(spec.scenario.topology().edges))
            bridge = None
            if foxglove is not None:
                from fdir.cli.view.foxglove_live import FoxgloveBridge, FoxgloveError, FoxgloveSink

                try:
                    sink = FoxgloveSink(f"fdir team {spec.team}", foxglove)
                except FoxgloveError as exc:
                    raise _fail(str(exc)) from None
                bridge = FoxgloveBridge(handle.transport, spec, sink)
                # One line a script (or a test) can wait for: where to point Foxglove.
                err.print(f"foxglove: serving on ws://127.0.0.1:{sink.port}",
                          highlight=False)
            handle.start()
            monitor.note(f"team {spec.team!r} started: plant + {len(spec.scenario.ids)} "
                         f"robots on {handle.endpoint}, speed x{spec.speed:g}")
            try:
                code = _follow(handle, monitor, links)
            finally:
                monitor.close()
                if bridge is not None:
                    bridge.close()
    except KeyboardInterrupt:
        pass
    finally:
        _remove_own_state(spec.team)
        restore()
    if code:
        raise typer.Exit(code=code)


def _write_session(spec: RunSpec, parts: Path, path: Path, wall_s: float) -> None:
    """``fdir up --record``: merge the processes' parts (saved as they stopped) into one file."""
    from fdir.cli.record.parts import from_parts, result_from_parts
    from fdir.cli.record.recording import RecordingError, write_mcap
    from fdir.cli.study.summary import summarise

    try:
        sc, res = result_from_parts(spec.scenario, parts, spec.thresholds_source, wall_s,
                                    spec.seed)
        rec = from_parts(sc, res, parts, spec.resolved_thresholds(), "up")
        rec.summary = summarise(rec.scenario, rec.to_result(), mode="up")
        write_mcap(path, rec)
    except (OSError, ValueError, RecordingError) as exc:
        err.print(f"[red]error:[/red] the session was not recorded to {path}: {exc}",
                  markup=True, highlight=False)
        return
    note = "" if rec.complete else f" (incomplete: {'; '.join(rec.notes)})"
    err.print(f"recorded {rec.steps * rec.dt:.1f} s of the session to {path}{note}",
              highlight=False)


def _remove_own_state(team: str) -> None:
    """The files of the team this process ran, its logs aside (cli/launch/state.py)."""
    with contextlib.suppress(OSError, ValueError):
        raw = json.loads(st.state_path(team).read_text())
        if raw.get("supervisor_pid") == os.getpid():
            st.remove_team_files(team)


def _follow(handle: ln.TeamHandle, monitor: TeamMonitor, links: LinksMode = "auto") -> int:
    """Show the team until Ctrl-C (KeyboardInterrupt) or until every process has exited."""
    hint = "Ctrl-C stops every process.   " + _hints(handle.team)
    if sys.stdout.isatty():

        def go_on() -> bool:
            for ex in handle.exited():
                monitor.note(ex.describe())
            if handle.restart_if_plant_back():
                monitor.note("a plant is back: the team starts again")
            return bool(handle.running())

        follow(out, monitor, hint, go_on, links)
    else:
        while handle.running():
            for ex in handle.exited():
                monitor.note(ex.describe())
            if handle.restart_if_plant_back():
                monitor.note("a plant is back: the team starts again")
            monitor.wait(0.25)
            for line in monitor.drain():
                print(line, flush=True)
    for ex in handle.exited():
        monitor.note(ex.describe())
    for line in monitor.drain() if not sys.stdout.isatty() else ():
        print(line, flush=True)
    err.print("every process of the team has exited", highlight=False)
    return 1


@app.command("_serve", hidden=True)
def serve_cmd(
    spec: Annotated[Path, typer.Option("--spec", help="RunSpec JSON")],
    port: Annotated[int, typer.Option("--port")] = ln.DEFAULT_PORT,
    ready_timeout: Annotated[float, typer.Option("--ready-timeout")] = 60.0,
    secure: Annotated[bool, typer.Option("--secure")] = False,
    tls: Annotated[bool, typer.Option("--tls")] = False,
) -> None:
    """(internal) The supervisor of a detached team."""
    raise typer.Exit(code=ln.serve_main(spec, port, ready_timeout, secure, tls))


# ---- inject --------------------------------------------------------------------------------


def _now(transport: ZenohTransport, team: str, dt: float, timeout: float = 3.0) -> float:
    """The team's simulated time, from the next Truth message."""
    import threading

    got: list[float] = []
    ev = threading.Event()

    def on_truth(_key: str, msg: Any) -> None:
        if isinstance(msg, Truth) and not got:
            got.append(msg.step * dt)
            ev.set()

    sub = transport.subscribe(keys.truth(team), on_truth)
    try:
        if not ev.wait(timeout):
            raise _fail(f"team {team!r}: no Truth from the plant within {timeout:g} s")
        return got[0]
    finally:
        sub.close()


@app.command("inject")
def inject(
    robot: Annotated[int, typer.Argument(help="robot id (1..N)", min=1)],
    kind: Annotated[str | None, typer.Argument(
        help="bias, onset, ramp, stop, stuck, gain, intermittent, sensor_bias; on a unicycle "
             "plant also wheel_stop, wheel_gain, wheel_bias (wheel=left|right)")] = None,
    params: Annotated[list[str] | None, typer.Argument(
        help="the kind's parameters as key=value, e.g. value=0.1,0 or wheel=left gain=0.5 "
             "(also until=, for=)")
    ] = None,
    at: Annotated[float | None, typer.Option("--at", min=0,
                                             help="simulated start time (default: now)")
                  ] = None,
    for_: Annotated[float | None, typer.Option("--for", min=0,
                                               help="duration (simulated s)")] = None,
    clear: Annotated[bool, typer.Option("--clear", help="end robot's faults instead")] = False,
    team: TeamOpt = "default",
    timeout: Annotated[float, typer.Option("--timeout", min=0.1,
                                           help="seconds to wait for the plant")] = 5.0,
    connect: ConnectOpt = None,
    allow_remote: RemoteOpt = False,
    credentials: OperatorOpt = None,
    tls: TlsConnectOpt = False,
) -> None:
    """Inject a fault on a robot of the running team (the plant acknowledges it)."""
    if not clear and kind is None:
        raise _fail("give a fault KIND (e.g. `fdir inject 3 stop`) or --clear", 2)
    pairs: dict[str, str] = {}
    for p in params or ():
        if "=" not in p:
            raise _fail(f"parameter {p!r}: expected key=value, e.g. value=0.1,0", 2)
        k, v = p.split("=", 1)
        pairs[k.strip()] = v.strip()
    target, transport = _target(team, connect, allow_remote, credentials=credentials, tls=tls)
    fault: dict[str, Any] = {}
    try:
        if robot not in target.robots:
            raise _fail(f"robot {robot}: team {team!r} has robots {target.robots[0]}.."
                        f"{target.robots[-1]}", 2)
        if target.remote is not None and target.remote.plant is None:
            raise _fail(f"team {team!r}: its plant did not answer through {target.endpoint}")
        dim, dt = target.dim, target.dt
        if not clear:
            assert kind is not None
            needs_now = at is None and (for_ is not None or "for" in pairs)
            t0 = at if at is not None else (_now(transport, team, dt) if needs_now else 0.0)
            try:
                f = fault_from_params(robot, kind, pairs, t0, for_, dim)
            except FaultError as exc:
                raise _fail(str(exc), 2) from None
            fault = f.model_dump(mode="json", exclude_none=True)
            if at is None and not needs_now:
                fault.pop("t_start", None)  # the plant starts it now
            cmd = FaultCommand(action="inject", robot=robot, fault=fault, stamp=time.time())
        else:
            cmd = FaultCommand(action="clear", robot=robot, stamp=time.time())
        try:
            reply = transport.query(keys.fault(team), cmd, timeout=timeout)
        except TransportError as exc:  # QueryTimeoutError / QueryFailedError too
            raise _fail(f"team {team!r}: the plant did not acknowledge: {exc}") from None
    finally:
        transport.close()
    if not isinstance(reply, FaultAck):
        raise _fail(f"the plant answered with a {type(reply).__name__}, not a FaultAck")
    if not reply.ok:
        raise _fail(f"the plant refused: {reply.message}")
    what = "cleared the faults of" if clear else f"injected {kind} on"
    out.print(f"plant {what} robot {robot}" + (f": {reply.message}" if reply.message else ""),
              highlight=False)


# ---- record (attach) ----------------------------------------------------------------------


@app.command("record")
def record_cmd(
    path: Annotated[Path, typer.Argument(help="the MCAP file to write")],
    team: TeamOpt = "default",
    duration: Annotated[float | None, typer.Option(
        "--duration", min=0.1, help="wall seconds to record (default: until Ctrl-C or the "
                                    "team stops)")] = None,
) -> None:
    """Attach to a running team and record its live channels (poses, scene, residuals,
    events, link counters) to an MCAP file, until Ctrl-C. For score, replay and plot, record
    the run itself instead (fdir run/up --record)."""
    from fdir.cli.record.recording import FORMAT_VERSION
    from fdir.cli.view.foxglove_live import FoxgloveBridge, McapSink

    state = _state(team)
    spec = _spec(state)
    transport = _connect(state)
    meta = {"format": FORMAT_VERSION, "kind": "live", "team": team, "mode": "realtime",
            "scenario": spec.scenario.model_dump(mode="json"), "started": time.time()}
    try:
        sink = McapSink(path, meta)
    except OSError as exc:
        transport.close()
        raise _fail(f"cannot write {path}: {exc}") from None
    bridge = FoxgloveBridge(transport, spec, sink)
    err.print(f"recording team {team!r} to {path}; Ctrl-C stops", highlight=False)
    end = None if duration is None else time.monotonic() + duration
    try:
        while end is None or time.monotonic() < end:
            time.sleep(0.2)  # a CLI waiting for Ctrl-C, the clock or the team's end
            if not st.state_path(team).is_file():
                err.print(f"team {team!r} has stopped", highlight=False)
                break
    except KeyboardInterrupt:
        pass
    finally:
        bridge.close()
        transport.close()
    out.print(f"recorded {sink.count} messages to {path}", highlight=False)


# ---- status / net --------------------------------------------------------------------------


def _observe(target: _Target, transport: ZenohTransport, timeout: float
             ) -> tuple[Snapshot, list[str]]:
    """A snapshot once every live robot has sent a Status (or ``timeout`` passed), and the
    liveliness keys alive now."""
    # The liveliness get first: issued right after declaring subscribers on the same fresh
    # client session, zenoh 1.10 answers it with no tokens at all.
    alive = transport.alive(keys.alive_all(target.team), timeout=min(timeout, 2.0))
    monitor = TeamMonitor(transport, target.team, target.robots, target.dt,
                          edges=target.edges, heal=target.heal)
    try:
        robots = {keys.robot_id(k) for k in alive if "/alive/robot/" in k}

        def complete(s: Snapshot) -> bool:
            return all(s.robots[i].status is not None for i in robots if i in s.robots)

        monitor.wait_for(complete, timeout + 2.0 / target.status_hz)
        return monitor.snapshot(), alive
    finally:
        monitor.close()


@app.command("status")
def status(
    team: TeamOpt = "default",
    json_out: JsonOpt = False,
    timeout: Annotated[float, typer.Option("--timeout", min=0.1)] = 3.0,
    watch: Annotated[bool, typer.Option(
        "--watch", help="the live view until Ctrl-C (with --json: one JSON snapshot a line, "
        "at most 4 a second, whenever something changed)")] = False,
    connect: ConnectOpt = None,
    allow_remote: RemoteOpt = False,
    credentials: OperatorOpt = None,
    tls: TlsConnectOpt = False,
    links: LinksOpt = LinksView.AUTO,
) -> None:
    """Each process of the team alive or not, members, isolations, link counters."""
    target, transport = _target(team, connect, allow_remote, wait=watch, json_out=json_out,
                                credentials=credentials, tls=tls)
    if watch:
        try:
            _watch(target, transport, json_out, links.value)
        finally:
            transport.close()
        return
    try:
        snap, alive = _observe(target, transport, timeout)
    finally:
        transport.close()
    procs = {"plant": keys.alive(team, "plant", 0) in alive}
    procs |= {f"robot {i}": keys.alive(team, "robot", i) in alive for i in target.robots}
    all_up = all(procs.values())
    state, remote = target.state, target.remote
    exits = state.exits if state is not None else {}
    if json_out:
        doc = snap.to_json() | {"endpoint": target.endpoint, "processes": procs,
                                "all_alive": all_up, "exits": exits}
        if state is not None:
            doc |= {"supervisor_pid": state.supervisor_pid, "detached": state.detached,
                    "pids": {c.name: c.pid for c in state.children}}
        if remote is not None:
            doc |= {"pids": {n: p.pid for n, p in remote.procs.items()},
                    "hosts": {n: p.host for n, p in remote.procs.items()}}
        sys.stdout.write(json.dumps(doc) + "\n")
    else:
        down = [n + (f" (exit code {exits[n]})" if n in exits else "")
                for n, a in procs.items() if not a]
        if state is not None:
            where = (f"on {state.endpoint}, supervisor pid {state.supervisor_pid}"
                     f" ({'detached' if state.detached else 'attached'})")
        else:
            assert remote is not None
            hosts = sorted({p.host for p in remote.procs.values()})
            where = f"through {target.endpoint}, on hosts {', '.join(hosts)}"
        out.print(f"team {team!r} {where}: "
                  f"{sum(procs.values())}/{len(procs)} processes alive"
                  + (f"; DOWN: {', '.join(down)}" if down else ""), highlight=False)
        out.print(robots_table(snap, out))
        out.print(links_table(snap))
    if not all_up:
        raise typer.Exit(code=3)


def _watch(target: _Target, transport: ZenohTransport, json_out: bool = False,
           links: LinksMode = "auto") -> None:
    monitor = TeamMonitor(transport, target.team, target.robots, target.dt,
                          edges=target.edges, heal=target.heal)
    hint = "Ctrl-C leaves the view (the team keeps running).   " + _hints(target.team)
    restore = ln.install_stop_signals()
    try:
        if json_out:
            last = ""
            while True:
                monitor.wait(0.25)
                snap = monitor.snapshot().to_json()
                line = json.dumps(snap)
                if line != last:  # the same snapshot is not repeated
                    last = line
                    sys.stdout.write(json.dumps(snap | {"wall": time.time()}) + "\n")
                    sys.stdout.flush()
        elif sys.stdout.isatty():
            follow(out, monitor, hint, lambda: True, links)
        else:
            while True:
                monitor.wait(0.25)
                for line in monitor.drain():
                    print(line, flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        restore()
        monitor.close()


def _settings_table(net: NetworkConfig) -> Table:
    t = Table(title="link settings (as set by up --net / fdir net)", title_justify="left")
    t.add_column("links")
    t.add_column("settings")
    t.add_row("default", _settings_text(net.default.model_dump(exclude_defaults=True)))
    base = net.default.model_dump()
    for o in net.links:
        # Only what differs from the default (a spec read back from JSON names every field).
        t.add_row(o.link, _settings_text({k: v for k, v in o.changes.items()
                                          if v != base.get(k)}))
    if net.radio is not None:  # under every link: losses that follow the distance
        t.add_row("radio", _settings_text(net.radio.model_dump()))
    return t


def _settings_text(d: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v}" for k, v in d.items()) or "ideal"


@app.command("net")
def net(
    specs: Annotated[list[str] | None, typer.Argument(
        help="--net specs, applied in order: delay=50ms,loss=10%  1-2:down  reset")] = None,
    show: Annotated[bool, typer.Option("--show", help="per-link counters and settings")
                    ] = False,
    team: TeamOpt = "default",
    json_out: JsonOpt = False,
    timeout: Annotated[float, typer.Option("--timeout", min=0.1)] = 5.0,
    connect: ConnectOpt = None,
    allow_remote: RemoteOpt = False,
    credentials: OperatorOpt = None,
    tls: TlsConnectOpt = False,
) -> None:
    """Change the link emulation of the running team (every robot applies it), or --show."""
    if not specs and not show:
        raise _fail("give a net SPEC (e.g. `fdir net delay=50ms,loss=10%`) or --show", 2)
    try:
        commands = [NetCommand.from_spec(s, stamp=time.time()) for s in specs or ()]
    except (NetSpecError, ValueError) as exc:
        raise _fail(str(exc), 2) from None
    target, transport = _target(team, connect, allow_remote, json_out=json_out,
                                credentials=credentials, tls=tls)
    if target.state is not None:  # the team's spec: its robots and edges
        topo = _spec(target.state).scenario.topology()
        try:
            for c in commands:
                check_selectors(c.links or (), topo.ids, topo.edges)
        except NetSpecError as exc:
            transport.close()
            raise _fail(f"team {team!r}: {exc}", 2) from None
    try:
        try:
            config = combine(target.network, specs or ())
        except NetSpecError as exc:
            raise _fail(str(exc), 2) from None
        if commands:
            _warn_net_load(target, config)
            key = keys.net_cmd(team)
            if not transport.wait_matching(key, timeout):
                raise _fail(f"team {team!r}: no robot listens on {key} (within {timeout:g} s)")
            for c in commands:
                transport.publish(key, c)
            if target.state is not None:
                st.write_state(target.state.model_copy(update={"network": config}))
            if not show and not json_out:
                out.print(f"team {team!r}: sent {len(commands)} net command(s): "
                          f"{'  '.join(specs or ())}", highlight=False)
        if show:
            snap, _alive = _observe(target, transport, timeout)
            if json_out:
                sys.stdout.write(json.dumps({
                    "team": team, "links": snap.link_counters(),
                    "radio": snap.link_states(),  # distance (m), loss now, per link
                    "settings": config.model_dump(mode="json"),
                    "fields": list(LINK_FIELDS)}) + "\n")
            else:
                out.print(_settings_table(config))
                out.print(links_table(snap, limit=10_000))
    finally:
        transport.close()


def _warn_net_load(target: _Target, config: NetworkConfig) -> None:
    """Warn about the links whose new rate is below the team's offered load on them (every
    pair of robots is checked when the team's graph is not known here, as for a team reached
    through --connect)."""
    ids = target.robots
    edges = target.edges or tuple((a, b) for a in ids for b in ids if a < b)
    for line in describe(overloads(config, ids, edges, target.dim, target.dt)):
        err.print(f"[yellow]warning:[/yellow] team {target.team!r}: {line}", markup=True,
                  highlight=False)


# ---- down ----------------------------------------------------------------------------------


def _end_survivors(team: str, procs: list[tuple[str, int]]) -> None:
    """End processes of a team whose supervisor is gone (SIGTERM, then SIGKILL)."""
    gone = ln.end_processes([pid for _name, pid in procs])
    st.remove_team_files(team)
    left = [(n, p) for n, p in procs if p not in gone]
    if left:
        raise _fail(f"team {team!r}: still running after SIGKILL: {st.describe(left)}")
    out.print(f"team {team!r}: its supervisor was gone; ended {st.describe(procs)}",
              highlight=False)


@app.command("down")
def down(
    team: TeamOpt = "default",
    timeout: Annotated[float, typer.Option("--timeout", min=1)] = 20.0,
    connect: ConnectOpt = None,
    allow_remote: RemoteOpt = False,
    credentials: OperatorOpt = None,
    tls: TlsConnectOpt = False,
) -> None:
    """Stop the team: every process, nothing left behind; removes its state file. With
    --connect: asks each process of the team (found by name) to stop, and waits until each
    has (the routers keep running)."""
    if connect:
        _down_remote(team, connect, allow_remote, timeout, credentials, tls)
        return
    try:
        state = st.read_state(team)
    except st.SurvivorsError as exc:
        _end_survivors(team, exc.survivors)
        return
    except st.StateError as exc:
        found = st.survivors(team)
        if not found:
            raise _fail(str(exc)) from None
        _end_survivors(team, found)
        return
    n = 1 + len(state.children)
    killed = ln.stop_detached(state, timeout)
    left = [c.name for c in state.children if st.pid_alive(c.pid)]
    if st.pid_alive(state.supervisor_pid):
        left.append("supervisor")
    else:
        # Processes of the team its supervisor did not start (a robot started again by
        # hand with the team's spec file): they had the team's stop too; any still up ends.
        others = [(name, pid) for name, pid in st.survivors(team)
                  if pid not in {c.pid for c in state.children}]
        gone = ln.end_processes([pid for _name, pid in others]) if others else set()
        n += len(others)
        left += [f"{name} (pid {pid})" for name, pid in others if pid not in gone]
    if left:
        raise _fail(f"team {team!r}: still running after SIGKILL: {', '.join(left)}")
    extra = f" ({', '.join(killed)} had to be killed)" if killed else ""
    out.print(f"team {team!r} stopped: {n} processes, none left{extra}", highlight=False)


def _down_remote(team: str, connect: list[str], allow_remote: bool, timeout: float,
                 credentials: Path | None = None, tls: bool = False) -> None:
    target, transport = _target(team, connect, allow_remote, credentials=credentials, tls=tls)
    try:
        try:
            res = rm.stop_team(transport, team, timeout)
        except TransportError as exc:
            raise _fail(f"team {team!r}: {exc}") from None
    finally:
        transport.close()
    assert target.remote is not None
    known = target.remote.procs | res.asked
    names = sorted(known, key=lambda n: (n != "plant", int(n.split()[-1]) if " " in n else 0))
    left = []
    for key in res.left:
        info = keys.parse(key)
        name = "plant" if info is not None and info.role == "plant" else (
            f"robot {keys.robot_id(key)}")
        p = known.get(name)
        left.append(name + (f" (host {p.host}, pid {p.pid})" if p is not None else ""))
    silent = [n for n in names if n not in res.asked]
    if silent:
        err.print(f"warning: {', '.join(silent)} did not acknowledge the stop", highlight=False)
    for e in res.errors:
        err.print(f"warning: {e}", highlight=False)
    if left:
        raise _fail(f"team {team!r}: still running after {timeout:g} s: {', '.join(left)}")
    hosts = sorted({p.host for p in known.values()})
    out.print(f"team {team!r} stopped: {len(names)} processes ({', '.join(names)}) on "
              f"{', '.join(hosts)}, none left (its routers keep running)", highlight=False)
