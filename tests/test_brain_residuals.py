"""Residual decoupling (22)-(23): a fault on robot l moves no residual about k != l.

Block k of every estimate evolves by consensus on block k alone, corrected only at robot k,
and u_hat_k depends on x_hat_k alone; the plant draws the same noise whatever the faults.
So with one seed, the run where robot 5 stops and the fault-free run must give the very
same residuals about robots 1..4 at every robot, step for step, until a resize changes the
vectors; only the residuals about robot 5 differ, and they grow.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from fdir.agents.brain import Brain, Thresholds
from fdir.cli.engine.inprocess import Recorder, RunResult, run_inprocess
from fdir.cli.scenario.model import Scenario, load_scenario
from fdir.cli.study.calibrate import resolve_thresholds

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"
STOP_AT = 60.0

# (run, times recorded while every brain holds five blocks, residual norms per such step)
Residuals = tuple[RunResult, list[float], list[np.ndarray]]


def _residuals(
    sc: Scenario, thresholds: dict[int, Thresholds], seed: int
) -> Residuals:
    times: list[float] = []
    rows: list[np.ndarray] = []

    def record(t: float, brains: dict[int, Brain]) -> None:
        if all(len(b.members) == 5 for b in brains.values()):
            times.append(t)
            rows.append(np.stack([brains[i].residual_norms() for i in sorted(brains)]))

    res = run_inprocess(sc, thresholds, seed=seed, recorder=Recorder(record), record_truth=False)
    return res, times, rows


@pytest.fixture(scope="module")
def pair() -> tuple[Residuals, Residuals]:
    base = load_scenario(SCENARIOS / "paper_experiment.toml")
    thresholds = resolve_thresholds(base)
    short = base.model_copy(update={"duration": 90.0})
    faulty = short.model_copy(update={"faults": base.faults})
    free = short.model_copy(update={"faults": ()})
    assert [f.label for f in faulty.faults] == ["5:stop@60"]
    return _residuals(faulty, thresholds, 7), _residuals(free, thresholds, 7)


def test_stop_of_robot_5_leaves_every_other_residual_unchanged(pair: tuple[Residuals, Residuals]) -> None:
    (res_f, t_f, r_f), (_, t_0, r_0) = pair
    assert res_f.resizes, "robot 5 should have been excluded within 90 s"
    first_resize = min(r.t for r in res_f.resizes)
    n = len(t_f)  # steps recorded while every brain still holds five blocks
    assert t_0[:n] == t_f
    assert t_f[-1] < first_resize and t_f[-1] > STOP_AT + 10.0
    a = np.stack(r_f)[:, :, :4]  # (step, robot i, about k = 1..4)
    b = np.stack(r_0[:n])[:, :, :4]
    assert np.abs(a - b).max() <= 1e-12


def test_residual_about_the_stopped_robot_grows(pair: tuple[Residuals, Residuals]) -> None:
    (_, t_f, r_f), (_, _, r_0) = pair
    times = np.array(t_f)
    a = np.stack(r_f)[:, :, 4]  # (step, robot i) about robot 5
    b = np.stack(r_0[: len(t_f)])[:, :, 4]
    before = times < STOP_AT
    np.testing.assert_array_equal(a[before], b[before])
    window = (times > STOP_AT + 5.0) & (times < STOP_AT + 10.0)
    settled = times > 20.0  # past the observer's initial transient
    free_max = b[settled].max(axis=0)
    # Robots 1..4 see robot 5's residual far above anything fault-free running shows there;
    # robot 5's own, dominated by its measurement noise, still goes above its fault-free max.
    assert np.all(a[window].max(axis=0)[:4] > 3.0 * free_max[:4])
    assert a[window].max(axis=0)[4] > free_max[4]


def test_fault_free_isolates_nobody_with_the_same_thresholds(pair: tuple[Residuals, Residuals]) -> None:
    _, (res_0, _, _) = pair
    assert res_0.isolations == []
