"""The `fdir` command: one small typer app per command group (its own module), composed here
with ``add_typer``. This package is the only place typer is imported."""

from __future__ import annotations

import typer
from fdir.cli.commands import proc, run, sweep, team

app = typer.Typer(
    name="fdir",
    help="Distributed fault detection, isolation and recovery for networked robots.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
app.add_typer(run.app)
app.add_typer(team.app)
app.add_typer(proc.app)
app.add_typer(sweep.app)
