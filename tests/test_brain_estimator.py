"""Local fault accommodation (15)-(18): phi_hat estimates a recoverable fault and cancels it.

phi_hat_i = G^{-1} (e_i + K int_{t_f}^t e_i), e_i = x_{i,m} - z_i, low-passed with time
constant ``phi_filter_tau``; 0 before the instant t_f at which robot i notices the fault.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from fdir.agents.brain import Brain
from fdir.agents.formation import CentroidPath
from fdir.cli.engine.inprocess import Recorder, RunResult, run_inprocess
from fdir.cli.scenario.model import Scenario

from tests._brains import never

BIAS = (0.12, -0.08)
T_FAULT = 20.0
ROBOT = 2

# (run, times, phi_hat of ROBOT per step, t_fault per robot at the end)
Run = tuple[RunResult, np.ndarray, np.ndarray, dict[int, float | None]]


def _scenario(sigma: float, tau: float, **extra: Any) -> Scenario:
    return Scenario.model_validate(
        {
            "duration": 50.0,
            "team": {"robots": 4, "topology": "ring"},
            "noise": {"sigma": sigma},
            "gains": {"phi_filter_tau": tau},
            "formation": {"side": 0.42},
            "path": {"kind": "sine", "velocity": [0.05, 0.0], "amplitude": 0.5},
            "faults": [{"robot": ROBOT, "kind": "bias", "t_start": T_FAULT, "value": list(BIAS)}],
            **extra,
        }
    )


def _run(sc: Scenario, seed: int = 4) -> Run:
    times: list[float] = []
    phi: list[np.ndarray] = []

    def record(t: float, brains: dict[int, Brain]) -> None:
        times.append(t)
        phi.append(brains[ROBOT].phi_hat.copy())
        t_fault.update({i: b.t_fault for i, b in brains.items()})

    t_fault: dict[int, float | None] = {}
    res = run_inprocess(
        sc, {i: never(sc.ids) for i in sc.ids}, seed=seed, recorder=Recorder(record)
    )
    return res, np.array(times), np.array(phi), t_fault


@pytest.fixture(scope="module")
def filtered() -> Run:
    return _run(_scenario(0.01, 0.3))


@pytest.fixture(scope="module")
def unfiltered() -> Run:
    return _run(_scenario(0.01, 0.0))


def test_only_the_faulty_robot_notices_a_local_fault_soon_after_it(filtered: Run) -> None:
    _, _, _, t_fault = filtered
    t_f = t_fault[ROBOT]
    assert t_f is not None and T_FAULT <= t_f < T_FAULT + 1.0
    assert all(t_fault[i] is None for i in t_fault if i != ROBOT)


def test_phi_hat_is_zero_before_t_f(filtered: Run) -> None:
    _, times, phi, t_fault = filtered
    t_f = t_fault[ROBOT]
    assert t_f is not None
    before = times < t_f
    assert before.sum() > 1000
    np.testing.assert_array_equal(phi[before], 0.0)
    assert np.abs(phi[times >= t_f + 1.0]).max() > 0.05


def test_constant_bias_is_estimated_with_noise(filtered: Run) -> None:
    res, times, phi, _ = filtered
    settled = times >= T_FAULT + 5.0
    err = phi[settled] - np.array(BIAS)
    rms = np.sqrt((err**2).mean(axis=0))
    assert np.all(rms < 0.05), rms
    np.testing.assert_allclose(phi[settled].mean(axis=0), BIAS, atol=0.01)
    # The runner reports the same tracking error (phi_hat - phi from t_start + 5 s).
    t_from, rec = res.phi_err[ROBOT]
    assert t_from == pytest.approx(T_FAULT + 5.0)
    seg = rec[round(t_from / 0.01) :]
    np.testing.assert_allclose(np.sqrt((seg**2).mean(axis=0)), rms, rtol=0.05)


def test_bias_is_compensated_so_the_robot_keeps_its_slot(filtered: Run) -> None:
    res, _, _, _ = filtered
    sc = res.scenario
    path = CentroidPath(sc.path, 2)
    k = len(res.times) - 1
    c, _ = path(float(res.times[k]))
    slot = c + sc.formation.offsets(4, 2)[ROBOT - 1]
    assert np.linalg.norm(res.x[k, ROBOT - 1] - slot) < 0.03


def test_the_filter_reduces_noise_on_phi_hat(filtered: Run, unfiltered: Run) -> None:
    _, t1, p1, _ = filtered
    _, t0, p0, _ = unfiltered
    rms1 = np.sqrt(((p1[t1 >= T_FAULT + 5.0] - BIAS) ** 2).mean(axis=0))
    rms0 = np.sqrt(((p0[t0 >= T_FAULT + 5.0] - BIAS) ** 2).mean(axis=0))
    # docs/scheme.md §5: G^-1 = 20 passes about 0.2 m/s of noise straight into an unfiltered phi_hat.
    assert np.all(rms0 > 0.1), rms0
    assert np.all(rms1 < 0.3 * rms0), (rms1, rms0)


def test_noise_free_estimate_converges_to_the_bias() -> None:
    _, times, phi, _ = _run(_scenario(0.0, 0.3))
    late = times >= T_FAULT + 20.0
    np.testing.assert_allclose(phi[late], np.broadcast_to(BIAS, phi[late].shape), atol=1e-4)


@pytest.mark.parametrize("seed", range(8))
def test_no_healthy_robot_notices_a_local_fault_at_start_up(seed: int) -> None:
    """z starts at one noisy measurement; that initial offset must not read as a fault.

    Before the fix, a third of healthy robot-runs set t_f within their first 0.2 s.
    """
    sc = _scenario(0.01, 0.3).model_copy(update={"faults": (), "duration": 4.0})
    _, _, phi, t_fault = _run(sc, seed=seed)
    assert t_fault == dict.fromkeys(sc.ids)
    np.testing.assert_array_equal(phi, 0.0)
