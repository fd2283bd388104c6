"""The plant's one-put-a-step Measurements: round trip, key check, and its decoder agreeing
with the schema (as tests/test_netem_wire.py proves for the other kinds of the tick)."""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np
import pytest
from fdir.netem import keys
from fdir.netem.errors import WireError
from fdir.netem.wire import (
    DECODERS,
    REASONS,
    Input,
    Limits,
    Measurements,
    decode,
    encode,
    trusted_input,
    trusted_measurements,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests._wire import by_schema, outcome

LIM = Limits(max_robot=5, dim=2)
T = "w"


def test_trusted_input_is_the_validated_input() -> None:
    u = np.array([0.25, -1.5])
    msg = Input(sender=3, seq=7, stamp=0.07, step=7, u=u)
    built = trusted_input(3, 7, 0.07, 7, u)
    assert encode(built) == encode(msg) and built == msg
    assert decode(encode(built), keys.input_(T, 3), LIM) == msg


def test_round_trip_key_and_trusted_builder() -> None:
    x = np.arange(6.0).reshape(3, 2)
    msg = Measurements(seq=4, stamp=0.04, step=4, ids=(1, 2, 5), x_m=x)
    assert encode(trusted_measurements(4, 0.04, 4, (1, 2, 5), x)) == encode(msg)
    back = decode(encode(msg), keys.measurements(T), LIM)
    assert back == msg and isinstance(back, Measurements) and not back.x_m.flags.writeable
    assert by_schema(msgpack.unpackb(encode(msg)), LIM) == back
    with pytest.raises(WireError, match=r"kind_mismatch|sender"):
        decode(encode(msg), keys.meas(T, 1), LIM)
    for bad in (Measurements.model_construct(sender=3, seq=0, stamp=0.0, step=0, ids=(1, 2, 3),
                                             x_m=np.zeros((3, 2))),
                Measurements.model_construct(seq=0, stamp=0.0, step=0, ids=(1, 2),
                                             x_m=np.zeros((3, 2)))):
        with pytest.raises(WireError):
            decode(encode(bad), keys.measurements(T), LIM)


def _variants() -> st.SearchStrategy[list[Any]]:
    good = [1, 13, 0, 3, 0.03, 3, [1, 2, 5], [[3, 2], np.arange(6.0).tobytes()]]
    junk = st.one_of(st.integers(-2, 7), st.floats(), st.booleans(), st.none(),
                     st.binary(max_size=16), st.lists(st.integers(-1, 7), max_size=6),
                     st.tuples(st.lists(st.integers(-1, 4), max_size=3),
                               st.sampled_from([0.5, math.nan, math.inf]))
                     .map(lambda t: [t[0], np.full(max(math.prod(t[0]), 0), t[1]).tobytes()]))

    def replace(changes: list[tuple[int, Any]]) -> list[Any]:
        o = list(good)
        for i, v in changes:
            o[2 + i % (len(o) - 2)] = v
        return o

    return st.lists(st.tuples(st.integers(0, 10), junk), min_size=0, max_size=3).map(replace)


@settings(max_examples=400, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(o=_variants())
def test_decoder_accepts_exactly_what_the_schema_accepts(o: list[Any]) -> None:
    for lim in (LIM, Limits(max_robot=40)):
        hand, ref = outcome(DECODERS[13], o, lim), outcome(by_schema, o, lim)
        if isinstance(ref, str):
            assert isinstance(hand, str) and hand in REASONS, (lim, hand, ref)
        else:
            assert hand == ref, lim
