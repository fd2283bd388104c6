"""The live view on a terminal: :func:`follow` draws it until told to stop, and steps its
links part through its modes when the user presses ``l``.

Keys are read without waiting for Enter: the terminal goes to cbreak mode while a :class:`KeyReader` is open (no echo, keys one by
one; Ctrl-C still interrupts, as the terminal's signal keys stay on) and back to what it was
when it closes, whatever ended the view. Without a terminal on stdin it reads nothing.
"""

from __future__ import annotations

import contextlib
import os
import select
import sys
import termios
import tty
from collections.abc import Callable
from typing import IO, Any

from fdir.cli.view.live import LinksMode, TeamMonitor, render
from rich.console import Console
from rich.live import Live

#: The key that steps the links part of the live view through its modes, and their order.
LINKS_KEY = "l"
LINKS_CYCLE: tuple[LinksMode, ...] = ("auto", "table", "summary")


def next_links(mode: LinksMode) -> LinksMode:
    """The links mode after ``mode`` (the key :data:`LINKS_KEY` was pressed)."""
    return LINKS_CYCLE[(LINKS_CYCLE.index(mode) + 1) % len(LINKS_CYCLE)]


class KeyReader:
    """Keys pressed on ``stream`` (a terminal), read without blocking by :meth:`read`."""

    def __init__(self, stream: IO[str] | None = None) -> None:
        stream = stream if stream is not None else sys.stdin
        self._fd: int | None = None
        self._saved: list[Any] | None = None
        try:
            if stream.isatty():
                fd = stream.fileno()
                self._saved = termios.tcgetattr(fd)
                tty.setcbreak(fd)
                self._fd = fd
        except (OSError, ValueError, termios.error):
            self._fd = None

    def read(self) -> str:
        """The keys pressed since the last call ("" when none, or without a terminal)."""
        if self._fd is None:
            return ""
        got = ""
        with contextlib.suppress(OSError, ValueError):
            while select.select([self._fd], [], [], 0)[0]:
                chunk = os.read(self._fd, 64)
                if not chunk:
                    break
                got += chunk.decode(errors="ignore")
        return got

    def close(self) -> None:
        if self._fd is not None and self._saved is not None:
            with contextlib.suppress(OSError, termios.error):
                termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved)
        self._fd = None

    def __enter__(self) -> KeyReader:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def follow(console: Console, monitor: TeamMonitor, hint: str, go_on: Callable[[], bool],
           links: LinksMode = "auto") -> None:
    """Draw ``monitor``'s team on ``console`` (a terminal) while ``go_on()`` holds, called
    about four times a second; the key :data:`LINKS_KEY` steps ``links`` on."""
    hint = f"{hint}   {LINKS_KEY}: links table/summary"
    with KeyReader() as keys_in, Live(render(monitor.snapshot(), hint=hint, links=links),
                                      console=console, refresh_per_second=4,
                                      screen=False) as live:
        while go_on():
            monitor.wait(0.25)
            for key in keys_in.read():
                if key.lower() == LINKS_KEY:
                    links = next_links(links)
            live.update(render(monitor.snapshot(), hint=hint, links=links))
