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
from collections.abc import Iterator
from pathlib import Path

import pytest
from fdir.cli.scenario.calibrate import share_pool

from tests import _pool
from tests.netns import ns_lab  # noqa: F401  (a fixture: network namespaces as hosts)


@pytest.fixture(scope="session", autouse=True)
def fdir_cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    path = tmp_path_factory.mktemp("fdir_cache")
    mp = pytest.MonkeyPatch()
    mp.setenv("FDIR_CACHE", str(path))
    if os.environ.get("PYTHONDONTWRITEBYTECODE") and not os.environ.get("PYTHONPYCACHEPREFIX"):
        mp.delenv("PYTHONDONTWRITEBYTECODE")
        mp.setenv("PYTHONPYCACHEPREFIX", str(tmp_path_factory.mktemp("pycache")))
    # After FDIR_CACHE (and the bytecode cache) is set: the pool's workers inherit it.
    share_pool(_pool.pool)
    yield path
    share_pool(None)
    _pool.shutdown()
    mp.undo()
