"""Independent in-process runs of one test on every core (seeded runs: the results do not
depend on where or in which order they ran). Only in-process tests use it, and pytest runs
one test at a time, so no multi-process test ever shares the machine with these workers.

One spawn process pool serves the whole session: :func:`pmap` here and, through
``fdir.cli.study.calibrate.share_pool`` (conftest.py), every calibration the test process
runs, so each does not start a pool of its own (a fresh interpreter and fdir's imports per
worker, about 0.6 s of CPU each). Its workers start on first use and idle between tasks."""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
from collections.abc import Callable, Iterable
from typing import Any, TypeVar

from fdir.cli.study.calibrate import calibration_jobs

T = TypeVar("T")

_pool: cf.ProcessPoolExecutor | None = None


def pool() -> cf.ProcessPoolExecutor:
    """The session's pool (one worker per core, ``FDIR_JOBS`` caps it); a new one if the last
    was shut down (a failed or interrupted calibration does that) or a worker died."""
    global _pool
    if (_pool is None or getattr(_pool, "_broken", False)
            or getattr(_pool, "_shutdown_thread", False)):
        _pool = cf.ProcessPoolExecutor(max_workers=calibration_jobs(os.cpu_count() or 1),
                                       mp_context=multiprocessing.get_context("spawn"))
    return _pool


def shutdown() -> None:
    """Stop the session's pool (its workers exit); the next :func:`pool` starts a new one."""
    global _pool
    if _pool is not None:
        _pool.shutdown(wait=True, cancel_futures=True)
        _pool = None


def pmap(fn: Callable[..., T], calls: Iterable[tuple[Any, ...]]) -> list[T]:
    """``[fn(*args) for args in calls]``, on the session's pool when there are cores."""
    todo = list(calls)
    if calibration_jobs(len(todo)) <= 1:  # one core, one call, or FDIR_JOBS=1
        return [fn(*args) for args in todo]
    try:
        return list(pool().map(fn, *zip(*todo, strict=True)))
    except BaseException:  # a failure, a timeout: nothing of it may run on into later tests
        shutdown()
        raise
