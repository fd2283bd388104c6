"""The plant-model seam: the integrator (1) and the unicycle (U1)-(U5) of fdir.plant.models,
the wheel faults, and their ``expect`` rule (pure math, no process)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from fdir.cli.scenario.model import ScenarioError, load_scenario, validate_scenario
from fdir.plant.dynamics import Plant, PlantError
from fdir.plant.faults import FaultError, FaultSpec, WheelEnvelope, parse_fault_spec
from fdir.plant.models import (
    LEFT,
    RIGHT,
    Integrator,
    PlantModel,
    Unicycle,
    UnicycleConfig,
    WheelFaults,
    make_model,
)

CFG = UnicycleConfig(model="unicycle")
IDS = (1, 2, 3, 4, 5)


def unicycle_plant(faults: tuple[FaultSpec, ...] = (), heading0: float | list[float] = 0.0,
                   sigma: float = 0.0, cfg: UnicycleConfig = CFG) -> Plant:
    h = np.broadcast_to(np.asarray(heading0, dtype=np.float64), (len(IDS),)).copy()
    return Plant(IDS, np.zeros((len(IDS), 2)), sigma, np.random.default_rng(0), faults,
                 model=Unicycle(cfg), heading0=h)


def test_both_models_satisfy_the_protocol() -> None:
    assert isinstance(Integrator(2), PlantModel)
    assert isinstance(Unicycle(CFG), PlantModel)
    assert isinstance(make_model(CFG, 2), Unicycle)
    with pytest.raises(ValueError, match="needs dim = 2"):
        make_model(CFG, 3)


def test_the_default_plant_is_the_integrator_bit_for_bit() -> None:
    """Plant() without a model steps x += dt v exactly, and measures x + sigma eta with one
    (N, n) draw per measurement (the runs recorded before the seam stay the same)."""
    rng = np.random.default_rng(7)
    u = rng.standard_normal((200, 5, 2))
    x0 = rng.standard_normal((5, 2))
    p = Plant(IDS, x0, 0.01, np.random.default_rng(3))
    ref, noise = x0.copy(), np.random.default_rng(3)
    for k in range(200):
        y = p.measure(k * 0.01)
        assert np.array_equal(y, ref + 0.01 * noise.standard_normal((5, 2)))
        p.step(k * 0.01, 0.01, u[k])
        ref += 0.01 * u[k]
        assert np.array_equal(p.x, ref)
        assert np.array_equal(p.phi, np.zeros((5, 2)))
    assert p.heading is None


def test_unicycle_output_is_the_point_ahead_of_the_axle() -> None:
    m = Unicycle(CFG)
    y0 = np.array([[0.3, -0.2], [1.0, 2.0]])
    th = np.array([0.4, -2.5])
    s = m.initial_state(y0, th)
    assert np.allclose(m.output(s), y0)
    assert np.allclose(s[:, :2] + CFG.offset * np.c_[np.cos(th), np.sin(th)], y0)


@pytest.mark.parametrize("heading", [0.0, 1.0, -2.0, math.pi / 2])
def test_feedback_linearisation_inverts_the_point_kinematics(heading: float) -> None:
    """(U4) then (U3): M(theta) [c; omega] is the commanded point velocity, at any
    heading, while the wheels are within their limit."""
    m = Unicycle(CFG)
    for vx, vy in [(0.03, 0.01), (-0.02, 0.04), (0.0, -0.05)]:
        wl, wr = m.wheel_commands(heading, vx, vy)
        c, om = 0.5 * (wr + wl), (wr - wl) / CFG.track
        o = CFG.offset
        p_dot = (c * math.cos(heading) - o * om * math.sin(heading),
                 c * math.sin(heading) + o * om * math.cos(heading))
        assert p_dot == pytest.approx((vx, vy), abs=1e-15)


def test_wheel_saturation_keeps_the_direction_and_the_bound() -> None:
    m = Unicycle(CFG)
    wl, wr = m.wheel_commands(0.3, 2.0, -1.0)  # far beyond 0.298 m/s
    assert max(abs(wl), abs(wr)) == pytest.approx(CFG.wheel_speed_max)
    w0l, w0r = m.wheel_commands(0.3, 0.02, -0.01)  # the same direction, unsaturated
    assert wl / wr == pytest.approx(w0l / w0r)


def test_the_rim_speed_bound_is_the_worst_heading() -> None:
    m = Unicycle(CFG)
    worst = max(max(abs(w) for w in m.wheel_commands(th, 0.05, 0.0))
                for th in np.linspace(-math.pi, math.pi, 20001))
    assert worst == pytest.approx(CFG.rim_speed_bound(0.05), rel=1e-6)


def test_healthy_unicycle_realises_the_commanded_point_velocity() -> None:
    """No noise, no saturation, no fault: the point moves as (1) says, to the O(h) error
    of the step-held controller, from any start heading."""
    p = unicycle_plant(heading0=[0.0, 1.5, 3.0, -1.0, -2.5])
    u = np.tile([0.03, -0.02], (5, 1))
    x0 = p.x
    for k in range(1000):
        p.measure(k * 0.01)
        p.step(k * 0.01, 0.01, u)
        assert np.abs(p.phi).max() < 2e-3
    assert np.allclose(p.x, x0 + 10.0 * u, atol=5e-3)
    # The heading turns towards the motion (the zero dynamics of the point control:
    # dtheta/dt = |v| sin(angle of v - theta) / o).
    heading = p.heading
    assert heading is not None
    off = np.angle(np.exp(1j * (heading - math.atan2(-0.02, 0.03))))
    assert np.abs(off).max() < 0.05


def test_the_arc_integration_is_exact_for_constant_wheels() -> None:
    """One internal step with the wheels held: the same pose as a fine Euler integration."""
    cfg = UnicycleConfig(model="unicycle", step=0.01)
    m = Unicycle(cfg)
    s = m.initial_state(np.zeros((1, 2)), np.array([0.7]))
    wf = WheelFaults(np.ones((1, 2)), np.zeros((1, 2)), np.zeros((1, 2), dtype=bool))
    v = np.array([[0.05, 0.1]])
    wl, wr = m.wheel_commands(0.7, 0.05, 0.1)
    a, b, th = s[0].tolist()
    n = 100_000
    for _ in range(n):
        c, om = 0.5 * (wl + wr), (wr - wl) / cfg.track
        a += c * math.cos(th) * 0.01 / n
        b += c * math.sin(th) * 0.01 / n
        th += om * 0.01 / n
    m.advance(s, v, 0.01, None, wf)
    assert s[0].tolist() == pytest.approx([a, b, th], abs=1e-9)


def test_a_stopped_wheel_pivots_the_robot_about_it() -> None:
    f = parse_fault_spec("3:wheel_stop@0:wheel=left", 2)
    p = unicycle_plant((f,))
    axle_left0 = p.state[2, :2] + 0.5 * CFG.track * np.array([0.0, 1.0])  # heading 0
    u = np.tile([0.0, 0.05], (5, 1))
    for k in range(200):
        p.measure(k * 0.01)
        p.step(k * 0.01, 0.01, u)
    s = p.state[2]
    left = s[:2] + 0.5 * CFG.track * np.array([-math.sin(s[2]), math.cos(s[2])])
    assert np.allclose(left, axle_left0, atol=1e-12)  # the left wheel did not move
    assert abs(s[2]) > 0.1  # it turned about it
    assert np.linalg.norm(p.phi[2]) > 0.01  # and did not follow the command
    assert np.abs(p.phi[[0, 1, 3, 4]]).max() < 5e-3  # the others did


def test_wheel_gain_and_bias_act_on_one_wheel_after_the_mapping() -> None:
    m = Unicycle(UnicycleConfig(model="unicycle", heading_sigma=0.0))
    v = np.array([[0.04, 0.0]])
    wl, wr = m.wheel_commands(0.0, 0.04, 0.0)
    for spec, want in [("1:wheel_gain@0:wheel=right:gain=0.5", (wl, 0.5 * wr)),
                       ("1:wheel_bias@0:wheel=left:value=0.02", (wl + 0.02, wr)),
                       ("1:wheel_bias@0:wheel=left:value=5", (CFG.wheel_speed_max, wr))]:
        p = Plant((1,), np.zeros((1, 2)), 0.0, np.random.default_rng(0),
                  (parse_fault_spec(spec, 2),), model=m, heading0=[0.0])
        p.measure(0.0)
        p.step(0.0, 0.002, v)  # one internal step: the wheels of the heading 0
        c, om = 0.5 * (want[0] + want[1]), (want[1] - want[0]) / CFG.track
        s0 = m.initial_state(np.zeros((1, 2)), np.zeros(1))
        half = 0.5 * om * 0.002
        chord = 0.002 * c * (math.sin(half) / half if half else 1.0)
        s0[0] += [chord * math.cos(half), chord * math.sin(half), 2 * half]
        expect = m.output(s0)
        assert np.allclose(p.x, expect, atol=1e-15), spec


def test_wheel_faults_need_wheels_and_one_number() -> None:
    p = Plant(IDS, np.zeros((5, 2)), 0.0, np.random.default_rng(0))
    with pytest.raises(FaultError, match="has none"):
        p.inject(parse_fault_spec("3:wheel_stop@1:wheel=left", 2))
    with pytest.raises(FaultError, match="needs 1"):
        parse_fault_spec("3:wheel_bias@1:wheel=left:value=0.1,0", 2)
    with pytest.raises(FaultError, match="left or right"):
        parse_fault_spec("3:wheel_gain@1:wheel=front:gain=0.5", 2)
    with pytest.raises(PlantError, match="no heading"):
        Plant(IDS, np.zeros((5, 2)), 0.0, np.random.default_rng(0), heading0=np.zeros(5))


def test_the_unicycle_draws_its_heading_noise_with_the_measurement() -> None:
    a = unicycle_plant(sigma=0.01)
    b = unicycle_plant(sigma=0.01)
    u = np.tile([0.02, 0.01], (5, 1))
    for k in range(50):
        assert np.array_equal(a.measure(k * 0.01), b.measure(k * 0.01))
        a.step(k * 0.01, 0.01, u)
        b.step(k * 0.01, 0.01, u)
    assert np.array_equal(a.state, b.state)
    # The heading error moves the body: not the run without it.
    c = unicycle_plant(sigma=0.01, cfg=UnicycleConfig(model="unicycle", heading_sigma=0.0))
    for k in range(50):
        c.measure(k * 0.01)
        c.step(k * 0.01, 0.01, u)
    assert not np.array_equal(a.state, c.state)


def test_the_expect_rule_on_wheels() -> None:
    env = WheelEnvelope(w_max=0.3, k=1.5, path_speed=0.05)  # w_need = 0.075
    rule = {
        "1:wheel_stop@1:wheel=left": "isolate",
        "1:wheel_gain@1:wheel=left:gain=0.5": "compensate",  # 0.15 >= 0.075
        "1:wheel_gain@1:wheel=left:gain=0.8": "isolate",  # 0.06 < 0.075
        "1:wheel_gain@1:wheel=left:gain=1": "isolate",
        "1:wheel_bias@1:wheel=right:value=-0.2": "compensate",  # 0.275 <= 0.3
        "1:wheel_bias@1:wheel=right:value=0.25": "isolate",
        "1:bias@1:value=0.1,0": "compensate",  # 1.5 (0.15) <= 0.3
        "1:bias@1:value=0.2,0": "isolate",
        "1:stop@1": "isolate",
        "1:wheel_gain@1:wheel=left:gain=0.8:expect=compensate": "compensate",
    }
    for text, want in rule.items():
        assert parse_fault_spec(text, 2).expected_with(None, env) == want, text
    assert parse_fault_spec("1:wheel_gain@1:wheel=left:gain=0.8", 2).expected == "compensate"


def test_scenario_plant_section() -> None:
    sc = load_scenario("khepera")
    assert isinstance(sc.plant, UnicycleConfig) and sc.network.radio is not None
    env = sc.wheel_envelope
    assert env is not None and env.w_max == CFG.wheel_speed_max
    assert env.path_speed == pytest.approx(math.hypot(0.025, 0.5 * 2 * math.pi / 80), rel=1e-3)
    base = sc.model_dump(mode="python")
    with pytest.raises(ScenarioError, match="needs dim = 2"):
        validate_scenario({**base, "dim": 3, "faults": []})
    flat = {**base, "plant": {"model": "integrator"},
            "faults": [{"robot": 1, "kind": "wheel_stop", "t_start": 1, "wheel": "left"}]}
    with pytest.raises(ScenarioError, match="acts on a wheel"):
        validate_scenario(flat)
    assert load_scenario("paper_experiment").wheel_envelope is None


def test_wheel_columns() -> None:
    assert (LEFT, RIGHT) == (0, 1)
