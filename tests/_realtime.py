"""Realtime runs on a loaded machine: what still holds when the robots did not keep up.

A realtime robot steps on whatever has arrived by its tick. When the machine cannot give it
the CPU in time (p99 tick lateness over one step, ``kept_up`` false in the summary), it acts
on stale estimates, and its decisions need not be those of the in-process run of the same
seed: an equivalence test cannot hold there. What does hold whatever the load is that the
run says so, and that its summary tells one story. The comparisons that were not made are
named in a :class:`LoadWarning`, which pytest lists in its warnings summary: never a silent
skip. Not keeping up is itself a problem of the summary (``NOT_KEPT_UP``, exit 4): a test that
wants a clean run accepts exit 4 when that is its only problem, and warns
(:func:`assert_clean_but_for_lateness`); any other problem still fails it. (What a loaded realtime run's brains did is still checked bit for bit by replaying its
recording: tests/test_record_realtime.py.)
"""

from __future__ import annotations

import warnings
from typing import Any

from fdir.cli.study.summary import EXIT_CLEAN, EXIT_NOT_CLEAN, NOT_KEPT_UP

OUTCOME_CODES = {"clean": 0, "not_clean": 4, "disagree": 3}


class LoadWarning(UserWarning):
    """A realtime run did not keep up: comparisons that need it were not asserted."""


def worst_p99_ms(s: dict[str, Any]) -> float:
    return max(float(v["p99"]) for v in s["lateness_ms"].values())


def other_problems(s: dict[str, Any]) -> list[str]:
    """The summary's problems besides the machine's not keeping up."""
    return [p for p in s["problems"] if not p.startswith(NOT_KEPT_UP)]


def assert_clean_but_for_lateness(s: dict[str, Any], code: int | None = None) -> None:
    """A run that must be clean: exit 0 with no problem; or, when the machine did not keep
    up, exit 4 with that as its only problem (then warn). ``code`` is the process's exit
    code, when there was a process; else the summary's."""
    code = s["exit_code"] if code is None else code
    if s.get("kept_up") is False:
        assert code == EXIT_NOT_CLEAN and not other_problems(s), (code, s["problems"])
        assert_says_it_did_not_keep_up(s, "nothing (a clean run but for the lateness)")
    else:
        assert code == EXIT_CLEAN and not s["problems"], (code, s["problems"])


def assert_says_it_did_not_keep_up(s: dict[str, Any], left_out: str) -> None:
    """``s``, the summary of a realtime run that did not keep up: it reports that (the
    worst robot's p99 lateness over one step), its outcome, problems, member sets and exit
    code agree with one another; then warn, naming ``left_out``, the checks not asserted."""
    worst = worst_p99_ms(s)
    step_ms = 1e3 * float(s["dt_s"])
    assert s["kept_up"] is False and worst > step_ms, (s["kept_up"], worst, step_ms)
    assert any(p.startswith(NOT_KEPT_UP) for p in s["problems"]), s["problems"]
    assert s["exit_code"] != EXIT_CLEAN, s["exit_code"]
    assert s["exit_code"] == OUTCOME_CODES[s["outcome"]], (s["outcome"], s["exit_code"])
    assert (s["outcome"] == "clean") == (not s["problems"]), s["problems"]
    assert s["members_agree"] == (len(s["member_sets"]) == 1), s["member_sets"]
    warnings.warn(LoadWarning(
        f"the machine did not keep up (tick lateness p99 {worst:.0f} ms, over the "
        f"{step_ms:g} ms step): not asserted: {left_out}"), stacklevel=2)
