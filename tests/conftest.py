"""Session-wide test setup: a private calibration cache, one process pool.

Calibrated thresholds are cached under $FDIR_CACHE (cli/calibrate.py). Every test session
points it at one temporary directory of its own, so each calibration is computed once per
session, shared by every test that needs it, and the user's ~/.cache/fdir is never read or
written. The calibrations the test process runs, and tests._pool.pmap, share one process
pool (tests/_pool.py), stopped at the end of the session.

Under ``PYTHONDONTWRITEBYTECODE`` (set on this machine, and common in CI images) every child
process (``python -m fdir.cli ...``: hundreds of robots, plants and routers per session)
would compile fdir's modules from source again, about 0.07 s of CPU each (0.40 s instead of
0.47 s per robot process, measured). The session then lets its children write their bytecode
to a temporary directory of its own (``PYTHONPYCACHEPREFIX``): still nothing written into
the source tree, and each module compiled once.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from fdir.cli.study.calibrate import share_pool

from tests import _pool
from tests.netns import ns_lab  # noqa: F401  (a fixture: network namespaces as hosts)


@pytest.fixture(scope="session", autouse=True)
def fdir_cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    path = tmp_path_factory.mktemp("fdir_cache")
    mp = pytest.MonkeyPatch()
    mp.setenv("FDIR_CACHE", str(path))
    warm: subprocess.Popen[bytes] | None = None
    if os.environ.get("PYTHONDONTWRITEBYTECODE") and not os.environ.get("PYTHONPYCACHEPREFIX"):
        mp.delenv("PYTHONDONTWRITEBYTECODE")
        mp.setenv("PYTHONPYCACHEPREFIX", str(tmp_path_factory.mktemp("pycache")))
        # The prefix holds no bytecode yet, of fdir nor of the standard library and the
        # dependencies (their own __pycache__ is not read under a prefix): one process
        # compiles what the children import, beside the first tests, so that a team's
        # processes starting together do not each compile it all.
        warm = subprocess.Popen([sys.executable, "-c", _WARM], stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
    # After FDIR_CACHE (and the bytecode cache) is set: the pool's workers inherit it.
    share_pool(_pool.pool)
    yield path
    share_pool(None)
    _pool.shutdown()
    if warm is not None:
        try:
            warm.wait(timeout=60)
        except subprocess.TimeoutExpired:
            warm.kill()
            warm.wait()
    mp.undo()


#: What the session's children import (`python -m fdir.cli ...`: every command, the robot,
#: plant and launcher code, the runners), so the warm-up child compiles it into the prefix.
_WARM = ("import fdir.cli.procs.lifeline, fdir.cli.commands as c, fdir.cli.procs.agent, "
         "fdir.cli.procs.plant, fdir.cli.launch.launcher, fdir.cli.engine.inprocess, "
         "fdir.cli.launch.distributed; c.app")
