"""The plant (1), (3) and each fault's effect on motion and measurement, with exact numbers."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from fdir.plant.dynamics import Plant, PlantError
from fdir.plant.faults import FaultError, FaultKind, FaultSpec

DT = 0.25  # a power of two: Euler sums below are exact in floating point


def quiet(faults: tuple[FaultSpec, ...] = (), **kw: Any) -> Plant:
    """Two robots in the plane, no noise, starting at (0, 0) and (1, 1)."""
    x0 = np.array([[0.0, 0.0], [1.0, 1.0]])
    return Plant((1, 2), x0, 0.0, np.random.default_rng(0), faults, **kw)


def fault(kind: str, t_start: float = 1.0, robot: int = 1, **kw: Any) -> FaultSpec:
    return FaultSpec(robot=robot, kind=FaultKind(kind), t_start=t_start, **kw)


U = np.array([[0.5, -0.25], [0.125, 1.0]])


def step_at(p: Plant, t: float, u: np.ndarray = U) -> np.ndarray:
    """One step from t; returns the velocity the robots really moved with."""
    before = p.x
    p.step(t, DT, u)
    return (p.x - before) / DT


# ---- (1) healthy ---------------------------------------------------------------------------


def test_healthy_step_is_explicit_euler_exactly() -> None:
    p = quiet()
    p.step(0.0, DT, U)
    np.testing.assert_array_equal(p.x, np.array([[0.0, 0.0], [1.0, 1.0]]) + DT * U)
    np.testing.assert_array_equal(p.phi, np.zeros((2, 2)))
    np.testing.assert_array_equal(p.measure(0.25), p.x)  # sigma 0


def test_x_and_phi_are_copies() -> None:
    p = quiet()
    p.x[0, 0] = 99.0
    p.phi[0, 0] = 99.0
    assert p.x[0, 0] == 0.0 and p.phi[0, 0] == 0.0


# ---- each kind -----------------------------------------------------------------------------


def test_bias_adds_value_from_t_start_on_its_robot_only() -> None:
    # binary fractions keep phi = (u + b) - u exact
    p = quiet((fault("bias", 1.0, value=(0.125, -0.375)),))
    np.testing.assert_array_equal(step_at(p, 0.75), U)
    v = step_at(p, 1.0)
    np.testing.assert_array_equal(v[0], U[0] + [0.125, -0.375])
    np.testing.assert_array_equal(v[1], U[1])
    np.testing.assert_array_equal(p.phi, [[0.125, -0.375], [0.0, 0.0]])


def test_onset_follows_value_times_one_minus_exp() -> None:
    value, tau, t0 = (-0.2, 0.25), 0.9, 35.9
    p = quiet((fault("onset", t0, value=value, tau=tau),))
    for t in (35.0, 35.9, 36.8, 40.0):
        p.step(t, DT, U)
        expect = np.array(value) * (1 - math.exp(-(t - t0) / tau)) if t >= t0 else np.zeros(2)
        np.testing.assert_allclose(p.phi[0], expect, rtol=1e-12, atol=1e-15)
    # one tau after onset: 1 - 1/e of the final value
    p.step(t0 + tau, DT, U)
    np.testing.assert_allclose(p.phi[0], np.array(value) * (1 - math.exp(-1)), rtol=1e-12)


def test_ramp_grows_as_rate_times_elapsed() -> None:
    p = quiet((fault("ramp", 2.0, rate=(0.5, -1.0)),))
    for t, k in ((1.0, 0.0), (2.0, 0.0), (3.0, 1.0), (6.0, 4.0)):
        p.step(t, DT, U)
        np.testing.assert_array_equal(p.phi[0], [0.5 * k, -1.0 * k])


@pytest.mark.parametrize("seed", range(5))
def test_stop_really_stops_whatever_u(seed: int) -> None:
    rng = np.random.default_rng(seed)
    p = quiet((fault("stop", 1.0, robot=2),))
    p.step(0.0, DT, U)
    held = p.x[1].copy()
    for k in range(20):
        u = rng.normal(scale=10.0, size=(2, 2))
        p.step(1.0 + k * DT, DT, u)
        np.testing.assert_array_equal(p.x[1], held)
        np.testing.assert_array_equal(p.phi[1], -u[1])  # phi = -u
        np.testing.assert_array_equal(p.phi[0], 0.0)


def test_stuck_holds_the_last_input_commanded_before_t_start() -> None:
    p = quiet((fault("stuck", 1.0),))
    last = np.array([[0.3, 0.7], [0.0, 0.0]])
    p.step(0.5, DT, U)
    p.step(0.75, DT, last)  # the last command before t_start = 1
    for t in (1.0, 1.25, 5.0):
        v = step_at(p, t, np.array([[-4.0, 9.0], [0.5, 0.5]]))
        np.testing.assert_allclose(v[0], last[0], rtol=0, atol=1e-14)
        np.testing.assert_allclose(v[1], [0.5, 0.5], rtol=0, atol=1e-14)


def test_stuck_from_the_first_step_holds_zero() -> None:
    p = quiet((fault("stuck", 0.0),))
    np.testing.assert_array_equal(step_at(p, 0.0)[0], [0.0, 0.0])


def test_gain_scales_the_input() -> None:
    p = quiet((fault("gain", 1.0, gain=0.25),))
    np.testing.assert_array_equal(step_at(p, 1.0)[0], 0.75 * U[0])
    np.testing.assert_array_equal(p.phi[0], -0.25 * U[0])


def test_total_gain_loss_stops_the_robot() -> None:
    p = quiet((fault("gain", 1.0, gain=1.0),))
    np.testing.assert_array_equal(step_at(p, 1.0)[0], [0.0, 0.0])


def test_intermittent_switches_at_duty_times_period() -> None:
    # on for 0.5 s of every 2 s from t0 = 10
    p = quiet((fault("intermittent", 10.0, value=(1.0, 0.0), period=2.0, duty=0.25),))
    on = {
        9.75: False,
        10.0: True,
        10.25: True,
        10.5: False,
        11.75: False,
        12.0: True,
        12.25: True,
        12.5: False,
        100.0: True,
    }
    for t, expect_on in on.items():
        p.step(t, DT, U)
        assert p.phi[0, 0] == (1.0 if expect_on else 0.0), t


def test_intermittent_edges_survive_accumulated_step_times() -> None:
    # t built as k * 0.1 lands a hair off the edges; on for 0.3 s of every 1 s
    p = quiet((fault("intermittent", 0.0, value=(1.0, 0.0), period=1.0, duty=0.3),))
    pattern = []
    t = 0.0
    for _ in range(20):
        p.step(t, 0.1, U)
        pattern.append(p.phi[0, 0] == 1.0)
        t += 0.1
    assert pattern == [True] * 3 + [False] * 7 + [True] * 3 + [False] * 7


def test_intermittent_with_duty_one_is_always_on() -> None:
    p = quiet((fault("intermittent", 0.0, value=(1.0, 0.0), period=0.1, duty=1.0),))
    t = 0.0
    for _ in range(50):
        p.step(t, 0.01, U)
        assert p.phi[0, 0] == 1.0
        t += 0.01


def test_sensor_bias_offsets_the_measurement_not_the_motion() -> None:
    p = quiet((fault("sensor_bias", 1.0, robot=2, value=(0.5, -0.5)),))
    np.testing.assert_array_equal(p.measure(0.0), p.x)
    np.testing.assert_array_equal(step_at(p, 1.0), U)
    np.testing.assert_array_equal(p.phi, 0.0)
    m = p.measure(1.25)
    np.testing.assert_array_equal(m[0], p.x[0])
    np.testing.assert_array_equal(m[1], p.x[1] + [0.5, -0.5])


def test_t_end_ends_a_fault() -> None:
    p = quiet(
        (
            fault("bias", 1.0, t_end=2.0, value=(0.125, 0.0)),
            fault("sensor_bias", 1.0, t_end=2.0, value=(0.125, 0.0)),
        )
    )
    p.step(1.75, DT, U)
    assert p.phi[0, 0] == 0.125
    assert p.measure(1.75)[0, 0] == p.x[0, 0] + 0.125
    p.step(2.0, DT, U)
    assert p.phi[0, 0] == 0.0
    assert p.measure(2.0)[0, 0] == p.x[0, 0]
    assert p.active_faults(1.75) != [] and p.active_faults(2.0) == []


def test_faults_compose_in_start_order() -> None:
    b = (0.25, 0.0)
    gain_then_bias = quiet((fault("bias", 2.0, value=b), fault("gain", 1.0, gain=0.5)))
    np.testing.assert_array_equal(step_at(gain_then_bias, 3.0)[0], 0.5 * U[0] + b)
    bias_then_gain = quiet((fault("bias", 1.0, value=b), fault("gain", 2.0, gain=0.5)))
    np.testing.assert_array_equal(step_at(bias_then_gain, 3.0)[0], 0.5 * (U[0] + b))
    stop_then_bias = quiet((fault("stop", 1.0), fault("bias", 2.0, value=b)))
    np.testing.assert_array_equal(step_at(stop_then_bias, 3.0)[0], b)
    bias_then_stop = quiet((fault("bias", 1.0, value=b), fault("stop", 2.0)))
    np.testing.assert_array_equal(step_at(bias_then_stop, 3.0)[0], [0.0, 0.0])


# ---- saturation ----------------------------------------------------------------------------


def test_speed_limit_clips_the_command_norm() -> None:
    p = quiet(speed_limit=1.0)
    u = np.array([[3.0, 4.0], [0.3, 0.4]])
    v = step_at(p, 0.0, u)
    np.testing.assert_allclose(v, [[0.6, 0.8], [0.3, 0.4]], rtol=1e-15)
    np.testing.assert_allclose(p.phi, [[-2.4, -3.2], [0.0, 0.0]], rtol=1e-15, atol=1e-15)


def test_clipping_happens_before_additive_faults() -> None:
    p = quiet((fault("bias", 0.0, value=(0.5, 0.0)),), speed_limit=1.0)
    v = step_at(p, 0.0, np.array([[0.0, 2.0], [0.0, 0.0]]))
    np.testing.assert_allclose(v[0], [0.5, 1.0], rtol=1e-15)


def test_small_bias_is_recoverable_under_saturation() -> None:
    b = np.array([0.3, -0.4])
    p = quiet((fault("bias", 0.0, value=tuple(b)),), speed_limit=1.0)
    v = step_at(p, 0.0, np.array([-b, [0.0, 0.0]]))  # u = -phi_hat cancels it
    np.testing.assert_allclose(v[0], 0.0, atol=1e-15)


def test_big_bias_is_unrecoverable_under_saturation() -> None:
    b = np.array([1.2, -1.6])  # ||b|| = 2 > limit 1
    f = fault("bias", 0.0, value=tuple(b))
    assert f.expected == "compensate" and f.expected_with(1.0) == "isolate"
    p = quiet((f,), speed_limit=1.0)
    rng = np.random.default_rng(3)
    best = math.inf
    for u0 in [-b, -b / 2, -10 * b, *rng.normal(scale=3.0, size=(200, 2))]:
        v = step_at(p, 0.0, np.array([u0, [0.0, 0.0]]))
        best = min(best, float(np.linalg.norm(v[0])))
    assert best >= 2.0 - 1.0 - 1e-12  # no admissible input holds the robot still


# ---- (3) noise -----------------------------------------------------------------------------


def test_noise_statistics() -> None:
    sigma, n = 0.01, 20_000
    p = Plant((1, 2, 3), np.zeros((3, 2)), sigma, np.random.default_rng(42))
    eta = np.stack([p.measure(0.0) for _ in range(n)])
    assert np.all(np.abs(eta.mean(axis=0)) < 4 * sigma / math.sqrt(n))
    np.testing.assert_allclose(eta.std(axis=0), sigma, rtol=0.03)
    corr = np.corrcoef(eta.reshape(n, -1).T)
    assert np.all(np.abs(corr - np.eye(6)) < 0.05)


def test_one_standard_normal_draw_per_measure() -> None:
    sigma = 0.01
    x0 = np.arange(6.0).reshape(3, 2)
    p = Plant((1, 2, 3), x0, sigma, np.random.default_rng(7))
    ref = np.random.default_rng(7)
    for _ in range(5):
        np.testing.assert_array_equal(p.measure(0.0), x0 + sigma * ref.standard_normal((3, 2)))


def test_same_seed_same_measurements_whatever_the_faults() -> None:
    def run(faults: tuple[FaultSpec, ...]) -> list[np.ndarray]:
        p = Plant((1, 2), np.zeros((2, 2)), 0.01, np.random.default_rng(11), faults)
        out = []
        for k in range(40):
            out.append(p.measure(k * DT))
            p.step(k * DT, DT, U)
        return out

    a, b = run(()), run(())
    for ya, yb in zip(a, b, strict=True):
        np.testing.assert_array_equal(ya, yb)
    # a fault changes the motion, not the noise sequence: measurements agree until it acts
    c = run((fault("stop", 5.0),))
    for k in range(21):  # the step at t = 5 acts after measure(5)
        np.testing.assert_array_equal(a[k], c[k])
    assert not np.array_equal(a[30], c[30])


# ---- any N, any n --------------------------------------------------------------------------


@pytest.mark.parametrize(("N", "n"), [(1, 1), (3, 1), (4, 3), (7, 5)])
def test_any_team_size_and_dimension(N: int, n: int) -> None:
    ids = tuple(range(3, 3 + N))  # ids need not be 1..N; rows follow ids
    x0 = np.zeros((N, n))
    last = ids[-1]
    faults = (
        FaultSpec(robot=last, kind=FaultKind.BIAS, t_start=0.0, value=tuple([0.5] * n)),
        FaultSpec(robot=ids[0], kind=FaultKind.SENSOR_BIAS, t_start=0.0, value=tuple([1.0] * n)),
    )
    p = Plant(ids, x0, 0.0, np.random.default_rng(0), faults, speed_limit=10.0)
    assert p.dim == n and p.ids == ids and p.row(last) == N - 1
    u = np.ones((N, n))
    p.step(0.0, DT, u)
    expect = DT * u
    expect[-1] += DT * 0.5
    np.testing.assert_array_equal(p.x, expect)
    m = p.measure(0.0)
    np.testing.assert_array_equal(m[0], expect[0] + 1.0)
    assert m.shape == (N, n)


def test_one_robot_accepts_a_flat_x0() -> None:
    p = Plant((1,), [1.0, 2.0, 3.0], 0.0, np.random.default_rng(0))
    assert p.x.shape == (1, 3)


# ---- live inject / clear -------------------------------------------------------------------


def test_live_inject_and_clear() -> None:
    p = quiet()
    p.step(0.0, DT, U)
    p.inject(fault("bias", 0.25, value=(0.1, 0.0)))
    p.inject(fault("sensor_bias", 0.25, value=(0.0, 1.0)))
    p.inject(fault("stop", 10.0))  # scheduled later, not active now
    assert [f.kind for f in p.active_faults(0.5)] == [FaultKind.BIAS, FaultKind.SENSOR_BIAS]
    np.testing.assert_allclose(step_at(p, 0.5)[0], U[0] + [0.1, 0.0], atol=1e-14)
    assert p.clear(1, 0.75) == 2
    assert p.clear(1, 0.75) == 0
    assert p.clear(2, 0.75) == 0
    np.testing.assert_allclose(step_at(p, 0.75)[0], U[0], atol=1e-14)
    np.testing.assert_array_equal(p.measure(0.75), p.x)
    assert p.active_faults(0.5)[0].t_end == 0.75  # the record keeps when it ended
    assert [f.kind for f in p.active_faults(10.0)] == [FaultKind.STOP]
    assert [f.t_end for f in p.faults] == [0.75, 0.75, None]


def test_live_stuck_holds_the_last_step_input() -> None:
    p = quiet()
    p.step(0.0, DT, U)
    p.inject(fault("stuck", 0.25))
    np.testing.assert_allclose(step_at(p, 0.25, 5 * U)[0], U[0], atol=1e-14)


def test_inject_validates() -> None:
    p = quiet()
    with pytest.raises(FaultError, match=r"robot = 9 is not in the plant \[1, 2\]"):
        p.inject(fault("stop", 1.0, robot=9))
    with pytest.raises(FaultError, match=r"value = \[0.1\] needs 2 components"):
        p.inject(fault("bias", 1.0, value=(0.1,)))
    # A bias whose value went missing after validation (model_copy does not validate).
    bad = fault("bias", 1.0, value=(0.1, 0.0)).model_copy(update={"value": None})
    with pytest.raises(FaultError, match="value is required"):
        p.inject(bad)
    with pytest.raises(PlantError, match="robot 5 is not in the plant"):
        p.clear(5, 0.0)


def test_construction_names_the_bad_fault() -> None:
    with pytest.raises(FaultError, match=r"faults\[1\]: fault 1:ramp@1: rate = \[1.0\]"):
        quiet((fault("stop"), fault("ramp", rate=(1.0,))))


# ---- plant validation ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"ids": ()}, "at least one robot"),
        ({"ids": (1, 1)}, "distinct"),
        ({"ids": (0, 1)}, "robot id 0"),
        ({"x0": np.zeros((3, 2))}, r"x0 has shape \(3, 2\): needs \(2, n\)"),
        ({"x0": np.zeros((2, 0))}, "n >= 1"),
        ({"x0": [[0.0, math.nan], [0.0, 0.0]]}, "finite"),
        ({"noise_sigma": -0.1}, "noise_sigma = -0.1"),
        ({"noise_sigma": math.inf}, "noise_sigma = inf"),
        ({"rng": np.random.RandomState(0)}, "Generator"),
        ({"speed_limit": 0.0}, "speed_limit = 0.0"),
    ],
)
def test_plant_rejects_bad_arguments(kw: dict[str, Any], match: str) -> None:
    args: dict[str, Any] = {
        "ids": (1, 2),
        "x0": np.zeros((2, 2)),
        "noise_sigma": 0.0,
        "rng": np.random.default_rng(0),
    }
    args.update(kw)
    with pytest.raises(PlantError, match=match):
        Plant(**args)


def test_step_rejects_bad_input() -> None:
    p = quiet()
    with pytest.raises(PlantError, match=r"u has shape \(2,\)"):
        p.step(0.0, DT, np.zeros(2))
    with pytest.raises(PlantError, match="dt = 0"):
        p.step(0.0, 0, U)
