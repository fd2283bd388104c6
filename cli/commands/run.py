"""`fdir run` and `fdir calibrate`: headless runs of a scenario file."""

from __future__ import annotations

import contextlib
import json
import math
import re
import sys
import tempfile
import warnings
from collections.abc import Callable, Iterator
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any, NoReturn

import typer
from fdir.agents.brain import Thresholds
from fdir.agents.params import CalibratedThresholds
from fdir.agents.topology import TopologyKind
from fdir.cli.engine.inprocess import run_inprocess
from fdir.cli.engine.result import RunResult
from fdir.cli.engine.trace import RunTrace
from fdir.cli.launch.distributed import DistributedRunError, run_distributed
from fdir.cli.launch.launcher import LauncherError, needs_calibration
from fdir.cli.procs.runspec import Mode, after_tables
from fdir.cli.scenario.build import threshold_floor
from fdir.cli.scenario.model import Scenario, ScenarioError, link_overloads, load_scenario
from fdir.cli.scenario.overrides import apply_overrides
from fdir.cli.study.calibrate import (
    CHECK_TOLERANCE,
    CalibrationCheck,
    CalibrationCheckError,
    CalibrationProgress,
    after_runs,
    calibrate,
    check_calibration,
    fingerprint,
    resolve_thresholds,
)
from fdir.cli.study.summary import render, summarise
from fdir.netem.load import LinkLoadWarning
from fdir.netem.zconfig import free_port
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

app = typer.Typer(help="Headless runs and calibration.")


class RunMode(StrEnum):
    INPROCESS = "inprocess"
    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


err = Console(stderr=True, soft_wrap=True)

ScenarioArg = Annotated[
    Path, typer.Argument(help="scenario TOML file, e.g. scenarios/paper_experiment.toml")
]
SeedOpt = Annotated[
    int | None, typer.Option("--seed", help="seed of the run (default: the file's)")
]
RobotsOpt = Annotated[int | None, typer.Option("--robots", min=3, help="team size N")]
TopoOpt = Annotated[TopologyKind | None, typer.Option("--topology", help="communication graph")]
DimOpt = Annotated[int | None, typer.Option("--dim", min=1, max=6, help="state dimension n")]
def finite_at_least(low: float, what: str) -> Callable[[float | None], float | None]:
    """An option's check that names the value given: finite, and at least ``low``."""

    def check(value: float | None) -> float | None:
        if value is not None and not (math.isfinite(value) and value >= low):
            raise typer.BadParameter(f"{value:g}: {what} must be a finite number, at least "
                                     f"{low:g}")
        return value

    return check


def tcp_port(value: int | None) -> int | None:
    """An option's check that names the port given: 1 to 65535."""
    if value is not None and not 1 <= value <= 65535:
        raise typer.BadParameter(f"{value}: a TCP port is 1 to 65535")
    return value


DurOpt = Annotated[float | None, typer.Option(
    "--duration", callback=finite_at_least(0.01, "the simulated seconds"),
    help="simulated seconds")]
ClearOpt = Annotated[bool, typer.Option("--clear-faults", help="drop the file's faults first")]
FaultOpt = Annotated[
    list[str] | None,
    typer.Option("--fault", help="ROBOT:KIND@T[:key=value...], e.g. 5:stop@60 (repeatable)"),
]
NetOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--net",
        help="link emulation, e.g. delay=50ms,jitter=10ms,loss=10% (all links) or 1-2:down (repeatable)",
    ),
]
class ResizePolicy(StrEnum):
    PAPER = "paper"
    IMMEDIATE = "immediate"
    AGREEMENT = "agreement"


ResizeOpt = Annotated[
    ResizePolicy | None,
    typer.Option("--resize", help="resize policy (default: the file's \\[detection] resize)"),
]
HealOpt = Annotated[
    bool | None,
    typer.Option("--heal/--no-heal", help="neighbours of a removed robot connect to each other"),
]
class RejoinRule(StrEnum):
    REFUSE = "refuse"
    REJOIN = "rejoin"


RejoinOpt = Annotated[
    RejoinRule | None,
    typer.Option("--rejoin", help="a robot excluded for a communication fault that comes back "
                 "is refused or rejoins (default: the scenario file's team.rejoin)"),
]
JsonOpt = Annotated[
    bool, typer.Option("--json", help="print one JSON object on stdout, nothing else")
]


def _load(
    path: Path,
    seed: int | None = None,
    robots: int | None = None,
    topology: TopologyKind | None = None,
    dim: int | None = None,
    duration: float | None = None,
    clear_faults: bool = False,
    faults: list[str] | None = None,
    net: list[str] | None = None,
    resize: ResizePolicy | None = None,
    heal: bool | None = None,
    rejoin: RejoinRule | None = None,
) -> Scenario:
    try:
        with warnings.catch_warnings():  # said below, of the scenario as it will run
            warnings.simplefilter("ignore", LinkLoadWarning)
            sc = load_scenario(path)
        sc = apply_overrides(
            sc,
            robots=robots,
            topology=topology,
            dim=dim,
            duration=duration,
            seed=seed,
            clear_faults=clear_faults,
            faults=faults or (),
            net=net or (),
            resize=None if resize is None else resize.value,
            heal=heal,
            rejoin=None if rejoin is None else rejoin.value,
        )
    except ScenarioError as exc:
        err.print(f"[red]error:[/red] {exc}", markup=True, highlight=False)
        raise typer.Exit(code=2) from None
    warn_overloads(sc)
    return sc


def warn_overloads(sc: Scenario) -> None:
    """Say, before a run, which links cannot carry the team's y_hat traffic (both rates)."""
    for line in link_overloads(sc):
        err.print(f"[yellow]warning:[/yellow] {line}", markup=True, highlight=False)


def _progress_wanted(json_out: bool) -> bool:
    return sys.stderr.isatty()


def _say(line: str) -> None:
    err.print(line, highlight=False)


def _cal_runs(sc: Scenario) -> int:
    th = sc.thresholds
    if not isinstance(th, CalibratedThresholds):
        return 0
    # With after_resize = "calibrate", each seed's run is also continued without each robot
    # in turn (and then without each second one...): those continuations count too.
    return th.seeds * (1 + after_runs(sc))


@app.command("run")
def run(
    scenario: ScenarioArg,
    seed: SeedOpt = None,
    robots: RobotsOpt = None,
    topology: TopoOpt = None,
    dim: DimOpt = None,
    duration: DurOpt = None,
    clear_faults: ClearOpt = False,
    fault: FaultOpt = None,
    net: NetOpt = None,
    resize: ResizeOpt = None,
    heal: HealOpt = None,
    rejoin: RejoinOpt = None,
    mode: Annotated[
        RunMode,
        typer.Option(
            "--mode",
            help="inprocess: one process; lockstep / realtime: one OS process per robot and the plant, over Zenoh",
        ),
    ] = RunMode.INPROCESS,
    speed: Annotated[float, typer.Option(
        "--speed", callback=finite_at_least(0.01, "the speed"),
        help="realtime: simulated seconds per wall second")] = 1.0,
    port: Annotated[int | None, typer.Option(
        "--port", callback=tcp_port,
        help="router port for lockstep/realtime (default: a free one)")] = None,
    json_out: JsonOpt = False,
    record: Annotated[
        Path | None,
        typer.Option("--record", help="record the run to this MCAP file (fdir score/replay/plot/report read it)"),
    ] = None,
    secure: Annotated[bool, typer.Option(
        "--secure", help="lockstep/realtime: credentials per process and access control "
        "(see fdir up --secure)")] = False,
    tls: Annotated[bool, typer.Option(
        "--tls", help="with --secure: over mutual TLS, a certificate per process (see fdir up "
        "--secure --tls)")] = False,
    reference: Annotated[bool, typer.Option(
        "--reference", help="inprocess: step each robot's Brain on its own (the reference "
        "path) instead of the whole team as one batch; the same run, bit for bit, slower")] = False,
) -> None:
    """Run a scenario headless and print what the team decided and how well it did."""
    sc = _load(scenario, seed, robots, topology, dim, duration, clear_faults, fault, net,
               resize, heal, rejoin)
    _check_security(mode, secure, tls)
    if reference and mode is not RunMode.INPROCESS:
        err.print("[red]error:[/red] --reference is for --mode inprocess: the robot processes "
                  "of lockstep and realtime runs always step each robot's own Brain",
                  markup=True, highlight=False)
        raise typer.Exit(code=2)
    with _parts_dir(record, mode) as parts:
        try:
            with _progress_bar(_progress_wanted(json_out)) as bar:
                thresholds, cal_s = _thresholds(sc, bar)
                res, trace = _simulate(sc, thresholds, bar, mode, speed, port, parts,
                                       record is not None, secure, tls, reference)
        except ScenarioError as exc:
            err.print(f"[red]error:[/red] {exc}", markup=True, highlight=False)
            raise typer.Exit(code=2) from None
        except (DistributedRunError, LauncherError) as exc:
            _failed(exc, sc, mode, json_out)
        summary = summarise(sc, res, mode=mode.value)
        # wall_s and rtf are the run's; the thresholds' calibration before it is stated apart.
        summary["calibration_s"] = round(cal_s, 3)
        if record is not None:
            _write_recording(record, sc, res, trace, thresholds, parts, mode, summary)
    _say_summary(summary, json_out)


def _check_security(mode: RunMode, secure: bool, tls: bool) -> None:
    """--secure is for runs over zenoh, --tls an option of it (exit 2 otherwise)."""
    if secure and mode is RunMode.INPROCESS:
        err.print("[red]error:[/red] --secure is for --mode lockstep or realtime (processes "
                  "over zenoh); an in-process run has no network to secure",
                  markup=True, highlight=False)
        raise typer.Exit(code=2)
    if tls and not secure:
        err.print("[red]error:[/red] --tls is an option of --secure: give both",
                  markup=True, highlight=False)
        raise typer.Exit(code=2)


@contextlib.contextmanager
def _parts_dir(record: Path | None, mode: RunMode) -> Iterator[Path | None]:
    """Where the processes of a recorded lockstep/realtime run save their parts (removed
    at the end, whatever happens); None when there are no parts to gather."""
    if record is None or mode is RunMode.INPROCESS:
        yield None
        return
    with tempfile.TemporaryDirectory(prefix="fdir-record-") as d:
        yield Path(d)


def _progress_bar(show: bool) -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(),
                    TextColumn("{task.fields[info]}"), TimeElapsedColumn(), console=err,
                    disable=not show, transient=True)


def _thresholds(sc: Scenario, bar: Progress) -> tuple[dict[int, Thresholds], float]:
    """The run's thresholds, calibrating first if this team shape needs it (a bar on a
    terminal, one line per calibration run otherwise); and the seconds that took."""
    show = not bar.disable
    cal_task = bar.add_task("calibrating", total=None, info="", visible=False)
    cal = CalibrationProgress(None if show else _say)

    def cal_progress(done: int, total: int) -> None:
        cal(done, total)
        bar.update(cal_task, visible=True, total=total, completed=done,
                   info=f"{done}/{total} fault-free runs")

    if not show and needs_calibration(sc):
        _say(f"calibrating thresholds for this scenario shape (new network or team; "
             f"{_cal_runs(sc)} fault-free runs) ...")
    cal.start()
    thresholds = resolve_thresholds(sc, cal_progress)
    bar.update(cal_task, visible=False)
    return thresholds, cal.seconds


def _simulate(sc: Scenario, thresholds: dict[int, Thresholds], bar: Progress, mode: RunMode,
              speed: float, port: int | None, parts: Path | None, record: bool, secure: bool,
              tls: bool, reference: bool = False) -> tuple[RunResult, RunTrace | None]:
    """The run itself: in this process (with its trace when recorded), or one OS process
    per robot and the plant (their parts in ``parts`` when recorded)."""
    task = bar.add_task("simulating", total=sc.duration, info="")

    def progress(t: float) -> None:
        bar.update(task, completed=t, info=f"t = {t:6.1f} s")

    if mode is RunMode.INPROCESS:
        trace = RunTrace(sc.ids, sc.dim, sc.dt, round(sc.duration / sc.dt)) if record else None
        return run_inprocess(sc, thresholds, progress=progress, sink=trace,
                             reference=reference), trace
    ids = sc.ids
    table = tuple(tuple(thresholds[i].constant[k] for k in ids) for i in ids)
    res = run_distributed(
        sc, table, mode=Mode(mode.value), seed=sc.seed, speed=speed,
        port=port or free_port(), thresholds_source=next(iter(thresholds.values())).source,
        thresholds_after=after_tables(thresholds), progress=progress, record_dir=parts,
        secure=secure, tls=tls)
    return res, None


def _failed(exc: DistributedRunError | LauncherError, sc: Scenario, mode: RunMode,
            json_out: bool) -> NoReturn:
    """A run that could not be done: the reason on stderr (what broke it, where its logs
    are), with --json one object a script can read, and exit code 1."""
    err.print(f"[red]error:[/red] {exc}", markup=True, highlight=False)
    if json_out:  # a script reads stdout: the run failed, and which process broke it
        failed = exc.processes if isinstance(exc, DistributedRunError) else []
        sys.stdout.write(json.dumps({"scenario": sc.name, "mode": mode.value,
                                     "outcome": "failed", "exit_code": 1,
                                     "error": str(exc), "failed_processes": failed}) + "\n")
    raise typer.Exit(code=1) from None


def _write_recording(path: Path, sc: Scenario, res: RunResult, trace: RunTrace | None,
                     thresholds: dict[int, Thresholds], parts: Path | None, mode: RunMode,
                     summary: dict[str, Any]) -> None:
    """``--record``: the run's MCAP file, from the in-process trace or the processes' parts
    (exit 1 when it cannot be written; a warning when it is incomplete)."""
    from fdir.cli.record.parts import from_parts
    from fdir.cli.record.recording import RecordingError, from_inprocess, write_mcap

    try:
        if trace is not None:
            rec = from_inprocess(sc, res, trace, thresholds)
        else:
            assert parts is not None
            rec = from_parts(sc, res, parts, thresholds, mode.value)
        rec.summary = summary
        write_mcap(path, rec)
    except (OSError, RecordingError) as exc:
        err.print(f"[red]error:[/red] cannot write the recording {path}: {exc}",
                  markup=True, highlight=False)
        raise typer.Exit(code=1) from None
    if not rec.complete:
        err.print(f"[yellow]warning:[/yellow] the recording is incomplete: "
                  f"{'; '.join(rec.notes)}", markup=True, highlight=False)


def _say_summary(summary: dict[str, Any], json_out: bool) -> None:
    """The summary (JSON or text), a warning when the machine did not keep up, and the
    exit code: 3, the healthy robots disagree on the members; 4, they agree but the run
    was not clean (false alarm, missed isolation, cut graph...: see "problems")."""
    if summary.get("kept_up") is False:
        err.print(
            "[yellow]warning:[/yellow] the robots' ticks ran more than one step late (p99, see "
            "lateness_ms): they acted on stale data, so this machine did not keep up at this "
            "--speed and the results may not be meaningful; try a lower --speed or --mode lockstep",
            markup=True, highlight=False,
        )
    if json_out:
        sys.stdout.write(json.dumps(summary) + "\n")
    else:
        typer.echo(render(summary))
    if summary["exit_code"]:
        raise typer.Exit(code=summary["exit_code"])


@app.command("calibrate")
def calibrate_cmd(
    scenario: ScenarioArg,
    robots: RobotsOpt = None,
    topology: TopoOpt = None,
    dim: DimOpt = None,
    margin: Annotated[
        float | None,
        typer.Option("--margin", min=1.0, help="threshold = margin x largest residual"),
    ] = None,
    seeds: Annotated[
        int | None, typer.Option("--seeds", min=1, help="number of fault-free runs")
    ] = None,
    net: NetOpt = None,
    write: Annotated[
        bool, typer.Option("--write", help="write the values into the scenario file")
    ] = False,
    check: Annotated[
        bool,
        typer.Option(
            "--check",
            help="recalibrate and compare with the file's values: name every threshold that "
            "moved beyond --tolerance and exit 1 if any did (a stale fingerprint alone is fine)",
        ),
    ] = False,
    tolerance: Annotated[
        float,
        typer.Option("--tolerance", min=0.0, help="--check: relative change allowed (0.01 = 1 %)"),
    ] = CHECK_TOLERANCE,
    json_out: JsonOpt = False,
) -> None:
    """Calibrate thresholds from fault-free seeded runs of the scenario; print (and --write) them."""
    if check:
        given = [name for name, v in (("--robots", robots), ("--topology", topology),
                                      ("--dim", dim), ("--margin", margin), ("--seeds", seeds),
                                      ("--net", net)) if v]
        if write:
            given.append("--write")
        if given:
            err.print(f"[red]error:[/red] --check compares the file with the code as it is: "
                      f"it takes no {', '.join(given)}", markup=True, highlight=False)
            raise typer.Exit(code=2)
        _check(scenario, _load(scenario), tolerance, json_out)
        return
    sc = _load(scenario, robots=robots, topology=topology, dim=dim, net=net)
    th = sc.thresholds
    if not isinstance(th, CalibratedThresholds):
        th = CalibratedThresholds()
    update: dict[str, Any] = {}
    if margin is not None:
        update["margin"] = margin
    if seeds is not None:
        update["seeds"] = seeds
    sc = sc.model_copy(update={"thresholds": th.model_copy(update=update)})
    progress = CalibrationProgress(_say, "calibrating")
    progress.start()
    cal = calibrate(sc, progress)
    out = cal.to_json() | {"scenario": sc.name, "robots": list(sc.ids)}
    if json_out:
        sys.stdout.write(json.dumps(out) + "\n")
    else:
        typer.echo(
            f"calibrated thresholds for {sc.name}: margin {cal.margin:g} over "
            f"{len(cal.seeds)} fault-free runs (seeds {cal.seeds[0]}..{cal.seeds[-1]}, "
            f"{cal.duration:g} s each), fingerprint {cal.fingerprint}"
        )
        typer.echo("row i = robot i, column k = threshold about robot k (m):")
        ids = sc.ids
        typer.echo("      " + "".join(f"{k:>9d}" for k in ids))
        for i, row in zip(ids, cal.values, strict=True):
            typer.echo(f"  {i:3d} " + "".join(f"{v:9.4f}" for v in row))
        floor = threshold_floor(sc)
        if floor > 0:
            typer.echo(f"runs raise the thresholds about other robots to at least {floor:.4f} "
                       "(the local test's reach, [thresholds] floor; docs/scheme.md §9.3)")
    if write:
        _write_values(scenario, sc, cal.values, cal.margin, len(cal.seeds))
        if not json_out:
            typer.echo(f"written to {scenario} [thresholds]")


def _check(path: Path, sc: Scenario, tolerance: float, json_out: bool) -> None:
    def progress(n: int, total: int) -> None:
        if sys.stderr.isatty():
            err.print(f"  fault-free run {n}/{total}", highlight=False)

    try:
        res = check_calibration(sc, tolerance, progress)
    except CalibrationCheckError as exc:
        err.print(f"[red]error:[/red] {path}: {exc}", markup=True, highlight=False)
        raise typer.Exit(code=2) from None
    if json_out:
        sys.stdout.write(json.dumps(res.to_json() | {"scenario": sc.name, "file": str(path)})
                         + "\n")
    else:
        typer.echo(_check_text(path, res))
    if not res.ok:
        raise typer.Exit(code=1)


def _check_text(path: Path, res: CalibrationCheck) -> str:
    cal = res.calibration
    big = res.largest
    lines = [
        f"{path}: {len(res.changes)} thresholds beside a recalibration with this code "
        f"(margin {cal.margin:g}, {len(cal.seeds)} fault-free runs, seeds "
        f"{cal.seeds[0]}..{cal.seeds[-1]}, {cal.duration:g} s each)",
        f"fingerprint: file {res.file_fingerprint}, now {cal.fingerprint}"
        + ("" if res.fingerprint_current else
           " (stale: the scenario or the code it covers changed since --write)"),
        f"largest change {100 * big.change:+.4g} % (robot {big.robot} about robot {big.about}), "
        f"tolerance {100 * res.tolerance:g} %",
    ]
    if res.ok:
        lines.append("every threshold within tolerance: the file's values stand")
        if not res.fingerprint_current:
            lines.append(f"(`fdir calibrate {path} --write` refreshes the fingerprint; until "
                         "then a run recalibrates, or uses the cache, before it starts)")
        return "\n".join(lines)
    lines.append(f"{len(res.moved)} thresholds moved beyond {100 * res.tolerance:g} %:")
    for c in res.moved:
        lines.append(f"  robot {c.robot} about robot {c.about}: {c.file:.6g} -> {c.now:.6g} "
                     f"({100 * c.change:+.3g} %)")
    lines.append(f"the file's thresholds do not fit the code: check why they moved, then "
                 f"`fdir calibrate {path} --write`")
    return "\n".join(lines)


_HEADER = re.compile(r"^\s*\[{1,2}\s*[A-Za-z_][A-Za-z0-9_.\-]*\s*\]{1,2}\s*(#.*)?$")


def _write_values(
    path: Path, sc: Scenario, values: tuple[tuple[float, ...], ...], margin: float, seeds: int
) -> None:
    """Replace the file's [thresholds] table, keep every other line as it is.

    The new table keeps every calibration setting of the scenario (seed_base, duration...),
    so the fingerprint written is the one the file will compute when loaded again.
    """
    lines = path.read_text(encoding="utf-8").splitlines()
    out: list[str] = []
    skipping = False
    for line in lines:
        # Only a real table header ends or starts a table: the rows of a multi-line
        # ``values = [...]`` start with "[" too.
        if _HEADER.match(line):
            skipping = line.strip().split("#")[0].strip() == "[thresholds]"
            if skipping:
                continue
        if not skipping:
            out.append(line)
    while out and not out[-1].strip():
        out.pop()
    th = sc.thresholds
    assert isinstance(th, CalibratedThresholds)
    rows = ",\n".join("  [" + ", ".join(f"{v:.6g}" for v in row) + "]" for row in values)
    block = [
        "[thresholds]",
        'mode = "calibrated"',
        f"margin = {margin:g}",
        f"seeds = {seeds}",
        f"seed_base = {th.seed_base}",
    ]
    if th.duration is not None:
        block.append(f"duration = {th.duration:g}")
    block += [
        f'fingerprint = "{fingerprint(sc)}"   # written by fdir calibrate --write',
        f"values = [\n{rows},\n]",
    ]
    # [thresholds] must not land inside an array of tables ([[faults]]): put it before them.
    first_array = next(
        (k for k, ln in enumerate(out) if _HEADER.match(ln) and ln.strip().startswith("[[")),
        len(out),
    )
    head = out[:first_array]
    while head and not head[-1].strip():
        head.pop()
    merged = [*head, "", *block, "", *out[first_array:]]
    path.write_text("\n".join(merged).rstrip() + "\n", encoding="utf-8")
