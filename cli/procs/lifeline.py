"""A child of the launcher dies with it, even when the launcher is killed with SIGKILL.

The launcher puts its pid in ``$FDIR_PARENT_PID`` of every child it spawns; the child, first
thing in ``python -m fdir.cli``, asks Linux for a parent-death signal
(``prctl(PR_SET_PDEATHSIG, SIGTERM)``) and then checks that its parent is still that pid (if
the launcher died before the prctl, the child is already orphaned and exits at once). The
kernel sends the signal when the *thread* that forked the child exits, so the launcher
spawns from the thread that supervises the team to its end (the main thread in fdir's
commands; :func:`fdir.cli.launch.launcher.start_team` warns otherwise). SIGTERM takes each
process's normal shutdown path (its transport is closed, it logs why).

No polling: the kernel delivers the signal. On a system without prctl (not Linux) nothing
is armed and the supervisor's stop path is all there is.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys

PARENT_ENV = "FDIR_PARENT_PID"
_PR_SET_PDEATHSIG = 1


def arm(sig: signal.Signals = signal.SIGTERM) -> bool:
    """Arm the parent-death signal if the launcher asked for it; exit (code 3) if the
    launcher is already gone. True when armed."""
    want = os.environ.get(PARENT_ENV)
    if not want or not sys.platform.startswith("linux"):
        return False
    try:
        parent = int(want)
    except ValueError:
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
            return False
    except (OSError, AttributeError):
        return False
    if os.getppid() != parent:
        sys.stderr.write(f"fdir: the launcher (pid {parent}) is gone before this process "
                         "started; exiting\n")
        sys.stderr.flush()
        os._exit(3)
    return True


def parent_gone() -> bool:
    """True when this process was started by a launcher that has since died."""
    want = os.environ.get(PARENT_ENV, "")
    return want.isdigit() and os.getppid() != int(want)
