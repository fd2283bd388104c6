"""Fault catalogue (schema and command-line syntax). Behaviour lives in plant/dynamics.py.

CONTRACT (owned by the plant helper; fields may be added, not renamed):
  FaultSpec(robot, kind, t_start, t_end=None, expect=None, value=None, tau=None,
            rate=None, gain=None, period=None, duty=None)
  FaultSpec.expected -> "isolate" | "compensate"   (kind default unless ``expect`` is set)
  FaultSpec.expected_with(speed_limit, wheels=None, horizon=None, rate_limit=None)
                                                   -> "isolate" | "compensate"
  check_fault(fault, dim) -> fault                 (raises FaultError)
  fault_from_fields({"robot": 5, "kind": "stop", "t_start": 60}, dim) -> FaultSpec
  parse_fault_spec("5:stop@60", dim) -> FaultSpec   (raises FaultSpecError)
  fault_from_params(robot, kind, {"value": "0.1,0"}, at, duration, dim) -> FaultSpec
  format_fault_spec(fault) -> "5:stop@60"           (parse_fault_spec's inverse)

The catalogue. Every fault acts on one robot i over t_start <= t < t_end (t_end None: for
ever); t0 = t_start. Motion faults change the velocity v_i the robot really moves with in
(1), dx_i/dt = u_i + phi_i, so phi_i = v_i - u_i. Starting from the commanded input (clipped
to ||u_i|| <= speed_limit when the plant saturates), the active faults of a robot act in
start order, each one on the velocity the previous ones left:

  bias          v <- v + value                                         (constant offset)
  onset         v <- v + value (1 - exp(-(t - t0)/tau))                (the paper's Section V)
  ramp          v <- v + rate (t - t0)                                  (drift growing in time)
  stop          v <- 0, so phi_i = -u_i                                  (the paper's Section VI)
  stuck         v <- u_i(t_s), the last input commanded before t0      (frozen actuator)
  gain          v <- (1 - gain) v,  0 < gain <= 1                       (loss of effectiveness)
  intermittent  v <- v + value  while (t - t0) mod period < duty period (a bias switching
                                                                          on and off)
  sensor_bias   x_{i,m} <- x_i + eta_i + value  in (3); no effect on the motion

Wheel faults (a unicycle plant only, fdir.plant.models): they act on one wheel's rim speed w,
after the low-level controller mapped the (faulted) point velocity to wheel speeds, so the
point-velocity faults above compose with them (those first):

  wheel_stop    w <- 0                      (``wheel = left|right``: that wheel no longer turns)
  wheel_gain    w <- (1 - gain) w           (loss of effectiveness of one motor)
  wheel_bias    w <- w + value              (``value`` in m/s at the rim, one number)

and a wheel never turns faster than its limit, |w| <= w_max.

``FaultSpec.expected`` says what the scheme should do about a fault: "compensate" it locally
(docs/scheme.md §5, (15)-(18)) or "isolate" the robot (Sections 6 and 7).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)


class FaultError(ValueError):
    """A fault that cannot be applied; the message names the fault and the bad field."""


class FaultSpecError(FaultError):
    """A command-line fault spec that cannot be read; the message shows the expected form."""


class FaultKind(StrEnum):
    BIAS = "bias"
    ONSET = "onset"
    RAMP = "ramp"
    STOP = "stop"
    STUCK = "stuck"
    GAIN = "gain"
    INTERMITTENT = "intermittent"
    SENSOR_BIAS = "sensor_bias"
    WHEEL_STOP = "wheel_stop"
    WHEEL_GAIN = "wheel_gain"
    WHEEL_BIAS = "wheel_bias"


#: "undetectable": no scheme that sees only x_{i,m} and u_i can tell the fault from a
#: healthy robot (a constant sensor bias b: x' = x + b obeys dx'/dt = u and is measured
#: exactly, so the robot settles b away from its slot and nothing in the team notices).
Expect = Literal["isolate", "compensate", "undetectable"]

#: The parameters each kind needs (all of them required; any other one is rejected).
KIND_PARAMS: Mapping[FaultKind, tuple[str, ...]] = {
    FaultKind.BIAS: ("value",),
    FaultKind.ONSET: ("value", "tau"),
    FaultKind.RAMP: ("rate",),
    FaultKind.STOP: (),
    FaultKind.STUCK: (),
    FaultKind.GAIN: ("gain",),
    FaultKind.INTERMITTENT: ("value", "period", "duty"),
    FaultKind.SENSOR_BIAS: ("value",),
    FaultKind.WHEEL_STOP: ("wheel",),
    FaultKind.WHEEL_GAIN: ("wheel", "gain"),
    FaultKind.WHEEL_BIAS: ("wheel", "value"),
}

#: Parameters that are vectors of ``dim`` components (but see :func:`components`).
VECTOR_PARAMS: frozenset[str] = frozenset({"value", "rate"})

#: Faults that act on one wheel's speed (a wheeled plant only).
WHEEL_KINDS: frozenset[FaultKind] = frozenset(
    {FaultKind.WHEEL_STOP, FaultKind.WHEEL_GAIN, FaultKind.WHEEL_BIAS})

#: Faults that change the commanded point velocity (all but the measurement and wheel faults).
MOTION_KINDS: frozenset[FaultKind] = frozenset(
    set(FaultKind) - {FaultKind.SENSOR_BIAS} - WHEEL_KINDS)

_ALL_PARAMS: tuple[str, ...] = ("value", "tau", "rate", "gain", "period", "duty", "wheel")


def components(kind: FaultKind, param: str, dim: int) -> int:
    """How many components a vector parameter of ``kind`` has: ``dim``, but one for a wheel
    bias (a rim speed)."""
    return 1 if kind is FaultKind.WHEEL_BIAS and param == "value" else dim

_PARAM_HELP: Mapping[str, str] = {
    "value": "a vector, one component per dimension",
    "rate": "a vector, one component per dimension (per second)",
    "tau": "a time constant > 0 (s)",
    "gain": "the lost fraction a, 0 < a <= 1",
    "period": "a period > 0 (s)",
    "duty": "the fraction of each period the fault is on, 0 < duty <= 1",
    "wheel": "left or right",
}


def _num(x: float) -> str:
    """Shortest text that reads back as the same float (``60`` rather than ``60.0``)."""
    s = repr(float(x))
    return s[:-2] if s.endswith(".0") else s


class FaultSpec(BaseModel):
    """One fault on one robot (see the module docstring for each kind's formula).

    Validated once here for everything that does not depend on the state dimension (the
    kind's parameters present and no others, finite numbers, t_end > t_start); the plant
    checks vector lengths against its dimension (:func:`check_fault`).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    robot: int = Field(ge=1)
    kind: FaultKind
    t_start: float = Field(ge=0, allow_inf_nan=False)
    t_end: float | None = Field(None, allow_inf_nan=False)
    expect: Expect | None = None
    value: tuple[float, ...] | None = None
    tau: float | None = Field(None, gt=0, allow_inf_nan=False)
    rate: tuple[float, ...] | None = None
    gain: float | None = None
    period: float | None = Field(None, gt=0, allow_inf_nan=False)
    duty: float | None = Field(None, gt=0, le=1)
    wheel: Literal["left", "right"] | None = None

    @field_validator("value", "rate", mode="before")
    @classmethod
    def _scalar_is_one_component(cls, v: Any) -> Any:
        # n = 1 scenarios may write value = 0.1 rather than value = [0.1].
        if isinstance(v, int | float) and not isinstance(v, bool):
            return (v,)
        return v

    @model_validator(mode="after")
    def _kind_params(self) -> FaultSpec:
        name = self.label
        needed = KIND_PARAMS[self.kind]
        for p in _ALL_PARAMS:
            given = getattr(self, p)
            if p in needed and given is None:
                raise FaultError(f"fault {name}: {p} is required ({_PARAM_HELP[p]})")
            if p not in needed and given is not None:
                takes = ", ".join(needed) if needed else "no parameters"
                raise FaultError(
                    f"fault {name}: {p} = {given!r} does not apply to {self.kind.value} "
                    f"(it takes {takes})"
                )
        for p in VECTOR_PARAMS:
            vec = getattr(self, p)
            if vec is None:
                continue
            if len(vec) == 0:
                raise FaultError(f"fault {name}: {p} is empty ({_PARAM_HELP[p]})")
            if not all(math.isfinite(c) for c in vec):
                raise FaultError(f"fault {name}: {p} = {list(vec)} must be finite")
        if self.gain is not None and not 0.0 < self.gain <= 1.0:
            raise FaultError(f"fault {name}: gain = {self.gain} must be in (0, 1]")
        if self.t_end is not None and not self.t_end > self.t_start:
            raise FaultError(
                f"fault {name}: t_end = {self.t_end} must be after t_start = {self.t_start}"
            )
        return self

    @property
    def label(self) -> str:
        """Short name in the command-line syntax, e.g. ``5:stop@60``."""
        return f"{self.robot}:{self.kind.value}@{_num(self.t_start)}"

    @property
    def expected(self) -> Expect:
        """``expect`` if set, else the kind's default.

        stop, stuck, wheel_stop, and gain (or wheel_gain) with a = 1 (the robot, or the
        wheel, no longer moves): "isolate"; gain with a < 1, wheel_gain, wheel_bias and
        every additive fault: "compensate"; sensor_bias: "undetectable" (see
        :data:`Expect`). :meth:`expected_with` refines it with the actuator limits.
        """
        if self.expect is not None:
            return self.expect
        if self.kind is FaultKind.SENSOR_BIAS:
            return "undetectable"
        if self.kind in (FaultKind.STOP, FaultKind.STUCK, FaultKind.WHEEL_STOP):
            return "isolate"
        if self.kind in (FaultKind.GAIN, FaultKind.WHEEL_GAIN):
            return "isolate" if self.gain is not None and self.gain >= 1.0 else "compensate"
        return "compensate"

    def additive_size(self, horizon: float | None = None) -> float | None:
        """Largest ||phi|| an additive motion fault reaches, None for the other kinds.

        bias, intermittent: ||value||; onset: ||value|| (its limit); ramp: ||rate|| times
        how long it acts: to t_end, or to ``horizon`` (the end of the run) if that comes
        first; infinite when it never ends and no horizon is given.
        """
        if self.kind in (FaultKind.BIAS, FaultKind.ONSET, FaultKind.INTERMITTENT):
            assert self.value is not None
            return math.hypot(*self.value)
        if self.kind is FaultKind.RAMP:
            assert self.rate is not None
            end = min(math.inf if self.t_end is None else self.t_end,
                      math.inf if horizon is None else horizon)
            if math.isinf(end):
                return math.inf
            return math.hypot(*self.rate) * max(0.0, end - self.t_start)
        return None

    def expected_with(self, speed_limit: float | None, wheels: WheelEnvelope | None = None,
                      horizon: float | None = None, rate_limit: float | None = None) -> Expect:
        """:attr:`expected` under actuator saturation ||u_i|| <= ``speed_limit``, on a wheeled
        plant the wheels' limit (``wheels``, see :class:`WheelEnvelope`), over a run that
        ends at ``horizon``, for a scheme whose local estimator (17)/(18) keeps a ramp
        compensated up to the rate ``rate_limit`` (docs/scheme.md §9.7, "Slow faults": G
        ||rate|| is the ramp's steady tracking error, and the residuals are built to see an
        uncompensated fault that large).

        An additive fault larger than the limit by the end of the run cannot be cancelled by
        u_i = ... - phi_hat_i (15), and a ramp at ``rate_limit`` or faster is not tracked
        closely enough: "isolate" unless ``expect`` says otherwise. A ramp slower than that,
        within the limit until the horizon: "compensate". On wheels, a fault is compensated
        only if the wheel speeds its cancellation needs along the commanded path stay within
        w_max (:meth:`WheelEnvelope.allows`).
        """
        if self.expect is not None:
            return self.expected
        if (self.kind is FaultKind.RAMP and rate_limit is not None and self.rate is not None
                and math.hypot(*self.rate) >= rate_limit):
            return "isolate"
        size = self.additive_size(horizon)
        if speed_limit is not None and size is not None and size > speed_limit:
            return "isolate"
        base = self.expected
        if wheels is None or base != "compensate":
            return base
        return "compensate" if wheels.allows(self) else "isolate"


@dataclass(frozen=True, slots=True)
class WheelEnvelope:
    """What a wheeled robot's wheels allow along the commanded path (the ``expect`` rule).

    ``w_max``: the top rim speed; ``k``: the rim speed per unit point speed in the worst
    heading, sqrt(1 + (L / (2 o))^2) (fdir.plant.models, (U4)); ``path_speed``: the largest point
    speed the commanded path asks of a healthy robot in formation (its centroid speed; the
    formation is rigid). A healthy robot then needs rim speeds up to
    ``w_need = k path_speed``. The rule, per fault (docs/robots.md derives it):

    - wheel_stop: isolate (one wheel left: dp/dt is confined to one direction of the body,
      no command follows a path in the plane);
    - wheel_gain a: the wheel gives (1 - a) of its command, so the command must reach
      w_need / (1 - a): compensate iff (1 - a) w_max >= w_need, else isolate;
    - wheel_bias b: the command must be w - b for every needed w: compensate iff
      w_need + |b| <= w_max, else isolate;
    - an additive point fault of size f (bias, onset, ramp, intermittent): cancelling it
      asks the point for path_speed + f: compensate iff k (path_speed + f) <= w_max;
    - gain a on the point velocity: the command must reach path_speed / (1 - a):
      compensate iff k path_speed <= (1 - a) w_max.

    It bounds steady formation tracking, not the start's transient or a resize's.
    """

    w_max: float
    k: float
    path_speed: float

    @property
    def w_need(self) -> float:
        return self.k * self.path_speed

    def allows(self, fault: FaultSpec) -> bool:
        """Whether the wheels leave room to cancel ``fault`` (see the class docstring)."""
        kind = fault.kind
        if kind is FaultKind.WHEEL_STOP:
            return False
        if kind in (FaultKind.WHEEL_GAIN, FaultKind.GAIN):
            assert fault.gain is not None
            return (1.0 - fault.gain) * self.w_max >= self.w_need
        if kind is FaultKind.WHEEL_BIAS:
            assert fault.value is not None
            return self.w_need + abs(fault.value[0]) <= self.w_max
        size = fault.additive_size()
        if size is not None:
            return self.k * (self.path_speed + size) <= self.w_max
        return True


def _validation_message(exc: ValidationError, name: str) -> str:
    """pydantic's first error as one line: ours verbatim, its own ones with the field named."""
    err = exc.errors()[0]
    msg = str(err["msg"]).removeprefix("Value error, ")
    if err["type"] == "value_error":
        return msg
    where = ".".join(str(p) for p in err["loc"]) or "(fault)"
    return f"fault {name}: {where} = {err.get('input')!r}: {msg}"


def check_fault(fault: FaultSpec, dim: int) -> FaultSpec:
    """Check ``fault`` against a state of dimension ``dim``; return it unchanged.

    Re-checks the per-kind rules too, so a spec built with ``model_construct`` is caught.
    Raises :class:`FaultError` naming the fault and the field.
    """
    if not isinstance(fault, FaultSpec):
        raise FaultError(f"fault must be a FaultSpec, got {type(fault).__name__}: {fault!r}")
    try:
        FaultSpec.model_validate(fault.model_dump())
    except ValidationError as exc:
        raise FaultError(_validation_message(exc, fault.label)) from None
    for p in VECTOR_PARAMS:
        vec = getattr(fault, p)
        want = components(fault.kind, p, dim)
        if vec is not None and len(vec) != want:
            what = "one number (a rim speed, m/s)" if want != dim else f"{dim} components"
            raise FaultError(
                f"fault {fault.label}: {p} = {list(vec)} needs {what} (dim = {dim})"
            )
    return fault


def fault_from_fields(data: Mapping[str, Any], dim: int) -> FaultSpec:
    """A fault from plain fields (a wire message's ``fault`` dict, a JSON record), checked
    against ``dim``. Raises :class:`FaultError` with one line naming the bad field."""
    try:
        fault = FaultSpec.model_validate(dict(data))
    except ValidationError as exc:
        name = f"{data.get('robot', '?')}:{data.get('kind', '?')}@{data.get('t_start', '?')}"
        raise FaultError(_validation_message(exc, name)) from None
    return check_fault(fault, dim)


# ---- command-line syntax -------------------------------------------------------------------

SPEC_FORM = "ROBOT:KIND@T[:key=value]... e.g. 5:stop@60 or 3:bias@20:value=0.1,0:for=10"
_KINDS_TEXT = ", ".join(k.value for k in FaultKind)
_TIME_KEYS = ("until", "for", "expect")


def _kind_form(kind: FaultKind) -> str:
    keys = "".join(f":{p}=..." for p in KIND_PARAMS[kind])
    return f"ROBOT:{kind.value}@T{keys}[:until=T|:for=D][:expect=isolate|compensate]"


def _float(text: str, what: str, form: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise FaultSpecError(f"{what} = {text!r} is not a number; expected {form}") from None
    if not math.isfinite(x):
        raise FaultSpecError(f"{what} = {text!r} must be finite; expected {form}")
    return x


def fault_from_params(
    robot: int | str,
    kind: str | FaultKind,
    params: Mapping[str, str],
    at: float | str,
    duration: float | str | None,
    dim: int,
) -> FaultSpec:
    """Build a fault from text parameters (``fdir inject ROBOT KIND key=value ... --at T``).

    ``params`` holds the kind's parameters (vectors comma-separated, e.g. ``"0.1,0"``) and
    optionally ``until`` (t_end), ``for`` (t_end = at + D) and ``expect``; ``duration`` is
    the ``--for`` option. Raises :class:`FaultSpecError` naming the bad part.
    """
    try:
        k = FaultKind(str(kind).strip().lower())
    except ValueError:
        raise FaultSpecError(
            f"unknown fault kind {str(kind)!r}; kinds: {_KINDS_TEXT}; expected {SPEC_FORM}"
        ) from None
    form = _kind_form(k)
    if isinstance(robot, str):
        try:
            robot_id = int(robot.strip())
        except ValueError:
            raise FaultSpecError(
                f"robot = {robot!r} is not a robot id (an integer >= 1); expected {form}"
            ) from None
    else:
        robot_id = robot
    if robot_id < 1:
        raise FaultSpecError(f"robot = {robot_id}: robot ids start at 1; expected {form}")
    t0 = _float(at, "start time", form) if isinstance(at, str) else float(at)
    if not (math.isfinite(t0) and t0 >= 0):
        raise FaultSpecError(f"start time = {at!r} must be a finite time >= 0; expected {form}")

    needed = KIND_PARAMS[k]
    fields: dict[str, Any] = {}
    t_end: float | None = None
    expect: str | None = None
    for key, text in params.items():
        key = key.strip().lower()
        text = str(text).strip()
        if key == "expect":
            if text not in ("isolate", "compensate"):
                raise FaultSpecError(
                    f"expect = {text!r} must be isolate or compensate; expected {form}"
                )
            expect = text
        elif key in ("until", "for"):
            if t_end is not None or (key == "for" and duration is not None):
                raise FaultSpecError(f"give one end (until= or for=), not two; expected {form}")
            x = _float(text, key, form)
            t_end = x if key == "until" else t0 + x
            if key == "for" and not x > 0:
                raise FaultSpecError(f"for = {text!r} must be a duration > 0; expected {form}")
        elif key in needed:
            if key == "wheel":
                if text.lower() not in ("left", "right"):
                    raise FaultSpecError(f"wheel = {text!r} must be left or right; "
                                         f"expected {form}")
                fields[key] = text.lower()
            elif key in VECTOR_PARAMS:
                vec = tuple(_float(c.strip(), f"{key} component", form) for c in text.split(","))
                want = components(k, key, dim)
                if len(vec) != want:
                    raise FaultSpecError(
                        f"{key} = {text!r} has {len(vec)} components, needs {want} "
                        f"(dim = {dim}); expected {form}"
                    )
                fields[key] = vec
            else:
                fields[key] = _float(text, key, form)
        else:
            takes = ", ".join((*needed, *_TIME_KEYS))
            raise FaultSpecError(
                f"{k.value} takes no parameter {key!r} (it takes {takes}); expected {form}"
            )
    if duration is not None:
        d = _float(duration, "duration", form) if isinstance(duration, str) else float(duration)
        if not d > 0:
            raise FaultSpecError(f"duration = {duration!r} must be > 0; expected {form}")
        t_end = t0 + d
    missing = [p for p in needed if p not in fields]
    if missing:
        raise FaultSpecError(
            f"{k.value} needs {', '.join(missing)} ({_PARAM_HELP[missing[0]]}); expected {form}"
        )
    try:
        spec = FaultSpec(robot=robot_id, kind=k, t_start=t0, t_end=t_end, expect=expect, **fields)
    except ValidationError as exc:
        name = f"{robot_id}:{k.value}@{_num(t0)}"
        raise FaultSpecError(f"{_validation_message(exc, name)}; expected {form}") from None
    return spec


def parse_fault_spec(text: str, dim: int) -> FaultSpec:
    """Read ``ROBOT:KIND@T[:key=value]...`` (``5:stop@60``, ``3:bias@20:value=0.1,0``).

    Keys: the kind's parameters (vectors comma-separated), ``until=T`` (t_end), ``for=D``
    (t_end = T + D) and ``expect=isolate|compensate``. Raises :class:`FaultSpecError`.
    """
    raw = text.strip()
    head, *rest = raw.split(":")
    if not rest:
        raise FaultSpecError(f"fault spec {text!r} has no KIND; expected {SPEC_FORM}")
    kind_at = rest[0]
    if "@" not in kind_at:
        raise FaultSpecError(
            f"fault spec {text!r}: {kind_at!r} has no start time (@T); expected {SPEC_FORM}"
        )
    kind, at = kind_at.split("@", 1)
    if not at.strip():
        raise FaultSpecError(f"fault spec {text!r}: empty start time after @; expected {SPEC_FORM}")
    params: dict[str, str] = {}
    for part in rest[1:]:
        key, eq, value = part.partition("=")
        key = key.strip().lower()
        if not eq or not key or not value.strip():
            raise FaultSpecError(
                f"fault spec {text!r}: {part!r} is not key=value; expected {SPEC_FORM}"
            )
        if key in params:
            raise FaultSpecError(f"fault spec {text!r}: {key} given twice; expected {SPEC_FORM}")
        params[key] = value
    try:
        return fault_from_params(head, kind, params, at, None, dim)
    except FaultSpecError as exc:
        raise FaultSpecError(f"fault spec {text!r}: {exc}") from None


def format_fault_spec(fault: FaultSpec) -> str:
    """The command-line text of ``fault``: ``parse_fault_spec(format_fault_spec(f)) == f``."""
    parts = [fault.label]
    for p in KIND_PARAMS[fault.kind]:
        v = getattr(fault, p)
        if isinstance(v, tuple):
            parts.append(f"{p}=" + ",".join(_num(c) for c in v))
        elif isinstance(v, str):
            parts.append(f"{p}={v}")
        elif v is not None:
            parts.append(f"{p}={_num(v)}")
    if fault.t_end is not None:
        parts.append(f"until={_num(fault.t_end)}")
    if fault.expect is not None:
        parts.append(f"expect={fault.expect}")
    return ":".join(parts)
