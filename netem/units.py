"""Parsing of the quantities ``tc netem`` users type: durations, fractions, rates."""

from __future__ import annotations

import math
import re

_NUMBER = r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?"
_UNIT = re.compile(rf"^\s*({_NUMBER})\s*([A-Za-z%/]*)\s*$")

_DURATION_UNITS = {"": 1.0, "s": 1.0, "sec": 1.0, "ms": 1e-3, "msec": 1e-3, "us": 1e-6,
                   "usec": 1e-6, "ns": 1e-9, "m": 60.0, "min": 60.0}
# tc's convention: "bit" units are bits per second, "bps" units are BYTES per second.
_RATE_UNITS = {"": 1.0, "bit": 1 / 8, "kbit": 1e3 / 8, "mbit": 1e6 / 8, "gbit": 1e9 / 8,
               "bps": 1.0, "kbps": 1e3, "mbps": 1e6, "gbps": 1e9, "b/s": 1.0,
               "kibit": 1024 / 8, "mibit": 1024**2 / 8, "kib/s": 1024.0, "mib/s": 1024.0**2}


def _split(text: str, what: str) -> tuple[float, str]:
    m = _UNIT.match(text)
    if m is None:
        raise ValueError(f"{what} {text!r} is not a number with an optional unit")
    return float(m.group(1)), m.group(2).lower()


def _scaled(value: object, what: str, units: dict[str, float], hint: str) -> float:
    """A number as is, or a string ``<number><unit>`` scaled by ``units[unit]``."""
    if isinstance(value, bool):
        raise ValueError(f"{what} {value!r} is a boolean")
    if isinstance(value, int | float):
        return float(value)
    if isinstance(value, str):
        number, unit = _split(value, what)
        if unit not in units:
            raise ValueError(f"{what} {value!r}: unknown unit {unit!r} (use {hint})")
        return number * units[unit]
    raise ValueError(f"{what} {value!r} is neither a number nor a string")


def parse_duration(value: object) -> float:
    """Seconds from a number (already seconds) or a string such as ``"100ms"``, ``"1.5s"``."""
    seconds = _scaled(value, "duration", _DURATION_UNITS, "s, ms, us")
    if not math.isfinite(seconds) or seconds < 0:
        raise ValueError(f"duration {value!r} must be finite and >= 0")
    return seconds


def parse_fraction(value: object) -> float:
    """A probability in [0, 1] from a number or ``"20%"``."""
    if isinstance(value, bool):
        raise ValueError(f"probability {value!r} is a boolean")
    if isinstance(value, int | float):
        p = float(value)
    elif isinstance(value, str):
        number, unit = _split(value, "probability")
        if unit == "%":
            p = number / 100.0
        elif unit == "":
            p = number
        else:
            raise ValueError(f"probability {value!r}: unknown unit {unit!r} (use 0.05 or 5%)")
    else:
        raise ValueError(f"probability {value!r} is neither a number nor a string")
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"probability {value!r} is outside [0, 1]")
    return p


def parse_rate(value: object) -> float:
    """Bytes per second from a number (bytes/s) or tc syntax: ``"100kbit"``, ``"1mbit"``,
    ``"10kbps"`` (tc's ``bps`` means bytes per second)."""
    rate = _scaled(value, "rate", _RATE_UNITS, "bit, kbit, mbit, kbps")
    if not math.isfinite(rate) or rate <= 0:
        raise ValueError(f"rate {value!r} must be finite and > 0")
    return rate
