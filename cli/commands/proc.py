"""`fdir agent` and `fdir plant`: one process of a team (the launcher starts them; start them
by hand to spread a team over several machines, each connecting to a Zenoh router)."""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from fdir.agents.topology import TopologyKind
from fdir.cli.procs.lease import MARGIN_S, MIN_LEASE_S, session_lease
from fdir.cli.procs.runspec import Mode, RunSpec
from fdir.cli.scenario.model import ScenarioError, load_scenario
from fdir.cli.scenario.overrides import apply_overrides
from fdir.netem.zconfig import Mode as ZMode
from fdir.netem.zconfig import ZenohSettings

if TYPE_CHECKING:
    from fdir.netem.zenoh_transport import ZenohTransport

app = typer.Typer(help="One process of a team, started by hand.")

SpecOpt = Annotated[
    Path | None, typer.Option("--spec", help="RunSpec JSON written by the launcher")
]
ScenarioOpt = Annotated[
    Path | None, typer.Option("--scenario", help="scenario TOML (without --spec)")
]
TeamOpt = Annotated[str, typer.Option("--team", help="team name (Zenoh key prefix fdir/<team>)")]
ConnectOpt = Annotated[
    list[str] | None,
    typer.Option("--connect", help="Zenoh router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)"),
]
ModeOpt = Annotated[Mode, typer.Option("--mode", help="how the team keeps time")]
SpeedOpt = Annotated[
    float, typer.Option("--speed", min=0.001, help="realtime: simulated s per wall s")
]
SeedOpt = Annotated[int | None, typer.Option("--seed", help="seed (default: the scenario's)")]
RobotsOpt = Annotated[int | None, typer.Option("--robots", min=3, help="team size N")]
TopoOpt = Annotated[TopologyKind | None, typer.Option("--topology", help="communication graph")]
ZConfOpt = Annotated[Path | None, typer.Option("--zenoh-config", help="zenoh JSON5 config file")]
RemoteOpt = Annotated[bool, typer.Option("--allow-remote", help="allow non-loopback endpoints")]
ForeverOpt = Annotated[bool, typer.Option("--until-stopped", help="realtime: run until stopped")]
CredsOpt = Annotated[Path | None, typer.Option(
    "--credentials", help="this process's credentials file (a secure team: fdir router --secure)")]
TlsOpt = Annotated[bool, typer.Option(
    "--tls", help="with --credentials: connect over mutual TLS (tls/HOST:PORT endpoints) with "
    "the certificate named in the credentials file (fdir router --secure --tls)")]


#: How long ``fdir router --connect`` waits to see the other router before it warns.
JOIN_WAIT_S = 5.0


def _usage(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code=2)


def _with_credentials(rs: RunSpec, path: Path | None, tls: bool = False) -> RunSpec:
    """The spec with this process's zenoh user and password (a --secure team), and with
    ``tls`` its certificate; a TLS team's endpoints must all be ``tls/``, so no link goes
    out in the clear by mistake."""
    if path is None:
        if tls:
            raise _usage("--tls needs --credentials FILE (the certificate is named there)")
        return rs
    from fdir.cli.launch.secure import client_extra

    try:
        extra = client_extra(path, tls, rs.zenoh.connect)
    except ValueError as exc:
        raise _usage(str(exc)) from None
    zs = rs.zenoh.model_copy(update={"extra": {**rs.zenoh.extra, **extra}})
    return rs.model_copy(update={"zenoh": zs})
LeaseOpt = Annotated[float | None, typer.Option(
    "--lease", min=MIN_LEASE_S, max=3600,
    help="seconds within which the team has excluded this host once it goes silent (its "
         f"cable pulled): zenoh's session lease is set {MARGIN_S:g} s shorter, so that its "
         "router's drop and each teammate's confirmation fit in; without it, zenoh's 10 s "
         "session lease applies, and the exclusion comes about 0.3 s after it")]
RouterLeaseOpt = Annotated[float | None, typer.Option(
    "--lease", min=0.1, max=3600,
    help="seconds of silence after which this router's links count as down at the other "
         "end (zenoh's session lease, 10 s by default; a host's own --lease decides when "
         "this router drops it)")]


def _spec(
    *,
    spec: Path | None,
    scenario: Path | None,
    team: str,
    connect: list[str] | None,
    mode: Mode,
    speed: float,
    seed: int | None,
    robots: int | None,
    topology: TopologyKind | None,
    zenoh_config: Path | None,
    allow_remote: bool,
    until_stopped: bool,
    lease: float | None,
) -> RunSpec:
    if spec is not None:
        try:
            return RunSpec.read(spec)
        except (OSError, ValueError) as exc:
            typer.echo(f"error: cannot read run spec {spec}: {exc}", err=True)
            raise typer.Exit(code=2) from None
    if scenario is None:
        typer.echo("error: give --spec FILE or --scenario FILE", err=True)
        raise typer.Exit(code=2)
    try:
        sc = apply_overrides(load_scenario(scenario), robots=robots, topology=topology, seed=seed)
        zs = ZenohSettings(
            mode=ZMode.CLIENT if connect else ZMode.PEER,
            connect=tuple(connect or ()),
            config_file=zenoh_config,
            allow_remote=allow_remote,
            lease=None if lease is None else session_lease(lease),
        )
    except (ScenarioError, ValueError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(code=2) from None
    return RunSpec(
        autostart=True,
        scenario=sc,
        team=team,
        mode=mode,
        speed=speed,
        seed=sc.seed,
        zenoh=zs,
        until_stopped=until_stopped,
    )  # thresholds (perhaps a calibration) once the credentials are checked


def _reaching(rs: RunSpec, run: Callable[[], int]) -> int:
    """``run()``, with a session that cannot be opened (no router listening at the
    address yet, a refused certificate) said in one line and exit code 1, not a traceback."""
    from fdir.netem.errors import TransportError

    try:
        return run()
    except TransportError as exc:
        where = ", ".join(rs.zenoh.connect) or "its peers"
        why = str(exc).split("  at /")[0].rstrip(".!")  # not zenoh's source location
        typer.echo(f"error: cannot join team {rs.team!r} through {where}: {why} (is the "
                   "router running and listening there? start it first: fdir router "
                   "--listen ENDPOINT)", err=True)
        return 1


def _logging() -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")


@app.command("agent")
def agent(
    robot: Annotated[int, typer.Option("--id", min=1, help="this robot's id (1..N)")],
    spec: SpecOpt = None,
    scenario: ScenarioOpt = None,
    team: TeamOpt = "default",
    connect: ConnectOpt = None,
    mode: ModeOpt = Mode.REALTIME,
    speed: SpeedOpt = 1.0,
    seed: SeedOpt = None,
    robots: RobotsOpt = None,
    topology: TopoOpt = None,
    zenoh_config: ZConfOpt = None,
    allow_remote: RemoteOpt = False,
    until_stopped: ForeverOpt = False,
    credentials: CredsOpt = None,
    tls: TlsOpt = False,
    lease: LeaseOpt = None,
) -> None:
    """Run one robot (its brain in an asyncio loop) until the run ends or it is stopped.
    Started while its team runs (after its old process died), it joins the running team.
    Exit code 3: its link was down or its process was restarted, the team excluded it
    meanwhile and refused it back (the scenario's rejoin rule). Exit code 4: a lockstep
    robot lost the plant mid-run (its link was down, or the plant stopped)."""
    options = dict(locals())
    del options["robot"], options["credentials"], options["tls"]
    rs = _with_credentials(_spec(**options), credentials, tls).with_thresholds()
    _logging()
    from fdir.cli.procs.agent import main

    try:
        code = _reaching(rs, lambda: main(rs, robot))
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(code=2) from None
    raise typer.Exit(code=code)


@app.command("plant")
def plant(
    spec: SpecOpt = None,
    scenario: ScenarioOpt = None,
    team: TeamOpt = "default",
    connect: ConnectOpt = None,
    mode: ModeOpt = Mode.REALTIME,
    speed: SpeedOpt = 1.0,
    seed: SeedOpt = None,
    robots: RobotsOpt = None,
    topology: TopoOpt = None,
    zenoh_config: ZConfOpt = None,
    allow_remote: RemoteOpt = False,
    until_stopped: ForeverOpt = False,
    credentials: CredsOpt = None,
    tls: TlsOpt = False,
    lease: LeaseOpt = None,
) -> None:
    """Run the plant (dynamics, measurement noise, faults) until the run ends or it is stopped."""
    options = dict(locals())
    del options["credentials"], options["tls"]
    rs = _with_credentials(_spec(**options), credentials, tls).with_thresholds()
    _logging()
    from fdir.cli.procs.plant import main

    raise typer.Exit(code=_reaching(rs, lambda: main(rs)))


@app.command("router")
def router(
    listen: Annotated[
        list[str] | None,
        typer.Option("--listen", help="endpoint to listen on (repeatable), e.g. tcp/0.0.0.0:7447"),
    ] = None,
    allow_remote: RemoteOpt = False,
    zenoh_config: ZConfOpt = None,
    secure: Annotated[bool, typer.Option(
        "--secure", help="authenticate every process and apply the team's access control")
    ] = False,
    credentials: Annotated[Path | None, typer.Option(
        "--credentials", help="--secure: the team's credentials directory (created with "
        "--team and --robots when it does not exist yet)")] = None,
    team: Annotated[str | None, typer.Option("--team", help="--secure: the team's name")] = None,
    robots: Annotated[int | None, typer.Option("--robots", min=1, help="--secure: team size")
                      ] = None,
    connect: Annotated[list[str] | None, typer.Option(
        "--connect", help="another router to join (repeatable): a team over two sites")] = None,
    lease: RouterLeaseOpt = None,
    tls: Annotated[bool, typer.Option(
        "--tls", help="with --secure: listen on tls/ only (default tls/127.0.0.1:7447) and "
        "require a certificate of the team's CA from every process (mutual TLS); the "
        "certificates are made with the credentials")] = False,
    tls_name: Annotated[list[str] | None, typer.Option(
        "--tls-name", help="--tls: a host name or address the other machines reach this "
        "router by, for its certificate (repeatable; loopback, this host's name and the "
        "--listen hosts are always in it)")] = None,
) -> None:
    """Run a Zenoh router (embedded, no other binary) for processes on several machines."""
    from fdir.netem.errors import TransportError, ZenohConfigError
    from fdir.netem.zenoh_transport import ZenohTransport

    if (tls or tls_name) and not secure:
        raise _usage("--tls is an option of --secure (the certificates are among the "
                     "team's credentials)")
    if tls_name and not tls:
        raise _usage("--tls-name is for --tls")
    listen = list(listen or (f"{'tls' if tls else 'tcp'}/127.0.0.1:7447",))
    if tls:
        plain = [e for e in listen if not e.startswith("tls/")]
        if plain:
            raise _usage(f"--tls: every --listen endpoint must be tls/ (a {plain[0]} beside "
                         "it would let processes in without a certificate)")
    if secure and connect and not tls:
        raise _usage("--secure with --connect (a router joining another) needs --tls: the "
                     "access control of the router joined can tell this router's link from "
                     "a client's only by its certificate")
    extra: dict[str, object] = {}
    if secure:
        extra = _secure_router(credentials, team, robots, tls, listen, tls_name or (),
                               joining=bool(connect))
    elif credentials is not None:
        typer.echo("error: --credentials is for --secure", err=True)
        raise typer.Exit(code=2)
    try:
        zs = ZenohSettings(
            mode=ZMode.ROUTER, listen=tuple(listen),
            connect=tuple(connect or ()), config_file=zenoh_config,
            allow_remote=allow_remote, lease=lease, extra=extra,
        )
        transport = ZenohTransport.open(zs, name="router")
    except (ValueError, ZenohConfigError, TransportError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(code=1) from None
    _serve_router(transport, zs, secure)


def _secure_router(credentials: Path | None, team: str | None, robots: int | None, tls: bool,
                   listen: list[str], tls_name: Sequence[str], *, joining: bool
                   ) -> dict[str, object]:
    """``fdir router --secure``: the team's credentials in ``credentials`` (made there the
    first time, from --team and --robots; with --tls, their certificates too), said when
    new, and the zenoh settings they give the router (users, access control, TLS). A
    mistake in the options or the directory: exit code 2."""
    from fdir.cli.launch.secure import TeamCredentials

    if credentials is None:
        typer.echo("error: --secure needs --credentials DIR", err=True)
        raise typer.Exit(code=2)
    fresh = False
    try:
        if (credentials / "team.json").is_file():
            tc = TeamCredentials.open(credentials)
            if team is not None and team != tc.team:
                typer.echo(f"error: {credentials} holds the credentials of team "
                           f"{tc.team!r}, not {team!r}", err=True)
                raise typer.Exit(code=2)
        else:
            if team is None or robots is None:
                typer.echo(f"error: {credentials} holds no credentials yet: give --team "
                           "and --robots to create them", err=True)
                raise typer.Exit(code=2)
            tc = TeamCredentials.create(team, range(1, robots + 1), credentials, tls=tls)
            fresh = True
        if tls and not tc.tls:
            tc = tc.with_tls()
            fresh = True
        elif tc.tls and not tls:
            raise ValueError(f"{credentials} holds the TLS certificates of team "
                             f"{tc.team!r}: give --tls (its processes connect with --tls)")
        if fresh:
            what = "credentials and TLS certificates" if tc.tls else "credentials"
            typer.echo(f"{what} for team {tc.team!r} written to {tc.directory}: give each "
                       "process only its own files (--credentials is the .json):")
            for user in tc.users:
                typer.echo(f"  {user:>10}: {' '.join(str(p) for p in tc.files_of(user))}")
        extra = tc.router_extra(listen, tls_name, joining=joining)
        if tc.tls:
            from fdir.cli.launch.tls import router_names

            typer.echo("TLS: the router's certificate is for "
                       f"{', '.join(router_names(listen, tls_name))}; processes on "
                       "other machines connect by one of those (else add --tls-name); a "
                       "second router of the team (--connect) needs a copy of "
                       f"{tc.directory}")
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(code=2) from None
    return extra


def _serve_router(transport: ZenohTransport, zs: ZenohSettings, secure: bool) -> None:
    """Run the router until SIGINT or SIGTERM, and with --connect say whether it joined the
    router it was given (zenoh retries a refused or unreachable one silently)."""
    import signal
    import threading

    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    joined = f", joining {', '.join(zs.connect)}" if zs.connect else ""
    typer.echo(f"zenoh router listening on {', '.join(zs.listen)}{joined}; Ctrl-C stops it",
               )
    try:
        if zs.connect:
            # Say whether it did join: zenoh retries a refused or unreachable router
            # silently, and two sites apart look like one that is merely quiet.
            def joined_any() -> bool:
                return bool(transport.links(routers_only=True))

            waited = 0.0
            while not joined_any() and waited < JOIN_WAIT_S and not done.is_set():
                done.wait(0.1)  # the pace of the check, not a readiness signal
                waited += 0.1
            if joined_any():
                typer.echo(f"joined the team's router at {', '.join(zs.connect)}")
            elif not done.is_set():
                hint = (" (--secure: does that router's directory hold this router's password? "
                        "copy the directory after the first router's first start)"
                        if secure else "")
                typer.echo(f"warning: not joined to {', '.join(zs.connect)} after "
                           f"{JOIN_WAIT_S:g} s{hint}; zenoh keeps trying", err=True)
        done.wait()
    finally:
        transport.close()
