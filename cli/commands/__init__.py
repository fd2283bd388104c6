"""The `fdir` command: one small typer app per command group (its own module), composed here
with ``add_typer``. This package is the only place typer is imported.

``app`` (every command) is composed on first use. :func:`main` composes only the module of
the command it is given (``COMMANDS``): a robot, plant or router process (``python -m fdir.cli
agent ...``, hundreds per test session) does not import the run, record, sweep and team
commands nor rich, about 0.15 s of CPU per process; help, a bare ``fdir`` and an unknown
command get the whole app, as before."""

from __future__ import annotations

import functools
import importlib
import sys
from typing import Any

import typer

#: Command -> the module of this package that defines it (tests/test_cli_run.py checks that
#: it names every command of ``app``, each in its module).
COMMANDS: dict[str, str] = {
    "agent": "proc", "plant": "proc", "router": "proc",
    "run": "run", "calibrate": "run",
    "score": "record", "replay": "record", "plot": "record", "report": "record",
    "layout": "record",
    "sweep": "sweep",
    "up": "team", "_serve": "team", "inject": "team", "record": "team", "status": "team",
    "net": "team", "down": "team",
}
MODULES = ("run", "team", "proc", "record", "sweep")  # the order of ``fdir --help``


def compose(modules: tuple[str, ...] = MODULES) -> typer.Typer:
    """The `fdir` app with the commands of ``modules`` (all of them: every command)."""
    out = typer.Typer(
        name="fdir",
        help="Distributed fault detection, isolation and recovery for networked robots.",
        no_args_is_help=True,
        add_completion=False,
        pretty_exceptions_enable=False,
    )
    for name in modules:
        out.add_typer(importlib.import_module(f"{__name__}.{name}").app)
    return out


@functools.cache
def _full() -> typer.Typer:
    return compose()


def __getattr__(name: str) -> Any:
    if name == "app":  # ``from fdir.cli.commands import app``: every command
        return _full()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


#: Options whose value may be left out (``fdir up --foxglove [PORT]``): given bare, they take
#: this value. typer has no optional-value options, so :func:`main` fills it in first.
OPTIONAL_VALUES = {"--foxglove": "8765"}


def fill_optional_values(argv: list[str]) -> list[str]:
    """``argv`` with each bare optional-value option followed by its default value: bare
    means last, or followed by another option (``--x``; a negative number is a value)."""
    out: list[str] = []
    for n, arg in enumerate(argv):
        out.append(arg)
        if arg in OPTIONAL_VALUES:
            nxt = argv[n + 1] if n + 1 < len(argv) else None
            if nxt is None or (nxt.startswith("-") and not nxt.lstrip("-").isdigit()):
                out.append(OPTIONAL_VALUES[arg])
    return out


def main() -> None:
    """The `fdir` command (console script and ``python -m fdir.cli``)."""
    argv = fill_optional_values(sys.argv[1:])
    module = COMMANDS.get(argv[0]) if argv else None
    target = compose((module,)) if module is not None else _full()
    target(args=argv, prog_name="fdir")
