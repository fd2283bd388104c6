"""The `fdir` command: one small typer app per command group (its own module), composed here
with ``add_typer``. This package is the only place typer is imported."""

from __future__ import annotations

import sys
import warnings
from typing import TextIO

import typer
from fdir.cli.commands import proc, record, run, sweep, team
from fdir.netem.load import LinkLoadWarning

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
app.add_typer(record.app)
app.add_typer(sweep.app)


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


_show_warning = warnings.showwarning


def _say_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                 file: TextIO | None = None, line: str | None = None) -> None:
    """A warning meant for the user (a link slower than its offered load) as one plain line;
    any other as Python shows it."""
    if issubclass(category, LinkLoadWarning):
        print(f"warning: {message}", file=file or sys.stderr)
        return
    _show_warning(message, category, filename, lineno, file, line)


def main() -> None:
    """The `fdir` command (console script and ``python -m fdir.cli``)."""
    warnings.showwarning = _say_warning
    app(args=fill_optional_values(sys.argv[1:]), prog_name="fdir")
