"""FaultSpec validation, the expected outcome per kind, and the command-line fault syntax."""

from __future__ import annotations

import math
from typing import Any

import pytest
from fdir.plant.faults import (
    KIND_PARAMS,
    VECTOR_PARAMS,
    FaultError,
    FaultKind,
    FaultSpec,
    FaultSpecError,
    check_fault,
    components,
    fault_from_fields,
    fault_from_params,
    format_fault_spec,
    parse_fault_spec,
)
from hypothesis import given
from hypothesis import strategies as st

# ---- schema --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"kind": "bias"}, r"fault 3:bias@20: value is required"),
        ({"kind": "onset", "value": (1.0, 0.0)}, r"fault 3:onset@20: tau is required"),
        ({"kind": "intermittent", "value": (1.0, 0.0), "period": 1.0}, "duty is required"),
        ({"kind": "stop", "value": (1.0, 0.0)}, r"value = \(1.0, 0.0\) does not apply to stop"),
        ({"kind": "bias", "value": (1.0,), "tau": 2.0}, "tau = 2.0 does not apply to bias"),
        ({"kind": "gain", "gain": 0.0}, r"gain = 0.0 must be in \(0, 1\]"),
        ({"kind": "gain", "gain": 1.5}, r"gain = 1.5 must be in \(0, 1\]"),
        ({"kind": "stop", "t_end": 20.0}, "t_end = 20.0 must be after t_start = 20.0"),
        ({"kind": "bias", "value": ()}, "value is empty"),
        ({"kind": "ramp", "rate": (math.nan,)}, "rate = .* must be finite"),
    ],
)
def test_faultspec_validates_per_kind(kw: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        FaultSpec(robot=3, t_start=20.0, **kw)


def test_scalar_value_is_one_component() -> None:
    f = FaultSpec(robot=1, kind=FaultKind.BIAS, t_start=0.0, value=0.5)
    assert f.value == (0.5,)


def test_check_fault_compares_vector_lengths_with_dim() -> None:
    f = FaultSpec(robot=1, kind=FaultKind.RAMP, t_start=0.0, rate=(1.0, 2.0))
    assert check_fault(f, 2) is f
    with pytest.raises(FaultError, match=r"fault 1:ramp@0: rate = \[1.0, 2.0\] needs 3 comp"):
        check_fault(f, 3)


@pytest.mark.parametrize(
    ("kw", "expected"),
    [
        ({"kind": "stop"}, "isolate"),
        ({"kind": "stuck"}, "isolate"),
        ({"kind": "gain", "gain": 1.0}, "isolate"),
        ({"kind": "gain", "gain": 0.5}, "compensate"),
        ({"kind": "bias", "value": (0.1, 0.0)}, "compensate"),
        ({"kind": "onset", "value": (0.1, 0.0), "tau": 1.0}, "compensate"),
        ({"kind": "ramp", "rate": (0.1, 0.0)}, "compensate"),
        ({"kind": "intermittent", "value": (1.0, 0.0), "period": 1.0, "duty": 0.5}, "compensate"),
        ({"kind": "sensor_bias", "value": (0.1, 0.0)}, "undetectable"),
        ({"kind": "stop", "expect": "compensate"}, "compensate"),
        ({"kind": "bias", "value": (0.1, 0.0), "expect": "isolate"}, "isolate"),
    ],
)
def test_expected_defaults_per_kind(kw: dict[str, Any], expected: str) -> None:
    assert FaultSpec(robot=1, t_start=1.0, **kw).expected == expected


def test_expected_with_speed_limit() -> None:
    def f(**kw: Any) -> FaultSpec:
        return FaultSpec(robot=1, t_start=1.0, **kw)

    big = f(kind="bias", value=(0.6, 0.8))  # norm 1
    assert big.expected_with(None) == "compensate"
    assert big.expected_with(1.5) == "compensate"
    assert big.expected_with(0.9) == "isolate"
    assert f(kind="onset", value=(3.0, 4.0), tau=1.0).expected_with(4.0) == "isolate"
    assert f(kind="intermittent", value=(2.0,), period=1.0, duty=0.5).expected_with(1) == "isolate"
    assert f(kind="ramp", rate=(0.1,)).expected_with(100.0) == "isolate"  # never ends
    assert f(kind="ramp", rate=(0.1,), t_end=11.0).expected_with(1.5) == "compensate"
    assert f(kind="ramp", rate=(0.1,), t_end=11.0).expected_with(0.5) == "isolate"
    assert f(kind="bias", value=(5.0,), expect="compensate").expected_with(1.0) == "compensate"
    assert f(kind="stop").expected_with(1.0) == "isolate"
    assert f(kind="sensor_bias", value=(5.0,)).expected_with(1.0) == "undetectable"
    assert f(kind="gain", gain=0.5).expected_with(0.1) == "compensate"


# ---- command-line syntax -------------------------------------------------------------------


def test_parse_examples() -> None:
    assert parse_fault_spec("5:stop@60", 2) == FaultSpec(robot=5, kind=FaultKind.STOP, t_start=60)
    assert parse_fault_spec("1:onset@35.9:value=-0.2,0.25:tau=0.9", 2) == FaultSpec(
        robot=1, kind=FaultKind.ONSET, t_start=35.9, value=(-0.2, 0.25), tau=0.9
    )
    assert parse_fault_spec("3:bias@20:value=0.1,0", 2) == FaultSpec(
        robot=3, kind=FaultKind.BIAS, t_start=20, value=(0.1, 0.0)
    )
    assert parse_fault_spec("3:bias@20:value=0.1,0:until=30", 2).t_end == 30.0
    assert parse_fault_spec("3:bias@20:value=0.1,0:for=5", 2).t_end == 25.0
    assert parse_fault_spec("5:stop@60:expect=compensate", 2).expected == "compensate"
    assert parse_fault_spec(" 2:GAIN@1.5:gain=1 ", 3).gain == 1.0
    assert parse_fault_spec("2:intermittent@0:value=1:period=2:duty=0.25", 1).duty == 0.25
    assert parse_fault_spec("4:ramp@0:rate=1,2,3", 3).rate == (1.0, 2.0, 3.0)


@pytest.mark.parametrize(
    "text",
    [
        "5:stop@60",
        "1:onset@35.9:value=-0.2,0.25:tau=0.9",
        "3:bias@20:value=0.1,0",
        "3:bias@20:value=0.1,0:until=30:expect=isolate",
        "2:stuck@0.5:until=1.25",
        "2:gain@7:gain=0.3",
        "4:intermittent@10:value=1,-1:period=2:duty=0.5",
        "1:sensor_bias@3:value=0,0.05",
        "6:ramp@1e-05:rate=1e+20,-3",
    ],
)
def test_format_round_trips(text: str) -> None:
    f = parse_fault_spec(text, 2)
    assert format_fault_spec(f) == text
    assert parse_fault_spec(format_fault_spec(f), 2) == f


_floats = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)


@st.composite
def faults(draw: st.DrawFn, dim: int = 2) -> FaultSpec:
    kind = draw(st.sampled_from(list(FaultKind)))
    t0 = draw(st.floats(0, 1e4))
    kw: dict[str, Any] = {}
    for p in KIND_PARAMS[kind]:
        if p in VECTOR_PARAMS:
            size = components(kind, p, dim)
            kw[p] = tuple(draw(st.lists(_floats, min_size=size, max_size=size)))
        elif p == "wheel":
            kw[p] = draw(st.sampled_from(["left", "right"]))
        elif p == "gain" or p == "duty":
            kw[p] = draw(st.floats(1e-3, 1.0))
        else:
            kw[p] = draw(st.floats(1e-3, 1e3))
    if draw(st.booleans()):
        kw["t_end"] = t0 + draw(st.floats(1e-3, 1e3))
    kw["expect"] = draw(st.sampled_from([None, "isolate", "compensate"]))
    return FaultSpec(robot=draw(st.integers(1, 300)), kind=kind, t_start=t0, **kw)


@given(faults())
def test_format_parse_round_trip_property(f: FaultSpec) -> None:
    assert parse_fault_spec(format_fault_spec(f), 2) == f


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "has no KIND"),
        ("5", "has no KIND"),
        ("5:stop", r"'stop' has no start time \(@T\)"),
        ("5:stop@", "empty start time"),
        ("x:stop@60", "robot = 'x' is not a robot id"),
        ("0:stop@60", "robot ids start at 1"),
        ("5:stpo@60", "unknown fault kind 'stpo'; kinds: bias, onset, ramp, stop, stuck, gain"),
        ("5:stop@soon", "start time = 'soon' is not a number"),
        ("5:stop@-1", "start time = '-1' must be a finite time >= 0"),
        ("5:stop@inf", "start time = 'inf' must be finite"),
        ("3:bias@20", r"bias needs value \(a vector"),
        ("1:onset@1:value=1,1", "onset needs tau"),
        ("3:bias@20:value=0.1", r"value = '0.1' has 1 components, needs 2 \(dim = 2\)"),
        ("3:bias@20:value=0.1,x", "value component = 'x' is not a number"),
        ("3:bias@20:value=0.1,0:tau=1", "bias takes no parameter 'tau'"),
        ("5:stop@60:foo", "'foo' is not key=value"),
        ("5:stop@60:foo=1", "stop takes no parameter 'foo' .it takes until, for, expect"),
        ("5:stop@60:until=50", "t_end = 50.0 must be after t_start = 60.0"),
        ("5:stop@60:for=0", "for = '0' must be a duration > 0"),
        ("5:stop@60:until=70:for=5", "give one end"),
        ("5:stop@60:until=70:until=80", "until given twice"),
        ("5:stop@60:expect=maybe", "expect = 'maybe' must be isolate or compensate"),
        ("3:gain@1:gain=1.5", r"gain = 1.5 must be in \(0, 1\]"),
        ("3:onset@1:value=1,1:tau=-1", "tau = -1.0: Input should be greater than 0"),
    ],
)
def test_parse_rejects_bad_specs(text: str, match: str) -> None:
    with pytest.raises(FaultSpecError, match=match) as info:
        parse_fault_spec(text, 2)
    msg = str(info.value)
    assert msg.startswith(f"fault spec {text!r}")
    assert "expected ROBOT:" in msg  # shows the expected form
    assert "\n" not in msg


def test_errors_are_value_errors() -> None:
    assert issubclass(FaultSpecError, FaultError)
    assert issubclass(FaultError, ValueError)


def test_fault_from_params_for_live_inject() -> None:
    f = fault_from_params("2", "bias", {"value": "0.5,-0.5"}, at=12.0, duration=3.0, dim=2)
    assert f == FaultSpec(robot=2, kind=FaultKind.BIAS, t_start=12.0, t_end=15.0, value=(0.5, -0.5))
    g = fault_from_params(4, FaultKind.STOP, {"expect": "compensate"}, "7", None, 2)
    assert g.t_start == 7.0 and g.t_end is None and g.expect == "compensate"
    with pytest.raises(FaultSpecError, match="give one end"):
        fault_from_params(1, "stop", {"for": "2"}, 0.0, 1.0, 2)
    with pytest.raises(FaultSpecError, match=r"duration = -1\.0 must be > 0"):
        fault_from_params(1, "stop", {}, 0.0, -1.0, 2)
    with pytest.raises(FaultSpecError, match="kinds: bias"):
        fault_from_params(1, "explode", {}, 0.0, None, 2)


def test_fault_from_fields_for_wire_messages() -> None:
    f = fault_from_fields({"robot": 5, "kind": "stop", "t_start": 60}, 2)
    assert f == parse_fault_spec("5:stop@60", 2)
    with pytest.raises(FaultError, match=r"fault 5:boom@60: kind = 'boom': Input should be"):
        fault_from_fields({"robot": 5, "kind": "boom", "t_start": 60}, 2)
    with pytest.raises(FaultError, match="fault 3:bias@1: value is required"):
        fault_from_fields({"robot": 3, "kind": "bias", "t_start": 1.0}, 2)
    with pytest.raises(FaultError, match="needs 2 components"):
        fault_from_fields({"robot": 3, "kind": "bias", "t_start": 1.0, "value": [1.0]}, 2)
    with pytest.raises(FaultError, match="colour"):
        fault_from_fields({"robot": 3, "kind": "stop", "t_start": 1.0, "colour": "red"}, 2)
