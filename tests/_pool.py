"""Independent in-process runs of one test on every core (seeded runs: the results do not
depend on where or in which order they ran). Only in-process tests use it, and pytest runs
one test at a time, so no multi-process test ever shares the machine with these workers."""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
from collections.abc import Callable, Iterable
from typing import Any, TypeVar

from fdir.cli.scenario.calibrate import calibration_jobs

T = TypeVar("T")


def pmap(fn: Callable[..., T], calls: Iterable[tuple[Any, ...]]) -> list[T]:
    """``[fn(*args) for args in calls]``, on a spawn process pool when there are cores."""
    todo = list(calls)
    n = calibration_jobs(len(todo))  # one per core, at most one per call; FDIR_JOBS caps it
    if n <= 1:
        return [fn(*args) for args in todo]
    with cf.ProcessPoolExecutor(max_workers=n,
                                mp_context=multiprocessing.get_context("spawn")) as ex:
        return list(ex.map(fn, *zip(*todo, strict=True)))
