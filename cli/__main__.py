"""`python -m fdir.cli`: the `fdir` command (the launcher spawns its children this way)."""

from fdir.cli.commands import app

app()
