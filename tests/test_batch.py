"""The in-process batch (cli/engine/batch.py) against the reference path (each robot's
Brain.step and the emulated transport): the same run bit for bit, on the paper's scenarios,
other shapes (star, line, complete, 3-D), several faults, healing and netem links.

Every comparison covers the true states at every step (so every input u_i(t)), the
decisions and their order, phi_hat, the link counters and each Brain's whole state at the
end. Short runs, thresholds from one short fault-free run of each shape (not a calibration:
the two paths get the same ones, which is all the comparison needs)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fdir.agents.brain import Brain, Thresholds
from fdir.cli.engine import batch as batch_module
from fdir.cli.engine.inprocess import InProcessRun, Recorder, run_inprocess
from fdir.cli.engine.trace import RunTrace
from fdir.cli.record.recording import _arrays, from_inprocess
from fdir.cli.scenario.build import transient_and_decay
from fdir.cli.scenario.model import Scenario, load_scenario
from fdir.cli.scenario.overrides import apply_overrides
from fdir.cli.study.summary import summarise

from tests._pool import pmap

ROOT = Path(__file__).resolve().parents[1]

#: Each case: (scenario file, overrides). Faults early, runs short.
CASES: dict[str, tuple[str, dict[str, Any]]] = {
    # The paper's experiment: robot 5 stops; the paper's resize (Delta 2 s), robot 5 parks.
    "experiment": ("paper_experiment", {"duration": 12.0, "clear_faults": True,
                                        "faults": ["5:stop@3"], "delta_d_max": 2.0}),
    # The paper's simulation: two onset faults, compensated (phi_hat, (15)-(18)).
    "simulation": ("paper_sim", {"duration": 10.0, "clear_faults": True,
                                 "faults": ["2:onset@3:value=0.02,0.01:tau=1",
                                            "4:onset@4:value=-0.01,0.02:tau=1"]}),
    "star": ("team", {"duration": 10.0, "topology": "star", "faults": ["3:stop@3"]}),
    "line": ("team", {"duration": 12.0, "topology": "line", "faults": ["2:stop@2"],
                      "resize": "immediate"}),
    "complete_3d": ("paper_experiment", {"duration": 10.0, "topology": "complete", "dim": 3,
                                         "clear_faults": True, "faults": ["2:stop@3"],
                                         "resize": "agreement"}),
    # Two faults at once (ambiguous under (24)), on a lossy, delayed network whose queues
    # are short enough to tail-drop.
    "two_faults_net": ("paper_experiment", {
        "duration": 14.0, "topology": "complete", "clear_faults": True,
        "faults": ["1:stop@3", "2:stop@3"], "resize": "agreement",
        "net": ["delay=40ms,jitter=20ms,loss=15%,duplicate=3%,reorder=10%,limit=5"]}),
    # Several faults one after the other under 'agreement': robot 1 is excluded while the
    # team's verdicts on 4 go round, so it relays (its observer runs while it is parked).
    "relay": ("team", {"duration": 14.0, "robots": 6, "clear_faults": True,
                       "faults": ["1:stop@3", "4:stop@6"]}),
    # A ring of 6 cut by two exclusions (components, unreachable members).
    "cut_ring": ("team", {"duration": 16.0, "robots": 6, "clear_faults": True,
                          "faults": ["2:stop@3", "5:stop@8"]}),
    # Link 1-2 down from the start (the graph knows it: links down, then a cut) and 5 stops.
    "link_down": ("team", {"duration": 12.0, "clear_faults": True, "faults": ["5:stop@6"],
                           "net": ["1-2:down"]}),
    # The Khepera III unicycles through the plant-model seam, on lossy netem links (no
    # radio): the arithmetic and the drops (these short thresholds see no decision here).
    "unicycle": ("khepera", {"duration": 10.0, "clear_faults": True, "faults": ["5:stop@3"],
                             "net": ["delay=20ms,loss=5%"], "no_radio": True}),
    # Healing on a ring of 6 (new links at run time), Gilbert-Elliott bursts, a link down.
    "heal_bursts": ("team", {"duration": 12.0, "robots": 6, "heal": True,
                             "faults": ["2:stop@2"], "net": ["ge=0.05/0.3/1/0", "4-5:down"]}),
}


def _scenario(name: str, over: dict[str, Any]) -> Scenario:
    over = dict(over)
    delta = over.pop("delta_d_max", None)
    no_radio = over.pop("no_radio", False)
    sc = apply_overrides(load_scenario(ROOT / "scenarios" / f"{name}.toml"), **over)
    if no_radio:  # the batch refuses the radio (the reference path runs it)
        sc = sc.model_copy(update={"network": sc.network.model_copy(update={"radio": None})})
    if delta is not None:
        sc = sc.model_copy(update={"detection": sc.detection.model_copy(
            update={"delta_d_max": delta})})
    return sc


def _thresholds(case: str) -> dict[int, Thresholds]:
    """2.5 times the largest fault-free residual of a 6 s reference run past 2.5 s (the
    calibration's margin, one seed), plus the transient of (28)."""
    sc = _scenario(*CASES[case])
    free = sc.model_copy(update={"faults": (), "duration": 6.0})
    ids = sc.ids
    worst = np.zeros((len(ids), len(ids)))

    def record(t: float, brains: dict[int, Brain]) -> None:
        if t >= 2.5:
            for p, i in enumerate(ids):
                np.maximum(worst[p], brains[i].residual_norms(), out=worst[p])

    never = {i: Thresholds(dict.fromkeys(ids, math.inf), {}, 0.0) for i in ids}
    run_inprocess(free, never, recorder=Recorder(record), record_truth=False, reference=True)
    trans, lam = transient_and_decay(sc, sc.topology())
    return {i: Thresholds({k: 2.5 * float(worst[p, q]) for q, k in enumerate(ids)}, trans[i],
                          lam) for p, i in enumerate(ids)}


_STATE = ("y_hat", "U", "last_residual", "phi_hat", "_e_int", "_phi_raw")
_PLAIN = ("_z", "_e_filt", "t_fault", "members", "neighbours", "isolated", "cause", "heard",
          "links", "known", "known_comm", "excluded_at", "cut", "_pending", "suspects",
          "unconfirmed", "dropped", "_verdicts", "_scale", "_quiet_until", "_streak",
          "_streaking", "told_of", "unreachable", "links_down", "_direct", "_links_changed",
          "_graph", "_reported_ambiguous", "expected", "rejoined")


def _outcome(run: InProcessRun) -> dict[str, Any]:
    """Everything a run produced and every Brain's state at its end."""
    out: dict[str, Any] = {
        "x": run.xs, "isolations": run.isolations, "resizes": run.resizes, "notes": run.notes,
        "phi_hat": run.phi_hat, "counters": run.exchange.counters(), "steps": run.k,
        "engine": run.result().engine,
    }
    for i, b in run.brains.items():
        for name in _STATE:
            out[f"{i}.{name}"] = np.array(getattr(b, name))
        for name in _PLAIN:
            out[f"{i}.{name}"] = getattr(b, name, None)
    return out


def _run(case: str, th: dict[int, Thresholds], reference: bool) -> dict[str, Any]:
    """The outcome, and at every step what each Brain holds of the graph and its verdicts
    (the batch steps a robot by its Brain whenever that may change: the step it changes
    must be the reference's too, even where nothing else shows it)."""
    sc = _scenario(*CASES[case])
    trail: list[tuple[Any, ...]] = []

    def look(t: float, brains: dict[int, Brain]) -> None:
        trail.append(tuple((b.links_down, b.unreachable, b.cut, b.excluded_at,
                            tuple(b.isolated), tuple(b.suspects), b._verdicts)
                           for b in brains.values()))

    run = InProcessRun(sc, th, sc.seed, recorder=Recorder(look), reference=reference)
    run.advance()
    return {**_outcome(run), "trail": trail}


def _differences(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    bad = []
    for key, va in a.items():
        if key == "engine":
            continue
        vb = b[key]
        if isinstance(va, np.ndarray):
            same = va.dtype == vb.dtype and va.shape == vb.shape and va.tobytes() == vb.tobytes()
        elif isinstance(va, dict) and va and isinstance(next(iter(va.values())), np.ndarray):
            same = va.keys() == vb.keys() and all(va[k].tobytes() == vb[k].tobytes() for k in va)
        else:
            same = va == vb
        if not same:
            bad.append(key)
    return bad


@pytest.fixture(scope="module")
def outcomes() -> dict[str, tuple[dict[str, Any], dict[str, Any]]]:
    names = list(CASES)
    ths = pmap(_thresholds, [(c,) for c in names])
    runs = pmap(_run, [(c, th, ref) for c, th in zip(names, ths, strict=True)
                       for ref in (False, True)])
    return {c: (runs[2 * n], runs[2 * n + 1]) for n, c in enumerate(names)}


@pytest.mark.timeout(240)
@pytest.mark.parametrize("case", list(CASES))
def test_batch_equals_reference(case: str,
                                outcomes: dict[str, tuple[dict[str, Any], dict[str, Any]]]) -> None:
    batch, ref = outcomes[case]
    assert batch["engine"]["path"] == "batch" and ref["engine"]["path"] == "reference"
    assert _differences(batch, ref) == []
    # It batched: most robot-steps were arrays, and the decisions went to the Brains.
    eng = batch["engine"]
    assert eng["brain_steps"] < 0.6 * eng["robot_steps"], eng
    if ref["isolations"] or ref["notes"]:
        assert eng["brain_steps"] > 0


@pytest.mark.timeout(240)
def test_the_cases_decide(outcomes: dict[str, tuple[dict[str, Any], dict[str, Any]]]) -> None:
    """The comparison covers decisions: isolations, resizes, healing, netem's drops (loss,
    a link down, full queues)."""
    ref = {c: r for c, (_, r) in outcomes.items()}
    assert all(ref[c]["isolations"] for c in CASES if c not in ("simulation", "unicycle"))
    assert any(v["dropped"] for v in ref["unicycle"]["counters"].values())
    assert ref["experiment"]["resizes"] and ref["line"]["resizes"]
    assert any(n.kind == "healed" for n in ref["heal_bursts"]["notes"])
    assert any(v["dropped"] for v in ref["two_faults_net"]["counters"].values())
    assert any(v["tail_drops"] for v in ref["two_faults_net"]["counters"].values())
    assert any(v["dropped_down"] for v in ref["heal_bursts"]["counters"].values())
    assert not np.allclose(ref["simulation"]["phi_hat"][2], 0.0)
    # Robot 1, excluded, learnt the verdicts on 4: it relayed (Brain._relay_step).
    relay = ref["relay"]
    assert relay["1.excluded_at"] is not None and 4 in relay["1.known"]
    assert {r.removed for r in relay["resizes"]} == {1, 4}
    assert ref["cut_ring"]["3.unreachable"] and ref["cut_ring"]["1.unreachable"]
    assert any(row[0][0] for row in ref["link_down"]["trail"])  # robot 1: link 1-2 down


@pytest.mark.timeout(240)
def test_the_comparison_sees_a_batch_that_decides(monkeypatch: pytest.MonkeyPatch) -> None:
    """With its residual screen off, the batch misses the decisions, and the comparison says
    so: the equality above is not vacuous."""
    th = _thresholds("experiment")
    ref = _run("experiment", th, True)
    # mu^2 (1 - _SCREEN) far above any residual: no residual is ever near its threshold
    monkeypatch.setattr(batch_module, "_SCREEN", -1e9)
    blind = _run("experiment", th, False)
    assert "isolations" in _differences(blind, ref)


@pytest.mark.timeout(240)
def test_fork_drop_and_recorder_on_the_batch() -> None:
    """What sweeps and calibrations do between and during advances: a fork continued, a
    ``Brain.drop``, a recorder reading residuals every step; the same as the reference."""
    case = "experiment"
    th = _thresholds(case)
    sc = _scenario(*CASES[case])
    sc = sc.model_copy(update={"faults": ()})
    seen: dict[bool, list[float]] = {False: [], True: []}
    outs = {}
    for reference in (False, True):
        run = InProcessRun(sc, th, sc.seed, reference=reference, record_truth=False)
        run.advance(until=300)

        def look(t: float, brains: dict[int, Brain], r: bool = reference) -> None:
            seen[r].append(float(brains[2].residual_norms().sum()))

        twin = run.fork(recorder=Recorder(look))
        for i in sc.ids:
            if i != 4:
                twin.brains[i].drop(4, twin.t)
        twin.advance(until=700)
        run.advance()
        outs[reference] = (_outcome(run), _outcome(twin))
        assert twin.resizes and all(r.removed == 4 for r in twin.resizes)
    assert _differences(outs[False][0], outs[True][0]) == []
    assert _differences(outs[False][1], outs[True][1]) == []
    assert seen[False] == seen[True] and len(seen[False]) == 400


@pytest.mark.timeout(240)
def test_a_recorder_that_decides_is_seen_by_the_batch() -> None:
    """A recorder that changes a decision in the middle of an advance (a drill's
    ``force_isolation``): the batch reads the Brains again, and the run is the reference's."""
    case = "experiment"
    th = _thresholds(case)
    sc = _scenario(*CASES[case]).model_copy(update={"faults": (), "duration": 8.0})
    outs = []
    for reference in (False, True):
        forced: list[float] = []

        def force(t: float, brains: dict[int, Brain], forced: list[float] = forced) -> None:
            if not forced and t >= 4.0:
                forced.append(t)
                brains[1].force_isolation(3, t)

        run = InProcessRun(sc, th, sc.seed, recorder=Recorder(force), reference=reference)
        run.advance()
        outs.append(_outcome(run))
    assert outs[1]["resizes"], "the forced isolation must lead to a resize"
    assert _differences(outs[0], outs[1]) == []


@pytest.mark.timeout(240)
@pytest.mark.parametrize("case", ["experiment", "simulation"])
def test_a_recording_on_the_batch_is_the_references(case: str) -> None:
    """``--record`` on the batch: every recorded array (measurements, inputs, phi_hat,
    residuals, x_hat, the inbox steps), t_fault, the link samples and the decisions are
    the reference's recording, byte for byte: from the batch's arrays while every robot is
    in them, from the brains after (a resize), and with local faults noticed (simulation)."""
    th = _thresholds(case)
    sc = _scenario(*CASES[case])
    recs = {}
    for reference in (False, True):
        trace = RunTrace(sc.ids, sc.dim, sc.dt, round(sc.duration / sc.dt))
        res = run_inprocess(sc, th, sink=trace, reference=reference)
        recs[reference] = from_inprocess(sc, res, trace, th)
        assert res.engine["path"] == ("reference" if reference else "batch")
    batch, ref = recs[False], recs[True]
    if case == "experiment":
        assert ref.isolations and ref.resizes
    else:
        assert {i for i, tr in ref.robots.items() if tr.t_fault is not None} >= {2, 4}
    assert {i: tr.t_fault for i, tr in batch.robots.items()} == {
        i: tr.t_fault for i, tr in ref.robots.items()}
    assert bytes(_arrays(batch)) == bytes(_arrays(ref))
    assert batch.link_samples == ref.link_samples
    assert (batch.isolations, batch.resizes, batch.brain_notes, batch.team_members) == (
        ref.isolations, ref.resizes, ref.brain_notes, ref.team_members)


def test_the_summary_says_which_path_ran() -> None:
    sc = _scenario(*CASES["line"]).model_copy(update={"duration": 0.5})
    th = {i: Thresholds(dict.fromkeys(sc.ids, math.inf), {}, 0.0) for i in sc.ids}
    fast = summarise(sc, run_inprocess(sc, th))["engine"]
    slow = summarise(sc, run_inprocess(sc, th, reference=True))["engine"]
    assert fast["path"] == "batch" and fast["robot_steps"] == 50 * len(sc.ids)
    assert slow == {"path": "reference", "why": "asked for"}
    # The radio (its losses follow the true positions) runs on the reference, which says so.
    radio = load_scenario(ROOT / "scenarios" / "khepera.toml").model_copy(update={"duration": 0.3})
    assert radio.network.radio is not None
    th = {i: Thresholds(dict.fromkeys(radio.ids, math.inf), {}, 0.0) for i in radio.ids}
    eng = summarise(radio, run_inprocess(radio, th))["engine"]
    assert eng["path"] == "reference" and "[network.radio]" in eng["why"]
