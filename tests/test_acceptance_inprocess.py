"""In-process runs end to end: lockstep semantics, determinism, and the paper's outcomes.

The acceptance runs (marked slow, still run by default) go through the runner API, as
`fdir run` does: fdir.cli.study.calibrate.resolve_thresholds + fdir.cli.engine.inprocess.run_inprocess +
fdir.cli.study.summary.summarise. Calibrations land in the session's private cache (conftest.py), so
each distinct scenario is calibrated once per session.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fdir.agents.brain import Brain, Thresholds
from fdir.agents.topology import TopologyKind
from fdir.cli.engine.inprocess import Recorder, RunResult, run_inprocess
from fdir.cli.scenario.build import Streams, initial_positions, make_brain
from fdir.cli.scenario.model import Scenario, load_scenario
from fdir.cli.scenario.overrides import apply_overrides
from fdir.cli.study.calibrate import cached_calibration, resolve_thresholds
from fdir.cli.study.summary import summarise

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


# ---- the module's runs: two pools for every seeded run below ---------------------------------
#
# The calibrations of the scenarios below run side by side on a process pool (each in one
# worker), then every run of every test below on a second one, so both cores stay busy
# from the first calibration to the last run (one pool per test left a core idle at the end
# of each, and computed the determinism test's runs a second time). The runs are seeded:
# where they ran does not change them.

SEEDS = range(20)

#: The experiment is 160 s long; every check below is settled by 110 s (the last resize,
#: Delta_d,max after the last isolation, comes before 85 s; the task error is over the last
#: 20 s, after it), so the runs end there. The thresholds are the 160 s scenario's.
EXPERIMENT_S = 110.0

#: Seeds whose whole runs (states, times, residual errors) the determinism test compares;
#: the first of them is run twice.
REPEAT = (11, 12)

VARIANT_SEEDS = (0, 1)

#: The first test to ask for ``runs`` computes them all (about 200 s of CPU on the two
#: cores): generous, since beside other work (a load average of 25-30) it took over 20 min.
RUNS_TIMEOUT = 2400

VARIANTS: dict[str, tuple[dict[str, Any], int]] = {
    "star of 6, a leaf stops": (
        {"robots": 6, "topology": TopologyKind.STAR, "faults": ["4:stop@60"]}, 4),
    "line, an end stops": ({"topology": TopologyKind.LINE, "faults": ["5:stop@60"]}, 5),
    "complete": ({"topology": TopologyKind.COMPLETE, "faults": ["2:stop@60"]}, 2),
    "dim 3": ({"dim": 3, "faults": ["5:stop@60"]}, 5),
}


def variant(label: str) -> Scenario:
    sc = apply_overrides(experiment(), clear_faults=True, duration=110.0,
                         **VARIANTS[label][0])
    # Calibrated on 3 fault-free runs of 110 s rather than the file's 6 of 160 s, to keep the
    # suite short (a --duration alone keeps the file's horizon).
    return sc.with_overrides(**{"thresholds.seeds": 3, "thresholds.duration": 110.0})


def thresholds_of(sc: Scenario, cache: str) -> dict[int, Thresholds]:
    """``resolve_thresholds(sc)``, calibrating in this one process (a pool task: several
    scenarios' calibrations share the cores; the result does not depend on the jobs), into
    the session's cache ``cache``, where later tests find it."""
    os.environ["FDIR_CACHE"] = cache  # the worker may have started under another test's
    cached_calibration(sc, jobs=1)
    return resolve_thresholds(sc)


Run = tuple[dict[str, Any], dict[int, tuple[int, ...]], RunResult | None]


def job(sc: Scenario, seed: int, th: dict[int, Thresholds], keep: bool) -> Run:
    """One run: its summary, each robot's final members, and (``keep``) the whole result."""
    s, res = run(sc, seed, th)
    return s, {i: tuple(m) for i, m in res.final_members.items()}, res if keep else None


@pytest.fixture(scope="module")
def runs(fdir_cache: Path) -> dict[str, list[Run]]:
    """Scenario name (``experiment``, ``paper_sim``, a variant's label) -> its runs, seed by
    seed; then ``<name>/repeat``: the first REPEAT seed once more."""
    # The dearest calibrations first (6 runs of 160 s, 6 of 80 s, then 3 of 110 s each), so
    # the two workers end together.
    scenarios = {
        "experiment": experiment(),
        "paper_sim": paper_sim(),
        **{label: variant(label) for label in VARIANTS},
    }
    th = dict(zip(scenarios, pmap(thresholds_of, [(sc, str(fdir_cache))
                                                   for sc in scenarios.values()]),
                  strict=True))
    short = scenarios["experiment"].model_copy(update={"duration": EXPERIMENT_S})
    plan: list[tuple[str, tuple[Scenario, int, dict[int, Thresholds], bool]]] = []
    for label in VARIANTS:  # runs of 110 s, two of 6 robots or in 3-D: the dearest first
        plan += [(label, (scenarios[label], seed, th[label], False)) for seed in VARIANT_SEEDS]
    for name, sc in (("experiment", short), ("paper_sim", scenarios["paper_sim"])):
        plan += [(name, (sc, seed, th[name], seed in REPEAT)) for seed in SEEDS]
        plan.append((f"{name}/repeat", (sc, REPEAT[0], th[name], True)))
    out: dict[str, list[Run]] = {}
    for (name, _), r in zip(plan, pmap(job, [args for _, args in plan]), strict=True):
        out.setdefault(name, []).append(r)
    return out


def experiment_summaries(runs: dict[str, list[Run]]) -> list[dict[str, Any]]:
    return [s for s, _, _ in runs["experiment"]]


# ---- determinism ---------------------------------------------------------------------------


def _without_timing(s: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in s.items() if k not in ("wall_s", "rtf")}


@pytest.mark.timeout(RUNS_TIMEOUT)
@pytest.mark.parametrize("which", ["paper_sim", "experiment"])
def test_one_seed_gives_one_run(which: str, runs: dict[str, list[Run]]) -> None:
    """Seed 11 twice (in the pool's processes, wherever each ran): the very same run, to the
    last bit; seed 12: another run."""
    by_seed = {s["seed"]: (s, res) for s, _, res in runs[which] if res is not None}
    (s1, r1), (s3, r3) = by_seed[REPEAT[0]], by_seed[REPEAT[1]]
    [(s2, _, r2)] = runs[f"{which}/repeat"]
    assert r1 is not None and r2 is not None and r3 is not None
    assert _without_timing(s1) == _without_timing(s2)
    np.testing.assert_array_equal(r1.x, r2.x)
    np.testing.assert_array_equal(r1.times, r2.times)
    assert r1.isolations == r2.isolations and r1.resizes == r2.resizes
    assert r1.phi_err.keys() == r2.phi_err.keys()
    for k in r1.phi_err:
        np.testing.assert_array_equal(r1.phi_err[k][1], r2.phi_err[k][1])
    if which == "experiment":
        assert s1["isolations"], "the comparison should cover isolation decisions"
    assert not np.array_equal(r1.x, r3.x)
    assert _without_timing(s1) != _without_timing(s3)


# ---- acceptance: the paper's experiment (Section VI) ----------------------------------------


@pytest.mark.slow
@pytest.mark.timeout(RUNS_TIMEOUT)
def test_experiment_every_healthy_robot_isolates_robot_5(runs: dict[str, list[Run]]) -> None:
    assert [s["seed"] for s in experiment_summaries(runs)] == list(SEEDS)
    for s in experiment_summaries(runs):
        seed = s["seed"]
        by = {d["by"] for d in s["isolations"] if d["robot"] == 5}
        assert by >= {1, 2, 3, 4}, (seed, s["isolations"])
        assert {d["robot"] for d in s["isolations"]} == {5}, (seed, s["isolations"])
        assert s["false_alarms"] == [] and s["missed"] == [], seed
        assert all(d["t"] > 60.0 for d in s["isolations"]), seed
        assert s["final_members"] == {str(i): [1, 2, 3, 4] for i in (1, 2, 3, 4)}, seed


@pytest.mark.slow
@pytest.mark.timeout(RUNS_TIMEOUT)
def test_experiment_robots_not_connected_to_5_isolate_it(runs: dict[str, list[Run]]) -> None:
    topo = experiment().topology()
    assert topo.neighbours(5) == (1, 4)  # so 2 and 3 only ever hear 1, 3 / 2, 4
    for s in experiment_summaries(runs):
        by = {d["by"] for d in s["isolations"] if d["robot"] == 5}
        assert {2, 3} <= by, s["seed"]


@pytest.mark.slow
@pytest.mark.timeout(RUNS_TIMEOUT)
def test_experiment_resizes_delta_d_max_after_each_detection(
    runs: dict[str, list[Run]],
) -> None:
    for s in experiment_summaries(runs):
        t_d = {d["by"]: d["t"] for d in s["isolations"] if d["robot"] == 5}
        resized = {r["robot"]: r for r in s["resizes"]}
        assert set(resized) == {1, 2, 3, 4}, s["seed"]
        for i, r in resized.items():
            assert r["removed"] == 5 and r["members"] == [1, 2, 3, 4]
            assert r["t"] == pytest.approx(t_d[i] + 18.0, abs=0.011)
            assert r["t"] < EXPERIMENT_S - 20.0  # the task error's window comes after it


@pytest.mark.slow
@pytest.mark.timeout(RUNS_TIMEOUT)
def test_experiment_task_errors_after_the_resize(runs: dict[str, list[Run]]) -> None:
    for s in experiment_summaries(runs):
        te = s["task_error"]
        assert te["centroid_rms"] < 0.05 and te["formation_rms"] < 0.05, (s["seed"], te)


# ---- acceptance: the paper's simulation (Section V) -----------------------------------------


@pytest.mark.slow
@pytest.mark.timeout(RUNS_TIMEOUT)
def test_paper_sim_compensates_both_faults_and_isolates_nobody(
    runs: dict[str, list[Run]],
) -> None:
    sims = [s for s, _, _ in runs["paper_sim"]]
    assert [s["seed"] for s in sims] == list(SEEDS)
    assert all(s["duration_s"] == paper_sim().duration for s in sims)
    for seed, s in zip(SEEDS, sims, strict=True):
        assert s["isolations"] == [] and s["resizes"] == [], (seed, s["isolations"])
        assert set(s["phi_hat_rms"]) == {"1", "2"}
        for robot, rms in s["phi_hat_rms"].items():
            assert len(rms) == 2 and max(rms) <= 0.05, (seed, robot, rms)
        te = s["task_error"]
        assert te["centroid_rms"] < 0.05 and te["formation_rms"] < 0.05, (seed, te)


# ---- acceptance: variants -------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.timeout(RUNS_TIMEOUT)
@pytest.mark.parametrize("label", list(VARIANTS))
def test_variants(label: str, runs: dict[str, list[Run]]) -> None:
    faulty = VARIANTS[label][1]
    sc = variant(label)
    healthy = [i for i in sc.ids if i != faulty]
    assert [s["seed"] for s, _, _ in runs[label]] == list(VARIANT_SEEDS)
    for seed, (s, final_members, _) in zip(VARIANT_SEEDS, runs[label], strict=True):
        by = {d["by"] for d in s["isolations"] if d["robot"] == faulty}
        assert by >= set(healthy), (label, seed, s["isolations"])
        assert s["false_alarms"] == [], (label, seed)
        assert {d["robot"] for d in s["isolations"]} == {faulty}, (label, seed)
        for i in healthy:
            assert list(final_members[i]) == healthy, (label, seed, i)
        te = s["task_error"]
        assert te["centroid_rms"] < 0.05 and te["formation_rms"] < 0.05, (label, seed, te)
