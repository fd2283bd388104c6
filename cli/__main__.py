"""`python -m fdir.cli`: the `fdir` command (the launcher spawns its children this way)."""

from fdir.cli.procs.lifeline import arm

arm()  # before anything slow: a child of a launcher dies with it (see lifeline.py)

from fdir.cli.commands import main  # noqa: E402

main()
