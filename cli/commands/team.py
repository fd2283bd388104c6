"""`fdir up | inject | net | status | down`: a live team of processes, driven from a terminal.

`up` starts the router, the plant and the robots (cli/launcher.py) and shows the live view
(cli/view.py); the other commands find the team through its state file (cli/state.py) and
talk to it over its router as zenoh clients. Exit codes: 0 done, 1 no team / the team
refused or failed, 2 bad arguments, 3 (status) some process of the team is down.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import typer
from fdir.agents.topology import TopologyKind
from fdir.cli.launch import launcher as ln
from fdir.cli.launch import state as st
from fdir.cli.launch.secure import OPERATOR, TeamCredentials
from fdir.cli.procs.runspec import RunSpec
from fdir.cli.scenario.calibrate import CalibrationProgress
from fdir.cli.scenario.model import (
    Scenario,
    ScenarioError,
    load_scenario,
    packaged_scenario,
    validate_scenario,
)
from fdir.cli.scenario.overrides import apply_overrides
from fdir.cli.view.live import LINK_FIELDS, Snapshot, TeamMonitor, links_table, render, robots_table
from fdir.netem import keys
from fdir.netem.config import check_selectors, combine
from fdir.netem.errors import NetSpecError, TransportError
from fdir.netem.wire import FaultAck, FaultCommand, NetCommand, Truth
from fdir.netem.zenoh_transport import ZenohTransport
from fdir.plant.faults import FaultError, fault_from_params
from rich.console import Console
from rich.live import Live
from rich.table import Table

app = typer.Typer(help="A live team of processes.")

out = Console(width=None if sys.stdout.isatty() else 160)
err = Console(stderr=True, soft_wrap=True)

DEFAULT_SCENARIO = packaged_scenario("team")

TeamOpt = Annotated[str, typer.Option("--team", envvar="FDIR_TEAM",
                                      help="team name (several teams can run at once)")]
JsonOpt = Annotated[bool, typer.Option("--json", help="one JSON object on stdout")]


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


# ---- up ----------------------------------------------------------------------------------


def _scenario(path: Path | None, robots: int | None, topology: TopologyKind | None,
              seed: int | None, net: list[str] | None) -> Scenario:
    try:
        sc = apply_overrides(load_scenario(path or DEFAULT_SCENARIO), robots=robots,
                             topology=topology, seed=seed)
        if net:
            data = sc.model_dump(mode="python")
            data["network"] = combine(sc.network, net).model_dump(mode="python")
            sc = validate_scenario(data, source=f"{sc.name} (with --net)")
        return sc
    except (ScenarioError, NetSpecError) as exc:
        raise _fail(str(exc), 2) from None


@app.command("up")
def up(
    robots: Annotated[int | None, typer.Option("--robots", min=3, help="team size N")] = None,
    topology: Annotated[TopologyKind | None, typer.Option("--topology",
                                                          help="communication graph")] = None,
    scenario: Annotated[Path | None, typer.Option(
        "--scenario", help="scenario TOML (default: scenarios/team.toml)")] = None,
    speed: Annotated[float, typer.Option("--speed", min=0.01,
                                         help="simulated seconds per wall second")] = 1.0,
    team: TeamOpt = "default",
    port: Annotated[int, typer.Option("--port", min=1, max=65535,
                                      help="port of the team's router on 127.0.0.1")
                    ] = ln.DEFAULT_PORT,
    detach: Annotated[bool, typer.Option(
        "--detach", help="return once the team is ready; stop it with `fdir down`")] = False,
    seed: Annotated[int | None, typer.Option("--seed", help="seed of the run")] = None,
    net: Annotated[list[str] | None, typer.Option(
        "--net", help="link emulation from the start, e.g. delay=50ms,loss=10%")] = None,
    ready_timeout: Annotated[float, typer.Option(
        "--ready-timeout", min=1, help="seconds to wait for every process to be up")] = 60.0,
    secure: Annotated[bool, typer.Option(
        "--secure", help="credentials per process and access control: robot i may publish "
        "only its own keys, only the plant measurements, only the operator faults and "
        "network changes")] = False,
) -> None:
    """Start a team (router, plant, robots) that runs until stopped, with a live view."""
    sc = _scenario(scenario, robots, topology, seed, net)
    try:
        keys.prefix(team)
    except ValueError as exc:
        raise _fail(str(exc), 2) from None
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
        _up_detached(spec, port, ready_timeout, secure)
    else:
        _up_attached(spec, port, ready_timeout, secure)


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


def _up_detached(spec: RunSpec, port: int, ready_timeout: float, secure: bool) -> None:
    try:
        s = ln.start_detached(spec, port, ready_timeout, secure)
    except ln.LauncherError as exc:
        raise _fail(str(exc)) from None
    out.print(f"team {s.team!r} is up: plant + {len(s.robots)} robots on {s.endpoint} "
              f"(supervisor pid {s.supervisor_pid}, logs {s.log_dir})", highlight=False)
    out.print(_hints(s.team), highlight=False)


def _up_attached(spec: RunSpec, port: int, ready_timeout: float, secure: bool) -> None:
    restore = ln.install_stop_signals()
    code = 0
    try:
        try:
            handle = ln.start_team(spec, port=port, secure=secure)
        except ln.LauncherError as exc:
            raise _fail(str(exc)) from None
        with handle:
            st.write_state(ln.state_of(handle, detached=False))  # `down` finds every pid
            try:
                handle.wait_ready(ready_timeout)
            except ln.NotReadyError as exc:
                raise _fail(str(exc)) from None
            monitor = TeamMonitor(handle.transport, spec.team, spec.scenario.ids,
                                  spec.scenario.dt)
            handle.start()
            monitor.note(f"team {spec.team!r} started: plant + {len(spec.scenario.ids)} "
                         f"robots on {handle.endpoint}, speed x{spec.speed:g}")
            try:
                code = _follow(handle, monitor)
            finally:
                monitor.close()
    except KeyboardInterrupt:
        pass
    finally:
        _remove_own_state(spec.team)
        restore()
    if code:
        raise typer.Exit(code=code)


def _remove_own_state(team: str) -> None:
    with contextlib.suppress(OSError, ValueError):
        raw = json.loads(st.state_path(team).read_text())
        if raw.get("supervisor_pid") == os.getpid():
            st.remove_state(team)


def _follow(handle: ln.TeamHandle, monitor: TeamMonitor) -> int:
    """Show the team until Ctrl-C (KeyboardInterrupt) or until every process has exited."""
    hint = "Ctrl-C stops every process.   " + _hints(handle.team)
    if sys.stdout.isatty():
        with Live(render(monitor.snapshot(), hint=hint), console=out, refresh_per_second=4,
                  screen=False) as live:
            while handle.running():
                for ex in handle.exited():
                    monitor.note(ex.describe())
                if handle.restart_if_plant_back():
                    monitor.note("a plant is back: the team starts again")
                monitor.wait(0.25)
                live.update(render(monitor.snapshot(), hint=hint))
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
) -> None:
    """(internal) The supervisor of a detached team."""
    raise typer.Exit(code=ln.serve_main(spec, port, ready_timeout, secure))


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
        help="bias, onset, ramp, stop, stuck, gain, intermittent, sensor_bias")] = None,
    params: Annotated[list[str] | None, typer.Argument(
        help="the kind's parameters as key=value, e.g. value=0.1,0 (also until=, for=)")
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
) -> None:
    """Inject a fault on a robot of the running team (the plant acknowledges it)."""
    state = _state(team)
    if robot not in state.robots:
        raise _fail(f"robot {robot}: team {team!r} has robots {state.robots[0]}.."
                    f"{state.robots[-1]}", 2)
    if not clear and kind is None:
        raise _fail("give a fault KIND (e.g. `fdir inject 3 stop`) or --clear", 2)
    spec = _spec(state)
    dim, dt = spec.scenario.dim, spec.scenario.dt
    pairs: dict[str, str] = {}
    for p in params or ():
        if "=" not in p:
            raise _fail(f"parameter {p!r}: expected key=value, e.g. value=0.1,0", 2)
        k, v = p.split("=", 1)
        pairs[k.strip()] = v.strip()
    fault: dict[str, Any] = {}
    transport = _connect(state)
    try:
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


# ---- status / net --------------------------------------------------------------------------


def _observe(state: st.TeamState, transport: ZenohTransport, timeout: float
             ) -> tuple[Snapshot, list[str]]:
    """A snapshot once every live robot has sent a Status (or ``timeout`` passed), and the
    liveliness keys alive now."""
    spec = _spec(state)
    # The liveliness get first: issued right after declaring subscribers on the same fresh
    # client session, zenoh 1.10 answers it with no tokens at all.
    alive = transport.alive(keys.alive_all(state.team), timeout=min(timeout, 2.0))
    monitor = TeamMonitor(transport, state.team, state.robots, spec.scenario.dt)
    try:
        robots = {keys.robot_id(k) for k in alive if "/alive/robot/" in k}

        def complete(s: Snapshot) -> bool:
            return all(s.robots[i].status is not None for i in robots if i in s.robots)

        monitor.wait_for(complete, timeout + 2.0 / spec.status_hz)
        return monitor.snapshot(), alive
    finally:
        monitor.close()


@app.command("status")
def status(
    team: TeamOpt = "default",
    json_out: JsonOpt = False,
    timeout: Annotated[float, typer.Option("--timeout", min=0.1)] = 3.0,
    watch: Annotated[bool, typer.Option("--watch", help="the live view until Ctrl-C")] = False,
) -> None:
    """Each process of the team alive or not, members, isolations, link counters."""
    state = _state(team, json_out)
    transport = _connect(state)
    if watch:
        try:
            _watch(state, transport)
        finally:
            transport.close()
        return
    try:
        snap, alive = _observe(state, transport, timeout)
    finally:
        transport.close()
    procs = {"plant": keys.alive(team, "plant", 0) in alive}
    procs |= {f"robot {i}": keys.alive(team, "robot", i) in alive for i in state.robots}
    all_up = all(procs.values())
    if json_out:
        doc = snap.to_json() | {
            "endpoint": state.endpoint, "supervisor_pid": state.supervisor_pid,
            "detached": state.detached, "processes": procs,
            "pids": {c.name: c.pid for c in state.children}, "all_alive": all_up,
            "exits": state.exits,
        }
        sys.stdout.write(json.dumps(doc) + "\n")
    else:
        down = [n + (f" (exit code {state.exits[n]})" if n in state.exits else "")
                for n, a in procs.items() if not a]
        out.print(f"team {team!r} on {state.endpoint}, supervisor pid {state.supervisor_pid}"
                  f" ({'detached' if state.detached else 'attached'}): "
                  f"{sum(procs.values())}/{len(procs)} processes alive"
                  + (f"; DOWN: {', '.join(down)}" if down else ""), highlight=False)
        out.print(robots_table(snap))
        out.print(links_table(snap))
    if not all_up:
        raise typer.Exit(code=3)


def _watch(state: st.TeamState, transport: ZenohTransport) -> None:
    spec = _spec(state)
    monitor = TeamMonitor(transport, state.team, state.robots, spec.scenario.dt)
    hint = "Ctrl-C leaves the view (the team keeps running).   " + _hints(state.team)
    restore = ln.install_stop_signals()
    try:
        if sys.stdout.isatty():
            with Live(render(monitor.snapshot(), hint=hint), console=out,
                      refresh_per_second=4) as live:
                while True:
                    monitor.wait(0.25)
                    live.update(render(monitor.snapshot(), hint=hint))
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


def _settings_table(state: st.TeamState) -> Table:
    net = state.network
    t = Table(title="link settings (as set by up --net / fdir net)", title_justify="left")
    t.add_column("links")
    t.add_column("settings")
    t.add_row("default", _settings_text(net.default.model_dump(exclude_defaults=True)))
    base = net.default.model_dump()
    for o in net.links:
        # Only what differs from the default (a spec read back from JSON names every field).
        t.add_row(o.link, _settings_text({k: v for k, v in o.changes.items()
                                          if v != base.get(k)}))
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
) -> None:
    """Change the link emulation of the running team (every robot applies it), or --show."""
    if not specs and not show:
        raise _fail("give a net SPEC (e.g. `fdir net delay=50ms,loss=10%`) or --show", 2)
    try:
        commands = [NetCommand.from_spec(s, stamp=time.time()) for s in specs or ()]
    except (NetSpecError, ValueError) as exc:
        raise _fail(str(exc), 2) from None
    state = _state(team, json_out)
    topo = _spec(state).scenario.topology()
    try:
        for c in commands:
            check_selectors(c.links or (), topo.ids, topo.edges)
        config = combine(state.network, specs or ())
    except NetSpecError as exc:
        raise _fail(f"team {team!r}: {exc}", 2) from None
    transport = _connect(state)
    try:
        if commands:
            key = keys.net_cmd(team)
            if not transport.wait_matching(key, timeout):
                raise _fail(f"team {team!r}: no robot listens on {key} (within {timeout:g} s)")
            for c in commands:
                transport.publish(key, c)
            state = state.model_copy(update={"network": config})
            st.write_state(state)
            if not show and not json_out:
                out.print(f"team {team!r}: sent {len(commands)} net command(s): "
                          f"{'  '.join(specs or ())}", highlight=False)
        if show:
            snap, _alive = _observe(state, transport, timeout)
            if json_out:
                sys.stdout.write(json.dumps({
                    "team": team, "links": snap.link_counters(),
                    "settings": state.network.model_dump(mode="json"),
                    "fields": list(LINK_FIELDS)}) + "\n")
            else:
                out.print(_settings_table(state))
                out.print(links_table(snap, limit=10_000))
    finally:
        transport.close()


# ---- down ----------------------------------------------------------------------------------


def _end_survivors(team: str, procs: list[tuple[str, int]]) -> None:
    """End processes of a team whose supervisor is gone (SIGTERM, then SIGKILL)."""
    gone = ln.end_processes([pid for _name, pid in procs])
    st.remove_state(team)
    left = [(n, p) for n, p in procs if p not in gone]
    if left:
        raise _fail(f"team {team!r}: still running after SIGKILL: {st.describe(left)}")
    out.print(f"team {team!r}: its supervisor was gone; ended {st.describe(procs)}",
              highlight=False)


@app.command("down")
def down(
    team: TeamOpt = "default",
    timeout: Annotated[float, typer.Option("--timeout", min=1)] = 20.0,
) -> None:
    """Stop the team: every process, nothing left behind; removes its state file."""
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
    if left:
        raise _fail(f"team {team!r}: still running after SIGKILL: {', '.join(left)}")
    extra = f" ({', '.join(killed)} had to be killed)" if killed else ""
    out.print(f"team {team!r} stopped: {n} processes, none left{extra}", highlight=False)
