"""A live member isolated for silence because the network, not the member, is slow: the
summary says why (``hints``) and what to change.

Heartbeats are relayed hop by hop, so over h hops of delay d a member is heard of about
h (d + dt) late. On a line of five with 800 ms per link, the two ends are 4 hops apart:
3.24 s, over the default ``[detection] silence_s`` of 3 s. (The paper's experiment at
1000 ms meets the same after its resize: the line 1-2-3-4, 3 hops, docs/sweep.md.) The hint
is data (:class:`SilenceHint`: who, whom, when, hops, per hop, silence_s), and the summary's
``hints`` are its rendering: the test checks the fields, and that each line is rendered from
them, not its wording.
"""

from __future__ import annotations

import pytest
from fdir.agents.topology import TopologyKind
from fdir.cli.engine.inprocess import run_inprocess
from fdir.cli.scenario.model import Scenario, load_scenario, packaged_scenario
from fdir.cli.scenario.overrides import apply_overrides
from fdir.cli.study.calibrate import resolve_thresholds
from fdir.cli.study.summary import render, silence_hints, summarise


def _line(silence_s: float) -> Scenario:
    sc = load_scenario(packaged_scenario("team")).with_overrides(**{
        "thresholds.seeds": 1, "thresholds.duration": 8.0, "detection.silence_s": silence_s})
    return apply_overrides(sc, topology=TopologyKind.LINE, duration=8.0, net=["delay=800ms"])


def test_a_silence_false_alarm_from_relayed_heartbeats_is_explained() -> None:
    sc = _line(3.0)
    s = summarise(sc, run_inprocess(sc, resolve_thresholds(sc)))
    assert {(d["by"], d["robot"], d["cause"]) for d in s["false_alarms"]} == {
        (1, 5, "silence"), (5, 1, "silence")}
    assert s["outcome"] == "not_clean"
    hints = silence_hints(sc, s["false_alarms"], s["graph"])
    times = {(d["by"], d["robot"]): d["t"] for d in s["false_alarms"]}
    assert {(h.by, h.robot) for h in hints} == {(1, 5), (5, 1)}
    for h in hints:
        assert h.t == times[(h.by, h.robot)]
        assert h.hops == 4  # the two ends of a line of five
        assert h.per_hop_s == pytest.approx(0.8 + sc.dt)  # the link delay, plus a step
        assert h.stale_s == pytest.approx(4 * 0.81) and h.stale_s >= h.silence_s == 3.0
    # The summary carries each hint as its rendering, and the text summary shows them.
    assert s["hints"] == [h.text() for h in hints]
    text = render(s)
    assert all(line in text for line in s["hints"])
    # Above the 3.24 s, the same line is clean and needs no hint.
    sc = _line(4.0)
    s = summarise(sc, run_inprocess(sc, resolve_thresholds(sc)))
    assert not s["false_alarms"] and not s["hints"] and s["outcome"] == "clean", s["problems"]
    assert silence_hints(sc, s["false_alarms"], s["graph"]) == []
