"""`fdir score | replay | plot | report | record`: what a recording (MCAP) gives back.

Exit codes: 0 done, 1 the recording disagrees with itself (score differs from the printed
summary, replay does not reproduce the run) or cannot be read, 2 bad arguments.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console

if TYPE_CHECKING:  # imported when a command runs: `python -m fdir.cli agent` needs none
    from fdir.cli.record.recording import Recording

app = typer.Typer(help="Recordings: score, replay, figures, report.")
err = Console(stderr=True)

FileArg = Annotated[Path, typer.Argument(help="a recording made with --record FILE.mcap")]
JsonOpt = Annotated[bool, typer.Option("--json", help="print one JSON object on stdout")]


def _fail(message: str, code: int = 1) -> typer.Exit:
    err.print(f"[red]error:[/red] {message}", markup=True, highlight=False)
    return typer.Exit(code=code)


def _read(path: Path) -> Recording:
    from fdir.cli.record.recording import RecordingError, read_mcap

    if not path.is_file():
        raise _fail(f"{path}: no such file", 2)
    try:
        return read_mcap(path)
    except RecordingError as exc:
        raise _fail(str(exc)) from None


def score_of(rec: Recording) -> dict[str, Any]:
    from fdir.cli.study.summary import summarise

    summary = summarise(rec.scenario, rec.to_result(), mode=rec.mode)
    # The calibration before the run is a measured time (like wall_s, which the recording
    # keeps), and the engine says which in-process path stepped the team: neither is
    # something the recorded steps can give back, so both are carried over as printed.
    for key in ("calibration_s", "engine"):
        if rec.summary is not None and key in rec.summary:
            summary[key] = rec.summary[key]
    return summary


@app.command("score")
def score(path: FileArg, json_out: JsonOpt = False) -> None:
    """Recompute the run's JSON summary from the recording (it must equal the printed one)."""
    from fdir.cli.study.summary import render

    rec = _read(path)
    summary = score_of(rec)
    if json_out:
        sys.stdout.write(json.dumps(summary) + "\n")
    else:
        typer.echo(render(summary))
    if not rec.complete:
        err.print(f"[yellow]warning:[/yellow] incomplete recording: {'; '.join(rec.notes)}",
                  markup=True, highlight=False)
    if rec.summary is not None and summary != rec.summary:
        diff = sorted(k for k in set(summary) | set(rec.summary)
                      if summary.get(k) != rec.summary.get(k))
        raise _fail(f"the recomputed summary differs from the one the run printed in: "
                    f"{', '.join(diff)}")


@app.command("replay")
def replay_cmd(path: FileArg, json_out: JsonOpt = False) -> None:
    """Re-run every brain on exactly the measurements and messages each robot used; check
    that the run's inputs, isolations and resizes come out bit for bit."""
    from fdir.cli.record.replay import ReplayError, replay

    rec = _read(path)
    try:
        res = replay(rec)
    except ReplayError as exc:
        raise _fail(f"{path}: {exc}") from None
    out = {
        "mode": rec.mode,
        "steps": {str(i): k for i, k in sorted(res.steps.items())},
        "isolations": [{"by": d.by, "robot": d.robot, "t": round(d.t, 6)}
                       for d in res.isolations],
        "resizes": [{"robot": z.by, "removed": z.removed, "t": round(z.t, 6),
                     "members": list(z.members)} for z in res.resizes],
        "isolations_match": res.isolations_match,
        "resizes_match": res.resizes_match,
        "inputs_match": not res.first_u_mismatch,
        "first_input_mismatch": {str(i): k for i, k in sorted(res.first_u_mismatch.items())},
        "reproduced": res.reproduced,
    }
    if json_out:
        sys.stdout.write(json.dumps(out) + "\n")
    else:
        typer.echo(f"replayed {rec.mode} run of {rec.scenario.name}: "
                   + ", ".join(f"robot {i} {k} steps" for i, k in sorted(res.steps.items())))
        for d in res.isolations:
            typer.echo(f"  t={d.t:8.2f} s  robot {d.by} isolates robot {d.robot}")
        for z in res.resizes:
            typer.echo(f"  t={z.t:8.2f} s  robot {z.by} drops robot {z.removed}")
        typer.echo(f"isolations {'match' if res.isolations_match else 'DIFFER'}, resizes "
                   f"{'match' if res.resizes_match else 'DIFFER'}, inputs "
                   + ("match bit for bit" if not res.first_u_mismatch else "DIFFER from "
                      + ", ".join(f"robot {i} step {k}"
                                  for i, k in sorted(res.first_u_mismatch.items()))))
    if not res.reproduced:
        raise typer.Exit(code=1)


@app.command("plot")
def plot_cmd(
    path: FileArg,
    out: Annotated[Path, typer.Option("--out", help="folder for the PNGs")] = Path("figures"),
) -> None:
    """Write the paper's figures (PNG) from a recording: paths, phi, task errors, residuals."""
    from fdir.cli.report.figures import plot_all

    rec = _read(path)
    try:
        made = plot_all(rec, out)
    except OSError as exc:
        raise _fail(f"cannot write figures to {out}: {exc}") from None
    for p in made:
        typer.echo(str(p))


@app.command("report")
def report_cmd(
    path: FileArg,
    html_out: Annotated[Path | None, typer.Option(
        "--html", help="write one self-contained HTML page (figures embedded) to this file")
    ] = None,
) -> None:
    """What happened, when, who isolated whom and how long recovery took (text, or --html)."""
    from fdir.cli.report.report import html_report, text_report

    rec = _read(path)
    summary = rec.summary if rec.summary is not None else score_of(rec)
    if html_out is None:
        typer.echo(text_report(rec, summary))
        return
    try:
        html_out.write_text(html_report(rec, summary), encoding="utf-8")
    except OSError as exc:
        raise _fail(f"cannot write {html_out}: {exc}") from None
    typer.echo(str(html_out))


@app.command("layout")
def layout_cmd(
    source: Annotated[str | None, typer.Argument(
        help="a scenario (name or .toml) or a recording (.mcap): the layout for its team; "
             "default: the paper's experiment (robot 5 faulty, robot 3 healthy)")] = None,
    out: Annotated[Path | None, typer.Option("--out", help="write the layout to this file")
                   ] = None,
) -> None:
    """The Foxglove layout for fdir's channels (3D team, residual plots about the faulty and
    a healthy robot, members, events): import it in Foxglove (Layouts > Import) with a
    recording or `fdir up --foxglove`."""
    from importlib import resources

    if source is None:
        text = (resources.files("fdir.cli.record") / "foxglove_layout.json").read_text("utf-8")
    else:
        text = json.dumps(_layout_for(source), indent=1) + "\n"
    if out is None:
        sys.stdout.write(text)
        return
    try:
        out.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise _fail(f"cannot write {out}: {exc}") from None
    typer.echo(str(out))


def _layout_for(source: str) -> dict[str, Any]:
    from fdir.cli.record.layout import foxglove_layout, robots_to_show
    from fdir.cli.record.recording import RecordingError, read_meta, scenario_faults
    from fdir.cli.scenario.model import ScenarioError, load_scenario, validate_scenario

    try:
        if source.endswith(".mcap"):
            if not Path(source).is_file():
                raise _fail(f"{source}: no such file", 2)
            meta = read_meta(source)
            if "scenario" not in meta:
                raise _fail(f"{source}: the recording names no scenario")
            sc = validate_scenario(meta["scenario"], source=f"{source} (scenario)")
        else:
            sc = load_scenario(source)
    except (RecordingError, ScenarioError) as exc:
        raise _fail(str(exc), 2) from None
    faults = [(int(f["robot"]), str(f["expect"])) for f in scenario_faults(sc)]
    faulty, healthy = robots_to_show(sc.ids, faults)
    return foxglove_layout(sc.ids, faulty, healthy)
