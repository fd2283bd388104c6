"""In-process runs end to end: lockstep semantics, determinism, and the paper's outcomes.

The acceptance runs (marked slow, still run by default) go through the runner API, as
`fdir run` does: fdir.cli.scenario.calibrate.resolve_thresholds + fdir.cli.runners.inprocess.run_inprocess +
fdir.cli.runners.summary.summarise. Calibrations land in the session's private cache (conftest.py), so
each distinct scenario is calibrated once per session.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fdir.agents.brain import Brain, Thresholds
from fdir.agents.topology import TopologyKind
from fdir.cli.runners.inprocess import Recorder, RunResult, run_inprocess
from fdir.cli.runners.summary import summarise
from fdir.cli.scenario.build import Streams, initial_positions, make_brain
from fdir.cli.scenario.calibrate import resolve_thresholds
from fdir.cli.scenario.model import Scenario, load_scenario
from fdir.cli.scenario.overrides import apply_overrides

from tests._brains import lockstep
from tests._pool import pmap

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def experiment() -> Scenario:
    return load_scenario(SCENARIOS / "paper_experiment.toml")


def paper_sim() -> Scenario:
    return load_scenario(SCENARIOS / "paper_sim.toml")


def run(
    sc: Scenario, seed: int, thresholds: dict[int, Thresholds] | None = None
) -> tuple[dict[str, Any], RunResult]:
    th = resolve_thresholds(sc) if thresholds is None else thresholds
    res = run_inprocess(sc, th, seed=seed)
    return summarise(sc, res), res


def never(sc: Scenario) -> dict[int, Thresholds]:
    return {i: Thresholds(dict.fromkeys(sc.ids, math.inf), {}, 0.0) for i in sc.ids}


# ---- lockstep semantics --------------------------------------------------------------------


def test_runner_is_jacobi_lockstep() -> None:
    """Every robot stepping at t sees its neighbours' estimates for t, whatever its place in
    the loop: the runner equals a hand-written lockstep loop to the last bit (noise-free)."""
    sc = experiment().with_overrides(**{"noise.sigma": 0.0, "duration": 1.0})
    seed = 5
    seen: dict[int, np.ndarray] = {}

    def record(t: float, brains: dict[int, Brain]) -> None:
        seen.update({i: b.y_hat.copy() for i, b in brains.items()})

    run_inprocess(sc, never(sc), seed=seed, recorder=Recorder(record))

    topo = sc.topology()
    x = initial_positions(sc, Streams.from_seed(seed).start)
    brains = {i: make_brain(sc, topo, i, never(sc)[i], x[p]) for p, i in enumerate(topo.ids)}
    for k in range(round(sc.duration / sc.dt)):
        x, _ = lockstep(brains, x, k * sc.dt, sc.dt)
    for i in topo.ids:
        np.testing.assert_allclose(seen[i], brains[i].y_hat, rtol=0, atol=1e-13)


# ---- determinism ---------------------------------------------------------------------------


def _without_timing(s: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in s.items() if k not in ("wall_s", "rtf")}


@pytest.mark.timeout(600)
@pytest.mark.parametrize(("which", "duration"), [("paper_sim", 50.0), ("paper_experiment", 70.0)])
def test_one_seed_gives_one_run(which: str, duration: float) -> None:
    base = paper_sim() if which == "paper_sim" else experiment()
    th = resolve_thresholds(base)
    sc = base.model_copy(update={"duration": duration})
    s1, r1 = run(sc, 11, th)
    s2, r2 = run(sc, 11, th)
    assert _without_timing(s1) == _without_timing(s2)
    np.testing.assert_array_equal(r1.x, r2.x)
    np.testing.assert_array_equal(r1.times, r2.times)
    assert r1.isolations == r2.isolations and r1.resizes == r2.resizes
    assert r1.phi_err.keys() == r2.phi_err.keys()
    for k in r1.phi_err:
        np.testing.assert_array_equal(r1.phi_err[k][1], r2.phi_err[k][1])
    if which == "paper_experiment":
        assert s1["isolations"], "the comparison should cover isolation decisions"
    s3, r3 = run(sc, 12, th)
    assert not np.array_equal(r1.x, r3.x)
    assert _without_timing(s1) != _without_timing(s3)


# ---- acceptance: the paper's experiment (Section VI) ----------------------------------------

SEEDS = range(20)


#: The experiment is 160 s long; every check below is settled by 110 s (the last resize,
#: Delta_d,max after the last isolation, comes before 85 s; the task error is over the last
#: 20 s, after it), so the runs end there. The thresholds are the 160 s scenario's.
EXPERIMENT_S = 110.0


@pytest.fixture(scope="module")
def experiment_runs() -> list[dict[str, Any]]:
    sc = experiment()
    th = resolve_thresholds(sc)
    short = sc.model_copy(update={"duration": EXPERIMENT_S})
    return pmap(summary_of, [(short, seed, th) for seed in SEEDS])


def summary_of(sc: Scenario, seed: int, th: dict[int, Thresholds]) -> dict[str, Any]:
    return run(sc, seed, th)[0]


def summary_and_members(
    sc: Scenario, seed: int, th: dict[int, Thresholds]
) -> tuple[dict[str, Any], dict[int, tuple[int, ...]]]:
    s, res = run(sc, seed, th)
    return s, {i: tuple(m) for i, m in res.final_members.items()}


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_experiment_every_healthy_robot_isolates_robot_5(
    experiment_runs: list[dict[str, Any]],
) -> None:
    for s in experiment_runs:
        seed = s["seed"]
        by = {d["by"] for d in s["isolations"] if d["robot"] == 5}
        assert by >= {1, 2, 3, 4}, (seed, s["isolations"])
        assert {d["robot"] for d in s["isolations"]} == {5}, (seed, s["isolations"])
        assert s["false_alarms"] == [] and s["missed"] == [], seed
        assert all(d["t"] > 60.0 for d in s["isolations"]), seed
        assert s["final_members"] == {str(i): [1, 2, 3, 4] for i in (1, 2, 3, 4)}, seed


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_experiment_robots_not_connected_to_5_isolate_it(
    experiment_runs: list[dict[str, Any]],
) -> None:
    topo = experiment().topology()
    assert topo.neighbours(5) == (1, 4)  # so 2 and 3 only ever hear 1, 3 / 2, 4
    for s in experiment_runs:
        by = {d["by"] for d in s["isolations"] if d["robot"] == 5}
        assert {2, 3} <= by, s["seed"]


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_experiment_resizes_delta_d_max_after_each_detection(
    experiment_runs: list[dict[str, Any]],
) -> None:
    for s in experiment_runs:
        t_d = {d["by"]: d["t"] for d in s["isolations"] if d["robot"] == 5}
        resized = {r["robot"]: r for r in s["resizes"]}
        assert set(resized) == {1, 2, 3, 4}, s["seed"]
        for i, r in resized.items():
            assert r["removed"] == 5 and r["members"] == [1, 2, 3, 4]
            assert r["t"] == pytest.approx(t_d[i] + 18.0, abs=0.011)
            assert r["t"] < EXPERIMENT_S - 20.0  # the task error's window comes after it


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_experiment_task_errors_after_the_resize(experiment_runs: list[dict[str, Any]]) -> None:
    for s in experiment_runs:
        te = s["task_error"]
        assert te["centroid_rms"] < 0.05 and te["formation_rms"] < 0.05, (s["seed"], te)


# ---- acceptance: the paper's simulation (Section V) -----------------------------------------


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_paper_sim_compensates_both_faults_and_isolates_nobody() -> None:
    sc = paper_sim()
    th = resolve_thresholds(sc)
    for seed, s in zip(SEEDS, pmap(summary_of, [(sc, seed, th) for seed in SEEDS]), strict=True):
        assert s["isolations"] == [] and s["resizes"] == [], (seed, s["isolations"])
        assert set(s["phi_hat_rms"]) == {"1", "2"}
        for robot, rms in s["phi_hat_rms"].items():
            assert len(rms) == 2 and max(rms) <= 0.05, (seed, robot, rms)
        te = s["task_error"]
        assert te["centroid_rms"] < 0.05 and te["formation_rms"] < 0.05, (seed, te)


# ---- acceptance: variants -------------------------------------------------------------------

VARIANT_SEEDS = (0, 1)


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize(
    ("label", "overrides", "faulty"),
    [
        (
            "star of 6, a leaf stops",
            {"robots": 6, "topology": TopologyKind.STAR, "faults": ["4:stop@60"]},
            4,
        ),
        ("line, an end stops", {"topology": TopologyKind.LINE, "faults": ["5:stop@60"]}, 5),
        ("complete", {"topology": TopologyKind.COMPLETE, "faults": ["2:stop@60"]}, 2),
        ("dim 3", {"dim": 3, "faults": ["5:stop@60"]}, 5),
    ],
)
def test_variants(label: str, overrides: dict[str, Any], faulty: int) -> None:
    sc = apply_overrides(experiment(), clear_faults=True, duration=110.0, **overrides)
    # Calibrated on 3 fault-free runs rather than the file's 6, to keep the suite short.
    sc = sc.with_overrides(**{"thresholds.seeds": 3})
    healthy = [i for i in sc.ids if i != faulty]
    th = resolve_thresholds(sc)
    runs = pmap(summary_and_members, [(sc, seed, th) for seed in VARIANT_SEEDS])
    for seed, (s, final_members) in zip(VARIANT_SEEDS, runs, strict=True):
        by = {d["by"] for d in s["isolations"] if d["robot"] == faulty}
        assert by >= set(healthy), (label, seed, s["isolations"])
        assert s["false_alarms"] == [], (label, seed)
        assert {d["robot"] for d in s["isolations"]} == {faulty}, (label, seed)
        for i in healthy:
            assert list(final_members[i]) == healthy, (label, seed, i)
        te = s["task_error"]
        assert te["centroid_rms"] < 0.05 and te["formation_rms"] < 0.05, (label, seed, te)
