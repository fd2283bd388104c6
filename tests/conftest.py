"""Session-wide test setup: a private calibration cache.

Calibrated thresholds are cached under $FDIR_CACHE (cli/calibrate.py). Every test session
points it at one temporary directory of its own, so each calibration is computed once per
session, shared by every test that needs it, and the user's ~/.cache/fdir is never read or
written.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.netns import ns_lab  # noqa: F401  (a fixture: network namespaces as hosts)


@pytest.fixture(scope="session", autouse=True)
def fdir_cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    path = tmp_path_factory.mktemp("fdir_cache")
    mp = pytest.MonkeyPatch()
    mp.setenv("FDIR_CACHE", str(path))
    yield path
    mp.undo()
