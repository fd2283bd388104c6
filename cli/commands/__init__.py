"""The `fdir` command: one small module per command group, composed here."""

from __future__ import annotations

import typer
from fdir.cli.commands import proc as cmd_proc
from fdir.cli.commands import run as cmd_run
from fdir.cli.commands import team as cmd_team

app = typer.Typer(
    name="fdir",
    help="Distributed fault detection, isolation and recovery for networked robots.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
app.command("run")(cmd_run.run)
app.command("calibrate")(cmd_run.calibrate_cmd)
app.command("agent")(cmd_proc.agent)
app.command("plant")(cmd_proc.plant)
app.command("router")(cmd_proc.router)
cmd_team.register(app)


