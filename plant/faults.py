"""Fault catalogue (schema). Behaviour lives in plant/dynamics.py.

CONTRACT (owned by the plant helper; fields may be added, not renamed):
  FaultSpec(robot, kind, t_start, t_end=None, expect=None, value=None, tau=None,
            rate=None, gain=None, period=None, duty=None)
  FaultSpec.expected -> "isolate" | "compensate"   (kind default unless ``expect`` is set)
"""

from __future__ import annotations

from enum import StrEnum
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class FaultKind(StrEnum):
    BIAS = "bias"
    ONSET = "onset"
    RAMP = "ramp"
    STOP = "stop"
    STUCK = "stuck"
    GAIN = "gain"
    INTERMITTENT = "intermittent"
    SENSOR_BIAS = "sensor_bias"


Expect = Literal["isolate", "compensate"]


class FaultSpec(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    robot: int = Field(ge=1)
    kind: FaultKind
    t_start: float = Field(ge=0)
    t_end: float | None = None
    expect: Expect | None = None
    value: tuple[float, ...] | None = None
    tau: float | None = Field(None, gt=0)
    rate: tuple[float, ...] | None = None
    gain: float | None = None
    period: float | None = Field(None, gt=0)
    duty: float | None = Field(None, gt=0, le=1)
