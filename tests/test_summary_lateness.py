"""A realtime run whose ticks ran more than one step late says so: a problem in the summary
and its rendering, and exit 4 (not clean), even when its decisions are those of a clean run.

The run is a short clean in-process run of `fdir up`'s team (its file's thresholds); the
lateness is fabricated on its result, as a realtime run's robots report it (seconds).
"""

from __future__ import annotations

import dataclasses
import warnings

import pytest
from fdir.cli.engine.inprocess import run_inprocess
from fdir.cli.engine.result import RunResult
from fdir.cli.scenario.model import Scenario, load_scenario, packaged_scenario
from fdir.cli.scenario.overrides import apply_overrides
from fdir.cli.study.calibrate import resolve_thresholds
from fdir.cli.study.summary import EXIT_CLEAN, EXIT_NOT_CLEAN, NOT_KEPT_UP, render, summarise

from tests._realtime import LoadWarning, assert_clean_but_for_lateness


@pytest.fixture(scope="module")
def clean_run() -> tuple[Scenario, RunResult]:
    sc = apply_overrides(load_scenario(packaged_scenario("team")), clear_faults=True,
                         duration=4.0)
    res = run_inprocess(sc, resolve_thresholds(sc))
    return sc, res


def _late(res: RunResult, p99_s: float) -> RunResult:
    return dataclasses.replace(res, lateness={i: (p99_s / 4, p99_s, 2 * p99_s) for i in res.ids})


def test_late_ticks_are_a_problem_with_exit_4(clean_run: tuple[Scenario, RunResult]) -> None:
    sc, res = clean_run
    assert summarise(sc, res)["exit_code"] == EXIT_CLEAN  # the decisions alone: clean
    s = summarise(sc, _late(res, 3 * sc.dt), mode="realtime")
    assert s["kept_up"] is False
    assert s["exit_code"] == EXIT_NOT_CLEAN and s["outcome"] == "not_clean"
    (problem,) = s["problems"]
    step_ms = 1e3 * sc.dt
    assert problem.startswith(NOT_KEPT_UP)
    assert f"p99 {3 * step_ms:.1f} ms > one step ({step_ms:g} ms)" in problem
    text = render(s)
    assert "the machine did not keep up" in text and f"(exit {EXIT_NOT_CLEAN})" in text
    # The helper of the realtime tests: exit 4 with that one problem is accepted, and warned.
    with pytest.warns(LoadWarning):
        assert_clean_but_for_lateness(s)
    with pytest.raises(AssertionError), warnings.catch_warnings():
        warnings.simplefilter("ignore", LoadWarning)
        assert_clean_but_for_lateness({**s, "problems": [*s["problems"], "1 false alarms"]})


def test_ticks_within_a_step_are_no_problem(clean_run: tuple[Scenario, RunResult]) -> None:
    sc, res = clean_run
    s = summarise(sc, _late(res, 0.5 * sc.dt), mode="realtime")
    assert s["kept_up"] is True and not s["problems"] and s["exit_code"] == EXIT_CLEAN
    assert "did not keep up" not in render(s)
    assert_clean_but_for_lateness(s)
    with pytest.raises(AssertionError):  # kept up: exit 4 is a failure, whatever else
        assert_clean_but_for_lateness(s, EXIT_NOT_CLEAN)
