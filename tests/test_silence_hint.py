"""A live member isolated for silence because the network, not the member, is slow: the
summary says why (``hints``) and what to change.

Heartbeats are relayed hop by hop, so over h hops of delay d a member is heard of about
h (d + dt) late. On a line of five with 800 ms per link, the two ends are 4 hops apart:
3.24 s, over the default ``[detection] silence_s`` of 3 s. (The paper's experiment at
1000 ms meets the same after its resize: the line 1-2-3-4, 3 hops, README *Sweep*.)
"""

from __future__ import annotations

from fdir.agents.topology import TopologyKind
from fdir.cli.engine.inprocess import run_inprocess
from fdir.cli.scenario.model import Scenario, load_scenario, packaged_scenario
from fdir.cli.scenario.overrides import apply_overrides
from fdir.cli.study.calibrate import resolve_thresholds
from fdir.cli.study.summary import render, summarise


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
    assert len(s["hints"]) == 2 and all(
        "4 hops away" in h and "3.24 s old" in h and "silence_s = 3 s" in h for h in s["hints"])
    assert "hint: robot 1 isolated robot 5 for silence" in render(s)
    # Above the 3.24 s, the same line is clean and needs no hint.
    sc = _line(4.0)
    s = summarise(sc, run_inprocess(sc, resolve_thresholds(sc)))
    assert not s["false_alarms"] and not s["hints"] and s["outcome"] == "clean", s["problems"]
