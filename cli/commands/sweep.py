"""`fdir sweep`: a scenario over a grid of delays, losses, resize policies and margins."""

from __future__ import annotations

import sys
import typing
from pathlib import Path
from typing import Annotated, Any

import typer
from fdir.agents.params import CalibratedThresholds, Detection
from fdir.agents.topology import TopologyKind
from fdir.cli.report.sweep_figures import draw
from fdir.cli.scenario.model import ScenarioError, load_scenario
from fdir.cli.scenario.overrides import apply_overrides
from fdir.cli.study.sweep import Grid, Settings, SweepError, parse_list, sweep
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

app = typer.Typer(help="Parameter sweeps.")
err = Console(stderr=True)


def known_policies() -> tuple[str, ...]:
    ann = Detection.model_fields["resize"].annotation
    return tuple(str(a) for a in typing.get_args(ann))


def default_policies() -> str:
    have = known_policies()
    return "paper,agreement" if "agreement" in have else ",".join(have)


def margin_warning(low: list[float]) -> str:
    """What a margin below 1 means, for the warning ``fdir sweep`` prints before running."""
    return (f"--margin {', '.join(f'{m:g}' for m in low)}: below 1, each threshold sits under "
            "the largest residual its own fault-free calibration runs reached, so those very "
            "runs cross it; only the persistence rule then holds false alarms off (the "
            "false-alarm side of the trade-off curve)")


def _fail(msg: str, code: int = 2) -> typer.Exit:
    err.print(f"[red]error:[/red] {msg}", markup=True, highlight=False)
    return typer.Exit(code=code)


@app.command("sweep")
def sweep_cmd(
    scenario: Annotated[Path, typer.Argument(help="scenario TOML file, e.g. scenarios/paper_experiment.toml")],
    delay: Annotated[str | None, typer.Option("--delay", help="one-way delays on every link, e.g. 0,50,100,200ms (default that; 0 in a sweep over the radio)")] = None,
    loss: Annotated[str | None, typer.Option("--loss", help="loss rates on every link, e.g. 0,10,20,30% (default that; 0 in a sweep over the radio)")] = None,
    jitter: Annotated[str, typer.Option("--jitter", help="jitter values, e.g. 0,10ms")] = "0ms",
    burst: Annotated[
        str | None,
        typer.Option("--burst", help="Gilbert-Elliott burst loss, the --net ge= value p/r\\[/1-h\\[/1-k]]; several separated by ';', 'none' for no burst"),
    ] = None,
    policy: Annotated[
        str | None, typer.Option("--policy", help="resize policies, e.g. paper,agreement (default: paper and agreement)")
    ] = None,
    margin: Annotated[
        str | None, typer.Option("--margin", help="threshold margins, e.g. 2,2.5,3 (default: the file's); several also draw the trade-off curve")
    ] = None,
    after_resize: Annotated[
        str | None, typer.Option("--after-resize", help="thresholds after a resize: carry or calibrate (every team down to N - \\[thresholds] after_resize_depth; default: the file's)")
    ] = None,
    radio_range: Annotated[str | None, typer.Option("--range", help="the radio's range (m, 50 % loss), e.g. 1,2,3 (the scenario needs a network.radio section)")] = None,
    exponent: Annotated[str | None, typer.Option("--exponent", help="the radio's path-loss exponent, e.g. 2,3,4")] = None,
    seeds: Annotated[int, typer.Option("--seeds", min=1, help="seeded runs per grid point (seeds S..S+n-1, S the file's seed)")] = 10,
    jobs: Annotated[int | None, typer.Option("--jobs", min=1, help="local worker processes (default: every core)")] = None,
    cluster: Annotated[str | None, typer.Option("--cluster", help="address of a running Dask distributed scheduler, e.g. tcp://host:8786")] = None,
    out: Annotated[Path | None, typer.Option("--out", help="output directory (default: sweep-SCENARIO); a re-run resumes it")] = None,
    full: Annotated[bool, typer.Option("--full", help="run every run to the scenario's end instead of stopping once its outcome is decided")] = False,
    settle: Annotated[float, typer.Option("--settle", min=0.0, help="seconds after recovery before the task error window")] = 5.0,
    window: Annotated[float, typer.Option("--window", min=0.1, help="task error window after recovery (s)")] = 10.0,
    tail: Annotated[float | None, typer.Option("--tail", min=1.0, help="longest run after the fault when it does not recover (s; default delta_d_max + 30 + settle + window)")] = None,
    no_figures: Annotated[bool, typer.Option("--no-figures", help="tables only")] = False,
    clear_faults: Annotated[bool, typer.Option("--clear-faults", help="drop the file's faults first")] = False,
    fault: Annotated[
        list[str] | None,
        typer.Option("--fault", help="ROBOT:KIND@T[:key=value...], e.g. 1:stop@40 (repeatable: a fault set, isolated together)"),
    ] = None,
    robots: Annotated[int | None, typer.Option("--robots", min=3, help="team size N")] = None,
    topology: Annotated[TopologyKind | None, typer.Option("--topology", help="communication graph")] = None,
    heal: Annotated[bool | None, typer.Option("--heal/--no-heal", help="neighbours of a removed robot connect to each other")] = None,
) -> None:
    """Run SCENARIO over a grid of network conditions x resize policies x margins x seeds
    (in-process, deterministic), resumable; write runs and cells (CSV, JSON) and heat maps."""
    try:
        sc = apply_overrides(load_scenario(scenario), robots=robots, topology=topology,
                             clear_faults=clear_faults, faults=fault or (), heal=heal)
        if after_resize is not None:
            if after_resize not in ("carry", "calibrate"):
                raise SweepError(f"--after-resize {after_resize!r}: carry or calibrate")
            if not isinstance(sc.thresholds, CalibratedThresholds):
                raise SweepError("--after-resize needs calibrated thresholds; this scenario's "
                                 "are analytic")
            sc = sc.with_overrides(**{"thresholds.after_resize": after_resize})
        radio = radio_range is not None or exponent is not None
        # A sweep over the radio adds no netem delay or loss unless asked.
        delays = parse_list(delay or ("0" if radio else "0,50,100,200ms"), "ms", "--delay")
        losses = parse_list(loss or ("0" if radio else "0,10,20,30%"), "%", "--loss")
        ranges = parse_list(radio_range, "m", "--range") if radio_range else ()
        exponents = parse_list(exponent, "", "--exponent") if exponent else ()
        jitters = parse_list(jitter, "ms", "--jitter")
        margins = parse_list(margin, "", "--margin") if margin else ()
        bursts = ("",) if burst is None else tuple(
            "" if b.strip().lower() in ("", "none", "0") else b.strip() for b in burst.split(";")
        )
        pols = tuple(p.strip() for p in (policy or default_policies()).split(",") if p.strip())
        if not pols or len(set(pols)) != len(pols):
            raise SweepError(f"--policy {policy!r}: give distinct policies ({', '.join(known_policies())})")
        unknown = [p for p in pols if p not in known_policies()]
        if unknown:
            raise SweepError(f"--policy: unknown {unknown}; this fdir has {', '.join(known_policies())}")
        grid = Grid(delays, losses, jitters, bursts, pols, margins, seeds, ranges, exponents)
    except (ScenarioError, SweepError) as exc:
        raise _fail(str(exc)) from None
    low = [m for m in margins if 0.0 < m < 1.0]
    if low:
        err.print(f"[yellow]warning:[/yellow] {margin_warning(low)}", markup=True,
                  highlight=False)
    dest = out if out is not None else Path(f"sweep-{sc.name}")
    settings = Settings(full=full, settle_s=settle, window_s=window, tail_s=tail)
    show = sys.stderr.isatty()
    with Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TimeRemainingColumn(),
        console=err, disable=not show, transient=False,
    ) as bar:
        task = bar.add_task("sweep", total=None, info="")
        cals = {"n": 0}

        def progress(kind: str, done: int, total: int) -> None:
            if kind == "cal":
                cals["n"] += 1
            bar.update(task, total=total, completed=done,
                       info=f"(calibrations done {cals['n']})" if cals["n"] else "")

        try:
            res = sweep(sc, grid, dest, settings, jobs=jobs, cluster=cluster, progress=progress)
        except (ScenarioError, SweepError) as exc:
            raise _fail(str(exc)) from None
        except KeyboardInterrupt:
            err.print(f"interrupted: the finished runs are in {dest}/runs.jsonl; the same "
                      "command resumes", highlight=False)
            raise typer.Exit(code=130) from None
    figs: list[Path] = []
    if not no_figures:
        note = "" if full else f"runs stopped {settle:g}+{window:g} s after recovery"
        figs = draw(dest, res.cells, sc.name, note)
    _report(res.cells, res.meta)
    typer.echo(
        f"{len(res.rows)} runs in {dest} ({res.ran} now, {res.skipped} already there, "
        f"{res.calibrated} calibrations now), wall {res.wall_s:.1f} s"
        + (f", {60 * res.ran / res.wall_s:.1f} runs/min" if res.ran and res.wall_s > 0 else "")
    )
    typer.echo(f"tables: {dest}/runs.csv runs.json cells.csv cells.json sweep.json")
    if figs:
        typer.echo(f"figures: {', '.join(p.name for p in figs)}")
    if res.failed:
        err.print(f"[red]{len(res.failed)} runs failed:[/red]", markup=True, highlight=False)
        for f in res.failed[:20]:
            err.print(f"  {f}", highlight=False, markup=False)
        raise typer.Exit(code=1)


def _pc(v: float | None) -> str:
    return " n/a" if v is None else f"{100 * v:3.0f}%"


def _report(cells: list[dict[str, Any]], meta: dict[str, Any]) -> None:
    """A short text table per policy and margin: false alarms, correct isolation, resize p95."""
    by: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for c in cells:
        by.setdefault((c["policy"], c["margin"], c["jitter_ms"], c["burst"]), []).append(c)
    for (pol, m, j, b), cs in by.items():
        head = f"{pol}" + (f", margin {m:g}" if m == m else "") + (f", jitter {j:g} ms" if j else "") + (f", GE {b}" if b else "")
        typer.echo(f"{head}: delay / loss -> false alarms, correct isolation, resized p95 (s), consistent")
        for c in sorted(cs, key=lambda c: (c["delay_ms"], c["loss_pct"], c.get("radio_range") or 0, c.get("radio_exponent") or 0)):
            if c.get("radio_range") is not None or c.get("radio_exponent") is not None:
                typer.echo(f"    radio range {c.get('radio_range') or 'file'} m, exponent "
                           f"{c.get('radio_exponent') or 'file'}: messages lost p50 "
                           f"{c.get('messages_lost_pct_p50')} %")
            p95 = "never" if c["resized_all_p95_never"] else (
                "n/a" if c["resized_all_p95"] is None else f"{c['resized_all_p95']:.2f}")
            typer.echo(
                f"  {c['delay_ms']:>5g} ms {c['loss_pct']:>4g}%   FA {100 * c['false_alarm_rate']:3.0f}%  "
                f"iso {_pc(c['correct_isolation_rate'])}  resized p95 {p95:>6}  "
                f"consistent {100 * c['consistency_rate']:3.0f}%  ({c['runs']} runs)"
                + (f"  false alarms by {', '.join(c['false_alarm_causes'])}"
                   if c.get("false_alarm_causes") else "")
            )
